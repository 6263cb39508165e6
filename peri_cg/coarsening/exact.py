"""Exact coarsening (Silling): static condensation, K^m the Schur complement, S^m exact.

Going from a fine level to a coarse one, the DOFs c of the retained nodes are kept and the DOFs f
of the excluded nodes "float" (static condensation):

    S = [I; -K_ff^-1 K_fc]           u^fine = S u^coarse
    K^coarse = K_cc - K_cf K_ff^-1 K_fc     (the Schur complement; equals S^T K^fine S)

Schur complements compose (the quotient property), so K^m can be condensed from the previous
level (`schur_from = "previous_level"`: a dense Schur complement of K^{m-1}) or straight from the
sparse K^0 (`schur_from = "level_0"`: one MUMPS factorization of K^0 with the level-m DOFs as its
Schur block). Both agree to round-off (tests/test_coarsen.py); "level_0" is the default (up to 4x
more accurate at contrast 1e9, docs/stability.md). The option's old name, `route` ("direct" for
"level_0", "level" for "previous_level"), still works with a DeprecationWarning: it is not the
[parallel] route.

The transfer from level m to any finer level `to` is exact in one step from K^to (the quotient
property again): its factorization of K^to_ff is cached per (to, m) and serves refinement,
regional rows of S, restriction and Galerkin products. The rows of S for a region are n_R solves
with that factor (K_ff is symmetric, so rows of K_ff^-1 are its columns): the cost follows the
region. (Truncating the solve to a patch around the region is not exact: the excluded block's
inverse decays only about 10x per 0.6 length units on the composite bar.)
"""
from __future__ import annotations

import warnings

import numpy as np

from peri_cg.coarsening.base import Coarsener, LevelBuild, dense_galerkin
from peri_cg.errors import InputError
from peri_cg.linalg.operator import LevelOperator

SCHUR_FROM = ("level_0", "previous_level")   # what every level's Schur complement is condensed from
OLD_NAMES = {"direct": "level_0", "level": "previous_level"}   # the deprecated `route` values


class Exact(Coarsener):
    name = "exact"
    # `route` is schur_from's deprecated name (its old values), accepted and mapped by __init__.
    SCHEMA = {"schur_from": (str, False, SCHUR_FROM), "route": (str, False, tuple(OLD_NAMES))}
    EXAMPLES = [{"schur_from": "level_0"}, {"schur_from": "previous_level"}]
    COUNTERS = {"schur_from_level0": 0, "schur_from_dense": 0, "solution_operators": 0, "factorizations": 0}

    def __init__(self, schur_from: str | None = None, route: str | None = None):
        if route is not None:
            schur_from = renamed_route(route, schur_from)
        schur_from = SCHUR_FROM[0] if schur_from is None else schur_from
        super().__init__(schur_from=schur_from)
        if schur_from not in SCHUR_FROM:
            raise InputError(f"coarsening.schur_from {schur_from!r} is unknown; use one of {list(SCHUR_FROM)}",
                             field="coarsening.schur_from")
        self.schur_from = schur_from
        self._transfers: dict[tuple[int, int], ExactTransfer] = {}

    @classmethod
    def from_cache(cls, fields: dict) -> Exact:
        """A cache written under the old name (method/route) loads as the same method, silently."""
        fields = dict(fields)
        if "route" in fields:
            fields["schur_from"] = np.asarray(OLD_NAMES[str(fields.pop("route"))])
        return super().from_cache(fields)

    def build(self, hierarchy, m: int) -> LevelBuild:
        level = hierarchy.levels[m]
        if self.schur_from == "level_0" or m == 1:
            level0 = hierarchy.levels[0]
            K = level0.operator.schur(level0.dofs(level.nodes))
            hierarchy.counts["schur_from_level0"] += 1
        else:
            below = hierarchy[m - 1]
            K = below.operator.schur(below.dofs(below.local(level.nodes)))
            hierarchy.counts["schur_from_dense"] += 1
        return LevelBuild(K, None, {"error_bound": 0.0})

    def estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """A dense n_m x n_m level; MUMPS's Schur step costs a factorization of K^0 (as level 0's solve:
        2.1e4 n0^1.25 flops in 2D, 150 n0^2 in 3D) plus n_m^2 per separator front: 8 n_m^2 sqrt(n0) in
        2D, 30 in 3D (the composite bar's 3 levels in 1.8 s, block_3d's 2 in 1.7 s; docs/performance.md)."""
        factor = 2.1e4 * n0**1.25 if dim <= 2 else 150.0 * n0**2
        front = 8.0 if dim <= 2 else 30.0
        return {"bytes": 8 * n_m**2 * 2 + 20 * nonzeros0, "flops": factor + front * n_m**2 * n0 ** 0.5}

    def solve_estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """The dense factor of the level (LAPACK Cholesky, n_m^3 / 10 at the rate: 3e10 flop/s on two
        cores) and the copy into a PETSc dense matrix (300 n_m^2): the composite bar's level 1 (3562
        DOFs) in 1.0 s, plate_localized_2d's exact level 3 (4850) in 1.25 s."""
        return {"bytes": 8.0 * n_m * n_m, "flops": n_m**3 / 10.0 + 300.0 * n_m * n_m}

    def transfer(self, hierarchy, fine: int, coarse: int) -> ExactTransfer:
        key = (fine, coarse)
        if key not in self._transfers:
            lf, lc = hierarchy[fine], hierarchy.levels[coarse]
            kept = lf.dofs(lf.local(lc.nodes))
            self._transfers[key] = ExactTransfer(hierarchy, fine, coarse, lf.operator, kept)
        return self._transfers[key]

    def release(self):
        for transfer in self._transfers.values():
            transfer.release()
        self._transfers.clear()


