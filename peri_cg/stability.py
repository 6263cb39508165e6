"""Spectral checks of a level's operator with SLEPc: definiteness, nullspace, conditioning, time step.

For a level's K^m (and the pair K^m, M^m with the lumped mass M^m = rho V^m):

* the largest eigenvalue (Krylov-Schur) and the smallest few (shift-and-invert about a small
  negative shift, MUMPS), the numerical nullspace (eigenvalues below NULL_RTOL * lambda_max) and
  whether it is exactly spanned by the rigid motions of the body's pieces;
* the condition number of the constrained problem (the free-free block after the displacement
  conditions), lambda_max / lambda_min, of the block scaled to unit diagonal D^-1/2 K_ff D^-1/2
  (what the scaled direct solves see, and the one that predicts their round-off) and unscaled;
* the symmetry error ||K - K^T||_F / ||K||_F;
* the critical time step of explicit central differences, dt = 2 / omega_max with
  omega_max^2 = lambda_max(K, M).

`check` turns the numbers into decisions: a `StabilityError` (or a warning when asked) when a
level lost definiteness beyond round-off, when its constrained problem is singular, or when the
condition number makes the requested tolerance unreachable in double precision; each message
names the level and the likely cause.
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import scipy.sparse as sp

from . import pieces
from .errors import InputError

log = logging.getLogger(__name__)
NULL_RTOL = 1e-10       # |lambda| below this times lambda_max counts as a null eigenvalue
NEGATIVE_RTOL = 1e-12   # lambda below -this times lambda_max is lost definiteness, not round-off
EPS = np.finfo(float).eps
# cond * eps bounds the relative round-off of a solve; what is seen is far smaller (on the composite
# bar, 1e-12 against a bound of 1.1e-10), so only a bound this many times the tolerance is
# "unreachable" (an error); a bound above the tolerance alone is a warning.
UNREACHABLE = 1e3


class StabilityError(InputError):
    """A level cannot be trusted: the message names the level and the likely cause."""


@dataclasses.dataclass
class LevelSpectrum:
    level: int
    dofs: int
    lambda_max: float
    smallest: list[float]
    nullspace_dim: int
    expected_nullspace_dim: int
    nullspace_is_rigid: bool
    rigid_residual: float
    symmetry_error: float
    lambda_min_constrained: float | None
    lambda_max_constrained: float | None
    condition_constrained: float | None
    condition_constrained_unscaled: float | None
    omega_max: float | None
    critical_time_step: float | None
    converged: bool

    @property
    def lambda_min(self) -> float:
        return self.smallest[0]


def _petsc_matrix(K, dof: int, comm):
    from . import petsc as pp

    n = K.shape[0]
    first, stop = pp.node_range(n // dof, comm)
    rows = sp.csr_matrix(K[first * dof:stop * dof]) if not sp.issparse(K) else sp.csr_matrix(K)[first * dof:stop * dof]
    return pp.matrix_from_rows(rows, n, dof, comm)


def _eps(A, B, which: str, nev: int, shift: float | None, prefix: str):
    """Solve a Hermitian (generalized) eigenproblem; returns (eigenvalues, eigenvectors, converged)."""
    from slepc4py import SLEPc

    from . import petsc as pp

    eps = SLEPc.EPS().create(A.getComm())
    eps.setOptionsPrefix(prefix)
    eps.setOperators(A, B)
    eps.setProblemType(SLEPc.EPS.ProblemType.HEP if B is None else SLEPc.EPS.ProblemType.GHEP)
    eps.setDimensions(nev=nev, ncv=max(2 * nev + 8, 16))
    eps.setTolerances(tol=1e-10, max_it=2000)
    if which == "largest":
        eps.setWhichEigenpairs(SLEPc.EPS.Which.LARGEST_REAL)
    else:
        eps.setWhichEigenpairs(SLEPc.EPS.Which.TARGET_REAL)
        eps.setTarget(shift)
        st = eps.getST()
        st.setType(SLEPc.ST.Type.SINVERT)
        st.setShift(shift)
        ksp = st.getKSP()
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("lu")
        pc.setFactorSolverType("mumps")
    eps.setFromOptions()
    eps.solve()
    n_conv = eps.getConverged()
    values, vectors = [], []
    for j in range(min(n_conv, nev)):
        v = A.createVecRight()
        values.append(eps.getEigenpair(j, v).real)
        vectors.append(pp.gather_vector(v))
    eps.destroy()
    order = np.argsort(values)
    return np.array(values)[order], [vectors[j] for j in order], n_conv >= nev


def level_spectrum(level, points0: np.ndarray, constrained: np.ndarray | None = None,
                   density: np.ndarray | None = None, comm=None, extra: int = 3) -> LevelSpectrum:
    """Spectral summary of one level (see the module docstring); `constrained` DOFs of the level,
    `density` per level node (for the mass M = rho V and the critical time step)."""
    from petsc4py import PETSc

    comm = comm or PETSc.COMM_WORLD
    K, dof = level.K, level.dof
    points = points0[level.nodes]
    n_pieces, labels = pieces.components(K, dof)
    n_modes = pieces.n_rigid_modes(points.shape[1], dof)
    expected = n_pieces * n_modes

    if sp.issparse(K):
        asym = sp.linalg.norm(K - K.T) / sp.linalg.norm(K)
    else:
        asym = np.linalg.norm(K - K.T) / np.linalg.norm(K)

    A = _petsc_matrix(K, dof, comm)
    top, _, ok_top = _eps(A, None, "largest", 1, None, "stability_max_")
    lambda_max = float(top[-1])
    nev = min(expected + extra, level.n_dofs - 1)
    shift = -1e-8 * lambda_max
    small, vectors, ok_small = _eps(A, None, "smallest", nev, shift, "stability_min_")
    null = np.abs(small) <= NULL_RTOL * lambda_max
    null_dim = int(np.count_nonzero(null))
    # Rigid motions of each piece, orthonormalized: the expected nullspace.
    blocks = []
    for piece in range(n_pieces):
        members = labels == piece
        modes = np.zeros((level.n_nodes * dof, n_modes))
        rows = (dof * np.flatnonzero(members)[:, None] + np.arange(dof)).ravel()
        modes[rows] = pieces.rigid_modes_matrix(points[members], dof)
        blocks.append(modes)
    R, _ = np.linalg.qr(np.concatenate(blocks, axis=1))
    V = np.stack([vectors[j] for j in np.flatnonzero(null)], axis=1) if null_dim else np.zeros((level.n_dofs, 0))
    residual = float(np.linalg.norm(V - R @ (R.T @ V))) if null_dim else 0.0
    rigid = null_dim == expected and residual <= 1e-6 * max(1.0, np.sqrt(null_dim))
    A.destroy()

    lam_min_c = lam_max_c = cond = cond_unscaled = None
    if constrained is not None and len(constrained):
        free = np.setdiff1d(np.arange(level.n_dofs), constrained)
        K_ff = K[free][:, free] if sp.issparse(K) else K[np.ix_(free, free)]
        d = 1.0 / np.sqrt(K_ff.diagonal())
        scaled = sp.csr_matrix(sp.diags(d) @ K_ff @ sp.diags(d)) if sp.issparse(K_ff) else K_ff * np.outer(d, d)
        extremes = []
        for name, block in (("", scaled), ("unscaled_", K_ff)):
            B = _petsc_matrix(block, 1, comm)
            top_c, _, _ = _eps(B, None, "largest", 1, None, f"stability_{name}cmax_")
            low_c, _, _ = _eps(B, None, "smallest", 1, -1e-12 * float(top_c[-1]), f"stability_{name}cmin_")
            extremes.append((float(low_c[0]), float(top_c[-1])))
            B.destroy()
        (low_s, top_s), (lam_min_c, lam_max_c) = extremes
        cond = top_s / low_s if low_s > NULL_RTOL * top_s else float("inf")
        cond_unscaled = lam_max_c / lam_min_c if lam_min_c > 0 else float("inf")

    omega = dt = None
    if density is not None:
        mass = np.repeat(density * level.volumes, dof)
        scale = 1.0 / np.sqrt(mass)
        Ks = K.multiply(np.outer(scale, scale)) if sp.issparse(K) else K * np.outer(scale, scale)
        C = _petsc_matrix(sp.csr_matrix(Ks) if sp.issparse(K) else Ks, dof, comm)
        w2, _, _ = _eps(C, None, "largest", 1, None, "stability_omega_")
        omega = float(np.sqrt(w2[-1]))
        dt = 2.0 / omega
        C.destroy()
    return LevelSpectrum(level.index, level.n_dofs, lambda_max, [float(x) for x in small], null_dim, expected,
                         bool(rigid), residual, float(asym), lam_min_c, lam_max_c, cond, cond_unscaled, omega, dt,
                         bool(ok_top and ok_small))


def check(spectrum: LevelSpectrum, tolerance: float | None = None, warn_only: bool = False) -> list[str]:
    """Problems found in a level's spectrum, as messages; raises StabilityError unless warn_only."""
    problems, notes = [], []  # notes are warnings only
    m = spectrum.level
    if spectrum.lambda_min < -NEGATIVE_RTOL * spectrum.lambda_max:
        problems.append(f"level {m} lost definiteness: smallest eigenvalue {spectrum.lambda_min:.3e} against "
                        f"largest {spectrum.lambda_max:.3e}; likely cause: round-off in the Schur complement "
                        f"(stiffness contrast or near-incompressible LPS); try route 'direct' or fewer levels")
    if spectrum.condition_constrained is not None and not np.isfinite(spectrum.condition_constrained):
        problems.append(f"level {m}: the constrained problem is singular (smallest eigenvalue "
                        f"{spectrum.lambda_min_constrained:.3e}); likely cause: a piece held by no displacement "
                        f"condition, or a mechanism (a horizon below about 2 spacings)")
    elif tolerance is not None and spectrum.condition_constrained is not None and (
            spectrum.condition_constrained * EPS > UNREACHABLE * tolerance):
        problems.append(f"level {m}: condition number {spectrum.condition_constrained:.2e} makes the requested "
                        f"tolerance {tolerance:.0e} unreachable in double precision (round-off bound "
                        f"{spectrum.condition_constrained * EPS:.1e}); loosen the tolerance or reduce the contrast")
    elif tolerance is not None and spectrum.condition_constrained is not None and (
            spectrum.condition_constrained * EPS > tolerance):
        notes.append(f"level {m}: the round-off bound cond * eps = {spectrum.condition_constrained * EPS:.1e} "
                     f"exceeds the tolerance {tolerance:.0e}; results may miss it (compare with the invariance "
                     f"check)")
    if spectrum.nullspace_dim > spectrum.expected_nullspace_dim:
        problems.append(f"level {m}: {spectrum.nullspace_dim} null eigenvalues but the rigid motions of its pieces "
                        f"give {spectrum.expected_nullspace_dim}; likely cause: a zero-energy mechanism")
    for text in problems + notes:
        log.warning("%s", text)
    if problems and not warn_only:
        raise StabilityError("; ".join(problems))
    return problems + notes
