"""Linear-reproducing interpolation from a coarse node set to the fine nodes: the first guess P_0.

In 1D, each fine node interpolates linearly between its two neighbouring coarse nodes
(extrapolates beyond the ends). In 2D and 3D, each fine node x takes weights on its
n = 2^d nearest coarse nodes x_j (twice as many, and again, while those do not span the space,
e.g. when they all lie on a kept boundary line), the moving-least-squares weights of degree one:

    w_j = phi_j a_j^T (A^T Phi A)^-1 e_0,   a_j = (1, x_j - x),   phi_j = (1 + |x_j - x|^2 / r^2)^-2

with r the distance to the nearest of them. They satisfy sum_j w_j p(x_j) = p(x) for every linear
p, so P_0 carries translations and (linearized) rotations exactly: P_0 r^coarse = r^fine for every
rigid motion r. (Barycentric weights of a Delaunay triangulation do the same but fail on the
degenerate, zero-volume simplices that a regular lattice gives in 3D.) A fine node that is a
coarse node gets weight 1 on itself.

The nearest coarse nodes are chosen with ties (distances within `tie`, as on a lattice) going to
the lower coarse position, not to whatever a search tree returns first: so the weights depend on
the coarse set near each fine node only, and a rank that holds the coarse nodes near its own
region computes the serial weights (`linear_weights_near` reports how far it looked).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from peri_cg.errors import InputError


CONDITION_LIMIT = 1e8
TIE = 1e-7  # distances to coarse nodes closer than TIE h are ties (the callers' h: the body's spacing)


def linear_weights(coarse: np.ndarray, fine: np.ndarray, tie: float | None = None) -> sp.csr_matrix:
    """(n_fine, n_coarse) interpolation weights; rows sum to 1 and reproduce linear fields. `tie`:
    distances closer than this are ties (default 1e-9 of the coarse set's extent)."""
    return linear_weights_near(coarse, fine, tie)[0]


def linear_weights_near(coarse: np.ndarray, fine: np.ndarray, tie: float | None = None) -> tuple[sp.csr_matrix, float]:
    """(`linear_weights`, the largest distance from a fine node at which a coarse node was looked
    at): any coarse set holding every coarse node within that distance of each fine node gives the
    same weights."""
    coarse, fine = np.asarray(coarse, dtype=float), np.asarray(fine, dtype=float)
    origin = coarse.min(axis=0)  # exact to round-off of the body's size, not of its position
    coarse, fine = coarse - origin, fine - origin
    d = coarse.shape[1]
    if d == 1:
        return _interval_weights(coarse[:, 0], fine[:, 0])
    flat = _in_own_hull(coarse, fine)
    if flat is not None:  # a body one node thick (a diffusion line in 2D): interpolate in its own coordinates
        return linear_weights_near(*flat, tie)
    tie = 1e-9 * float(np.ptp(coarse, axis=0).max()) if tie is None else tie
    tree = cKDTree(coarse)
    rows, todo, n, looked = [], np.arange(len(fine)), 2**d, 0.0
    while len(todo):
        n = min(n, len(coarse))
        distance, index, examined = nearest(tree, fine[todo], n, tie)
        looked = max(looked, examined)
        W = _mls_weights(coarse, fine[todo], distance, index)
        ok = ~np.isnan(W).any(axis=1)
        rows.append((todo[ok], index[ok], W[ok]))
        todo = todo[~ok]
        if len(todo) and n == len(coarse):
            raise InputError(f"{len(todo)} fine nodes cannot be interpolated linearly from the level's nodes: these "
                             f"lie in a lower-dimensional set (on a line in 2D, a plane in 3D) than the fine nodes; "
                             f"keep nodes off that set (coarsening.keep) or use method = 'exact'",
                             field="coarsening.method")
        n *= 2  # the nearest coarse nodes do not span the space (e.g. all on a kept boundary line): take more
    out = sp.csr_matrix((np.concatenate([w.ravel() for _, _, w in rows]),
                         (np.concatenate([np.repeat(r, i.shape[1]) for r, i, _ in rows]),
                          np.concatenate([i.ravel() for _, i, _ in rows]))), shape=(len(fine), len(coarse)))
    out.eliminate_zeros()
    return out, looked


def _in_own_hull(coarse: np.ndarray, fine: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(coarse, fine) in the coordinates of the coarse nodes' affine hull, when that hull is of a
    lower dimension and holds the fine nodes too (to 1e-9 of its extent); else None."""
    centre = coarse.mean(axis=0)
    extent = float(np.ptp(np.concatenate([coarse, fine]), axis=0).max()) or 1.0
    _, s, Vt = np.linalg.svd(coarse - centre, full_matrices=False)
    axes = Vt[s > 1e-9 * extent * np.sqrt(len(coarse))]
    if len(axes) == coarse.shape[1] or len(axes) == 0:
        return None
    off = (fine - centre) - ((fine - centre) @ axes.T) @ axes
    if np.abs(off).max(initial=0.0) > 1e-9 * extent:
        return None
    return (coarse - centre) @ axes.T, (fine - centre) @ axes.T


def nearest(tree: cKDTree, fine: np.ndarray, n: int, tie: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(distances, positions) of the n nearest coarse nodes of each fine point, (n_fine, n), ties
    to the lower position; and the largest distance looked at. More candidates are taken, for the
    points that need them, while the n-th one's ties may reach past the last one taken."""
    total = tree.n
    k = min(2 * n, total)
    distance, index = np.empty((len(fine), n)), np.empty((len(fine), n), dtype=np.intp)
    todo, looked = np.arange(len(fine)), 0.0
    while len(todo):
        d, i = tree.query(fine[todo], k=k)
        d, i = d.reshape(len(todo), k), i.reshape(len(todo), k)
        group = np.concatenate([np.zeros((len(todo), 1)), np.cumsum(np.diff(d, axis=1) > tie, axis=1)], axis=1)
        done = np.full(len(todo), True) if k == total else group[:, n - 1] != group[:, k - 1]
        if done.any():
            order = np.lexsort((i[done], group[done]))[:, :n]
            distance[todo[done]] = np.take_along_axis(d[done], order, axis=1)
            index[todo[done]] = np.take_along_axis(i[done], order, axis=1)
            looked = max(looked, float(d[done, -1].max()))
        todo, k = todo[~done], min(2 * k, total)
    return distance, index, looked


def _mls_weights(coarse: np.ndarray, fine: np.ndarray, distance: np.ndarray, index: np.ndarray) -> np.ndarray:
    """(n_fine, n) degree-one moving-least-squares weights on the given nearest coarse nodes; a row
    of NaN where those nodes do not span the space (moment matrix condition above CONDITION_LIMIT)."""
    r2 = np.maximum(distance[:, :1], distance[:, -1:] * 1e-3) ** 2
    phi = 1.0 / (1.0 + distance**2 / r2) ** 2
    A = np.concatenate([np.ones(index.shape + (1,)), coarse[index] - fine[:, None, :]], axis=2)  # (m, n, d+1)
    A[:, :, 1:] /= np.sqrt(r2)[:, None]                   # dimensionless moments (the weights do not change)
    G = np.einsum("mn,mni,mnj->mij", phi, A, A)
    eigenvalues = np.linalg.eigvalsh(G)  # G is symmetric: its condition number without an SVD
    well = eigenvalues[:, 0] * CONDITION_LIMIT > eigenvalues[:, -1]
    e0 = np.zeros(G.shape[1])
    e0[0] = 1.0
    W = np.full(index.shape, np.nan)
    if well.any():
        y = np.linalg.solve(G[well], np.broadcast_to(e0, (int(well.sum()), len(e0)))[..., None])[..., 0]
        W[well] = phi[well] * np.einsum("mni,mi->mn", A[well], y)
    return W


def _interval_weights(coarse: np.ndarray, fine: np.ndarray) -> tuple[sp.csr_matrix, float]:
    order = np.argsort(coarse)
    x = coarse[order]
    right = np.clip(np.searchsorted(x, fine), 1, len(x) - 1)
    left = right - 1
    t = (fine - x[left]) / (x[right] - x[left])
    rows = np.repeat(np.arange(len(fine)), 2)
    W = sp.csr_matrix((np.column_stack([1.0 - t, t]).ravel(), (rows, order[np.column_stack([left, right]).ravel()])),
                      shape=(len(fine), len(coarse)))
    W.eliminate_zeros()
    looked = float(np.maximum(np.abs(fine - x[left]), np.abs(fine - x[right])).max()) if len(fine) else 0.0
    return W, looked


def expand(W: sp.spmatrix, dof: int) -> sp.csr_matrix:
    """Node weights to interleaved DOFs: W (x) I_dof."""
    return sp.csr_matrix(sp.kron(W, sp.identity(dof), format="csr"))


def first_guess(coarse_points: np.ndarray, points: np.ndarray, kept: np.ndarray, kept_columns: np.ndarray,
                dof: int, tie: float | None = None) -> sp.csr_matrix:
    """P_0: linear interpolation from the level-m nodes at `coarse_points` to `points`, with exact
    identity rows at the retained DOFs `kept` (column `kept_columns`; the interpolation gives them
    up to round-off). Columns: the level-m DOFs."""
    return with_identity_rows(linear_weights(coarse_points, points, tie), kept, kept_columns, dof)


def with_identity_rows(weights: sp.csr_matrix, kept: np.ndarray, kept_columns: np.ndarray, dof: int) -> sp.csr_matrix:
    """`first_guess` from node weights (n_points, n_coarse): expanded to DOFs, identity rows at `kept`."""
    interpolated = expand(weights, dof)
    is_free = np.ones(interpolated.shape[0])
    is_free[kept] = 0.0
    identity = sp.csr_matrix((np.ones(len(kept)), (kept, kept_columns)), shape=interpolated.shape)
    return sp.csr_matrix(sp.diags(is_free) @ interpolated + identity)
