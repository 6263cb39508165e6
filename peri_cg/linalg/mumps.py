"""MUMPS through PETSc: its own Schur complement K_cc - K_cf K_ff^-1 K_fc, factor set-up and checks.

MUMPS computes the Schur complement inside its factorization (ICNTL(19)): PETSc exposes it as
MatFactorSetSchurIS / MatFactorGetSchurComplement, which petsc4py 3.18 does not wrap, so the
calls go through ctypes into the libpetsc that petsc4py itself loaded. The factorization runs on
PETSc.COMM_SELF (under MPI every rank computes the same Schur complement: time and memory are
per rank, not shared) and is MUMPS's symmetric LDL^T by default (PETSc "cholesky" without
the SPD flag, MUMPS SYM=2): half the flops of LU. MUMPS then returns only the lower triangle of
the Schur complement (ICNTL(19) = 2; the other half of its buffer is not written), so exactly that
triangle is read and mirrored; with LU (ICNTL(19) = 3, full matrix) the same triangle is read. (In
PETSc 3.18 the Cholesky variant gave a wrong Schur complement on 2 ranks; it is never run on more
than one.) Both settings of the exact method's schur_from are checked against an independent dense computation in
tests/test_coarsen.py; docs/performance.md ("Coarsening") has the measurements behind the choices.

MUMPS's null-pivot detection (ICNTL(24)) is switched on: a singular K_ff (a piece of the body
that floats free of every retained node) is refused, never factorized silently. It needs SYM=2
(with the SPD flag, SYM=1, MUMPS reports no null pivot), so the matrix is not flagged SPD.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import time

import numpy as np
import scipy.sparse as sp

from peri_cg.errors import SingularBlock, SolverError
from peri_cg.linalg.dense import SINGULAR_CAUSE

log = logging.getLogger(__name__)
_LIB = None
# Figures of the latest mumps_schur call, for benchmarks and diagnostics (benchmarks/bench_coarsen.py):
# seconds of the whole call, of the MUMPS analysis + factorization ("factor") and of the copy out
# of the Schur block ("copy"); MUMPS's operation count RINFOG(3) ("flops") and INFOG(29) entries.
last_stats: dict = {}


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
        for fn in ("MatFactorSetSchurIS", "MatFactorGetSchurComplement", "MatFactorRestoreSchurComplement",
                   "MatDenseGetArrayRead", "MatDenseRestoreArrayRead"):
            getattr(lib, fn).restype = ctypes.c_int
        _LIB = lib
    return _LIB


def mumps_factor(pc, prefix: str):
    """Create the MUMPS factor of a PC (type and solver already set) with the PC's options prefix
    (a factor created before PCSetFromOptions carries none in PETSc 3.18, so -<prefix>mat_mumps_*
    options would never reach MUMPS) and null-pivot detection on (ICNTL(24), INFOG(28))."""
    pc.setFactorSetUpSolverType()
    F = pc.getFactorMatrix()
    F.setOptionsPrefix(prefix)
    F.setMumpsIcntl(24, 1)
    return F


def check_mumps(F, what: str, prefix: str, singular=None):
    """Raise if MUMPS failed (PCSetUp does not: it only marks the factor) or found null pivots. The
    SolverError carries INFOG(1) as `infog` (a caller may retry a workspace error)."""
    if F.getMumpsInfog(1) < 0:
        error = SolverError(f"MUMPS factorization of {what} failed: INFOG(1) = {F.getMumpsInfog(1)}, INFOG(2) = "
                            f"{F.getMumpsInfog(2)} (-9/-13: memory; try -{prefix}mat_mumps_icntl_14 100)")
        error.infog = F.getMumpsInfog(1)
        raise error
    null_pivots = F.getMumpsInfog(28)
    if null_pivots > 0:
        detail = f"MUMPS found {null_pivots} null pivot(s)"
        if singular is not None:  # the caller words the error (e.g. a level's constrained problem)
            raise singular(detail)
        raise SingularBlock(f"{what} is singular: {detail}; likely cause: {SINGULAR_CAUSE}")


def _check(code: int, what: str):
    if code != 0:
        raise SolverError(f"PETSc error {code} in {what}")


def _mirror_lower(V: np.ndarray, tile: int = 256) -> np.ndarray:
    """Symmetric S from the row-major view V of MUMPS's column-major Schur buffer (V = S^T).

    Only the lower triangle of S (the upper triangle of V, column >= row) is read: that is all
    MUMPS writes with ICNTL(19) = 2. One contiguous copy, then the other triangle is filled tile
    by tile (no full-size temporaries).
    """
    m = V.shape[0]
    S = np.array(V)                       # S now holds S^T: its upper triangle is valid
    for i0 in range(0, m, tile):
        i1 = min(i0 + tile, m)
        for j0 in range(0, i0, tile):
            S[i0:i1, j0:j0 + tile] = S[j0:j0 + tile, i0:i1].T
        block = S[i0:i1, i0:i1]
        lower = np.tril_indices(i1 - i0, -1)
        block[lower] = block.T[lower]
    return S


def mumps_schur(K: sp.spmatrix, keep: np.ndarray, prefix: str = "schur_", factor: str = "cholesky") -> np.ndarray:
    """Dense Schur complement of sparse symmetric K onto the DOFs `keep` (in that order), via MUMPS.

    `factor` is "cholesky" (MUMPS LDL^T, SYM=2; the default) or "lu". Options under `prefix`
    (e.g. -schur_mat_mumps_icntl_14 50) reach the factorization.
    """
    from petsc4py import PETSc

    if factor not in ("cholesky", "lu"):
        raise ValueError(f"mumps_schur: factor must be 'cholesky' or 'lu', got {factor!r}")
    K = sp.csr_matrix(K)
    K.sort_indices()
    keep = np.asarray(keep, dtype=PETSc.IntType)
    n, m = K.shape[0], len(keep)
    if n - m <= DENSE_EXCLUDED:
        return _small_schur(K, keep)
    for workspace in WORKSPACE_RETRIES:
        try:
            return _mumps_schur(K, keep, prefix, factor, workspace)
        except SolverError as error:
            if getattr(error, "infog", None) not in WORKSPACE_ERRORS or workspace == WORKSPACE_RETRIES[-1]:
                raise
            log.info("MUMPS Schur complement: workspace too small (INFOG(1) = %d); factoring again with "
                     "ICNTL(14) = %d", error.infog, WORKSPACE_RETRIES[WORKSPACE_RETRIES.index(workspace) + 1])


# An excluded block of at most this many DOFs (a level that keeps nearly every node) is condensed
# densely: MUMPS's Schur step failed on a 2-DOF K_ff (248 kept) with INFOG(1) = -8, too little
# workspace by its own estimate, and the dense K_cc is the result anyway. Larger blocks retry MUMPS
# with more workspace (ICNTL(14), in percent; 100 factored that 2-DOF case).
DENSE_EXCLUDED = 64
WORKSPACE_ERRORS = (-8, -9, -11, -14, -15, -17, -20)
WORKSPACE_RETRIES = (None, 100, 400)


def _small_schur(K: sp.csr_matrix, keep: np.ndarray) -> np.ndarray:
    """K_cc - K_cf K_ff^-1 K_fc with a LAPACK Cholesky of the small K_ff (null pivots refused)."""
    import scipy.linalg as la

    from peri_cg.linalg.dense import cholesky

    free = np.setdiff1d(np.arange(K.shape[0]), keep)
    K_cc = K[keep][:, keep].toarray()
    S = 0.5 * (K_cc + K_cc.T)
    last_stats.clear()
    last_stats.update(seconds=0.0, factor=0.0, copy=0.0, flops=0.0, entries=0, factor_type="dense", n=K.shape[0],
                      schur=len(keep))
    if len(free) == 0:
        return S
    K_ff, K_fc = K[free][:, free].toarray(), K[free][:, keep].toarray()
    L, lower = cholesky(K_ff, "K_ff of the excluded DOFs")
    X = la.solve_triangular(L, K_fc, lower=lower, check_finite=False)
    return S - X.T @ X


def _mumps_schur(K: sp.csr_matrix, keep: np.ndarray, prefix: str, factor: str, workspace: int | None) -> np.ndarray:
    """mumps_schur's MUMPS factorization, with ICNTL(14) = `workspace` when given."""
    from petsc4py import PETSc

    lib = _libpetsc()
    n, m = K.shape[0], len(keep)
    t0 = time.perf_counter()
    A = PETSc.Mat().createAIJ(K.shape, csr=(K.indptr.astype(PETSc.IntType), K.indices.astype(PETSc.IntType),
                                            K.data), comm=PETSc.COMM_SELF)
    A.assemble()
    pc = PETSc.PC().create(PETSc.COMM_SELF)
    pc.setOptionsPrefix(prefix)
    pc.setOperators(A)
    pc.setType(factor)
    pc.setFactorSolverType("mumps")
    F = mumps_factor(pc, prefix)
    if workspace is not None:
        F.setMumpsIcntl(14, workspace)
    index_set = PETSc.IS().createGeneral(keep, comm=PETSc.COMM_SELF)
    try:
        _check(lib.MatFactorSetSchurIS(ctypes.c_void_p(F.handle), ctypes.c_void_p(index_set.handle)),
               "MatFactorSetSchurIS")
        pc.setFromOptions()
        t1 = time.perf_counter()
        try:
            pc.setUp()
        except PETSc.Error as error:
            failure = SolverError(f"MUMPS factorization for the Schur complement failed: INFOG(1) = "
                                  f"{F.getMumpsInfog(1)}, INFOG(2) = {F.getMumpsInfog(2)}")
            failure.infog = F.getMumpsInfog(1)
            raise failure from error
        t2 = time.perf_counter()
        check_mumps(F, f"K_ff ({n - m} excluded DOFs)", prefix)
        layout = F.getMumpsIcntl(19)
        if layout not in (2, 3):  # 2: lower triangle by columns, 3: full matrix (both column-major)
            raise SolverError(f"unexpected MUMPS Schur layout ICNTL(19) = {layout}")
        # Borrow MUMPS's own buffer (MatFactorGetSchurComplement) instead of PETSc's full copy
        # (MatFactorCreateSchurComplement), and copy it out once.
        S_ptr = ctypes.c_void_p()
        _check(lib.MatFactorGetSchurComplement(ctypes.c_void_p(F.handle), ctypes.byref(S_ptr), None),
               "MatFactorGetSchurComplement")
        values = ctypes.POINTER(ctypes.c_double)()
        _check(lib.MatDenseGetArrayRead(S_ptr, ctypes.byref(values)), "MatDenseGetArrayRead")
        try:
            # PETSc dense storage is column-major with leading dimension m: as a row-major array it is S^T.
            S = _mirror_lower(np.ctypeslib.as_array(values, shape=(m, m)))
        finally:
            _check(lib.MatDenseRestoreArrayRead(S_ptr, ctypes.byref(values)), "MatDenseRestoreArrayRead")
            _check(lib.MatFactorRestoreSchurComplement(ctypes.c_void_p(F.handle), ctypes.byref(S_ptr), 0),
                   "MatFactorRestoreSchurComplement")  # 0: MAT_FACTOR_SCHUR_UNFACTORED
        t3 = time.perf_counter()
        last_stats.clear()
        last_stats.update(seconds=t3 - t0, factor=t2 - t1, copy=t3 - t2, flops=F.getMumpsRinfog(3),
                          entries=F.getMumpsInfog(29), factor_type=factor, n=n, schur=m)
    finally:
        # The petsc4py handle F holds its own reference to the factor: without F.destroy() the
        # MUMPS instance (factors and Schur buffer: ~2 GB at 40,000 DOFs) outlives every call.
        pc.destroy()
        F.destroy()
        A.destroy()
        index_set.destroy()
    log.debug("MUMPS Schur complement %d -> %d DOFs in %.3f s (factorization %.3f s, %.3g flops)",
              n, m, last_stats["seconds"], last_stats["factor"], last_stats["flops"])
    return S


