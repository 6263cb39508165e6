"""The seed's study: a composite bar with a crack, 3 levels of exact coarsening.

    .venv/bin/python benchmarks/composite_bar_crack.py [--spacing 0.025] [--out out/composite_bar_crack]
    mpiexec -n 2 .venv/bin/python benchmarks/composite_bar_crack.py      (same numbers)

A 4 x 1 bar (bond-based, plane stress) with a stiff layer (10x) and a crack from the bottom at
mid-length; left end clamped, right end pulled. The same problem is solved on levels 0-3 (each
level 1/4 of the nodes of the one below, end nodes kept). Writes
  micromodulus.png   log10 |C^m(x, .)| per level for a node x next to the crack surface
  displacement.png   u_1^m per level
  levels.txt         nodes, DOFs, build/solve seconds, end force, differences to level 0
PETSc options (e.g. -solve_pc_type lu -log_view) follow the script's own arguments.
"""
import argparse
import os
import sys

import petsc4py
from _bar_options import add_bar_options

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
add_bar_options(parser)
parser.add_argument("--out", default="out/composite_bar_crack")
args, petsc_args = parser.parse_known_args()
petsc4py.init([sys.argv[0]] + petsc_args)

from petsc4py import PETSc  # noqa: E402

from peri_cg import examples  # noqa: E402

from peri_cg.app import plot  # noqa: E402
from peri_cg.model.body import nearest_node  # noqa: E402
from peri_cg.studies.invariance import compare, run_levels, table  # noqa: E402


def main():
    rank0 = PETSc.COMM_WORLD.getRank() == 0
    study = examples.composite_bar_crack(args.spacing, contrast=args.contrast)
    body = study.body
    # x: a node next to the crack surface (right face, 2/3 up the crack), kept on every level.
    x_node = nearest_node(body.points, [study.crack.a[0] + 0.5 * args.spacing, 0.2])
    K0 = examples.level0_stiffness(study)
    hierarchy, solutions = run_levels(body, K0, 2, study.problem, args.levels, keep=[x_node], schur_from=args.schur_from)
    results = compare(solutions, hierarchy, "right")
    text = (f"composite bar with a crack: {body.n_nodes} level-0 nodes, {study.bonds.n_bonds} bonds, "
            f"contrast {args.contrast:g}, schur_from '{args.schur_from}', {PETSc.COMM_WORLD.getSize()} rank(s)\n"
            + hierarchy.summary() + "\n\n" + table(results, "right"))
    if rank0:
        print(text)
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "levels.txt.part"), "w") as f:
            f.write(text + "\n")
        os.replace(os.path.join(args.out, "levels.txt.part"), os.path.join(args.out, "levels.txt"))
        points = [body.points[lev.nodes] for lev in hierarchy.levels]
        logs = hierarchy.log_micromodulus(x_node)
        titles = [f"level {lev.index}: {lev.n_nodes} nodes" for lev in hierarchy.levels]
        plot.level_panels(points, logs, [t + ", log10 |C^m(x, .)|" for t in titles],
                          os.path.join(args.out, "micromodulus.png"), "log10 |C| (N/m^6)",
                          marker=body.points[x_node], crack=study.crack)
        plot.level_panels(points, [s.u[:, 0] for s in solutions], [t + ", u_1^m" for t in titles],
                          os.path.join(args.out, "displacement.png"), "u_1 (m)", crack=study.crack)
        print(f"wrote {args.out}/micromodulus.png, displacement.png, levels.txt")


if __name__ == "__main__":
    main()
