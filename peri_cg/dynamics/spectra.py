"""SLEPc eigenproblems of the dynamics: lambda_max(K, M) and the lowest fixed-interface modes.

Both take a sparse K and a lumped (diagonal) M on one process (PETSc.COMM_SELF):

    lambda_max      Krylov-Schur, largest eigenvalue of the HEP M^-1/2 K M^-1/2 (options prefix -dynamics_max_)
    lowest_modes    shift-and-invert about 0 (MUMPS LU), the k smallest of the GHEP K x = lambda M x,
                    vectors M-orthonormal (options prefix -dynamics_modes_)

Every PETSc object is destroyed on the way out (`petsc.destroying`).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from peri_cg.linalg.bounds import eigensolver


def _mat(A):
    from petsc4py import PETSc

    from peri_cg.linalg import petsc as pp

    A = sp.csr_matrix(A)
    return pp.matrix_from_rows(A, A.shape[0], 1, PETSc.COMM_SELF)


def lambda_max(K, M: np.ndarray) -> float:
    from peri_cg.linalg import petsc as pp

    scale = sp.diags(1.0 / np.sqrt(M))
    with pp.destroying(_mat(scale @ sp.csr_matrix(K) @ scale)) as A:
        with pp.destroying(eigensolver(A, largest=True, prefix="dynamics_max_")) as eps:
            eps.solve()
            if eps.getConverged() < 1:
                raise RuntimeError("SLEPc did not converge to lambda_max(K, M)")
            return float(eps.getEigenvalue(0).real)


def lowest_modes(K, M: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(lambda ascending (k,), X (n, k)) with X^T M X = I."""
    from peri_cg.linalg import petsc as pp

    with pp.destroying(_mat(K), _mat(sp.diags(M))) as (A, B):
        with pp.destroying(eigensolver(A, B, largest=False, nev=k, prefix="dynamics_modes_")) as eps:
            eps.solve()
            if eps.getConverged() < k:
                raise RuntimeError(f"SLEPc converged {eps.getConverged()} of the {k} lowest modes")
            values, vectors = np.empty(k), np.empty((A.getSize()[0], k))
            with pp.destroying(A.createVecRight()) as v:
                for j in range(k):
                    values[j] = eps.getEigenpair(j, v).real
                    vectors[:, j] = v.getArray()
    order = np.argsort(values)
    values, vectors = values[order], vectors[:, order]
    return values, vectors / np.sqrt(np.einsum("ij,i,ij->j", vectors, M, vectors))
