"""Distributed hierarchies (issue 12, item 2): the levels of coarsening/distributed.py as a
coarsening.hierarchy.Hierarchy whose operators and transfers are PETSc Mats across the ranks.

The methods, as Coarseners of `DistributedHierarchy`:

* `DistributedLocalized`: the localized level of coarsening/distributed.py, per level, at a fixed
  radius or at the radius the serial search chooses for a tolerance;
* `DistributedSmoothed`: the smoothed level (coarsening/smoothed.py: PCMG's hierarchy from a
  few sparse products, no patch solves);
* `DistributedImplicit`: the exact Schur complement, matrix-free (linalg/implicit.py
  ImplicitSchur of the distributed K^0: its blocks as distributed sub-matrices, the inner CG on
  K_ff across the ranks), preconditioned by the distributed localized level: the exact route at
  scale.

`level0` assembles K^0 and finds the pieces; `hierarchy_on` chooses the node sets and builds the
levels; `coarsen_distributed` does both (the Python API); the scene pipeline calls the two
steps from its assemble and coarsen stages (app/stages/distributed.py).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from peri_cg.coarsening.base import LevelBuild
from peri_cg.coarsening.distributed import (Discretization, symmetric_copy, localized_level,
                                            release_freed_memory, smoothed_level)
from peri_cg.coarsening.distributed_selection import DistributedSelection
from peri_cg.coarsening.hierarchy import Hierarchy, Level, check_levels
from peri_cg.coarsening.implicit import Implicit
from peri_cg.coarsening.localized import DEFAULT_RADIUS, Localized, search_radius
from peri_cg.coarsening.selection import level_nodes
from peri_cg.coarsening.smoothed import Smoothed
from peri_cg.errors import InputError
from peri_cg.linalg import petsc
from peri_cg.linalg.bounds import certified_lambda_min_mat
from peri_cg.model import partition


class DistributedTransfer:
    """P = P^{0<-m} of a distributed level (an MPIAIJ across the ranks): the Transfer protocol of
    coarsening/base.py, with whole vectors in and out on every rank."""

    def __init__(self, P, fine: int, coarse: int):
        self.P, self.fine, self.coarse = P, fine, coarse

    def prolong(self, u_coarse: np.ndarray) -> np.ndarray:
        coarse, fine = self.P.createVecs()  # (right, left)
        return self._apply(self.P.mult, coarse, fine, u_coarse)

    def restrict(self, f_fine: np.ndarray) -> np.ndarray:
        coarse, fine = self.P.createVecs()
        return self._apply(self.P.multTranspose, fine, coarse, f_fine)

    @staticmethod
    def _apply(product, source, target, x):
        with petsc.destroying(source, target):
            lo, hi = source.getOwnershipRange()
            source.setArray(np.asarray(x, dtype=float).ravel()[lo:hi])
            product(source, target)
            return petsc.gather_vector(target)

    def rows(self, fine_dofs: np.ndarray) -> np.ndarray:
        """Rows `fine_dofs` of P, dense, on every rank: each rank reads the rows it owns and only
        those travel (the cost follows the region, not P)."""
        fine_dofs = np.asarray(fine_dofs, dtype=np.int64)
        lo, hi = self.P.getOwnershipRange()
        mine = np.flatnonzero((fine_dofs >= lo) & (fine_dofs < hi))
        entries = [(i, *self.P.getRow(int(fine_dofs[i]))) for i in mine]
        out = np.zeros((len(fine_dofs), self.P.getSize()[1]))
        for part in self.P.getComm().tompi4py().allgather(entries):
            for i, cols, values in part:
                out[i, cols] = values
        return out

    def matrix(self) -> np.ndarray:
        return petsc.gather_matrix(self.P).toarray()

    def galerkin(self, A):
        from peri_cg.linalg.operator import PetscOperator

        if not isinstance(A, PetscOperator):
            raise InputError("a distributed transfer forms P^T A P of a distributed operator (PetscOperator) only")
        return PetscOperator(symmetric_copy(A.mat.PtAP(self.P)))

    def destroy(self):
        self.P.destroy()


class DistributedLocalized(Localized):
    """The localized method (route "direct") on a distributed K^0: each level is `localized_level`
    across the hierarchy's communicator at a fixed `radius`, or at the radius `tolerance` chooses
    (the serial method's search, localized.search_radius: the bounds are the same, so are the
    radii); its operator is a PetscOperator and its transfer a DistributedTransfer. `describe` is
    the serial method's: it is the same level."""

    def __init__(self, disc: Discretization, radius: int | None = None, group: int | None = None, certify: bool = True,
                 tolerance: float | None = None):
        super().__init__(radius=radius, group=group, tolerance=tolerance)
        self.disc, self.certify = disc, certify or tolerance is not None
        self._built: list = []

    def build(self, hierarchy, m: int) -> LevelBuild:
        from peri_cg.linalg.operator import PetscOperator

        K0, nodes, comm = hierarchy.levels[0].operator.mat, hierarchy.levels[m].nodes, hierarchy.comm

        def attempt(radius):
            built = localized_level(self.disc, K0, nodes, m, comm, radius, self.group, self.certify)
            return built, built[2]

        if self.tolerance is None:
            (P, K, stats), _ = attempt(self.radius or DEFAULT_RADIUS)
        else:
            (P, K, _), stats = search_radius(attempt, self.tolerance, m,
                                             discard=lambda built: (built[0].destroy(), built[1].destroy()))
        self._built += [P, K]
        return LevelBuild(PetscOperator(K), DistributedTransfer(P, 0, m), stats)

    def transfer(self, hierarchy, fine: int, coarse: int) -> DistributedTransfer:
        if fine != 0:
            raise InputError("a distributed level refines to level 0 only; use to=0")
        return hierarchy[coarse].transfer

    def release(self):
        for mat in self._built:
            mat.destroy()
        self._built = []


