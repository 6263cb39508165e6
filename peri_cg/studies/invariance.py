"""Invariance across levels: solve the same problem on every level and measure it against level 0.

`run_levels` coarsens a body and solves on every level (what `benchmarks/composite_bar_crack.py` and
`benchmarks/verify_invariance.py` call); `compare` turns the solutions into one `LevelResult` a
level, with its size, build and solve seconds, the forces of every boundary condition and the
differences to level 0 (u^m on level m's nodes, u^0 on all level-0 nodes, F_c the force of
condition c, "ref" the reference condition, usually the pulled end):

    max_rel_displacement_diff = max over level m's nodes |u^m - u^0| / max |u^0|
    rel_end_force_diff        = max over conditions c ||F_c^m - F_c^0|| / ||F_ref^0||
    invariance_error          = the larger of the two: one number a level

The measures are plain functions, so that other studies (errors against a reference solution,
against run time) measure the same way.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from peri_cg.coarsening.hierarchy import Hierarchy, coarsen
from peri_cg.solvers.problem import Problem, Solution, solve


@dataclasses.dataclass
class LevelResult:
    level: int
    nodes: int
    dofs: int
    nonzeros: int
    build_seconds: float
    solve_seconds: float
    forces: dict
    max_rel_displacement_diff: float = float("nan")
    rel_end_force_diff: float = float("nan")


def ratio(difference: float, scale: float) -> float:
    """difference / scale, with 0 / 0 = 0 (a zero solution equals a zero solution) and x / 0 = inf."""
    if scale == 0.0:
        return 0.0 if difference == 0.0 else float("inf")
    return float(difference / scale)


def relative_difference(a: np.ndarray, b: np.ndarray, scale: float) -> float:
    """max |a - b| / scale (`ratio`: 0 when both are zero)."""
    return ratio(float(np.abs(a - b).max()) if np.size(a) else 0.0, scale)


def displacement_difference(u: np.ndarray, nodes: np.ndarray, u0: np.ndarray) -> float:
    """max |u - u0[nodes]| / max |u0|: a level's field u (on its level-0 node ids `nodes`) against
    a field u0 on all level-0 nodes (the level-0 solution, or a reference solution)."""
    return relative_difference(u, u0[nodes], np.abs(u0).max())


def force_difference(forces: dict, forces0: dict, reference_force: str, scale: float | None = None) -> float:
    """max over conditions ||F^m - F^0|| / ||F^0 of `reference_force`|| (dicts name -> force), or
    over `scale` when given (the forces a zero-work load leaves are round-off: see `force_scale`)."""
    worst = max(np.linalg.norm(forces[name] - forces0[name]) for name in forces0)
    return ratio(float(worst), float(np.linalg.norm(forces0[reference_force]) if scale is None else scale))


# A reference force below this share of `force_scale`'s gross force is round-off, not a reaction.
ROUNDOFF_FORCE = 1e-10


def force_scale(level0, solution0, problem: Problem, reference_force: str) -> tuple[float, float]:
    """(the norm of the reference condition's force at level 0, the gross force ||K^0||_inf max|u^0|
    times its node count): a force far below the gross one (ROUNDOFF_FORCE) is the round-off of
    terms that cancel, as under a rigid motion or a zero load, and differences are measured
    against the gross force instead."""
    nodes = next(np.atleast_1d(c.nodes) for c in problem.conditions if c.name == reference_force)
    gross = level0.operator.norm_inf() * float(np.abs(solution0.u).max()) * len(nodes)
    return float(np.linalg.norm(solution0.forces[reference_force])), float(gross)


def invariance_error(result: LevelResult) -> float:
    """max(max_rel_displacement_diff, rel_end_force_diff) of one level."""
    return max(result.max_rel_displacement_diff, result.rel_end_force_diff)


def compare(solutions: list[Solution], hierarchy: Hierarchy, reference_force: str,
            force_scale: float | None = None) -> list[LevelResult]:
    """Per-level records; differences are taken against the level-0 solution (solutions[0]), the
    forces' relative to `force_scale` when given (default: the reference condition's force)."""
    first = solutions[0]
    out = []
    for s in solutions:
        lev = hierarchy[s.level]
        out.append(LevelResult(s.level, lev.n_nodes, lev.n_dofs, lev.nonzeros, lev.seconds, s.seconds,
                               {k: v.tolist() for k, v in s.forces.items()},
                               displacement_difference(s.u, lev.nodes, first.u),
                               force_difference(s.forces, first.forces, reference_force, force_scale)))
    return out


def run_levels(body, K0, dof: int, problem: Problem, levels: int, keep=(), comm=None,
               **options) -> tuple[Hierarchy, list[Solution]]:
    """Build the exact hierarchy (keeping the boundary nodes and `keep`; `options` the exact
    method's, e.g. schur_from="previous_level") and solve on every level (distributed over `comm`,
    default PETSc.COMM_WORLD)."""
    from petsc4py import PETSc

    comm = comm or PETSc.COMM_WORLD
    keep = np.union1d(problem.nodes_to_keep(), np.asarray(keep, dtype=np.int64))
    hierarchy = coarsen(body, K0, dof, levels, keep, **options)
    solutions = [solve(hierarchy[m], problem, comm) for m in range(levels + 1)]
    return hierarchy, solutions


def table(results: list[LevelResult], force_name: str) -> str:
    lines = [f"{'level':>5} {'nodes':>7} {'DOFs':>7} {'build s':>8} {'solve s':>8} "
             f"{'end force x':>13} {'max rel du':>11} {'rel dF':>10}"]
    for r in results:
        lines.append(f"{r.level:>5} {r.nodes:>7} {r.dofs:>7} {r.build_seconds:>8.3f} {r.solve_seconds:>8.3f} "
                     f"{r.forces[force_name][0]:>13.6e} {r.max_rel_displacement_diff:>11.2e} "
                     f"{r.rel_end_force_diff:>10.2e}")
    return "\n".join(lines)
