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


def relative_difference(a: np.ndarray, b: np.ndarray, scale: float) -> float:
    """max |a - b| / scale."""
    return float(np.abs(a - b).max() / scale)


def displacement_difference(u: np.ndarray, nodes: np.ndarray, u0: np.ndarray) -> float:
    """max |u - u0[nodes]| / max |u0|: a level's field u (on its level-0 node ids `nodes`) against
    a field u0 on all level-0 nodes (the level-0 solution, or a reference solution)."""
    return relative_difference(u, u0[nodes], np.abs(u0).max())


def force_difference(forces: dict, forces0: dict, reference_force: str) -> float:
    """max over conditions ||F^m - F^0|| / ||F^0 of `reference_force`|| (dicts name -> force)."""
    worst = max(np.linalg.norm(forces[name] - forces0[name]) for name in forces0)
    return float(worst / np.linalg.norm(forces0[reference_force]))


def invariance_error(result: LevelResult) -> float:
    """max(max_rel_displacement_diff, rel_end_force_diff) of one level."""
    return max(result.max_rel_displacement_diff, result.rel_end_force_diff)


def compare(solutions: list[Solution], hierarchy: Hierarchy, reference_force: str) -> list[LevelResult]:
    """Per-level records; differences are taken against the level-0 solution (solutions[0])."""
    first = solutions[0]
    out = []
    for s in solutions:
        lev = hierarchy[s.level]
        out.append(LevelResult(s.level, lev.n_nodes, lev.n_dofs, lev.nonzeros, lev.seconds, s.seconds,
                               {k: v.tolist() for k, v in s.forces.items()},
                               displacement_difference(s.u, lev.nodes, first.u),
                               force_difference(s.forces, first.forces, reference_force)))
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
