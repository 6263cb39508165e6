"""Scale, memory and reuse of the localized method (issue 10, section 5), side by side with level 0.

    .venv/bin/python benchmarks/bench_localized.py                       (writes docs/performance.md's section)
    .venv/bin/python benchmarks/bench_localized.py --sizes 64,128 --no-doc

A 2D bond-based plate (delta = 3h, clamped on the left), 3 levels, `method = "localized"` at
`--tolerance` (default 1e-6), for each size:

* the build time of every level (and per level-0 DOF), its nonzeros and error bound;
* one MUMPS factorization of level 0's free block, the time of one level-0 solve, and at the
  smallest size where it fits the exact method's level-1 step (MUMPS Schur complement);
* reuse: each level's free block factored once and solved for many right-hand sides; the
  break-even number of load cases k* = (build_m + factor_m - factor_0) / (solve_0 - solve_m) at
  which the coarse level has paid for its build;
* the peak resident memory of the process (VmHWM) after each size, against the memory of K^0 and
  of its factorization (MUMPS's INFOG(22) estimate is not exposed here; the factor's own size is
  read from the process before and after).

The BLAS kernel is printed (threadpoolctl). Timings are medians of 3 solves; the machine is shared.
"""
import argparse
import os
import sys
import time

import petsc4py

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--sizes", default="72,144,224", help="nodes along x of the 2:1 plate (comma-separated)")
parser.add_argument("--tolerance", type=float, default=1e-6)
parser.add_argument("--levels", type=int, default=3)
parser.add_argument("--exact-up-to", type=int, default=45000, help="run the exact level-1 step up to this many DOFs")
parser.add_argument("--no-doc", action="store_true")
args, petsc_args = parser.parse_known_args()
petsc4py.init([sys.argv[0]] + petsc_args)

import numpy as np  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg.app.environment import blas_kernel  # noqa: E402
from peri_cg.coarsening import coarsen  # noqa: E402
from peri_cg.model.assembly import stiffness_parts  # noqa: E402

from _docs import write_section  # noqa: E402  (benchmarks/_docs.py)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "performance.md")
CASES = 20


def status_mb(field: str) -> float:
    """A memory figure of this process from /proc/self/status (VmHWM: peak resident, VmRSS: now)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field):
                return int(line.split()[1]) / 1024
    return float("nan")


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def reuse(op, free, rng):
    """(factor seconds, seconds of one solve, factor MB) of the free block of `op`."""
    block = op.block(free, free)
    before = status_mb("VmRSS")
    factor, seconds = timed(lambda: block.factor("bench_"))
    grown = status_mb("VmRSS") - before
    rhs = rng.standard_normal((len(free), CASES))
    solves = []
    for j in range(3):
        _, s = timed(lambda: factor.solve(rhs[:, j]))
        solves.append(s)
    factor.destroy()
    return seconds, float(np.median(solves)), grown


def one_size(nx: int, rng) -> list[dict]:
    body = pc.grid([float(nx), float(nx // 2)], 1.0)
    bonds = pc.find_bonds(body, 3.015)
    law = pc.BondBased(youngs_modulus=1.0)
    K0, t_assemble = timed(lambda: pc.stiffness(body, bonds, law))
    parts = stiffness_parts(body, bonds, law)
    keep = np.flatnonzero(body.points[:, 0] < 0.5)
    n0 = K0.shape[0]
    k0_mb = (K0.data.nbytes + K0.indices.nbytes + K0.indptr.nbytes) / 2**20
    h = coarsen(body, K0, 2, args.levels, keep, "localized", parts=parts, tolerance=args.tolerance, build=[])
    fixed0 = h[0].dofs(keep)  # the clamped left column
    free0 = np.setdiff1d(np.arange(n0), fixed0)
    f0, s0, factor_mb = reuse(h[0].operator, free0, rng)
    rows = [dict(size=nx, level=0, dofs=n0, build=t_assemble, nonzeros=h[0].nonzeros, bound=0.0, factor=f0,
                 solve=s0, breakeven=None, k0_mb=k0_mb, factor_mb=factor_mb)]
    for m in range(1, args.levels + 1):
        level, build = timed(lambda: h[m])
        fixed = level.dofs(level.local(keep))
        free = np.setdiff1d(np.arange(level.n_dofs), fixed)
        fm, sm, _ = reuse(level.operator, free, rng)
        gain = s0 - sm
        k_star = (build + fm - f0) / gain if gain > 0 else float("inf")
        rows.append(dict(size=nx, level=m, dofs=level.n_dofs, build=build, nonzeros=level.nonzeros,
                         bound=level.stats["error_bound"], factor=fm, solve=sm, breakeven=max(k_star, 0.0),
                         radius=level.stats.get("radii_tried", [None])[-1]))
        print(f"  level {m}: {level.n_dofs} DOFs, build {build:.1f} s, bound {level.stats['error_bound']:.1e}",
              flush=True)
    if n0 <= args.exact_up_to:
        ex = coarsen(body, K0, 2, 1, keep, build=[])
        _, t_exact = timed(lambda: ex[1])
        rows[1]["exact_step"] = t_exact
        ex.close()
    h.close()
    rows[0]["peak_mb"] = status_mb("VmHWM")
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| plate | level | DOFs | build s | build us/DOF0 | nonzeros | error bound | factor s | solve s | "
             "break-even loads | exact step s | peak RSS MB (K^0, factor MB) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        n0 = next(x["dofs"] for x in rows if x["size"] == r["size"] and x["level"] == 0)
        size = f"{r['size']} x {r['size'] // 2}"
        k = "-" if r["breakeven"] is None else ("never" if r["breakeven"] == float("inf") else f"{r['breakeven']:.0f}")
        mem = f"{r['peak_mb']:.0f} ({r['k0_mb']:.0f}, {r['factor_mb']:.0f})" if "peak_mb" in r else ""
        exact = f"{r['exact_step']:.1f}" if "exact_step" in r else ""
        lines.append(f"| {size} | {r['level']} | {r['dofs']} | {r['build']:.2f} | {1e6 * r['build'] / n0:.0f} | "
                     f"{r['nonzeros']} | {r['bound']:.1e} | {r['factor']:.3f} | {r['solve']:.4f} | {k} | {exact} | {mem} |")
    return "\n".join(lines)


def main() -> int:
    rng = np.random.default_rng(0)
    rows = []
    for nx in [int(s) for s in args.sizes.split(",")]:
        print(f"plate {nx} x {nx // 2}", flush=True)
        rows += one_size(nx, rng)
    text = table(rows)
    print(text)
    if not args.no_doc:
        body = (f"Measured with `.venv/bin/python benchmarks/bench_localized.py --sizes {args.sizes} --tolerance "
                f"{args.tolerance:g}` (BLAS kernel: {blas_kernel()}).\n\n{text}\n")
        write_section(DOC, "bench-localized", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
