"""The [dynamics] section's values, checked before anything runs (`read`, for make_plan in app/plan.py),
and the models' counts against each level's floating block (`check_counts`, with the level sizes of
`check` and of the run: stages/model.py level_sizes). Every error names its field
(`dynamics.model[j].parameter`, ...) and a fix; what needs the step or the level is checked again
by the stage (app/stages/dynamics.py) once they are known, with the same words. The initial fields
([[dynamics.initial]]): their words and profiles here (`check_initial`), their regions, directions
and free DOFs against the model (dynamics_model.initial_state, by `check` and the run alike).

The knob of each approximation (`KNOBS`, docs/scenes.md [dynamics]):

    craig_bampton, block_krylov, exponential_sum   a count (modes, Ritz vectors, poles): an integer >= 1,
                                                   no more than the level's floating DOFs (and poles a
                                                   quarter of the run's steps)
    sharp_cut                                      the lags of the kernel kept: an integer >= 1, no more
                                                   than the run's steps
    damped_bath, window                            a time (tau, the width): positive, at least dt
"""
from __future__ import annotations

import math

import numpy as np

from peri_cg.app.words import WORDS

FUNCTIONS = {"pulse": ("amplitude", "centre", "width"), "ramp": ("amplitude", "duration"),
             "harmonic": ("amplitude", "frequency"), "tabulated": ("times", "values")}
FIRST_ORDER = ("forward_euler", "backward_euler", "crank_nicolson")
EXPLICIT = ("central_difference", "forward_euler")
OPTIONS = {"by": "craig_bampton", "start": "block_krylov", "kind": "window", "mass": "guyan"}
STEPS = ("own", "common")   # each model at its own step, or all at level 0's
MAX_FRACTION = 1e6    # an implicit step beyond 1e6 limits: M vanishes from M + dt^2 K / 4 in round-off
# The knob of each approximation: what it is and what it counts (docs/scenes.md [dynamics]).
KNOBS = {"craig_bampton": ("count", "fixed-interface modes"), "block_krylov": ("count", "Ritz vectors"),
         "exponential_sum": ("count", "poles"), "sharp_cut": ("lags", "lags of the kernel kept"),
         "damped_bath": ("time", "the bath's decay time tau"), "window": ("time", "the window's width tau")}
CENTRAL_ONLY = ("window", "exponential_sum", "sharp_cut")   # kernels of central differences
SECOND_ORDER_ONLY = CENTRAL_ONLY + ("damped_bath",)       # memory or damping: none in the theta schemes
# The initial fields of each physics ([[dynamics.initial]] field): a solid's u(0), v(0); diffusion's T(0).
INITIAL_FIELDS = {"solid": ("displacement", "velocity"), "diffusion": (WORDS["diffusion"]["field"],)}


