"""Spectral checks of a level's operator with SLEPc: definiteness, nullspace, conditioning, time step.

For a level's K^m (and the pair K^m, M^m with the lumped mass M^m = rho V^m):

* the largest eigenvalue (Krylov-Schur) and the smallest few (shift-and-invert about a small
  negative shift, factored by the operator's direct solver: MUMPS for the sparse level 0,
  LAPACK/ScaLAPACK for the dense coarse levels), the numerical nullspace (eigenvalues below
  NULL_RTOL * lambda_max) and whether it is exactly spanned by the rigid motions of the body's
  pieces. At a high stiffness
  contrast the genuine low modes of the soft material lie below NULL_RTOL * lambda_max too (at
  1e12 they are below eps * lambda_max); such a direction is not counted as null when its energy is
  resolved relative to its own diagonal (Rayleigh quotient in the metric diag(K) above NULL_RTOL)
  and that diagonal is itself well above round-off (> RESOLVED * lambda_max) -- `soft_modes`;
* the condition number of the constrained problem (the free-free block after the displacement
  conditions), lambda_max / lambda_min, of the block scaled to unit diagonal D^-1/2 K_ff D^-1/2
  (what the scaled direct solves see, and the one that predicts their round-off) and unscaled;
* the symmetry error ||K - K^T||_F / ||K||_F;
* the critical time step of the explicit integrator, with lambda_max(K, M) = lambda_max(M^-1 K): for
  a solid (second order in time) central differences, dt = 2 / omega_max with omega_max^2 =
  lambda_max(K, M); for nonlocal diffusion (first order, `first_order=True`) forward Euler,
  dt = 2 / lambda_max(M^-1 K) (`time_step_rule` names which; both in the time unit of the scene).

The eigensolvers run on the communicator given, each under its own options prefix per level:
level m's largest-eigenvalue solve reads -stability_l<m>_max_* first, then -stability_max_*
(likewise min_, cmax_, cmin_, unscaled_cmax_, unscaled_cmin_, omega_); a PETSc/SLEPc failure is
a one-line `SolverError` naming the prefix. Every PETSc object is destroyed before returning.

`check` turns the numbers into decisions: a `StabilityError` (or a warning when asked) when a
level lost definiteness beyond round-off, when its constrained problem is singular, or when the
condition number makes the requested tolerance unreachable in double precision; each message
names the level and the likely cause.
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import scipy.linalg as la

from peri_cg.errors import InputError
from peri_cg.linalg import petsc as pp
from peri_cg.linalg.operator import LevelOperator
from peri_cg.model import pieces
from peri_cg.solvers.problem import petsc_failure

log = logging.getLogger(__name__)
NULL_RTOL = 1e-10       # |lambda| below this times lambda_max counts as a null eigenvalue
NEGATIVE_RTOL = 1e-12   # lambda below -this times lambda_max is lost definiteness, not round-off
# ... unless the nullspace is exactly the rigid motions and lambda is within the null threshold: a
# coarse level's round-off is relative to the finer operator it was condensed from (a 3D block with
# a stiff ball, contrast 1e6: level 2 had -7e-4 against lambda_max 5e8, i.e. -1.3e-12, after the
# ball's stiff interior was condensed away; level 0's lambda_max was 4e13).
MACHINE_EPSILON = np.finfo(float).eps
# cond * eps bounds the relative round-off of a solve; what is seen is far smaller (on the composite
# bar, 1e-12 against a bound of 1.1e-10), so only a bound this many times the tolerance is
# "unreachable" (an error); a bound above the tolerance alone is a warning.
UNREACHABLE = 1e3
# A diagonal entry (or diag(K)-weight of a direction) below this times lambda_max is round-off
# itself: such a direction stays null whatever its Rayleigh quotient (a node of a coarse level held
# only through a mechanism has a round-off diagonal).
RESOLVED = 100 * MACHINE_EPSILON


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
    soft_modes: int = 0                          # below NULL_RTOL * lambda_max, but resolved (contrast)
    lambda_min_scaled: float | None = None       # constrained block scaled to unit diagonal
    lambda_max_scaled: float | None = None
    negative_diagonal: int = 0                   # diagonal entries below zero (lost definiteness)
    rigid_energy: float | None = None            # largest Rayleigh quotient of the rigid motions
    time_step_rule: str | None = None            # which limit critical_time_step is (see the module docstring)

    @property
    def lambda_min(self) -> float:
        return self.smallest[0]


def _eigensolve(A, nev: int, name: str, level: int, shift: float | None = None, solver: str | None = None):
    """Eigenpairs of the symmetric A: the `nev` largest, or with a `shift` the `nev` nearest it by
    shift-and-invert with the direct `solver`. Options under -stability_l<level>_<name>, then
    -stability_<name>. Returns (eigenvalues ascending, eigenvectors, converged)."""
    from petsc4py import PETSc
    from slepc4py import SLEPc

    prefix = f"stability_l{level}_{name}"
    with pp.options_inherited(f"stability_{name}", prefix), pp.destroying(SLEPc.EPS().create(A.getComm())) as eps:
        eps.setOptionsPrefix(prefix)
        eps.setOperators(A)
        eps.setProblemType(SLEPc.EPS.ProblemType.HEP)
        if shift is None:
            eps.setDimensions(nev=nev, ncv=max(2 * nev + 8, 16))
            eps.setTolerances(tol=1e-10, max_it=2000)
            eps.setWhichEigenpairs(SLEPc.EPS.Which.LARGEST_REAL)
        else:
            _shift_and_invert(eps, nev, shift, solver)
        try:
            eps.setFromOptions()
            eps.solve()
        except PETSc.Error as error:
            raise petsc_failure(level, "the eigensolver failed", prefix, error) from None
        n_conv = eps.getConverged()
        pairs = []
        for j in range(min(n_conv, nev)):
            with pp.destroying(A.createVecRight()) as v:
                pairs.append((eps.getEigenpair(j, v).real, pp.gather_vector(v)))
    order = np.argsort([value for value, _ in pairs])
    return np.array([pairs[j][0] for j in order]), [pairs[j][1] for j in order], n_conv >= nev


def _shift_and_invert(eps, nev: int, shift: float, solver: str) -> None:
    from slepc4py import SLEPc

    # The rigid motions are a cluster of up to 6 (per piece) numerically equal eigenvalues of
    # the shift-inverted operator; at tol 1e-10 Krylov-Schur found only 5 of the 6 on a coarse
    # level of a 3D block (a stiff ball, contrast 1e6), which could hide a mechanism. 1e-12 found
    # all of them there and on every case of benchmarks/stress_suite.py.
    eps.setDimensions(nev=nev, ncv=max(3 * nev + 16, 32))
    eps.setTolerances(tol=1e-12, max_it=2000)
    eps.setWhichEigenpairs(SLEPc.EPS.Which.TARGET_REAL)
    eps.setTarget(shift)
    st = eps.getST()
    st.setType(SLEPc.ST.Type.SINVERT)
    st.setShift(shift)
    ksp = st.getKSP()
    ksp.setType("preonly")
    pc = ksp.getPC()
    pc.setType("lu")
    pc.setFactorSolverType(solver)


def _rigid_basis(points: np.ndarray, labels: np.ndarray, n_pieces: int, dof: int) -> np.ndarray:
    """Rigid motions of each piece, orthonormalized: the expected nullspace."""
    n_modes = pieces.n_rigid_modes(points.shape[1], dof)
    blocks = []
    for piece in range(n_pieces):
        members = labels == piece
        modes = np.zeros((len(points) * dof, n_modes))
        rows = (dof * np.flatnonzero(members)[:, None] + np.arange(dof)).ravel()
        modes[rows] = pieces.rigid_modes_matrix(points[members], dof)
        blocks.append(modes)
    return np.linalg.qr(np.concatenate(blocks, axis=1))[0]


def _constrained_extremes(op: LevelOperator, constrained: np.ndarray, comm, level: int):
    """((lambda_min, lambda_max) of D^-1/2 K_ff D^-1/2, the same of K_ff, whether every free DOF has
    a positive diagonal)."""
    free = np.setdiff1d(np.arange(op.n), constrained)
    K_ff = op.block(free, free)
    diagonal = K_ff.diagonal()
    held = diagonal > 0  # a zero or negative diagonal: no stiffness (or lost definiteness) there
    d = 1.0 / np.sqrt(np.where(held, diagonal, diagonal.max() if held.any() else 1.0))
    extremes = []
    for name, block in (("", K_ff.scaled(d)), ("unscaled_", K_ff)):
        with pp.destroying(block.to_petsc(comm)) as B:
            top, top_vectors, _ = _eigensolve(B, 1, f"{name}cmax_", level)
            low, low_vectors, _ = _eigensolve(B, 1, f"{name}cmin_", level, -1e-12 * float(top[-1]),
                                              block.factor_solver(comm))
        extremes.append((_rayleigh_quotient(block, low_vectors[0], float(low[0])),
                         _rayleigh_quotient(block, top_vectors[-1], float(top[-1]))))
    return extremes[0], extremes[1], bool(held.all())


def _rayleigh_quotient(block: LevelOperator, v: np.ndarray, value: float) -> float:
    """The eigenvalue `value` of the symmetric `block` refined to the Rayleigh quotient of its
    converged vector v, v^T K v / v^T v, accumulated in extended precision.

    Shift-and-invert returns lambda_min through a factorization (LAPACK on one rank, ScaLAPACK or
    MUMPS on several), with an error up to eps * cond relative: on the composite bar the scaled
    condition numbers of 1- and 2-rank runs differed by 1.4e-12 (level 0, the same K) to 4.2e-12
    (level 1), and level 0's lambda_min differed between two 2-rank runs. The quotient's error is
    second order in the vector's (sin^2 of its angle times the spread of the spectrum, below 1e-18
    relative here) plus the round-off of v^T K v: eps |v|^T |K| |v| in working precision (as large
    as the factorization's), 2000 times less in extended. There, the quotients agree to 3e-14
    between the 1- and 2-rank levels (whose K differ by round-off themselves) where dense LAPACK
    eigenvalues of the same blocks differ by 1e-11. A vector that is not finite (no converged
    pair) leaves `value` as it is."""
    if not np.all(np.isfinite(v)) or not np.any(v):
        return value
    w = np.asarray(v, dtype=np.longdouble)
    return float((w @ block.extended_product(v)) / (w @ w))


def level_spectrum(level, points0: np.ndarray, constrained: np.ndarray | None, density: np.ndarray | None,
                   comm, extra: int = 3, first_order: bool = False) -> LevelSpectrum:
    """Spectral summary of one level (see the module docstring) on `comm`: `constrained` DOFs of the
    level or None, `density` per level node (for the mass M = rho V and the critical time step) or
    None; `first_order` for diffusion (the forward-Euler limit instead of central differences'). Level m's eigensolvers read -stability_l<m>_max_* first, then -stability_max_* (and so on
    for min_, cmax_, cmin_, unscaled_cmax_, unscaled_cmin_, omega_)."""
    op, dof, m = level.operator, level.dof, level.index
    points = points0[level.nodes]
    if level.pieces is not None:  # from K^0: the graph of a dense K would cost O(n^2) memory
        labels = np.unique(level.pieces, return_inverse=True)[1]
        n_pieces = int(labels.max()) + 1
    else:
        n_pieces, labels = pieces.components(op, dof)
    expected = n_pieces * pieces.n_rigid_modes(points.shape[1], dof)

    nev = min(expected + extra, level.n_dofs - 1)
    with pp.destroying(op.to_petsc(comm, dof)) as A:
        top, _, ok_top = _eigensolve(A, 1, "max_", m)
        lambda_max = float(top[-1])
        small, vectors, ok_small = _eigensolve(A, nev, "min_", m, -1e-8 * lambda_max, op.factor_solver(comm))
    null = np.abs(small) <= NULL_RTOL * lambda_max
    R = _rigid_basis(points, labels, n_pieces, dof)
    V = np.stack([vectors[j] for j in np.flatnonzero(null)], axis=1) if null.any() else np.zeros((level.n_dofs, 0))
    V, soft = _without_soft_modes(op, V, lambda_max, R)
    null_dim = V.shape[1]
    residual = float(np.linalg.norm(V - R @ (R.T @ V))) if null_dim else 0.0
    # The nullspace is the rigid motions when it has their dimension and they are null themselves
    # (their largest Rayleigh quotient below NULL_RTOL * lambda_max). Comparing the computed null
    # vectors with R (`residual`) is only as accurate as those vectors: round-off / spectral gap,
    # 2e-6 at contrast 1e9, O(1) at 1e12.
    rigid_energy = float(np.linalg.eigvalsh(R.T @ np.asarray(op @ R))[-1]) if R.shape[1] else 0.0
    rigid = null_dim == expected and abs(rigid_energy) <= NULL_RTOL * lambda_max

    lam_min_c = lam_max_c = cond = cond_unscaled = low_s = top_s = None
    if constrained is not None and len(constrained):
        (low_s, top_s), (lam_min_c, lam_max_c), held = _constrained_extremes(op, constrained, comm, m)
        cond = top_s / low_s if low_s > NULL_RTOL * top_s and held else float("inf")
        cond_unscaled = lam_max_c / lam_min_c if lam_min_c > 0 else float("inf")

    omega = dt = rule = None
    if density is not None:
        mass = np.repeat(density * level.volumes, dof)
        with pp.destroying(op.scaled(1.0 / np.sqrt(mass)).to_petsc(comm, dof)) as C:
            w2, _, _ = _eigensolve(C, 1, "omega_", m)
        if first_order:  # M u' + K u = f: forward Euler's limit, in time units (not 1/sqrt(time))
            dt, rule = 2.0 / float(w2[-1]), "forward Euler 2/lambda_max(M^-1 K)"
        else:
            omega = float(np.sqrt(w2[-1]))
            dt, rule = 2.0 / omega, "central differences 2/omega_max"
    return LevelSpectrum(m, level.n_dofs, lambda_max, [float(x) for x in small], null_dim, expected,
                         bool(rigid), residual, op.symmetry_error(), lam_min_c, lam_max_c, cond, cond_unscaled,
                         omega, dt, bool(ok_top and ok_small), soft, low_s, top_s,
                         int(np.count_nonzero(op.diagonal() < 0)), rigid_energy, rule)


def _without_soft_modes(op: LevelOperator, V: np.ndarray, lambda_max: float, R: np.ndarray) -> tuple[np.ndarray, int]:
    """Orthonormal basis of the null directions among the columns of V (eigenvectors below
    NULL_RTOL * lambda_max), and how many were dropped as resolved soft modes (see the module
    docstring): Rayleigh-Ritz in the metric W = V^T diag(K) V. A direction close to the rigid
    motions R is never dropped: on a coarse level its round-off energy is relative to the finer
    operator it was condensed from and can pass NULL_RTOL there (a 128 x 32 plate with a stiff disc
    at contrast 1e6, level 4: lambda_max 1.5e9 against 2.8e14 on level 3)."""
    if V.shape[1] == 0:
        return V, 0
    V, _ = np.linalg.qr(V)
    diag = np.abs(op.diagonal())
    G = V.T @ np.asarray(op @ V)
    G = 0.5 * (G + G.T)
    W = V.T @ (diag[:, None] * V)
    W = 0.5 * (W + W.T)
    floor = RESOLVED * lambda_max
    _, Y = la.eigh(G, W + floor * np.eye(len(W)))
    Y /= np.linalg.norm(Y, axis=0)
    weight = np.einsum("ij,ij->j", Y, W @ Y)
    rayleigh = np.einsum("ij,ij->j", Y, G @ Y) / np.maximum(weight, floor)
    directions = V @ Y
    rigid_distance = np.linalg.norm(directions - R @ (R.T @ directions), axis=0)
    soft = (rayleigh > NULL_RTOL) & (weight > floor) & (rigid_distance > 0.5)
    basis, _ = np.linalg.qr(V @ Y[:, ~soft]) if (~soft).any() else (V[:, :0], None)
    return basis, int(np.count_nonzero(soft))


def check(spectrum: LevelSpectrum, tolerance: float | None = None, warn_only: bool = False,
          round_off_note: bool = True) -> list[str]:
    """Problems found in a level's spectrum, as messages; raises StabilityError unless warn_only.
    `round_off_note=False` leaves out the note that cond * eps exceeds the tolerance (for a caller
    that states it next to the measured invariance, app/stages/stability.py)."""
    problems, notes = [], []  # notes are warnings only
    m = spectrum.level
    negative = spectrum.lambda_min < -NEGATIVE_RTOL * spectrum.lambda_max
    if negative and spectrum.nullspace_is_rigid and spectrum.lambda_min >= -NULL_RTOL * spectrum.lambda_max:
        negative = False  # a rigid (null) mode's round-off, see NEGATIVE_RTOL
    if negative:
        problems.append(f"level {m} lost definiteness: smallest eigenvalue {spectrum.lambda_min:.3e} against "
                        f"largest {spectrum.lambda_max:.3e}; likely cause: round-off in the Schur complement "
                        f"(stiffness contrast or near-incompressible LPS); try schur_from = 'level_0' or fewer levels")
    if spectrum.negative_diagonal:
        problems.append(f"level {m} lost definiteness: {spectrum.negative_diagonal} negative diagonal entries; "
                        f"likely cause: round-off in the Schur complement of a part held only through a "
                        f"mechanism (a crack leaving a single bond, a horizon below about 2 spacings)")
    if spectrum.condition_constrained is not None and not np.isfinite(spectrum.condition_constrained):
        scaled = (f", {spectrum.lambda_min_scaled:.1e} of {spectrum.lambda_max_scaled:.1e} scaled to unit diagonal"
                  if spectrum.lambda_min_scaled is not None else "")
        problems.append(f"level {m}: the constrained problem is singular (smallest eigenvalue "
                        f"{spectrum.lambda_min_constrained:.3e}{scaled}); likely cause: a piece held by no "
                        f"displacement condition, a mechanism (a horizon below about 2 spacings), or a stiff part "
                        f"held only through much softer material (scaled condition number above "
                        f"{1 / NULL_RTOL:.0e})")
    elif tolerance is not None and spectrum.condition_constrained is not None and (
            spectrum.condition_constrained * MACHINE_EPSILON > UNREACHABLE * tolerance):
        problems.append(f"level {m}: condition number {spectrum.condition_constrained:.2e} makes the requested "
                        f"tolerance {tolerance:.0e} unreachable in double precision (round-off bound "
                        f"{spectrum.condition_constrained * MACHINE_EPSILON:.1e}); loosen the tolerance or reduce the contrast")
    elif round_off_note and tolerance is not None and spectrum.condition_constrained is not None and (
            spectrum.condition_constrained * MACHINE_EPSILON > tolerance):
        notes.append(f"level {m}: the round-off bound cond * eps = {spectrum.condition_constrained * MACHINE_EPSILON:.1e} "
                     f"exceeds the tolerance {tolerance:.0e}; results may miss it (compare with the invariance "
                     f"check)")
    if spectrum.nullspace_dim > spectrum.expected_nullspace_dim:
        problems.append(f"level {m}: {spectrum.nullspace_dim} null eigenvalues but the rigid motions of its pieces "
                        f"give {spectrum.expected_nullspace_dim}; likely cause: a zero-energy mechanism")
    if spectrum.nullspace_dim < spectrum.expected_nullspace_dim:
        if spectrum.rigid_energy is not None and spectrum.rigid_energy > NULL_RTOL * spectrum.lambda_max:
            notes.append(f"level {m}: its rigid motions are not null: Rayleigh quotient up to "
                         f"{spectrum.rigid_energy / spectrum.lambda_max:.1e} of lambda_max, above {NULL_RTOL:.0e}; "
                         f"likely cause: round-off in this level's Schur complement (stiffness contrast)")
        else:
            notes.append(f"level {m}: the eigensolver found {spectrum.nullspace_dim} null eigenvalues for the "
                         f"{spectrum.expected_nullspace_dim} rigid motions of its pieces (it missed copies of a "
                         f"multiple eigenvalue), so a mechanism could hide; rerun with -stability_min_eps_tol 1e-14")
    if problems and not warn_only:
        raise StabilityError("; ".join(problems))
    return problems + notes
