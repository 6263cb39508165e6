"""Stage dynamics: level-0 dynamics of a scene and coarse dynamic models of it ([dynamics], issue 11).

`read(scene, levels, outputs)` (app/stages/dynamics_checks.py) checks the section's values for
make_plan (app/plan.py) and returns the plan's `dynamics` settings (None without the section); what
needs the step or the level is checked here again once they are known. The stage builds the
level-0 system on the free DOFs (the [[boundary]] displacement DOFs held at zero, the [[dynamics.prescribed]] DOFs
moving as prescribed), its loads and its initial state ([[dynamics.initial]]: dynamics_model.initial_state;
each coarse model starts from its own coordinates of it, study.py initial_error), and runs level 0
(the reference) and every [[dynamics.model]] on each of its levels through peri_cg.dynamics.study.Runner,
with the same integrator, each model at its own step (`dynamics.step = "own"`, the default:
dt_fraction times its own limit, level 0's for memory models; study.py) or at level 0's (`"common"`), resampled to level 0's times. The fixed-interface
decomposition shared by a level's models is charged once (shared_setup_seconds). Each
run is checked: its energy balance holds to round-off (central differences, Newmark, Crank-Nicolson:
else an error naming the model, its approximation and knob) or within DRIFT_WARN (the Euler schemes:
else a warning with the number), and for second order each coarse model's free vibration, by the
integrator that runs (approximations.check_passive), must not grow. A zero level-0 response and an
'exact' model on a level that is not exact are warnings in report.json with their cause and number.
Files: app/stages/dynamics_files.py.
"""
from __future__ import annotations

import math
import time

import numpy as np

from peri_cg.app.stages import dynamics_model
from peri_cg.app.stages.base import Context, Remap, Stage
from peri_cg.app.stages.dynamics_checks import EXPLICIT, KNOBS, check_count, check_timed, step
from peri_cg.app.stages.dynamics_checks import read  # noqa: F401  (make_plan's: app/plan.py)
from peri_cg.app.stages.dynamics_files import level0_dofs, write_outputs
from peri_cg.app.stages.dynamics_model import drivers, history_nodes, kept_nodes  # noqa: F401  (stages/model.py's)
from peri_cg.errors import InputError

CONSERVATIVE = ("central_difference", "newmark", "crank_nicolson")   # whose energy identity holds to round-off
SPECTRAL = ("exact", "craig_bampton", "damped_bath", "window", "exponential_sum", "sharp_cut")
DRIFT = 1e-8          # a conforming model's energy balance holds to round-off
DRIFT_WARN = 1e-2     # a dissipative scheme's (Euler) balance: off by more is a warning with its number
OWN_DENSE = 256       # Craig-Bampton's own k modes: dense eigh (lowest k) up to this many floating DOFs, SLEPc above
ENERGY_RATIO = 1e3    # a coarse model storing more than this times level 0's energy grows: not passive


def level0_system(context: Context):
    """The level-0 system, free DOFs and load of the run (dynamics_model.level0_system) on the hierarchy's K^0."""
    hierarchy = context.hierarchy
    return dynamics_model.level0_system(context.scene, context.model, hierarchy[0].K, hierarchy.nodal_mass(0))


# --- the run ------------------------------------------------------------------------------------

def field_error(context: Context):
    return lambda field, message: context.scene.error(f"dynamics.{field}", message)


