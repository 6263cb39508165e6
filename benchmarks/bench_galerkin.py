"""The level-1 Galerkin product P^T (K^0 P) of the seed's bar: scipy CSR, block CSR (BSR) and dense tiles.

    .venv/bin/python benchmarks/bench_galerkin.py [--radii 4 8] [--repeat 3]
    .venv/bin/python benchmarks/bench_galerkin.py --radii 7 --tile-sizes 4 6 8 12      (the tiles' size)

The seed's bar (4 x 1, h = 0.025: 6400 nodes, 12,800 DOFs, bond-based, plane stress), level 1
of the localized method at each radius: P is built once, then K P and P^T (K P) are timed with
scipy's CSR SpGEMM, with its BSR SpGEMM on 2 x 2 node blocks (`SparseOperator.galerkin(...,
block_size=2)`) and by dense GEMMs over tiles of 8 x 8 coarse cells (`linalg.local.tiled_galerkin`,
what the localized method runs when K^m fits dense), one BLAS thread, the best of `--repeat`; the
largest entry difference to the CSR product is printed (relative to the largest entry). The BLAS
kernel is printed; nothing is written.
"""
import argparse
import sys
import time

import petsc4py

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--radii", type=int, nargs="+", default=[4, 8])
parser.add_argument("--repeat", type=int, default=3)
parser.add_argument("--tile-sizes", type=int, nargs="*", default=[], help="also time tiles of these many coarse cells")
args, petsc_args = parser.parse_known_args()
petsc4py.init([sys.argv[0]] + petsc_args)

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg.app.environment import blas_kernel  # noqa: E402
from peri_cg.coarsening.hierarchy import coarsen  # noqa: E402
from peri_cg.linalg.local import tiled_galerkin  # noqa: E402
from peri_cg.model.assembly import stiffness_parts  # noqa: E402


def best(action, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = action()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main():
    h = 0.025
    body = pc.grid((4.0, 1.0), h)
    law = pc.BondBased(youngs_modulus=1e9, plane="stress")
    bonds = pc.find_bonds(body, 3.015 * h)
    K0 = pc.stiffness(body, bonds, law)
    parts = stiffness_parts(body, bonds, law)
    keep = np.flatnonzero(body.points[:, 0] < h)
    print(f"BLAS kernel: {blas_kernel()}; the seed's bar, {K0.shape[0]} DOFs, {K0.nnz} nonzeros, best of {args.repeat}\n")
    print("| radius | nonzeros P | nonzeros K^1 | CSR s | BSR s | tiles s | CSR / BSR | CSR / tiles | max rel difference |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for radius in args.radii:
        hierarchy = coarsen(body, K0, 2, 1, keep, "localized", radius=radius, parts=parts, build=[])
        P = hierarchy.method.prolongation(hierarchy, 1, radius)[0].array
        K = sp.csr_matrix(K0)
        with threadpool_limits(1):
            csr, G = best(lambda: P.T @ (K @ P), args.repeat)
            bsr, Gb = best(lambda: P.T.tobsr((2, 2)) @ (K @ P).tobsr((2, 2)), args.repeat)
            tiles = hierarchy.layout.row_tiles(hierarchy, 1)
            tiled, Gt = best(lambda: sp.csr_matrix(tiled_galerkin(P, sp.csr_matrix(K @ P), tiles)), args.repeat)
        difference = max(abs(G - Gb.tocsr()).max(), abs(G - Gt).max()) / abs(G).max()
        print(f"| {radius} | {P.nnz} | {G.nnz} | {csr:.2f} | {bsr:.2f} | {tiled:.2f} | {csr / bsr:.2f} | "
              f"{csr / tiled:.2f} | {difference:.1e} |")
        for size in args.tile_sizes:
            cells = np.floor((body.points - body.points.min(axis=0)) / (size * 2 * h)).astype(np.int64)
            labels = np.repeat(np.ravel_multi_index(cells.T, cells.max(axis=0) + 1), 2)
            with threadpool_limits(1):
                seconds, _ = best(lambda: tiled_galerkin(P, sp.csr_matrix(K @ P), labels), args.repeat)
            print(f"  tiles of {size} x {size} coarse cells: {seconds:.2f} s")
        hierarchy.close()


if __name__ == "__main__":
    main()