class DistributedSmoothed(DistributedLocalized):
    """The smoothed method (coarsening/smoothed.py, PCMG's cheap hierarchy) on a distributed K^0:
    each level is `smoothed_level` across the hierarchy's communicator; transfers and release as
    the distributed localized method's."""

    name = "smoothed"
    SCHEMA = Smoothed.SCHEMA

    def __init__(self, disc: Discretization, sweeps: int = 1):
        Smoothed(sweeps)  # InputError naming the field
        super().__init__(disc, certify=False)
        self.options = {"sweeps": int(sweeps)}
        self.sweeps = int(sweeps)

    def build(self, hierarchy, m: int) -> LevelBuild:
        from peri_cg.linalg.operator import PetscOperator

        P, K, stats = smoothed_level(self.disc, hierarchy.levels[0].operator.mat, hierarchy.levels[m].nodes, m,
                                     hierarchy.comm, self.sweeps)
        self._built += [P, K]
        return LevelBuild(PetscOperator(K), DistributedTransfer(P, 0, m), stats)


class DistributedImplicit(Implicit):
    """The implicit method (the exact Schur complement, matrix-free) on a distributed K^0: K^m x =
    K_cc x - K_cf K_ff^-1 K_fc x with the inner CG on K_ff across the ranks (linalg/implicit.py
    ImplicitSchur of the distributed K^0), preconditioned in the outer solve by the distributed localized level at
    `radius`; the transfer is the exact S = [I; -K_ff^-1 K_fc], applied by the same inner solves.
    Nothing of size n_m^2 is formed and no rank holds all of K^0: the exact route at scale."""

    def __init__(self, disc: Discretization, tolerance: float = 1e-10, radius: int = 2):
        super().__init__(tolerance=tolerance, radius=radius)
        self.disc = disc
        self._preconditioners: list = []

    def build(self, hierarchy, m: int) -> LevelBuild:
        from petsc4py import PETSc

        from peri_cg.linalg.implicit import ImplicitSchur
        from peri_cg.linalg.operator import PetscOperator

        level0, level = hierarchy.levels[0], hierarchy.levels[m]
        K0 = level0.operator.mat
        P, K_local, _ = localized_level(self.disc, K0, level.nodes, m, hierarchy.comm, self.radius, certify=False)
        P.destroy()
        self._preconditioners.append(K_local)
        op = ImplicitSchur(K0, level0.dofs(level.nodes), PetscOperator(K_local), self.tolerance, f"implicit_l{m}_inner_")
        K_ff = op.K_ff.mat
        return self.built_level(op, m, certified_lambda_min_mat(K_ff), float(K_ff.norm(PETSc.NormType.INFINITY)))

    def release(self):
        super().release()
        for mat in self._preconditioners:
            mat.destroy()
        self._preconditioners = []


