"""Node selection: which nodes each level keeps, and their aggregated volumes (any method).

For a body on a regular lattice, level m keeps the nodes whose lattice index is a multiple of 2^m
along every axis (1/2^d of the nodes of level m-1); for other bodies, one node per cell of a grid
of cell size 2^m h (the node nearest the cell centre, ties to the lower index). Nodes listed in
`keep` survive every level. Level-m volumes (and lumped masses): each excluded node gives its
volume to its nearest retained node (ties to the lower index), so total volume is conserved.
Pieces cut loose by cracks are handled by the `floating` rule (see `level_nodes`).
"""
from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from peri_cg.errors import InputError
from peri_cg.model import pieces
from peri_cg.model.body import Body

log = logging.getLogger(__name__)


def on_lattice(points: np.ndarray, origin: np.ndarray, h: float) -> bool:
    """Do these points sit on the lattice of spacing h through `origin` (to 1e-6 h)?"""
    index = (points - origin) / h
    return bool(len(points) == 0 or np.abs(index - np.rint(index)).max() <= 1e-6)


def lattice_index(body: Body) -> np.ndarray | None:
    """Integer lattice coordinates of the nodes, or None if the body is not on a regular lattice."""
    origin = body.points.min(axis=0)
    if not on_lattice(body.points, origin, body.h):
        return None
    return np.rint((body.points - origin) / body.h).astype(np.int64)


