"""Where level 0 lives, and the kernels of a method that depend on it.

A hierarchy's `layout` is one of two:

* `Replicated`: every process holds the whole body, K^0 (scipy) and its rank-one parts
  (model.assembly.StiffnessParts); the levels are built on one process.
* `Distributed`: each rank holds its local model (model/partition.py: owned nodes and ghosts,
  from the `Discretization`) and its rows of K^0 (a PETSc Mat); no rank holds all of K^0, of P
  or of K^m; each level is built across the ranks.

A method (coarsening/localized.py, smoothed.py, implicit.py) is written once against the
operator interface (linalg/operator_base.py) and these three calls, and never asks which layout
it has:

    first_guess(hierarchy, m)     P_0 (linear interpolation, identity rows at the retained DOFs),
                                  an operator on the layout's communicator
    patches(hierarchy, m, radius, group)  the `Patches` this process computes correctors for:
                                  its local K^0 (rows exact on every patch), points, first-guess
                                  rows and the rank-one terms of the groups it owns
    prolongation(patches, Q)      P = P_0 + Q as an operator, from the patches' correctors Q: the
                                  owned rows stay, Q's rows at ghost nodes go to their owners
                                  and are added there
    row_tiles(hierarchy, m)       a label per level-0 DOF for the Galerkin product by dense tiles
                                  (replicated), or None (distributed: PETSc's product)

On one rank, the distributed layout computes the replicated one's numbers (to round-off:
tests/test_distributed_levels.py), with each backend's fastest kernels.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from peri_cg.coarsening.interpolation import TIE, first_guess, linear_weights_near, with_identity_rows
from peri_cg.coarsening.selection import nearest_retained
from peri_cg.errors import InputError
from peri_cg.linalg import petsc
from peri_cg.linalg.operator import PetscOperator, SparseOperator
from peri_cg.model import partition
from peri_cg.model.assembly import StiffnessParts, stiffness, stiffness_parts
from peri_cg.model.body import Body
from peri_cg.model.discretization import Discretization


TILE = 8  # level-m cells along each axis of a tile of rows (`row_tiles`)


@dataclasses.dataclass
class Patches:
    """One process's share of a localized level: `K` the level-0 stiffness on its nodes (scipy;
    exact on every patch), `points` their coordinates, `kept` the local positions of retained DOFs,
    `P0` the first guess's local rows (columns: the level-m DOFs), `parts` the terms whose
    correctors it computes, `owned` the local DOF rows it owns (the first ones), `local` the
    rank's local model (model/partition.py) on the distributed layout, None on the replicated."""

    K: sp.csr_matrix
    points: np.ndarray
    kept: np.ndarray
    P0: sp.csr_matrix
    parts: StiffnessParts
    owned: int
    local: partition.LocalModel | None = None


def free_mask(hierarchy, m: int) -> np.ndarray:
    """The level-0 DOFs that level m excludes (True) and retains (False)."""
    level0 = hierarchy.levels[0]
    free = np.ones(level0.n_dofs, dtype=bool)
    free[level0.dofs(hierarchy.levels[m].nodes)] = False
    return free


class Replicated:
    """Level 0 whole on every process: K^0 in scipy and the hierarchy's rank-one parts."""

    name = "replicated"

    def __init__(self):
        self._last: tuple[int, Patches] | None = None  # the last level's patches (the same for every radius)

    def first_guess(self, hierarchy, m: int) -> SparseOperator:
        return SparseOperator(self._whole_body(hierarchy, m).P0)

    def patches(self, hierarchy, m: int, radius: int, group: int) -> Patches:
        """The whole body, every group this process's: the same for every radius."""
        if hierarchy.parts is None:
            raise InputError("the localized method needs the stiffness in rank-one parts: pass "
                             "parts=model.assembly.stiffness_parts(body, bonds, laws) to coarsen")
        patches = self._whole_body(hierarchy, m)
        patches.parts = hierarchy.parts  # a cached hierarchy may be given its parts after it was made
        return patches

    def _whole_body(self, hierarchy, m: int) -> Patches:
        if self._last is None or self._last[0] != m:
            level0, coarse, body = hierarchy.levels[0], hierarchy.levels[m], hierarchy.body
            kept = level0.dofs(coarse.nodes)
            P0 = first_guess(body.points[coarse.nodes], body.points, kept, np.arange(len(kept)), level0.dof,
                             TIE * body.h)
            self._last = (m, Patches(sp.csr_matrix(level0.operator.array), body.points, kept, P0, hierarchy.parts,
                                     level0.n_dofs))
        return self._last[1]

    def prolongation(self, patches: Patches, Q: sp.csr_matrix) -> SparseOperator:
        return SparseOperator(patches.P0 + Q)

    def row_tiles(self, hierarchy, m: int) -> np.ndarray:
        """A label per level-0 DOF: the square (cube) of TILE level-m cells its node lies in, for
        the Galerkin product by dense tiles (linalg/local.tiled_galerkin; 8 cells: 2.65 s against
        3.56 s for 4, 2.68 for 6 and 2.40 for 12 at radius 7 on the seed's bar, docs/performance.md)."""
        body, dof = hierarchy.body, hierarchy.levels[0].dof
        cells = np.floor((body.points - body.points.min(axis=0)) / (TILE * body.h * 2**m)).astype(np.int64)
        label = np.ravel_multi_index(cells.T, cells.max(axis=0) + 1)
        return np.repeat(label, dof)

    def release(self):
        self._last = None


