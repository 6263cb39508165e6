"""When a coarse model pays for itself (issue 20): every variant's levels at one tolerance, side by
side with the exact method and level 0 in the same run.

    .venv/bin/python benchmarks/bench_pays.py [--case bar|plate] [--n 100] [--tolerance 1e-6]
                                              [--variants exact localized probing probing+exact]
                                              [--only 3]

Cases (`block`: the 3D LPS block of benchmarks/error_vs_runtime.py, 2 x 1 x 1, delta = 2.015 h, a crack
through half its height, at spacing --h). `bar`, the seed's composite bar (4 x 1, h = 0.025, 12,800 DOFs, a 10x stiffer layer, an edge
crack); `plate`, an n x n plate of the same kind (1 x 1, h = 1/n, a stiff fibre of contrast 100
along its middle, an edge crack to 0.3 of its height). Both are clamped on the left and pulled on
the right (examples.composite_bar_crack). Variants:

  exact          the exact method (MUMPS Schur complement of K^0, every level from level 0)
  localized      patch correctors at `tolerance` (the scene's loads), exact_when_dense = false
  probing        probed correctors at `tolerance`, exact_when_dense = false
  probing+exact  probing at `tolerance` as a scene gets it: a level that the tolerance would make
                 dense is built exact (Localized.dense_anyway)

Per level: the radius chosen (tried), the end-force error measured against level 0, the certified
interval, nonzeros and factor entries against level 0's, the build seconds and their ratio to the
exact method's step in this run, one factorization and one load's solve, and the loads after which
the level pays as their solver (app/report.break_even's rule). Nothing is written; the BLAS kernel
is printed. One run; the machine is shared, so compare the ratios.
"""
import argparse
import sys
import time

import petsc4py

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--case", choices=("bar", "plate", "block"), default="bar")
parser.add_argument("--h", type=float, default=0.0625, help="the block's spacing (0.0625: 24,576 DOFs)")
parser.add_argument("--n", type=int, default=100, help="the plate's nodes along each side")
parser.add_argument("--tolerance", type=float, default=1e-6)
parser.add_argument("--levels", type=int, default=3)
parser.add_argument("--variants", nargs="+", default=["exact", "localized", "probing", "probing+exact"])
parser.add_argument("--only", type=int, nargs="+", help="build and solve only these levels (each from level 0)")
args, petsc_args = parser.parse_known_args()
petsc4py.init([sys.argv[0]] + petsc_args)

import numpy as np  # noqa: E402
from petsc4py import PETSc  # noqa: E402

from peri_cg.app.environment import blas_kernel  # noqa: E402
from peri_cg.app.report import break_even  # noqa: E402
from peri_cg.coarsening.hierarchy import coarsen  # noqa: E402
import peri_cg as pc  # noqa: E402
from peri_cg.examples import composite_bar_crack  # noqa: E402
from peri_cg.model.assembly import stiffness_parts  # noqa: E402
from peri_cg.solvers.problem import Displacement, Problem, solve  # noqa: E402


def example():
    """(body, bonds, laws, problem, DOFs per node, title) of the case."""
    if args.case == "block":
        body = pc.grid([2.0, 1.0, 1.0], args.h)
        crack = pc.PolygonCrack([[1.0, -0.1, -0.1], [1.0, 1.1, -0.1], [1.0, 1.1, 0.5], [1.0, -0.1, 0.5]])
        bonds = pc.cut(body, pc.find_bonds(body, 2.015 * body.h), [crack])
        x = body.points[:, 0]
        problem = Problem([Displacement("left", np.flatnonzero(x < x.min() + 0.5 * body.h), [0.0, 0.0, 0.0]),
                           Displacement("right", np.flatnonzero(x > x.max() - 0.5 * body.h), [1e-3, None, None])],
                          body.volumes, 3, body.points)
        return (body, bonds, pc.LPS.from_youngs(1.0e9, 0.25), problem, 3,
                f"a 2 x 1 x 1 LPS block (nu = 0.25), h = {args.h}, a crack through half its height")
    if args.case == "bar":
        ex, title = composite_bar_crack(spacing=0.025), "the seed's bar"
    else:
        ex = composite_bar_crack(spacing=1.0 / args.n, length=1.0, height=1.0, contrast=100.0)
        title = f"a {args.n} x {args.n} plate, fibre contrast 100, edge crack"
    return ex.body, ex.bonds, ex.materials, ex.problem, 2, title


