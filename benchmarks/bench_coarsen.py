"""Coarsening benchmark: exact coarse levels next to one MUMPS factorization of K^0, and scipy.

Reproduce (from the repository root, one process, no MPI; about 5 minutes on 2 shared cores):

    .venv/bin/python benchmarks/bench_coarsen.py

Options: ``--sizes 50 71 100 142`` (nodes per side of the square grids; 200 gives 80,000 DOFs),
``--repeat 3``, ``--levels 3``, ``--scipy-budget 60`` (seconds), ``--quick`` (two small sizes).
PETSc options after them reach PETSc: ``-log_view`` for the event breakdown, and
``-schur_mat_mumps_icntl_<k> <v>`` for the factorizations of peri_cg.linalg.mumps.mumps_schur (e.g.
``-schur_mat_mumps_icntl_8 0``). The results are printed only; docs/performance.md ("Coarsening")
holds a run of it and what was tried.

Case: square 2D grids of n x n nodes (spacing h = 1/n, bond-based PMB with E = 1, plane stress,
horizon delta = 3.015 h, 28 neighbours per interior node, 2 DOFs per node). Every timing is
wall-clock (time.perf_counter), repeated ``--repeat`` times, the best kept; the repeats of the
different measurements are interleaved, so that a burst of load on the (shared) machine hits
all of them alike. Measured at each size, in this one run:

(a) one MUMPS Cholesky factorization of K^0: PETSc KSP preonly / PC cholesky / MUMPS on
    PETSc.COMM_SELF, default options, K^0 made nonsingular by clamping one edge: the DOFs of
    the nodes with x < h (the first column of nodes) are eliminated (rows and columns removed).
    Timed: creating the AIJ matrix from scipy CSR + KSPSetUp (MUMPS analysis + numerical
    factorization). Twice: as PETSc does it by default (MUMPS SYM=2, LDL^T) and with the matrix
    flagged SPD (SYM=1); the faster of the two is the reference "chol".
(b) peri_cg.coarsen.coarsen(body, K^0, 2, levels, schur_from=...) for "level_0" and "previous_level"
    (the columns "direct" and "level", the option's old names):
    the build time of each level (Level.seconds). Level 1 is the same computation on both
    routes (MUMPS Schur complement of K^0); levels >= 2 come from K^0 again ("direct") or
    from the dense level below ("level", LAPACK).
(c) a plain scipy route for level 1: scipy.sparse.linalg.splu of K_ff (default options), solve
    against dense K_fc, then K_cc - K_cf X. It is run with a time budget (--scipy-budget): the
    columns of K_fc are solved in blocks and the run stops once the budget is spent; such a
    size is reported as "> budget" with the fraction done, and larger sizes are skipped.
    Nothing is extrapolated. It is repeated only while one run is below a sixth of the budget.

Ratios: level-1 build / chol (the issue's target: one exact coarsening step costs at most 5
level-0 factorizations, aim 3) and scipy / peri_cg for level 1. The level-1 results of scipy
and peri_cg are compared (max |difference| / max |K^1|).
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import petsc4py

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--sizes", type=int, nargs="+", default=[50, 71, 100, 142],
                    help="nodes per side of the square grids (DOFs = 2 n^2)")
parser.add_argument("--repeat", type=int, default=3)
parser.add_argument("--levels", type=int, default=3)
parser.add_argument("--scipy-budget", type=float, default=60.0, help="seconds for the scipy route per run")
parser.add_argument("--quick", action="store_true", help="sizes 30 and 50 only, 2 repeats")
args, petsc_args = parser.parse_known_args()
petsc4py.init([sys.argv[0]] + petsc_args)

from petsc4py import PETSc  # noqa: E402

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg import coarsening as cg  # noqa: E402
from peri_cg.app.environment import environment, format_environment, machine  # noqa: E402
from peri_cg.linalg import mumps  # noqa: E402


# The table's column labels (the exact method's old option values) -> its schur_from values.
SCHUR_FROM = {"direct": "level_0", "level": "previous_level"}

def blas_report() -> list[str]:
    """What this process runs on (peri_cg.app.environment: versions, MPI, PETSc and every BLAS, the
    system libblas.so.3 of PETSc and MUMPS included), the thread variables, and a loud warning if a
    BLAS is the netlib reference implementation."""
    env = environment()
    lines = format_environment(env)
    threads = {k: v for k, v in os.environ.items() if k.startswith(("OPENBLAS", "OMP_", "MKL_"))}
    lines.append(f"thread environment: {threads or 'none set'}")
    for entry in env["blas"]:
        if "reference" in entry["api"]:
            lines += ["!" * 78,
                      f"!!! WARNING: {entry['library']} is the netlib reference BLAS. PETSc and MUMPS use",
                      "!!! it: every factorization below is many times slower. Select OpenBLAS:",
                      "!!! update-alternatives --config libblas.so.3-x86_64-linux-gnu",
                      "!" * 78]
    return lines


def model(n: int):
    h = 1.0 / n
    body = pc.grid([1.0, 1.0], h)
    bonds = pc.find_bonds(body, 3.015 * h)
    K = pc.stiffness(body, bonds, pc.BondBased(youngs_modulus=1.0))
    return body, K


def clamped(body, K):
    """K^0 without the DOFs of the nodes with x < h (the clamped edge)."""
    kept = np.flatnonzero(np.repeat(body.points[:, 0] >= body.h, 2))
    Kc = sp.csr_matrix(K[kept][:, kept])
    Kc.sort_indices()
    return Kc


def cholesky_once(Kc, spd: bool):
    """(seconds, MUMPS flops RINFOG(3), ordering INFOG(7)) of createAIJ + KSPSetUp."""
    t0 = time.perf_counter()
    A = PETSc.Mat().createAIJ(Kc.shape, csr=(Kc.indptr.astype(PETSc.IntType), Kc.indices.astype(PETSc.IntType),
                                             Kc.data), comm=PETSc.COMM_SELF)
    A.assemble()
    if spd:
        A.setOption(PETSc.Mat.Option.SPD, True)
    ksp = PETSc.KSP().create(PETSc.COMM_SELF)
    ksp.setOptionsPrefix("bench_chol_")
    ksp.setOperators(A)
    ksp.setType("preonly")
    ksp.getPC().setType("cholesky")
    ksp.getPC().setFactorSolverType("mumps")
    ksp.setFromOptions()
    ksp.setUp()
    seconds = time.perf_counter() - t0
    F = ksp.getPC().getFactorMatrix()
    if F.getMumpsInfog(1) < 0:
        raise RuntimeError(f"MUMPS Cholesky failed: INFOG(1) = {F.getMumpsInfog(1)}")
    out = (seconds, F.getMumpsRinfog(3), F.getMumpsInfog(7))
    ksp.destroy()
    F.destroy()  # the handle holds a reference of its own: without this the factors leak
    A.destroy()
    return out


def scipy_level1(K, keep, budget: float, block: int = 256):
    """Level 1 by splu of K_ff + dense solve: (seconds, fraction of the columns done, result or None)."""
    t0 = time.perf_counter()
    free = np.setdiff1d(np.arange(K.shape[0]), keep)
    K = sp.csr_matrix(K)
    K_ff = sp.csc_matrix(K[free][:, free])
    K_fc = K[free][:, keep].toarray()
    K_cf = K[keep][:, free]
    lu = spla.splu(K_ff)
    X = np.empty_like(K_fc)
    for j0 in range(0, len(keep), block):
        X[:, j0:j0 + block] = lu.solve(K_fc[:, j0:j0 + block])
        if time.perf_counter() - t0 > budget and j0 + block < len(keep):
            return time.perf_counter() - t0, (j0 + block) / len(keep), None
    S = K[keep][:, keep].toarray() - K_cf @ X
    return time.perf_counter() - t0, 1.0, S


def fmt(x, spec=".2f"):
    return "-" if x is None else format(x, spec)


def main() -> int:
    sizes = [30, 50] if args.quick else args.sizes
    repeat = 2 if args.quick else args.repeat
    t_start = time.perf_counter()
    print(f"peri_cg coarsening benchmark  {time.strftime('%Y-%m-%d %H:%M:%S')}  host {platform.node()}, "
          f"{machine()}, load average {os.getloadavg()[0]:.2f}")
    for line in blas_report():
        print(line)
    print(f"sizes {sizes} (nodes per side), repeat {repeat} (best kept), levels {args.levels}, "
          f"scipy budget {args.scipy_budget:.0f} s\n")

    rows = []
    scipy_over = False
    for n in sizes:
        t_size = time.perf_counter()
        body, K = model(n)
        Kc = clamped(body, K)
        ndof = K.shape[0]
        print(f"== {n} x {n} nodes: {ndof} DOFs, {K.nnz} nonzeros; clamped K^0 {Kc.shape[0]} DOFs", flush=True)
        chol = {False: [], True: []}
        builds = {route: [] for route in SCHUR_FROM}
        level_dofs = None
        schur_stats = []
        for r in range(repeat):
            for spd in (False, True):
                chol[spd].append(cholesky_once(Kc, spd))
            for route in SCHUR_FROM:
                # The same as coarsen(body, K, 2, levels, schur_from=...), with the levels built one by
                # one so that MUMPS's figures of level 1 can be read in between.
                t0 = time.perf_counter()
                h = cg.coarsen(body, K, 2, args.levels, schur_from=SCHUR_FROM[route], build=[])
                for m in range(1, args.levels + 1):
                    h[m]
                    if m == 1:
                        schur_stats.append(dict(mumps.last_stats))
                total = time.perf_counter() - t0
                builds[route].append([lev.seconds for lev in h.levels[1:]] + [total])
                if route == "direct":
                    level_dofs = [lev.n_dofs for lev in h.levels]
                    keep1 = h[0].dofs(h.levels[1].nodes)
                    level1 = h[1].K
                del h
            print(f"   repeat {r + 1}: chol {chol[False][-1][0]:.3f} / {chol[True][-1][0]:.3f} s (SYM=2 / SPD), "
                  f"direct levels {[round(x, 3) for x in builds['direct'][-1][:-1]]} s, "
                  f"level levels {[round(x, 3) for x in builds['level'][-1][:-1]]} s", flush=True)
        chol_sym2 = min(c[0] for c in chol[False])
        chol_spd = min(c[0] for c in chol[True])
        reference = min(chol_sym2, chol_spd)
        best = {route: np.min(np.array(builds[route]), axis=0) for route in SCHUR_FROM}
        level1_best = min(best["direct"][0], best["level"][0])

        s1 = min(schur_stats, key=lambda st: st["seconds"])  # MUMPS figures of the fastest level-1 build

        sc_seconds = sc_fraction = sc_diff = None
        sc_note = ""
        if scipy_over:
            sc_note = "skipped: a smaller size already exceeded the budget"
        else:
            runs = []
            while len(runs) < repeat:
                seconds, fraction, S = scipy_level1(K, keep1, args.scipy_budget)
                runs.append(seconds)
                if S is None:
                    scipy_over = True
                    sc_fraction = fraction
                    sc_note = f"> {args.scipy_budget:.0f} s: stopped after {fraction:.0%} of the columns"
                    break
                sc_diff = float(np.abs(S - level1).max() / np.abs(level1).max())
                del S
                if seconds > args.scipy_budget / 6:
                    break
            if sc_fraction is None:
                sc_seconds = min(runs)
                sc_note = f"best of {len(runs)}"
        row = dict(n=n, dofs=ndof, level_dofs=level_dofs, chol_sym2=chol_sym2, chol_spd=chol_spd, chol=reference,
                   chol_flops=min(chol[False], key=lambda c: c[0])[1], direct=best["direct"], level=best["level"],
                   level1=level1_best, schur=s1, scipy=sc_seconds, scipy_note=sc_note, scipy_diff=sc_diff,
                   seconds=time.perf_counter() - t_size)
        rows.append(row)
        print(f"   chol {reference:.3f} s ({chol_sym2:.3f} SYM=2, {chol_spd:.3f} SPD; "
              f"{row['chol_flops']:.3g} flops); level 1 {level1_best:.3f} s = {level1_best / reference:.1f} chol; "
              f"MUMPS Schur {s1['flops']:.3g} flops = {s1['flops'] / row['chol_flops']:.1f}x the Cholesky's, "
              f"factorization {s1['factor']:.3f} s + copy-out {s1['copy']:.3f} s; "
              f"scipy {fmt(sc_seconds, '.2f')} s ({sc_note}); size done in {row['seconds']:.0f} s\n", flush=True)

    levels = range(1, args.levels + 1)
    print("Build time of each level (s), best of repeats; ratios against chol (one MUMPS Cholesky of clamped K^0)")
    head = (["DOFs", "chol s", "chol SYM=2/SPD"] + [f"L{m} direct" for m in levels] + [f"L{m} level" for m in levels]
            + ["L1 / chol", "Schur flops / chol flops", "scipy L1 s", "scipy / peri_cg", "scipy vs peri_cg"])
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for row in rows:
        cells = [f"{row['dofs']:,}", f"{row['chol']:.3f}", f"{row['chol_sym2']:.3f} / {row['chol_spd']:.3f}"]
        cells += [f"{x:.3f}" for x in row["direct"][:-1]] + [f"{x:.3f}" for x in row["level"][:-1]]
        cells += [f"{row['level1'] / row['chol']:.1f}", f"{row['schur']['flops'] / row['chol_flops']:.1f}"]
        if row["scipy"] is None:
            cells += [row["scipy_note"], "-", "-"]
        else:
            cells += [f"{row['scipy']:.2f}", f"{row['scipy'] / row['level1']:.0f}", f"{row['scipy_diff']:.1e}"]
        print("| " + " | ".join(cells) + " |")
    print("\nlevel DOFs: " + "; ".join(f"{r['dofs']}: {r['level_dofs'][1:]}" for r in rows))
    print("whole hierarchy (coarsen call, s): " + "; ".join(
        f"{r['dofs']}: direct {r['direct'][-1]:.2f}, level {r['level'][-1]:.2f}" for r in rows))
    met = [r["dofs"] for r in rows if r["level1"] <= 5 * r["chol"]]
    print(f"target (level 1 <= 5 chol): met at {met or 'no size'}; "
          f"missed at {[r['dofs'] for r in rows if r['dofs'] not in met] or 'no size'}")
    print(f"total {time.perf_counter() - t_start:.0f} s, load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
