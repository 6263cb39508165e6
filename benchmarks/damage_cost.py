"""The cost of one growing crack, side by side (issue 23 section 3): level 0 with a refactorization
per change (quasistatic.Level0), level 0 with low-rank updates (lowrank.Level0LowRank: one MUMPS
factorization of the intact K_ff, a solve per damaged DOF) and the exact coarse-grained run
(coarse.CoarseExact; with --band also one whose hierarchy keeps the band |x - 1| < BAND around the
notch's line from the start, i.e. knowing where the crack will run), on a notched 2D plate pulled at its right edge.

    .venv/bin/python benchmarks/damage_cost.py [--nodes NY ...] [--levels M] [--fraction F] [--radius R]
                                               [--increments N] [--skip-level0] [--kinds K ...] [--json FILE]

The plate is 2 x 1 with NY nodes across (2 NY along; 4 NY^2 DOFs), horizon 3.015 h, E = 1 GPa,
s0 = 1e-3, clamped on its left 2.5 h, pulled by 2e-3 on its right 2.5 h over N increments (rule
"all"), a notch from the bottom edge to 0.3 at mid-length. Each run's broken-bond sequence and
curve are compared with the first run's (the same crack: identical sequence, loads to 1e-10 of
the peak). Wall seconds on whatever else the machine runs: the three runs of one size follow each
other in one process.
"""
from __future__ import annotations

import sys

import petsc4py

petsc4py.init(sys.argv[:1])

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from petsc4py import PETSc  # noqa: E402

from peri_cg.damage import quasistatic as qs  # noqa: E402
from peri_cg.damage.bondset import BondSet  # noqa: E402
from peri_cg.damage.coarse import CoarseExact  # noqa: E402
from peri_cg.damage.lowrank import Level0LowRank  # noqa: E402
from peri_cg.model.body import grid  # noqa: E402
from peri_cg.model.bonds import SegmentCrack, cut, find_bonds  # noqa: E402
from peri_cg.model.materials import BondBased  # noqa: E402
from peri_cg.solvers.problem import Displacement, Problem  # noqa: E402

S0 = 1e-3


def plate(ny: int):
    h = 1.0 / ny
    body = grid([2.0, 1.0], h, thickness=0.01)
    bonds = cut(body, find_bonds(body, 3.015 * h), [SegmentCrack([1.0, -1.0], [1.0, 0.3])])
    x = body.points[:, 0]
    grip = 2.5 * h
    problem = Problem([Displacement("left", np.flatnonzero(x < grip), [0.0, 0.0]),
                       Displacement("right", np.flatnonzero(x > 2.0 - grip), [2e-3, 0.0])], body.volumes, 2, body.points)
    return body, bonds, {0: BondBased(youngs_modulus=1e9)}, problem


