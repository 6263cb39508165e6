"""Certified bounds for symmetric matrices, cheap enough to accompany every coarse level.

* `norm_upper(R)`: an upper bound of ||R||_2 in O(nnz(R));
* `certified_lambda_min(A)`: a lower bound of lambda_min of an SPD sparse A, proved by Sylvester's
  law of inertia (one MUMPS LDL^T factorization of A - sigma I with no negative pivot).

scipy matrices go through the same PETSc/SLEPc routines as distributed ones (on one process),
so that a certificate does not depend on the route or the rank count that computed it.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from peri_cg.errors import NumericalError


def norm_upper(R: sp.spmatrix, comm=None) -> float:
    """An upper bound of ||R||_2 in O(nnz): the smaller of ||R||_F and sqrt(||R||_1 ||R||_inf)
    (Hoelder; ||R^T R||_inf, a tighter bound, costs the product R^T R: 10 s of a 28 s level build
    at radius 4 on the seed's bar). With `comm` (mpi4py), R is this rank's rows of a matrix split
    by rows across it (global columns), and the norms are reduced over the ranks."""
    from mpi4py import MPI

    comm = comm or MPI.COMM_SELF
    absR = abs(sp.csr_matrix(R))
    squares = comm.allreduce(float((absR.data**2).sum()))
    inf = comm.allreduce(float(absR.sum(axis=1).max()) if absR.shape[0] else 0.0, op=MPI.MAX)
    columns = np.asarray(absR.sum(axis=0), dtype=float).ravel()
    comm.Allreduce(MPI.IN_PLACE, columns)
    return min(float(np.sqrt(squares)), float(np.sqrt(columns.max(initial=0.0) * inf)))


def certified_lambda_min(A: sp.spmatrix) -> float:
    """A lower bound of lambda_min of SPD scipy A: `certified_lambda_min_mat` on one process, so
    that a level's certificate is the same number whichever route (scipy or distributed) built it."""
    from petsc4py import PETSc

    from peri_cg.linalg.petsc import destroying, matrix_from_rows

    with destroying(matrix_from_rows(sp.csr_matrix(A), A.shape[0], 1, PETSc.COMM_SELF)) as mat:
        return certified_lambda_min_mat(mat)


def largest_eigenvalue(A: sp.spmatrix) -> float:
    """lambda_max of symmetric scipy A: `extreme_eigenvalue` (Krylov-Schur, tol 1e-12) on one process."""
    from petsc4py import PETSc

    from peri_cg.linalg.petsc import destroying, matrix_from_rows

    with destroying(matrix_from_rows(sp.csr_matrix(A), A.shape[0], 1, PETSc.COMM_SELF)) as mat:
        return extreme_eigenvalue(mat, largest=True)


def _certified_below(sigma: float, count_below) -> float:
    """sigma, halved until `count_below(sigma)` (the eigenvalues below it, by inertia) is 0."""
    for _ in range(30):
        if sigma > 0 and count_below(sigma) == 0:
            return sigma
        sigma *= 0.5
    raise NumericalError("could not certify a positive smallest eigenvalue of K_ff: it is singular or nearly so")


# --- the same bounds for distributed PETSc matrices (linalg/petsc_operator.py) ----------------

def eigensolver(A, B=None, largest: bool = True, nev: int = 1, prefix: str | None = None, tol: float = 1e-12):
    """A SLEPc EPS on A's communicator for the `nev` largest eigenvalues of symmetric A (Krylov-
    Schur) or the smallest of SPD A (shift and invert at 0, MUMPS LU: its distributed LU was right
    where its Cholesky Schur complement was not, PETSc 3.18); generalized with B. Options under
    `prefix` are read. The caller destroys it."""
    from slepc4py import SLEPc

    eps = SLEPc.EPS().create(A.getComm())
    if prefix:
        eps.setOptionsPrefix(prefix)
    eps.setOperators(A, B)
    eps.setProblemType(SLEPc.EPS.ProblemType.HEP if B is None else SLEPc.EPS.ProblemType.GHEP)
    eps.setDimensions(nev=nev, ncv=max(2 * nev + 16, 32))
    eps.setTolerances(tol=tol, max_it=5000)
    if largest:
        eps.setWhichEigenpairs(SLEPc.EPS.Which.LARGEST_REAL)
    else:
        eps.setWhichEigenpairs(SLEPc.EPS.Which.TARGET_REAL)
        eps.setTarget(0.0)
        st = eps.getST()
        st.setType(SLEPc.ST.Type.SINVERT)
        st.setShift(0.0)
        ksp = st.getKSP()
        ksp.setType("preonly")
        ksp.getPC().setType("lu")
        ksp.getPC().setFactorSolverType("mumps")
    eps.setFromOptions()
    return eps


def extreme_eigenvalue(A, largest: bool, tol: float = 1e-12) -> float:
    """The largest eigenvalue of symmetric A, or the smallest of SPD A (`eigensolver`). Collective;
    the same value on any rank count to about `tol`."""
    from peri_cg.linalg.petsc import destroying

    with destroying(eigensolver(A, largest=largest, tol=tol)) as eps:
        eps.solve()
        if eps.getConverged() < 1:
            raise NumericalError(f"the {'largest' if largest else 'smallest'} eigenvalue did not converge "
                                 f"({eps.getIterationNumber()} iterations)")
        return float(eps.getEigenvalue(0).real)


def negative_eigenvalues_mat(A, shift: float) -> int:
    """`mumps.negative_eigenvalues` of a distributed PETSc Mat: the negative pivots of the MUMPS
    LDL^T of A - shift I, on A's communicator."""
    from peri_cg.linalg.mumps import negative_pivots
    from peri_cg.linalg.petsc import destroying

    with destroying(A.duplicate(copy=True)) as B:
        B.shift(-shift)
        return negative_pivots(B)


def certified_lambda_min_mat(A) -> float:
    """A lower bound of lambda_min of a distributed SPD PETSc Mat: sigma = 0.9 x the smallest
    eigenvalue (shift and invert, tol 1e-12), proved below lambda_min by the inertia of A - sigma I
    (Sylvester; one distributed MUMPS LDL^T), halved until it is. Up to SMALL rows: the dense
    eigenvalues (LAPACK, gathered) less 1e-12 relative."""
    from peri_cg.linalg.petsc import gather_matrix

    if A.getSize()[0] <= SMALL:
        return float(np.linalg.eigvalsh(gather_matrix(A).toarray())[0]) * (1 - 1e-12)
    return _certified_below(0.9 * extreme_eigenvalue(A, largest=False), lambda sigma: negative_eigenvalues_mat(A, sigma))


SMALL = 200  # matrices up to this order get their lambda_min from dense eigenvalues
