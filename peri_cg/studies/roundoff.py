"""Round-off across levels: how the error of a coarse level grows with the number of levels and the contrast.

A 40 x 40 plate (h = 0.025, delta = 3.015 h, bond-based plane stress, thickness 10 h), left two node
columns clamped, right two pulled by 1e-3 of the length, with a stiff disc (radius 0.2 of the side,
at the centre: held only through the soft matrix) or a stiff layer (0.4 <= y <= 0.6, end to end)
at contrast 1e3, 1e6, 1e9. Levels 1..5 with both settings of the exact method's `schur_from`
("level_0": every K^m from the sparse K^0 by one MUMPS factorization; "previous_level": K^m from
the dense K^{m-1}), solved with solvers.problem.solve with and without its symmetric diagonal scaling of
the dense levels (`scaling`) and with 0 or 1 step of iterative refinement (CONFIGS). Measured
per level m, with u_exact the exact solution of the stored level-0 equations
(solvers.reference.reference_solution) and every difference relative to max |u_exact|:

* invariance: invariance_error against level 0 (studies.invariance.compare);
* error: max |u^m - u_exact| on level m's nodes; level m's exact answer is u_exact on its
  nodes, so this is the true error of level m;
* its operator part: the exact solution of the *computed* K^m against u_exact -- what the Schur
  complement's round-off alone costs;
* the soft-region difference between the two (max over soft nodes |u_level_0 - u_previous_level| /
  max |u_exact| there) and the scaled condition number of the constrained level (stability).

`run()` returns every number (a dict, JSON-ready); `markdown(data)` the tables of
docs/stability.md. PETSc and SLEPc must be initialized first; importing initializes nothing.
"""
from __future__ import annotations

import math
import time

import numpy as np

import peri_cg as pc
from peri_cg.coarsening.exact import SCHUR_FROM
from peri_cg.coarsening.hierarchy import coarsen
from peri_cg.examples import bb, block
from peri_cg.solvers import stability
from peri_cg.solvers.problem import solve
from peri_cg.solvers.reference import reference_solution
from peri_cg.studies.invariance import compare, displacement_difference, invariance_error, relative_difference

N, H, LEVELS = 40, 0.025, 5
CONTRASTS = (1e3, 1e6, 1e9)
EPS = np.finfo(float).eps
# The solve options compared: (name, scaling, refinement steps). The first is solve's default.
CONFIGS = [("scaled", True, 1), ("scaled", True, 0), ("unscaled", False, 1), ("unscaled", False, 0)]
DEFAULT = "scaled, refinement 1"


def disc(points):   # unit square coordinates
    return np.sum((points - 0.5) ** 2, axis=1) <= 0.2**2


def band(points):
    return (points[:, 1] >= 0.4) & (points[:, 1] <= 0.6)


GEOMETRIES = {"inclusion": disc, "layer": band}


def config_name(name: str, refinement: int) -> str:
    return f"{name}, refinement {refinement}"


def measure_case(geometry: str, contrast: float, log=print) -> dict:
    """Every measure of one plate (geometry in GEOMETRIES) at one contrast, both settings of schur_from."""
    from petsc4py import PETSc

    t0 = time.perf_counter()
    s = block((N, N), h=H, laws=bb(contrast), region=GEOMETRIES[geometry])
    body, problem = s.body, s.problem
    soft = body.material == 0
    K0 = pc.stiffness(body, s.bonds, s.materials)
    keep = problem.nodes_to_keep()
    out = {"geometry": geometry, "contrast": contrast, "dofs": body.n_nodes * 2, "schur_from": {}}
    hier = {source: coarsen(body, K0, 2, LEVELS, keep, schur_from=source) for source in SCHUR_FROM}
    reference = reference_solution(hier["level_0"][0], problem)
    assert reference.u is not None, reference.reason
    exact0 = reference.u
    default_solutions = {}
    for source, h in hier.items():
        rec = {"invariance": {}, "error": {}}
        for name, scaling, refinement in CONFIGS:
            key = config_name(name, refinement)
            sols = [solve(h[m], problem, PETSc.COMM_SELF, refinement_steps=refinement, scaling=scaling)
                    for m in range(LEVELS + 1)]
            rec["invariance"][key] = [invariance_error(r) for r in compare(sols, h, "right")]
            rec["error"][key] = [displacement_difference(x.u, h[x.level].nodes, exact0) for x in sols]
            if key == DEFAULT:
                default_solutions[source] = sols
        rec["operator"] = [_operator_error(h[m], problem, exact0) for m in range(LEVELS + 1)]
        out["schur_from"][source] = rec
    level0, previous = default_solutions["level_0"], default_solutions["previous_level"]
    out["soft_difference"] = [
        relative_difference(level0[m].u[soft[hier["level_0"][m].nodes]],
                            previous[m].u[soft[hier["previous_level"][m].nodes]], np.abs(exact0[soft]).max())
        for m in range(LEVELS + 1)]
    out["cond"] = [_condition(hier["level_0"][m], body.points, problem) for m in range(LEVELS + 1)]
    out["seconds"] = time.perf_counter() - t0
    errors = {s: " ".join(f"{x:.1e}" for x in out["schur_from"][s]["error"][DEFAULT]) for s in SCHUR_FROM}
    log(f"{geometry:<9} {contrast:.0e}: error vs exact L0..{LEVELS} level_0 {errors['level_0']} | "
        f"previous_level {errors['previous_level']}  ({out['seconds']:.0f} s)")
    return out


