"""The exact Schur complement K* = K_cc - K_cf K_ff^-1 K_fc applied matrix-free.

    K* v = K_cc v + K_cf y,   K_ff y = -K_fc v   (conjugate gradients, preconditioned)

K_ff (the excluded block of a sparse K) is well conditioned on a coarsening step (cond 6 on a
homogeneous plate, 13 clamped on one side, 6e3 at stiffness contrast 1e3), so each product costs
a few dozen sparse products of K_ff: O(N) at the tolerance `rtol` of the inner solves. The inner
solves are PETSc KSP cg under the options prefix `prefix` (default preconditioner: Jacobi; e.g.
``-implicit_l1_inner_pc_type gamg``). Nothing of size n_c^2 is ever formed.

K is scipy (one process) or a distributed PETSc Mat: then the four blocks are distributed
sub-matrices (PetscOperator.block) and the inner CG runs across the ranks; products take and give
whole vectors on every rank (the level's vectors, O(n_m), are replicated like the solutions).

`ImplicitSchur` is a LevelOperator: products, blocks (a block costs one product per column or
row, whichever is fewer), a PETSc shell Mat for outer Krylov solves, with `preconditioner` (any
LevelOperator close to K*, e.g. the localized level) as the Pmat the outer PC factors.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from peri_cg.errors import SolverError
from peri_cg.linalg import petsc as pp
from peri_cg.linalg.operator import LevelOperator, PetscOperator, as_operator


class ImplicitSchur(LevelOperator):
    kind = "implicit"
    stored = False

    def __init__(self, K, kept: np.ndarray, preconditioner: LevelOperator, rtol: float = 1e-10,
                 prefix: str = "implicit_inner_"):
        whole = as_operator(K)  # scipy: blocks in scipy; a distributed PETSc Mat: distributed blocks
        self.kept = np.asarray(kept)
        self.free = np.setdiff1d(np.arange(whole.n), self.kept)
        self.K_cc, self.K_cf, self.K_fc, self.K_ff = (whole.block(rows, cols) for rows, cols in (
            (self.kept, self.kept), (self.kept, self.free), (self.free, self.kept), (self.free, self.free)))
        self.preconditioner = preconditioner
        self.rtol, self.prefix = rtol, prefix
        self.inner_iterations = 0
        self.products = 0
        self._ksp = self._A = None

    # -- the inner solver ------------------------------------------------------------------------
    def _inner(self):
        """The inner KSP (cg, Jacobi) on K_ff: on one process for a scipy K, across the ranks of a
        distributed one (its own sub-matrix, not copied)."""
        from petsc4py import PETSc

        if self._ksp is None:
            self._A = self.K_ff.mat if isinstance(self.K_ff, PetscOperator) else self.K_ff.to_petsc(PETSc.COMM_SELF)
            self._ksp = PETSc.KSP().create(self._A.getComm())
            self._ksp.setOptionsPrefix(self.prefix)
            self._ksp.setOperators(self._A)
            self._ksp.setType("cg")
            self._ksp.getPC().setType("jacobi")
            self._ksp.setTolerances(rtol=self.rtol, atol=0.0, max_it=10000)
            self._ksp.setFromOptions()
        return self._ksp

    def solve_ff(self, rhs: np.ndarray) -> np.ndarray:
        """K_ff^-1 rhs (a vector or columns) by the inner CG."""
        ksp = self._inner()
        rhs = np.asarray(rhs, dtype=float)
        columns = rhs.reshape(len(self.free), -1)
        out = np.empty_like(columns)
        with pp.destroying(*self._A.createVecs()) as (x, b):
            lo, hi = b.getOwnershipRange()
            for j in range(columns.shape[1]):
                b.setArray(columns[lo:hi, j])
                x.set(0.0)
                ksp.solve(b, x)
                if ksp.getConvergedReason() < 0:
                    raise SolverError(f"the inner solve of the implicit level did not converge: reason "
                                      f"{ksp.getConvergedReason()} after {ksp.getIterationNumber()} iterations "
                                      f"(options prefix -{self.prefix})")
                self.inner_iterations += ksp.getIterationNumber()
                out[:, j] = pp.gather_vector(x)
        return out.reshape(rhs.shape)

    def destroy(self):
        if self._ksp is not None:
            self._ksp.destroy()
            if not isinstance(self.K_ff, PetscOperator):  # else _A is K_ff's own Mat, destroyed below
                self._A.destroy()
            self._ksp = self._A = None
        for block in (self.K_cc, self.K_cf, self.K_fc, self.K_ff):
            if isinstance(block, PetscOperator):
                block.destroy()

    # -- the LevelOperator interface -------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return (len(self.kept), len(self.kept))

    @property
    def array(self):
        raise TypeError("an implicit level has no stored matrix: use its products (op @ x) or blocks")

    def __matmul__(self, x):
        x = np.asarray(x, dtype=float)
        self.products += 1 if x.ndim == 1 else x.shape[1]
        y = self.solve_ff(-(self.K_fc @ x))
        return self.K_cc @ x + self.K_cf @ y

    def __rmatmul__(self, x):  # x @ K* = (K* x^T)^T: K* is symmetric
        return (self @ np.asarray(x).T).T

    def block(self, rows, cols) -> LevelOperator:
        from peri_cg.linalg.operator import DenseOperator

        return DenseOperator(self.dense_block(rows, cols))

    def dense_block(self, rows, cols) -> np.ndarray:
        rows, cols = np.atleast_1d(rows), np.atleast_1d(cols)
        if len(cols) <= len(rows):
            unit = np.zeros((self.n, len(cols)))
            unit[cols, np.arange(len(cols))] = 1.0
            return (self @ unit)[rows]
        unit = np.zeros((self.n, len(rows)))
        unit[rows, np.arange(len(rows))] = 1.0
        return (self @ unit)[cols].T

    def to_dense(self) -> np.ndarray:
        return self @ np.eye(self.n)

    def diagonal(self) -> np.ndarray:
        """The preconditioner's diagonal: for the localized level, an upper bound of K*'s
        (K^m >= K* in the Loewner order), positive exactly where the DOF has stiffness."""
        return self.preconditioner.diagonal()

    def scaled(self, d: np.ndarray):
        raise TypeError("an implicit level is not scaled; solve it with an outer Krylov method")

    @property
    def nonzeros(self) -> int:
        return 0

    @property
    def memory_bytes(self) -> int:
        return int(sum(B.memory_bytes for B in (self.K_cc, self.K_cf, self.K_fc, self.K_ff)))

    def symmetry_error(self) -> float:
        rng = np.random.default_rng(0)
        u, v = rng.standard_normal(self.n), rng.standard_normal(self.n)
        a, b = u @ (self @ v), v @ (self @ u)
        return float(abs(a - b) / max(abs(a), abs(b), 1e-300))

    def node_graph(self, dof: int) -> sp.coo_matrix:
        return self.preconditioner.node_graph(dof)

    def factor(self, prefix: str = "refine_", comm=None):
        raise TypeError("an implicit level is solved iteratively (peri_cg.solvers.problem.solve)")

    def factor_solver(self, comm) -> str:
        return "iterative"

    def schur(self, keep, prefix: str = "schur_"):
        raise TypeError("an implicit level has no stored matrix to condense further")

    def to_petsc(self, comm, block_size: int = 1, prefix: str | None = None):
        """A PETSc shell Mat (MATPYTHON) on `comm` whose product is this operator's."""
        from petsc4py import PETSc

        first, stop = pp.node_range(self.n // block_size, comm)
        rows = (stop - first) * block_size
        A = PETSc.Mat().createPython(((rows, self.n), (rows, self.n)), context=_Shell(self), comm=comm)
        A.setUp()
        if prefix:
            A.setOptionsPrefix(prefix)
        return A


class _Shell:
    """petsc4py's MATPYTHON context: y = K* x, gathered and scattered over the ranks."""

    def __init__(self, operator: ImplicitSchur):
        self.operator = operator

    def mult(self, mat, x, y):
        full = pp.gather_vector(x)
        lo, hi = y.getOwnershipRange()
        y.setArray((self.operator @ full)[lo:hi])
