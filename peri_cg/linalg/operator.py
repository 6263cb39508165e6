"""The level-operator type: one interface over scipy sparse, dense numpy and distributed PETSc matrices.

A hierarchy's levels hold their stiffness as a `LevelOperator`; everything downstream (solves,
spectra, transfers, caches, reports) asks the operator, never the type of its storage:

    block(rows, cols)      the sub-operator K[rows][:, cols], same kind
    dense_block(rows, cols)  the same as a dense ndarray
    diagonal()             (n,) ndarray
    op @ x                 product with a vector or a block of columns (ndarray out)
    extended_product(x)    the same accumulated in extended precision (np.longdouble out), for
                           residuals and Rayleigh quotients that cancel (refinement, reactions)
    scaled(d)              diag(d) K diag(d), same kind
    nonzeros, memory_bytes, symmetry_error()
    node_graph(dof)        the (n_nodes, n_nodes) graph of nonzero blocks (for the body's pieces)
    factor(prefix)         a factorization for repeated solves (MUMPS or LAPACK, see factor.py)
    factor_solver(comm)    PETSc's direct solver for the Mat of to_petsc(comm): "mumps" (AIJ),
                           "petsc" (LAPACK, SEQDENSE) or "scalapack"
    schur(keep)            the dense Schur complement onto `keep` (MUMPS's own, or LAPACK)
    to_petsc(comm, block_size, prefix)  a new PETSc Mat, this rank's rows of a node-range split;
                           the caller destroys it (or uses `petsc.destroying`)
    array                  the storage itself (scipy CSR or ndarray) for files and tests

`as_operator` is the one place that looks at the storage type. A `PetscOperator` wraps a
distributed Mat (it is never gathered except where a method says so).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from peri_cg.linalg import petsc as pp


class LevelOperator:
    """Interface; see the module docstring. Subclasses store `array` and implement the methods."""

    kind = "abstract"
    stored = True  # whether `array` holds the matrix (a matrix-free operator has none to save)
    __array_ufunc__ = None  # ndarray @ operator defers to __rmatmul__

    @property
    def shape(self) -> tuple[int, int]:
        return self.array.shape

    @property
    def n(self) -> int:
        return self.shape[0]

    def dense_block(self, rows, cols) -> np.ndarray:
        return self.block(rows, cols).to_dense()

    def extended_product(self, x) -> np.ndarray:
        """K x with the products and sums in extended precision (np.longdouble: a 64-bit
        significand on x86-64, unit round-off 5.4e-20), as np.longdouble. For a residual K u - f
        or a Rayleigh quotient v^T K v whose terms cancel (a clamped end's reaction, the smallest
        eigenvalue of an ill-conditioned block): in working precision their round-off is eps times
        |K| |x|, so they vary with the factorization that produced u or v. The default (an
        operator known only by its products: matrix-free, distributed) is the working-precision
        product; where np.longdouble is double the same holds."""
        return np.asarray(self @ x, dtype=np.longdouble)

    def __rmatmul__(self, x):
        return np.asarray(x) @ self.array

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.shape[0]} x {self.shape[1]}, {self.nonzeros} nonzeros)"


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


class PetscOperator(LevelOperator):
    """A distributed PETSc Mat (AIJ or dense), held across the ranks of its communicator.

    Products, the diagonal and counts are collective and distributed; `array`, `block` and
    `dense_block` gather (small blocks and tests only).
    """

    kind = "petsc"

    def __init__(self, A):
        self.mat = A

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.mat.getSize())

    @property
    def array(self) -> sp.csr_matrix:
        return pp.gather_matrix(self.mat)

    def block(self, rows, cols) -> LevelOperator:
        """K[rows][:, cols]: distributed (each rank keeps its own rows and columns of the block,
        MatCreateSubMatrix) for increasing index sets; gathered (scipy) otherwise."""
        from petsc4py import PETSc

        rows, cols = np.asarray(rows), np.asarray(cols)
        if not all(len(i) and np.all(np.diff(i) > 0) for i in (rows, cols)):
            return SparseOperator(self.array[rows][:, cols])
        (r0, r1), (c0, c1) = self.mat.getOwnershipRange(), self.mat.getOwnershipRangeColumn()
        comm = self.mat.getComm()
        with pp.destroying(index_set(rows[(rows >= r0) & (rows < r1)], comm),
                           index_set(cols[(cols >= c0) & (cols < c1)], comm)) as (row_set, col_set):
            return PetscOperator(self.mat.createSubMatrix(row_set, col_set))

    def to_dense(self) -> np.ndarray:
        return self.array.toarray()

    def diagonal(self) -> np.ndarray:
        with pp.destroying(self.mat.getDiagonal()) as d:
            return pp.gather_vector(d)

    def __matmul__(self, x):
        x = np.asarray(x, dtype=float)
        columns = x.reshape(self.shape[1], -1)  # a block (operator.block) need not be square
        out = np.empty((self.shape[0], columns.shape[1]))
        with pp.destroying(*self.mat.createVecs()) as (right, left):
            lo, hi = right.getOwnershipRange()
            for j in range(columns.shape[1]):
                right.setArray(columns[lo:hi, j])
                self.mat.mult(right, left)
                out[:, j] = pp.gather_vector(left)
        return out[:, 0] if x.ndim == 1 else out

    def scaled(self, d: np.ndarray) -> PetscOperator:
        B = self.mat.duplicate(copy=True)
        with pp.destroying(B.createVecRight()) as v:
            lo, hi = v.getOwnershipRange()
            v.setArray(np.asarray(d, dtype=float)[lo:hi])
            B.diagonalScale(v, v)
        return PetscOperator(B)

    @property
    def nonzeros(self) -> int:
        from petsc4py import PETSc

        return int(self.mat.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"])

    @property
    def memory_bytes(self) -> int:
        from petsc4py import PETSc

        return int(self.mat.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["memory"])

    def symmetry_error(self) -> float:
        """||K - K^T||_F / ||K||_F, distributed (MatTranspose, MatAXPY, MatNorm)."""
        from petsc4py import PETSc

        with pp.destroying(self.mat.transpose(PETSc.Mat())) as D:  # out=: 3.18 transposes in place otherwise
            D.axpy(-1.0, self.mat, structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
            return float(D.norm(PETSc.NormType.FROBENIUS) / self.mat.norm(PETSc.NormType.FROBENIUS))

    def extended_product(self, x) -> np.ndarray:
        """`LevelOperator.extended_product` distributed: each rank forms its own rows in extended
        precision (as SparseOperator does), and the rows are gathered."""
        if self.mat.getType() not in ("seqaij", "mpiaij"):
            return super().extended_product(x)
        first, stop = self.mat.getOwnershipRange()
        indptr, indices, data = self.mat.getValuesCSR()  # this rank's rows, global columns
        rows = SparseOperator(sp.csr_matrix((data, indices, indptr), shape=(stop - first, self.shape[1])))
        part = rows.extended_product(x)
        comm = self.mat.getComm()
        return part if comm.getSize() == 1 else np.concatenate(comm.tompi4py().allgather(part))

    def node_graph(self, dof: int) -> sp.coo_matrix:
        return SparseOperator(self.array).node_graph(dof)

    def factor(self, prefix: str = "refine_", comm=None):
        return SparseOperator(self.array).factor(prefix, comm)

    def schur(self, keep: np.ndarray, prefix: str = "schur_") -> DenseOperator:
        return SparseOperator(self.array).schur(keep, prefix)

    def factor_solver(self, comm) -> str:
        same = comm.getSize() == self.mat.getComm().getSize()  # else to_petsc builds an AIJ
        return {"seqdense": "petsc", "scalapack": "scalapack"}.get(self.mat.getType(), "mumps") if same else "mumps"

    def to_petsc(self, comm, block_size: int = 1, prefix: str | None = None):
        if comm.getSize() != self.mat.getComm().getSize():
            return SparseOperator(self.array).to_petsc(comm, block_size, prefix)
        A = self.mat.duplicate(copy=True)
        if prefix:
            A.setOptionsPrefix(prefix)
        return A

    def destroy(self):
        self.mat.destroy()


def index_set(indices: np.ndarray, comm):
    """A PETSc index set of these global indices on `comm` (the caller destroys it)."""
    from petsc4py import PETSc

    return PETSc.IS().createGeneral(np.asarray(indices).astype(PETSc.IntType), comm=comm)


def as_operator(K) -> LevelOperator:
    """Wrap a stiffness: an operator stays as it is, scipy sparse becomes CSR, a PETSc Mat is
    wrapped distributed, anything else is a dense ndarray. The one type dispatch of the package."""
    if isinstance(K, LevelOperator):
        return K
    if sp.issparse(K):
        return SparseOperator(K)
    if type(K).__module__.startswith("petsc4py"):
        return PetscOperator(K)
    return DenseOperator(K)