def variant(name):
    options = {"tolerance": args.tolerance}
    if name == "exact":
        return "exact", {}
    if name in ("localized", "probing"):
        return name, dict(options, exact_when_dense=False)
    return "probing", options


def record(level, seconds, s, nonzeros0):
    return {"level": level.index, "build_seconds": seconds, "factor_seconds": s.factor_seconds,
            "load_seconds": s.load_seconds, "factor_entries": s.factor_entries, "nonzeros": level.nonzeros,
            "reused_from_cache": False}


def main():
    body, bonds, laws, problem, dof, title = example()
    K0 = pc.stiffness(body, bonds, laws)
    parts = stiffness_parts(body, bonds, laws)
    keep = problem.nodes_to_keep()
    comm = PETSc.COMM_SELF
    base = coarsen(body, K0, dof, args.levels, keep, build=[])
    reference = solve(base[0], problem, comm)
    f0 = np.asarray(reference.forces["right"])
    level0 = record(base[0], 0.0, reference, base[0].nonzeros)
    print(f"BLAS kernel: {blas_kernel()}\n{title}: {K0.shape[0]} DOFs, {K0.nnz} nonzeros; tolerance "
          f"{args.tolerance:.0e}; level 0: factorization {reference.factor_seconds:.3f} s, a load "
          f"{reference.load_seconds:.4f} s, {reference.factor_entries} factor entries\n", flush=True)
    exact_seconds = {}
    print("| variant | level | DOFs | radius (tried) | measured end-force error | interval | nonzeros / level 0 | "
          "factor entries / level 0 | build s | build / exact step | factorization s | a load s | pays from |")
    print("|---|---:|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---|")
    for name in args.variants:
        method, options = variant(name)
        hierarchy = coarsen(body, K0, dof, args.levels, keep, method, parts=parts, build=[], **options)
        hierarchy.load_solution = lambda level: solve(level, problem, comm).u.ravel()
        for m in args.only or range(1, args.levels + 1):
            t0 = time.perf_counter()
            level = hierarchy[m]
            seconds = time.perf_counter() - t0
            if name == "exact":
                exact_seconds[m] = seconds
            s = solve(level, problem, comm)
            error = np.linalg.norm(np.asarray(s.forces["right"]) - f0) / np.linalg.norm(f0)
            rows = [dict(level0), record(level, seconds, s, base[0].nonzeros)]
            break_even(rows)
            st, n = level.stats, rows[1]["break_even_loads"]
            interval = st.get("load_error_interval")
            radius = ("exact" if "exact_level" in st or name == "exact" else
                      f"{st.get('radius')} ({', '.join(map(str, st.get('radii_tried', [])))})")
            ratio = f"{seconds / exact_seconds[m]:.1f}" if m in exact_seconds else "-"
            print(f"| {name} | {m} | {level.n_dofs} | {radius} | {error:.2e} | "
                  f"{f'[{interval[0]:.2e}, {interval[1]:.2e}]' if interval else '-'} | "
                  f"{level.nonzeros / base[0].nonzeros:.2f} | {s.factor_entries / reference.factor_entries:.2f} | "
                  f"{seconds:.2f} | {ratio} | {s.factor_seconds:.3f} | {s.load_seconds:.4f} | "
                  f"{'never' if n is None else f'{n} loads'} |", flush=True)
        hierarchy.close()


if __name__ == "__main__":
    main()
