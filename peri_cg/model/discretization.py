"""What each rank needs to build its part of a body's model: the `Discretization` (the body with
replicated coordinates, the horizon, the laws, the cracks and the bond options), from which
model/partition.py builds a rank's local model at any reach."""
from __future__ import annotations

import dataclasses
from typing import Sequence

from peri_cg.linalg import petsc
from peri_cg.model import partition
from peri_cg.model.body import Body
from peri_cg.model.materials import dofs_per_node, resolve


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
