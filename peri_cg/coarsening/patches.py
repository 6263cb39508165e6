"""The patch solves of the localized method: small blocks gathered from CSR without scipy's
indexing overhead, their dense (or sparse) factorizations, the reuse of those factorizations
between patches with the same matrix (translated interiors), and the correctors' triplets summed
in bounded batches, and the `Builder` of one layout's share of a level's correctors
(coarsening/localized.py calls it; nothing here knows the hierarchy).
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from peri_cg.linalg.blocks import block_key, spd_solver

DENSE_PATCH = 1500  # patches up to this many DOFs are solved by dense Cholesky (LAPACK), larger by SuperLU
BATCH_ENTRIES = 250_000  # corrector entries gathered (as COO triplets, 24 bytes each) before they are summed (6 MB: a fixed cost per rank)
CACHE_BYTES = 2**29  # factorizations kept for reuse (patches with the same matrix: translated interiors)


class PatchFactors:
    """Factorizations of patch blocks, reused for every patch with the same matrix.

    On a lattice, the interior patches of a level are translates of one another and their blocks of
    K_ff agree to round-off; the key (`linalg.blocks.block_key`) is the block's structure and its values, row by row
    to 10 significant digits, so a translate reuses the factorization (the certified bound is
    computed afterwards from the actual P). A patch that covers the whole body is factored once
    for all its groups.
    """

    def __init__(self):
        self.factors: dict = {}
        self.bytes = 0
        self.hits = self.misses = 0

    def solve(self, A: sp.csr_matrix, rhs: np.ndarray) -> np.ndarray:
        key = block_key(A)
        factor = self.factors.get(key)
        if factor is None:
            self.misses += 1
            factor, size = spd_solver(A, DENSE_PATCH)
            if self.bytes + size <= CACHE_BYTES:
                self.factors[key] = factor
                self.bytes += size
        else:
            self.hits += 1
        return factor(rhs)

def row_entries(A: sp.csr_matrix, rows: np.ndarray):
    """(position in `rows`, column, value) of every stored entry of the rows `rows` of CSR A."""
    starts = A.indptr[rows]
    counts = A.indptr[rows + 1] - starts
    first = np.cumsum(counts) - counts
    index = np.arange(counts.sum()) - np.repeat(first - starts, counts)
    return np.repeat(np.arange(len(rows)), counts), A.indices[index], A.data[index]


def gather_rows(A: sp.csr_matrix, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the columns the rows touch, increasing; A[rows][:, those columns] dense)."""
    row, col, values = row_entries(A, rows)
    columns, position = np.unique(col, return_inverse=True)
    out = np.zeros((len(rows), len(columns)))
    out[row, position] = values
    return columns, out


def cell_keys(index: np.ndarray) -> np.ndarray:
    index = index - index.min(axis=0)
    dims = index.max(axis=0) + 1
    return np.ravel_multi_index(index.T, dims)


def assemble_triplets(batch, shape) -> sp.csr_matrix:
    """The sum of the correctors of a batch, each (rows, columns, dense block), as CSR of `shape`."""
    rows = np.concatenate([np.repeat(p, len(c)) for p, c, _ in batch])
    cols = np.concatenate([np.tile(c, len(p)) for p, c, _ in batch])
    vals = np.concatenate([Y.ravel() for _, _, Y in batch])
    return sp.csr_matrix((vals, (rows, cols)), shape=shape)


def add_partial(sums: list, M: sp.csr_matrix) -> None:
    """Push M onto a stack of partial sums, merging the top two while the lower is no more than
    twice the upper's size: the sizes fall geometrically down the stack (memory within a few
    times the total's), and each entry is copied O(log batches) times instead of once per batch
    (adding each batch to the whole sum so far was 0.8 s of a 15 s level build on the seed's bar)."""
    sums.append(M)
    while len(sums) >= 2 and sums[-2].nnz <= 2 * sums[-1].nnz:
        upper = sums.pop()
        sums[-1] = sp.csr_matrix(sums[-1] + upper)


