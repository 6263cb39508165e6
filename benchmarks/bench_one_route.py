"""Serial build time of the sparse methods, this checkout against another, side by side (issue 19).

    .venv/bin/python benchmarks/bench_one_route.py --against /tmp/base          (another checkout)
    .venv/bin/python benchmarks/bench_one_route.py --against /tmp/base --pairs 7
    .venv/bin/python benchmarks/bench_one_route.py --against /tmp/prev --pairs 4 --cases seed

The one-route refactor (every sparse method written once against the operator interface) must
keep the serial time of the small cases within 10 %. Each case builds its coarse levels on one
process from an assembled K^0, timed inside the process (assembly and imports excluded):

* a 2 x 1 bar of 40 x 20 nodes (bond-based, 3 levels), localized at radius 2 and 4 and at
  tolerance 1e-6, smoothed (1 sweep) and implicit (radius 2, tolerance 1e-10);
* a 3D LPS block of 16 x 8 x 8 nodes (2 levels), localized at radius 1.

The two checkouts run in turn, A B A B ... (`--pairs` pairs), each in a fresh process with its
own tree first on PYTHONPATH; the table gives the median seconds of each and the median and range
of the ratios this/other pair by pair (the machine is shared: the ratios hold when its speed
drifts). Nothing is written to the docs; the BLAS kernel is printed.
"""
import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
CASES = [("bar localized r=2", "bar", "localized", {"radius": 2}),
         ("bar localized r=4", "bar", "localized", {"radius": 4}),
         ("bar localized tol=1e-6", "bar", "localized", {"tolerance": 1e-6}),
         ("bar smoothed s=1", "bar", "smoothed", {"sweeps": 1}),
         ("bar implicit r=2", "bar", "implicit", {"radius": 2, "tolerance": 1e-10}),
         ("block LPS localized r=1", "block", "localized", {"radius": 1})]
SEED = [("seed's bar localized r=7", "seed", "localized", {"radius": 7})]  # --seed: the seed's bar, 12,800 DOFs


def body_of(name):
    import numpy as np

    import peri_cg as pc

    if name == "seed":
        from peri_cg.examples import composite_bar_crack, level0_stiffness

        example = composite_bar_crack()
        body = example.body
        keep = np.flatnonzero(body.points[:, 0] < body.points[:, 0].min() + body.h)
        return body, example.bonds, example.materials, 1, keep
    if name == "bar":
        body = pc.grid((2.0, 1.0), 0.05)
        law, horizon, levels = pc.BondBased(youngs_modulus=1e9, plane="stress"), 3.015 * 0.05, 3
    else:
        body = pc.grid((0.8, 0.4, 0.4), 0.05)
        law, horizon, levels = pc.LPS.from_youngs(1e9, 0.25), 2.015 * 0.05, 2
    bonds = pc.find_bonds(body, horizon)
    keep = np.flatnonzero(body.points[:, 0] < body.points[:, 0].min() + body.h)
    return body, bonds, law, levels, keep


def worker() -> None:
    """One pass over the cases with the peri_cg on PYTHONPATH; prints {case: seconds} as JSON."""
    import petsc4py

    petsc4py.init(sys.argv[:1])
    import peri_cg as pc
    from peri_cg.coarsening.hierarchy import coarsen
    from peri_cg.coarsening.smoothed import Smoothed
    from peri_cg.model.assembly import stiffness_parts

    out = {}
    for label, name, method, options in chosen(sys.argv[sys.argv.index("--cases") + 1:]):
        body, bonds, law, levels, keep = body_of(name)
        K0 = pc.stiffness(body, bonds, law)
        parts = stiffness_parts(body, bonds, law)
        dof = K0.shape[0] // body.n_nodes
        t0 = time.perf_counter()
        if method == "smoothed":
            hierarchy = coarsen(body, K0, dof, levels, keep, Smoothed(**options))
        else:
            hierarchy = coarsen(body, K0, dof, levels, keep, method, parts=parts, **options)
        out[label] = time.perf_counter() - t0
        hierarchy.close()
    print(json.dumps(out))


def chosen(groups) -> list:
    return [case for group in groups for case in {"small": CASES, "seed": SEED}[group]]


def run(tree: str, groups) -> dict:
    env = dict(os.environ, PYTHONPATH=tree)
    done = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", "--cases", *groups],
                          env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    import numpy as np

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", help="the other checkout (its root, holding peri_cg/)")
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--cases", nargs="+", choices=("small", "seed"), default=["small"],
                        help="small: the cases below; seed: the seed's bar (12,800 DOFs) at radius 7")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker()
        return
    if not args.against:
        parser.error("--against PATH is needed (e.g. a `git worktree add /tmp/base <commit>`)")
    from peri_cg.app.environment import blas_kernel

    this = os.path.dirname(HERE)
    runs = {"this": [], "other": []}
    run(this, args.cases)  # warm-up: the file caches of both trees
    run(args.against, args.cases)
    for _ in range(args.pairs):
        runs["this"].append(run(this, args.cases))
        runs["other"].append(run(args.against, args.cases))
    print(f"BLAS kernel: {blas_kernel()}; {args.pairs} pairs, this = {this}, other = {args.against}\n")
    print("| case | this s (median) | other s (median) | this / other (median) | range |")
    print("|---|---:|---:|---:|---|")
    for label, *_ in chosen(args.cases):
        a = np.array([r[label] for r in runs["this"]])
        b = np.array([r[label] for r in runs["other"]])
        ratio = a / b
        print(f"| {label} | {np.median(a):.3f} | {np.median(b):.3f} | {np.median(ratio):.3f} | "
              f"{ratio.min():.3f}-{ratio.max():.3f} |")


if __name__ == "__main__":
    main()
