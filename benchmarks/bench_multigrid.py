"""Preconditioners of CG for level-0 solves, side by side in one run (ratios, on a shared machine).

    .venv/bin/python benchmarks/bench_multigrid.py [--quick] [--write docs/multigrid.md]
    .venv/bin/python benchmarks/bench_multigrid.py --paired 7 [--write docs/multigrid.md]

(a) peri_cg's hierarchy as PCMG (solvers/multigrid.py): localized levels at radius 1 and 2, without
    the error certificate, and smoothed levels (coarsening/smoothed.py, 0 or 1 Jacobi step), with
    one SSOR sweep as smoother (and, on one row per case, Chebyshev/Jacobi, the earlier default),
(b) PETSc GAMG with the rigid-body near-nullspace (its default smoother: with SSOR its set-up failed
    on these systems, a zero pivot),
(c) hypre BoomerAMG with nodal coarsening and vector interpolation from the rigid modes,
(d) pyamg smoothed and root-node aggregation (B = rigid modes, BSR blocks of one node) inside the
    same PETSc CG.
Every method runs the same CG, stopped at a true (unpreconditioned) relative residual of 1e-10, and
its solution is compared with MUMPS's direct one. "build" is the hierarchy's own (node selection,
first guess, patch solves or smoothing, and P^T K P in scipy), "setup" the PC set-up inside PETSc
(Galerkin PtAP, smoothers, coarse MUMPS for PCMG), "total" = build + setup + solve. Operator
complexity: sum of the nonzeros of all levels' operators over those of level 0 (hypre's own figure,
from its statistics print-out).
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time

import petsc4py

petsc4py.init(sys.argv[:1])
from petsc4py import PETSc  # noqa: E402

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg import examples  # noqa: E402
from peri_cg.app.environment import blas_kernel  # noqa: E402
from peri_cg.coarsening import coarsen  # noqa: E402
from peri_cg.coarsening.localized import Localized  # noqa: E402
from peri_cg.coarsening.smoothed import Smoothed  # noqa: E402
from peri_cg.model.assembly import rigid_body_modes, stiffness_parts  # noqa: E402
from peri_cg.solvers.multigrid import krylov_solve, option_defaults, solve_multigrid  # noqa: E402
from peri_cg.solvers.problem import solve  # noqa: E402

from _docs import write_section  # noqa: E402  (benchmarks/_docs.py)

COMM = PETSc.COMM_SELF


# -- cases ------------------------------------------------------------------------------------------
def bar(spacing):
    s = examples.composite_bar_crack(spacing=spacing)
    return f"seed bar h={spacing}", s.body, s.bonds, s.materials, s.problem


def plate(n):
    """2:1 plate, stiff disc at contrast 1e6, two cracks (one from the bottom, one inside)."""
    def cracks(body, bonds):
        L = body.points[:, 0].max()
        cut = [pc.SegmentCrack([0.3 * L, -1.0], [0.3 * L, 0.2 * L]), pc.SegmentCrack([0.6 * L, 0.1 * L], [0.8 * L, 0.15 * L])]
        return pc.cut(body, bonds, cut), "2 cracks", None
    s = examples.block((2 * n, n), h=1.0 / n, laws=examples.bb(1e6), region=examples.inclusion, crack=cracks)
    return f"plate 1e6 {2 * n}x{n}", s.body, s.bonds, s.materials, s.problem


def block3d(n):
    laws = {0: pc.LPS.from_youngs(examples.E0, 0.25)}
    s = examples.block((2 * n, n, n), h=1.0 / n, laws=laws, horizon=2.015)
    return f"LPS block {2 * n}x{n}x{n}", s.body, s.bonds, s.materials, s.problem


# -- preconditioners ---------------------------------------------------------------------------------
def gamg(ksp, A, owned):
    ksp.getPC().setType("gamg")  # A carries the rigid-body near-nullspace (solvers/problem.py)


# Nodal coarsening on the matrix's block size (one node), strong threshold 0.5 (hypre's advice in
# 3D). Vector interpolation (-pc_hypre_boomeramg_vec_interp_variant 3, from the rigid modes) gave
# operator complexities of 5 (2D) to 42 (3D) here, and no fewer iterations: left out.
HYPRE = {"pc_hypre_type": "boomeramg", "pc_hypre_boomeramg_nodal_coarsen": "6",
         "pc_hypre_boomeramg_strong_threshold": "0.5", "pc_hypre_boomeramg_print_statistics": "1"}


def hypre(ksp, A, owned):
    ksp.getPC().setType("hypre")


class PyAMG:
    """A PETSc python PC applying one pyamg V-cycle; built in setUp from the PETSc matrix."""

    def __init__(self, kind, points, dof):
        self.kind, self.points, self.dof, self.ml = kind, points, dof, None

    def setUp(self, pc_):
        import pyamg

        indptr, indices, data = pc_.getOperators()[0].getValuesCSR()
        A = sp.csr_matrix((data, indices, indptr)).tobsr(blocksize=(self.dof, self.dof))
        B = rigid_body_modes(self.points, self.dof)
        build = pyamg.smoothed_aggregation_solver if self.kind == "sa" else pyamg.rootnode_solver
        self.ml = build(A, B=B, symmetry="hermitian", max_coarse=500)
        self.M = self.ml.aspreconditioner(cycle="V")

    def apply(self, pc_, x, y):
        y.setArray(self.M @ x.getArray())


def pyamg_pc(kind, points, dof):
    def configure(ksp, A, owned):
        p = ksp.getPC()
        p.setType("python")
        p.setPythonContext(PyAMG(kind, points, dof))
        configure.context = p.getPythonContext()
    return configure


def captured(fn):
    """fn() with the C-level stdout captured (hypre prints its statistics there): (result, text)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+") as out:
        os.dup2(out.fileno(), 1)
        try:
            result = fn()
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)
        out.seek(0)
        return result, out.read()


