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
radius is chosen per level (radius 2, then 4, then the radius predicted from the decay between
them, growing until the bound meets the target or MAX_RADIUS).
"""
from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from peri_cg.coarsening.base import Coarsener, LevelBuild, SparseTransfer, from_level_0, transfer_from_cache
from peri_cg.coarsening.certificates import ROUNDOFF, beyond_first_order, certificate, work_error_interval
from peri_cg.coarsening.layout import free_mask
from peri_cg.coarsening.patches import (BATCH_ENTRIES, DENSE_PATCH, PatchFactors, add_partial, assemble_triplets,
                                        cell_keys, gather_rows, row_entries)
from peri_cg.errors import InputError

log = logging.getLogger(__name__)
DEFAULT_RADIUS = 4
MAX_RADIUS = 16
DECAY = 0.15  # the bound's decay per cell of radius, before two radii are measured (plates: 0.12-0.15)


class Localized(Coarsener):
    """The localized method on any layout (coarsening/layout.py): the patches' correctors through
    the layout, K^m and the certificate through the operator interface. `certify=False` (not a
    scene key) leaves out the certificate: what a preconditioner's hierarchy needs (CG with
    Galerkin coarse levels converges whatever the error of K^m, and the certificate's eigenvalue
    bounds cost more than the patch solves); a `tolerance` needs it, and keeps it."""

    name = "localized"
    SCHEMA = {"radius": (int, False, None), "tolerance": ((int, float), False, None),
              "operator_tolerance": ((int, float), False, None), "group": (int, False, None)}
    EXAMPLES = [{"radius": 2}, {"tolerance": 1e-8}, {"operator_tolerance": 1e-8}]
    needs_parts = True

    def __init__(self, radius: int | None = None, tolerance: float | None = None, group: int | None = None,
                 certify: bool = True, operator_tolerance: float | None = None):
        given = {k: v for k, v in dict(radius=radius, tolerance=tolerance, group=group,
                                       operator_tolerance=operator_tolerance).items() if v is not None}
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
        self.certify = bool(certify) or self.tolerance is not None or self.operator_tolerance is not None
        self._builder = (None, None)  # (a layout's patches, their Builder): reused by the tries of one build

    def build(self, hierarchy, m: int) -> LevelBuild:
        """Level m at the fixed radius, or at the smallest radius whose bound meets the tolerance:
        `tolerance` bounds the relative work (end-force) error of the scene's own loads (the upper
        end of `load_error_interval` at the level's solution of them, `hierarchy.load_solution`),
        `operator_tolerance` the operator bound (`error_bound`, any load). Without loads to solve
        (`load_solution` None) a `tolerance` is taken for the operator bound, and the stats say so."""
        loads = self.tolerance is not None and hierarchy.load_solution is not None

        def attempt(radius):
            P, stats = self.prolongation(hierarchy, m, radius)
            K, bounds = self.galerkin_level(hierarchy, m, P)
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
                                          key="load_error_bound" if loads else "error_bound")
            stats["tolerance_target"] = ("the scene's loads" if loads else "any load (operator bound)" if
                                         self.tolerance is None else "any load (operator bound: no loads to solve)")
        self._builder = (None, None)  # its factorizations served this level's tries; free them
        self.built += [P, K]
        return LevelBuild(K, SparseTransfer(P, 0, m), stats)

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

    def galerkin_level(self, hierarchy, m: int, P):
        """(K^m = P^T K^0 P, its certified bounds (module docstring) unless `certify` is off)."""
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
        top = K.largest_eigenvalue()  # a Ritz value (Krylov-Schur): it lies below lambda_max(K^m)
        return K, dict(certificate(norm_R, self.lambda_min(hierarchy, m, free), top), lambda_max=top)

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

    def estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """Sparse: a coarse row couples the nodes within about 2 (radius + 1) coarse cells, P's rows
        about (radius + 2)^dim coarse nodes; the patch solves cost about their size cubed each."""
        radius = self.radius or 6
        row = min(n_m, (2 * radius + 3) ** dim * 3)
        patch = ((2 * radius + 2) * 2) ** dim * 2
        groups = max(1.0, n_m / max(1, (radius // 2) ** dim))
        return {"bytes": 12 * (n_m * row + n0 * (radius + 2) ** dim * 3),
                "flops": groups * (patch**3 / 3 + 2 * patch**2 * 100)}

    def solve_estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """A sparse level: MUMPS fill and work as for level 0, with the level's rows (about
        (2 radius + 3)^dim coarse nodes each, 3x more than level 0's in 2D at radius 6)."""
        radius = self.radius or 6
        nonzeros = n_m * min(n_m, (2 * radius + 3) ** dim * 2)
        fill = 8.0 if dim <= 2 else 40.0
        return {"bytes": 12.0 * nonzeros * fill, "flops": 2500.0 * (nonzeros / max(nonzeros0 / n0, 1.0)) ** (
            1.5 if dim <= 2 else 2.0)}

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

    def transfer_from_cache(self, arrays: dict, m: int) -> SparseTransfer:
        return transfer_from_cache(arrays, m)

    def transfer(self, hierarchy, fine: int, coarse: int) -> SparseTransfer:
        """P from level `coarse` to level 0, or its rows at the nodes of level `fine`."""
        return from_level_0(hierarchy, fine, coarse)


