"""Stages "solve level m" (one per level) and invariance (every solved level against level 0)."""
from __future__ import annotations

import numpy as np

from peri_cg.app.stages.base import Context, Remap, Stage
from peri_cg.errors import InputError, NumericalError


def run_solve(context: Context, m: int) -> None:
    from peri_cg.solvers.problem import solve

    s = solve(context.hierarchy[m], context.model.problem, context.comm)
    if not (np.isfinite(s.u).all() and all(np.isfinite(f).all() for f in s.forces.values())):
        raise NumericalError(f"level {m}: the solve gave non-finite displacements or forces (NaN or inf); likely "
                             f"cause: moduli, loads or coordinates so large or small that K^{m} or its solve "
                             f"overflows; rescale the units (e.g. GPa and mm) so they are nearer 1")
    context.solutions[m] = s
    if not np.any(s.u) and zero_load(context.model.problem, context.hierarchy[m]):
        note = ("zero load: every force and prescribed displacement of the scene is zero, so the solution is exactly "
                "zero on every level solved (u = 0, end forces 0); give a load or a non-zero displacement")
        if note not in context.notes:
            context.notes.append(note)
    context.found[m].update(solve_seconds=s.seconds, factor_seconds=s.factor_seconds, load_seconds=s.load_seconds,
                            factor_entries=s.factor_entries, end_forces={k: v.tolist() for k, v in s.forces.items()},
                            max_abs_displacement=float(np.abs(s.u).max()))


def zero_load(problem, level) -> bool:
    """Are the load vector and every prescribed value of the problem exactly zero on this level?"""
    return not np.any(problem.load(level)) and not np.any(problem.constraints(level)[1])


def reference_condition(solutions: dict) -> str:
    """The boundary whose force scales the force differences: the largest force at level 0."""
    forces = solutions[0].forces
    return max(forces, key=lambda name: np.linalg.norm(forces[name]))


def run_invariance(context: Context) -> None:
    from peri_cg.studies.invariance import compare

    plan, solutions = context.plan, context.solutions
    from peri_cg.studies.invariance import ROUNDOFF_FORCE, force_scale

    pulled = reference_condition(solutions)
    reference, gross = force_scale(context.hierarchy[0], solutions[0], context.model.problem, pulled)
    scale = None
    if reference <= ROUNDOFF_FORCE * gross and gross > 0:
        scale = gross
        context.notes.append(f"the end forces are round-off ({reference:.1e} for '{pulled}', against the gross force "
                             f"{gross:.1e} of ||K^0|| max|u|): the loads do no work on the body (a rigid motion); the "
                             f"levels' force differences are measured against that gross force")
    for r in compare([solutions[m] for m in plan.solve_levels], context.hierarchy, pulled, scale):
        context.found[r.level].update(max_rel_displacement_diff=r.max_rel_displacement_diff,
                                      rel_end_force_diff=r.rel_end_force_diff)
        worst = max(r.max_rel_displacement_diff, r.rel_end_force_diff)
        if not np.isfinite([r.max_rel_displacement_diff, r.rel_end_force_diff]).all():
            raise NumericalError(f"level {r.level}: its difference to level 0 is non-finite (NaN or inf): the "
                                 f"forces or displacements are near the limits of float64; rescale the units (e.g. "
                                 f"GPa and mm) so that moduli and loads are nearer 1")
        judge_difference(context, r, worst)


# A level-0 stiffness contrast from which a round-off warning names it (1e6: 1e-10 of the soft part is
# 1e-16 of the stiff one, the tolerance's default against machine epsilon).
ROUNDOFF_CONTRAST = 1e6


def judge_difference(context: Context, r, worst: float) -> None:
    """A level's difference to level 0 against what its method bounds. An exact level (error
    bound 0) is held to the invariance tolerance: above it the cause is round-off. An approximate
    level is held to its own end-force error estimate (the method's `work_error_bound` at its
    solution; the localized method's is an upper estimate, coarsening/localized.py): within it, a
    note names the approximation and both numbers; above it, a warning (an estimate that does not
    hold is a defect to report). Its displacements differ by the approximation of
    the transfer too, which the note says when they are the larger."""
    plan, level = context.plan, context.hierarchy[r.level]
    bound = float(level.stats.get("error_bound", 0.0) or 0.0)
    if r.level == 0 or bound == 0.0:
        if worst > plan.tolerance:
            diagonal = np.abs(context.hierarchy[0].operator.diagonal())
            contrast = diagonal.max() / diagonal.min() if diagonal.min() > 0 else np.inf
            why = (f"; K^0's stiffness contrast (largest over smallest diagonal entry) is {contrast:.1e}, so its "
                   f"condition number is at least that" if contrast >= ROUNDOFF_CONTRAST else "")
            context.warn(f"level {r.level} differs from level 0 by {worst:.2e}, above the invariance tolerance "
                         f"{plan.tolerance:.0e}: round-off in this level's operator or solve{why} (see "
                         f"outputs.stability for its condition number)")
        return
    u = context.solutions[r.level].u.ravel()
    estimate = float(context.hierarchy.method.work_error_bound(context.hierarchy, r.level, u))
    context.found[r.level]["end_force_error_estimate"] = estimate
    if not np.isfinite(estimate):
        context.notes.append(f"level {r.level}: an approximation ({context.hierarchy.method.describe()}) without an "
                             f"error estimate; it differs from level 0 by {worst:.2e}")
    # Above its estimate and above the round-off an exact level is allowed (an estimate at round-off,
    # 2e-14, against a measured 9e-14 is not a failed bound).
    elif r.rel_end_force_diff > max(estimate, plan.tolerance) and getattr(context.hierarchy.method, "ESTIMATE", None):
        method = context.hierarchy.method
        context.warn(f"level {r.level}: its end force differs from level 0 by {r.rel_end_force_diff:.2e}, above the "
                     f"estimate {estimate:.2e} of {method.describe()} ({method.ESTIMATE}): the approximation of the "
                     f"{method.name} method, not round-off; a smaller coarsening.tolerance reduces it")
    elif r.rel_end_force_diff > max(estimate, plan.tolerance):
        context.warn(f"level {r.level}: its end force differs from level 0 by {r.rel_end_force_diff:.2e}, above the "
                     f"estimated approximation error {estimate:.2e} of its method "
                     f"({context.hierarchy.method.describe()}): the bound failed; please report this scene")
    elif worst > plan.tolerance:
        which = ("end force" if r.rel_end_force_diff >= r.max_rel_displacement_diff
                 else "displacements (the approximate transfer)")
        within = (f"the estimated approximation error {estimate:.2e}" if r.rel_end_force_diff <= estimate
                  else f"the invariance tolerance {plan.tolerance:.0e}")
        context.notes.append(f"level {r.level}: differs from level 0 by {worst:.2e} in its {which}: the approximation "
                             f"of {context.hierarchy.method.describe()}, not round-off; its end force is within "
                             f"{within}")


# An InputError of a solve: e.g. a piece that no displacement condition holds.
SOLVE = Stage("solve level {m}", run_solve, per_level=True, wanted=lambda plan, m: m in plan.solve_levels,
              needs=("model", "hierarchy"), provides=("solutions",), writes=("levels",),
              errors=(Remap(InputError, "boundary"),))
INVARIANCE = Stage("invariance", run_invariance, wanted=lambda plan: plan.invariance,
                   needs=("hierarchy", "solutions"), writes=("levels", "invariance", "warnings"))