class Builder:
    """The patch correctors of one process's share of a level (a layout's `Patches`): cell
    groups, patches and their solves.

    patches  K (scipy CSR, exact on every patch), points, kept (identity rows of P), P0 (the first
             guess, columns = the level-m DOFs), parts (the rank-one terms of the groups handled here)
    cell     the level-m cell size 2^m h;  origin: the corner of the grid of cells (the body's)
    """

    def __init__(self, patches, cell: float, origin: np.ndarray, m: int, dof: int):
        K, kept, P0, parts = patches.K, patches.kept, patches.P0, patches.parts
        self.K, self.points, self.kept, self.P0, self.parts = K, patches.points, kept, P0, parts
        self.m, self.dof, self.cell, self.origin = m, dof, cell, origin
        is_free = np.ones(K.shape[0], dtype=bool)
        is_free[kept] = False
        self.is_free = is_free
        self.free = np.flatnonzero(is_free)
        self.HP0 = sp.csr_matrix(parts.H @ P0)
        for A in (self.K, self.HP0, parts.H):  # no duplicate entries: `gather_rows` writes each once
            A.sum_duplicates()
        self._position = np.full(K.shape[0], -1, dtype=np.int64)  # scratch of `_block`, all -1 between uses
        self.seconds = 0.0
        self.factors = PatchFactors()

    def correction(self, radius: int, group: int | None = None) -> sp.csr_matrix:
        """sum_G Q_G over the groups of this builder's terms (rows: its nodes' DOFs)."""
        t0 = time.perf_counter()
        if self.parts.H.shape[0] == 0:  # a rank whose groups are all another's
            return sp.csr_matrix(self.P0.shape)
        group = group or max(1, radius // 2)
        size = self.cell * group
        key = cell_keys(np.floor((self.parts.centres - self.origin) / size).astype(np.int64))
        order = np.argsort(key, kind="stable")
        starts = np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1]])
        stops = np.r_[starts[1:], len(order)]
        centres = np.array([np.floor((self.parts.centres[order[a]] - self.origin) / size) for a in starts])
        centres = self.origin + (centres + 0.5) * size
        tree = cKDTree(self.points)
        reach = 0.5 * size + radius * self.cell + 1e-9 * self.cell
        patches = tree.query_ball_point(centres, reach, p=np.inf) if len(starts) else []
        sums: list[sp.csr_matrix] = []  # partial sums of the batches (`add_partial`)
        batch: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        # Many small dense factorizations: a threaded BLAS only adds its start-up (and, on a busy
        # machine, spin-waiting threads: 26 ms instead of 0.1 ms a solve, measured) to each.
        with threadpool_limits(1, user_api="blas"):
            entries = 0
            for g, (a, b) in enumerate(zip(starts, stops)):
                batch.append(self._corrector(order[a:b], np.asarray(patches[g], dtype=np.int64)))
                entries += batch[-1][2].size
                if entries >= BATCH_ENTRIES or g == len(starts) - 1:  # bounded memory of the triplets
                    add_partial(sums, assemble_triplets(batch, self.P0.shape))
                    batch, entries = [], 0
        Q = sp.csr_matrix(self.P0.shape)
        for partial in sums:
            Q = Q + partial
        self.seconds = time.perf_counter() - t0
        return Q

    def _corrector(self, rows: np.ndarray, patch_nodes: np.ndarray):
        """-(K_ff on the patch)^-1 (K_G P_0)_f for the terms `rows` of one group G, as COO parts.
        The small blocks are gathered with numpy (`gather_rows`, `_block`): scipy's fancy
        indexing cost about 1 ms a call, 55 % of a level's build at radius 1 (measured)."""
        touched, H_d = gather_rows(self.parts.H, rows)
        columns, M_d = gather_rows(self.HP0, rows)
        free = self.is_free[touched]
        free_touched = touched[free]
        if len(free_touched) == 0 or len(columns) == 0:
            return free_touched, columns, np.zeros((len(free_touched), len(columns)))
        # (K_G P_0) on the free DOFs it touches: small dense products.
        B = H_d[:, free].T @ (self.parts.s[rows, None] * M_d)
        nodes = np.union1d(patch_nodes, touched // self.dof)
        dofs = (self.dof * nodes[:, None] + np.arange(self.dof)).ravel()
        patch = dofs[self.is_free[dofs]]
        rhs = np.zeros((len(patch), len(columns)))
        rhs[np.searchsorted(patch, free_touched)] = -B
        block = self._block(patch) if len(patch) <= DENSE_PATCH else self.K[patch][:, patch]
        return patch, columns, self.factors.solve(block, rhs)

    def _block(self, dofs: np.ndarray) -> np.ndarray:
        """K[dofs][:, dofs] as a dense array (dofs increasing)."""
        position = self._position
        position[dofs] = np.arange(len(dofs))
        try:
            row, col, values = row_entries(self.K, dofs)
            inside = position[col] >= 0
            out = np.zeros((len(dofs), len(dofs)))
            out[row[inside], position[col[inside]]] = values[inside]
        finally:
            position[dofs] = -1
        return out
