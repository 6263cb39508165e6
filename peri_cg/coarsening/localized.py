"""Localized coarsening: sparse, SPD levels with exact rigid-body modes and a certified error bound.

Level m is the Galerkin product K^m = P^T K^0 P of the level-0 stiffness (every level from level
0, as the exact method's default) with P = [I; X] (rows of the retained DOFs c: the identity; rows of the
excluded DOFs f: X), X a localized approximation of the exact X* = -K_ff^-1 K_fc:

    X = X_0 + sum_G Q_G,   Q_G = -(K_ff on the patch of G)^-1 (K_G P_0)_f   (zero outside the patch)

* X_0: linear interpolation from the level-m nodes (coarsening/interpolation.py), which carries
  every rigid motion exactly: P_0 r = r.
* K = sum_G K_G: the rank-one terms of the stiffness (model/assembly.StiffnessParts: bonds,
  and LPS families), grouped by the cell G of a grid whose cells hold `group` x `group` level-m
  cells (level-m cell size H = 2^m h); every K_G annihilates rigid motions, so K_G P_0 r = 0 and
  Q_G r = 0: P r = r exactly and K^m r = 0 to round-off for translations *and* rotations, at every
  radius (the localized corrector of LOD, Maalqvist-Peterseim, with Silling's kept nodes as the
  coarse space). C^m = -K^m_xq / (V_x V_q) is still a peridynamic micromodulus.
* The patch of G: the fine nodes within `radius` level-m cells of G (and the nodes its terms
  touch). With exact solves (patch = whole body) X = X* and K^m is the exact Schur complement.

The error is the Galerkin error K^m - K* = D^T K_ff D with D = X - X*, positive semi-definite
(the coarse model is stiffer, never softer) and quadratic in D. With the residual
R = K_ff X + K_fc = (K P)_f, D = K_ff^-1 R and

    ||K^m - K*||_2 = ||R^T K_ff^-1 R||_2 <= ||R||_2^2 / lambda_min(K_ff) = b,
    ||K^m - K*|| / ||K*|| <= b / (lambda_max(K^m) - b)         (K* >= K^m - b I)

`error_bound` is that relative bound (plus ROUNDOFF, the round-off of forming P^T K P), each part
on the safe side: ||R||_2 <= sqrt(||R||_1 ||R||_inf) (and <= ||R||_F); a Krylov-Schur
Ritz value of K^m, which lies below lambda_max(K^m); and lambda_min(K_ff) >= sigma, proved
by the inertia of K_ff - sigma I (no negative pivot in one MUMPS LDL^T factorization, sigma from a
shift-and-invert estimate). Both eigenvalues come from the routines (linalg/bounds.py) that the
operator interface calls on either layout (coarsening/layout.py), so the bound is the same on one
process and on any rank count.
`transfer_bound` = ||R||_2 / lambda_min(K_ff) bounds ||D||_2 (the error of refined displacements
per unit coarse displacement).

The knob: `radius` (in level-m cells) or `tolerance`, a target for `error_bound` from which the
radius is chosen per level (radius FIRST_RADIUS, then the radius predicted from the decay per cell,
DECAY until two radii are measured, growing until the bound meets the target or MAX_RADIUS).
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from peri_cg.coarsening.base import Coarsener, LevelBuild, RowsOf, SparseTransfer, from_level_0, transfer_from_cache
from peri_cg.coarsening.certificates import beyond_first_order, certificate, work_error_interval
from peri_cg.coarsening.exact import ExactTransfer
from peri_cg.coarsening.layout import free_mask
from peri_cg.coarsening import sizing
from peri_cg.coarsening.patches import Builder
from peri_cg.errors import InputError
from peri_cg.linalg.operator import SparseOperator
from peri_cg.model.pieces import rigid_modes_matrix

log = logging.getLogger(__name__)
DEFAULT_RADIUS = 4
MAX_RADIUS = 16
DECAY = 0.15  # the bound's decay per cell of radius, before two radii are measured (plates: 0.12-0.15)
DENSE_FRACTION = 0.25  # a level predicted to couple this share of its node pairs is built exact (`dense_anyway`)
EXACT_BYTES = 2**28  # ... if its dense K^m fits in this (5,792 DOFs)
BACK = 10  # a tolerance met this many times over is followed by a step back (`search_radius`)
BACK_STEPS = 2  # at most this many


class Localized(Coarsener):
    """The localized method on any layout (coarsening/layout.py): the patches' correctors through
    the layout, K^m and the certificate through the operator interface. `certify=False` (not a
    scene key) leaves out the certificate: what a preconditioner's hierarchy needs (CG with
    Galerkin coarse levels converges whatever the error of K^m, and the certificate's eigenvalue
    bounds cost more than the patch solves); a `tolerance` needs it, and keeps it."""

    name = "localized"
    SCHEMA = {"radius": (int, False, None), "tolerance": ((int, float), False, None),
              "operator_tolerance": ((int, float), False, None), "group": (int, False, None),
              "exact_when_dense": (bool, False, None)}
    # The tolerances' searches (exact_when_dense off: these bodies are small enough to be built exact,
    # which the probing method's examples check, and the distributed layout does not do).
    EXAMPLES = [{"radius": 2}, {"tolerance": 1e-8, "exact_when_dense": False},
                {"operator_tolerance": 1e-8, "exact_when_dense": False}]
    needs_parts = True
    FIRST_RADIUS, DECAY = 2, DECAY  # the radius search's first try and the decay it assumes before measuring one

    def __init__(self, radius: int | None = None, tolerance: float | None = None, group: int | None = None,
                 certify: bool = True, operator_tolerance: float | None = None, exact_when_dense: bool | None = None):
        given = {k: v for k, v in dict(radius=radius, tolerance=tolerance, group=group,
                                       operator_tolerance=operator_tolerance,
                                       exact_when_dense=exact_when_dense).items() if v is not None}
        super().__init__(**given)
        chosen = [key for key in ("radius", "tolerance", "operator_tolerance") if given.get(key) is not None]
        if len(chosen) > 1:
            raise InputError(f"coarsening: give radius or tolerance (the error of the scene's loads) or "
                             f"operator_tolerance (the error for any load), one of them, not {' and '.join(chosen)}: "
                             f"a tolerance chooses the radius", field=f"coarsening.{chosen[1]}")
        for key, value in (("radius", radius), ("group", group)):
            if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
                raise InputError(f"must be a whole number >= 1, got {value!r}", field=f"coarsening.{key}")
        for key, value in (("tolerance", tolerance), ("operator_tolerance", operator_tolerance)):
            if value is not None and not (isinstance(value, (int, float)) and not isinstance(value, bool)
                                          and 0 < value < 1):
                raise InputError(f"must be a number in (0, 1), e.g. 1e-6, got {value!r}", field=f"coarsening.{key}")
        self.radius = None if radius is None else int(radius)
        self.tolerance = None if tolerance is None else float(tolerance)
        self.operator_tolerance = None if operator_tolerance is None else float(operator_tolerance)
        self.group = None if group is None else int(group)
        if exact_when_dense is not None and not isinstance(exact_when_dense, (bool, np.bool_)):
            raise InputError(f"must be true or false, got {exact_when_dense!r}", field="coarsening.exact_when_dense")
        self.exact_when_dense = True if exact_when_dense is None else bool(exact_when_dense)
        self._exact: dict[int, ExactTransfer] = {}  # the transfers of the levels built exact (`exact_level`)
        self.certify = bool(certify) or self.tolerance is not None or self.operator_tolerance is not None
        self._builder = (None, None)  # (a layout's patches, their Builder): reused by the tries of one build

    def build(self, hierarchy, m: int) -> LevelBuild:
        """Level m at the fixed radius, or at the smallest radius whose bound meets the tolerance:
        `tolerance` bounds the relative work (end-force) error of the scene's own loads (the upper
        end of `load_error_interval` at the level's solution of them, `hierarchy.load_solution`),
        `operator_tolerance` the operator bound (`error_bound`, any load). Without loads to solve
        (`load_solution` None) a `tolerance` is taken for the operator bound, and the stats say so."""
        dense = self.dense_anyway(hierarchy, m)
        if dense is not None and hierarchy.layout.name == "replicated":
            return self.exact_level(hierarchy, m, dense)
        loads = self.tolerance is not None and hierarchy.load_solution is not None

        def attempt(radius):
            P, stats = self.prolongation(hierarchy, m, radius)
            # A try judged by the loads' error needs no operator bound: its eigenvalue (a
            # Krylov-Schur solve, 10 % of a try) is computed for the chosen radius only.
            K, bounds = self.galerkin_level(hierarchy, m, P, operator_bound=not loads)
            stats = dict(stats, **bounds)
            if loads:
                stats.update(self.load_error(hierarchy, m, P, K, stats["lambda_min_ff"]))
            return (P, K), stats

        tolerance = self.tolerance if self.tolerance is not None else self.operator_tolerance
        if tolerance is None:
            (P, K), stats = attempt(self.radius or DEFAULT_RADIUS)
        else:
            (P, K), stats = search_radius(attempt, tolerance, m,
                                          discard=lambda built: (built[0].destroy(), built[1].destroy()),
                                          key="load_error_bound" if loads else "error_bound",
                                          first=self.FIRST_RADIUS, decay=self.DECAY)
            stats["tolerance_target"] = ("the scene's loads" if loads else "any load (operator bound)" if
                                         self.tolerance is None else "any load (operator bound: no loads to solve)")
        if loads:
            top = K.largest_eigenvalue()
            stats.update(certificate(stats["residual_norm"], stats["lambda_min_ff"], top), lambda_max=top)
        self._builder = (None, None)  # its factorizations served this level's tries; free them
        if dense is not None:  # the distributed layout has no exact level: say what one process would do
            stats["exact_on_one_process"] = dense["exact_level"]
        self.built += [P, K]
        return LevelBuild(K, SparseTransfer(P, 0, m), stats)

    def coupling_reach(self, radius: int) -> int:
        """How far (level-m cells, along each axis) a coarse row of K^m reaches at `radius`: a
        group's corrector spreads `radius` cells past the group, whose first guess reaches one cell
        past it; a row couples two such supports (on the seed's bar: 24 cells at radius 7, group 3)."""
        group = self.group or max(1, radius // 2)
        return 2 * (radius + group + 1)

    def dense_anyway(self, hierarchy, m: int) -> dict | None:
        """Why level m is better built exact, or None. With a tolerance (`exact_when_dense`,
        default true; `build` takes it on the replicated layout only): the radius that DECAY predicts for it from an error of 1
        at radius 0 couples at least DENSE_FRACTION of the level's node pairs (the body is
        narrower than a coarse row's reach), and the dense level fits EXACT_BYTES. Sparse storage
        then saves less than 4x and its factorization fills in, while the exact Schur complement is
        one MUMPS factorization (on the seed's bar at 1e-6: 0.66, 0.19 and 0.14 s against 7-25 s a
        level; docs/performance.md) and has no error."""
        tolerance = self.tolerance if self.tolerance is not None else self.operator_tolerance
        if tolerance is None or not self.exact_when_dense:
            return None
        level, body = hierarchy.levels[m], hierarchy.body
        n_m = len(level.nodes) * hierarchy.levels[0].dof
        if 8.0 * n_m * n_m > EXACT_BYTES:
            return None
        radius = max(self.FIRST_RADIUS, int(np.ceil(np.log(tolerance) / np.log(self.DECAY))))
        reach = self.coupling_reach(radius) * body.h * 2**m
        tree = cKDTree(body.points[level.nodes])
        density = float(tree.count_neighbors(tree, reach, p=np.inf)) / len(level.nodes) ** 2
        if density < DENSE_FRACTION:
            return None
        return {"exact_level": f"the radius {radius} that the tolerance needs couples {density:.0%} of the level's "
                               f"node pairs (a body narrower than a coarse row's reach): the exact Schur complement is "
                               f"cheaper and has no error", "radius_predicted": radius, "density_predicted": density}

    def exact_level(self, hierarchy, m: int, why: dict) -> LevelBuild:
        """Level m as the exact method's default builds it: the MUMPS Schur complement of K^0 (its
        transfer: `transfer`, solves with a factorization of K^0_ff on first use)."""
        level0 = hierarchy.levels[0]
        K = level0.operator.schur(level0.dofs(hierarchy.levels[m].nodes))
        self.built.append(K)
        return LevelBuild(K, None, dict(why, error_bound=0.0))

    def load_error(self, hierarchy, m: int, P, K, lam_min: float) -> dict:
        """The certified interval of the relative work error of the scene's loads on the level
        (P, K^m) (`work_error_interval` at their coarse solution)."""
        u = hierarchy.load_solution(hierarchy.trial_level(m, K, SparseTransfer(P, 0, m)))
        lower, upper = work_error_interval(hierarchy.levels[0].operator, P, K, free_mask(hierarchy, m), u, lam_min)
        return {"load_error_interval": [lower, upper], "load_error_bound": beyond_first_order(upper)}

    def prolongation(self, hierarchy, m: int, radius: int):
        """(P = P_0 + sum_G Q_G as an operator on the hierarchy's layout, its stats)."""
        group = self.group or max(1, radius // 2)
        layout, body = hierarchy.layout, hierarchy.body
        patches = layout.patches(hierarchy, m, radius, group)
        if self._builder[0] is not patches:
            self._builder = (patches, Builder(patches, body.h * 2**m, body.points.min(axis=0), m,
                                              hierarchy.levels[0].dof))
        builder = self._builder[1]
        P = layout.prolongation(patches, builder.correction(radius, group))
        return P, {"radius": radius, "group": group, "patch_seconds": builder.seconds, "nonzeros_P": P.nonzeros,
                   "patch_factorizations": builder.factors.misses, "patch_reuses": builder.factors.hits}

    def galerkin_level(self, hierarchy, m: int, P, operator_bound: bool = True):
        """(K^m = P^T K^0 P, its certified bounds (module docstring) unless `certify` is off; with
        `operator_bound` False, only ||R|| and lambda_min(K_ff), what the loads' interval needs)."""
        K0 = hierarchy.levels[0].operator
        KP = K0.matmult(P)  # the certificate's residual R = (K^0 P)_f too
        try:
            K = K0.galerkin(P, KP, hierarchy.levels[0].dof, hierarchy.layout.row_tiles(hierarchy, m))
            if not self.certify:
                return K, {"error_bound": float("nan")}
            free = free_mask(hierarchy, m)
            norm_R = KP.norm_upper(free)
        finally:
            KP.destroy()
        lam_min = self.lambda_min(hierarchy, m, free)
        if not operator_bound:
            return K, {"residual_norm": float(norm_R), "lambda_min_ff": float(lam_min), "error_bound": float("nan")}
        top = K.largest_eigenvalue()  # a Ritz value (Krylov-Schur): it lies below lambda_max(K^m)
        return K, dict(certificate(norm_R, lam_min, top), lambda_max=top)

    def lambda_min(self, hierarchy, m: int, free: np.ndarray) -> float:
        """Certified lower bound of lambda_min(K_ff), once per level of a hierarchy (it does not
        depend on P; kept in `hierarchy.memo`, not in the method, which may serve several)."""
        key = ("lambda_min_ff", m)
        if key not in hierarchy.memo:
            K_ff = hierarchy.levels[0].operator.block(np.flatnonzero(free), np.flatnonzero(free))
            try:
                hierarchy.memo[key] = K_ff.certified_lambda_min()
            finally:
                K_ff.destroy()
        return hierarchy.memo[key]

    def dense_estimate(self, n0: int, n_m: int, dim: int) -> int:
        """The radius the estimates assume, negative for a level `dense_anyway` builds exact (coarsening/sizing.py)."""
        return sizing.dense(self, n0, n_m, dim, DENSE_FRACTION, EXACT_BYTES)

    def nonzeros_estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> float:
        return sizing.level_nonzeros(self, n0, nonzeros0, n_m, dim)

    def estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """Its patches' factors and work, P and K^m; the exact estimate for a level built exact (coarsening/sizing.py)."""
        return sizing.build(self, n0, nonzeros0, n_m, dim)

    def solve_estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        return sizing.solve(self, n0, nonzeros0, n_m, dim)

    def work_error_bound(self, hierarchy, m: int, u: np.ndarray) -> float:
        """u^T (K^m - K*) u = (D u)^T K_ff (D u) = ||K_ff^-1/2 R u||^2 <= ||R u||^2 / lambda_min(K_ff):
        relative to u^T K^m u. Evaluated at the level's own solution u (for the exact level's
        solution u* it bounds the error of the work of the prescribed displacements, and so of
        the end force of a pull along one component, since 0 <= g^T (Sigma^m - Sigma*) g <=
        u*^T (K^m - K*) u*); first-order accurate in place of u*."""
        level = hierarchy.levels[m]
        lam = level.stats.get("lambda_min_ff")
        if not lam:
            return float(level.stats.get("error_bound", 0.0))
        return beyond_first_order(work_error_interval(hierarchy.levels[0].operator, level.transfer.P,
                                                      level.operator, free_mask(hierarchy, m), u, lam)[1])

    def verify(self, hierarchy, m: int) -> str | None:
        """A level read from a cache file, checked against K^0 rather than against itself: P's
        retained rows the identity, P r = r for the rigid motions, and the certificate (and the
        loads' interval, given `hierarchy.load_solution`) recomputed from K^0 and P into the
        level's stats, the level refused if that misses the tolerance asked. A level built exact
        (no P) is the cache probe's."""
        level, level0, body = hierarchy.levels[m], hierarchy.levels[0], hierarchy.body
        if level.transfer is None:
            return None
        P = level.transfer.P
        kept = level0.dofs(level.nodes)
        offset = P.row_block(kept).add(SparseOperator(sp.identity(len(kept), format="csr")), -1.0)
        if offset.norm_inf() != 0.0:
            return f"level {m}'s P is not the identity at its retained DOFs"
        origin = np.zeros(body.dim)
        R0 = rigid_modes_matrix(body.points, level0.dof, origin)
        miss = np.abs(P @ rigid_modes_matrix(body.points[level.nodes], level0.dof, origin) - R0).max()
        if not miss <= 1e-10 * np.abs(R0).max():
            return f"level {m}'s P does not carry the rigid motions (P r - r up to {miss:.1e})"
        free = free_mask(hierarchy, m)
        KP = level0.operator.matmult(P)
        try:
            norm_R = KP.norm_upper(free)
        finally:
            KP.destroy()
        lam, top = self.lambda_min(hierarchy, m, free), level.operator.largest_eigenvalue()
        for stale in ("load_error_bound", "load_error_interval"):
            level.stats.pop(stale, None)
        level.stats.update(certificate(norm_R, lam, top), lambda_max=top)
        if hierarchy.load_solution is not None and self.tolerance is not None:
            level.stats.update(self.load_error(hierarchy, m, P, level.operator, lam))
        key, asked = (("load_error_bound", self.tolerance) if "load_error_bound" in level.stats else
                      ("error_bound", self.tolerance if self.tolerance is not None else self.operator_tolerance))
        if asked is not None and not level.stats[key] <= asked:
            return f"level {m}'s recomputed bound {level.stats[key]:.1e} misses the tolerance {asked:.0e}"
        return None

    def transfer_from_cache(self, arrays: dict, m: int) -> SparseTransfer:
        return transfer_from_cache(arrays, m)

    def transfer(self, hierarchy, fine: int, coarse: int):
        """P from level `coarse` to level 0, or its rows at the nodes of level `fine`; for a level
        built exact (`exact_level`, no P), S from level 0's factorization, or its rows."""
        if hierarchy[coarse].transfer is not None:
            return from_level_0(hierarchy, fine, coarse)
        if coarse not in self._exact:
            level0 = hierarchy.levels[0]
            self._exact[coarse] = ExactTransfer(hierarchy, 0, coarse, level0.operator,
                                                level0.dofs(hierarchy.levels[coarse].nodes))
        exact = self._exact[coarse]
        return exact if fine == 0 else RowsOf(exact, hierarchy.levels[0].dofs(hierarchy.levels[fine].nodes))

    def release(self):
        for transfer in self._exact.values():
            transfer.release()
        self._exact.clear()
        super().release()


def search_radius(attempt, tolerance: float, m: int, discard=None, key: str = "error_bound", first: int = 2,
                  decay: float = DECAY):
    """The smallest tried radius whose bound meets `tolerance` (or MAX_RADIUS): radius `first`, then the
    radius predicted from the bound's decay (`decay` per cell at first, then as measured).
    `attempt(radius)` builds the level at that radius and returns (what it built, its bounds);
    `discard(built)` frees a rejected try (each is rejected before the next is built, but a
    passing one stays while the step back is tried). A radius that meets the tolerance more than
    BACK times over, above a failing one more than a cell below, is followed by a step back (up to
    BACK_STEPS, each between the largest failing radius and the smallest passing one):
    the radius that the decay measured between the two predicts (the middle one if the failing
    bound is not finite), kept if it meets the tolerance too (an error asked for is delivered within about BACK of it, not far below at many more
    nonzeros). Returns (the chosen build, its bounds with `radii_tried`). The serial and the
    distributed localized methods search with it, so they choose the same radii."""
    bounds, radius, built = {}, first, None
    while True:
        if built is not None and discard is not None:
            discard(built)
        built, bounds[radius] = attempt(radius)
        bound = bounds[radius][key]
        if bound <= tolerance or radius >= MAX_RADIUS:
            break
        radius = min(MAX_RADIUS, max(predicted_radius(bounds, key, tolerance, decay, radius), radius + 1))
    for _ in range(BACK_STEPS):
        failed = [r for r in bounds if r < radius and not bounds[r][key] <= tolerance]
        if not (bounds[radius][key] < tolerance / BACK and failed and max(failed) < radius - 1):
            break
        lower, upper = max(failed), bounds[radius][key]
        if np.isfinite(bounds[lower][key]) and upper > 0:
            rate = min(max((upper / bounds[lower][key]) ** (1.0 / (radius - lower)), 0.02), 0.8)
            back = lower + int(np.ceil(np.log(tolerance / bounds[lower][key]) / np.log(rate)))
        else:  # no finite bound below: halve the gap
            back = (lower + radius) // 2
        back = min(max(back, lower + 1), radius - 1)
        smaller, bounds[back] = attempt(back)
        if bounds[back][key] <= tolerance:
            built, smaller, radius = smaller, built, back
        if discard is not None:
            discard(smaller)
    stats = bounds[radius]
    if stats[key] > tolerance:
        log.warning("level %d: error bound %.1e above the tolerance %.0e at the largest radius %d",
                    m, stats[key], tolerance, radius)
    return built, dict(stats, radii_tried=sorted(bounds))


def predicted_radius(bounds: dict, key: str, tolerance: float, decay: float, radius: int) -> int:
    """The radius at which the bound reaches `tolerance`, from the last tried one and the decay per
    cell (`decay` until two finite bounds measure it)."""
    known = sorted((r, s[key]) for r, s in bounds.items() if np.isfinite(s[key]))
    rate = decay
    if len(known) >= 2 and known[-2][1] > known[-1][1] > 0:
        rate = (known[-1][1] / known[-2][1]) ** (1.0 / (known[-1][0] - known[-2][0]))
    rate = min(max(rate, 0.02), 0.8)
    if not known:
        return radius + 2
    return known[-1][0] + int(np.ceil(np.log(tolerance / known[-1][1]) / np.log(rate)))
