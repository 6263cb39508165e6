"""Memory and time of a run's stages, estimated from the sizes before anything is spent.

`body_bytes(n, dim, horizon_over_spacing)` is checked before a grid body is allocated (a body too
large is refused from its node count alone; a family has at most the body's other nodes);
`estimates(plan, model, sizes, method)` gives the bytes and seconds of every stage the plan runs
from the level-0 nodes, bonds and DOFs, each level's DOFs and the coarsening method's own
`estimate` / `solve_estimate` (coarsening/base.py, sizing.py): model, assemble, coarsen and solve
levels, dynamics, stability, error_vs_runtime, the figures and files; `peak_bytes` and
`total_seconds` the run's; `guard` refuses a run whose memory does not fit MemAvailable
(/proc/meminfo), naming the first stage that does not fit, the field that asks for it and the
remedy. The numbers and the rates they assume: docs/sizing.md, and docs/performance.md for the
estimates against measurements (benchmarks/bench_estimates.py).
"""
from __future__ import annotations

import math

from peri_cg.app.file_estimates import (CSV_VALUE_SECONDS, DYNAMICS_FIGURE_SECONDS, FIGURE_SECONDS, VTU_SECONDS,
                                       output_estimates)
from peri_cg.app.newton_estimate import nonlinear_estimate
from peri_cg.errors import InputError

# Sustained rate of the dense and sparse kernels (MUMPS, LAPACK) the estimates' flops run at,
# calibrated on the demo (docs/sizing.md): the times are rough, within a small factor.
FLOPS_PER_SECOND = 1.0e10
# Bytes per bond of the model stage (pairs, lengths, weights, volumes: about 6 arrays of 8 bytes) and
# per node (points, volumes, materials, the neighbour search's tree).
BOND_BYTES, NODE_BYTES = 64, 120
# Resident memory of a run before its first stage (Python, numpy, PETSc, SLEPc, matplotlib loaded).
BASELINE_BYTES = 150 * 2**20
# Seconds of a run before its first stage (the interpreter, numpy, PETSc, SLEPc imported), and the
# fixed flops of a stage (its Python), measured on the shipped scenes (docs/performance.md).
START_SECONDS, STAGE_FLOPS = 2.0, 1.0e9
# The first dense LAPACK call of a run (numpy's OpenBLAS waking its threads): 0.05-0.6 s measured,
# the more the busier the machine (plate_hole_2d's first level solve, a 456-DOF Cholesky: 0.53 s).
FIRST_LAPACK_SECONDS = 0.2
# The share of MemAvailable a run may plan to use.
USABLE = 0.8


class ResourceError(InputError):
    """A run would not fit the machine: the message names the stage, the need and the remedy."""


def available_bytes() -> int | None:
    """MemAvailable of /proc/meminfo, in bytes (None where there is no /proc)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def bonds_per_node(dim: int, horizon_over_spacing: float, n_nodes: float | None = None) -> float:
    """Nodes within a horizon of delta = r h on a grid: the ball's volume in cells, at most the
    body's other nodes (`n_nodes`): a family cannot exceed the body."""
    r = max(float(horizon_over_spacing), 1.0)
    ball = {1: 2 * r, 2: math.pi * r * r, 3: 4.0 / 3.0 * math.pi * r**3}[dim]
    return ball if n_nodes is None else min(ball, max(float(n_nodes) - 1.0, 0.0))


def body_bytes(n_nodes: float, dim: int, horizon_over_spacing: float) -> float:
    return n_nodes * (NODE_BYTES + BOND_BYTES * bonds_per_node(dim, horizon_over_spacing, n_nodes))


def check_body(n_nodes: float, dim: int, horizon_over_spacing: float, field: str = "body") -> None:
    """ResourceError before allocating a body whose nodes and bonds alone exceed the free memory."""
    need, free = body_bytes(n_nodes, dim, horizon_over_spacing), available_bytes()
    if free is not None and need > USABLE * free:
        raise ResourceError(f"{n_nodes:.3g} nodes with their bonds need about {_size(need)}, more than the "
                            f"{_size(free)} of free memory; use a larger body.spacing or a smaller body.extent",
                            field=field)


