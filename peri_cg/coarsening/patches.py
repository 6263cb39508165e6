"""The patch solves of the localized method: small blocks gathered from CSR without scipy's
indexing overhead, their dense (or sparse) factorizations, the reuse of those factorizations
between patches with the same matrix (translated interiors), and the correctors' triplets summed
in bounded batches. coarsening/localized.py's Builder calls these; nothing here knows levels.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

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
