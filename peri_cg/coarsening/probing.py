"""Probing: the localized level from one factorization of K_ff and a few coloured solves.

The exact level's interpolation is P* = [I; X*] with X* = -K_ff^-1 K_fc. Written on the first
guess P_0 (linear interpolation, coarsening/interpolation.py), X* = X_0 + Z* with

    Z* = -K_ff^-1 (K^0 P_0)_f,

whose column of coarse DOF (j, a) decays away from node j. The localized method (localized.py)
approximates each column by patch solves; this method computes them all at once, by probing:

* Colour the level-m nodes so that two nodes of one colour lie more than 2 rho apart (rho =
  `radius` level-m cells): a grid colouring, (2 radius + 2)^d colours, and a new colour for any
  two nodes it leaves closer (`colours`).
* For each colour c and component a, one solve K_ff y = -(K^0 P_0)_f e_{c,a}, e_{c,a} the sum of
  the unit vectors of the coarse DOFs (j, a) of colour c: d (2 radius + 2)^d solves against one
  MUMPS factorization of K_ff (multi-right-hand-side, BLAS 3).
* Z(i, (j, a)) = y_{c(j), a}(i) for the fine nodes i within rho of node j (Euclidean) in the same
  piece of the body, 0 elsewhere: the probe's value, up to the other nodes of colour c, which all
  lie farther than rho from i (the same decay as the truncation).
* The rigid-mode constraint row by row: each row of Z loses its component along the rigid motions
  of its own coarse DOFs (the least change, per row, that gives Z r = 0 for every rigid motion r).
  Then P = P_0 + Z carries every rigid motion exactly (P r = r, so K^m r = 0 to round-off), as the
  localized method's patch correctors do.

K^m = P^T K^0 P and everything after it are the localized method's: its certificate, the
`tolerance` of the scene's loads with its interval, the radius search (Localized.build). The cost
is one factorization of K_ff per level and d (2 radius + 2)^d solves with it, plus the Galerkin
product, in place of one factorization per patch. Replicated layout only: the distributed
factorization with many right-hand sides is not written (docs/performance.md says so).
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from peri_cg.coarsening import sizing
from peri_cg.coarsening.layout import free_mask
from peri_cg.coarsening.localized import Localized
from peri_cg.errors import InputError
from peri_cg.linalg.operator import SparseOperator
from peri_cg.model.pieces import n_rigid_modes

BATCH_COLUMNS = 96  # right-hand sides per multi-RHS solve (memory: n_f x 96 doubles)
CHUNK_ENTRIES = 2_000_000  # entries of Z per step of the row-by-row constraint


class Probing(Localized):
    """The localized level with the correctors probed from one factorization of K_ff (module
    docstring). Keys: `radius` (the reach of a coarse DOF's column, in level-m cells) or
    `tolerance` / `operator_tolerance`, as the localized method's."""

    name = "probing"
    SCHEMA = {"radius": (int, False, None), "tolerance": ((int, float), False, None),
              "operator_tolerance": ((int, float), False, None), "exact_when_dense": (bool, False, None)}
    EXAMPLES = [{"radius": 4}, {"tolerance": 1e-8}]
    # The search's first try, and the decay of the loads' error per cell of radius before two
    # tries measure it: 0.24-0.25 on the seed's bar's three levels (docs/performance.md).
    FIRST_RADIUS, DECAY = 4, 0.25

    def __init__(self, radius: int | None = None, tolerance: float | None = None,
                 operator_tolerance: float | None = None, certify: bool = True, exact_when_dense: bool | None = None):
        super().__init__(radius=radius, tolerance=tolerance, operator_tolerance=operator_tolerance, certify=certify,
                         exact_when_dense=exact_when_dense)
        self._factor = (None, None)  # (level, MUMPS factorization of its K_ff): shared by the tries of one build

    def build(self, hierarchy, m: int):
        try:
            return super().build(hierarchy, m)
        finally:
            self._release_factor()

    def prolongation(self, hierarchy, m: int, radius: int):
        """(P = P_0 + Z as an operator, its stats): Z probed at `radius` (module docstring)."""
        if hierarchy.layout.name != "replicated":
            raise InputError("the probing method runs on one process's whole body (the replicated layout); use "
                             "method = \"localized\" for a distributed hierarchy", field="coarsening.method")
        t0 = time.perf_counter()
        level0, coarse, body = hierarchy.levels[0], hierarchy.levels[m], hierarchy.body
        P0 = hierarchy.layout.first_guess(hierarchy, m).array
        free = np.flatnonzero(free_mask(hierarchy, m))
        factor, factor_seconds = self._factor_of(hierarchy, m, free)
        Z, stats = probed_correction(level0.operator.array, P0, free, body.points, coarse.nodes, level0.pieces,
                                     level0.dof, body.h * 2**m, radius, factor)
        P = SparseOperator(sp.csr_matrix(P0 + Z))
        stats.update(radius=radius, nonzeros_P=P.nonzeros, factor_seconds=factor_seconds,
                     patch_seconds=time.perf_counter() - t0)
        return P, stats

    def coupling_reach(self, radius: int) -> int:
        """A column reaches `radius` cells from its node: a row of K^m couples two of them."""
        return 2 * radius

    def _factor_of(self, hierarchy, m: int, free: np.ndarray):
        """The factorization of level m's K_ff (one per level, kept for the tries of its build)."""
        if self._factor[0] != m:
            self._release_factor()
            t0 = time.perf_counter()
            K_ff = SparseOperator(hierarchy.levels[0].operator.array[free][:, free])
            self._factor = (m, K_ff.factor(prefix="probe_"))
            self._factor_seconds = time.perf_counter() - t0
        return self._factor[1], self._factor_seconds

    def _release_factor(self):
        if self._factor[1] is not None:
            self._factor[1].destroy()
        self._factor = (None, None)

    def estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """One factorization of K_ff (about level 0's: 2500 n0^1.5 flops in 2D, 150 n0^2 in 3D, fill 8 or
        40), one solve per probe colour, d (2 radius + 2)^d of them but no more than the level's DOFs (1.5x
        for a tolerance's search), and P's rows (the coarse DOFs within `radius` cells of a node, at most
        the level's); a level `dense_anyway` builds exact: the exact method's estimate."""
        from peri_cg.coarsening.exact import Exact

        radius = self.dense_estimate(n0, n_m, dim)
        if radius < 0:
            return Exact().estimate(n0, nonzeros0, n_m, dim)
        solves = min(float(n_m), dim * (2.0 * radius + 2) ** dim) * (1.0 if self.radius is not None else 1.5)
        row = min(n_m, np.pi ** (dim / 2) * float(radius) ** dim * dim + dim)
        fill = 8.0 if dim <= 2 else 40.0
        factor = 2500.0 * n0**1.5 if dim <= 2 else 150.0 * n0**2
        tries = sizing.try_flops(n0) * (1 if self.radius is not None else sizing.SEARCH_TRIES)  # each with its certificate
        return {"bytes": 12 * (2 * n0 * row + self.nonzeros_estimate(n0, nonzeros0, n_m, dim)) + 12 * nonzeros0 * fill,
                "flops": factor + solves * 4.0 * nonzeros0 * fill + tries}

def colours(points: np.ndarray, cell: float, spacing: int, separation: float) -> np.ndarray:
    """A colour per point such that two points of one colour lie more than `separation` apart:
    the grid colouring (cell index modulo `spacing` along each axis), and a new colour for the
    later point of any pair it leaves within `separation` (off-grid kept nodes)."""
    origin = points.min(axis=0)
    index = np.floor((points - origin) / cell + 0.5).astype(np.int64) % spacing
    colour = np.ravel_multi_index(index.T, (spacing,) * points.shape[1]) if len(points) else np.zeros(0, np.int64)
    colour = np.unique(colour, return_inverse=True)[1].ravel()
    pending = list(range(colour.max() + 1 if len(colour) else 0))
    while pending:
        members = np.flatnonzero(colour == pending.pop())
        if len(members) < 2:
            continue
        pairs = cKDTree(points[members]).query_pairs(separation * (1 + 1e-9), output_type="ndarray")
        if len(pairs):
            moved = members[np.unique(pairs.max(axis=1))]  # the lowest member of every pair stays
            colour[moved] = colour.max() + 1
            pending.append(int(colour.max()))
    return colour


def probed_correction(K0: sp.csr_matrix, P0: sp.csr_matrix, free: np.ndarray, points: np.ndarray,
                      nodes: np.ndarray, pieces: np.ndarray | None, dof: int, cell: float, radius: int, factor):
    """(Z, stats): the probed correction of the first guess P0 (module docstring), rows = level-0
    DOFs (zero at the retained ones), columns = level-m DOFs, rigid motions annihilated row by row.
    `factor` solves with K_ff (free DOFs `free`); `nodes` are level m's, `pieces` the piece of each
    level-0 node (None: one piece)."""
    n0, n_coarse = P0.shape
    rho = radius * cell
    colour = colours(points[nodes], cell, 2 * radius + 2, 2 * rho)
    n_colours = int(colour.max()) + 1 if len(colour) else 0
    free_position = np.full(n0, -1, dtype=np.int64)
    free_position[free] = np.arange(len(free))
    # The right-hand sides: -(K^0 P_0)_f summed over the coarse DOFs of each colour and component.
    coarse_dofs = np.arange(n_coarse)
    E = sp.csr_matrix((np.ones(n_coarse), (coarse_dofs, dof * colour[coarse_dofs // dof] + coarse_dofs % dof)),
                      shape=(n_coarse, dof * n_colours))
    B = sp.csr_matrix(-(K0 @ P0)[free] @ E).tocsc()
    # The fine nodes each coarse column reaches: excluded nodes within rho, in the node's piece.
    is_coarse = np.zeros(len(points), dtype=bool)
    is_coarse[nodes] = True
    fine = np.flatnonzero(~is_coarse)
    near = cKDTree(points[fine]).query_ball_point(points[nodes], rho * (1 + 1e-9))
    counts = np.fromiter((len(x) for x in near), dtype=np.int64, count=len(nodes))
    pair_coarse = np.repeat(np.arange(len(nodes)), counts)
    pair_fine = fine[np.concatenate([np.asarray(x, dtype=np.int64) for x in near])] if counts.sum() else \
        np.zeros(0, np.int64)
    if pieces is not None:
        same = pieces[pair_fine] == pieces[nodes[pair_coarse]]
        pair_coarse, pair_fine = pair_coarse[same], pair_fine[same]
    order = np.argsort(colour[pair_coarse], kind="stable")
    pair_coarse, pair_fine = pair_coarse[order], pair_fine[order]
    pair_colour = colour[pair_coarse]
    t0 = time.perf_counter()
    rows, cols, vals = [], [], []
    for first in range(0, dof * n_colours, BATCH_COLUMNS):
        last = min(first + BATCH_COLUMNS, dof * n_colours)
        Y = factor.solve(B[:, first:last].toarray())
        lo, hi = np.searchsorted(pair_colour, [first // dof, (last - 1) // dof + 1])
        for a in range(dof):  # the coarse component
            column = dof * pair_colour[lo:hi] + a
            inside = (column >= first) & (column < last)
            for b in range(dof):  # the fine component
                fine_dof = dof * pair_fine[lo:hi][inside] + b
                rows.append(fine_dof)
                cols.append(dof * pair_coarse[lo:hi][inside] + a)
                vals.append(Y[free_position[fine_dof], column[inside] - first])
    solve_seconds = time.perf_counter() - t0
    Z = sp.csr_matrix((np.concatenate(vals) if vals else np.zeros(0),
                       (np.concatenate(rows) if rows else np.zeros(0, np.int64),
                        np.concatenate(cols) if cols else np.zeros(0, np.int64))), shape=(n0, n_coarse))
    t0 = time.perf_counter()
    Z = without_rigid_motions(Z, points, points[nodes], dof)
    return Z, {"probe_solves": dof * n_colours, "colours": n_colours, "solve_seconds": solve_seconds,
               "constraint_seconds": time.perf_counter() - t0}


def global_modes(points: np.ndarray, dof: int) -> np.ndarray:
    """The rigid motions about the origin at the DOFs of `points` (rigid_modes_matrix's order)."""
    from peri_cg.model.pieces import rigid_modes_matrix

    return rigid_modes_matrix(points, dof, centre=np.zeros(points.shape[1]))


def shift_to(points: np.ndarray, dof: int) -> np.ndarray:
    """(n, modes, modes) L such that the rigid motions about points[i] are the ones about the
    origin times L[i]: a rotation about x_i is the rotation about 0 minus the translation
    it carries at x_i (translations unchanged)."""
    n, d = points.shape
    n_modes = n_rigid_modes(d, dof)
    L = np.broadcast_to(np.eye(n_modes), (n, n_modes, n_modes)).copy()
    if dof > 1:
        for k, (a, b) in enumerate([(0, 1)] if d == 2 else [(0, 1), (1, 2), (0, 2)] if d == 3 else []):
            L[:, a, d + k] = points[:, b]  # the rotation's a-component is -(x_b - x_ib)
            L[:, b, d + k] = -points[:, a]
    return L


def without_rigid_motions(Z: sp.csr_matrix, points: np.ndarray, coarse_points: np.ndarray, dof: int) -> sp.csr_matrix:
    """Z with each row's least change that makes Z r = 0 for every rigid motion r of the coarse
    DOFs it touches: z_i <- z_i - (z_i R_i) (R_i^T R_i)^+ R_i^T, R_i the rigid motions about the
    row's node at its entries (translations and rotations in linear elasticity; the constant for
    one DOF). With R_i = R L_i (R: the motions about the body's centre, `shift_to`), the sums
    R_i^T R_i and z_i R_i are sparse products with Z's pattern, and only the update touches
    each entry."""
    Z = sp.csr_matrix(Z)
    Z.sum_duplicates()
    centre = points.mean(axis=0)  # rotations about the body's centre: smaller moments to cancel
    R = global_modes(coarse_points - centre, dof)  # (coarse DOFs, modes)
    n_modes = R.shape[1]
    pattern = sp.csr_matrix((np.ones(Z.nnz), Z.indices, Z.indptr), shape=Z.shape)
    outer = (R[:, :, None] * R[:, None, :]).reshape(len(R), -1)
    G0 = (pattern @ outer).reshape(-1, n_modes, n_modes)
    D0 = Z @ R
    L = shift_to(np.repeat(points - centre, dof, axis=0), dof)
    G = np.einsum("kai,kab,kbj->kij", L, G0, L)
    D = np.einsum("ka,kai->ki", D0, L)
    weights = np.einsum("kij,kj->ki", np.linalg.pinv(G, rcond=1e-12, hermitian=True), D)
    back = np.einsum("kia,ka->ki", L, weights)  # R_i w_i = R (L_i w_i)
    rows = np.repeat(np.arange(Z.shape[0]), np.diff(Z.indptr))
    data = Z.data.copy()
    for lo in range(0, Z.nnz, CHUNK_ENTRIES):
        hi = min(lo + CHUNK_ENTRIES, Z.nnz)
        data[lo:hi] -= np.einsum("km,km->k", R[Z.indices[lo:hi]], back[rows[lo:hi]])
    return sp.csr_matrix((data, Z.indices, Z.indptr), shape=Z.shape)
