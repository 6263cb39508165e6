"""The distributed backend of the level-operator interface (linalg/operator_base.py): a PETSc Mat
(AIJ or dense) held across the ranks of its communicator, on one rank or many."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from peri_cg.linalg import petsc as pp
from peri_cg.linalg.local import DenseOperator, SparseOperator, dense_galerkin
from peri_cg.linalg.operator_base import LevelOperator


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
        part = SparseOperator(self._own_rows()[1]).extended_product(x)
        comm = self.mat.getComm()
        return part if comm.getSize() == 1 else np.concatenate(comm.tompi4py().allgather(part))

    def node_graph(self, dof: int) -> sp.coo_matrix:
        return SparseOperator(self.array).node_graph(dof)

    def row_block(self, rows) -> PetscOperator:
        """K[rows] (rows increasing), every column, distributed as K's columns (MatCreateSubMatrix)."""
        rows = np.asarray(rows)
        (r0, r1), (c0, c1) = self.mat.getOwnershipRange(), self.mat.getOwnershipRangeColumn()
        comm = self.mat.getComm()
        with pp.destroying(index_set(rows[(rows >= r0) & (rows < r1)], comm),
                           index_set(np.arange(c0, c1), comm)) as (row_set, col_set):
            return PetscOperator(self.mat.createSubMatrix(row_set, col_set))

    def dense_rows(self, rows) -> np.ndarray:
        """Rows `rows`, dense, on every rank: each rank reads the rows it owns and only those
        travel (the cost follows the region, not K)."""
        rows = np.asarray(rows, dtype=np.int64)
        lo, hi = self.mat.getOwnershipRange()
        mine = np.flatnonzero((rows >= lo) & (rows < hi))
        entries = [(i, *self.mat.getRow(int(rows[i]))) for i in mine]
        out = np.zeros((len(rows), self.shape[1]))
        for part in self.mat.getComm().tompi4py().allgather(entries):
            for i, cols, values in part:
                out[i, cols] = values
        return out

    def transpose_apply(self, x) -> np.ndarray:
        right, left = self.mat.createVecs()
        with pp.destroying(right, left):
            lo, hi = left.getOwnershipRange()
            left.setArray(np.asarray(x, dtype=float).ravel()[lo:hi])
            self.mat.multTranspose(left, right)
            return pp.gather_vector(right)

    def matmult(self, B: PetscOperator) -> PetscOperator:
        return PetscOperator(self.mat.matMult(B.mat))

    def transpose_matmult(self, B: PetscOperator) -> PetscOperator:
        return PetscOperator(self.mat.transposeMatMult(B.mat))

    def add(self, B: PetscOperator, alpha: float = 1.0) -> PetscOperator:
        from petsc4py import PETSc

        C = self.mat.duplicate(copy=True)
        C.axpy(alpha, B.mat, structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
        return PetscOperator(C)

    def diagonal_scale(self, left: np.ndarray) -> PetscOperator:
        B = self.mat.duplicate(copy=True)
        with pp.destroying(B.createVecLeft()) as v:
            lo, hi = v.getOwnershipRange()
            v.setArray(np.asarray(left, dtype=float)[lo:hi])
            B.diagonalScale(L=v)
        return PetscOperator(B)

    def galerkin(self, P: LevelOperator, KP: LevelOperator | None = None, block_size: int = 1,
                 tiles: np.ndarray | None = None) -> LevelOperator:
        """MatTransposeMatMult with a given K P (the localized certificate's residual), else MatPtAP
        (1.56 / 1.14 s on 1 / 2 ranks against 1.85 / 1.81 s for the pair on a 410k-DOF plate, and
        less memory on 2 ranks, measured); then the symmetric copy (petsc.symmetric_copy)."""
        if not isinstance(P, PetscOperator):
            return dense_galerkin(self, P)
        G = P.mat.transposeMatMult(KP.mat) if KP is not None else self.mat.ptap(P.mat)
        return PetscOperator(pp.symmetric_copy(G))

    def scaled_abs_row_sums(self, scale: np.ndarray) -> np.ndarray:
        """Each rank its own rows' sums (`scale` is whole on every rank), gathered."""
        first, rows = self._own_rows()
        scale = np.asarray(scale, dtype=float)
        part = scale[first:first + rows.shape[0]] * (abs(rows) @ scale)
        return np.concatenate(self.mat.getComm().tompi4py().allgather(part))

    def norm_upper(self, rows: np.ndarray | None = None) -> float:
        """min(||R||_F, sqrt(||R||_1 ||R||_inf)) of R = K[rows] (bounds.norm_upper), from each
        rank's own rows: no copy of K."""
        from peri_cg.linalg.bounds import norm_upper

        first, local = self._own_rows()
        if rows is not None:
            local = local[np.flatnonzero(np.asarray(rows)[first:first + local.shape[0]])]
        return norm_upper(local, self.mat.getComm().tompi4py())

    def local_entries(self, comm=None, block_size: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This rank's own rows of the Mat (global indices), without gathering."""
        first, rows = self._own_rows()
        coo = rows.tocoo()
        keep = coo.data != 0
        return coo.row[keep] + first, coo.col[keep].astype(np.int64), coo.data[keep]

    def _own_rows(self) -> tuple[int, sp.csr_matrix]:
        """(the first row this rank owns, its rows as scipy CSR with global columns) of an AIJ Mat."""
        first, stop = self.mat.getOwnershipRange()
        indptr, indices, data = self.mat.getValuesCSR()
        return first, sp.csr_matrix((data, indices, indptr), shape=(stop - first, self.shape[1]))

    def norm_inf(self) -> float:
        from petsc4py import PETSc

        return float(self.mat.norm(PETSc.NormType.INFINITY))

    def certified_lambda_min(self) -> float:
        from peri_cg.linalg.bounds import certified_lambda_min_mat

        return certified_lambda_min_mat(self.mat)

    def largest_eigenvalue(self) -> float:
        from peri_cg.linalg.bounds import extreme_eigenvalue

        return extreme_eigenvalue(self.mat, largest=True)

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

    def __repr__(self) -> str:  # a destroyed Mat is not asked (an error report may print a closed level)
        return super().__repr__() if self.mat.handle else "PetscOperator(destroyed)"


def index_set(indices: np.ndarray, comm):
    """A PETSc index set of these global indices on `comm` (the caller destroys it)."""
    from petsc4py import PETSc

    return PETSc.IS().createGeneral(np.asarray(indices).astype(PETSc.IntType), comm=comm)
