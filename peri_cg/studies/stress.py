"""The stress suite's cases and runner: extreme bodies coarsened, solved on every level and checked.

Every case (`cases()`, the catalogue) is a small body of peri_cg.examples (`block`: a 1D bar, 2D
plate or 3D block on a grid) with its left end clamped and its right end pulled, optionally with a
stiff region (`layer`, `inclusion`, ...) of another law (`bb(contrast)`) or a crack (`ring_crack`,
`bar_crack`). `run_case` then

* coarsens it (coarsening.hierarchy.coarsen) and solves the same problem on every level
  (solvers.problem.solve), comparing each level with level 0 (studies.invariance.compare): the
  case's invariance is the largest invariance_error over levels 1..L;
* computes the SLEPc spectrum of every level (stability.level_spectrum, with the level's
  displacement conditions) and runs stability.check(..., tolerance=TOL, warn_only=True);
* as an independent referee, solves level 0 to working accuracy (solvers.reference) and
  measures every level against it: error_vs_exact[m] = max |u^m - u_exact| / max |u_exact|.

Warnings are those of stability.check (warn_only) and, as in the pipeline's "invariance" stage,
every level that differs from level 0 by more than TOL. Outcomes: "correct" (no warning, no
error), "warned", or "refused: <reason>" (an InputError / SingularBlock / StabilityError / solver
error raised by peri_cg). A case whose invariance misses TOL without any warning is a *failure*.
`strict_refusal` says what stability.check without warn_only would raise (what
`[outputs] stability = true` does in a scene). PETSc and SLEPc must be initialized before
`run_case`; importing this module initializes nothing.
"""
from __future__ import annotations

import dataclasses
import math
import re
import time

import numpy as np

import peri_cg as pc
from peri_cg.coarsening.hierarchy import coarsen
from peri_cg.coarsening.selection import level_nodes
from peri_cg.examples import (E0, Example, bar_crack, bb, block, inclusion, inclusion3d, layer, ring_crack,
                              segment1d)
from peri_cg.solvers import stability
from peri_cg.solvers.problem import Displacement, Problem, solve
from peri_cg.solvers.reference import reference_solution
from peri_cg.studies.invariance import compare, displacement_difference, invariance_error

TOL = 1e-8      # the invariance tolerance, and the stability checks' tolerance


# --- one case -----------------------------------------------------------------------------------

@dataclasses.dataclass
class Case:
    name: str
    group: str
    build: object                 # () -> Example
    levels: int = 3
    schur_from: str = "level_0"   # the exact method's option
    floating: str = "keep"
    pin_loose: bool = False       # prescribe a rigid motion of the loose piece at its kept anchors
    spectra: bool = True
    expect: str = "correct"       # correct | warned | refused | warned-or-refused | correct-or-warned
    ref: str = ""                 # the same case at the origin / unit scale (offset and scale cases)


PETSC_CODES = {71: "zero pivot in LU", 81: "zero pivot in Cholesky", 76: "floating point exception"}


def describe_error(error: BaseException) -> str:
    """One line: 'Type: message', or 'PETSc error <code> (<meaning>) in <function>'."""
    text = str(error)
    if type(error).__name__ == "Error" and "error code" in text:  # petsc4py.PETSc.Error: code + stack
        code = int(re.search(r"error code (\d+)", text).group(1))
        frames = re.findall(r"\] (\w+)\(\)", text)
        return f"PETSc error {code} ({PETSC_CODES.get(code, 'see PETSc docs')}) in {frames[-1] if frames else '?'}"
    text = re.sub(r"\s+", " ", text).strip()
    return f"{type(error).__name__}: {text}"


def sci(x, digits=1) -> str:
    """x in scientific notation; '-' for None, 'inf', 'nan'."""
    if x is None:
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    if isinstance(x, float) and math.isnan(x):
        return "nan"
    return f"{x:.{digits}e}"


