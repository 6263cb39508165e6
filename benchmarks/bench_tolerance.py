"""What a localized tolerance delivers: the error of the scene's loads against the operator bound
(issue 20, section 1), on the seed's bar, side by side with the exact method in the same run.

    .venv/bin/python benchmarks/bench_tolerance.py [--tolerances 1e-4 1e-6] [--levels 3]

The seed's composite bar (4 x 1, h = 0.025, 12,800 DOFs, a 10x stiffer layer and an edge crack,
clamped left and pulled right: examples.composite_bar_crack). For each tolerance, two localized
hierarchies: `tolerance` (the certified work error of the bar's own pull, from the interval of
`localized.work_error_interval` at each trial's coarse solution) and `operator_tolerance` (the
operator bound, any load). Per level: the radius chosen and the radii tried, the interval, the
end-force error measured against level 0, the nonzeros against level 0's, the build seconds;
and the exact method's level built in the same run (MUMPS Schur complement from level 0), and one
level-0 factorization and solve. Nothing is written; the BLAS kernel is printed.
"""
import argparse
import sys
import time

import petsc4py

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--tolerances", type=float, nargs="+", default=[1e-4, 1e-6])
parser.add_argument("--levels", type=int, default=3)
parser.add_argument("--spacing", type=float, default=0.025)
args, petsc_args = parser.parse_known_args()
petsc4py.init([sys.argv[0]] + petsc_args)

import numpy as np  # noqa: E402
from petsc4py import PETSc  # noqa: E402

from peri_cg.app.environment import blas_kernel  # noqa: E402
from peri_cg.coarsening.hierarchy import coarsen  # noqa: E402
from peri_cg.examples import composite_bar_crack, level0_stiffness  # noqa: E402
from peri_cg.model.assembly import stiffness_parts  # noqa: E402
from peri_cg.solvers.problem import solve  # noqa: E402


def end_force(solution, name="right"):
    return np.asarray(solution.forces[name], dtype=float)


def main():
    example = composite_bar_crack(spacing=args.spacing)
    body, problem = example.body, example.problem
    K0 = level0_stiffness(example)
    parts = stiffness_parts(body, example.bonds, example.materials)
    keep = problem.nodes_to_keep()
    comm = PETSc.COMM_SELF
    base = coarsen(body, K0, 2, 0, keep)
    reference = solve(base[0], problem, comm)
    f0 = end_force(reference)
    print(f"BLAS kernel: {blas_kernel()}; the seed's bar, {K0.shape[0]} DOFs, {K0.nnz} nonzeros; level-0 solve "
          f"(factorization included) {reference.seconds:.2f} s\n")
    t0 = time.perf_counter()
    exact = coarsen(body, K0, 2, args.levels, keep, "exact")
    exact_seconds = [exact[m].seconds for m in range(1, args.levels + 1)]
    print(f"exact method, the same run: levels 1..{args.levels} built in "
          f"{', '.join(f'{s:.2f}' for s in exact_seconds)} s ({time.perf_counter() - t0:.2f} s in all)\n")
    print("| knob | level | radius (tried) | interval of the load's error | measured end-force error | "
          "operator bound | nonzeros / level 0 | build s | build / exact |")
    print("|---|---:|---|---|---:|---:|---:|---:|---:|")
    for tolerance in args.tolerances:
        for key in ("tolerance", "operator_tolerance"):
            hierarchy = coarsen(body, K0, 2, args.levels, keep, "localized", parts=parts, build=[], **{key: tolerance})
            hierarchy.load_solution = lambda level: solve(level, problem, comm).u.ravel()
            for m in range(1, args.levels + 1):
                level = hierarchy[m]
                s = solve(level, problem, comm)
                measured = np.linalg.norm(end_force(s) - f0) / np.linalg.norm(f0)
                interval = level.stats.get("load_error_interval")
                shown = f"[{interval[0]:.2e}, {interval[1]:.2e}]" if interval else "-"
                print(f"| {key} = {tolerance:.0e} | {m} | {level.stats['radius']} ({level.stats['radii_tried']}) | "
                      f"{shown} | {measured:.2e} | {level.stats['error_bound']:.1e} | "
                      f"{level.nonzeros / base[0].nonzeros:.2f} | {level.seconds:.2f} | "
                      f"{level.seconds / exact_seconds[m - 1]:.1f} |", flush=True)
            hierarchy.close()


if __name__ == "__main__":
    main()