def retained_among(points: np.ndarray, indices: np.ndarray, m: int, h: float, origin: np.ndarray,
                   lattice: bool) -> np.ndarray:
    """Which of these nodes of level m-1 (`indices`, at `points`) level m keeps, by the lattice or
    the cell rule (module docstring), keep-lists aside: a boolean mask. The cell rule decides a cell
    from the nodes given, so every node of a cell must be among them for its winner to be right."""
    if lattice:
        return np.all(np.rint((points - origin) / h).astype(np.int64) % 2**m == 0, axis=1)
    cell_size = h * 2**m
    cell = np.floor((points - origin) / cell_size).astype(np.int64)
    distance = np.linalg.norm(points - (origin + (cell + 0.5) * cell_size), axis=1)
    order = np.lexsort((indices, distance, *cell.T[::-1]))
    sorted_cells = cell[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = np.any(sorted_cells[1:] != sorted_cells[:-1], axis=1)
    chosen = np.zeros(len(indices), dtype=bool)
    chosen[order[first]] = True
    return chosen


def select_retained(body: Body, previous: np.ndarray, m: int, keep: np.ndarray,
                    lattice: np.ndarray | None) -> np.ndarray:
    """Level-0 indices of the nodes of level m, chosen among those of level m-1 (`previous`)."""
    chosen = retained_among(body.points[previous], previous, m, body.h, body.points.min(axis=0), lattice is not None)
    chosen |= np.isin(previous, keep)
    return previous[chosen]


def nearest_retained(points_fine: np.ndarray, points_coarse: np.ndarray, coarse_nodes: np.ndarray,
                     tie: float | None = None) -> tuple[np.ndarray, float]:
    """(position in `coarse_nodes` of each fine point's nearest coarse node, the largest distance
    at which a tie was looked for): distances within `tie` are ties, which go to the lower node
    index. Default `tie`: 1e-7 of the median distance to the 8th nearest coarse node. Give the
    points relative to a common origin near the body (distances exact to round-off of its size,
    not of its position: ties must stay ties)."""
    if len(coarse_nodes) == 0:
        return np.zeros(len(points_fine), dtype=np.int64), np.inf
    tree = cKDTree(points_coarse)
    k = min(8, len(coarse_nodes))
    dist, idx = tree.query(points_fine, k=k)
    dist, idx = dist.reshape(len(points_fine), k), idx.reshape(len(points_fine), k)
    if tie is None:  # positions far from the origin carry round-off of order eps |x|, which must not decide a tie
        tie = 1e-7 * float(np.median(dist[:, -1])) if len(dist) else 0.0
    tied = dist <= dist[:, :1] + tie
    candidates = np.where(tied, coarse_nodes[idx], np.iinfo(np.int64).max)
    owner = np.argmin(candidates, axis=1)
    return idx[np.arange(len(points_fine)), owner], float(dist[:, 0].max() + tie) if len(dist) else 0.0


def aggregate_volumes(points_fine: np.ndarray, volumes_fine: np.ndarray, fine_nodes: np.ndarray,
                      coarse_nodes: np.ndarray, origin: np.ndarray | None = None,
                      tie: float | None = None) -> np.ndarray:
    """Each fine node's volume goes to its nearest coarse node; ties go to the lower node index
    (`nearest_retained`; `origin` default: the fine points' lowest corner)."""
    origin = points_fine.min(axis=0) if origin is None else origin
    points_fine = points_fine - origin
    target, _ = nearest_retained(points_fine, points_fine[np.searchsorted(fine_nodes, coarse_nodes)], coarse_nodes, tie)
    return np.bincount(target, weights=volumes_fine, minlength=len(coarse_nodes))


class Selection:
    """The rules of this module for a body, on one process: `retained` (the nodes of level m
    among those of level m-1), `unpinned` (the pieces they leave loose) and `aggregate` (volumes
    or masses of level m-1 to level m's nearest node). coarsening/distributed_selection.py has the
    same three across MPI ranks."""

    def __init__(self, body: Body):
        self.body, self.origin = body, body.points.min(axis=0)
        self.lattice = on_lattice(body.points, self.origin, body.h)

    def tie(self, m: int) -> float:
        """Distances to level m's nodes closer than this are ties (1e-7 of its cell size)."""
        return 1e-7 * self.body.h * 2**m

    def retained(self, previous: np.ndarray, m: int, keep: np.ndarray) -> np.ndarray:
        points = self.body.points[previous]
        chosen = retained_among(points, previous, m, self.body.h, self.origin, self.lattice)
        return previous[chosen | np.isin(previous, keep)]

    def unpinned(self, labels: np.ndarray, nodes: np.ndarray, retained: np.ndarray, dof: int) -> list:
        """pieces.unpinned: the pieces (label, their nodes) whose rigid motion `retained` does not fix."""
        return pieces.unpinned(labels, nodes, retained, self.body.points, dof)

    def aggregate(self, fine_nodes: np.ndarray, values: np.ndarray, coarse_nodes: np.ndarray, m: int) -> np.ndarray:
        return aggregate_volumes(self.body.points[fine_nodes], values, fine_nodes, coarse_nodes, self.origin,
                                 self.tie(m))


def spanned(points: np.ndarray, h: float) -> tuple[int, np.ndarray]:
    """(how many dimensions the points span, the unit normals of their affine hull as rows): a
    direction counts if their RMS spread along it exceeds SPREAD h."""
    centred = points - points.mean(axis=0)
    variance, directions = np.linalg.eigh(centred.T @ centred / max(len(points), 1))
    flat = np.sqrt(np.maximum(variance, 0.0)) <= SPREAD * h
    return int(np.count_nonzero(~flat)), directions[:, flat].T


SPREAD = 1e-6


def spanning(body: Body, below: np.ndarray, nodes: np.ndarray, m: int) -> np.ndarray:
    """Level m's nodes (sorted level-0 indices), with nodes of level m-1 added while they span
    fewer dimensions than level m-1's: a body two rows high keeps one row on the lattice (every
    2^m-th index), and linear interpolation from one row to the other is undefined. The level m-1
    nodes farthest from the hull of level m's nodes are added by the same rule (lattice or cell,
    `retained_among`) counted from their own lowest corner: the far row's every 2^m-th node. Every
    rank decides it alike from the whole body's points (the distributed selection too)."""
    target, _ = spanned(body.points[below], body.h)
    for _ in range(body.dim):
        dims, normals = spanned(body.points[nodes], body.h)
        if dims >= target or len(nodes) == 0:
            break
        centre = body.points[nodes].mean(axis=0)
        offset = (body.points[below] - centre) @ normals.T
        distance = np.linalg.norm(offset, axis=1)
        far = (distance >= distance.max() - SPREAD * body.h) & ~np.isin(below, nodes)
        if not far.any():
            break
        # One far line or plane at a time (the one of the lowest node): a 2 x 2 bar's two rows
        # beside the diagonal plane are at equal distance, and neither is on the other's lattice.
        key = np.rint(offset / (1e-3 * body.h)).astype(np.int64)
        first = np.flatnonzero(far)[0]
        far = below[far & np.all(key == key[first], axis=1)]
        points = body.points[far]
        lattice = on_lattice(points, points.min(axis=0), body.h)
        chosen = far[retained_among(points, far, m, body.h, points.min(axis=0), lattice)]
        log.info("level %d: its nodes span %d of %d dimensions; keeping %d of the farthest nodes too", m, dims,
                 target, len(chosen))
        nodes = np.union1d(nodes, chosen)
    return nodes


FLOATING = ("keep", "refuse")
DEFAULT_FLOATING = "keep"


def level_nodes(body: Body, levels: int, keep: Sequence[int] | np.ndarray = (), labels: np.ndarray | None = None,
                dof: int | None = None, floating: str = DEFAULT_FLOATING,
                selection: Selection | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(nodes, volumes) of levels 0..`levels`: the node selection alone, no operator, by the rules
    of `selection` (default: `Selection(body)`, on this process; a DistributedSelection decides
    each rank's owned nodes, coarsening/distributed_selection.py: the same nodes, the volumes to
    round-off).

    `labels` (the piece of each node, see pieces.components) enables the floating-piece rule:
    a piece whose rigid motion the retained nodes of a level do not fix would make K_ff
    singular. With floating = "keep" a few well-spread nodes of that piece (pieces.anchors) are
    kept on that level and all coarser ones, so the coarse DOFs carry its rigid motion; with
    "refuse" it is an InputError naming the piece and its nodes.
    """
    if floating not in FLOATING:
        raise InputError(f"coarsening floating rule {floating!r} is unknown; use one of {list(FLOATING)}",
                         field="coarsening.floating")
    if labels is not None and dof is None:
        raise InputError("level_nodes: give dof (DOFs per node) with labels: it decides what pins a piece")
    keep = np.unique(np.asarray(keep, dtype=np.int64))
    selection = selection or Selection(body)
    out = [(np.arange(body.n_nodes), body.volumes.copy())]
    for m in range(1, levels + 1):
        below_nodes, below_volumes = out[-1]
        nodes = spanning(body, below_nodes, selection.retained(below_nodes, m, keep), m)
        if labels is not None:
            for piece, members in selection.unpinned(labels, below_nodes, nodes, dof):
                if floating == "refuse":
                    whole = np.flatnonzero(labels == piece)
                    raise InputError(f"piece {piece} of the body ({len(whole)} nodes: {whole[:12].tolist()}"
                                     f"{' ...' if len(whole) > 12 else ''}) is not held by the retained nodes of "
                                     f"level {m}, so K_ff would be singular; set coarsening floating = 'keep', "
                                     f"keep a region in it, or remove the piece", field="coarsening.floating")
                extra = members[pieces.anchors(body.points[members], dof)]
                log.info("level %d: piece %d (%d nodes) floats; keeping its nodes %s", m, piece, len(members),
                         extra.tolist())
                keep = np.union1d(keep, extra)
                nodes = np.union1d(nodes, extra)
        if len(nodes) == len(below_nodes) or len(nodes) < 2:
            raise InputError(f"the body gives at most {m - 1} coarsening levels (level {m} would have "
                             f"{len(nodes)} of {len(below_nodes)} nodes); ask for fewer levels",
                             field="coarsening.levels")
        out.append((nodes, selection.aggregate(below_nodes, below_volumes, nodes, m)))
    return out