def estimates(plan, model, sizes: list[int], method, n_bonds: int | None = None, K0=None) -> list[dict]:
    """[{stage, bytes, seconds}] of every stage the plan runs (all ranks together: on one machine
    they share its memory), from the level-0 nodes, bonds and DOFs, each level's DOFs and the
    coarsening method's own estimates; `n_bonds` default: the model's. [dynamics] needs the
    level-0 critical step: from `K0` (assembled here when not given, for its largest eigenvalue)."""
    dof, dim = model.dof, model.body.dim
    n_bonds = model.bonds.n_bonds if n_bonds is None else n_bonds
    n_nodes = model.body.n_nodes
    n0 = n_nodes * dof
    nonzeros0 = min((n_nodes + 2 * n_bonds) * dof * dof, float(n0) * n0)
    rows = [{"stage": "model", "bytes": body_bytes(n_nodes, dim, 0) + BOND_BYTES * n_bonds,
             "flops": STAGE_FLOPS + 1.0e4 * n_bonds},
            {"stage": "assemble", "bytes": 2 * 12.0 * nonzeros0, "flops": 3000.0 * n_bonds * dof * dof}]
    for m in plan.operator_levels:
        if m > 0:
            e = capped(method.estimate(n0, nonzeros0, sizes[m] * dof, dim), n0, nonzeros0, sizes[m] * dof)
            rows.append({"stage": f"coarsen level {m}", "bytes": float(e["bytes"]), "flops": float(e["flops"]),
                         "method": method.name})
    warm = False  # numpy's LAPACK (OpenBLAS) pays its first dense call once: threads and buffers
    for m in plan.solve_levels:
        n_m = sizes[m] * dof
        e = solve_cost(method, n0, nonzeros0, n_m, dim, m)
        first = m > 0 and not warm and level_nonzeros(method, n0, nonzeros0, n_m, dim) >= n_m * n_m
        warm = warm or first
        rows.append({"stage": f"solve level {m}", "bytes": e["bytes"],
                     "flops": e["flops"] + (FIRST_LAPACK_SECONDS * FLOPS_PER_SECOND if first else 0.0)})
    for row in rows:
        row["seconds"] = row.pop("flops") / FLOPS_PER_SECOND
    if plan.dynamics is not None:
        rows.append(dynamics_estimate(plan, model, sizes, nonzeros0, K0))
    if plan.damage is not None:
        rows.append(damage_estimate(plan.damage, rows[1], solve_cost(method, n0, nonzeros0, n0, dim, 0), n_nodes))
    if plan.nonlinear is not None:
        rows.append(nonlinear_estimate(plan.nonlinear, rows[1], solve_cost(method, n0, nonzeros0, n0, dim, 0),
                                       FLOPS_PER_SECOND, n0, dim))
    if plan.stability:
        rows.append(stability_estimate(method, n0, nonzeros0, [s * dof for s in sizes], dim))
    if plan.error_vs_runtime:
        rows.append(error_vs_runtime_estimate(n0, nonzeros0, [s * dof for s in sizes], dim))
    rows += output_estimates(plan, model, sizes)
    return rows


# Level-0 solves per increment the scene gives: rule "all" breaks every bond above s0 at once (3 and
# 5.4 measured on the shipped composite_bar_crack_growth and notched_plate_crack, which separate
# before their last increment), "largest" one bond per solve.
DAMAGE_SOLVES = {"all": 4.0, "largest": 12.0}


def damage_estimate(settings: dict, assemble: dict, level0: dict, n_nodes: int) -> dict:
    """The quasi-static crack at level 0 (app/stages/damage.py): per solve K^0 reassembled and
    factored again (the assemble stage and a level-0 solve), per frame the damage field written;
    an upper bound for solver "low_rank" and "coarse" (one factorization; 0.1-0.15 of it measured)."""
    solves = settings["increments"] * DAMAGE_SOLVES.get(settings.get("rule", "all"), 4.0)
    per_solve = assemble["seconds"] + level0["flops"] / FLOPS_PER_SECOND
    frames = settings["increments"] * (8.0 * n_nodes * 4 + 1e3)
    return {"stage": "damage", "bytes": assemble["bytes"] + level0["bytes"] + frames,
            "seconds": solves * per_solve + settings["increments"] * VTU_SECONDS + 3 * FIGURE_SECONDS,
            "field": "damage.increments"}