def one(kind: str, ny: int, args, comm):
    body, bonds, laws, problem = plate(ny)
    bset = BondSet(body, bonds, laws)
    t0 = time.perf_counter()
    if kind == "level0":
        solver = qs.Level0(bset, comm)
    elif kind == "lowrank":
        solver = Level0LowRank(bset, problem, comm)
    else:   # "coarse", or "coarse+band": the band |x - 1| < args.band kept from the start
        keep = np.flatnonzero(np.abs(body.points[:, 0] - 1.0) < args.band) if kind == "coarse+band" else ()
        solver = CoarseExact(bset, problem, S0, comm, levels=args.levels, radius=args.radius, fraction=args.fraction,
                             keep=keep)
    setup = time.perf_counter() - t0
    result = qs.run(bset, problem, S0, qs.Settings(increments=args.increments, rule="all", max_iterations=100000),
                    comm, solver=solver)
    total = time.perf_counter() - t0
    row = {"kind": kind, "ny": ny, "dofs": 2 * body.n_nodes, "bonds": bset.n_bonds, "seconds": total,
           "setup": setup, "solves": result.solves, "broken": len(result.sequence()), "stop": result.stop,
           "factorizations": solver.factorizations, "counts": dict(getattr(solver, "counts", {})),
           "times": dict(getattr(solver, "times", {}))}
    if kind.startswith("coarse"):
        row["certificate"] = dict(solver.certificate)
        row["coarse_dofs"] = len(solver.c)
    return row, result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, nargs="+", default=[50, 70, 100])
    parser.add_argument("--levels", type=int, default=3)
    parser.add_argument("--fraction", type=float, default=0.9)
    parser.add_argument("--radius", type=float, default=0.0)
    parser.add_argument("--increments", type=int, default=10)
    parser.add_argument("--skip-level0", action="store_true", help="leave out the refactorizing run (large plates)")
    parser.add_argument("--band", type=float, default=0.0,
                        help="also run the coarse solver with the band |x - 1| < BAND kept from the start (prior knowledge)")
    parser.add_argument("--level0-sample", action="store_true",
                        help="with --skip-level0: time one level-0 change (reassembly + factored solve) on the plate, "
                             "whose product with the solves of the run is a lower bound of the refactorizing run")
    parser.add_argument("--kinds", nargs="+", choices=("level0", "lowrank", "coarse"),
                        help="the runs, in this order (default: level0 unless --skip-level0, lowrank, coarse); the "
                             "first is the reference of the others' crack")
    parser.add_argument("--json")
    args = parser.parse_args()
    comm = PETSc.COMM_SELF
    rows = []
    kinds = args.kinds or (["level0"] if not args.skip_level0 else []) + ["lowrank", "coarse"]
    kinds = list(kinds) + (["coarse+band"] if args.band else [])
    for ny in args.nodes:
        reference = None
        for kind in kinds:
            row, result = one(kind, ny, args, comm)
            if reference is None:
                reference, row["same_crack"], row["load_difference"] = result, True, 0.0
            else:
                a = np.array([c["load"] for c in reference.curve])
                b = np.array([c["load"] for c in result.curve])
                row["same_crack"] = result.sequence() == reference.sequence()
                row["load_difference"] = float(np.abs(a - b).max() / np.abs(a).max()) if len(a) == len(b) else None
            rows.append(row)
            print(json.dumps(row), flush=True)
        if args.skip_level0 and args.level0_sample:
            body, bonds, laws, problem = plate(ny)
            bset = BondSet(body, bonds, laws)
            solver = qs.Level0(bset, comm)
            t0 = time.perf_counter()
            solver.update(None)
            solver.solve(problem, bset.pieces())
            one_change = time.perf_counter() - t0
            solves = rows[-1]["solves"]
            rows.append({"kind": "level0 (lower bound)", "ny": ny, "dofs": 2 * body.n_nodes, "bonds": bset.n_bonds,
                         "seconds": solves * one_change, "setup": 0.0, "solves": solves, "broken": rows[-1]["broken"],
                         "factorizations": solves, "counts": {}, "same_crack": "-", "load_difference": float("nan"),
                         "one_change": one_change})
            print(json.dumps(rows[-1]), flush=True)
        base = {r["kind"]: r["seconds"] for r in rows if r["ny"] == ny}
        print(f"ny {ny}: " + ", ".join(f"{k} {s:.1f} s" for k, s in base.items()), flush=True)
    print("\n| DOFs | bonds | run | seconds | set-up | solves | bonds broken | factorizations | K^-1 columns | "
          "kept / coarse DOFs | same crack | loads vs first |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        c = r["counts"]
        kept = f"{c.get('grown', 0)} grown / {r.get('coarse_dofs', '')}" if r["kind"].startswith("coarse") else ""
        print(f"| {r['dofs']:,} | {r['bonds']:,} | {r['kind']} | {r['seconds']:.1f} | {r['setup']:.1f} | {r['solves']} | "
              f"{r['broken']} | {r['factorizations']} | {c.get('columns', '')} | {kept} | {r['same_crack']} | "
              f"{r['load_difference']:.1e} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
