"""Distributed hierarchies (issue 12, item 2): K^0 and every localized level built and held across
the ranks; no rank ever holds all of K^0, of P or of K^m.

The localized prolongation P = P_0 + sum_G Q_G (coarsening/localized.py) is a sum of one
corrector per group G of cells, and each corrector depends only on its group's terms (bonds, LPS
families) and on its patch. So each group is computed on one rank, exactly as serially, and each
rank

1. builds its local model (model/partition.py) with ghosts out to `patch_reach`: the patch and
   the terms of every group it owns, plus the stencil that makes those rows of K^0 exact;
2. computes the correctors of the groups it owns (a group belongs to the rank of the node nearest
   its centre), over patches that reach into its ghost layer;
3. keeps its owned rows of P_0 + Q and sends the correctors' rows at ghost nodes to the ranks
   that own them, where they are added (`petsc.matrix_from_triplets`).

P is an MPIAIJ (rows: the level-0 node ranges, columns: the level-m node ranges), and
K^m = P^T (K^0 P) is two PETSc products (MatMatMult, MatTransposeMatMult: faster than MatPtAP
here, and K^0 P is the certificate's residual too). Node selection, volumes and masses are decided by
each rank for its owned nodes (coarsening/distributed_selection.py); the level's node set is then known on every rank. The
certified error bound of localized.py is evaluated distributed: ||R||_2 <= min(||R||_F,
sqrt(||R||_1 ||R||_inf)) of R = (K^0 P)_f, lambda_min(K_ff) by shift and invert and proved by
the inertia of a distributed MUMPS LDL^T, lambda_max(K^m) by Krylov-Schur (both to 1e-12, so the
bound is the same on any rank count).

On any rank count the levels equal the serial localized levels at the same radius and group to
round-off (tests/test_distributed_levels.py, 1 to 3 ranks), and so is the bound: both routes
compute it with the same routines (linalg/bounds.py). With a `tolerance` the radius of each
level is chosen by the serial method's search (localized.search_radius) on those bounds, so the
same radii are chosen.

The hierarchy and its methods (`DistributedLocalized`, the matrix-free exact `DistributedImplicit`)
are in coarsening/distributed_hierarchy.py; this module builds one level.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import numpy as np
import scipy.sparse as sp

from peri_cg.coarsening.interpolation import TIE, linear_weights_near, with_identity_rows
from peri_cg.coarsening.localized import DEFAULT_RADIUS, Builder, Localized, certificate
from peri_cg.coarsening.selection import nearest_retained
from peri_cg.linalg import petsc
from peri_cg.linalg.bounds import certified_lambda_min_mat, extreme_eigenvalue, norm_upper_mat
from peri_cg.model.assembly import StiffnessParts, stiffness, stiffness_parts
from peri_cg.model.body import Body
from peri_cg.model.materials import dofs_per_node, resolve
from peri_cg.model import partition


@dataclasses.dataclass(frozen=True, eq=False)
class Discretization:
    """What each rank needs to build its part of the model: the body (replicated coordinates),
    the horizon, the laws, the cracks and the bond options."""

    body: Body
    horizon: float
    materials: object
    cracks: Sequence = ()
    volume_correction: bool = False
    mixing: str = "harmonic"

    @property
    def dof(self) -> int:
        return dofs_per_node(self.law, self.body.dim)

    @property
    def law(self):
        return next(iter(resolve(self.materials, self.body.material).values()))

    def local(self, comm, reach: float) -> partition.LocalModel:
        """This rank's local model (partition.local_model); an error on any rank is raised on all."""
        return petsc.on_every_rank(comm, lambda: partition.local_model(self.body, self.horizon, comm, reach,
                                                                        self.cracks, self.volume_correction))

    def stencil(self) -> float:
        return partition.stencil_reach(self.materials, self.body, self.horizon, self.volume_correction)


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