def capped(e: dict, n0: float, nonzeros0: float, n_m: float) -> dict:
    """A level's memory within what the body allows: no operator or transfer denser than dense
    (n_m^2 + n0 n_m entries, twice for the build's copies), no patch larger than the body (a sparse
    factor of K^0, fill 8, for each of at most n_m / d groups)."""
    dense = 8.0 * (n_m * n_m + n0 * n_m) * 2 + 8.0 * n_m * n_m
    patches = max(n_m / 3.0, 1.0) * 12.0 * 8.0 * nonzeros0
    return {"bytes": min(float(e["bytes"]), dense + patches), "flops": float(e["flops"])}


def solve_cost(method, n0: float, nonzeros0: float, n_m: float, dim: int, m: int) -> dict:
    """Bytes and flops of one factored solve of level m (level 0: a sparse factorization, fill and
    work of nested dissection; a coarse level: as its method stores it)."""
    if m == 0:
        fill = 8.0 if dim <= 2 else 40.0
        return {"bytes": min(12.0 * nonzeros0 * fill, 8.0 * n0 * n0),
                "flops": min(2.1e4 * n0**1.25 if dim <= 2 else 150.0 * n0**2, n0**3 / 4.0 + 300.0 * n0 * n0)}
    e = method.solve_estimate(n0, nonzeros0, n_m, dim)
    return {"bytes": min(float(e["bytes"]), 8.0 * n_m * n_m * 2),
            "flops": min(float(e["flops"]), 2.0 * (n_m**3 / 8.0 + 300.0 * n_m * n_m))}


# --- the spectra (solvers/stability.py) -----------------------------------------------------------

# Per level: the largest eigenvalue of K^m, of the scaled and unscaled K_ff and of M^-1 K (Krylov-Schur,
# about MATVECS products each), the smallest of K^m, K_ff scaled and unscaled by shift and invert (a
# factorization each, about SOLVES solves in all).
SPECTRA_FACTORIZATIONS, SPECTRA_MATVECS, SPECTRA_SOLVES = 3, 400, 120
SPECTRA_LEVEL_FLOPS = 1.0e9  # the seven eigensolvers' set-up a level (0.1 s: 0.19-0.26 s for 3 small levels)


def stability_estimate(method, n0: float, nonzeros0: float, dofs: list[float], dim: int) -> dict:
    """The spectra of every level: three factorizations of it, SPECTRA_MATVECS products and
    SPECTRA_SOLVES solves; its memory: one factor and two copies of the level (K_ff and its scaled copy)."""
    flops, peak = 0.0, 0.0
    for m, n_m in enumerate(dofs):
        solve = solve_cost(method, n0, nonzeros0, n_m, dim, m)
        entries = nonzeros0 if m == 0 else level_nonzeros(method, n0, nonzeros0, n_m, dim)
        stored = 12.0 * entries
        # a dense level is factored by PETSc's dense LU inside SLEPc (2/3 n^3), not by Cholesky
        factor = 2.0 / 3.0 * n_m**3 if m > 0 and entries >= n_m * n_m else solve["flops"]
        flops += (SPECTRA_LEVEL_FLOPS + SPECTRA_FACTORIZATIONS * factor + SPECTRA_MATVECS * stored / 6.0
                  + SPECTRA_SOLVES * 2.0 * solve["bytes"] / 8.0)
        peak = max(peak, solve["bytes"] + 2 * stored)
    return {"stage": "stability", "bytes": peak, "seconds": flops / FLOPS_PER_SECOND}


def level_nonzeros(method, n0: float, nonzeros0: float, n_m: float, dim: int) -> float:
    """Stored entries of a level's operator (its method's `nonzeros_estimate`, dense otherwise)."""
    own = getattr(method, "nonzeros_estimate", None)
    return min(float(own(n0, nonzeros0, n_m, dim)) if own else n_m * n_m, n_m * n_m)