def _operator_error(level, problem, exact0) -> float:
    """The exact solution of the computed K^m against u_exact (NaN without a reference)."""
    exact_m = reference_solution(level, problem).u
    return displacement_difference(exact_m, level.nodes, exact0) if exact_m is not None else float("nan")


def _condition(level, points, problem) -> float:
    """The scaled condition number of the constrained level (lambda_max / lambda_min if not given)."""
    from petsc4py import PETSc

    fixed, _ = problem.constraints(level)
    spec = stability.level_spectrum(level, points, fixed, None, PETSc.COMM_WORLD)
    cond = spec.condition_constrained
    if cond is not None and math.isfinite(cond):
        return cond
    return spec.lambda_max_scaled / spec.lambda_min_scaled if spec.lambda_min_scaled else float("inf")


def run(log=print) -> dict:
    """Every geometry at every contrast: {"cases": [measure_case ...], "summary": summary(...)}."""
    results = [measure_case(g, c, log) for g in GEOMETRIES for c in CONTRASTS]
    return {"cases": results, "summary": summary(results)}


def summary(results: list[dict]) -> dict:
    """Growth with contrast (error / (contrast eps)) and per level (geometric mean factor L1 -> L5)."""
    out = {}
    for r in results:
        for source in SCHUR_FROM:
            err = r["schur_from"][source]["error"][DEFAULT]
            op = r["schur_from"][source]["operator"]
            coarse = err[1:]
            out[f"{r['geometry']} {r['contrast']:.0e} {source}"] = {
                "worst_error": max(err), "worst_over_contrast_eps": max(err) / (r["contrast"] * EPS),
                "level0_error": err[0], "worst_operator": max(op[1:]),
                "per_level_factor": (coarse[-1] / coarse[0]) ** (1 / (len(coarse) - 1)) if coarse[0] > 0 else None,
                "worst_invariance": max(r["schur_from"][source]["invariance"][DEFAULT][1:])}
    return out


def _row(values, fmt="{:.1e}"):
    return " | ".join(fmt.format(v) if v is not None and not (isinstance(v, float) and math.isnan(v)) else "-"
                      for v in values)


def markdown(data: dict) -> str:
    """The tables A-D of docs/stability.md from run()'s data."""
    levels = " | ".join(f"L{m}" for m in range(LEVELS + 1))
    coarse = " | ".join(f"L{m}" for m in range(1, LEVELS + 1))
    lines = ["Command: `.venv/bin/python benchmarks/roundoff_study.py` (also run by the stress suite). "
             f"Plate {N} x {N}, h = {H}, δ = 3.015 h; solve = peri_cg.solvers.problem.solve as shipped (scaled "
             "dense solves, 1 refinement step) unless stated.", "",
             "**A. Invariance error against level 0** (what `compare` / the pipeline's invariance stage sees):", "",
             f"| body | contrast | Schur from | {coarse} |", "|" + "---|" * (3 + LEVELS)]
    for r in data["cases"]:
        for source in SCHUR_FROM:
            lines.append(f"| {r['geometry']} | {r['contrast']:.0e} | {source} | "
                         f"{_row(r['schur_from'][source]['invariance'][DEFAULT][1:])} |")
    lines += ["", "**B. True error against the exact solution of the stored level-0 equations** "
              "(total / operator part = exact solve of the computed K^m), and the scaled condition number "
              "of the constrained level:", "",
              f"| body | contrast | Schur from | {levels} |", "|" + "---|" * (4 + LEVELS)]
    for r in data["cases"]:
        for source in SCHUR_FROM:
            rr = r["schur_from"][source]
            cells = " | ".join(f"{e:.1e} / {o:.1e}" if m else f"{e:.1e}"
                               for m, (e, o) in enumerate(zip(rr["error"][DEFAULT], rr["operator"])))
            lines.append(f"| {r['geometry']} | {r['contrast']:.0e} | {source} | {cells} |")
        lines.append(f"| {r['geometry']} | {r['contrast']:.0e} | cond (scaled) | {_row(r['cond'])} |")
        lines.append(f"| {r['geometry']} | {r['contrast']:.0e} | soft region, level_0 − previous_level | "
                     f"{_row(r['soft_difference'])} |")
    lines += ["", "**C. What the solve options change** (worst true error over levels 0..5):", "",
              "| body | contrast | Schur from | " + " | ".join(config_name(n, rf) for n, _, rf in CONFIGS) + " |",
              "|" + "---|" * (3 + len(CONFIGS))]
    for r in data["cases"]:
        for source in SCHUR_FROM:
            rr = r["schur_from"][source]["error"]
            lines.append(f"| {r['geometry']} | {r['contrast']:.0e} | {source} | "
                         + _row([max(v) for v in rr.values()]) + " |")
    lines += ["", "**D. Growth** (scaled solve, 1 refinement step): worst true error / (contrast × eps), and "
              "the mean factor per level from L1 to L5:", "",
              "| body, contrast, Schur from | worst error | / (contrast eps) | operator part | per level |",
              "|---|---|---|---|---|"]
    for name, v in data["summary"].items():
        lines.append(f"| {name} | {v['worst_error']:.1e} | {v['worst_over_contrast_eps']:.2g} | "
                     f"{v['worst_operator']:.1e} | "
                     + (f"{v['per_level_factor']:.2f}" if v["per_level_factor"] else "-") + " |")
    return "\n".join(lines)