def renamed_route(route, schur_from=None) -> str:
    """schur_from for the deprecated option `route` ("direct" | "level"), with a one-line
    DeprecationWarning naming the new key and value (InputError for an unknown value or both keys)."""
    if route not in OLD_NAMES:
        raise InputError(f"coarsening.route {route!r} is unknown; route is the deprecated name of schur_from: use "
                         f"schur_from = one of {list(SCHUR_FROM)}", field="coarsening.route")
    if schur_from is not None:
        raise InputError("route is the deprecated name of schur_from; give schur_from alone", field="coarsening.route")
    new = OLD_NAMES[route]
    warnings.warn(f"coarsening.route = {route!r} is deprecated (it is not the [parallel] route); write "
                  f"schur_from = {new!r}", DeprecationWarning, stacklevel=3)
    return new


class ExactTransfer:
    """S = [I; -K_ff^-1 K_fc] from level `coarse` to level `fine`, kept implicit: K_ff is factored
    once, on first use, and every product is a solve with that factor."""

    def __init__(self, hierarchy, fine: int, coarse: int, K: LevelOperator, kept: np.ndarray):
        self.hierarchy, self.fine, self.coarse = hierarchy, fine, coarse
        self.K, self.kept = K, kept
        self.free = np.setdiff1d(np.arange(K.n), kept)
        self._factor = None

    @property
    def factor(self):
        if self._factor is None:
            counts = self.hierarchy.counts  # a localized hierarchy's exact levels count too
            counts["factorizations"] = counts.get("factorizations", 0) + 1
            self._factor = self.K.block(self.free, self.free).factor()
        return self._factor

    def release(self):
        if self._factor is not None:
            self._factor.destroy()
            self._factor = None

    def prolong(self, u_coarse: np.ndarray) -> np.ndarray:
        u_coarse = np.asarray(u_coarse, dtype=float)
        out = np.empty((self.K.n,) + u_coarse.shape[1:])
        out[self.kept] = u_coarse
        out[self.free] = -self.factor.solve(self.K.block(self.free, self.kept) @ u_coarse)
        return out

    def restrict(self, f_fine: np.ndarray) -> np.ndarray:
        """S^T f = f_c - K_cf K_ff^-1 f_f."""
        f_fine = np.asarray(f_fine, dtype=float)
        y = self.factor.solve(f_fine[self.free])
        return f_fine[self.kept] - self.K.block(self.kept, self.free) @ y

    def matrix(self) -> np.ndarray:
        self.hierarchy.counts["solution_operators"] = self.hierarchy.counts.get("solution_operators", 0) + 1
        S = np.zeros((self.K.n, len(self.kept)))
        S[self.kept] = np.eye(len(self.kept))
        S[self.free] = -self.factor.solve(self.K.dense_block(self.free, self.kept))
        return S

    def rows(self, fine_dofs: np.ndarray) -> np.ndarray:
        """Rows of S for the given fine DOFs: one solve per excluded DOF among them."""
        fine_dofs = np.asarray(fine_dofs)
        rows_free = np.flatnonzero(np.isin(self.free, fine_dofs))   # positions within `free`
        rows_kept = np.flatnonzero(np.isin(self.kept, fine_dofs))   # positions within `kept`
        S_R = np.zeros((len(fine_dofs), len(self.kept)))
        position = {dof: i for i, dof in enumerate(fine_dofs)}
        if len(rows_free):  # a region of retained DOFs only needs no solve (MUMPS refuses zero right-hand sides)
            unit = np.zeros((len(self.free), len(rows_free)))
            unit[rows_free, np.arange(len(rows_free))] = 1.0
            Y = self.factor.solve(unit)                              # columns of K_ff^-1
            S_R[[position[d] for d in self.free[rows_free]]] = -np.asarray(Y.T @ self.K.block(self.free, self.kept))
        S_R[[position[d] for d in self.kept[rows_kept]], rows_kept] = 1.0
        return S_R

    def galerkin(self, A: LevelOperator) -> LevelOperator:
        return dense_galerkin(self.matrix(), A)
