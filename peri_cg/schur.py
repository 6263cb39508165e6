"""Schur complements K_cc - K_cf K_ff^-1 K_fc: MUMPS for sparse K, LAPACK for dense K.

MUMPS computes the Schur complement inside its factorization (ICNTL(19)): PETSc exposes it as
MatFactorSetSchurIS / MatFactorCreateSchurComplement, which petsc4py 3.18 does not wrap, so the
two calls go through ctypes into the libpetsc that petsc4py itself loaded. The factorization is
LU on one process (PETSc.COMM_SELF): in PETSc 3.18 the Cholesky variant gave a wrong Schur
complement on 2 ranks. Both routes are checked against an independent dense computation in
tests/test_schur.py.

MUMPS's null-pivot detection (ICNTL(24)) is switched on: a singular K_ff (a piece of the body
that floats free of every retained node) is refused, never factorized silently.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import time

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

log = logging.getLogger(__name__)
_LIB = None


class SingularBlock(RuntimeError):
    """K_ff is singular: some excluded DOFs are not held by any retained DOF."""


def _libpetsc():
    """The libpetsc that petsc4py loaded (the same library instance: one PETSc state)."""
    global _LIB
    if _LIB is None:
        from petsc4py import PETSc  # noqa: F401  (loads libpetsc)

        name = None
        with open("/proc/self/maps") as maps:
            for line in maps:
                path = line.split()[-1]
                if "libpetsc" in path and ".so" in path:
                    name = path
                    break
        name = name or ctypes.util.find_library("petsc_real") or "libpetsc_real.so"
        lib = ctypes.CDLL(name)
        for fn in ("MatFactorSetSchurIS", "MatFactorCreateSchurComplement", "MatDenseGetArrayRead",
                   "MatDenseRestoreArrayRead", "MatDestroy", "MatGetSize"):
            getattr(lib, fn).restype = ctypes.c_int
        _LIB = lib
    return _LIB


def _check(code: int, what: str):
    if code != 0:
        raise RuntimeError(f"PETSc error {code} in {what}")


def mumps_schur(K: sp.spmatrix, keep: np.ndarray, prefix: str = "schur_", factor: str = "lu") -> np.ndarray:
    """Dense Schur complement of sparse K onto the DOFs `keep` (in that order), via MUMPS LU.

    Options under `prefix` (e.g. -schur_mat_mumps_icntl_14 50) reach the factorization.
    """
    from petsc4py import PETSc

    lib = _libpetsc()
    K = sp.csr_matrix(K)
    K.sort_indices()
    keep = np.asarray(keep, dtype=PETSc.IntType)
    n = K.shape[0]
    t0 = time.perf_counter()
    A = PETSc.Mat().createAIJ(K.shape, csr=(K.indptr.astype(PETSc.IntType), K.indices.astype(PETSc.IntType),
                                            K.data), comm=PETSc.COMM_SELF)
    A.assemble()
    pc = PETSc.PC().create(PETSc.COMM_SELF)
    pc.setOptionsPrefix(prefix)
    pc.setOperators(A)
    pc.setType(factor)
    pc.setFactorSolverType("mumps")
    pc.setFactorSetUpSolverType()
    F = pc.getFactorMatrix()
    F.setMumpsIcntl(24, 1)  # null pivot detection: a singular K_ff is reported in INFOG(28)
    index_set = PETSc.IS().createGeneral(keep, comm=PETSc.COMM_SELF)
    _check(lib.MatFactorSetSchurIS(ctypes.c_void_p(F.handle), ctypes.c_void_p(index_set.handle)),
           "MatFactorSetSchurIS")
    pc.setFromOptions()
    try:
        pc.setUp()
    except PETSc.Error as error:
        raise RuntimeError(f"MUMPS factorization for the Schur complement failed: INFOG(1) = "
                           f"{F.getMumpsInfog(1)}, INFOG(2) = {F.getMumpsInfog(2)}") from error
    null_pivots = F.getMumpsInfog(28)
    if null_pivots > 0:
        raise SingularBlock(f"K_ff is singular: MUMPS found {null_pivots} null pivot(s) among the "
                            f"{n - len(keep)} excluded DOFs; a piece of the body is not held by any "
                            f"retained node")
    S_ptr = ctypes.c_void_p()
    _check(lib.MatFactorCreateSchurComplement(ctypes.c_void_p(F.handle), ctypes.byref(S_ptr), None),
           "MatFactorCreateSchurComplement")
    try:
        values = ctypes.POINTER(ctypes.c_double)()
        _check(lib.MatDenseGetArrayRead(S_ptr, ctypes.byref(values)), "MatDenseGetArrayRead")
        m = len(keep)
        # PETSc dense storage is column-major with leading dimension m.
        S = np.ctypeslib.as_array(values, shape=(m, m)).T.copy()
        _check(lib.MatDenseRestoreArrayRead(S_ptr, ctypes.byref(values)), "MatDenseRestoreArrayRead")
    finally:
        lib.MatDestroy(ctypes.byref(S_ptr))
        pc.destroy()
        A.destroy()
        index_set.destroy()
    log.debug("MUMPS Schur complement %d -> %d DOFs in %.3f s", n, len(keep), time.perf_counter() - t0)
    return 0.5 * (S + S.T)


# A Cholesky pivot below this fraction of its own diagonal entry marks a null pivot: the pivot of a
# rigid mode is round-off (~1e-16 of the diagonal), of a genuine weak link O(1e-2) or larger.
NULL_PIVOT = 1e-11


def cholesky(K_ff: np.ndarray, what: str = "K_ff"):
    """LAPACK Cholesky factor of dense SPD K_ff; SingularBlock on a failed or null pivot."""
    try:
        factor = la.cho_factor(K_ff, lower=True, check_finite=False)
    except la.LinAlgError:
        factor = None
    if factor is not None:
        pivots = np.diag(factor[0]) ** 2 / np.diag(K_ff)
        n_null = int(np.count_nonzero(pivots < NULL_PIVOT))
    if factor is None or n_null:
        raise SingularBlock(f"{what} ({K_ff.shape[0]} excluded DOFs) is singular"
                            + (f" ({n_null} null pivot(s))" if factor is not None else "")
                            + ": a piece of the body is not held by any retained node")
    return factor


def dense_schur(K: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Dense Schur complement of dense symmetric K onto `keep` (LAPACK Cholesky of K_ff)."""
    K = np.asarray(K)
    free = np.setdiff1d(np.arange(K.shape[0]), keep)
    K_ff, K_fc = K[np.ix_(free, free)], K[np.ix_(free, keep)]
    factor = cholesky(K_ff)
    S = K[np.ix_(keep, keep)] - K_fc.T @ la.cho_solve(factor, K_fc, check_finite=False)
    return 0.5 * (S + S.T)