# peri_cg variants: (label, method, PCMG levels, largest DOFs). Level m is built from level 0 alone,
# so a two-level cycle [0, 2] never builds level 1. The localized patch solves take minutes beyond
# 20k DOFs except the first of each dimension; in 3D level 2 only from 10k DOFs (below, it has too
# few nodes to be a coarse level).
def localized(radius, group=None):
    return (f"PCMG r={radius}{f' g={group}' if group else ''}",
            Localized(radius=radius, group=group, certify=False))


def smoothed(sweeps):
    return f"PCMG smoothed s={sweeps}", Smoothed(sweeps)


EVERY = float("inf")
# The smoother of solvers/multigrid.py before 2026-12-20 (MG_DEFAULTS now: one SSOR sweep), for comparison.
CHEBYSHEV = {"mg_levels_ksp_type": "chebyshev", "mg_levels_pc_type": "jacobi", "mg_levels_ksp_max_it": "2"}
VARIANTS = {2: [(localized(1), [0, 2], EVERY, {}), (localized(2), [0, 2], 20000, {}),
                (localized(1, 2), [0, 1, 2], 20000, {}), (smoothed(0), [0, 2], EVERY, {}),
                (smoothed(1), [0, 2], EVERY, {}), (smoothed(0), [0, 1], EVERY, {}),
                (smoothed(0), [0, 1], EVERY, CHEBYSHEV)],
            3: [(localized(1, 2), [0, 1], 20000, {}), (localized(1), [0, 2], 20000, {}),
                (smoothed(0), [0, 1], EVERY, {}), (smoothed(1), [0, 1], EVERY, {}), (smoothed(0), [0, 2], EVERY, {}),
                (smoothed(0), [0, 1], EVERY, CHEBYSHEV)]}


def variants_for(dim: int, dofs: int) -> list:
    return [(label + (" Chebyshev" if options else ""), method, levels, options)
            for (label, method), levels, largest, options in VARIANTS[dim]
            if dofs <= largest and (dim == 2 or levels[-1] == 1 or dofs >= 10000)]