class Distributed:
    """Level 0 across the ranks of `comm`: each rank builds its local model from `disc`."""

    name = "distributed"

    def __init__(self, disc: Discretization, comm):
        self.disc, self.comm = disc, comm

    def first_guess(self, hierarchy, m: int) -> PetscOperator:
        """Each rank forms P_0's rows at its owned nodes from the coarse nodes near them only
        (`local_weights`: no local model is needed)."""
        body, dof, nodes = self.disc.body, self.disc.dof, hierarchy.levels[m].nodes
        first, stop = petsc.node_range(body.n_nodes, self.comm)
        kept, kept_columns = retained_rows(nodes, np.arange(first, stop), body.n_nodes, dof)
        P0 = petsc.on_every_rank(self.comm, lambda: with_identity_rows(
            local_weights(body, nodes, body.points[first:stop], m), kept, kept_columns, dof))
        none = np.zeros(0, dtype=np.int64)
        return PetscOperator(petsc.matrix_from_triplets(none, none, np.zeros(0), (body.n_nodes * dof, len(nodes) * dof),
                                                        dof, self.comm, owned=P0))

    def patches(self, hierarchy, m: int, radius: int, group: int) -> Patches:
        """This rank's local model with ghosts out to `patch_reach`, the terms of the groups it
        owns (`owned_terms`) and its local rows of P_0; an error on any rank is raised on all."""
        disc, body, dof, nodes = self.disc, self.disc.body, self.disc.dof, hierarchy.levels[m].nodes
        local = disc.local(self.comm, patch_reach(disc, m, radius, group))

        def build():  # this rank's groups, on its local model: no communication
            K_local = stiffness(local.body, local.bonds, disc.materials, disc.mixing)
            parts = stiffness_parts(local.body, local.bonds, disc.materials, disc.mixing)
            mine = owned_terms(parts, local, body, body.h * 2**m, group, self.comm)
            parts = StiffnessParts(parts.H[mine], parts.s[mine], parts.centres[mine])
            kept, kept_columns = retained_rows(nodes, local.nodes, body.n_nodes, dof)
            P0 = with_identity_rows(local_weights(body, nodes, local.body.points, m), kept, kept_columns, dof)
            return Patches(K_local, local.body.points, kept, P0, parts, local.n_owned * dof, local)

        return petsc.on_every_rank(self.comm, build)

    def row_tiles(self, hierarchy, m: int) -> None:
        """None: the distributed Galerkin product is PETSc's."""
        return None

    def prolongation(self, patches: Patches, Q: sp.csr_matrix) -> PetscOperator:
        """The owned rows of P_0 + Q (local rows 0..owned-1 are the global rows first..stop-1) stay
        here; only the correctors' rows at ghost nodes travel to their owners
        (`petsc.matrix_from_triplets`), whose own P_0 rows hold the first guess there."""
        body, dof, owned = self.disc.body, self.disc.dof, patches.owned
        ghost = Q[owned:].tocoo()
        shape = (body.n_nodes * dof, Q.shape[1])
        return PetscOperator(petsc.matrix_from_triplets(patches.local.global_dofs(ghost.row + owned, dof), ghost.col,
                                                        ghost.data, shape, dof, self.comm,
                                                        owned=patches.P0[:owned] + Q[:owned]))

    def release(self):
        pass


