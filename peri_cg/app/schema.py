"""The scene format (TOML): its schema, and the checks of a scene's shape (keys, types, choices).

`load(path)` parses and checks the shape of a scene and returns a `Scene` holding the plain dict;
app/build.py turns it into the library's objects (`build`). Every error is a `SceneError` whose
message starts with the file and the field path (``material[1].youngs_modulus``) and ends with a
fix. The whole format is in docs/scenes.md; `SCHEMA` below is its single source of truth, with
the [coarsening] keys of each method in that method's own `SCHEMA` (coarsening/methods.py).
"""
from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import os
import tomllib
from typing import Any

import numpy as np

from peri_cg.coarsening.methods import DEFAULT_METHOD, METHODS, scene_methods
from peri_cg.coarsening.selection import FLOATING
from peri_cg.dynamics.approximations import APPROXIMATIONS
from peri_cg.dynamics.integrators import INTEGRATORS
from peri_cg.errors import InputError
from peri_cg.model.body import Body
from peri_cg.model.materials import MIXING


class SceneError(InputError):
    """A scene is invalid; the message names the file, the field and a fix."""


# --- schema: key -> (types, required, choices or nested schema) ---------------------------------

NUM = (int, float)
REGION_SHAPES = {"box": list, "disc": dict, "sphere": dict, "ball": dict, "interval": list}
REGION = {k: (v, False, None) for k, v in REGION_SHAPES.items()}

SCHEMA: dict[str, Any] = {
    "scene": ({"name": (str, True, None), "dimension": (int, True, (1, 2, 3)), "description": (str, False, None)},
              True),
    "body": ({"kind": (str, True, ("grid", "mesh", "text")), "extent": (list, False, None),
              "spacing": (NUM, False, None), "origin": (list, False, None), "thickness": (NUM, False, None),
              "area": (NUM, False, None), "file": (str, False, None), "material_key": (str, False, None),
              "exclude": (list, False, REGION)}, True),
    "horizon": ({"factor": (NUM, False, None), "delta": (NUM, False, None),
                 "volume_correction": (bool, False, None)}, True),
    "material": ([{"name": (str, True, None), "law": (str, True, ("bond_based", "lps", "diffusion")),
                   "youngs_modulus": (NUM, False, None), "bulk_modulus": (NUM, False, None),
                   "shear_modulus": (NUM, False, None), "poisson_ratio": (NUM, False, None),
                   "conductivity": (NUM, False, None), "plane": (str, False, ("stress", "strain")),
                   "density": (NUM, False, None), "region": ((str, dict), False, None),
                   "influence": (str, False, ("constant", "conical", "inverse"))}],
                 True),
    "bonds": ({"mixing": (str, False, MIXING)}, False),
    "crack": ([{"point": (list, False, None), "segment": (list, False, None), "polygon": (list, False, None)}],
              False),
    "region": ([dict(name=(str, True, None), **REGION)], False),
    # A solid's keys (displacement, force, force_density) and a diffusion scene's (temperature,
    # heat_rate, heat_source); app/words.py `boundary_conditions` takes those of the scene's law.
    "boundary": ([{"region": (str, True, None), "displacement": (list, False, None), "force": (list, False, None),
                   "force_density": (list, False, None), "temperature": (list, False, None),
                   "heat_rate": (list, False, None), "heat_source": (list, False, None),
                   "heat_flux": (list, False, None)}], False),
    # The common keys; the chosen method's own keys (its SCHEMA) are added by `coarsening_schema`.
    "coarsening": ({"levels": (int, True, None), "method": (str, False, tuple(scene_methods())),
                    "keep": (list, False, None), "floating": (str, False, FLOATING)}, False),
    "outputs": ({"dir": (str, False, None), "solve_levels": (list, False, None), "invariance": (bool, False, None),
                 "tolerance": (NUM, False, None),
                 "micromodulus_figure": (dict, False, {"node": (list, True, None)}),
                 "displacement_figure": (dict, False, {"component": (int, False, None)}),
                 "refine": (dict, False, {"region": ((str, dict), True, None), "level": (int, False, None)}),
                 "vtu": (bool, False, None), "hierarchy_file": (bool, False, None),
                 "stability": ((bool, dict), False, None), "error_vs_runtime": (bool, False, None)}, False),
    # Which route a run under MPI takes (app/plan.py `route`; docs/scenes.md).
    "parallel": ({"route": (str, False, ("auto", "distributed", "replicated"))}, False),
    # Dynamics on level 0 and coarse models of it (app/stages/dynamics_checks.py checks the values, each model's
    # parameter by its approximation's knob: a count, lags or a time; docs/scenes.md).
    "dynamics": ({"integrator": (str, True, tuple(INTEGRATORS)), "dt": (NUM, False, None),
                  "dt_fraction": (NUM, False, None), "steps": (int, False, None), "end_time": (NUM, False, None),
                  "mass": (str, False, ("lumped", "consistent")), "output_every": (int, False, None),
                  "short_window": (NUM, False, None), "history_nodes": (list, False, None),
                  "reference": (bool, False, None), "passivity_steps": (int, False, None),
                  "step": (str, False, ("own", "common")),
                  "load": (list, False, (DRIVE := {
                      "region": ((str, dict), True, None), "direction": (list, True, None),
                      "function": (str, True, ("pulse", "ramp", "harmonic", "tabulated")),
                      "amplitude": (NUM, False, None), "centre": (NUM, False, None), "width": (NUM, False, None),
                      "duration": (NUM, False, None), "frequency": (NUM, False, None), "phase": (NUM, False, None),
                      "times": (list, False, None), "values": (list, False, None)})),
                  "prescribed": (list, False, DRIVE),
                  # u(0), v(0) (a solid) or T(0) (diffusion): dynamics_checks.check_initial; centre is a point here
                  "initial": (list, False, {
                      "field": (str, True, ("displacement", "velocity", "temperature")),
                      "region": ((str, dict), True, None), "direction": (list, True, None),
                      "amplitude": (NUM, False, None), "profile": (str, False, ("uniform", "gaussian")),
                      "centre": (list, False, None), "width": (NUM, False, None)}),
                  "model": (list, False, {"approximation": (str, True, ("exact",) + tuple(APPROXIMATIONS)),
                                          "parameter": (NUM, False, None), "levels": (list, False, None),
                                          "by": (str, False, ("lowest", "participation")),
                                          "start": (str, False, ("coarse", "load")),
                                          "kind": (str, False, ("gaussian", "triangular")),
                                          "mass": (str, False, ("consistent", "lumped"))})}, False),
    # A quasi-static crack, at level 0 or on a coarse-grained body (app/stages/damage.py read checks the values;
    # docs/damage.md).
    "damage": ({"critical_stretch": (NUM, False, None), "energy_release_rate": (NUM, False, None),
                "increments": (int, False, None), "rule": (str, False, ("all", "largest")),
                "max_iterations": (int, False, None), "monitor": (str, False, None),
                "unbreakable": (list, False, None), "solver": (str, False, ("level0", "low_rank", "coarse")),
                "level": (int, False, None), "fraction": (NUM, False, None), "radius": (NUM, False, None),
                "keep": (list, False, None)}, False),
    # The geometrically nonlinear Newton solve, at level 0 and on re-coarsened tangents (app/stages/nonlinear.py
    # read checks the values; docs/nonlinear.md).
    "nonlinear": ({"steps": (int, False, None), "tolerance": (NUM, False, None), "max_iterations": (int, False, None),
                   "line_search": (bool, False, None), "levels": (list, False, None)}, False),
}


