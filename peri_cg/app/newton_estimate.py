"""The memory and time of the nonlinear stage (app/stages/nonlinear.py) for app/resources.py's
estimates: Newton iterations at level 0 and on re-coarsened tangents (solvers/newton.py)."""
from __future__ import annotations

from peri_cg.app.file_estimates import CSV_VALUE_SECONDS, FIGURE_SECONDS, VTU_SECONDS

# Newton iterations per load step: 4 on the shipped cantilever_large_deflection (tip at 25 % of the length in
# 4 steps), 5 on benchmarks/newton_recoarsen.py's strip (37.5 % in 2 steps).
ITERATIONS_PER_STEP = 5.0


def nonlinear_estimate(settings: dict, assemble: dict, level0: dict, flops_per_second: float, n0: int,
                       dim: int) -> dict:
    """Every level's Newton run: per iteration the force and the tangent assembled twice (at the
    iterate and the bond state at the next) and, at level 0, one factorization of T_ff and its solve
    (`level0`: a level-0 solve's bytes and flops); on level m > 0 the re-coarsening too (the Schur
    complement with n_m = n0 / 2^(dim m) retained DOFs, the factor of T_ff and the dense coarse
    Cholesky), as measured two to four level-0 steps (docs/nonlinear.md section 4); the files."""
    iterations = settings["steps"] * ITERATIONS_PER_STEP
    step0 = level0["flops"] / flops_per_second
    seconds, held = 0.0, 0.0
    for m in settings["levels"]:
        n_m = n0 / 2.0 ** (dim * m)
        coarse = 0.0 if m == 0 else 2.0 * step0 + (n_m**3 / 3.0 + 2.0 * n_m * n_m) / flops_per_second
        seconds += iterations * (2.0 * assemble["seconds"] + step0 + coarse)
        held = max(held, 0.0 if m == 0 else 3 * 8.0 * n_m * n_m + level0["bytes"])
    rows = iterations * len(settings["levels"]) * 9
    return {"stage": "nonlinear", "bytes": assemble["bytes"] + level0["bytes"] + held
            + 8.0 * n0 * settings["steps"] * len(settings["levels"]),
            "seconds": seconds + settings["steps"] * VTU_SECONDS + FIGURE_SECONDS + 2 * CSV_VALUE_SECONDS * rows,
            "field": "nonlinear.steps"}