def read(scene, levels: int, outputs: dict) -> dict | None:
    """The [dynamics] settings, checked against the scene (None when it has none)."""
    table = scene.data.get("dynamics")
    if table is None:
        return None

    def error(field, message):
        return scene.error(f"dynamics.{field}", message)

    integrator, law = table["integrator"], scene.section("material")[0]["law"]
    if (integrator in FIRST_ORDER) != (law == "diffusion"):
        fits = FIRST_ORDER if law == "diffusion" else ("central_difference", "newmark")
        raise error("integrator", f"{integrator!r} is {'first' if integrator in FIRST_ORDER else 'second'} order "
                                  f"in time, but the scene's law is {law!r}; use one of {list(fits)}")
    if table.get("mass", "lumped") == "consistent":
        raise error("mass", "level 0 has no consistent mass: a peridynamic body's masses are its nodal rho V (no "
                            "shape functions couple nodes; hierarchy.mass(0, 'consistent') is the lumped one), and the "
                            "exact coarse models need M_cf = 0 (docs/dynamics.md section 1); use mass = 'lumped', and "
                            "for a consistent condensed mass on a coarse level a guyan model with mass = 'consistent'")
    if table.get("step", "own") not in STEPS:
        raise error("step", f"{table['step']!r}: use 'own' (each model at dt_fraction of its own limit) or "
                            f"'common' (every model at level 0's dt)")
    if "dt" in table and "dt_fraction" in table:
        raise error("dt", "give dt or dt_fraction, not both")
    fraction = table.get("dt_fraction", None if "dt" in table else 0.5)
    for key, value in (("dt", table.get("dt")), ("dt_fraction", fraction), ("end_time", table.get("end_time")),
                       ("steps", table.get("steps")), ("output_every", table.get("output_every")),
                       ("short_window", table.get("short_window"))):
        if value is not None and not value > 0:
            raise error(key, f"must be positive, got {value}")
    if table.get("passivity_steps", 0) < 0:
        raise error("passivity_steps", f"must be >= 0 (0: no passivity check), got {table['passivity_steps']}")
    if fraction is not None and integrator in EXPLICIT and fraction >= 1:
        raise error("dt_fraction", f"{fraction} is beyond the stability limit of the explicit {integrator} "
                                   f"(dt < 1 x the limit of level 0); use dt_fraction < 1, e.g. 0.5")
    if fraction is not None and fraction > MAX_FRACTION:
        raise error("dt_fraction", f"{fraction:.6g} limits of level 0 in one step: the mass vanishes from the "
                                   f"implicit {integrator}'s matrix in round-off (no dynamics is left); use "
                                   f"dt_fraction <= {MAX_FRACTION:.0e} (the implicit integrators are stable at any "
                                   f"step: choose it for accuracy, e.g. 0.5 to 10)")
    if ("steps" in table) == ("end_time" in table):
        raise error("steps", "give exactly one of steps or end_time")
    for kind in ("load", "prescribed"):
        for j, entry in enumerate(table.get(kind, [])):
            check_drive(error, f"{kind}[{j}]", entry)
    for j, entry in enumerate(table.get("initial", [])):
        check_initial(error, f"initial[{j}]", entry, law, scene.dim)
    if not table.get("load") and not table.get("prescribed") and not table.get("initial"):
        raise error("load", "nothing drives the run; add a [[dynamics.load]], a [[dynamics.prescribed]] or "
                            "an initial field [[dynamics.initial]]")
    models = []
    for j, entry in enumerate(table.get("model", [])):
        name = entry["approximation"]
        check_knob(error, f"model[{j}]", entry, table)
        check_integrator(error, f"model[{j}].approximation", name, integrator)
        for key, owner in OPTIONS.items():
            if key in entry and name != owner:
                raise error(f"model[{j}].{key}", f"is an option of {owner!r} only; remove it")
        if entry.get("start") == "load" and not table.get("load") and not table.get("prescribed"):
            raise error(f"model[{j}].start", "'load' starts the Ritz vectors from the load's pattern, and this "
                                             "scene has no [[dynamics.load]] or [[dynamics.prescribed]]; use "
                                             "start = 'coarse'")
        chosen = entry.get("levels", list(range(1, levels + 1)))
        if not chosen:
            raise error(f"model[{j}].levels", "no coarse level: set coarsening.levels >= 1")
        for i, m in enumerate(chosen):
            if not isinstance(m, int) or isinstance(m, bool) or not 1 <= m <= levels:
                raise error(f"model[{j}].levels[{i}]", f"must be a coarse level 1..{levels}, got {m!r}")
        options = {key: entry[key] for key in OPTIONS if key in entry}
        models.append(dict(index=j, approximation=name, parameter=entry.get("parameter", "-"),
                           levels=sorted(set(chosen)), options=options))
    if not table.get("reference", True):
        raise error("reference", "level 0 is the reference the coarse models are measured against; "
                                 "set reference = true")
    return dict(table, dt_fraction=fraction, models=models, first_order=integrator in FIRST_ORDER,
                error_vs_runtime=bool(outputs.get("error_vs_runtime", False)))


def check_drive(error, field: str, entry: dict) -> None:
    """A load's or prescribed displacement's function: its keys, positive widths and durations,
    tabulated numbers (finite: the schema refuses NaN and inf) at increasing times."""
    function = entry["function"]
    missing = [key for key in FUNCTIONS[function] if key not in entry]
    if missing:
        raise error(field, f"a {function} needs {missing}")
    for key in ("width", "duration"):
        if key in FUNCTIONS[function] and not entry[key] > 0:
            what = "the pulse's standard deviation sigma" if key == "width" else "the ramp's rise time"
            raise error(f"{field}.{key}", f"must be positive ({what}), got {entry[key]}; e.g. {key} = 1e-5")
    if function == "tabulated":
        for key in ("times", "values"):
            for i, v in enumerate(entry[key]):
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise error(f"{field}.{key}[{i}]", f"must be a number, got {v!r}; write {key} = [0.0, 1.0, ...]")
        times = entry["times"]
        if len(times) != len(entry["values"]) or not times or np.any(np.diff(times) <= 0):
            raise error(f"{field}.times", "needs increasing times, as many as values")


