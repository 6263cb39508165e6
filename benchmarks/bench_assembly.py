"""Assembly benchmark: neighbour search, bond-based and LPS stiffness, PETSc conversion.

Reproduce (from the repository root, one process, no MPI; about 3 minutes):

    .venv/bin/python benchmarks/bench_assembly.py

Options: ``--quick`` (small sizes only, a few seconds; nothing is written), ``--no-write``
(print only). Without them the tables also replace the section "Assembly" of
docs/performance.md (between its bench-assembly markers; the rest of the doc is kept).

For 2D grids (delta = 3.015 h, 28 neighbours inside) and 3D grids (delta = 3.015 h, 122
neighbours; and 2.015 h, 32 neighbours, to show how LPS slows down with the family size) of
increasing size, each step is timed on its own with time.perf_counter, best of
a few repeats (3 below 2e5 bonds, 2 above): `find_bonds`, `assemble.stiffness` with `BondBased`,
the same with `LPS.from_youngs(1e9, 0.3)`, and `petsc.matrix_from_rows` of each scipy matrix (AIJ
with block size = DOFs per node). Rates are bonds per second (PETSc also nonzeros per second).

The naive reference is scipy coo -> csr of the same blocks: every bond's d x d blocks at
(i, k), (k, i) and, as duplicates, (i, i), (k, k); for LPS also G (coo -> csr) and the sum
K_bond + G^T diag(V a) G with scipy's product. It is run once, at the sizes up to
NAIVE_MAX_BONDS, and its matrix is compared with the fast one (max |difference| / max |K|).
On a shared machine the ratios are what to trust, not the absolute times; the CPU time
(time.process_time) of the same calls is printed as well: a wall time much above it means the
run competed for the cores.
"""
from __future__ import annotations

import argparse
import datetime
import sys
import time
from pathlib import Path

import petsc4py

petsc4py.init(sys.argv)
from petsc4py import PETSc  # noqa: E402

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg.model import assembly as assemble  # noqa: E402
from peri_cg.app.environment import blas_kernel, environment, machine  # noqa: E402
from peri_cg.linalg import petsc  # noqa: E402

from _docs import write_section  # noqa: E402  (benchmarks/_docs.py)

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "performance.md"
# (dim, nodes per side, horizon in spacings): 3.015 h has 28 neighbours inside in 2D, 122 in 3D;
# the last 3D series (2.015 h, 32 neighbours) shows how the LPS cost per bond grows with the family.
CASES = ([(2, n, 3.015) for n in (40, 80, 160, 280, 400, 520)] + [(3, n, 3.015) for n in (8, 12, 16, 20, 27)]
         + [(3, n, 2.015) for n in (20, 41)])
QUICK = [(2, 40, 3.015), (2, 80, 3.015), (3, 8, 3.015), (3, 12, 3.015), (3, 20, 2.015)]
BONDS_PER_NODE = {(2, 3.015): 14, (3, 3.015): 61, (3, 2.015): 16}
NAIVE_MAX_BONDS = {"bb": 4.0e6, "lps": 1.1e6}
BB = pc.BondBased(youngs_modulus=1e9)
LPS = pc.LPS.from_youngs(1e9, 0.3)


def timed(f, repeats):
    """(result of the last call, best wall time, CPU time of that call)."""
    best = (np.inf, np.inf)
    for _ in range(repeats):
        result = None  # free the previous result before the next call
        t, c = time.perf_counter(), time.process_time()
        result = f()
        best = min(best, (time.perf_counter() - t, time.process_time() - c))
    return result, best[0], best[1]


def naive_pair_matrix(body, bonds, law):
    """Bond-based K by coo -> csr: all entries of all blocks, duplicates summed by scipy."""
    geom = assemble.directed(body, bonds, law.influence)
    laws = assemble.resolve(law, body.material)
    nb, d = bonds.n_bonds, body.dim
    coef = assemble.bond_coefficients(body, bonds, laws, geom, "harmonic")
    return _coo_bond_part(body.n_nodes, bonds.pairs, coef, geom.unit[:nb], d).tocsr()


def _coo_bond_part(n, pairs, coef, unit, d):
    i, k = pairs[:, 0], pairs[:, 1]
    blocks = coef[:, None, None] * (unit[:, :, None] * unit[:, None, :])  # (nb, d, d)
    a, b = np.meshgrid(np.arange(d), np.arange(d), indexing="ij")
    rows, cols, vals = [], [], []
    for p, q, sign in ((i, k, -1.0), (k, i, -1.0), (i, i, 1.0), (k, k, 1.0)):
        rows.append((d * p[:, None, None] + a).ravel())
        cols.append((d * q[:, None, None] + b).ravel())
        vals.append(sign * blocks.ravel())
    return sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n * d, n * d))