def run_case(case: Case, log=print) -> dict:
    """Coarsen, solve on every level, compare, spectra, checks, referee: one record (module docstring)."""
    t0 = time.perf_counter()
    rec = {"name": case.name, "group": case.group, "levels": case.levels, "schur_from": case.schur_from,
           "floating": case.floating, "expect": case.expect, "ref": case.ref, "warnings": [], "stability_warnings": [],
           "strict_refusal": "", "error": "", "levels_data": [], "solved_levels": []}
    s = case.build()
    rec.update(dim=s.body.dim, nodes=s.body.n_nodes, dofs=s.body.n_nodes * s.problem.dof, note=s.note)
    K0 = pc.stiffness(s.body, s.bonds, s.materials)
    hierarchy, problem = _coarsen(case, s, K0, rec)
    solutions = _solve_levels(hierarchy, problem, rec) if hierarchy is not None and not rec["error"] else None
    if solutions is not None:
        _invariance(solutions, hierarchy, rec)
    if case.spectra:
        if hierarchy is None:  # coarsening was refused: level 0 alone
            try:
                hierarchy = coarsen(s.body, K0, problem.dof, 0, s.problem.nodes_to_keep())
            except Exception as error:  # noqa: BLE001
                rec["error"] += f"; level 0 alone: {describe_error(error)}"
        if hierarchy is not None:
            _spectra(hierarchy, s.body.points, problem, rec)
    if solutions is not None:
        _referee(hierarchy, problem, solutions, rec)
    _outcome(case, rec, solutions is not None)
    rec["seconds"] = time.perf_counter() - t0
    kind = rec["outcome"].split(":")[0]
    log(f"{case.name:<34} {kind:<8} inv={sci(rec.get('invariance'))} "
        f"exact0={sci((rec.get('error_vs_exact') or [None])[0])} "
        f"cond={sci(rec.get('cond'))} warnings={len(rec['warnings'])} {rec['seconds']:.1f}s"
        + ("  FAILURE" if rec["failure"] else "") + ("" if rec["as_expected"] else f"  (expected {case.expect})"))
    return rec


def _coarsen(case: Case, s: Example, K0, rec: dict):
    """(hierarchy or None, problem): the problem gains a 'loose piece' condition with pin_loose."""
    problem = s.problem
    try:
        hierarchy = coarsen(s.body, K0, problem.dof, case.levels, problem.nodes_to_keep(), schur_from=case.schur_from,
                            floating=case.floating)
    except Exception as error:  # noqa: BLE001  (every refusal is recorded, with its type)
        rec["error"] = f"coarsen: {describe_error(error)}"
        return None, problem
    if case.pin_loose and s.piece_nodes is not None:
        held = np.intersect1d(s.piece_nodes, hierarchy.levels[-1].nodes)  # the anchors: on every level
        rigid = [0.5e-3 * s.size] + [0.0] * (problem.dof - 1)
        problem = Problem(list(problem.conditions) + [Displacement("loose piece", held, rigid)],
                          s.body.volumes, problem.dof, s.body.points)
        rec["note"] += f"; loose piece held at its {len(held)} kept anchor nodes"
    return hierarchy, problem


def _solve_levels(hierarchy, problem: Problem, rec: dict):
    """The solutions of every level that solves (the first error recorded); None without level 0."""
    from petsc4py import PETSc

    solutions = []
    for m in range(len(hierarchy)):
        try:
            solutions.append(solve(hierarchy[m], problem, PETSc.COMM_WORLD))
            rec["solved_levels"].append(m)
        except Exception as error:  # noqa: BLE001
            rec["error"] = rec["error"] or f"solve level {m}: {describe_error(error)}"
    return solutions if solutions and solutions[0].level == 0 else None


