"""Factorizations of symmetric K_ff for repeated solves: MUMPS (sparse) or LAPACK (dense).

``factor.solve(B)`` returns K^-1 B for a vector or a dense block of columns; `destroy()` frees a
MUMPS factorization at once (it holds far more memory than K), and a factor is also a context
manager. Made by `LevelOperator.factor`; the two classes share only this interface.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from peri_cg.errors import SolverError
from peri_cg.linalg.dense import cholesky
from peri_cg.linalg.mumps import WORKSPACE_ERRORS, WORKSPACE_RETRIES, check_mumps, mumps_factor


class CholeskyFactor:
    """LAPACK Cholesky of a dense SPD matrix (null pivots refused, see dense.cholesky)."""

    def __init__(self, K: np.ndarray, what: str = "K_ff"):
        self.n = K.shape[0]
        self._cho = cholesky(np.asarray(K), what)

    def solve(self, B: np.ndarray) -> np.ndarray:
        return la.cho_solve(self._cho, np.asarray(B, dtype=float), check_finite=False)

    def destroy(self):
        self._cho = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.destroy()
        return False


class MumpsFactor:
    """MUMPS LDL^T of a sparse symmetric matrix on `comm` (default COMM_SELF), options under `prefix`.

    MUMPS's null-pivot detection is on: a singular matrix is refused (SingularBlock), never
    factorized silently.
    """

    def __init__(self, K: sp.spmatrix, prefix: str = "refine_", comm=None):
        from petsc4py import PETSc

        comm = comm if comm is not None else PETSc.COMM_SELF
        if comm.getSize() > 1:
            raise ValueError("MumpsFactor holds whole matrices: give it a single-process communicator")
        self.n = K.shape[0]
        K = sp.csr_matrix(K)
        K.sort_indices()
        for workspace in WORKSPACE_RETRIES:  # MUMPS's workspace estimate can fall short: more, then more
            self._A = PETSc.Mat().createAIJ(K.shape, csr=(K.indptr.astype(PETSc.IntType),
                                                          K.indices.astype(PETSc.IntType), K.data), comm=comm)
            self._A.assemble()
            self._ksp = PETSc.KSP().create(comm)
            try:
                self._set_up(prefix, workspace)
                return
            except SolverError as error:
                self.destroy()
                if getattr(error, "infog", None) not in WORKSPACE_ERRORS or workspace == WORKSPACE_RETRIES[-1]:
                    raise
            except BaseException:
                self.destroy()
                raise

    def _set_up(self, prefix: str, workspace: int | None) -> None:
        from petsc4py import PETSc

        self._ksp.setOptionsPrefix(prefix)
        self._ksp.setOperators(self._A)
        self._ksp.setType("preonly")
        pc = self._ksp.getPC()
        pc.setType("cholesky")
        pc.setFactorSolverType("mumps")
        F = mumps_factor(pc, prefix)
        if workspace is not None:
            F.setMumpsIcntl(14, workspace)
        self._ksp.setFromOptions()
        try:
            self._ksp.setUp()
        except PETSc.Error as error:
            failure = SolverError(f"MUMPS factorization of K_ff failed: INFOG(1) = {F.getMumpsInfog(1)} "
                                  f"(options prefix -{prefix})")
            failure.infog = F.getMumpsInfog(1)
            raise failure from error
        check_mumps(F, f"K_ff ({self.n} DOFs)", prefix)

    def destroy(self):
        """Free the MUMPS factorization now (it holds the factors, often far more than K)."""
        if getattr(self, "_ksp", None) is not None:
            from petsc4py import PETSc

            if not PETSc.Sys.isFinalized():
                try:
                    self._ksp.getPC().getFactorMatrix().destroy()  # petsc4py's own reference to it
                except PETSc.Error:  # set-up failed before the factor existed
                    pass
                self._ksp.destroy()
                self._A.destroy()
            self._ksp = self._A = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.destroy()
        return False

    def __del__(self):
        try:
            self.destroy()
        except Exception:  # interpreter shutdown: PETSc may be gone already
            pass

    def solve(self, B: np.ndarray) -> np.ndarray:
        from petsc4py import PETSc

        B = np.asarray(B, dtype=float)
        columns = B.reshape(self.n, -1)
        if columns.shape[1] == 1:
            b, x = self._A.createVecLeft(), self._A.createVecRight()
            try:
                b.setArray(columns[:, 0])
                self._ksp.solve(b, x)
                return x.getArray().copy().reshape(B.shape)
            finally:
                b.destroy()
                x.destroy()
        # Many right-hand sides: one MatMatSolve on dense (column-major) blocks.
        rhs = PETSc.Mat().createDense(columns.shape, array=np.asfortranarray(columns), comm=PETSc.COMM_SELF)
        out = PETSc.Mat().createDense(columns.shape, comm=PETSc.COMM_SELF)
        try:
            out.setUp()
            self._ksp.getPC().getFactorMatrix().matSolve(rhs, out)
            return out.getDenseArray().copy().reshape(B.shape)
        finally:
            rhs.destroy()
            out.destroy()
