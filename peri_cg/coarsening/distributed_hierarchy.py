"""Distributed hierarchies: a coarsening.hierarchy.Hierarchy on the `Distributed` layout
(coarsening/layout.py), whose operators and transfers are PETSc Mats across the ranks.

Every method whose registry entry says `distributed` (coarsening/methods.py) builds its levels
on it with the same code as on one process: the localized, smoothed and implicit methods. No
rank ever holds all of K^0, of P or of K^m. `level0` assembles K^0 and finds the pieces;
`hierarchy_on` chooses the node sets and builds the levels; `coarsen_distributed` does both for a
localized hierarchy (the Python API); the scene pipeline calls the two steps from its assemble
and coarsen stages (app/stages/distributed.py).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from peri_cg.coarsening.base import Coarsener
from peri_cg.coarsening.distributed_selection import DistributedSelection
from peri_cg.coarsening.hierarchy import Hierarchy, Level, check_levels
from peri_cg.coarsening.layout import Distributed
from peri_cg.coarsening.localized import DEFAULT_RADIUS, Localized
from peri_cg.coarsening.methods import entry_of
from peri_cg.coarsening.selection import DEFAULT_FLOATING, level_nodes
from peri_cg.errors import InputError
from peri_cg.linalg.operator import PetscOperator
from peri_cg.linalg.petsc import release_freed_memory
from peri_cg.model import partition
from peri_cg.model.discretization import Discretization


class DistributedHierarchy(Hierarchy):
    """Levels 0..M of a body, every operator K^m and transfer P^{0<-m} a PETSc Mat across the
    ranks of `comm` (a coarsening.hierarchy.Hierarchy on the Distributed layout):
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
                 method: Coarsener | None = None, floating: str = DEFAULT_FLOATING, build=None,
                 mass: np.ndarray | None = None) -> DistributedHierarchy:
    """The distributed hierarchy over an assembled K^0 (`level0`) with `method` (default: the
    localized method): node sets and volumes of every level (each rank deciding its owned nodes,
    coarsening/distributed_selection.py; the sets replicated), operators built for the levels in
    `build` (default: all) and for any other when first used. The hierarchy owns K0 from here."""
    check_levels(levels)
    method = method or Localized()
    if levels > 0 and not entry_of(method).distributed:  # no coarse level: the method never runs
        raise InputError(f"coarsening method {method.name!r} builds its levels on one process; on the distributed "
                         f"route use one of the distributed methods (coarsening/methods.py)", field="coarsening.method")
    records = [Level(0, np.arange(disc.body.n_nodes), disc.body.volumes.copy(), PetscOperator(K0), disc.dof,
                     pieces=labels)]
    selected = level_nodes(disc.body, levels, keep, labels, disc.dof, floating, DistributedSelection(disc.body, comm))
    for m, (nodes, volumes) in enumerate(selected[1:], start=1):
        records.append(Level(m, nodes, volumes, None, disc.dof, pieces=labels[nodes]))
    hierarchy = DistributedHierarchy(disc.body, records, method, comm, mass, layout=Distributed(disc, comm))
    try:
        for m in (range(1, levels + 1) if build is None else build):
            hierarchy[m]
    except BaseException:
        hierarchy.close()
        raise
    return hierarchy


def coarsen_distributed(disc: Discretization, comm, levels: int, keep: Sequence[int] | np.ndarray = (),
                        radius: int = DEFAULT_RADIUS, group: int | None = None, floating: str = DEFAULT_FLOATING,
                        certify: bool = True, build=None, mass: np.ndarray | None = None,
                        tolerance: float | None = None) -> DistributedHierarchy:
    """A distributed localized hierarchy of `levels` coarse levels (every level from level 0), at
    a fixed `radius` and `group`, or at the radius per level that `tolerance` chooses (then
    `radius` is ignored); operators built for the levels in `build` (default: all)."""
    check_levels(levels)  # the levels and the knobs checked before K^0 is assembled
    method = Localized(None if tolerance is not None else radius, tolerance, group, certify)
    K0, labels = level0(disc, comm)
    return hierarchy_on(disc, K0, labels, comm, levels, keep, method, floating, build, mass)
