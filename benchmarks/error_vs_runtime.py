"""Error against run time of every coarsening method and knob, on the seed's bar and a 3D LPS block.

    .venv/bin/python benchmarks/error_vs_runtime.py                     (writes docs/performance.md's section)
    .venv/bin/python benchmarks/error_vs_runtime.py --cases bar --no-doc

For each case: level 0 solved once (the reference), then the exact method (where its dense levels
fit in memory), the localized method at radii 1..8 and at tolerances 1e-2..1e-10, each level
built and solved (peri_cg.studies.error_runtime.sweep). Prints one table a case, writes
out/error_vs_runtime/<case>.json and .png, and the tables into docs/performance.md between the
error-vs-runtime markers, with the BLAS kernel that ran (threadpoolctl). Exit code 1 if some
localized level's end-force error is above its force bound.
"""
import argparse
import dataclasses
import json
import os
import sys

import petsc4py

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--cases", default="bar,block", help="comma-separated: bar, block")
parser.add_argument("--out", default="out/error_vs_runtime")
parser.add_argument("--no-doc", action="store_true", help="do not rewrite docs/performance.md")
parser.add_argument("--radii", default="1,2,3,4,6,8", help="localized radii ('' for none)")
parser.add_argument("--tolerances", default="1e-2,1e-4,1e-6,1e-8,1e-10", help="localized tolerances")
parser.add_argument("--implicit", default="1e-4,1e-7,1e-10", help="implicit tolerances")
parser.add_argument("--render", action="store_true", help="only rewrite the doc from the saved <out>/<case>.json")
args, petsc_args = parser.parse_known_args()
petsc4py.init([sys.argv[0]] + petsc_args)

import numpy as np  # noqa: E402
from petsc4py import PETSc  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg import examples  # noqa: E402
from peri_cg.app.environment import blas_kernel  # noqa: E402
from peri_cg.app.plot import error_vs_runtime as plot  # noqa: E402
from peri_cg.model.assembly import stiffness_parts  # noqa: E402
from peri_cg.solvers.problem import Displacement, Problem  # noqa: E402
from peri_cg.studies import error_runtime  # noqa: E402

from _docs import write_section  # noqa: E402  (benchmarks/_docs.py)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "performance.md")


def bar():
    """The seed's composite bar with an edge crack (6400 nodes, bond-based, 3 levels)."""
    study = examples.composite_bar_crack(0.025)
    return study.body, study.bonds, study.materials, study.problem, 3


def block():
    """A 3D LPS block (nu = 0.25) with a crack through half its height, clamped and pulled."""
    body = pc.grid([2.0, 1.0, 1.0], 0.0625)
    crack = pc.PolygonCrack([[1.0, -0.1, -0.1], [1.0, 1.1, -0.1], [1.0, 1.1, 0.5], [1.0, -0.1, 0.5]])
    bonds = pc.cut(body, pc.find_bonds(body, 2.015 * body.h), [crack])
    law = pc.LPS.from_youngs(1.0e9, 0.25)
    x = body.points[:, 0]
    left = np.flatnonzero(x < x.min() + 0.5 * body.h)
    right = np.flatnonzero(x > x.max() - 0.5 * body.h)
    problem = Problem([Displacement("left", left, [0.0, 0.0, 0.0]), Displacement("right", right, [1e-3, None, None])],
                      body.volumes, 3, body.points)
    return body, bonds, law, problem, 2


CASES = {"bar": bar, "block": block}


def numbers(text: str, kind=float) -> tuple:
    return tuple(kind(s) for s in text.split(",") if s.strip())


def main() -> int:
    comm = PETSc.COMM_WORLD
    rank0 = comm.getRank() == 0
    os.makedirs(args.out, exist_ok=True)
    variants = error_runtime.default_variants(numbers(args.radii, int), numbers(args.tolerances),
                                              numbers(args.implicit))
    misses = []
    for name in args.cases.split(","):
        body, bonds, laws, problem, levels = CASES[name]()
        path = os.path.join(args.out, f"{name}.json")
        if args.render:
            with open(path) as f:
                rows = [error_runtime.SweepRow(**r) for r in json.load(f)]
        else:
            K0 = pc.stiffness(body, bonds, laws)
            dof = K0.shape[0] // body.n_nodes
            rows = error_runtime.sweep(body, K0, dof, problem, levels, comm, parts=stiffness_parts(body, bonds, laws),
                                       variants=variants, log=print if rank0 else (lambda *a: None))
            if rank0:
                with open(path, "w") as f:
                    json.dump([dataclasses.asdict(r) for r in rows], f, indent=1)
        misses += error_runtime.bound_misses(rows)
        text = error_runtime.table(rows)
        dofs = next(r.dofs for r in rows if r.level == 0)
        title = f"### {name}: {CASES[name].__doc__.strip()} ({body.n_nodes} nodes, {dofs} DOFs)"
        if rank0:
            print(f"\n{title}\n{text}\n")
            plot(rows, os.path.join(args.out, f"{name}.png"), title=name)
            if not args.no_doc:
                command = (f".venv/bin/python benchmarks/error_vs_runtime.py --cases {name} --radii '{args.radii}' "
                           f"--tolerances '{args.tolerances}' --implicit '{args.implicit}'")
                write_section(DOC, f"error-vs-runtime:{name}", f"{title}\n\nMeasured with `{command}` "
                              f"({comm.getSize()} rank(s), BLAS kernel: {blas_kernel()}).\n\n{text}\n")
    if rank0:
        print(f"force bound missed on {len(misses)} row(s)" + "".join(f"\n  {error_runtime.format_row(r)}"
                                                                   for r in misses))
    return 1 if misses else 0


if __name__ == "__main__":
    sys.exit(main())