def negative_eigenvalues(A: sp.spmatrix, shift: float = 0.0, prefix: str = "inertia_") -> int:
    """How many eigenvalues of symmetric A lie below `shift`: the negative pivots of the MUMPS
    LDL^T factorization of A - shift I (Sylvester's law of inertia). Exact in exact arithmetic and
    robust in floating point away from eigenvalues within round-off of the shift; one factorization."""
    from petsc4py import PETSc

    from peri_cg.linalg.petsc import destroying

    B = sp.csr_matrix(A - shift * sp.identity(A.shape[0], format="csr"))
    B.sort_indices()
    mat = PETSc.Mat().createAIJ(B.shape, csr=(B.indptr.astype(PETSc.IntType), B.indices.astype(PETSc.IntType),
                                              B.data), comm=PETSc.COMM_SELF)
    with destroying(mat):
        mat.assemble()
        return negative_pivots(mat, prefix)


def negative_pivots(mat, prefix: str = "inertia_") -> int:
    """The negative pivots of the MUMPS LDL^T factorization of the symmetric PETSc Mat `mat`, on
    its communicator (one rank or several: ICNTL(13) = 1 keeps the root front away from ScaLAPACK,
    whose pivots MUMPS does not count); options under `prefix`."""
    from petsc4py import PETSc

    from peri_cg.linalg.petsc import destroying

    pc = PETSc.PC().create(mat.getComm())
    with destroying(pc):
        pc.setOptionsPrefix(prefix)
        pc.setOperators(mat)
        pc.setType("cholesky")
        pc.setFactorSolverType("mumps")
        pc.setFactorSetUpSolverType()
        with destroying(pc.getFactorMatrix()) as F:  # a new reference to the PC's factor
            F.setOptionsPrefix(prefix)
            F.setMumpsIcntl(13, 1)
            try:
                pc.setFromOptions()
                pc.setUp()
            except PETSc.Error as error:
                raise SolverError(f"MUMPS LDL^T of a shifted matrix failed: INFOG(1) = {F.getMumpsInfog(1)} "
                                  f"(options prefix -{prefix})") from error
            if F.getMumpsInfog(1) < 0:
                raise SolverError(f"MUMPS LDL^T of a shifted matrix failed: INFOG(1) = {F.getMumpsInfog(1)}")
            return int(F.getMumpsInfog(12))