def _type_name(types) -> str:
    types = types if isinstance(types, tuple) else (types,)
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false", list: "an array",
             dict: "a table"}
    return " or ".join(dict.fromkeys(names[t] for t in types))


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene: `data` is the parsed TOML, `source` the file, `digest` its SHA-256."""

    data: dict
    source: str
    digest: str

    def error(self, field: str, message: str) -> SceneError:
        return SceneError(f"{self.source}: {field}: {message}")

    @property
    def name(self) -> str:
        return self.data["scene"]["name"]

    @property
    def dim(self) -> int:
        return self.data["scene"]["dimension"]

    def section(self, name: str) -> Any:
        default = [] if isinstance(SCHEMA[name][0], list) else {}
        return self.data.get(name, default)

    def hierarchy_key(self, keep_nodes: np.ndarray, body: Body | None = None) -> str:
        """Hash of everything that determines the hierarchy (not outputs or the scene's name).

        With `body`, its node coordinates and volumes count too: a mesh or text file named by the
        scene can change while the scene file does not.
        """
        from peri_cg import __version__

        relevant = {k: v for k, v in self.data.items() if k not in ("scene", "outputs")}
        relevant["dimension"] = self.dim
        blob = json.dumps(relevant, sort_keys=True, default=str) + repr(np.asarray(keep_nodes).tolist())
        digest = hashlib.sha256((__version__ + blob).encode())
        if body is not None:
            for array in (body.points, body.volumes, body.material):
                digest.update(np.ascontiguousarray(array, dtype=float).tobytes())
        return digest.hexdigest()


def _check(value, schema: dict, path: str, source: str):
    """Keys, types and choices of one table against its schema."""
    for key in value:
        if key not in schema:
            close = difflib.get_close_matches(key, list(schema), n=1, cutoff=0.5)
            hint = f"; did you mean '{close[0]}'?" if close else f"; valid keys are {sorted(schema)}"
            raise SceneError(f"{source}: {path}{key}: unknown key{hint}")
    for key, (types, required, sub) in schema.items():
        field = f"{path}{key}"
        if key not in value:
            if required:
                raise SceneError(f"{source}: {field}: missing; add {key} = ... to [{path.rstrip('.') or key}]")
            continue
        item = value[key]
        types_tuple = types if isinstance(types, tuple) else (types,)
        if isinstance(item, bool) and bool not in types_tuple or not isinstance(item, types_tuple):
            raise SceneError(f"{source}: {field}: must be {_type_name(types)}, got {item!r}")
        if isinstance(sub, tuple) and item not in sub:
            raise SceneError(f"{source}: {field}: {item!r} is not one of {list(sub)}")
        if isinstance(sub, dict):
            entries = item if isinstance(item, list) else [item]
            for j, entry in enumerate(entries):
                where = f"{field}[{j}]." if isinstance(item, list) else f"{field}."
                if not isinstance(entry, dict):
                    raise SceneError(f"{source}: {where[:-1]}: must be a table, got {entry!r}")
                _check(entry, sub, where, source)


def check_numbers(value, path: str, source: str, key: str | None = None) -> None:
    """Every number finite, every boolean where a boolean belongs: NaN and inf are refused anywhere,
    and true/false inside an array (TOML booleans are not numbers; a key's own type is `_check`'s)."""
    if isinstance(value, bool):
        if key is None and path:  # an array entry
            raise SceneError(f"{source}: {path}: must be a number, got {str(value).lower()} (true and false are not "
                             f"numbers); write 1.0 or 0.0")
    elif isinstance(value, float) and not np.isfinite(value):
        raise SceneError(f"{source}: {path}: must be a finite number, got {value}; NaN and inf are not allowed")
    elif isinstance(value, int) and abs(value) > 2**53:
        raise SceneError(f"{source}: {path}: {value} is too large to be represented exactly; use a number "
                         f"below 2^53")
    elif isinstance(value, list):
        for j, item in enumerate(value):
            check_numbers(item, f"{path}[{j}]", source)
    elif isinstance(value, dict):
        for name, item in value.items():
            check_numbers(item, f"{path}.{name}" if path else name, source, name)


def check_statics(data: dict, source: str) -> None:
    """Values the shape does not decide, checked on load (so `check` and `run` agree): every
    tolerance of [outputs] and [coarsening] positive (a negative one flagged every level, and level 0
    against itself), and a static error_vs_runtime with coarse levels to compare."""
    for section in ("outputs", "coarsening"):
        for key, value in data.get(section, {}).items():
            if key.endswith("tolerance") and isinstance(value, NUM) and not isinstance(value, bool) and not value > 0:
                raise SceneError(f"{source}: {section}.{key}: must be a positive number, got {value!r}; a tolerance "
                                 f"is a relative difference, e.g. 1e-10")
    levels = data.get("coarsening", {}).get("levels", 0)
    if data.get("outputs", {}).get("error_vs_runtime") and "dynamics" not in data and levels == 0:
        raise SceneError(f"{source}: outputs.error_vs_runtime: compares coarse levels with level 0, and "
                         f"coarsening.levels = 0 builds none; set coarsening.levels = 1 or more, or remove "
                         f"error_vs_runtime")


def load(path: str) -> Scene:
    """Read and validate the shape of a scene file."""
    if not os.path.isfile(path):
        raise SceneError(f"{path}: no such scene file; check the path")
    with open(path, "rb") as f:
        raw = f.read()
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise SceneError(f"{path}: not valid TOML: {error}") from None
    return parse(data, path, hashlib.sha256(raw).hexdigest())


def parse(data: dict, source: str = "<scene>", digest: str | None = None) -> Scene:
    for key in data:
        if key not in SCHEMA:
            close = difflib.get_close_matches(key, list(SCHEMA), n=1, cutoff=0.5)
            hint = f"; did you mean [{close[0]}]?" if close else f"; valid sections are {sorted(SCHEMA)}"
            raise SceneError(f"{source}: [{key}]: unknown section{hint}")
    for name, (schema, required) in SCHEMA.items():
        if name not in data:
            if required:
                raise SceneError(f"{source}: [{name}]: missing section; see docs/scenes.md")
            continue
        value = data[name]
        if isinstance(schema, list):
            if not isinstance(value, list):
                raise SceneError(f"{source}: {name}: must be an array of tables, written [[{name}]]")
            for j, entry in enumerate(value):
                _check(entry, schema[0], f"{name}[{j}].", source)
        else:
            if not isinstance(value, dict):
                raise SceneError(f"{source}: {name}: must be a table, written [{name}]")
            if name == "coarsening":
                schema = coarsening_schema(value, source)
            _check(value, schema, f"{name}.", source)
    check_numbers(data, "", source)
    check_statics(data, source)
    digest = digest or hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()
    return Scene(data, source, digest)


def coarsening_schema(table: dict, source: str) -> dict:
    """The schema of a [coarsening] table: the common keys and those of its method's SCHEMA.

    The method is checked first (it decides the other keys); a key of another method is refused
    naming the method it belongs to, any other unknown key as usual (by `_check`).
    """
    common = SCHEMA["coarsening"][0]
    given = {"method": table["method"]} if "method" in table else {}
    _check(given, {"method": common["method"]}, "coarsening.", source)
    name = given.get("method", DEFAULT_METHOD)
    own = METHODS[name].method.SCHEMA
    for key in table:
        owners = [other for other, found in sorted(METHODS.items()) if found.scene and key in found.method.SCHEMA]
        if key not in common and key not in own and owners:
            raise SceneError(f"{source}: coarsening.{key}: is a setting only for method "
                             f"{' or '.join(repr(owner) for owner in owners)}, and this scene's method is "
                             f"{name!r}; remove {key} or set method = {owners[0]!r}")
    return {**common, **own}