def localized_level(disc: Discretization, K0, nodes: np.ndarray, m: int, comm, radius: int = DEFAULT_RADIUS,
                    group: int | None = None, certify: bool = True) -> tuple[object, object, dict]:
    """(P^{0<-m}, K^m = P^T K^0 P, stats) for the level-m nodes `nodes`, built across the ranks of
    `comm` from the distributed K^0 (see the module docstring). `certify` adds the error bound."""
    from petsc4py import PETSc

    Localized(radius=radius, group=group)  # the same checks of the knobs: InputError naming the field
    t0 = time.perf_counter()
    body, dof = disc.body, disc.dof
    group = group or max(1, radius // 2)
    local = disc.local(comm, patch_reach(disc, m, radius, group))

    def correctors():  # this rank's groups, on its local model: no communication
        K_local = stiffness(local.body, local.bonds, disc.materials, disc.mixing)
        parts = stiffness_parts(local.body, local.bonds, disc.materials, disc.mixing)
        mine = owned_terms(parts, local, body, body.h * 2**m, group, comm)
        parts = StiffnessParts(parts.H[mine], parts.s[mine], parts.centres[mine])
        kept, kept_columns = retained_rows(nodes, local.nodes, body.n_nodes, dof)
        P0 = with_identity_rows(local_weights(body, nodes, local.body.points, m), kept, kept_columns, dof)
        builder = Builder(K_local, local.body.points, kept, P0, parts, body.h * 2**m, body.points.min(axis=0), m, dof)
        return P0, builder.correction(radius, group)

    # A singular patch on one rank is an error on every rank (no rank waits in the exchange below).
    P0, Q = petsc.on_every_rank(comm, correctors)
    # The owned rows of P (local rows 0..n_owned-1 are the global rows first..stop-1) stay here;
    # only the correctors' rows at ghost nodes travel to their owners.
    owned = local.n_owned * dof
    ghost = Q[owned:].tocoo()
    P = petsc.matrix_from_triplets(local.global_dofs(ghost.row + owned, dof), ghost.col, ghost.data,
                                   (body.n_nodes * dof, len(nodes) * dof), dof, comm, owned=P0[:owned] + Q[:owned])
    del Q, P0, ghost
    # K^m = P^T (K^0 P): the product K^0 P is the certificate's residual too, and this pair took
    # 0.41-0.52 s against MatPtAP's 0.78-1.0 s on a 9k-DOF plate (the same entries, measured).
    # K^0 P is freed before the symmetric copy: the copy's three K^m-sized Mats are the peak.
    KP = K0.matMult(P)
    try:
        K = P.transposeMatMult(KP)
        norm_R = residual_norm(KP, nodes, dof) if certify else None
    finally:
        KP.destroy()
    K = symmetric_copy(K)
    release_freed_memory()
    stats = {"radius": radius, "group": group, "patch_seconds": time.perf_counter() - t0,
             "ghost_nodes": int(comm.tompi4py().allreduce(len(local.nodes) - local.n_owned)),
             "nonzeros_P": int(P.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"])}
    if certify:
        stats.update(level_bound(K0, norm_R, K, nodes, dof))
    return P, K, stats


def retained_rows(nodes: np.ndarray, rows: np.ndarray, n_nodes: int, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions in `rows`' DOFs, columns of level m) of the retained DOFs among the nodes `rows`
    (global indices), for `with_identity_rows`; `nodes`: level m's nodes."""
    coarse_of = np.full(n_nodes, -1, dtype=np.int64)
    coarse_of[nodes] = np.arange(len(nodes))
    kept_nodes = np.flatnonzero(coarse_of[rows] >= 0)
    kept = (dof * kept_nodes[:, None] + np.arange(dof)).ravel()
    return kept, (dof * coarse_of[rows[kept_nodes]][:, None] + np.arange(dof)).ravel()


def smoothed_level(disc: Discretization, K0, nodes: np.ndarray, m: int, comm, sweeps: int = 1):
    """(P^{0<-m}, K^m = P^T K^0 P, stats) of the smoothed method (coarsening/smoothed.py) across
    the ranks of `comm`: each rank forms P_0's rows at its owned nodes (the coarse nodes near them
    only, `local_weights`: no local model is needed), and every step P <- P - S P, S = omega
    D^-1 K^0 on the excluded rows, is one MatMatMult; omega from the Gershgorin bound, reduced
    across the ranks; K^m by MatPtAP. The same P and K^m as serially, to round-off."""
    from mpi4py import MPI
    from petsc4py import PETSc

    from peri_cg.coarsening.smoothed import DAMPING, Smoothed, without_stiffness

    Smoothed(sweeps)  # the same check of the knob: InputError naming the field
    t0 = time.perf_counter()
    body, dof = disc.body, disc.dof
    first, stop = petsc.node_range(body.n_nodes, comm)
    kept, kept_columns = retained_rows(nodes, np.arange(first, stop), body.n_nodes, dof)
    P0 = petsc.on_every_rank(comm, lambda: with_identity_rows(
        local_weights(body, nodes, body.points[first:stop], m), kept, kept_columns, dof))
    P = petsc.matrix_from_triplets(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0),
                                   (body.n_nodes * dof, len(nodes) * dof), dof, comm, owned=P0)
    del P0
    omega = 0.0
    if sweeps:
        free = np.ones((stop - first) * dof)
        free[kept] = 0.0
        diagonal = K0.getDiagonal()
        with petsc.destroying(diagonal):
            d = diagonal.getArray().copy()
        if comm.tompi4py().allreduce(bool(np.any(d[free > 0] <= 0)), op=MPI.LOR):
            raise without_stiffness()
        bound = gershgorin_bound_mat(K0, d, free)
        omega = DAMPING / bound if bound > 0 else 0.0  # 0: every DOF retained, nothing to smooth
        S = K0.duplicate(copy=True)
        with petsc.destroying(S, S.createVecLeft()) as (_, scale):
            scale.setArray(omega * free / np.where(d > 0, d, 1.0))
            S.diagonalScale(L=scale)
            for _ in range(sweeps):
                with petsc.destroying(S.matMult(P)) as SP:
                    P.axpy(-1.0, SP, structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
    # MatPtAP here (no certificate needs K^0 P): 1.56 / 1.14 s on 1 / 2 ranks against 1.85 / 1.81 s
    # for MatMatMult + MatTransposeMatMult on a 410k-DOF plate, and less memory on 2 ranks (measured).
    K = symmetric_copy(K0.ptap(P))
    stats = {"sweeps": sweeps, "omega": omega, "error_bound": float("nan"), "seconds": time.perf_counter() - t0,
             "nonzeros_P": int(P.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"])}
    return P, K, stats


def gershgorin_bound_mat(K0, diagonal: np.ndarray, rows: np.ndarray) -> float:
    """smoothed.gershgorin_bound of a distributed K^0 (this rank's `diagonal` and `rows` mask of its
    owned rows): the largest scaled absolute row sum, the maximum reduced across the ranks."""
    from mpi4py import MPI
    from petsc4py import PETSc

    indptr, indices, values = K0.getValuesCSR()
    absolute = PETSc.Mat().createAIJ(size=K0.getSizes(), csr=(indptr, indices, np.abs(values)), comm=K0.getComm())
    with petsc.destroying(absolute, *absolute.createVecs()) as (_, scale, sums):
        inverse_root = np.divide(1.0, np.sqrt(np.abs(diagonal)), out=np.zeros_like(diagonal), where=diagonal != 0)
        scale.setArray(inverse_root)
        absolute.mult(scale, sums)
        local = inverse_root * sums.getArray()
        mine = float(local[rows > 0].max()) if np.any(rows > 0) else 0.0
    return float(K0.getComm().tompi4py().allreduce(mine, op=MPI.MAX))


def symmetric_copy(K):
    """(K + K^T) / 2 as a new Mat, K destroyed: a product P^T A P is symmetric only to round-off,
    and on several ranks it keeps the product's intermediate data for reuse (P^T and K P: 300 MB
    per rank on a 147k-DOF plate, measured), which a level that is built once does not need. The
    sum is formed in the transpose (a new Mat without those data), in place where K's stored
    pattern lies in K^T's (it is symmetric in exact arithmetic; on 2 ranks in 3D a few stored
    entries of the product were not, measured), with the entries outside it inserted."""
    from petsc4py import PETSc

    S = K.transpose(PETSc.Mat())  # with out=: 3.18 transposes in place otherwise
    S.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
    with petsc.destroying(K):
        S.axpy(1.0, K, structure=PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
    S.scale(0.5)
    return S


def release_freed_memory() -> None:
    """Give the heap memory freed by a level's build back to the system (glibc's malloc_trim): the
    patch loop's many small arrays fragment the heap, and glibc would otherwise keep what they
    freed (on a 147k-DOF plate, 580 MB of a rank's 1.1 GB after level 1), so that every later peak
    would sit on top of it. A no-op where there is no glibc."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError, TypeError):
        pass


def _kept_mask(n: int, nodes: np.ndarray, dof: int) -> np.ndarray:
    kept = np.zeros(n, dtype=bool)
    kept[(dof * np.asarray(nodes)[:, None] + np.arange(dof)).ravel()] = True
    return kept


def residual_norm(KP, nodes: np.ndarray, dof: int) -> float:
    """The upper bound of ||R||_2 of the certificate, R = (K^0 P)_f: the rows of K^0 P at the
    excluded DOFs (those at the kept DOFs are zeroed in KP)."""
    first, stop = KP.getOwnershipRange()
    kept = _kept_mask(KP.getSize()[0], nodes, dof)
    with petsc.destroying(KP.createVecLeft()) as free:
        free.setArray((~kept[first:stop]).astype(float))
        KP.diagonalScale(L=free)
    return norm_upper_mat(KP)


def level_bound(K0, norm_R: float, K, nodes: np.ndarray, dof: int) -> dict:
    """The certified relative error bound of localized.py (Builder.bounds), distributed, from the
    residual's norm bound (`residual_norm`), K_ff of K^0 and K^m."""
    from peri_cg.linalg.operator import PetscOperator

    free = np.flatnonzero(~_kept_mask(K0.getSize()[0], nodes, dof))
    with petsc.destroying(PetscOperator(K0).block(free, free).mat) as K_ff:
        lam_min = certified_lambda_min_mat(K_ff)
    top = extreme_eigenvalue(K, largest=True)
    return dict(certificate(norm_R, lam_min, top), lambda_max=top)
