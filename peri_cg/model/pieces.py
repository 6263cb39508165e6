"""Pieces of a body: connected components of the stiffness graph, and what holds each one.

A crack can cut a piece loose. If no retained node (or too few) of a coarsening step lies in a
piece, the excluded block K_ff contains that piece's rigid motion and is singular; if no
displacement condition holds a piece, the constrained problem is singular. Both are detected
here from the graph and the coordinates, before any factorization:

* `components(K, dof)`: pieces from the nonzero pattern of K (any law: bond-based, LPS, diffusion).
* `pins_rigid_motion(points, dof)`: whether prescribing the DOFs of these nodes removes every
  rigid motion of a piece (rank of the rigid-mode matrix restricted to them).
* `anchors(points, dof)`: a few well-spread nodes of a piece that pin it (farthest-point sampling).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import connected_components


def components(K, dof: int) -> tuple[int, np.ndarray]:
    """(count, label per node) of the graph whose edges are the nonzero blocks of K (any operator
    that `linalg.operator.as_operator` takes: scipy sparse, dense, a LevelOperator)."""
    from peri_cg.linalg.operator import as_operator

    return connected_components(as_operator(K).node_graph(dof), directed=False)


def from_pairs(n_nodes: int, pairs: np.ndarray) -> np.ndarray:
    """The piece of each node (a label) of the graph whose edges are the bonds `pairs` (n_bonds, 2):
    the pieces of K for any law, since every term of K couples nodes joined by bonds."""
    import scipy.sparse as sp

    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_nodes, n_nodes))
    return connected_components(graph, directed=False)[1]


def rigid_modes_matrix(points: np.ndarray, dof: int, centre: np.ndarray | None = None) -> np.ndarray:
    """Rigid motions evaluated at the points, (n dof, n_modes), not orthonormalized; rotations
    about `centre` (default: the points' mean)."""
    n, d = points.shape
    if dof == 1:
        return np.ones((n, 1))
    x = points - (points.mean(axis=0) if centre is None else centre)
    modes = []
    for a in range(d):
        t = np.zeros((n, d))
        t[:, a] = 1.0
        modes.append(t.ravel())
    for a, b in ([(0, 1)] if d == 2 else [(0, 1), (1, 2), (0, 2)] if d == 3 else []):
        r = np.zeros((n, d))
        r[:, a], r[:, b] = -x[:, b], x[:, a]
        modes.append(r.ravel())
    return np.stack(modes, axis=1)


def n_rigid_modes(dim: int, dof: int) -> int:
    return 1 if dof == 1 else {1: 1, 2: 3, 3: 6}[dim]


def pins_rigid_motion(points: np.ndarray, dof: int, dim: int | None = None,
                      constrained: np.ndarray | None = None) -> bool:
    """Do these nodes (all components, or the (n, dof) boolean `constrained`) fix every rigid motion?"""
    dim = points.shape[1] if dim is None else dim
    if len(points) == 0:
        return False
    # Centred and scaled to the piece's own size: the rigid motions are the same span, but a body far
    # from the origin relative to its size no longer makes rotations look like translations.
    points = np.asarray(points, dtype=float)
    centred = points - points.mean(axis=0)
    size = np.abs(centred).max()
    R = rigid_modes_matrix(centred / size if size > 0 else centred, dof)
    scale = max(1.0, np.abs(R).max())
    if constrained is not None:
        # Against the piece's own rigid motions: a single node has no rotation (nor do nodes on
        # one line a rotation about it in 3D), so all its DOFs prescribed hold it.
        whole = np.linalg.svd(R / scale, compute_uv=False)
        own = int(np.count_nonzero(whole > 1e-8 * whole[0]))
        R = R[np.asarray(constrained).reshape(-1)]
        if R.shape[0] == 0:
            return False
        s = np.linalg.svd(R / scale, compute_uv=False)
        return len(s) >= own and s[own - 1] > 1e-8 * whole[0]
    if R.shape[0] == 0:
        return False
    return spans_rigid_modes(np.linalg.svd(R / scale, compute_uv=False), dim, dof)


def spans_rigid_modes(singular_values: np.ndarray, dim: int, dof: int) -> bool:
    """Is the rigid-mode matrix with these singular values (descending) of full rank, to 1e-8?"""
    k, s = n_rigid_modes(dim, dof), singular_values
    return len(s) >= k and s[k - 1] > 1e-8 * s[0]


def anchors(points: np.ndarray, dof: int) -> np.ndarray:
    """Indices of a few nodes that pin the piece: farthest-point sampling from its centroid."""
    chosen = [int(np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    while not pins_rigid_motion(points[chosen], dof) and len(chosen) < len(points):
        distance = np.min(np.linalg.norm(points[:, None, :] - points[chosen][None, :, :], axis=2), axis=1)
        chosen.append(int(np.argmax(distance)))
    return np.array(sorted(chosen))


def unpinned(labels: np.ndarray, nodes: np.ndarray, retained: np.ndarray, points: np.ndarray,
             dof: int) -> list[tuple[int, np.ndarray]]:
    """Pieces (label, their nodes among `nodes`) whose rigid motion `retained` nodes do not fix."""
    out = []
    node_labels = labels[nodes]
    retained_labels = labels[retained]
    for piece in np.unique(node_labels):
        held = retained[retained_labels == piece]
        members = nodes[node_labels == piece]
        # Against the piece's own rigid motions: a retained single-node piece is held.
        holds = np.repeat(np.isin(members, held)[:, None], dof, axis=1)
        if not pins_rigid_motion(points[members], dof, points.shape[1], holds):
            out.append((int(piece), members))
    return out
