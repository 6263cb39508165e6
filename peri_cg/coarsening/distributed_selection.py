"""Node selection, volumes and masses across MPI ranks (issue 12, item 2): the rules of
coarsening/selection.py, each rank deciding only for the nodes it owns.

Rank r owns the node range `petsc.node_range(N, comm)` (as for K^0's rows) and looks at its
owned nodes and their neighbours out to a reach, never at the whole body:

* `retained`: the lattice rule decides each node alone. The cell rule decides a cell of size
  2^m h from all of its nodes; a cell with an owned node lies within one cell diagonal of it, so
  with that reach every cell a rank decides is whole, and the rank keeps the winners it owns.
* `aggregate`: each owned node of level m-1 gives its volume (or mass) to its nearest node of
  level m among those within the reach; when the nearest one, ties included, lies within the
  reach, no node outside it can be nearer, so the choice is the serial one. Otherwise (a hole
  can push the nearest node further away) the reach doubles, on every rank, until it does. The
  owned contributions are summed across the ranks (one reduction of level m's length).
* `unpinned`: whether the retained nodes of a piece fix its rigid motion is the rank of their
  rigid-mode matrix R (model/pieces.py). Its rows are spread over the ranks: each rank reduces its
  rows to a small triangular factor (QR), and the stacked factors have R's singular values (TSQR);
  the centre, size and scale of R are reduced first, as the serial test forms them.

So every rank works on O(N / ranks) nodes; what it keeps is level m's node set and volumes
(1/2^(d m) of the nodes, replicated, as the hierarchy's Level holds them). The nodes equal the
serial selection's exactly and the volumes to round-off, on any rank count
(tests/test_distributed_selection.py). The pieces cut loose by cracks are checked on those
level sets as serially (selection.level_nodes, `floating`).
"""
from __future__ import annotations

import numpy as np

from peri_cg.coarsening.selection import Selection, nearest_retained, on_lattice, retained_among
from peri_cg.linalg import petsc
from peri_cg.model import pieces
from peri_cg.model.body import Body
from peri_cg.model.partition import nodes_within


def members(subset: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """The candidates that are in `subset` (both without repeats), in the candidates' order."""
    return candidates[np.isin(candidates, subset, assume_unique=True)]


class DistributedSelection(Selection):
    """`Selection` of a body across the ranks of a PETSc `comm` (module docstring)."""

    def __init__(self, body: Body, comm):
        self.body, self.comm, self.mpi = body, comm, comm.tompi4py()
        self.origin = body.points.min(axis=0)
        self.first, self.stop = petsc.node_range(body.n_nodes, comm)
        from mpi4py import MPI

        self.lattice = bool(self.mpi.allreduce(on_lattice(body.points[self.first:self.stop], self.origin, body.h),
                                               op=MPI.LAND))
        self._near: tuple[float, np.ndarray] | None = None  # the last reach asked, and its nodes

    def near(self, reach: float) -> np.ndarray:
        """The owned nodes and every node within `reach` of one (global indices, sorted)."""
        if self._near is None or self._near[0] != reach:
            nodes = np.arange(self.first, self.stop)
            if self.comm.getSize() > 1:
                nodes = np.union1d(nodes, nodes_within(self.body.points, self.body.points[self.first:self.stop], reach))
            self._near = (reach, nodes)
        return self._near[1]

    def diagonal(self, m: int) -> float:
        """The diagonal of a cell of level m (size 2^m h)."""
        return float(np.sqrt(self.body.dim)) * self.body.h * 2**m

    def owned(self, nodes: np.ndarray) -> slice:
        """The positions of the owned nodes in a sorted node list."""
        return slice(*np.searchsorted(nodes, [self.first, self.stop]))

    def retained(self, previous: np.ndarray, m: int, keep: np.ndarray) -> np.ndarray:
        local = members(previous, self.near(self.diagonal(m)))
        chosen = local[retained_among(self.body.points[local], local, m, self.body.h, self.origin, self.lattice)]
        mine = chosen[(chosen >= self.first) & (chosen < self.stop)]
        kept = previous[self.owned(previous)]
        mine = np.union1d(mine, kept[np.isin(kept, keep)])
        return np.concatenate(self.mpi.allgather(mine)).astype(np.int64)

    def aggregate(self, fine_nodes: np.ndarray, values: np.ndarray, coarse_nodes: np.ndarray, m: int) -> np.ndarray:
        from mpi4py import MPI

        mine = self.owned(fine_nodes)
        fine = self.body.points[fine_nodes[mine]] - self.origin
        reach = self.diagonal(m)
        while True:
            local = members(coarse_nodes, self.near(reach))
            target, needed = nearest_retained(fine, self.body.points[local] - self.origin, local, self.tie(m))
            if self.mpi.allreduce(len(fine) == 0 or needed <= reach, op=MPI.LAND):
                break
            reach *= 2
        out = np.bincount(np.searchsorted(coarse_nodes, local[target]), weights=np.asarray(values)[mine],
                          minlength=len(coarse_nodes))
        self.mpi.Allreduce(MPI.IN_PLACE, out, op=MPI.SUM)
        return out

    def unpinned(self, labels: np.ndarray, nodes: np.ndarray, retained: np.ndarray, dof: int) -> list:
        mine, kept = nodes[self.owned(nodes)], retained[self.owned(retained)]
        mine_labels, kept_labels = labels[mine], labels[kept]
        out = []
        for piece in np.unique(np.concatenate(self.mpi.allgather(np.unique(mine_labels)))):
            if not self.pins(self.body.points[kept[kept_labels == piece]], dof):
                out.append((int(piece), np.concatenate(self.mpi.allgather(mine[mine_labels == piece]))))
        return out

    def pins(self, points: np.ndarray, dof: int) -> bool:
        """pieces.pins_rigid_motion of the points held across the ranks (each rank its own rows)."""
        from mpi4py import MPI

        n = self.mpi.allreduce(len(points))
        if n == 0:
            return False
        centred = points - self.mpi.allreduce(points.sum(axis=0)) / n
        size = self.mpi.allreduce(float(np.abs(centred).max()) if len(points) else 0.0, op=MPI.MAX)
        R = pieces.rigid_modes_matrix(centred / size if size > 0 else centred, dof, centre=np.zeros(points.shape[1]))
        scale = max(1.0, self.mpi.allreduce(float(np.abs(R).max()) if len(R) else 0.0, op=MPI.MAX))
        factor = np.linalg.qr(R / scale, mode="r") if len(R) else np.zeros((0, R.shape[1]))
        stacked = np.concatenate(self.mpi.allgather(factor))
        return pieces.spans_rigid_modes(np.linalg.svd(stacked, compute_uv=False), self.body.dim, dof)