def schur(K, keep: np.ndarray) -> np.ndarray:
    """Schur complement onto `keep`: MUMPS for a sparse K, LAPACK for a dense one."""
    return mumps_schur(K, keep) if sp.issparse(K) else dense_schur(K, keep)


class Factor:
    """A factorization of symmetric K_ff for repeated solves: MUMPS (sparse) or LAPACK (dense).

    ``Factor(K).solve(B)`` returns K^-1 B for a vector or a dense block of columns.
    """

    def __init__(self, K, prefix: str = "refine_"):
        self.sparse = sp.issparse(K)
        self.n = K.shape[0]
        if self.sparse:
            from petsc4py import PETSc

            K = sp.csr_matrix(K)
            K.sort_indices()
            self._A = PETSc.Mat().createAIJ(K.shape, csr=(K.indptr.astype(PETSc.IntType),
                                                          K.indices.astype(PETSc.IntType), K.data),
                                            comm=PETSc.COMM_SELF)
            self._A.assemble()
            self._ksp = PETSc.KSP().create(PETSc.COMM_SELF)
            self._ksp.setOptionsPrefix(prefix)
            self._ksp.setOperators(self._A)
            self._ksp.setType("preonly")
            pc = self._ksp.getPC()
            pc.setType("cholesky")
            pc.setFactorSolverType("mumps")
            pc.setFactorSetUpSolverType()
            pc.getFactorMatrix().setMumpsIcntl(24, 1)
            self._ksp.setFromOptions()
            self._ksp.setUp()
            null_pivots = pc.getFactorMatrix().getMumpsInfog(28)
            if null_pivots > 0:
                raise SingularBlock(f"K_ff is singular ({null_pivots} null pivots): a piece of the body is "
                                    f"not held by any retained node")
        else:
            self._cho = cholesky(np.asarray(K))

    def solve(self, B: np.ndarray) -> np.ndarray:
        B = np.asarray(B, dtype=float)
        if not self.sparse:
            return la.cho_solve(self._cho, B, check_finite=False)
        from petsc4py import PETSc

        columns = B.reshape(self.n, -1)
        if columns.shape[1] == 1:
            b, x = self._A.createVecLeft(), self._A.createVecRight()
            b.setArray(columns[:, 0])
            self._ksp.solve(b, x)
            return x.getArray().copy().reshape(B.shape)
        # Many right-hand sides: one MatMatSolve on dense (column-major) blocks.
        rhs = PETSc.Mat().createDense(columns.shape, array=np.asfortranarray(columns), comm=PETSc.COMM_SELF)
        out = PETSc.Mat().createDense(columns.shape, comm=PETSc.COMM_SELF)
        out.setUp()
        self._ksp.getPC().getFactorMatrix().matSolve(rhs, out)
        X = out.getDenseArray().copy()
        rhs.destroy()
        out.destroy()
        return X.reshape(B.shape)