def step_and_count(context: Context, system) -> tuple[float, int, int, float, str]:
    """(dt, steps, short-window steps, the level-0 limit, its name), checked (dynamics_checks.check_timed):
    the limit is the one `check_counts` computed before the run, when it needed it."""
    settings = context.plan.dynamics
    if "level0_limit" not in settings:
        settings["level0_limit"] = dynamics_model.limit(system, settings["first_order"])
    limit, rule = settings["level0_limit"]
    dt = step(settings, limit)
    steps = check_timed(field_error(context), settings, dt, limit, rule)
    short = settings.get("short_window")
    short = min(steps, int(math.ceil(short / dt))) if short else max(1, steps // 4)
    return dt, steps, short, limit, rule


# The name of a model in the rows, where the library's differs from the scene's (issue 22 section 7).
LABELS = {"damped_bath": "damped bath", "sharp_cut": "sharp cut"}


def own_modes(spec: dict, n_floating: int) -> bool:
    """Craig-Bampton's k lowest modes (k < the floating DOFs): computed by the model itself (SLEPc
    shift-and-invert above OWN_DENSE floating DOFs, where its start-up costs less than a dense eigh),
    not taken from the level's shared decomposition."""
    options = spec["options"]
    return (spec["approximation"] == "craig_bampton" and options.get("by", "lowest") == "lowest"
            and spec["parameter"] < n_floating)


def builder(error, s, m: int, spec: dict, dt: float, steps: int, load, spectra: dict, hierarchy, free):
    """(build() of the model, shared set-up seconds): the eigenpairs every mode-using model needs are
    computed once per level and shown as shared (not charged to each model); Craig-Bampton's k lowest
    modes are its own k (own_modes). The knob is checked against the level (its floating DOFs) and the step first."""
    from peri_cg.dynamics import approximations as ap
    from peri_cg.dynamics import kernels as kr

    name, parameter, options = spec["approximation"], spec["parameter"], dict(spec["options"])
    if KNOBS.get(name, ("",))[0] == "count":  # as check_counts did, now on the split itself
        check_count(error, spec, m, len(s.floating))
    extra = 0.0
    if own_modes(spec, len(s.floating)):
        def build():
            spectrum = kr.modes(s, parameter, method="slepc" if len(s.floating) > OWN_DENSE else "dense")
            return ap.make(name, s, parameter, spectrum=spectrum, by="lowest")
        return build, 0.0
    if name in SPECTRAL:
        if s.label not in spectra:
            t0 = time.perf_counter()
            spectra[s.label] = (kr.modes(s), time.perf_counter() - t0)
        (omega2, Phi), extra = spectra[s.label]
        options["spectrum"] = (omega2, Phi)
    if name == "exact":
        label = "exact markovian" if exact_level(hierarchy, m) else f"markovian on a {hierarchy.method.name} level"
        return (lambda: ap.from_modal(kr.ModalModel(s, Phi, omega2, name=label), "-")), extra
    if name == "lumped_static":
        parameter = retained_masses(hierarchy, m, free)
    if name == "block_krylov" and options.get("start") == "load":
        options["load"] = load.pattern
    if name == "sharp_cut":
        options["lags"], parameter = parameter, parameter * dt
    options.update(dt=dt, fit_steps=steps, horizon=max(steps, spec.get("passivity_steps", 0)))

    def build():
        coarse = ap.make(name, s, parameter, **options)
        if name in LABELS:
            coarse.name, coarse.parameter = LABELS[name], spec["parameter"]
        return coarse
    return build, extra


def exact_level(hierarchy, m: int) -> bool:
    """Level m's K^m is the Schur complement (to round-off): the exact method's."""
    return hierarchy.method.name == "exact"


def retained_masses(hierarchy, m: int, free: np.ndarray) -> np.ndarray:
    """Level m's aggregated lumped masses on its free DOFs (the split's coarse order)."""
    level = hierarchy[m]
    return np.repeat(hierarchy.nodal_mass(m), level.dof)[np.isin(level0_dofs(level), free)]


def check_model(context: Context, spec: dict, row, coarse, integrator, history, scale: dict) -> None:
    """A growing energy is an error naming the model, its approximation and its knob: its balance
    (`check_energy`) and, for second order, a free vibration from its loudest state, by the run's integrator."""
    from peri_cg.dynamics.approximations import NotPassive, check_passive

    settings = context.plan.dynamics
    field = f"dynamics.model[{spec['index']}]"
    what = f"approximation {spec['approximation']!r} with parameter {spec['parameter']!r} on level {row.level}"
    fix = "; choose another knob or a passive approximation (docs/dynamics.md section 4)"
    check_energy(context, field, what, row, history, fix, scale)
    u0 = history.observed[np.argmax(np.linalg.norm(history.observed, axis=1))]
    steps = settings.get("passivity_steps", 2000)
    if not settings["first_order"] and steps and np.any(u0):
        try:
            check_passive(coarse, integrator.dt, steps, u0, integrator=integrator)
        except NotPassive as error:
            raise context.scene.error(field, f"{what}: {error}{fix}") from None


def stored_peak(history) -> float:
    e = history.energy
    stored = e["kinetic"] + e["strain"] if "kinetic" in e else e["stored"]
    return float(np.max(np.abs(stored))) if len(stored) else 0.0


def check_energy(context: Context, field: str, what: str, row, history, fix: str, scale: dict) -> None:
    """The run's energy: its balance within round-off for the conservative integrators (DRIFT, times
    1e-6 (dt / limit)^2 beyond 1000 limits: the round-off of M + dt^2 K / 4; else an error), within
    DRIFT_WARN for the dissipative Euler schemes (else a warning with its number), never non-finite;
    and a coarse model's peak stored energy at most ENERGY_RATIO times level 0's (`scale["peak0"]`)."""
    integrator = context.plan.dynamics["integrator"]
    drift = row.energy_drift
    tolerance = DRIFT * max(1.0, 1e-6 * scale["ratio"] ** 2)
    if not np.isfinite(drift) or (integrator in CONSERVATIVE and drift > tolerance):
        raise context.scene.error(field, f"{what}: the energy balance drifted by {drift:.3g} of the stored energy "
                                         f"(the model's energy grows: not passive){fix}")
    peak, peak0 = stored_peak(history), scale.get("peak0")
    if peak0 and not peak <= ENERGY_RATIO * peak0:
        raise context.scene.error(field, f"{what}: its stored energy peaked at {peak / peak0:.3g} x level 0's (more "
                                         f"than {ENERGY_RATIO:.0e} x: its response grows without bound, not "
                                         f"passive){fix}")
    if drift > DRIFT_WARN:
        context.warn(f"{field}: {what}: the energy balance of {integrator} drifted by {drift:.3g} of the stored "
                     f"energy (the scheme's own numerical dissipation); a smaller dt (dt_fraction) reduces it")


def zero_response(context: Context, free: np.ndarray, times: np.ndarray) -> str:
    """Why level 0 does not move: each driver's or initial field's amplitude, direction or function
    zero over the run's `times`, or a load's region held by displacement conditions."""
    causes = []
    for j, entry, _ in dynamics_model.initial_fields(context.scene, context.model):
        field = f"dynamics.initial[{j}]"
        causes.append(f"{field}.amplitude is 0" if entry.get("amplitude", 1.0) == 0 else
                      f"{field}.direction is zero" if not any(entry["direction"]) else
                      f"{field}: its {entry['field']} is zero on the free DOFs")
    for kind, j, entry, nodes in drivers(context.scene, context.model):
        field, dof = f"dynamics.{kind}[{j}]", context.model.dof
        if entry.get("amplitude", 1.0) == 0:
            causes.append(f"{field}.amplitude is 0")
        elif not any(entry["direction"]):
            causes.append(f"{field}.direction is zero")
        elif kind == "load" and not np.isin((dof * nodes[:, None] + np.arange(dof)).ravel(), free).any():
            causes.append(f"{field}.region: every DOF of its {len(nodes)} nodes is held by a [[boundary]] "
                          f"displacement (a load on a clamped region does no work)")
        elif not np.any([dynamics_model.time_function(entry)(t) for t in times]):
            causes.append(f"{field}.function: the {entry['function']} is zero at every step of the run")
        else:
            causes.append(f"{field}: its forces cancel on the free DOFs")
    return "; ".join(causes)


def run_dynamics(context: Context) -> None:
    from peri_cg.dynamics import approximations as ap
    from peri_cg.dynamics import cutoff, integrators
    from peri_cg.dynamics import kernels as kr
    from peri_cg.dynamics.integrators import History
    from peri_cg.dynamics.study import Runner

    settings, hierarchy = context.plan.dynamics, context.hierarchy
    system, free, load = level0_system(context)
    initial = dynamics_model.initial_state(context.scene, context.model, free)
    dt, steps, short, limit, rule = step_and_count(context, system)
    integrator = integrators.make(settings["integrator"], dt)
    pace = dict(step=settings.get("step", "own"), fraction=dt / limit, initial=initial, mass=system.M)
    runner = Runner(integrator, load, steps, short, level=0, **pace)
    rows = [runner.level0(system, np.arange(system.n))]
    scale = {"ratio": dt / limit}
    check_energy(context, "dynamics", "level 0", rows[0], runner.last, "; check the units and dt", scale)
    scale["peak0"] = stored_peak(runner.last)
    reference = runner.reference
    if not np.any(reference.observed):
        cause = zero_response(context, free, reference.times)
        context.warn(f"{context.scene.source}: dynamics: the level-0 response is zero at every step, so every "
                     f"model's error is undefined (null in the rows): {cause}; drive a free region with a non-zero "
                     f"load")
    series = [("level 0", 0, np.arange(system.n), runner.last)]
    spectra: dict = {}
    cases = []  # which case each level is in: the load's spectrum against the level's cut-off (issue 22)
    for m in sorted({m for spec in settings["models"] for m in spec["levels"]}):
        dense_T = ap.level_needs_static_modes(settings["models"], m)   # else T applied by solves
        s = kr.level_split(hierarchy, m, system, free, static_modes=dense_T)
        if integrator.order == 2 and np.any(reference.observed) and drivers(context.scene, context.model):
            cases.append(cutoff.classify(load.function, reference.times, s, m))
            context.notes.append(f"dynamics, level {m}: {cases[-1].sentence()}")
        level_runner = Runner(integrator, load, steps, short, level=m, seconds_per_time0=rows[0].seconds_per_time,
                              work_per_time0=runner.work_per_time0,
                              reference=History(reference.times, reference.observed[:, s.coarse]), **pace)
        for spec in (spec for spec in settings["models"] if m in spec["levels"]):
            spec = dict(spec, passivity_steps=settings.get("passivity_steps", 2000))
            build, shared = builder(field_error(context), s, m, spec, dt, steps, load, spectra, hierarchy, free)
            built = []
            row = level_runner.coarse(lambda: built.append(build()) or built[-1], shared=shared)
            history = level_runner.last
            check_model(context, spec, row, built[-1], level_runner.integrator_of, history,
                        dict(scale, ratio=row.dt / limit))
            if spec["approximation"] == "exact" and not exact_level(hierarchy, m):
                context.warn(approximate_exact(context, spec, m, row))
            rows.append(row)
            series.append((f"{row.method} ({row.parameter}) level {m}", m, s.coarse, history))
    shared = {label: seconds for label, (_, seconds) in spectra.items()}
    context.dynamics = {"integrator": settings["integrator"], "dt": dt, "steps": steps, "end_time": steps * dt,
                        "step": pace["step"], "dt_fraction": pace["fraction"], "shared_setup_seconds": shared,
                        "initial": [entry["field"] for entry in settings.get("initial", [])],
                        "short_window_steps": short, "limit": limit, "limit_rule": rule,
                        "stable_at_any_step": settings["integrator"] not in EXPLICIT,
                        "free_dofs": int(system.n), "rows": [r.as_dict() for r in rows],
                        "cases": [case.as_dict() for case in cases]}
    write_outputs(context, series, free, history_nodes(context.scene, context.model))


def approximate_exact(context: Context, spec: dict, m: int, row) -> str:
    """The warning of an 'exact' model on a level that is not: its static part is the level's K^m."""
    hierarchy = context.hierarchy
    bound = float(hierarchy[m].stats.get("error_bound", float("nan")) or 0.0)
    return (f"{context.scene.source}: dynamics.model[{spec['index']}]: approximation 'exact' on level {m} is exact "
            f"only for the exact method: this level's K^m is {hierarchy.method.name!r}'s, with a relative static "
            f"error bound (error_bound) of {bound:.2e}, so the model (reported as {row.method!r}) is approximate (error_long "
            f"{row.error_long:.2e}); use coarsening.method = 'exact' for an exact coarse model")


DYNAMICS = Stage("dynamics", run_dynamics, wanted=lambda plan: getattr(plan, "dynamics", None) is not None,
                 needs=("model", "hierarchy"), writes=("dynamics", "files"),
                 errors=(Remap(InputError, "dynamics"),))