# --- error against run time (studies/error_runtime.py) --------------------------------------------

def error_vs_runtime_estimate(n0: float, nonzeros0: float, dofs: list[float], dim: int) -> dict:
    """Every variant of the stage (app/stages/study.py, the study's TOLERANCES) builds levels 1..M from level 0 and solves
    each: the sum of their estimates (the exact variant where its dense levels fit the study's
    limit); the memory of the largest variant's hierarchy with its largest solve, plus K^0's parts."""
    from peri_cg.coarsening.methods import make
    from peri_cg.studies import error_runtime

    seconds, peak = solve_cost(None, n0, nonzeros0, n0, dim, 0)["flops"] / FLOPS_PER_SECOND, 0.0
    for name, options in error_runtime.default_variants(radii=(), tolerances=error_runtime.TOLERANCES):
        if name == "exact" and max(dofs[1:], default=0) ** 2 * 8 > error_runtime.EXACT_MEMORY:
            continue
        variant, held, solves = make(name, **options), 0.0, 0.0
        for m in range(1, len(dofs)):
            e = capped(variant.estimate(n0, nonzeros0, dofs[m], dim), n0, nonzeros0, dofs[m])
            s = solve_cost(variant, n0, nonzeros0, dofs[m], dim, m)
            seconds += (e["flops"] + s["flops"]) / FLOPS_PER_SECOND
            held, solves = held + e["bytes"], max(solves, s["bytes"])
        peak = max(peak, held + solves)
    return {"stage": "error_vs_runtime", "bytes": peak + 2 * 12.0 * nonzeros0, "seconds": seconds}


# --- dynamics (app/stages/dynamics.py, dynamics/study.py) ------------------------------------------

# Seconds per step of a run: Python's fixed cost, the energy bookkeeping's, and the products (a sparse
# level 0; dense coarse models of n_s = retained + auxiliary DOFs, at DENSE_RATE flop/s), calibrated
# on bar_pulse_dynamics (docs/performance.md).
STEP_SECONDS, ENERGY_STEP_SECONDS, SPARSE_RATE, DENSE_RATE = 2.0e-5, 1.5e-5, 5.0e8, 1.0e9
# The models whose auxiliary DOFs are the floating block's (its modes or a memory of them).
FLOATING_AUX = ("exact", "damped_bath", "window", "exponential_sum", "sharp_cut")


def power_lambda_max(K, mass, iterations: int = 60) -> float:
    """lambda_max(M^-1 K) (lumped M), from below: a Rayleigh quotient after power iterations."""
    import numpy as np

    scale = 1.0 / np.sqrt(mass)
    v = np.random.default_rng(0).standard_normal(K.shape[0])
    value = 0.0
    for _ in range(iterations):
        v /= np.linalg.norm(v)
        w = scale * (K @ (scale * v))
        value = float(v @ w)
        v = w
    return value


def dynamics_steps(plan, model, K0=None) -> tuple[int, str]:
    """(steps of the run, the field that sets them): `steps`, or end_time / dt with dt from `dt` or
    dt_fraction times level 0's critical step (from a largest eigenvalue of M^-1 K^0)."""
    import numpy as np

    settings = plan.dynamics
    if settings.get("steps"):
        return int(settings["steps"]), "dynamics.steps"
    dt = settings.get("dt")
    field = "dynamics.dt" if dt is not None else "dynamics.dt_fraction"
    if dt is None:
        if K0 is None:
            from peri_cg.model.assembly import stiffness

            K0 = stiffness(model.body, model.bonds, model.materials, model.mixing)
        lam = power_lambda_max(K0, np.repeat(masses(model), model.dof))
        if not lam > 0 or not math.isfinite(lam):  # no stiffness to bound the step: the stage says why
            return 1, field
        limit = 2.0 / lam if settings["first_order"] else 2.0 / math.sqrt(lam)
        dt = settings["dt_fraction"] * limit
    return max(1, int(math.ceil(settings["end_time"] / dt - 1e-9))), field


