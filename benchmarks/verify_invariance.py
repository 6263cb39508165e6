"""Force invariance across levels on the composite bar with a crack (the seed's claim).

    .venv/bin/python benchmarks/verify_invariance.py [--spacing 0.025] [--levels 3]
    mpiexec -n 2 .venv/bin/python benchmarks/verify_invariance.py

Solves the bar pulled by a prescribed displacement and, separately, by a total force, on every
level, and compares each level with level 0: displacements at every node a level shares with
level 0 (relative to the largest level-0 displacement) and the forces at both ends (relative to
the level-0 end force). The last line is

    invariance: max_rel_displacement_diff=<float> max_rel_end_force_diff=<float> levels=<int>

and the exit code is 1 if either exceeds --tolerance (default 1e-10).
"""
import argparse
import sys

import petsc4py
from _bar_options import add_bar_options

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
add_bar_options(parser)
parser.add_argument("--tolerance", type=float, default=1e-10)
args, petsc_args = parser.parse_known_args()
petsc4py.init([sys.argv[0]] + petsc_args)

from petsc4py import PETSc  # noqa: E402

from peri_cg import examples  # noqa: E402
from peri_cg.studies.invariance import compare, run_levels, table  # noqa: E402


def main() -> int:
    rank0 = PETSc.COMM_WORLD.getRank() == 0
    worst_u = worst_f = 0.0
    for pull in ("displacement", "force"):
        study = examples.composite_bar_crack(args.spacing, contrast=args.contrast, pull=pull)
        K0 = examples.level0_stiffness(study)
        hierarchy, solutions = run_levels(study.body, K0, 2, study.problem, args.levels, schur_from=args.schur_from)
        results = compare(solutions, hierarchy, "right")
        worst_u = max(worst_u, max(r.max_rel_displacement_diff for r in results))
        worst_f = max(worst_f, max(r.rel_end_force_diff for r in results))
        if rank0:
            print(f"right end pulled by a prescribed {pull}: {study.body.n_nodes} level-0 nodes, "
                  f"{PETSc.COMM_WORLD.getSize()} rank(s)")
            print(table(results, "right"))
    if rank0:
        print(f"invariance: max_rel_displacement_diff={worst_u:.3e} max_rel_end_force_diff={worst_f:.3e} "
              f"levels={args.levels}")
    return 0 if max(worst_u, worst_f) <= args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main())