def patch_reach(disc: Discretization, m: int, radius: int, group: int) -> float:
    """How far from an owned node this rank's patches and their exact rows reach. A group belongs
    to the rank of the node nearest its centre; that node is within half a group's diagonal plus a
    bond of the centre (a term of the group lies in the group's cell and touches nodes within a
    bond of its own centre); the patch lies within (half a group + `radius` cells) x sqrt(d) of
    the centre, the terms' nodes within half a group's diagonal plus a bond; and the rows of all
    those nodes need the stencil (partition.stencil_reach) beyond."""
    cell = disc.body.h * 2**m
    bond = partition.bond_radius(disc.body, disc.horizon, disc.volume_correction)
    root_d = np.sqrt(disc.body.dim)
    to_centre = 0.5 * group * cell * root_d + bond
    beyond = max((0.5 * group + radius) * cell * root_d, 0.5 * group * cell * root_d + bond)
    return to_centre + beyond + disc.stencil()


def local_weights(body: Body, nodes: np.ndarray, points: np.ndarray, m: int):
    """The first guess's node weights (interpolation.linear_weights) at `points` (a rank's local
    nodes), from the level-m nodes near them only: the coarse nodes within a reach of the local
    nodes, the reach doubled until it covers every coarse node the weights looked at (then they are
    the serial ones). Columns: positions in `nodes`. No rank searches the whole level, except in 1D, where a
    node between two coarse nodes far apart would be extrapolated from one side: there the whole
    level is used (a bar's coarse nodes are few)."""
    # 4 coarse cells' diagonals: the weights looked 3-5.5 cells away on plates and blocks with kept
    # boundary nodes (measured), so the first try usually suffices; each doubling recomputes them all.
    reach = 2.0 ** (m + 2) * body.h * np.sqrt(body.dim)
    while True:
        near = (np.arange(len(nodes)) if body.dim == 1 else
                partition.nodes_within(body.points[nodes], points, reach))
        weights, looked = linear_weights_near(body.points[nodes[near]], points, TIE * body.h)
        if looked <= reach or len(near) == len(nodes):
            break
        reach *= 2
    weights = weights.tocsr()
    return sp.csr_matrix((weights.data, near[weights.indices], weights.indptr), shape=(weights.shape[0], len(nodes)))


def owned_terms(parts: StiffnessParts, local: partition.LocalModel, body: Body, cell: float, group: int,
                comm) -> np.ndarray:
    """Rows of the local parts that this rank handles: the terms of the groups (cells of `group`
    level-m cells, as in Builder.correction) whose centre's nearest node it owns (ties to the lower
    node index). Every term has one group and every group one rank, so each group's corrector is
    computed once, by one rank, exactly as in the serial method.

    The nearest node is looked for among the local nodes only. A group with a local term has a
    local node within `to_centre` of patch_reach of its centre, so whichever node is found is
    that close, and every node closer lies within twice that of it: inside the local model, whose
    reach is more than twice `to_centre`. So the local search finds the body's nearest node, and
    no rank builds a search tree of the whole body."""
    size = cell * group
    origin = body.points.min(axis=0)
    index = np.floor((parts.centres - origin) / size)
    cells, inverse = np.unique(index, axis=0, return_inverse=True)
    near, _ = nearest_retained((cells + 0.5) * size, local.body.points - origin, local.nodes, 1e-7 * body.h)
    owner = np.searchsorted(petsc.node_starts(body.n_nodes, comm.getSize())[1:-1], local.nodes[near], side="right")
    return np.flatnonzero(owner[inverse.ravel()] == comm.getRank())


def retained_rows(nodes: np.ndarray, rows: np.ndarray, n_nodes: int, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions in `rows`' DOFs, columns of level m) of the retained DOFs among the nodes `rows`
    (global indices), for `with_identity_rows`; `nodes`: level m's nodes."""
    coarse_of = np.full(n_nodes, -1, dtype=np.int64)
    coarse_of[nodes] = np.arange(len(nodes))
    kept_nodes = np.flatnonzero(coarse_of[rows] >= 0)
    kept = (dof * kept_nodes[:, None] + np.arange(dof)).ravel()
    return kept, (dof * coarse_of[rows[kept_nodes]][:, None] + np.arange(dof)).ravel()
