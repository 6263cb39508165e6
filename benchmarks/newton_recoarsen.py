"""Newton on a large-deformation cantilever: each step at level 0 against each step on a re-coarsened tangent.

Reproduce (from the repository root, one process, one BLAS thread: on a loaded machine a threaded
LAPACK took 0.9 s for a 460 x 460 Cholesky against 0.009 s with one thread; a minute or two):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/newton_recoarsen.py

Options: ``--spacing 0.02`` (the strip is 4 x 0.5, so 0.02 gives 200 x 25 nodes, 10,000 DOFs),
``--levels 1 2`` (the exact levels the steps are solved on), ``--steps 2``, ``--laws bb lps``,
``--tip 1.5`` (the right end's transverse displacement, 37.5 % of the length; its axial
component is free, the left end is clamped). docs/nonlinear.md holds a run of it.

Per law, one run of solvers.newton.newton at level 0 (every step: a MUMPS factorization of T_ff
and its solve) and one per level m (every step: coarsen the tangent with the exact method, i.e.
level m's MUMPS Schur complement of T and the factorization of T_ff the refinement uses; the
dense coarse solve; the transfer: the restriction S^T b and the refinement S du_c +
[0; T_ff^-1 b_f]). Printed per run: Newton iterations, the mean seconds per iteration of the
assembly (F and T), of the level-0 step or of the re-coarsening, the coarse solve and the
transfer; `ratio` the re-coarsening over the level-0 step of the same law, `it ratio` a whole
iteration over a whole level-0 iteration; the agreement with level 0 (max |u - u0| / max |u0|,
the tip reaction's relative difference). Wall clock (time.perf_counter), one run each: the
machine is shared, so expect some tens of percent between runs.
"""
from __future__ import annotations

import argparse
import sys
import time

import petsc4py

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--spacing", type=float, default=0.02)
parser.add_argument("--levels", type=int, nargs="+", default=[1, 2])
parser.add_argument("--steps", type=int, default=2)
parser.add_argument("--laws", nargs="+", default=["bb", "lps"], choices=["bb", "lps"])
parser.add_argument("--tip", type=float, default=1.5)
args, petsc_args = parser.parse_known_args()
petsc4py.init([sys.argv[0]] + petsc_args)

import numpy as np  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg.coarsening import coarsen  # noqa: E402
from peri_cg.solvers.newton import newton  # noqa: E402
from peri_cg.solvers.problem import Displacement, Problem  # noqa: E402

LAWS = {"bb": pc.BondBased(youngs_modulus=70e9), "lps": pc.LPS.from_youngs(70e9, 0.3)}


def main():
    h = args.spacing
    body = pc.grid([4.0, 0.5], h, thickness=0.01)
    bonds = pc.find_bonds(body, 3.015 * h)
    x = body.points[:, 0]
    problem = Problem([Displacement("left", np.flatnonzero(x < 2 * h), [0.0, 0.0]),
                       Displacement("right", np.flatnonzero(x > 4.0 - 2 * h), [None, args.tip])],
                      body.volumes, dof=2, points0=body.points)
    print(f"cantilever strip 4 x 0.5, h = {h}: {body.n_nodes} nodes, {2 * body.n_nodes} DOFs, {bonds.n_bonds} bonds; "
          f"tip {args.tip} across in {args.steps} load steps, Newton tolerance 1e-10")
    header = (f"{'law':>4} {'level':>5} {'DOFs':>6} {'its':>4} {'total s':>8} {'assemble':>9} {'step/recoarsen':>15} "
              f"{'coarse solve':>13} {'transfer':>8} {'ratio':>6} {'it ratio':>8} {'max rel du':>11} "
              f"{'rel dF tip':>11}")
    print(header)
    for name in args.laws:
        law = LAWS[name]
        with coarsen(body, pc.stiffness(body, bonds, law), 2, max(args.levels), keep=problem.nodes_to_keep(),
                     build=[]) as sizes:
            dofs = {m: sizes.levels[m].n_dofs for m in args.levels}
        reference, level0_step, level0_iteration = None, None, None
        for m in [0] + list(args.levels):
            t0 = time.perf_counter()
            result = newton(body, bonds, law, problem, steps=args.steps, tolerance=1e-10, levels=m)
            total = time.perf_counter() - t0
            its = result.iterations
            mean = {key: float(np.mean([getattr(it, key) for it in its]))
                    for key in ("assemble_seconds", "coarsen_seconds", "solve_seconds", "refine_seconds")}
            iteration = sum(mean.values())
            if m == 0:
                reference, level0_step, level0_iteration = result, mean["solve_seconds"], iteration
                step, coarse, refine, ratio, it_ratio, du, dF = mean["solve_seconds"], "-", "-", "-", "-", "-", "-"
            else:
                step = mean["coarsen_seconds"]
                coarse, refine = f"{mean['solve_seconds']:.4f}", f"{mean['refine_seconds']:.4f}"
                ratio, it_ratio = f"{step / level0_step:.1f}", f"{iteration / level0_iteration:.1f}"
                du = f"{np.abs(result.u - reference.u).max() / np.abs(reference.u).max():.1e}"
                F, F0 = result.forces[-1]["right"], reference.forces[-1]["right"]
                dF = f"{np.linalg.norm(F - F0) / np.linalg.norm(F0):.1e}"
            flag = "" if result.complete else "  (incomplete)"
            print(f"{name:>4} {m:>5} {dofs.get(m, 2 * body.n_nodes):>6} {len(its):>4} {total:>8.2f} "
                  f"{mean['assemble_seconds']:>9.4f} {step:>15.4f} {coarse:>13} {refine:>8} {ratio:>6} {it_ratio:>8} "
                  f"{du:>11} {dF:>11}{flag}")
        print(f"{name:>4} tip reaction {reference.forces[-1]['right']} N")


if __name__ == "__main__":
    main()
