"""The one-process backend of the level-operator interface (linalg/operator_base.py): scipy CSR
(`SparseOperator`: level 0 and sparse coarse levels) and numpy (`DenseOperator`: exact levels)."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from peri_cg.linalg import petsc as pp
from peri_cg.linalg.operator_base import LevelOperator


class SparseOperator(LevelOperator):
    """scipy CSR storage (level 0, and sparse coarse levels)."""

    kind = "sparse"

    def __init__(self, K):
        self.array = sp.csr_matrix(K)

    def block(self, rows, cols) -> SparseOperator:
        return SparseOperator(self.array[rows][:, cols])

    def to_dense(self) -> np.ndarray:
        return self.array.toarray()

    def diagonal(self) -> np.ndarray:
        return np.asarray(self.array.diagonal())

    def __matmul__(self, x):
        return self.array @ x

    def extended_product(self, x) -> np.ndarray:
        # By blocks of about 2M stored entries: a widened copy of the whole of a large K would
        # cost 16 bytes per entry on top of it.
        K, x = self.array, np.asarray(x, dtype=np.longdouble)
        out = np.empty((K.shape[0],) + x.shape[1:], dtype=np.longdouble)
        edges = np.unique(np.r_[0, np.searchsorted(K.indptr, np.arange(1 << 21, K.nnz, 1 << 21)), K.shape[0]])
        for first, stop in zip(edges[:-1], edges[1:]):
            out[first:stop] = K[first:stop].astype(np.longdouble) @ x
        return out

    def scaled(self, d: np.ndarray) -> SparseOperator:
        return SparseOperator(sp.diags(d) @ self.array @ sp.diags(d))

    @property
    def nonzeros(self) -> int:
        return int(self.array.nnz)

    @property
    def memory_bytes(self) -> int:
        K = self.array
        return int(K.data.nbytes + K.indices.nbytes + K.indptr.nbytes)

    def symmetry_error(self) -> float:
        return float(sp.linalg.norm(self.array - self.array.T) / sp.linalg.norm(self.array))

    def node_graph(self, dof: int) -> sp.coo_matrix:
        coo = self.array.tocoo()
        keep = coo.data != 0
        n = self.n // dof
        return sp.coo_matrix((np.ones(int(keep.sum())), (coo.row[keep] // dof, coo.col[keep] // dof)), shape=(n, n))

    def row_block(self, rows) -> SparseOperator:
        return SparseOperator(self.array[np.asarray(rows)])

    def dense_rows(self, rows) -> np.ndarray:
        return self.array[np.asarray(rows)].toarray()

    def transpose_apply(self, x) -> np.ndarray:
        return self.array.T @ np.asarray(x, dtype=float)

    def matmult(self, B: LevelOperator) -> SparseOperator:
        return SparseOperator(self.array @ B.array)

    def transpose_matmult(self, B: LevelOperator) -> SparseOperator:
        return SparseOperator(self.array.T @ B.array)

    def add(self, B: LevelOperator, alpha: float = 1.0) -> SparseOperator:
        return SparseOperator(self.array + alpha * B.array)

    def diagonal_scale(self, left: np.ndarray) -> SparseOperator:
        return SparseOperator(sp.diags(np.asarray(left, dtype=float)) @ self.array)

    def galerkin(self, P: LevelOperator, KP: LevelOperator | None = None, block_size: int = 1,
                 tiles: np.ndarray | None = None) -> LevelOperator:
        """P^T (K P), symmetrized. With `tiles` (a label per row: rows close in space share one),
        P of at least TILED_FROM nonzeros and a coarse level whose dense K^m fits
        DENSE_GALERKIN_BYTES, by dense GEMMs over the tiles (`tiled_galerkin`: 3.9x faster than CSR
        on the seed's bar at radius 8); otherwise with `block_size` (the DOFs per node) > 1 on
        scipy's block CSR (dense node-by-node blocks: 1.2-1.3x faster than CSR); the same entries
        to 3e-15 (benchmarks/bench_galerkin.py, docs/performance.md)."""
        if not isinstance(P, SparseOperator):
            return dense_galerkin(self, P)
        KP = self.array @ P.array if KP is None else KP.array
        if tiles is not None and P.array.nnz >= TILED_FROM and 8.0 * P.shape[1] ** 2 <= DENSE_GALERKIN_BYTES:
            G = sp.csr_matrix(tiled_galerkin(sp.csr_matrix(P.array), sp.csr_matrix(KP), tiles))
        elif block_size > 1 and P.shape[0] % block_size == 0 and P.shape[1] % block_size == 0:
            blocks = (block_size, block_size)
            G = sp.csr_matrix(P.array.T.tobsr(blocks) @ sp.csr_matrix(KP).tobsr(blocks))
            G.eliminate_zeros()  # the zeros inside node blocks: the same entries as the CSR product
        else:
            G = sp.csr_matrix(P.array.T @ KP)
        return SparseOperator(0.5 * (G + G.T))

    def scaled_abs_row_sums(self, scale: np.ndarray) -> np.ndarray:
        return scale * (abs(self.array) @ scale)

    def norm_upper(self, rows: np.ndarray | None = None) -> float:
        from peri_cg.linalg.bounds import norm_upper

        return norm_upper(self.array if rows is None else self.array[np.asarray(rows)])

    def certified_lambda_min(self) -> float:
        from peri_cg.linalg.bounds import certified_lambda_min

        return certified_lambda_min(self.array)

    def largest_eigenvalue(self) -> float:
        from peri_cg.linalg.bounds import largest_eigenvalue

        return largest_eigenvalue(self.array)

    def factor(self, prefix: str = "refine_", comm=None):
        from peri_cg.linalg.factor import MumpsFactor

        return MumpsFactor(self.array, prefix, comm)

    def schur(self, keep: np.ndarray, prefix: str = "schur_") -> DenseOperator:
        from peri_cg.linalg.mumps import mumps_schur

        return DenseOperator(mumps_schur(self.array, keep, prefix))

    def factor_solver(self, comm) -> str:
        return "mumps"

    def to_petsc(self, comm, block_size: int = 1, prefix: str | None = None):
        first, stop = pp.node_range(self.n // block_size, comm)
        A = pp.matrix_from_rows(self.array[first * block_size:stop * block_size], self.n, block_size, comm)
        if prefix:
            A.setOptionsPrefix(prefix)
        return A


class DenseOperator(LevelOperator):
    """Dense ndarray storage (exact coarse levels)."""

    kind = "dense"

    def __init__(self, K):
        self.array = np.asarray(K)

    def block(self, rows, cols) -> DenseOperator:
        return DenseOperator(self.array[np.ix_(rows, cols)])

    def to_dense(self) -> np.ndarray:
        return self.array

    def diagonal(self) -> np.ndarray:
        return np.diag(self.array).copy()

    def __matmul__(self, x):
        return self.array @ x

    def extended_product(self, x) -> np.ndarray:
        # By blocks of rows: the widened copy of the whole matrix would take twice its memory.
        x = np.asarray(x, dtype=np.longdouble)
        out = np.empty((self.n,) + x.shape[1:], dtype=np.longdouble)
        step = max(1, (1 << 21) // max(self.shape[1], 1))
        for first in range(0, self.n, step):
            out[first:first + step] = self.array[first:first + step].astype(np.longdouble) @ x
        return out

    def scaled(self, d: np.ndarray) -> DenseOperator:
        return DenseOperator(self.array * np.outer(d, d))

    @property
    def nonzeros(self) -> int:
        return int(np.count_nonzero(self.array))

    @property
    def memory_bytes(self) -> int:
        return int(self.array.nbytes)

    def symmetry_error(self) -> float:
        return float(np.linalg.norm(self.array - self.array.T) / np.linalg.norm(self.array))

    def node_graph(self, dof: int) -> sp.coo_matrix:
        rows, cols = np.nonzero(self.array)
        n = self.n // dof
        return sp.coo_matrix((np.ones(len(rows)), (rows // dof, cols // dof)), shape=(n, n))

    def row_block(self, rows) -> DenseOperator:
        return DenseOperator(self.array[np.asarray(rows)])

    def dense_rows(self, rows) -> np.ndarray:
        return self.array[np.asarray(rows)]

    def transpose_apply(self, x) -> np.ndarray:
        return self.array.T @ np.asarray(x, dtype=float)

    def scaled_abs_row_sums(self, scale: np.ndarray) -> np.ndarray:
        return scale * (np.abs(self.array) @ scale)

    def galerkin(self, P: LevelOperator, KP: LevelOperator | None = None, block_size: int = 1,
                 tiles: np.ndarray | None = None) -> DenseOperator:
        return dense_galerkin(self, P)

    def factor(self, prefix: str = "refine_", comm=None):
        from peri_cg.linalg.factor import CholeskyFactor

        return CholeskyFactor(self.array)

    def schur(self, keep: np.ndarray, prefix: str = "schur_") -> DenseOperator:
        from peri_cg.linalg.dense import dense_schur

        return DenseOperator(dense_schur(self.array, keep))

    def factor_solver(self, comm) -> str:
        return "petsc" if comm.getSize() == 1 else "scalapack"

    def to_petsc(self, comm, block_size: int = 1, prefix: str | None = None):
        """SEQDENSE on one rank (LAPACK), ScaLAPACK on several: dense products stay BLAS calls."""
        first, stop = pp.node_range(self.n // block_size, comm)
        A = pp.dense_matrix(self.array[first * block_size:stop * block_size], self.n, comm)
        if prefix:
            A.setOptionsPrefix(prefix)
        return A


def dense_galerkin(K: LevelOperator, P: LevelOperator) -> DenseOperator:
    """Symmetric P^T K P as a dense operator, for a dense P or K (any K known by its products)."""
    S = P.to_dense()
    G = S.T @ (K @ S)
    return DenseOperator(0.5 * (G + G.T))


DENSE_GALERKIN_BYTES = 2**30  # a coarse level up to this dense size (11,585 DOFs) may be formed dense by tiles
# ... and only from this many nonzeros of P (the seed's bar at radius 4 has 2.7 M), where the product
# is most of a level's build: the tiles sum in another order than PETSc's product, and a small
# level's smallest eigenvalues then agree with the distributed route's to about 1e-12 of lambda_max,
# not closer (tests/test_stages.py compares them at 1e-12 on a small plate).
TILED_FROM = 1_000_000


def tiled_galerkin(P: sp.csr_matrix, KP: sp.csr_matrix, tiles: np.ndarray) -> np.ndarray:
    """P^T (K P) as a dense array, by one dense GEMM per tile of rows: the rows of a tile (of
    points close in space) touch few columns of P and of K P, so their blocks are dense and small
    and the product runs at BLAS-3 speed; each tile's block is added into the result where its
    columns are. The tiles' size is the caller's (the localized method: 8 coarse cells)."""
    order = np.argsort(tiles, kind="stable")
    edges = np.flatnonzero(np.r_[True, np.diff(tiles[order]) != 0, True])
    P, KP = P[order], KP[order]
    G = np.zeros((P.shape[1], KP.shape[1]))
    for first, stop in zip(edges[:-1], edges[1:]):
        (a_cols, A), (b_cols, B) = (_dense_rows(M, first, stop) for M in (P, KP))
        if len(a_cols) and len(b_cols):
            G[np.ix_(a_cols, b_cols)] += A.T @ B
    return G


def _dense_rows(M: sp.csr_matrix, first: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
    """(the columns rows first..stop-1 of CSR M touch, those rows dense on them)."""
    lo, hi = M.indptr[first], M.indptr[stop]
    columns, position = np.unique(M.indices[lo:hi], return_inverse=True)
    out = np.zeros((stop - first, len(columns)))
    out[np.repeat(np.arange(stop - first), np.diff(M.indptr[first:stop + 1])), position] = M.data[lo:hi]
    return columns, out

