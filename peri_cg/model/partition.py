"""A body split across MPI ranks: owned nodes, ghost layers, and the rows of K^0 each rank assembles.

Rank r owns the contiguous node range `petsc.node_range(N, comm)` (PETSc's split). Renumbering the
body along a space-filling curve first (`morton_order`, `Body.subset`) makes every range a compact
piece of space, so that the ghost layers (and the communication of a mat-vec) scale with the
partition's surface. Every rank holds the body's coordinates, volumes and material ids (O(N)
numbers, replicated), never all of its bonds or of K^0:

* `local_model(body, horizon, comm, reach=...)`: this rank's owned nodes and every node within
  `reach` of them (its ghosts), with the bonds found among them and cut by the cracks. The bonds
  of the owned nodes are all there when reach >= the bond radius; a family is complete (its
  weighted volume exact) when the node is within reach - bond radius.
* `stencil_reach`: the reach at which the rows of the owned nodes are exact: one bond radius
  (bond-based, diffusion), two for LPS (a family's dilatation couples its neighbours' neighbours,
  and the bond coefficients need the weighted volumes of both ends).
* `distributed_stiffness`: K^0 as a PETSc Mat from those rows, entry for entry the serial one
  (tests/test_partition.py, 1 to 3 ranks).
* `components`: the pieces of the body (cracks cut it) from the local bond graphs and the
  pieces' meetings at ghost nodes, without a global bond list.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from peri_cg.linalg import petsc
from peri_cg.model.assembly import stiffness
from peri_cg.model.body import Body
from peri_cg.model.bonds import Bonds, cut, find_bonds
from peri_cg.model.materials import LPS, dofs_per_node, resolve

SLACK = 1e-9  # relative: a node at exactly the reach on a lattice is not lost to round-off


@dataclasses.dataclass(frozen=True, eq=False)
class LocalModel:
    """This rank's part of a body: the owned nodes (global first..stop-1, local 0..n_owned-1) and
    then the ghosts within the reach it was built with (sorted by global index); `nodes` is the
    global index of each local node and `bonds` the bonds among them (local numbering), cracks cut."""

    body: Body
    nodes: np.ndarray
    n_owned: int
    bonds: Bonds

    def global_dofs(self, local_dofs: np.ndarray, dof: int) -> np.ndarray:
        local_dofs = np.asarray(local_dofs, dtype=np.int64)
        return dof * self.nodes[local_dofs // dof] + local_dofs % dof


def bond_radius(body: Body, horizon: float, volume_correction: bool) -> float:
    """How far a bond reaches: the horizon, plus half a spacing with the partial-volume correction."""
    return horizon + 0.5 * body.h if volume_correction else horizon


def stencil_reach(materials, body: Body, horizon: float, volume_correction: bool = False) -> float:
    """The ghost reach at which the owned rows of K^0 are exact (see the module docstring)."""
    law = next(iter(resolve(materials, body.material).values()))
    return (2.0 if isinstance(law, LPS) else 1.0) * bond_radius(body, horizon, volume_correction)


def morton_order(points: np.ndarray, bits: int = 20) -> np.ndarray:
    """A permutation of the points along a Morton (Z-order) curve: contiguous ranges of it are
    compact pieces of space. ``body.subset(morton_order(body.points))`` renumbers a body."""
    points = np.asarray(points, dtype=float)
    lo, span = points.min(axis=0), np.ptp(points, axis=0)
    scaled = (points - lo) / np.where(span > 0, span, 1.0)
    cells = np.minimum((scaled * (2**bits)).astype(np.uint64), np.uint64(2**bits - 1))
    key = np.zeros(len(points), dtype=np.uint64)
    d = points.shape[1]
    for bit in range(bits):
        for a in range(d):
            key |= ((cells[:, a] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(d * bit + a)
    return np.argsort(key, kind="stable")


def nodes_within(points: np.ndarray, centres: np.ndarray, reach: float) -> np.ndarray:
    """Sorted indices of the points within `reach` (Euclidean) of any of the centres."""
    if len(centres) == 0:
        return np.zeros(0, dtype=np.int64)
    reach = reach * (1 + SLACK)
    lo, hi = centres.min(axis=0) - reach, centres.max(axis=0) + reach
    candidates = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    distance, _ = cKDTree(centres).query(points[candidates], k=1, distance_upper_bound=reach)
    return candidates[np.isfinite(distance)]


def local_model(body: Body, horizon: float, comm, reach: float, cracks: Sequence = (),
                volume_correction: bool = False) -> LocalModel:
    """The owned nodes of this rank, their ghosts within `reach`, and the bonds among them."""
    first, stop = petsc.node_range(body.n_nodes, comm)
    near = nodes_within(body.points, body.points[first:stop], reach)
    ghosts = near[(near < first) | (near >= stop)]
    nodes = np.concatenate([np.arange(first, stop), ghosts]).astype(np.int64)
    # The global spacing: a local estimate from the volumes could differ (partial-volume weights use it).
    sub = dataclasses.replace(body.subset(nodes), spacing=body.h)
    bonds = find_bonds(sub, horizon, volume_correction)
    return LocalModel(sub, nodes, stop - first, cut(sub, bonds, cracks))


def distributed_stiffness(local: LocalModel, n_nodes: int, materials, comm, mixing: str = "harmonic",
                          mat_type: str = "aij", prefix: str | None = None):
    """K^0 as a PETSc Mat: each rank assembles the rows of its owned nodes on its local body;
    block size = DOFs per node; the rigid motions (the constant for diffusion) are its
    near-nullspace."""
    dof = dofs_per_node(next(iter(resolve(materials, local.body.material).values())), local.body.dim)
    body, bonds, nodes, first = in_global_order(local)
    rows = stiffness(body, bonds, materials, mixing, rows=(first, first + local.n_owned))
    rows = sp.csr_matrix((rows.data, dof * nodes[rows.indices // dof] + rows.indices % dof, rows.indptr),
                         shape=(rows.shape[0], n_nodes * dof))
    A = petsc.matrix_from_rows(rows, n_nodes * dof, dof, comm, mat_type)
    if prefix:
        A.setOptionsPrefix(prefix)
    with petsc.destroying(rigid_nullspace(local.body.points[: local.n_owned], dof, A)) as modes:
        A.setNearNullSpace(modes)
    return A


def in_global_order(local: LocalModel) -> tuple[Body, Bonds, np.ndarray, int]:
    """(body, bonds, global index of each node, local index of the first owned node) of `local`
    renumbered in ascending global order, its bonds sorted as `find_bonds` sorts the whole body's.

    The assembly sums each entry of K^0 over the families and bonds in their order; in this order
    it adds the same terms in the same order as the serial assembly of the whole body, so that an
    entry that cancels exactly there (LPS: an xy coupling of a symmetric family) cancels here
    too, and is dropped as there: the same entries, bit for bit, and the same nonzero count
    (without it, round-off of the other order kept ~1e-20 |K| entries the serial K drops)."""
    order = np.argsort(local.nodes, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    pairs = np.sort(rank[local.bonds.pairs], axis=1)
    bond_order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    bonds = dataclasses.replace(local.bonds, pairs=pairs[bond_order], weights=local.bonds.weights[bond_order])
    nodes = local.nodes[order]
    first = int(np.searchsorted(nodes, local.nodes[0])) if local.n_owned else 0
    return local.body.subset(order), bonds, nodes, first


def rigid_nullspace(owned_points: np.ndarray, dof: int, A):
    """The rigid motions of the rows of A (this rank's points), orthonormalized by PETSc; the
    constant for a scalar field. The caller destroys it."""
    from petsc4py import PETSc

    if dof == 1:  # diffusion, and the one translation of a 1D bar
        return PETSc.NullSpace().create(constant=True, comm=A.getComm())
    with petsc.destroying(A.createVecRight()) as coords:
        coords.setBlockSize(dof)
        coords.setArray(np.ascontiguousarray(owned_points, dtype=float).ravel())
        return PETSc.NullSpace().createRigidBody(coords)


def components(local: LocalModel, n_nodes: int, comm) -> tuple[int, np.ndarray]:
    """(count, label of each node) of the bond graph, on every rank, without a global bond list.

    Each rank finds the pieces of its own bonds (those with an owned end) among its local nodes,
    and keeps those with an owned node. A piece of one rank meets one of another at a ghost node:
    each such ghost is sent to its owner, which answers with its own piece holding that node. The
    graph of these meetings (one edge per bonded ghost, between the ranks' pieces, of which there are
    a few per rank) is solved on every rank; the labels are numbered by their lowest node, as those
    of `bonds.components` on the whole body. Only the labels (one int per node) are gathered."""
    from mpi4py import MPI

    mpi, size, rank = comm.tompi4py(), comm.getSize(), comm.getRank()
    pairs, owned_count, n_local = local.bonds.pairs, local.n_owned, len(local.nodes)
    mine = pairs[(pairs < owned_count).any(axis=1)]
    graph = sp.coo_matrix((np.ones(len(mine), dtype=np.int8), (mine[:, 0], mine[:, 1])), shape=(n_local, n_local))
    _, label = connected_components(graph, directed=False)
    held, piece = np.unique(label[:owned_count], return_inverse=True)  # this rank's pieces: those with owned nodes
    compact = np.full(label.max() + 1 if n_local else 0, -1, dtype=np.int64)
    compact[held] = np.arange(len(held))
    offset = int(mpi.exscan(len(held)) or 0) if size > 1 else 0
    total = int(mpi.allreduce(len(held)))
    lowest = np.full(len(held), n_nodes, dtype=np.int64)  # the lowest owned node of each piece
    np.minimum.at(lowest, piece, local.nodes[:owned_count])
    # The meetings: (ghost node, the piece here holding it) to the ghost's owner, who adds its own piece.
    ghosts = np.arange(owned_count, n_local)
    ghosts = ghosts[compact[label[ghosts]] >= 0]
    owner = np.searchsorted(petsc.node_starts(n_nodes, size), local.nodes[ghosts], side="right") - 1
    outgoing = [(local.nodes[ghosts[owner == r]], offset + compact[label[ghosts[owner == r]]]) for r in range(size)]
    first = int(local.nodes[0]) if owned_count else 0
    edges = [np.stack([theirs, offset + piece[nodes - first]], axis=1)
             for nodes, theirs in (mpi.alltoall(outgoing) if size > 1 else outgoing)]
    edges = np.concatenate(mpi.allgather(np.concatenate(edges)) if size > 1 else edges)
    meetings = sp.coo_matrix((np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])), shape=(total, total))
    count, root = connected_components(meetings, directed=False)
    lowest = np.concatenate(mpi.allgather(lowest)) if size > 1 else lowest
    root_lowest = np.full(count, n_nodes, dtype=np.int64)
    np.minimum.at(root_lowest, root, lowest)
    numbering = np.empty(count, dtype=np.int32)
    numbering[np.argsort(root_lowest)] = np.arange(count, dtype=np.int32)
    owned_labels = numbering[root[offset + piece]].astype(np.int32)
    labels = np.empty(n_nodes, dtype=np.int32)
    counts = mpi.allgather(owned_count)
    mpi.Allgatherv(owned_labels, [labels, counts, np.cumsum([0] + counts[:-1]), MPI.INT32_T])
    return count, labels