def check_initial(error, field: str, entry: dict, law: str, dim: int) -> None:
    """An initial field's word (`INITIAL_FIELDS` of the scene's physics: app/words.py) and its profile:
    centre (dim coordinates) and width (> 0, the standard deviation) with "gaussian" only, and both
    there. Its region, direction and free DOFs: dynamics_model.initial_fields, against the model."""
    physics = "diffusion" if law == "diffusion" else "solid"
    word = entry["field"]
    if word not in INITIAL_FIELDS[physics]:
        if physics == "diffusion":
            why = ("a diffusion scene is first order in time: it has no velocity, only an initial "
                   if word == "velocity" else "is a solid's word; a diffusion scene's field is the ")
            raise error(f"{field}.field", f"{word!r} {why}{WORDS['diffusion']['field']} (law {law!r}): "
                                          f"use field = {WORDS['diffusion']['field']!r}")
        raise error(f"{field}.field", f"{word!r} is a diffusion scene's word, and this scene's law is {law!r}: "
                                      f"use field = 'displacement' or 'velocity'")
    profile = entry.get("profile", "uniform")
    if profile == "uniform":
        for key in ("centre", "width"):
            if key in entry:
                raise error(f"{field}.{key}", f"is a key of profile = 'gaussian' only; remove {key} or set "
                                              f"profile = 'gaussian'")
        return
    if "width" not in entry:
        raise error(f"{field}.width", "a gaussian profile needs its width (the standard deviation): width = ...")
    if not entry["width"] > 0:
        raise error(f"{field}.width", f"must be positive (the Gaussian's standard deviation), got "
                                      f"{entry['width']}; e.g. width = 0.1")
    centre = entry.get("centre")
    if centre is None or len(centre) != dim or \
            any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in centre):
        coordinates = f"{dim} coordinate{'s' * (dim > 1)}"
        raise error(f"{field}.centre", f"a gaussian profile needs its centre, {coordinates}, got {centre!r}; "
                                       f"e.g. centre = {[0.5] * dim}")


def check_integrator(error, field: str, name: str, integrator: str) -> None:
    """Memory kernels are those of central differences; the theta schemes have no damping or memory."""
    if name in CENTRAL_ONLY and integrator != "central_difference":
        why = "its memory kernel is that of central differences"
    elif name in SECOND_ORDER_ONLY and integrator in FIRST_ORDER:
        why = "its bath damps velocities, which a first-order (diffusion) scene has not"
    else:
        return
    fix = ("set integrator = 'central_difference'" if integrator == "newmark" else
           "use exact, guyan, lumped_static, craig_bampton or block_krylov")
    raise error(field, f"{name!r} cannot run with integrator {integrator!r}: {why}; {fix}")


def check_knob(error, field: str, entry: dict, table: dict) -> None:
    """A model's parameter against its approximation's knob (`KNOBS`): counts and lags integers
    >= 1, times positive and at least the step (when dt is given: else in the run), the lags of a
    sharp cut no more than the run's steps (when steps are given: else in the run). Counts against
    the floating block: `check_counts` (check and run) and `builder` (the run)."""
    name, parameter = entry["approximation"], entry.get("parameter")
    if name not in KNOBS:
        if "parameter" in entry:
            raise error(f"{field}.parameter", f"approximation {name!r} has no knob; remove parameter")
        return
    kind, what = KNOBS[name]
    if parameter is None:
        raise error(f"{field}.parameter", f"approximation {name!r} needs its knob ({what}): parameter = ...")
    if kind in ("count", "lags"):
        if isinstance(parameter, bool) or not isinstance(parameter, int) or parameter < 1:
            raise error(f"{field}.parameter", f"{name!r} counts {what}: must be an integer >= 1, got {parameter!r}; "
                                              f"e.g. parameter = 8")
        if table.get("steps") is not None:
            check_steps(error, field, name, parameter, table["steps"])
    elif not parameter > 0:
        raise error(f"{field}.parameter", f"{name!r}: the parameter is {what}, a time: must be positive, got "
                                          f"{parameter!r}; e.g. a hundred steps, parameter = 100 * dt")
    elif table.get("dt") is not None:
        check_time(error, field, name, parameter, table["dt"])


def check_steps(error, field: str, name: str, parameter: int, steps: int) -> None:
    """A sharp cut's lags no more than the run's steps, an exponential sum's poles a quarter of them."""
    if KNOBS[name][0] == "lags" and parameter > steps:
        raise error(f"{field}.parameter", f"{parameter} lags is more than the run's {steps} steps (a cut beyond "
                                          f"the run cuts nothing); use parameter <= {steps}")
    if name == "exponential_sum" and parameter > steps // 4:
        raise error(f"{field}.parameter", f"{parameter} poles cannot be fitted to {steps} steps of the kernel (at "
                                          f"most a quarter of them, {steps // 4}); use parameter <= "
                                          f"{max(1, steps // 4)} or more steps")