def _invariance(solutions, hierarchy, rec: dict):
    """Each level against level 0: rec's invariance (worst of levels 1..L), per level, and warnings."""
    results = compare(solutions, hierarchy, "right")
    per_level = [invariance_error(r) for r in results]
    for r, worst in zip(results[1:], per_level[1:]):
        if not worst <= TOL:  # NaN counts as a miss
            rec["warnings"].append(f"level {r.level} differs from level 0 by {worst:.2e}, above the "
                                   f"invariance tolerance {TOL:.0e}")
    rec["invariance"] = float(np.max(per_level[1:])) if len(per_level) > 1 else 0.0
    if any(not x <= TOL for x in per_level[1:]) and not rec["invariance"] > TOL:
        rec["invariance"] = float("nan")
    rec["invariance_per_level"] = per_level


def _spectra(hierarchy, points, problem: Problem, rec: dict):
    """Spectrum and stability checks of every level: rec's levels_data, stability warnings, strict refusal."""
    from petsc4py import PETSc

    for m in range(len(hierarchy)):
        lev = hierarchy[m]
        fixed, _ = problem.constraints(lev)
        try:
            spec = stability.level_spectrum(lev, points, fixed, None, PETSc.COMM_WORLD)
        except Exception as error:  # noqa: BLE001  (a failed spectrum is a warning, never a pass)
            rec["stability_warnings"].append(f"level {m}: the spectrum failed: {describe_error(error)[:160]}")
            continue
        rec["stability_warnings"] += stability.check(spec, TOL, warn_only=True)
        try:
            stability.check(spec, TOL)
        except stability.StabilityError as error:
            rec["strict_refusal"] = rec["strict_refusal"] or str(error)
        rec["levels_data"].append({
            "level": m, "dofs": lev.n_dofs, "lambda_min": spec.lambda_min, "lambda_max": spec.lambda_max,
            "smallest": spec.smallest, "nullspace": spec.nullspace_dim,
            "expected_nullspace": spec.expected_nullspace_dim, "rigid": spec.nullspace_is_rigid,
            "symmetry": spec.symmetry_error, "cond": spec.condition_constrained,
            "cond_unscaled": spec.condition_constrained_unscaled, "converged": spec.converged})


def _referee(hierarchy, problem: Problem, solutions, rec: dict):
    """Every level against level 0 solved exactly. Zero-energy mechanisms (more null modes than the
    rigid motions of the pieces) make level 0's answer not unique: no reference then."""
    data = rec["levels_data"]
    if data and data[0]["nullspace"] > data[0]["expected_nullspace"]:
        rec["reference"] = "n/a: a mechanism, the answer is not unique"
        return
    ref = reference_solution(hierarchy[0], problem)
    if ref.u is None:
        rec["reference"] = ref.reason
        return
    rec["error_vs_exact"] = [displacement_difference(sol.u, hierarchy[sol.level].nodes, ref.u) for sol in solutions]
    rec["reference_last_correction"] = ref.last_correction


def _outcome(case: Case, rec: dict, solved: bool):
    rec["warnings"] = rec["stability_warnings"] + rec["warnings"]
    if rec["levels_data"]:
        rec["symmetry"] = max(d["symmetry"] for d in rec["levels_data"])
        conds = [d["cond"] for d in rec["levels_data"] if d["cond"] is not None]
        rec["cond"] = max(conds) if conds else None
    if rec["error"]:
        rec["outcome"] = "refused: " + rec["error"]
        if rec["solved_levels"]:
            rec["outcome"] += f" [levels {','.join(map(str, rec['solved_levels']))} solved without an error]"
    elif rec["warnings"]:
        rec["outcome"] = "warned"
    else:
        rec["outcome"] = "correct"
    missed = solved and not (rec["invariance"] <= TOL)
    rec["failure"] = missed and not rec["warnings"]
    # Would the spectral check alone have told a user who did not compare levels?
    rec["silent_without_invariance"] = missed and not rec["stability_warnings"]
    kind = rec["outcome"].split(":")[0]
    rec["as_expected"] = (case.expect == kind or (case.expect == "warned-or-refused" and kind in ("warned", "refused"))
                          or (case.expect == "correct-or-warned" and kind in ("correct", "warned")))


