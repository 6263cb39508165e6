"""Memory and time of a localized or probed level before it is built (`Localized.estimate` and its
kin delegate here; app/resources.py adds them up for `peri-cg check` and the memory guard). `self` is
the method (coarsening/localized.py or probing.py): its radius, tolerance, group and constants.
"""
from __future__ import annotations

import numpy as np

from peri_cg.coarsening.exact import Exact
from peri_cg.coarsening.patches import CACHE_BYTES, DENSE_PATCH

# The fixed cost of one try of a radius (its certificate's eigenvalue solves, the Python around them), in
# flops at app/resources.py's rate (0.3 s), measured in error_vs_runtime's rows on a small plate.
TRY_FLOPS = 3.0e9
SEARCH_TRIES = 4  # radii a tolerance's search tries (probing's 1e-6 on a 800-DOF plate: 1.2 and 2.2 s a level)


def try_flops(n0: float) -> float:
    """TRY_FLOPS on a body of 1000 DOFs or more, less on a smaller one (0.1 s a level on 252 DOFs)."""
    return TRY_FLOPS * min(1.0, n0 / 1000.0)


def dense(self, n0: int, n_m: int, dim: int, dense_fraction: float = 0.25, exact_bytes: float = 2**28) -> int:
    """The radius the estimates assume, negative when `dense_anyway` would build the level exact:
    the radius DECAY predicts for the tolerance couples `dense_fraction` (localized.py's DENSE_FRACTION) of the level's node pairs on
    a body taken as a square (cube) of the level's nodes (the sizes carry no shape; d DOFs per
    node), and the dense K^m fits `exact_bytes` (EXACT_BYTES). Without a tolerance: `radius` (6 when unset)."""
    tolerance = self.tolerance if self.tolerance is not None else self.operator_tolerance
    if self.radius is not None or tolerance is None:
        return self.radius or 6
    radius = max(self.FIRST_RADIUS, int(np.ceil(np.log(tolerance) / np.log(self.DECAY))))
    if self.exact_when_dense and 8.0 * n_m * n_m <= exact_bytes:
        side = max((n_m / dim) ** (1.0 / dim), 1.0)
        if min(1.0, (2 * self.coupling_reach(radius) + 1) / side) ** dim >= dense_fraction:
            return -radius
    return radius


def level_nonzeros(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> float:
    """Entries of K^m: a coarse row couples the nodes within `coupling_reach` cells, at most all of
    the level's (dense when the level is built exact)."""
    radius = dense(self, n0, n_m, dim)
    if radius < 0:
        return float(n_m) * n_m
    return float(n_m) * min(n_m, (2 * self.coupling_reach(radius) + 1) ** dim * dim)


def build(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
    """One factorization per group of `group`^d level nodes (3/4 of them, and a share 1 - p/n0 on a
    body not much larger than a patch: the others reuse one), each of a patch of p = min(n0,
    d (2^m (2 radius + group + 2))^d) DOFs: 7500 p^1.5 flops (2D; 200 p^2 in 3D) with the correctors'
    solves; its factors kept up to patches.CACHE_BYTES (plate_distributed_2d, radius 4: 0.8 and 1.0 GB
    at its levels 1 and 2, 10 and 17 s); P's rows and K^m's, twice during a search (plate_localized_2d's
    level 1 at 1e-6: 18 GB resident); the certificate's factorization of K_ff. A
    search for a tolerance tries about two smaller radii first (2x). A level that `dense_anyway`
    builds exact: the exact method's estimate. Each try has a fixed cost, its certificate's eigenvalue
    solves and Python (`try_flops`: 0.3 s; a search SEARCH_TRIES tries, 0.4-1.3 s a level of 380 DOFs)."""
    radius = dense(self, n0, n_m, dim)
    if radius < 0:
        return Exact().estimate(n0, nonzeros0, n_m, dim)
    per_row = max(nonzeros0 / max(n0, 1), 1.0)
    group = self.group or max(1, radius // 2)
    scale = max(n0 / max(n_m, 1), 1.0) ** (1.0 / dim)  # 2^m
    reach = (scale * (2 * radius + group + 2)) ** dim * dim
    patch = min(float(n0), reach)
    # patches as large as the body repeat (the same node set: one factorization reused)
    factorizations = max(1.0, 0.75 * n_m / (dim * group**dim) * max(0.02, 1.0 - reach / n0))
    flops = factorizations * (7500.0 * patch**1.5 if dim <= 2 else 200.0 * patch**2)
    searched = 1.0 if self.radius is not None else 2.0
    nonzeros_P = n0 * min(n_m, (2 * (radius + group) + 3) ** dim * dim)
    # a dense patch factor up to DENSE_PATCH DOFs, a sparse one (fill 4) above; the builder keeps them up to
    # CACHE_BYTES for reuse, plus the one in use; P (with the build's copy) and K^m, for the best try and the
    # current one during a search
    factor = 8.0 * patch * patch if patch <= DENSE_PATCH else 12.0 * 4.0 * patch * per_row
    memory = (min(factorizations * factor, CACHE_BYTES) + factor
              + searched * 12.0 * (2 * nonzeros_P + level_nonzeros(self, n0, nonzeros0, n_m, dim)))
    tries = try_flops(n0) * (1 if self.radius is not None else SEARCH_TRIES)
    return {"bytes": memory, "flops": searched * flops + 2500.0 * n0**1.5 + 4.0 * nonzeros_P * per_row + tries}


def solve(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
    """A sparse level: MUMPS fill and work as for level 0 with the level's rows
    (`nonzeros_estimate`); dense (LAPACK) when the level is built exact."""
    if dense(self, n0, n_m, dim) < 0:
        return Exact().solve_estimate(n0, nonzeros0, n_m, dim)
    nonzeros = level_nonzeros(self, n0, nonzeros0, n_m, dim)
    fill = 8.0 if dim <= 2 else 40.0
    return {"bytes": 12.0 * nonzeros * fill, "flops": 2500.0 * (nonzeros / max(nonzeros0 / n0, 1.0)) ** (
        1.5 if dim <= 2 else 2.0)}