def naive_lps(body, bonds, law):
    """LPS K as K_bond (coo -> csr) + G^T diag(V a) G, G by coo -> csr, scipy's product and sum."""
    geom = assemble.directed(body, bonds, law.influence)
    laws = assemble.resolve(law, body.material)
    nb, d, n = bonds.n_bonds, body.dim, body.n_nodes
    coef = assemble.bond_coefficients(body, bonds, laws, geom, "harmonic")
    K_bond = _coo_bond_part(n, bonds.pairs, coef, geom.unit[:nb], d).tocsr()
    m = assemble.weighted_volume(body, geom)
    g = (d / m[geom.i] * geom.w * geom.length * geom.vk)[:, None] * geom.unit
    comps = np.arange(d)
    rows = np.repeat(geom.i, d)
    cols_k, cols_i = (d * geom.k[:, None] + comps).ravel(), (d * geom.i[:, None] + comps).ravel()
    G = sp.coo_matrix((np.concatenate([g.ravel(), -g.ravel()]), (np.concatenate([rows, rows]),
                       np.concatenate([cols_k, cols_i]))), shape=(n, n * d)).tocsr()
    a = assemble.node_constants(body, laws, lambda l: l.family_constants(d)[0])
    K = K_bond + G.T.tocsr() @ sp.diags(body.volumes * a) @ G
    K.sort_indices()
    return K


def to_petsc(K, dof):
    return petsc.matrix_from_rows(K, K.shape[0], dof, comm=PETSc.COMM_SELF)


def rel_diff(A, B):
    return abs(A - B).max() / abs(B).max()


def run(cases):
    results = []
    for dim, n, delta in cases:
        h = 1.0 / n
        body = pc.grid([1.0] * dim, h)
        reps = 3 if n ** dim * BONDS_PER_NODE[dim, delta] < 2e5 else 2
        bonds, t_find, c_find = timed(lambda: pc.find_bonds(body, delta * h), reps)
        nb = bonds.n_bonds
        row = {"dim": dim, "n": n, "delta": delta, "nodes": body.n_nodes, "bonds": nb, "find": (t_find, c_find)}
        # Multiply-adds of LPS's sparse product H^T diag(s) H: a row of G has d (family + 1) entries,
        # a row of the bond part 2 d; each row j costs nnz(H_j)^2.
        family = bonds.family_sizes(body.n_nodes)
        row["madds"] = float(np.sum((dim * (family + 1.0)) ** 2) + nb * (2.0 * dim) ** 2)
        for name, law in (("bb", BB), ("lps", LPS)):
            K, t, c = timed(lambda: assemble.stiffness(body, bonds, law), reps)
            row[name] = (t, c)
            row[f"nnz_{name}"] = K.nnz
            A, t, c = timed(lambda: to_petsc(K, dim), reps)
            assert A.getInfo()["nz_used"] == K.nnz
            A.destroy()
            row[f"petsc_{name}"] = (t, c)
            if nb <= NAIVE_MAX_BONDS[name]:
                reference = naive_pair_matrix if name == "bb" else naive_lps
                K0, t0, c0 = timed(lambda: reference(body, bonds, law), 1)
                row[f"naive_{name}"] = (t0, c0)
                row[f"diff_{name}"] = rel_diff(K, K0)
                del K0
            del K
        results.append(row)
        print(line(row), flush=True)
    return results


HEADER = ("| dim | grid | delta/h | nodes | bonds | nnz BB | nnz LPS | find_bonds s (bonds/s) | BB s (bonds/s) "
          "| LPS s (bonds/s) | PETSc BB s (nnz/s) | PETSc LPS s (nnz/s) | BB vs naive | LPS vs naive |")
RULE = "|" + "---|" * (HEADER.count("|") - 1)


def rate(row, key, per):
    t = row[key][0]
    return f"{t:.3g} ({per / t:.2e})"


def ratio(row, name):
    key = f"naive_{name}"
    if key not in row:
        return "-"
    return f"{row[key][0] / row[name][0]:.1f}x (diff {row[f'diff_{name}']:.0e})"


def line(row):
    grid = "x".join([str(row["n"])] * row["dim"])
    nb = row["bonds"]
    cells = [str(row["dim"]), grid, f"{row['delta']}", f"{row['nodes']:,}", f"{nb:,}", f"{row['nnz_bb']:,}", f"{row['nnz_lps']:,}",
             rate(row, "find", nb), rate(row, "bb", nb), rate(row, "lps", nb),
             rate(row, "petsc_bb", row["nnz_bb"]), rate(row, "petsc_lps", row["nnz_lps"]),
             ratio(row, "bb"), ratio(row, "lps")]
    return "| " + " | ".join(cells) + " |"