# --- the catalogue ---------------------------------------------------------------------------------

def cases() -> list[Case]:
    """Every case of the suite, in table order (groups: contrast, horizon, lps, offset, scale, crack, levels)."""
    P = (64, 32)
    out = []
    # Stiffness contrast: a stiff layer from end to end (benign), a stiff inclusion (its rigid motion
    # is held only by the soft matrix: the hard case), a 3D ball, a 1D segment.
    for c in (1.0, 1e3, 1e6, 1e9, 1e12):
        out.append(Case(f"contrast {c:.0e} layer", "contrast", lambda c=c: block(P, laws=bb(c), region=layer)))
    for c in (1e3, 1e6, 1e9, 1e12):
        out.append(Case(f"contrast {c:.0e} inclusion", "contrast",
                        lambda c=c: block(P, laws=bb(c), region=inclusion),
                        expect="correct" if c <= 1e3 else "correct-or-warned" if c <= 1e6 else "warned"))
    out.append(Case("contrast 1e+06 inclusion 3D", "contrast",
                    lambda: block((16, 8, 8), horizon=2.015, laws=bb(1e6), region=inclusion3d), levels=2,
                    expect="correct-or-warned"))
    out.append(Case("contrast 1e+12 segment 1D", "contrast",
                    lambda: block((64,), laws=bb(1e12), region=segment1d), expect="warned"))
    # Horizon / spacing.
    for r in (1.01, 2.0, 3.0, 6.0):
        out.append(Case(f"delta/h {r:g}", "horizon", lambda r=r: block(P, horizon=r),
                        expect="warned-or-refused" if r < 1.5 else "correct"))
    out.append(Case("delta/h 1.01 1D", "horizon", lambda: block((64,), horizon=1.01)))
    out.append(Case("delta/h 1.01 3D", "horizon", lambda: block((16, 8, 8), horizon=1.01), levels=2,
                    expect="warned-or-refused"))
    # LPS towards incompressibility (plane strain), and in 3D.
    for nu in (0.25, 0.45, 0.49, 0.499):
        out.append(Case(f"LPS nu {nu:g}", "lps", lambda nu=nu: block(P, laws={0: pc.LPS.from_youngs(E0, nu)})))
    out.append(Case("LPS nu 0.499 3D", "lps",
                    lambda: block((16, 8, 8), horizon=2.015, laws={0: pc.LPS.from_youngs(E0, 0.499)}), levels=2))
    # Far from the origin (1e6 x the body's length) and at tiny and huge length scales; `ref` is the
    # same body at the origin with h = 0.03 (above).
    for tag, kw in (("offset 1e6", {"offset": 1e6}), ("h 1e-6", {"h": 1e-6}), ("h 1e3", {"h": 1e3})):
        group = "offset" if "offset" in tag else "scale"
        out.append(Case(f"BB {tag}", group, lambda kw=kw: block(P, **kw), ref="contrast 1e+00 layer"))
        out.append(Case(f"inclusion 1e6 {tag}", group, lambda kw=kw: block(P, laws=bb(1e6), region=inclusion, **kw),
                        ref="contrast 1e+06 inclusion", expect="correct-or-warned"))
        out.append(Case(f"LPS nu 0.499 {tag}", group,
                        lambda kw=kw: block(P, laws={0: pc.LPS.from_youngs(E0, 0.499)}, **kw), ref="LPS nu 0.499"))
    for tag, kw in (("origin", {}), ("offset 1e6", {"offset": 1e6})):
        ref = {} if tag == "origin" else {"ref": "3D BB origin"}
        out.append(Case(f"3D BB {tag}", "offset", lambda kw=kw: block((16, 8, 8), horizon=2.015, **kw), levels=2,
                        **ref))
        ref = {} if tag == "origin" else {"ref": "1D BB origin"}
        out.append(Case(f"1D BB {tag}", "offset", lambda kw=kw: block((64,), **kw), **ref))
    # Cracks: a piece nearly isolated (bonds left), fully isolated (floating keep / refuse).
    box = ((40, 12), (47, 19))
    out.append(Case("crack: 1 bond left", "crack", lambda: block(P, crack=ring_crack(*box, left_bonds=1)),
                    expect="warned-or-refused"))
    out.append(Case("crack: 1 bond left LPS", "crack",
                    lambda: block(P, laws={0: pc.LPS.from_youngs(E0, 0.3)}, crack=ring_crack(*box, left_bonds=1)),
                    expect="warned-or-refused"))
    out.append(Case("crack: 3 bonds left", "crack", lambda: block(P, crack=ring_crack(*box, left_bonds=3)),
                    expect="correct-or-warned"))
    out.append(Case("crack: 1 bond left diffusion", "crack",
                    lambda: block(P, laws={0: pc.Diffusion(conductivity=E0)}, crack=ring_crack(*box, left_bonds=1)),
                    expect="correct-or-warned"))
    out.append(Case("crack: 1 bond left 1D", "crack", lambda: block((64,), crack=bar_crack(0.5, left_bonds=1)),
                    expect="correct-or-warned"))
    out.append(Case("crack: loose piece, keep, held", "crack", lambda: block(P, crack=ring_crack(*box)),
                    pin_loose=True))
    out.append(Case("crack: loose piece, keep, unheld", "crack", lambda: block(P, crack=ring_crack(*box)),
                    expect="refused"))
    out.append(Case("crack: loose piece, refuse", "crack", lambda: block(P, crack=ring_crack(*box)),
                    floating="refuse", expect="refused"))
    # 1D: the last three nodes cut off (no level-2 node among them), the bar pulled inside the cut.
    out.append(Case("crack: 1D end cut off, keep, held", "crack",
                    lambda: block((64,), crack=bar_crack(61 / 64), pulled_end=60), pin_loose=True))
    out.append(Case("crack: 1D end cut off, refuse", "crack",
                    lambda: block((64,), crack=bar_crack(61 / 64), pulled_end=60), floating="refuse",
                    expect="refused"))
    # Many levels: a 128 x 64 plate, delta = 2.015 h, 6 levels, K^m from level 0 and from the previous
    # level (the spectra of the "previous_level" operators, equal to the "level_0" ones to round-off,
    # are skipped: those of the 4480-DOF dense level 1 take about two minutes). A 128 x 32 plate
    # with a stiff disc as well.
    big = lambda: block((128, 64), horizon=2.015)  # noqa: E731
    out.append(Case("6 levels 128x64 level_0", "levels", big, levels=6))
    out.append(Case("6 levels 128x64 previous_level", "levels", big, levels=6, schur_from="previous_level",
                    spectra=False))
    big_inclusion = lambda: block((128, 32), horizon=2.015, laws=bb(1e6), region=lambda p: np.sum(  # noqa: E731
        (p - [0.5, 0.125]) ** 2, axis=1) <= 0.1**2)
    out.append(Case("6 levels 128x32 inclusion 1e6 level_0", "levels", big_inclusion, levels=6,
                    expect="correct-or-warned"))
    out.append(Case("6 levels 128x32 inclusion 1e6 previous_level", "levels", big_inclusion, levels=6,
                    schur_from="previous_level", expect="correct-or-warned"))
    return out


def offset_volumes() -> str:
    """Are the level volumes of a 64 x 32 plate the same at the origin and offset by 1e6 x its length?"""
    here, far = block((64, 32)).body, block((64, 32), offset=1e6).body
    worst = 0.0
    for (n0, v0), (n1, v1) in zip(level_nodes(here, 3), level_nodes(far, 3)):
        assert np.array_equal(n0, n1)
        worst = max(worst, float(np.abs(v0 - v1).max() / v0.max()))
    return "identical" if worst == 0 else f"differ by up to {worst:.2f} of the largest volume"
