"""The patch solves of the localized method: small blocks gathered from CSR without scipy's
indexing overhead, their dense (or sparse) factorizations, the reuse of those factorizations
between patches with the same matrix (translated interiors), and the correctors' triplets summed
in bounded batches. coarsening/localized.py's Builder calls these; nothing here knows levels.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

DENSE_PATCH = 1500  # patches up to this many DOFs are solved by dense Cholesky (LAPACK), larger by SuperLU
BATCH_ENTRIES = 250_000  # corrector entries gathered (as COO triplets, 24 bytes each) before they are summed (6 MB: a fixed cost per rank)
CACHE_BYTES = 2**29  # factorizations kept for reuse (patches with the same matrix: translated interiors)


class PatchFactors:
    """Factorizations of patch blocks, reused for every patch with the same matrix.

    On a lattice, the interior patches of a level are translates of one another and their blocks of
    K_ff agree to round-off; the key (`_key`) is the block's structure and its values, row by row
    to 10 significant digits, so a translate reuses the factorization (the certified bound is
    computed afterwards from the actual P). A patch that covers the whole body is factored once
    for all its groups.
    """

    def __init__(self):
        self.factors: dict = {}
        self.bytes = 0
        self.hits = self.misses = 0

    def solve(self, A: sp.csr_matrix, rhs: np.ndarray) -> np.ndarray:
        key = self._key(A)
        factor = self.factors.get(key)
        if factor is None:
            self.misses += 1
            factor, size = _factor(A)
            if self.bytes + size <= CACHE_BYTES:
                self.factors[key] = factor
                self.bytes += size
        else:
            self.hits += 1
        return factor(rhs)

    @staticmethod
    def _key(A):
        """The block's size, pattern and values, each row's to 10 digits of that row's largest,
        with those largest to 10 significant digits. Per row, not of the whole block: a block may
        be another times a factor (a patch inside a stiffer material), and at a stiffness contrast
        the soft rows' entries lie far below the block's largest. Two blocks share a key only if
        their diagonally scaled matrices agree to 1e-10, which bounds what a reused factorization
        changes in a corrector; the contrast does not enter that bound."""
        if sp.issparse(A):
            A = sp.csr_matrix(A)
            A.sort_indices()
            rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
            largest = np.zeros(A.shape[0])
            np.maximum.at(largest, rows, np.abs(A.data))
            scaled = A.data / np.where(largest > 0, largest, 1.0)[rows]
            pattern = (hash(A.indptr.tobytes()), hash(A.indices.tobytes()))
        else:
            largest = np.abs(A).max(axis=1)
            scaled = A / np.where(largest > 0, largest, 1.0)[:, None]
            pattern = ()
        mantissa, exponent = np.frexp(largest)
        magnitude = np.stack([np.round(mantissa * 2.0**33), exponent]).astype(np.int64)
        return (A.shape[0], hash(magnitude.tobytes()), hash((np.round(scaled, 10) + 0.0).tobytes())) + pattern  # + 0.0: no -0.0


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


def _factor(A):
    """(solver x = A^-1 b, its bytes) for the SPD patch block A (a principal block of K_ff: SPD
    whenever K_ff is): dense (ndarray, or sparse up to DENSE_PATCH rows) by LAPACK Cholesky, else
    sparse LU."""
    if not sp.issparse(A) or A.shape[0] <= DENSE_PATCH:
        import scipy.linalg as la

        cho = la.cho_factor(A.toarray() if sp.issparse(A) else A, lower=True, check_finite=False)
        return (lambda rhs: la.cho_solve(cho, rhs, check_finite=False)), A.shape[0] ** 2 * 8
    lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A")
    return lu.solve, 12 * (lu.L.nnz + lu.U.nnz)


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