class Builder:
    """The patch correctors of one process's share of a level (a layout's `Patches`): cell
    groups, patches and their solves.

    patches  K (scipy CSR, exact on every patch), points, kept (identity rows of P), P0 (the first
             guess, columns = the level-m DOFs), parts (the rank-one terms of the groups handled here)
    cell     the level-m cell size 2^m h;  origin: the corner of the grid of cells (the body's)
    """

    def __init__(self, patches, cell: float, origin: np.ndarray, m: int, dof: int):
        K, kept, P0, parts = patches.K, patches.kept, patches.P0, patches.parts
        self.K, self.points, self.kept, self.P0, self.parts = K, patches.points, kept, P0, parts
        self.m, self.dof, self.cell, self.origin = m, dof, cell, origin
        is_free = np.ones(K.shape[0], dtype=bool)
        is_free[kept] = False
        self.is_free = is_free
        self.free = np.flatnonzero(is_free)
        self.HP0 = sp.csr_matrix(parts.H @ P0)
        for A in (self.K, self.HP0, parts.H):  # no duplicate entries: `gather_rows` writes each once
            A.sum_duplicates()
        self._position = np.full(K.shape[0], -1, dtype=np.int64)  # scratch of `_block`, all -1 between uses
        self.seconds = 0.0
        self.factors = PatchFactors()

    def correction(self, radius: int, group: int | None = None) -> sp.csr_matrix:
        """sum_G Q_G over the groups of this builder's terms (rows: its nodes' DOFs)."""
        t0 = time.perf_counter()
        if self.parts.H.shape[0] == 0:  # a rank whose groups are all another's
            return sp.csr_matrix(self.P0.shape)
        group = group or max(1, radius // 2)
        size = self.cell * group
        key = cell_keys(np.floor((self.parts.centres - self.origin) / size).astype(np.int64))
        order = np.argsort(key, kind="stable")
        starts = np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1]])
        stops = np.r_[starts[1:], len(order)]
        centres = np.array([np.floor((self.parts.centres[order[a]] - self.origin) / size) for a in starts])
        centres = self.origin + (centres + 0.5) * size
        tree = cKDTree(self.points)
        reach = 0.5 * size + radius * self.cell + 1e-9 * self.cell
        patches = tree.query_ball_point(centres, reach, p=np.inf) if len(starts) else []
        sums: list[sp.csr_matrix] = []  # partial sums of the batches (`add_partial`)
        batch: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        # Many small dense factorizations: a threaded BLAS only adds its start-up (and, on a busy
        # machine, spin-waiting threads: 26 ms instead of 0.1 ms a solve, measured) to each.
        with threadpool_limits(1, user_api="blas"):
            entries = 0
            for g, (a, b) in enumerate(zip(starts, stops)):
                batch.append(self._corrector(order[a:b], np.asarray(patches[g], dtype=np.int64)))
                entries += batch[-1][2].size
                if entries >= BATCH_ENTRIES or g == len(starts) - 1:  # bounded memory of the triplets
                    add_partial(sums, assemble_triplets(batch, self.P0.shape))
                    batch, entries = [], 0
        Q = sp.csr_matrix(self.P0.shape)
        for partial in sums:
            Q = Q + partial
        self.seconds = time.perf_counter() - t0
        return Q

    def _corrector(self, rows: np.ndarray, patch_nodes: np.ndarray):
        """-(K_ff on the patch)^-1 (K_G P_0)_f for the terms `rows` of one group G, as COO parts.
        The small blocks are gathered with numpy (`gather_rows`, `_block`): scipy's fancy
        indexing cost about 1 ms a call, 55 % of a level's build at radius 1 (measured)."""
        touched, H_d = gather_rows(self.parts.H, rows)
        columns, M_d = gather_rows(self.HP0, rows)
        free = self.is_free[touched]
        free_touched = touched[free]
        if len(free_touched) == 0 or len(columns) == 0:
            return free_touched, columns, np.zeros((len(free_touched), len(columns)))
        # (K_G P_0) on the free DOFs it touches: small dense products.
        B = H_d[:, free].T @ (self.parts.s[rows, None] * M_d)
        nodes = np.union1d(patch_nodes, touched // self.dof)
        dofs = (self.dof * nodes[:, None] + np.arange(self.dof)).ravel()
        patch = dofs[self.is_free[dofs]]
        rhs = np.zeros((len(patch), len(columns)))
        rhs[np.searchsorted(patch, free_touched)] = -B
        block = self._block(patch) if len(patch) <= DENSE_PATCH else self.K[patch][:, patch]
        return patch, columns, self.factors.solve(block, rhs)

    def _block(self, dofs: np.ndarray) -> np.ndarray:
        """K[dofs][:, dofs] as a dense array (dofs increasing)."""
        position = self._position
        position[dofs] = np.arange(len(dofs))
        try:
            row, col, values = row_entries(self.K, dofs)
            inside = position[col] >= 0
            out = np.zeros((len(dofs), len(dofs)))
            out[row[inside], position[col[inside]]] = values[inside]
        finally:
            position[dofs] = -1
        return out


def search_radius(attempt, tolerance: float, m: int, discard=None, key: str = "error_bound"):
    """The smallest tried radius whose bound meets `tolerance` (or MAX_RADIUS): radius 2, then the
    radius predicted from the bound's decay (DECAY per cell at first, then as measured).
    `attempt(radius)` builds the level at that radius and returns (what it built, its bounds);
    `discard(built)` frees a rejected try (each is rejected before the next is built). Returns
    (the chosen build, its bounds with `radii_tried`): the last try. The serial and the
    distributed localized methods search with it, so they choose the same radii."""
    bounds, radius, built = {}, 2, None
    while True:
        if built is not None and discard is not None:
            discard(built)
        built, bounds[radius] = attempt(radius)
        bound = bounds[radius][key]
        if bound <= tolerance or radius >= MAX_RADIUS:
            break
        known = sorted((r, s[key]) for r, s in bounds.items() if np.isfinite(s[key]))
        rate = DECAY
        if len(known) >= 2 and known[-2][1] > known[-1][1] > 0:
            rate = (known[-1][1] / known[-2][1]) ** (1.0 / (known[-1][0] - known[-2][0]))
        rate = min(max(rate, 0.02), 0.8)
        last = known[-1][1] if known else 1.0
        needed = radius + int(np.ceil(np.log(tolerance / last) / np.log(rate))) if known else radius + 2
        radius = min(MAX_RADIUS, max(needed, radius + 1))
    stats = bounds[radius]
    if stats[key] > tolerance:
        log.warning("level %d: error bound %.1e above the tolerance %.0e at the largest radius %d",
                    m, stats[key], tolerance, radius)
    return built, dict(stats, radii_tried=sorted(bounds))