class DistributedHierarchy(Hierarchy):
    """Levels 0..M of a body, every operator K^m and transfer P^{0<-m} a PETSc Mat across the
    ranks of `comm` (a coarsening.hierarchy.Hierarchy whose method is DistributedLocalized):
    ``hierarchy[m]`` builds level m on first use and is a Level for solvers.problem.solve (direct
    MUMPS solves, distributed) and for the pipeline's stages; `prolong(u, m)` refines a level-m displacement to level 0 with P.
    Destroy its Mats with `close()` (or `with`)."""

    def close(self):
        super().close()
        self.levels[0].operator.destroy()  # K^0, which the hierarchy owns (hierarchy_on)

    @property
    def pieces(self) -> np.ndarray:
        """The piece (connected component of K^0's graph) of every level-0 node."""
        return self.levels[0].pieces

    def selection(self) -> DistributedSelection:
        return DistributedSelection(self.body, self.comm)

    def prolong(self, u: np.ndarray, m: int) -> np.ndarray:
        """P^{0<-m} u on every rank (u: the whole level-m vector)."""
        if m == 0:
            return np.asarray(u, dtype=float).ravel().copy()
        return self.transfer(m, 0).prolong(u)


def level0(disc: Discretization, comm, local: partition.LocalModel | None = None):
    """(K^0 as a distributed Mat, the piece of every node): the assembly of `local` (default: the
    local model at the stencil's reach), and the pieces from its bond graph."""
    local = local or disc.local(comm, disc.stencil())
    K0 = partition.distributed_stiffness(local, disc.body.n_nodes, disc.materials, comm, disc.mixing)
    try:
        _, labels = partition.components(local, disc.body.n_nodes, comm)
    except BaseException:
        K0.destroy()
        raise
    release_freed_memory()
    return K0, labels


def hierarchy_on(disc: Discretization, K0, labels: np.ndarray, comm, levels: int, keep=(),
                 method: DistributedLocalized | None = None, floating: str = "keep", build=None,
                 mass: np.ndarray | None = None) -> DistributedHierarchy:
    """The distributed hierarchy over an assembled K^0 (`level0`): node sets and volumes of every
    level (each rank deciding its owned nodes, coarsening/distributed_selection.py; the sets
    replicated), operators built for the levels in `build` (default: all) and for any other when
    first used. The hierarchy owns K0 from here."""
    from peri_cg.linalg.operator import PetscOperator

    check_levels(levels)
    records = [Level(0, np.arange(disc.body.n_nodes), disc.body.volumes.copy(), PetscOperator(K0), disc.dof,
                     pieces=labels)]
    selected = level_nodes(disc.body, levels, keep, labels, disc.dof, floating, DistributedSelection(disc.body, comm))
    for m, (nodes, volumes) in enumerate(selected[1:], start=1):
        records.append(Level(m, nodes, volumes, None, disc.dof, pieces=labels[nodes]))
    hierarchy = DistributedHierarchy(disc.body, records, method or DistributedLocalized(disc), comm, mass)
    try:
        for m in (range(1, levels + 1) if build is None else build):
            hierarchy[m]
    except BaseException:
        hierarchy.close()
        raise
    return hierarchy


def coarsen_distributed(disc: Discretization, comm, levels: int, keep: Sequence[int] | np.ndarray = (),
                        radius: int = DEFAULT_RADIUS, group: int | None = None, floating: str = "keep",
                        certify: bool = True, build=None, mass: np.ndarray | None = None,
                        tolerance: float | None = None) -> DistributedHierarchy:
    """A distributed localized hierarchy of `levels` coarse levels (route "direct": every level
    from level 0, as the serial localized method), at a fixed `radius` and `group`, or at the
    radius per level that `tolerance` chooses (then `radius` is ignored); operators built for the
    levels in `build` (default: all)."""
    check_levels(levels)  # the levels and the knobs checked before K^0 is assembled
    method = DistributedLocalized(disc, None if tolerance is not None else radius, group, certify, tolerance)
    K0, labels = level0(disc, comm)
    return hierarchy_on(disc, K0, labels, comm, levels, keep, method, floating, build, mass)
