"""Error against run time: every coarsening method and knob on one problem, measured against level 0.

`sweep` solves the problem on level 0 once (the reference), then for each (method, options)
variant builds levels 1..M and solves on each, and returns one `SweepRow` per variant and level:

    build_seconds              time to build the level's operator (from level 0: each level alone)
    solve_seconds              the level's static solve
    nonzeros, memory_bytes     of the level's operator
    rel_end_force_diff         max over conditions ||F^m - F^0|| / ||F_ref^0||
    max_rel_displacement_diff  max over the level's nodes |u^m - u^0| / max |u^0|
    error_bound                the method's certified bound on ||K^m - K*|| / ||K*|| (0: exact)
    force_bound                the method's bound on the relative error of the work of the solution, and
                               so of a one-component pull's end force (0 for exact; see `force_bound`)

The exact method is run only where its dense levels fit in `exact_memory` bytes; the rows say
which variants were skipped and why. Level 0 is the reference row (level 0, method "level 0").
Each row says whether it is on the Pareto front for one load (`pareto`); `recommendation` gives,
for 1 to 1000 loads and an end-force error asked for, the cheapest row that delivered it.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from peri_cg.coarsening.hierarchy import coarsen
from peri_cg.coarsening.selection import level_nodes
from peri_cg.errors import InputError
from peri_cg.solvers.problem import Problem, solve
from peri_cg.studies.invariance import displacement_difference, force_difference

TOLERANCES = (1e-2, 1e-4, 1e-6, 1e-8, 1e-10)
RADII = (1, 2, 3, 4, 6, 8)
IMPLICIT_TOLERANCES = (1e-4, 1e-7, 1e-10)
PROBING_TOLERANCES = (1e-4, 1e-6)
EXACT_MEMORY = 4 * 2**30


@dataclasses.dataclass
class SweepRow:
    method: str
    parameter: str
    level: int
    build_seconds: float
    solve_seconds: float
    nonzeros: int
    memory_bytes: int
    rel_end_force_diff: float
    max_rel_displacement_diff: float
    error_bound: float
    force_bound: float = 0.0
    dofs: int = 0
    skipped: str = ""
    factor_seconds: float = 0.0   # of solve_seconds: the factorization
    load_seconds: float = 0.0     # of solve_seconds: one load's solve with it
    pareto: bool = False          # on the front of (build + solve seconds, end-force error) for one load


def default_variants(radii=RADII, tolerances=TOLERANCES, implicit=IMPLICIT_TOLERANCES,
                     probing=PROBING_TOLERANCES) -> list[tuple[str, dict]]:
    """The exact method; localized at each radius and operator tolerance; probing at each loads
    tolerance; implicit. exact_when_dense off: each row the method's own level, not the exact
    one it would take on a small body (that is the exact row)."""
    return ([("exact", {})] + [("localized", {"radius": r}) for r in radii]
            + [("localized", {"operator_tolerance": t, "exact_when_dense": False}) for t in tolerances]
            + [("probing", {"tolerance": t, "exact_when_dense": False}) for t in probing]
            + [("implicit", {"tolerance": t}) for t in implicit])


def describe(options: dict) -> str:
    return ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in sorted(options.items())) or "-"


def sweep(body, K0, dof: int, problem: Problem, levels: int, comm, parts=None, keep=(), variants=None,
          exact_memory: float = EXACT_MEMORY, log=lambda *a: None) -> list[SweepRow]:
    """Rows of error against run time (see the module docstring)."""
    if levels < 1:
        raise InputError(f"error against run time compares coarse levels with level 0; give levels >= 1, got {levels}",
                         field="coarsening.levels")
    keep = np.union1d(problem.nodes_to_keep(), np.asarray(keep, dtype=np.int64))
    variants = default_variants() if variants is None else variants
    base = coarsen(body, K0, dof, 0, keep)
    reference = solve(base[0], problem, comm)
    names = list(reference.forces)
    pulled = max(names, key=lambda name: np.linalg.norm(reference.forces[name]))
    rows = [SweepRow("level 0", "-", 0, 0.0, reference.seconds, base[0].nonzeros, base[0].memory_bytes,
                     0.0, 0.0, 0.0, 0.0, base[0].n_dofs, factor_seconds=reference.factor_seconds,
                     load_seconds=reference.load_seconds)]
    sizes = [len(nodes) * dof for nodes, _ in level_nodes(body, levels, keep)]
    for method, options in variants:
        if method == "exact" and max(sizes[1:]) ** 2 * 8 > exact_memory:
            rows += [SweepRow(method, describe(options), m, 0.0, 0.0, 0, sizes[m] ** 2 * 8, float("nan"),
                              float("nan"), 0.0, 0.0, sizes[m], f"dense level needs {sizes[m] ** 2 * 8 / 2**30:.1f} GB")
                     for m in range(1, levels + 1)]
            continue
        hierarchy = coarsen(body, K0, dof, levels, keep, method, build=[], parts=parts, **options)
        hierarchy.load_solution = lambda level: solve(level, problem, comm).u.ravel()  # for a `tolerance`
        with hierarchy:
            for m in range(1, levels + 1):
                t0 = time.perf_counter()
                level = hierarchy[m]
                build = time.perf_counter() - t0
                s = solve(level, problem, comm)
                rows.append(SweepRow(method, describe(options), m, build, s.seconds, level.nonzeros,
                                     level.memory_bytes, force_difference(s.forces, reference.forces, pulled),
                                     displacement_difference(s.u, level.nodes, reference.u),
                                     float(level.stats.get("error_bound", 0.0)), force_bound(hierarchy, m, s.u),
                                     level.n_dofs, factor_seconds=s.factor_seconds, load_seconds=s.load_seconds))
                log(format_row(rows[-1]))
    for r, front in zip(rows, pareto_front(rows)):
        r.pareto = front
    return rows


def cost(r: SweepRow, loads: int) -> float:
    """Seconds to solve `loads` loads on the row's level: its build, one factorization, the loads."""
    return r.build_seconds + r.factor_seconds + loads * r.load_seconds


