"""The words of each physics: a solid's (displacement, force) and a diffusion scene's (temperature,
heat rate), in the scene's boundary keys (`boundary_conditions`, called by app/build.py) and in
what a run writes (`WORDS`: report.md, the field figure, the VTU field); docs/scenes.md, [[boundary]].
"""
from __future__ import annotations

from peri_cg.app.schema import NUM, Scene


# The boundary keys of each physics (docs/scenes.md): the prescribed field, a total over the
# region spread by volume, a density per volume. A diffusion scene still reads a solid's names,
# with a deprecation warning; a solid scene refuses the diffusion names.
BOUNDARY_KEYS = {"solid": ("displacement", "force", "force_density"),
                 "diffusion": ("temperature", "heat_rate", "heat_source")}
# The words of each physics: the solved field, what a boundary condition puts into the body, the
# figure of the field and the unit printed after the field's name ("" where the scene has none).
WORDS = {"solid": {"field": "displacement", "end": "force", "ends": "end forces", "delta_end": "dF",
                   "delta_field": "du", "figure": "displacement.png", "unit": "m"},
         "diffusion": {"field": "temperature", "end": "heat rate", "ends": "end heat rates",
                       "delta_end": "dQ", "delta_field": "dT", "figure": "temperature.png", "unit": ""}}


def boundary_conditions(scene: Scene, dof: int, physics: str, resolve) -> tuple[list, list]:
    """The [[boundary]] conditions in the words of the scene's physics, and one deprecation line per
    solid name in a diffusion scene (accepted as its diffusion name); `resolve(field, name)` gives
    a region's level-0 nodes (app/build.py `resolve_region`)."""
    from peri_cg.solvers.problem import Displacement, Force

    own, other = BOUNDARY_KEYS[physics], BOUNDARY_KEYS["diffusion" if physics == "solid" else "solid"]
    law = next(iter(scene.section("material")), {}).get("law", "")
    conditions, deprecated = [], []
    for j, table in enumerate(scene.section("boundary")):
        field = f"boundary[{j}]"
        name = table["region"]
        nodes = resolve(f"{field}.region", name)
        if "heat_flux" in table:
            raise scene.error(f"{field}.heat_flux", "is not a key: heat enters a nonlocal body as a rate over a "
                                                    "region's nodes, not as a flux through a surface; "
                                                    + ("give the heat rate into the region, heat_rate = [Q] (spread by "
                                                       "volume), or a heat source per volume, heat_source = [s]"
                                                       if physics == "diffusion" else
                                                       f"and heat keys are for law 'diffusion'; this scene's law is "
                                                       f"{law!r}: give force = [...] or force_density = [...]"))
        given = [k for k in own + other if k in table]
        if physics == "solid" and set(given) & set(other):
            key = next(k for k in given if k in other)
            raise scene.error(f"{field}.{key}", f"is a key of diffusion scenes (law 'diffusion'); this scene's law "
                                                f"is {law!r}: give {own[other.index(key)]} = [...] (one of "
                                                f"{', '.join(own)})")
        if len(given) != 1:
            raise scene.error(field, f"give exactly one of {', '.join(own)}, got {given}")
        key = given[0]
        kind = own.index(key) if key in own else other.index(key)
        if key not in own:
            deprecated.append(f"{scene.source}: {field}.{key}: is a solid's name; in a diffusion scene write "
                              f"{own[kind]} = {_toml(table[key])} (deprecated, still read as {own[kind]})")
        value = table[key]
        if not isinstance(value, list) or len(value) != dof:
            raise scene.error(f"{field}.{key}", f"needs {dof} components, got {value!r}")
        if kind == 0:
            comps = [None if v == "free" else v for v in value]
            if any(c is not None and not isinstance(c, NUM) for c in comps):
                raise scene.error(f"{field}.{key}", "components must be numbers or \"free\"")
            conditions.append(Displacement(name, nodes, comps))
        else:
            if any(not isinstance(v, NUM) for v in value):
                raise scene.error(f"{field}.{key}", "components must be numbers")
            conditions.append(Force(name, nodes, **({"total": value} if kind == 1 else {"density": value})))
    return conditions, deprecated


def _toml(value) -> str:
    """A boundary value as written in TOML (numbers and "free")."""
    return "[" + ", ".join('"free"' if v == "free" else repr(v) for v in value) + "]" if isinstance(value, list) \
        else repr(value)
