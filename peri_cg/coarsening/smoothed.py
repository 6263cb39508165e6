"""Smoothed interpolation: a preconditioner's hierarchy at the cost of a few sparse products.

The ideal (exact) interpolation to level m is P* = [I; X*] with K_ff X* = -K_fc. The localized
method (coarsening/localized.py) approximates X* by patch solves; this method takes instead a few
steps of damped Jacobi for that system, started from the linear interpolation P_0 (the first guess
of the localized method, coarsening/interpolation.first_guess):

    P_{k+1} = P_k - omega D^-1 (K P_k)_f        (rows of the excluded DOFs f only; D = diag K)

* Each step is one step of the iteration that converges to X* (omega < 2 / lambda_max(D_ff^-1 K_ff)),
  so P_k is ideal interpolation localized by polynomial degree: row i reaches k horizons past
  P_0's support. It is smoothed aggregation's prolongator (Vanek, Mandel, Brezina), with
  Silling's retained nodes and their linear interpolation in place of aggregates and their modes.
* Rigid motions stay exact: K r = 0, so P_{k+1} r = P_k r = P_0 r = r for translations and
  rotations, and every coarse space holds them; the retained rows stay the identity.
* omega = 4 / (3 g), g >= lambda_max(D_ff^-1/2 K_ff D_ff^-1/2) the Gershgorin bound (largest
  scaled absolute row sum): omega lambda_max <= 4/3 < 2, so every step is a convergent Jacobi step,
  with no eigensolver (smoothed aggregation takes 4/3 over a Lanczos estimate; on the bar and the
  LPS block of docs/multigrid.md the iterations were the same for omega lambda_max from 0.8 to 1.5).
* K^m = P^T K P (Galerkin): SPD whatever the number of steps, but not certified; with more steps
  it approaches the exact Schur complement from above (Galerkin error D^T K_ff D, D = X - X*,
  decreasing in the K_ff norm at every step), slowly: Jacobi's rate is 1 - O((h/H)^2).

It is the hierarchy for PCMG (solvers/multigrid.py), not a coarse-graining method: without a
certificate its registry entry (coarsening/methods.py) is a preconditioner hierarchy, not a scene
method. Written once against the operator interface: the same code on one process (scipy) and
across the ranks (PETSc), equal to round-off. docs/multigrid.md measures it
against the localized levels and GAMG.
"""
from __future__ import annotations

import numpy as np

from peri_cg.coarsening.base import Coarsener, LevelBuild, SparseTransfer, from_level_0, transfer_from_cache
from peri_cg.coarsening.layout import free_mask
from peri_cg.errors import InputError, SingularBlock
from peri_cg.linalg.operator import LevelOperator

DAMPING = 4.0 / 3.0  # omega lambda_max: the smoother of smoothed aggregation


class Smoothed(Coarsener):
    """Level m from level 0 by `sweeps` damped-Jacobi steps on the linear interpolation (module
    docstring); the transfer is P from level m to level 0, as the localized method's."""

    name = "smoothed"
    SCHEMA = {"sweeps": (int, False, None)}
    EXAMPLES = [{"sweeps": 1}]

    def __init__(self, sweeps: int = 1):
        if isinstance(sweeps, bool) or not isinstance(sweeps, (int, np.integer)) or sweeps < 0:
            raise InputError(f"must be a whole number >= 0, got {sweeps!r}", field="coarsening.sweeps")
        super().__init__(sweeps=int(sweeps))
        self.sweeps = int(sweeps)

    def build(self, hierarchy, m: int) -> LevelBuild:
        K0 = hierarchy.levels[0].operator
        P, omega = smoothed_prolongation(K0, hierarchy.layout.first_guess(hierarchy, m), free_mask(hierarchy, m),
                                         self.sweeps)
        K = K0.galerkin(P, block_size=hierarchy.levels[0].dof, tiles=hierarchy.layout.row_tiles(hierarchy, m))
        self.built += [P, K]
        stats = {"error_bound": float("nan"), "omega": omega, "sweeps": self.sweeps, "nonzeros_P": P.nonzeros}
        return LevelBuild(K, SparseTransfer(P, 0, m), stats)

    def estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """P's rows reach `sweeps` horizons past the linear interpolation; K^m about as sparse."""
        grow = (nonzeros0 / max(n0, 1)) * self.sweeps + 2**dim
        return {"bytes": 12 * (n0 * grow + n_m * grow * 4), "flops": 2.0 * nonzeros0 * grow * (self.sweeps + 1)}

    def transfer_from_cache(self, arrays: dict, m: int) -> SparseTransfer:
        return transfer_from_cache(arrays, m)

    def transfer(self, hierarchy, fine: int, coarse: int) -> SparseTransfer:
        return from_level_0(hierarchy, fine, coarse)


def smoothed_prolongation(K: LevelOperator, P0: LevelOperator, free: np.ndarray, sweeps: int,
                          omega: float | None = None) -> tuple[LevelOperator, float]:
    """(P_sweeps, omega): `sweeps` damped-Jacobi steps P <- P - omega D^-1 (K P)_f on P0 (which it
    takes over: destroyed unless returned), the retained rows (`free` False) left as they are
    (module docstring). omega: DAMPING / lambda_max(D_ff^-1 K_ff) bounded by `gershgorin_bound`,
    unless given. Any backend of the operator interface."""
    free = np.asarray(free, dtype=bool)
    diagonal = K.diagonal()
    if np.any(diagonal[free] <= 0):
        raise without_stiffness()
    if not free.any():  # every DOF retained: P_0 is the identity, nothing to smooth
        sweeps = 0
    if omega is None and sweeps:
        omega = DAMPING / gershgorin_bound(K, free)
    P = P0
    if sweeps:
        S = K.diagonal_scale(omega * free / np.where(diagonal > 0, diagonal, 1.0))
        try:
            for _ in range(sweeps):
                SP = S.matmult(P)
                P, previous = P.add(SP, -1.0), P
                SP.destroy()
                previous.destroy()
        finally:
            S.destroy()
    return P, float(omega or 0.0)


def without_stiffness() -> SingularBlock:
    """The refusal of an excluded DOF whose diagonal is not positive."""
    return SingularBlock("K_ff has a zero or negative diagonal entry: an excluded DOF without stiffness (a node "
                         "without bonds) cannot be interpolated by smoothing; keep it on the level "
                         "(coarsen(keep=...)) or remove it from the body")


def gershgorin_bound(K: LevelOperator, rows: np.ndarray) -> float:
    """An upper bound of lambda_max(D^-1/2 K D^-1/2) over the rows where `rows` is true (D = diag K
    > 0 there): the largest sum_j |K_ij| / sqrt(K_ii K_jj) (Gershgorin's circles; the columns of
    the other rows only enlarge the sums)."""
    diagonal = np.abs(K.diagonal())
    scale = np.divide(1.0, np.sqrt(diagonal), out=np.zeros_like(diagonal), where=diagonal > 0)
    sums = K.scaled_abs_row_sums(scale)
    rows = np.asarray(rows, dtype=bool)
    return float(sums[rows].max()) if rows.any() else 0.0