def pareto_front(rows: list[SweepRow], loads: int = 1) -> list[bool]:
    """Whether each row is on the front of (cost of `loads` loads, end-force error): no other row
    is as cheap and as accurate, and better in one."""
    live = [(cost(r, loads), r.rel_end_force_diff) if not r.skipped and np.isfinite(r.rel_end_force_diff) else None
            for r in rows]
    return [p is not None and not any(q is not None and q[0] <= p[0] and q[1] <= p[1] and q != p for q in live)
            for p in live]


LOADS = (1, 10, 100, 1000)
ERRORS = (1e-2, 1e-4, 1e-6)


def recommendation(rows: list[SweepRow], loads=LOADS, errors=ERRORS) -> list[dict]:
    """For each number of loads and end-force error asked for, the cheapest row that delivered it
    (level 0 delivers any), with its cost against level 0's: what to use, and why in numbers."""
    base = next(r for r in rows if r.method == "level 0")
    out = []
    for error in errors:
        for n in loads:
            fit = [r for r in rows if not r.skipped and r.rel_end_force_diff <= error]
            best = min(fit, key=lambda r: cost(r, n))
            out.append({"loads": n, "error": error, "method": best.method, "parameter": best.parameter,
                        "level": best.level, "seconds": cost(best, n), "level_0_seconds": cost(base, n),
                        "measured_error": best.rel_end_force_diff})
    return out


def recommendation_lines(recommended: list[dict]) -> list[str]:
    lines = ["| loads | error asked | use | its seconds (build + factorization + loads) | level 0's seconds | "
             "its measured error |", "|---:|---:|---|---:|---:|---:|"]
    for r in recommended:
        use = "level 0" if r["method"] == "level 0" else f"level {r['level']} of {r['method']} ({r['parameter']})"
        lines.append(f"| {r['loads']} | {r['error']:.0e} | {use} | {r['seconds']:.3g} | {r['level_0_seconds']:.3g} | "
                     f"{r['measured_error']:.1e} |")
    return lines


def force_bound(hierarchy, m: int, u: np.ndarray) -> float:
    """The method's bound on the relative error of the work of level m's solution u (and so of
    the end force of a pull along one component; `Coarsener.work_error_bound`): the work of the
    prescribed displacements g is the constrained energy g^T Sigma g, and 0 <= g^T (Sigma^m -
    Sigma*) g <= u*^T (K^m - K*) u* for the exact level's solution u* (the extension of g that
    minimizes the exact energy)."""
    return hierarchy.method.work_error_bound(hierarchy, m, u)


HEADER = ("| method | parameter | level | DOFs | build s | solve s | nonzeros | memory MB | rel dF | "
          "max rel du | error bound | force bound |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")


def format_row(r: SweepRow) -> str:
    if r.skipped:
        return f"| {r.method} | {r.parameter} | {r.level} | {r.dofs} | - | - | - | - | - | - | - | skipped: {r.skipped} |"
    return (f"| {r.method} | {r.parameter} | {r.level} | {r.dofs} | {r.build_seconds:.3f} | {r.solve_seconds:.3f} | "
            f"{r.nonzeros} | {r.memory_bytes / 2**20:.1f} | {r.rel_end_force_diff:.1e} | "
            f"{r.max_rel_displacement_diff:.1e} | {r.error_bound:.1e} | {r.force_bound:.1e} |")


def table(rows: list[SweepRow]) -> str:
    return "\n".join([HEADER] + [format_row(r) for r in rows])


def bound_misses(rows: list[SweepRow]) -> list[SweepRow]:
    """The rows whose measured end-force error exceeds their force bound: empty when every bound held."""
    return [r for r in rows if not r.skipped and r.method != "level 0" and r.rel_end_force_diff > max(
        r.force_bound, 1e-10)]