def run_case(name, body, bonds, laws, problem, variants):
    dof = problem.dof
    K0 = pc.stiffness(body, bonds, laws)
    parts = stiffness_parts(body, bonds, laws)
    level0 = coarsen(body, K0, dof, 0)[0]
    t0 = time.perf_counter()
    direct = solve(level0, problem, COMM)
    rows, info = [], {"case": name, "dofs": K0.shape[0], "nnz": K0.nnz, "direct_s": time.perf_counter() - t0}

    def record(method, build, sol, stats, complexity=None):
        error = np.linalg.norm(sol.u - direct.u) / np.linalg.norm(direct.u)
        rows.append(dict(method=method, build=build, setup=stats["setup_seconds"], its=stats["iterations"],
                         solve=stats["solve_seconds"], oc=complexity or stats.get("operator_complexity"), error=error))
        print(f"  {method:<22} build {build:7.2f}  setup {stats['setup_seconds']:6.2f}  its {stats['iterations']:4d}  "
              f"solve {stats['solve_seconds']:6.2f}  oc {rows[-1]['oc'] or float('nan'):5.2f}  err {error:.1e}", flush=True)

    print(f"{name}: {K0.shape[0]} DOFs, {K0.nnz} nonzeros, direct (MUMPS) {info['direct_s']:.2f} s", flush=True)
    for label, method, levels, options in variants:
        t0 = time.perf_counter()
        h = coarsen(body, K0, dof, levels[-1], problem.nodes_to_keep(), method, parts=parts, build=levels[1:])
        build = time.perf_counter() - t0
        prefix = "mgc_" if options else "mg_"
        with option_defaults(prefix, options):
            sol, stats = solve_multigrid(h, problem, COMM, prefix=prefix, levels=levels)
        record(f"{label} {levels}", build, sol, stats)
    record("GAMG (rigid nns)", 0.0, *krylov_solve(level0, problem, COMM, "gamg_", gamg))
    (sol, stats), text = captured(lambda: krylov_solve(level0, problem, COMM, "hypre_", hypre,
                                                       defaults=HYPRE))
    found = re.findall(r"operator\s*=\s*([0-9.]+)", text, flags=re.I)
    record("hypre BoomerAMG nodal", 0.0, sol, stats, float(found[-1]) if found else None)
    for kind, label in (("sa", "pyamg smoothed agg."), ("rn", "pyamg root-node")):
        configure = pyamg_pc(kind, body.points, dof)
        sol, stats = krylov_solve(level0, problem, COMM, f"pyamg_{kind}_", configure)
        record(label, 0.0, sol, stats, configure.context.ml.operator_complexity())
    return info, rows