def masses(model):
    """Level-0 nodal masses rho V (app/stages/model.py's nodal_masses)."""
    from peri_cg.model.assembly import node_constants

    return node_constants(model.body, model.materials, lambda law: law.density) * model.body.volumes


def dynamics_estimate(plan, model, sizes: list[int], nonzeros0: float, K0=None) -> dict:
    """Level 0 run 7 times (3 timed for the reference, 3 timed and 1 with energies for its row), each
    coarse model 4 times and its free-vibration check; the histories every series keeps (every step
    of its observed DOFs: all of level 0's, the retained ones of a level), the file outputs."""
    from peri_cg.dynamics.approximations import level_needs_static_modes, needs_static_modes

    settings, dof = plan.dynamics, model.dof
    steps, field = dynamics_steps(plan, model, K0)
    n0 = model.body.n_nodes * dof
    passive = 0 if settings["first_order"] else settings.get("passivity_steps", 2000)
    per_step0 = STEP_SECONDS + 2.0 * nonzeros0 / SPARSE_RATE
    seconds = steps * (7 * per_step0 + ENERGY_STEP_SECONDS)
    history = lambda n: (steps + 1.0) * 8.0 * n + 40.0 * steps  # noqa: E731  (observed, energies)
    held, largest, series, biggest = history(n0), 0.0, 1, None
    for m in sorted({m for spec in settings["models"] for m in spec["levels"]}):
        n_c = sizes[m] * dof
        n_f = max(n0 - n_c, 0)
        # the level's static modes T = -K_ff^-1 K_fc (kernels.split: SuperLU, one sparse solve of fill
        # about 8 per coarse DOF; 89 s measured for the 40k-DOF plate pair's level 3, 646 columns), or
        # without T (only Guyan lumped and lumped static on the level) a factorization and 3 solves
        dense_T = level_needs_static_modes(settings["models"], m)
        seconds += (n_c if dense_T else 3 + 10) * 4.0 * 8.0 * nonzeros0 / SPARSE_RATE
        if any(spec["approximation"] in FLOATING_AUX for spec in settings["models"] if m in spec["levels"]):
            seconds += 10.0 * n_f**3 / DENSE_RATE  # the floating block's modes, once per level
        for spec in (spec for spec in settings["models"] if m in spec["levels"]):
            name = spec["approximation"]
            knob = spec["parameter"] if isinstance(spec["parameter"], (int, float)) else 0
            aux = n_f if name in FLOATING_AUX else (int(knob) if name in ("craig_bampton", "block_krylov") else 0)
            n_s = n_c + min(aux, n_f)
            lumped = not needs_static_modes(name, spec["options"].get("mass"))   # a diagonal mass: one product
            per_step = STEP_SECONDS + (2.0 if lumped else 4.0) * n_s * n_s / DENSE_RATE
            seconds += ((4 * steps + passive) * per_step + steps * ENERGY_STEP_SECONDS
                        + (0.0 if lumped else 8.0 * n_s**3 / DENSE_RATE))
            held += history(n_c)
            model_bytes = ((1 if lumped else 3) * 8.0 * n_s * n_s + (8.0 * n_c * n_f if dense_T else 12.0 * 8.0 * nonzeros0)
                           + (3 * 8.0 * n_f * n_f if name in FLOATING_AUX else 0.0))
            if model_bytes > largest:
                largest, biggest = model_bytes, (spec["index"], name, m)
            series += 1
    watched = len(settings.get("history_nodes") or [0, 0]) * dof
    columns = series * (watched + 5)
    every = settings.get("output_every") or max(1, math.ceil(steps / 20))
    frames = min(steps // every + 2, 200)
    seconds += (3 * DYNAMICS_FIGURE_SECONDS + series * (frames * VTU_SECONDS + 0.05)
                + steps * columns * CSV_VALUE_SECONDS)
    # the run in progress holds its list of steps (an array each) besides the histories kept so far
    histories = held + (steps + 1.0) * (8.0 * n0 + 120.0) + steps * columns * 40.0
    row = {"stage": "dynamics", "bytes": histories + largest, "seconds": seconds, "steps": steps, "field": field}
    if biggest is not None and largest > histories:  # a dense coarse model, not the steps, is the memory
        row.update(field=f"dynamics.model[{biggest[0]}]", model=f"{biggest[1]!r} on level {biggest[2]}")
    return row


def guard(rows: list[dict]) -> None:
    """ResourceError naming the first stage at which the memory held so far exceeds the usable share of
    MemAvailable (the model, K^0 and the built levels are held for the whole run; the other stages'
    memory only during the stage), with the field that asks for it and the remedy."""
    free = available_bytes()
    if free is None:
        return
    held = 0.0
    for row in rows:
        need = held + row["bytes"]
        if need > USABLE * free:
            field, remedy = _remedy(row)
            raise ResourceError(f"{field}: stage {row['stage']!r} would need about {_size(need)} in all, more than "
                                f"the {_size(free)} of free memory; remedy: {remedy}", field=field)
        if held_for_the_run(row):
            held = need


def held_for_the_run(row: dict) -> bool:
    return row["stage"] in ("model", "assemble") or row["stage"].startswith("coarsen")


def _remedy(row: dict) -> tuple[str, str]:
    stage = row["stage"]
    if stage == "dynamics" and "model" in row:
        return row["field"], (f"the coarse model {row['model']} is dense on its retained and floating DOFs (with "
                              f"the floating block's modes); use a coarser level for it (fewer floating DOFs: a "
                              f"lower level), an approximation with fewer auxiliary DOFs (guyan, craig_bampton with "
                              f"a small parameter) or a larger spacing")
    if stage == "dynamics":
        field = row.get("field", "dynamics.steps")
        return field, (f"{row.get('steps', 0):.3g} time steps keep every step's displacements; set fewer "
                       f"dynamics.steps, a shorter dynamics.end_time or a larger dynamics.dt_fraction (e.g. 0.5)")
    if stage == "error_vs_runtime":
        return "outputs.error_vs_runtime", ("the study builds every method's levels on this body: drop "
                                            "outputs.error_vs_runtime, use fewer coarsening levels or a larger spacing")
    if stage == "stability":
        return "outputs.stability", "drop outputs.stability, use fewer coarsening levels or a larger spacing"
    if row.get("method", "exact") == "exact":
        return "coarsening", ("fewer coarsening levels or fewer solve levels, a coarser localized tolerance "
                              "(coarsening.tolerance), method = 'localized', or a larger spacing")
    return "coarsening", (f"fewer coarsening levels, or outputs.solve_levels with only the levels needed (each "
                          f"level asked for is built), a coarser coarsening.tolerance or a smaller coarsening.radius "
                          f"of the {row['method']} method, or a larger spacing")


def peak_bytes(rows: list[dict]) -> float:
    """The run's expected peak resident memory: the process's baseline (the interpreter, numpy,
    PETSc and SLEPc loaded) plus the largest of the memory held before a stage and that stage's."""
    held, peak = 0.0, 0.0
    for row in rows:
        peak = max(peak, held + row["bytes"])
        if held_for_the_run(row):
            held += row["bytes"]
    return BASELINE_BYTES + peak


def total_seconds(rows: list[dict]) -> float:
    """The run's expected wall time: its stages and the START_SECONDS before the first."""
    return START_SECONDS + sum(r["seconds"] for r in rows)


def format_estimates(rows: list[dict]) -> list[str]:
    """One line a stage, and the run's: its peak memory (`peak_bytes`, with the process's own) against
    the free memory, its seconds (`total_seconds`, with the start)."""
    return ([f"  {r['stage']:<18} about {_size(r['bytes']):>9}, {r['seconds']:.2g} s"
             + (f" ({r['steps']:,} time steps)" if "steps" in r else "") for r in rows]
            + [f"  {'(all stages)':<18} peak about {_size(peak_bytes(rows))} of {_size(available_bytes() or 0)} "
               f"free, {total_seconds(rows):.2g} s with the start"])


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} TB"