def check_time(error, field: str, name: str, tau: float, dt: float) -> None:
    if tau < dt:
        raise error(f"{field}.parameter", f"{name!r}: {KNOBS[name][1]} = {tau:.6g} is shorter than the step "
                                          f"dt = {dt:.6g} (a memory must last at least a step); use "
                                          f"parameter >= {dt:.6g}")


def check_counts(scene, plan, model, sizes: list[int]) -> list[int]:
    """What the level sizes and level 0's step decide, before anything is built: every model's count
    (modes, vectors, poles) no larger than the floating block of each of its levels, dof * (nodes of
    level 0 - nodes of level m) (the constrained nodes are kept on every level); then, when the step
    matters (`needs_step`), level 0's limit (dynamics_model.level0_limit, kept in the settings for the
    stage) and `check_timed`. Called with the level sizes by `check` and by the run (stages/model.py
    level_sizes), so both refuse with the same words."""
    settings = getattr(plan, "dynamics", None)
    if not settings:
        return sizes

    def error(field, message):
        return scene.error(f"dynamics.{field}", message)

    for spec in settings["models"]:
        if KNOBS.get(spec["approximation"], ("",))[0] == "count":
            for m in spec["levels"]:
                check_count(error, spec, m, model.dof * (sizes[0] - sizes[m]))
    if needs_step(settings):
        if "level0_limit" not in settings:
            from peri_cg.app.stages.dynamics_model import level0_limit

            settings["level0_limit"] = level0_limit(scene, model, settings["first_order"])
        limit, rule = settings["level0_limit"]
        check_timed(error, settings, step(settings, limit), limit, rule)
    return sizes


def check_count(error, spec: dict, m: int, n_floating: int) -> None:
    name, parameter = spec["approximation"], spec["parameter"]
    if parameter > n_floating:
        raise error(f"model[{spec['index']}].parameter",
                    f"{parameter} {KNOBS[name][1]} is more than the {n_floating} floating DOFs of level {m} (the "
                    f"block {name!r} reduces); use parameter <= {n_floating}")


def needs_step(settings: dict) -> bool:
    """A given dt (checked against the limit), a time knob, or lags and poles of a run set by end_time."""
    kinds = {KNOBS.get(spec["approximation"], ("",))[0] for spec in settings["models"]}
    names = {spec["approximation"] for spec in settings["models"]}
    return (settings.get("dt") is not None or "time" in kinds or
            settings.get("steps") is None and bool(names & {"sharp_cut", "exponential_sum"}))


def step(settings: dict, limit: float) -> float:
    return settings["dt"] if settings.get("dt") is not None else settings["dt_fraction"] * limit


def run_steps(settings: dict, dt: float) -> int:
    return settings.get("steps") or int(math.ceil(settings["end_time"] / dt - 1e-9))


def check_timed(error, settings: dict, dt: float, limit: float, rule: str) -> int:
    """dt against the limit of the integrator that runs (below it for the explicit ones, at most
    MAX_FRACTION limits for the implicit ones: Newmark's average acceleration, backward Euler and
    Crank-Nicolson are stable at any step), then every model's time knob against dt and its lags
    and poles against the run's steps; returns the steps."""
    integrator = settings["integrator"]
    if integrator in EXPLICIT and dt >= limit:
        raise error("dt", f"{dt:.6g} exceeds the stability limit {rule} = {limit:.6g} of level 0 for {integrator}; "
                          f"use dt < {limit:.6g} or dt_fraction = 0.5")
    if dt > MAX_FRACTION * limit:
        raise error("dt", f"{dt:.6g} is {dt / limit:.3g} x level 0's {rule} = {limit:.6g}: {integrator} is stable "
                          f"at any step, but beyond {MAX_FRACTION:.0e} x the mass vanishes from its matrix in "
                          f"round-off; use dt <= {MAX_FRACTION * limit:.6g}")
    steps = run_steps(settings, dt)
    for spec in settings["models"]:
        field, name, kind = f"model[{spec['index']}]", spec["approximation"], KNOBS.get(spec["approximation"], ("",))[0]
        if kind == "time":
            check_time(error, field, name, spec["parameter"], dt)
        if kind in ("count", "lags"):
            check_steps(error, field, name, spec["parameter"], steps)
    return steps