def table(info, rows) -> str:
    gamg_row = next(r for r in rows if r["method"].startswith("GAMG"))
    lines = [f"**{info['case']}**: {info['dofs']} DOFs, {info['nnz']} nonzeros; MUMPS direct {info['direct_s']:.2f} s",
             "", "| method | build s | setup s | iterations | solve s | total s | op. complexity | error vs direct |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    total = lambda r: r["build"] + r["setup"] + r["solve"]  # noqa: E731
    for r in rows:
        oc = f"{r['oc']:.2f}" if r["oc"] else "n/a"
        lines.append(f"| {r['method']} | {r['build']:.2f} | {r['setup']:.2f} | {r['its']} | {r['solve']:.2f} | "
                     f"{total(r):.2f} | {oc} | {r['error']:.1e} |")
    ours = [r for r in rows if r["method"].startswith("PCMG")]
    fewest, fastest = min(ours, key=lambda r: r["its"]), min(ours, key=total)
    gamg_total = gamg_row["setup"] + gamg_row["solve"]
    both = [r for r in ours if r["its"] < gamg_row["its"] and total(r) < gamg_total]
    lines += ["", f"Targets vs GAMG ({gamg_row['its']} iterations, {gamg_total:.2f} s): fewer iterations "
              f"{'met' if fewest['its'] < gamg_row['its'] else 'missed'} ({fewest['method']}: {fewest['its']}); "
              f"lower total time {'met' if total(fastest) < gamg_total else 'missed'} ({fastest['method']}: "
              f"{total(fastest):.2f} s, {total(fastest) / gamg_total:.2f}x GAMG's); both by one variant: "
              f"{', '.join(r['method'] for r in both) or 'none'}.", ""]
    return "\n".join(lines)


# The total-time target at the largest sizes, where one run's margin is within the machine's noise:
# the fastest smoothed variant of each case and GAMG in turn (A B A B ...), one pair of warm-up.
PAIRED = [(bar, 0.0125, [0, 2]), (plate, 128, [0, 2]), (plate, 128, [0, 1]), (block3d, 12, [0, 1]),
          (block3d, 16, [0, 1])]


def paired(fn, size, levels, repeats: int) -> str:
    """One table row: PCMG smoothed s=0 (build + setup + solve) against GAMG (setup + solve),
    `repeats` pairs in turn; medians, and the median and range of the ratios pair by pair."""
    name, body, bonds, laws, problem = fn(size)
    K0 = pc.stiffness(body, bonds, laws)
    level0 = coarsen(body, K0, problem.dof, 0)[0]
    ours, theirs = [], []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        h = coarsen(body, K0, problem.dof, levels[-1], problem.nodes_to_keep(), Smoothed(0), build=levels[1:])
        build = time.perf_counter() - t0
        _, mine = solve_multigrid(h, problem, COMM, prefix="mg_", levels=levels)
        _, other = krylov_solve(level0, problem, COMM, "gamg_", gamg)
        ours.append(build + mine["setup_seconds"] + mine["solve_seconds"])
        theirs.append(other["setup_seconds"] + other["solve_seconds"])
    ours, theirs = np.array(ours[1:]), np.array(theirs[1:])
    ratio = ours / theirs
    fewer = mine["iterations"] < other["iterations"]
    faster = np.median(ratio) < 1.0
    print(f"  {name} {levels}: {np.median(ours):.2f} s against {np.median(theirs):.2f} s, ratio {np.median(ratio):.2f} "
          f"({ratio.min():.2f}-{ratio.max():.2f})", flush=True)
    return (f"| {name} | {levels} | {mine['iterations']} ({other['iterations']}) | {np.median(ours):.2f} | "
            f"{np.median(theirs):.2f} | {np.median(ratio):.2f} ({ratio.min():.2f}-{ratio.max():.2f}) | "
            f"{'met' if fewer and faster else 'missed'} |")


def paired_tables(repeats: int) -> str:
    lines = [f"Command: `.venv/bin/python benchmarks/bench_multigrid.py --paired {repeats}`; BLAS (1 thread): "
             f"{blas_kernel()}; {time.strftime('%Y-%m-%d')}. PCMG smoothed s=0 against GAMG (rigid nns), "
             f"{repeats} pairs in turn after one.", "",
             "| case | PCMG levels | iterations (GAMG) | PCMG total s, median | GAMG total s, median | "
             "ratio, median (range) | fewer iterations and faster |", "|---|---|---:|---:|---:|---:|---|"]
    return "\n".join(lines + [paired(fn, size, levels, repeats) for fn, size, levels in PAIRED]) + "\n"


def main():
    # One BLAS thread: on 2 cores shared with other jobs, 2 OpenBLAS threads per process spin against
    # each other, and the same patch solves took 0.9, 11 and 35 s in three repeats (0.25 s each at 1).
    threadpool_limits(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the smallest size of each case only")
    parser.add_argument("--write", help="put the tables into this markdown file between the markers")
    parser.add_argument("--paired", type=int, metavar="N", help="only the paired repeats of the total-time target")
    args = parser.parse_args()
    if args.paired:
        text = paired_tables(args.paired)
        print(text)
        if args.write:
            write_section(args.write, "bench_multigrid_paired", text)
        return
    cases = [(bar, [0.05, 0.025, 0.0125]), (plate, [32, 64, 128]), (block3d, [8, 12, 16])]
    cases = [(fn, sizes[:1]) if args.quick else (fn, sizes) for fn, sizes in cases]
    header = [f"Command: `.venv/bin/python benchmarks/bench_multigrid.py{' --quick' if args.quick else ''}`; "
              f"BLAS (1 thread): {blas_kernel()}; PETSc {'.'.join(map(str, PETSc.Sys.getVersion()))}, 1 rank; "
              f"{time.strftime('%Y-%m-%d')}.", ""]
    out = list(header)
    for fn, sizes in cases:
        for size in sizes:
            name, body, bonds, laws, problem = fn(size)
            variants = variants_for(body.dim, body.n_nodes * body.dim)
            out.append(table(*run_case(name, body, bonds, laws, problem, variants)))
    text = "\n".join(out)
    print(text)
    if args.write:
        write_section(args.write, "bench_multigrid", text)


if __name__ == "__main__":
    main()