def cpu_lines(results):
    out = ["| dim | grid | delta/h | bonds | find_bonds wall/CPU s | BB wall/CPU s | LPS wall/CPU s | "
           "naive BB wall/CPU s | naive LPS wall/CPU s | LPS product multiply-adds per bond |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for row in results:
        def wc(key):
            return f"{row[key][0]:.3g} / {row[key][1]:.3g}" if key in row else "-"
        out.append(f"| {row['dim']} | {'x'.join([str(row['n'])] * row['dim'])} | {row['delta']} | {row['bonds']:,} | "
                   f"{wc('find')} | "
                   f"{wc('bb')} | {wc('lps')} | {wc('naive_bb')} | {wc('naive_lps')} | "
                   f"{row['madds'] / row['bonds']:.0f} |")
    return out


def targets(results):
    """Rates at the largest size of each series, per wall second and per CPU second of the same call."""
    out = []

    def verdict(rate, target):
        return "met" if rate >= target else "MISSED"

    for series in dict.fromkeys((r["dim"], r["delta"]) for r in results):
        big = max((r for r in results if (r["dim"], r["delta"]) == series), key=lambda r: r["bonds"])
        nb = big["bonds"]
        (bb, bb_cpu), (lps, lps_cpu) = [(nb / big[k][0], nb / big[k][1]) for k in ("bb", "lps")]
        out.append(f"- {series[0]}D, delta = {series[1]} h, largest size ({nb:,} bonds): "
                   f"bond-based {bb:.2e} bonds/s wall, {bb_cpu:.2e} per CPU second "
                   f"(target 1e6: {verdict(bb, 1e6)} / {verdict(bb_cpu, 1e6)}); "
                   f"LPS {lps:.2e} bonds/s wall, {lps_cpu:.2e} per CPU second "
                   f"(target 2e5: {verdict(lps, 2e5)} / {verdict(lps_cpu, 2e5)}).")
    return out


def work(results):
    parts = []
    for series in dict.fromkeys((r["dim"], r["delta"]) for r in results):
        big = max((r for r in results if (r["dim"], r["delta"]) == series), key=lambda r: r["bonds"])
        parts.append(f"{series[0]}D at {series[1]} h: {big['madds'] / big['bonds']:.0f} per bond")
    return ", ".join(parts)


def section(results, env, seconds):
    today = datetime.date.today().isoformat()
    lines = [
        f"Command: `.venv/bin/python benchmarks/bench_assembly.py` (run on {today}, {seconds:.0f} s in all).",
        "",
        f"Machine: {machine()}; Python {env['python']}, numpy {env['numpy']}, scipy {env['scipy']}, "
        f"PETSc {env['PETSc']}. BLAS: {blas_kernel()}. The assembly itself is single-threaded scipy/numpy "
        "(no BLAS call); the machine is shared, so absolute times are noisy: compare the ratios.",
        "",
        "Grids of unit extent, horizon delta = 3.015 h (2D: 28 neighbours in the interior, 3D: 122) and, "
        "to show the effect of the family size, 3D with delta = 2.015 h (32 neighbours). "
        "Each time is the best of 3 (below 2e5 bonds) or 2 repeats, time.perf_counter; in parentheses "
        "bonds/s (PETSc: nonzeros/s). PETSc = `petsc.matrix_from_rows` of the scipy matrix "
        "(AIJ, block size = dim). \"vs naive\" = time of the scipy coo -> csr reference (LPS: plus G^T "
        "diag(V a) G with scipy's product and sum, as the first implementation did) over the time of "
        "`assemble.stiffness`, run once where the size allows; diff = max |K - K_naive| / max |K|.",
        "",
        HEADER,
        RULE,
        *[line(r) for r in results],
        "",
        "Targets (one core; verdict by wall time / by CPU time):",
        "",
        *targets(results),
        "",
        "LPS couples every pair of nodes in a family (the dilatation), so its cost per bond grows with "
        "the family size: the sparse product H^T diag(s) H that builds K does about sum_j (d (|F_j| + 1))^2 "
        "multiply-adds (last column below; at the largest sizes " + work(results) + "). In 3D at 3.015 h "
        "that product (scipy's single-threaded SpGEMM) and the sort of its column indices are nearly "
        "all of the LPS time.",
        "",
        "Wall and CPU time (time.process_time) of the same best calls; wall above CPU means the run "
        "waited for a core:",
        "",
        *cpu_lines(results),
        "",
    ]
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes only; do not write the doc")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    env = environment()  # after importing numpy, scipy and PETSc
    print(f"machine: {machine()}")
    print(f"BLAS: {blas_kernel()}")
    print(HEADER)
    print(RULE)
    start = time.perf_counter()
    results = run(QUICK if args.quick else CASES)
    seconds = time.perf_counter() - start
    text = section(results, env, seconds)
    print()
    print("\n".join(targets(results)))
    print()
    print("\n".join(cpu_lines(results)))
    if not (args.quick or args.no_write):
        write_section(DOC, "bench-assembly", text)
        print(f"\nwrote the section 'Assembly' of {DOC.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
