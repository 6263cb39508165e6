"""Linear dynamic systems: what every integrator steps.

    second order   M u'' + C u' + K u = f(t)          (solids; C = 0 unless a model adds damping)
    first order    M u'  + K u = f(t)                 (nonlocal diffusion: M heat capacity, K conductance)

`LinearSystem` holds M (a vector: lumped, or a dense SPD matrix), K (scipy sparse or dense) and an
optional C (dense), the coordinates that are observed (`observed`: the retained DOFs of a coarse
model come first, so a coarse model observes ``range(n_c)``), and a `label` naming the level or
model in messages. Its stability limits come from the generalized eigenproblem K x = lambda M x:

    central differences   dt_crit = 2 / omega_max,   omega_max^2 = lambda_max(K, M)
    forward Euler         dt_crit = 2 / lambda_max(M^-1 K)

lambda_max is a dense eigvalsh for small systems and SLEPc's Krylov-Schur (spectra.py) above
`DENSE_LIMIT` DOFs. `free_system` removes constrained DOFs.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as la

from peri_cg.dynamics import spectra
from peri_cg.linalg.blocks import dense, principal_block

DENSE_LIMIT = 2500


@dataclasses.dataclass(eq=False)
class LinearSystem:
    M: np.ndarray
    K: object
    C: np.ndarray | None = None
    observed: np.ndarray | None = None
    label: str = "level 0"
    memory: object = None        # a memory term (approximations.HistoryTerm): F_n enters the force
    _lambda_max: float | None = dataclasses.field(default=None, repr=False)

    @property
    def n(self) -> int:
        return self.K.shape[0]

    @property
    def lumped(self) -> bool:
        return np.ndim(self.M) == 1

    def mass_matrix(self) -> np.ndarray:
        return np.diag(self.M) if self.lumped else np.asarray(self.M)

    def times_mass(self, x: np.ndarray) -> np.ndarray:
        return self.M * x if self.lumped else self.M @ x

    def stiffness_dense(self) -> np.ndarray:
        return dense(self.K)

    def observe(self, y: np.ndarray) -> np.ndarray:
        return y if self.observed is None else y[self.observed]

    def lambda_max(self) -> float:
        """Largest eigenvalue of K x = lambda M x (cached)."""
        if self._lambda_max is None:
            if self.n <= DENSE_LIMIT:
                self._lambda_max = float(la.eigvalsh(self.stiffness_dense(), self.mass_matrix(),
                                                     subset_by_index=[self.n - 1, self.n - 1])[0])
            elif self.lumped:
                self._lambda_max = spectra.lambda_max(self.K, self.M)
            else:  # a dense (condensed) mass above DENSE_LIMIT: Lanczos on K x = lambda M x (M factored)
                import scipy.sparse.linalg as sla

                self._lambda_max = float(sla.eigsh(self.K, k=1, M=self.mass_matrix(), which="LA",
                                                   tol=1e-10)[0][0])
        return self._lambda_max

    def critical_step(self) -> float:
        """2 / omega_max of central differences."""
        return 2.0 / np.sqrt(self.lambda_max())

    def first_order_limit(self) -> float:
        """2 / lambda_max(M^-1 K) of forward Euler."""
        return 2.0 / self.lambda_max()


def free_system(K, M: np.ndarray, constrained, label: str = "level 0") -> tuple[LinearSystem, np.ndarray]:
    """The system on the DOFs not in `constrained` (held at zero), and those free DOF indices."""
    free = np.setdiff1d(np.arange(K.shape[0]), np.asarray(constrained, dtype=int))
    K_free = principal_block(K, free)
    return LinearSystem(np.asarray(M, float)[free], K_free, label=label), free
