"""The implicit method: the exact level, matrix-free, preconditioned by the localized level.

Level m is K* = K_cc - K_cf K_ff^-1 K_fc of the level-0 stiffness, never formed: each product is
an inner CG solve with K_ff (linalg/implicit.py), O(N) at the inner tolerance. A coarse problem is
solved with an outer CG preconditioned by the localized level of radius `radius` (factored by
MUMPS): the localized K^m is spectrally close to K* (K* <= K^m <= (1 + eps) K*), so the outer
iteration count is small and falls as the radius grows. The same inner solves give the transfer
(refinement, restriction, the rows of S for a region) and rows of C^m on demand (the seed's
micromodulus figure needs one row of a node: `dof` products).

error_bound: an estimate, not a certificate: kappa(K_ff) * tolerance, the relative error of a
product whose inner solve reached the relative residual `tolerance` (kappa(K_ff) from the
localized builder's certified lambda_min and the Gershgorin bound on lambda_max).
"""
from __future__ import annotations

import numpy as np

from peri_cg.coarsening.base import Coarsener, LevelBuild, dense_galerkin
from peri_cg.coarsening.localized import Localized
from peri_cg.errors import InputError
from peri_cg.linalg.implicit import ImplicitSchur


class Implicit(Coarsener):
    name = "implicit"
    SCHEMA = {"tolerance": ((int, float), False, None), "radius": (int, False, None)}
    EXAMPLES = [{"tolerance": 1e-11, "radius": 2}]
    needs_parts = True
    # What its error_bound is, for a report that finds a difference above it (app/stages/solve.py).
    ESTIMATE = ("cond(K_ff) x tolerance, the error of one product (not a certificate), which the coarse solve can "
                "amplify by the coarse problem's condition number")

    def __init__(self, tolerance: float = 1e-10, radius: int = 2):
        super().__init__(tolerance=tolerance, radius=radius)
        if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not 0 < tolerance < 1:
            raise InputError(f"must be a number in (0, 1), e.g. 1e-10, got {tolerance!r}", field="coarsening.tolerance")
        if isinstance(radius, bool) or int(radius) != radius or radius < 1:
            raise InputError(f"must be a whole number >= 1, got {radius!r}", field="coarsening.radius")
        self.tolerance, self.radius = float(tolerance), int(radius)
        self._operators: list[ImplicitSchur] = []

    def estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """The preconditioner, the localized level at `radius` (its patches, P and K^m: Localized's
        estimate), and the certified lambda_min of K_ff (a shift-invert factorization of about K^0's)."""
        e = Localized(radius=self.radius).estimate(n0, nonzeros0, n_m, dim)
        return {"bytes": e["bytes"] + 12.0 * nonzeros0 * 8, "flops": e["flops"] + 2500.0 * n0**1.5}

    def solve_estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """Outer CG (about 10 iterations), each an inner CG on K_ff (about 30 products of K^0), plus
        the factor of the localized preconditioner."""
        return {"bytes": 12.0 * nonzeros0 * 4, "flops": 10 * 30 * 2.0 * nonzeros0 + 2500.0 * n_m ** 1.5}

    def build(self, hierarchy, m: int) -> LevelBuild:
        """On any layout: the preconditioner is the localized level at `radius` without its
        certificate (coarsening/localized.py), the inner solves run on K^0's communicator."""
        level0 = hierarchy.levels[0]
        localized = Localized(radius=self.radius, certify=False)
        P, _ = localized.prolongation(hierarchy, m, self.radius)
        try:
            preconditioner = level0.operator.galerkin(P, block_size=level0.dof)
        finally:
            P.destroy()
        self.built.append(preconditioner)
        op = ImplicitSchur(level0.operator, level0.dofs(hierarchy.levels[m].nodes), preconditioner, self.tolerance,
                           f"implicit_l{m}_inner_")
        return self.built_level(op, m, op.K_ff.certified_lambda_min(), op.K_ff.norm_inf())

    def built_level(self, op: ImplicitSchur, m: int, lam_min: float, gershgorin: float) -> LevelBuild:
        """The built level of the matrix-free `op` (kept for `release`), with its bound from a
        certified lambda_min(K_ff) and the Gershgorin bound max_i sum_j |K_ff,ij| of lambda_max:
        cond(K_ff) x the inner tolerance."""
        self._operators.append(op)
        stats = {"error_bound": min(1.0, gershgorin / lam_min * self.tolerance), "cond_ff_bound": gershgorin / lam_min}
        return LevelBuild(op, ImplicitTransfer(op, 0, m), stats)

    def transfer(self, hierarchy, fine: int, coarse: int):
        if fine != 0:
            raise InputError("the implicit method refines to level 0 only; use to=0")
        return hierarchy[coarse].transfer

    def release(self):
        super().release()
        for op in self._operators:
            op.destroy()
        self._operators.clear()


class ImplicitTransfer:
    """S = [I; -K_ff^-1 K_fc] applied with the operator's inner solves."""

    def __init__(self, op: ImplicitSchur, fine: int, coarse: int):
        self.op, self.fine, self.coarse = op, fine, coarse

    def prolong(self, u_coarse: np.ndarray) -> np.ndarray:
        u_coarse = np.asarray(u_coarse, dtype=float)
        out = np.empty((len(self.op.kept) + len(self.op.free),) + u_coarse.shape[1:])
        out[self.op.kept] = u_coarse
        out[self.op.free] = -self.op.solve_ff(self.op.K_fc @ u_coarse)
        return out

    def restrict(self, f_fine: np.ndarray) -> np.ndarray:
        f_fine = np.asarray(f_fine, dtype=float)
        return f_fine[self.op.kept] - self.op.K_cf @ self.op.solve_ff(f_fine[self.op.free])

    def matrix(self) -> np.ndarray:
        return self.prolong(np.eye(len(self.op.kept)))

    def rows(self, fine_dofs: np.ndarray) -> np.ndarray:
        fine_dofs = np.asarray(fine_dofs)
        n = len(self.op.kept) + len(self.op.free)
        position = np.full(n, -1)
        position[self.op.free] = np.arange(len(self.op.free))
        free_rows = fine_dofs[position[fine_dofs] >= 0]
        unit = np.zeros((len(self.op.free), len(free_rows)))
        unit[position[free_rows], np.arange(len(free_rows))] = 1.0
        Y = self.op.solve_ff(unit)                      # columns of K_ff^-1 (symmetric)
        out = np.zeros((len(fine_dofs), len(self.op.kept)))
        out[position[fine_dofs] >= 0] = -np.asarray(Y.T @ self.op.K_fc)
        kept_position = np.full(n, -1)
        kept_position[self.op.kept] = np.arange(len(self.op.kept))
        hit = kept_position[fine_dofs] >= 0
        out[np.flatnonzero(hit), kept_position[fine_dofs[hit]]] = 1.0
        return out

    def galerkin(self, A):
        return dense_galerkin(self.matrix(), A)
