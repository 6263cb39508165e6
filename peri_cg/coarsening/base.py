"""The coarsening-method protocol: what a method gives the hierarchy, and how transfers compose.

A method (a `Coarsener`) builds level m of a `Hierarchy` and returns a `LevelBuild`:

    operator   K^m, a LevelOperator (linalg.operator)
    transfer   the `Transfer` from level m to level m-1
    stats      what it measured: seconds, error_bound (0 for an exact method), counts, ...

A `Transfer` between a fine level and a coarse one (fine < coarse) is the solution operator
S: u^fine = S u^coarse, in whatever form the method keeps it:

    prolong(u_c)      S u_c                        (refinement of a coarse solution)
    rows(fine_dofs)   those rows of S, dense        (refinement in a region: cost set by the region)
    restrict(f_f)     S^T f_f                       (fine forces to coarse ones)
    matrix()          S, dense                      (small problems, tests, figures)
    galerkin(A)       S^T A S as a LevelOperator    (consistent masses, Galerkin operators)

`Hierarchy.transfer(coarse, fine)` asks the method for a transfer over several levels; the
default `Coarsener.transfer` composes the one-level transfers (`Composed`). A method whose
transfer over several levels is cheaper in one step (exact condensation: one factorization of the
fine level) overrides it.

Each method class declares `name`, `SCHEMA` (its own keys of the scene's [coarsening] table, in
the scene schema's format: key -> (types, required, choices)), `options` (its settings) and
`cache_fields()` / `from_cache(fields)` (what a hierarchy file stores for it). Registering a
method is one line in coarsening/methods.py.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Protocol

import numpy as np
import scipy.sparse as sp

from peri_cg.linalg.operator import LevelOperator, SparseOperator, as_operator


class Transfer(Protocol):
    fine: int
    coarse: int

    def prolong(self, u_coarse: np.ndarray) -> np.ndarray: ...

    def rows(self, fine_dofs: np.ndarray) -> np.ndarray: ...

    def restrict(self, f_fine: np.ndarray) -> np.ndarray: ...

    def matrix(self) -> np.ndarray: ...

    def galerkin(self, A: LevelOperator) -> LevelOperator: ...


@dataclasses.dataclass
class LevelBuild:
    operator: LevelOperator
    transfer: Transfer | None = None
    stats: dict = dataclasses.field(default_factory=dict)


class Coarsener:
    """Base of the coarsening methods: see the module docstring."""

    name: ClassVar[str] = "abstract"
    SCHEMA: ClassVar[dict[str, Any]] = {}
    # Option sets the contract tests (tests/test_methods.py) run this method with.
    EXAMPLES: ClassVar[list[dict]] = [{}]
    # The counters of its work that a hierarchy keeps for the report (Hierarchy.counts), all zero.
    COUNTERS: ClassVar[dict[str, int]] = {}
    # Whether build() needs K^0 in rank-one parts (Hierarchy.parts, model.assembly.stiffness_parts).
    needs_parts: ClassVar[bool] = False

    def __init__(self, **options):
        unknown = sorted(set(options) - set(self.SCHEMA))
        if unknown:
            from peri_cg.errors import InputError

            raise InputError(f"coarsening method {self.name!r} has no option {unknown[0]!r}; its options are "
                             f"{sorted(self.SCHEMA)}", field=f"coarsening.{unknown[0]}")
        self.options = dict(options)
        self.built: list[LevelOperator] = []  # what build() made that release() destroys (distributed Mats)

    def build(self, hierarchy, m: int) -> LevelBuild:
        raise NotImplementedError

    def solve_estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """Bytes and flops of one factored solve of a level of n_m DOFs: dense by default (LAPACK
        Cholesky; the n^2 term is the copy into a PETSc dense matrix, measured on the demo)."""
        return {"bytes": 8.0 * n_m * n_m, "flops": n_m**3 / 3.0 + 3000.0 * n_m * n_m}

    def work_error_bound(self, hierarchy, m: int, u: np.ndarray) -> float:
        """Relative error of the work u^T K^m u of level m's solution u against the exact level
        (for a pull along one component: of the end force); 0 for an exact method."""
        return float(hierarchy.levels[m].stats.get("error_bound", 0.0))

    def estimate(self, n0: int, nonzeros0: int, n_m: int, dim: int) -> dict:
        """Before anything is built: the expected `bytes` of level m's operator and transfer and its
        build `flops`, from the level-0 DOFs n0 and nonzeros, the level's DOFs n_m and the dimension
        (for `peri-cg check` and the memory guard). Rough, within a small factor."""
        return {"bytes": 12 * nonzeros0, "flops": 10.0 * nonzeros0}

    def transfer(self, hierarchy, fine: int, coarse: int) -> Transfer:
        """S from level `coarse` to level `fine`: the one-level transfers composed."""
        steps = [hierarchy.step_transfer(k) for k in range(coarse, fine, -1)]
        return steps[0] if len(steps) == 1 else Composed(steps)

    def describe(self) -> str:
        settings = ", ".join(f"{k} {v!r}" for k, v in sorted(self.options.items()))
        return f"method '{self.name}'" + (f" ({settings})" if settings else "")

    def cache_fields(self) -> dict[str, np.ndarray]:
        return {key: np.asarray(value) for key, value in sorted(self.options.items())}

    @classmethod
    def from_cache(cls, fields: dict[str, np.ndarray]) -> Coarsener:
        return cls(**{key: value.item() if value.ndim == 0 else value for key, value in fields.items()})

    def release(self):
        """Free what the method holds (the operators in `built`, factorizations); the hierarchy
        calls it when it is closed."""
        for op in self.built:
            op.destroy()
        self.built = []

    def verify(self, hierarchy, m: int) -> str | None:
        """Why level m of a hierarchy read from a cache file cannot be trusted, or None; it may
        recompute the level's stats from K^0 in place. Default: nothing beyond the cache's probe."""
        return None

    def transfer_from_cache(self, arrays: dict, m: int):
        """The transfer of level m from the arrays its `cache_arrays()` wrote (None: not cached)."""
        return None


class Composed:
    """Transfers applied one after another: steps[0] is the coarsest (coarse -> coarse - 1)."""

    def __init__(self, steps: list):
        self.steps = steps
        self.coarse, self.fine = steps[0].coarse, steps[-1].fine

    def prolong(self, u_coarse):
        for step in self.steps:
            u_coarse = step.prolong(u_coarse)
        return u_coarse

    def restrict(self, f_fine):
        for step in reversed(self.steps):
            f_fine = step.restrict(f_fine)
        return f_fine

    def matrix(self):
        S = self.steps[0].matrix()
        for step in self.steps[1:]:
            S = step.prolong(S)
        return S

    def rows(self, fine_dofs):
        return self.steps[-1].rows(fine_dofs) @ Composed(self.steps[:-1]).matrix() if len(self.steps) > 1 \
            else self.steps[0].rows(fine_dofs)

    def galerkin(self, A):
        for step in reversed(self.steps):
            A = step.galerkin(A)
        return A


class RowsOf:
    """The rows `rows` (fine DOFs of level 0) of a transfer to level 0: the transfer to a finer
    level of a method that builds every level from level 0."""

    def __init__(self, transfer, rows: np.ndarray):
        self.transfer, self.rows_0 = transfer, np.asarray(rows)

    def prolong(self, u_coarse: np.ndarray) -> np.ndarray:
        return self.transfer.prolong(u_coarse)[self.rows_0]

    def restrict(self, f_fine: np.ndarray) -> np.ndarray:
        f_fine = np.asarray(f_fine, dtype=float)
        whole = np.zeros((self.transfer.K.n,) + f_fine.shape[1:])
        whole[self.rows_0] = f_fine
        return self.transfer.restrict(whole)

    def matrix(self) -> np.ndarray:
        return self.transfer.rows(self.rows_0)

    def rows(self, fine_dofs: np.ndarray) -> np.ndarray:
        return self.transfer.rows(self.rows_0[np.asarray(fine_dofs)])

    def galerkin(self, A: LevelOperator) -> LevelOperator:
        return dense_galerkin(self.matrix(), A)


class SparseTransfer:
    """P (a sparse LevelOperator on any backend) from level `coarse` to level `fine`: the transfer
    of every method that builds a level as P^T K^0 P (localized, smoothed)."""

    def __init__(self, P: LevelOperator, fine: int, coarse: int):
        self.P, self.fine, self.coarse = P, fine, coarse

    def prolong(self, u_coarse: np.ndarray) -> np.ndarray:
        return self.P @ np.asarray(u_coarse, dtype=float)

    def restrict(self, f_fine: np.ndarray) -> np.ndarray:
        return self.P.transpose_apply(f_fine)

    def matrix(self) -> np.ndarray:
        return self.P.to_dense()

    def rows(self, fine_dofs: np.ndarray) -> np.ndarray:
        return self.P.dense_rows(fine_dofs)

    def galerkin(self, A: LevelOperator) -> LevelOperator:
        return as_operator(A).galerkin(self.P)

    def cache_arrays(self) -> dict:
        P = self.P.array
        return {"P_data": P.data, "P_indices": P.indices, "P_indptr": P.indptr,
                "P_shape": np.asarray(P.shape, dtype=np.int64)}


def transfer_from_cache(arrays: dict, m: int) -> SparseTransfer:
    """The SparseTransfer of level m from its `cache_arrays`."""
    P = sp.csr_matrix((arrays["P_data"], arrays["P_indices"], arrays["P_indptr"]),
                      shape=tuple(int(s) for s in arrays["P_shape"]))
    return SparseTransfer(SparseOperator(P), 0, m)


def from_level_0(hierarchy, fine: int, coarse: int) -> SparseTransfer:
    """The transfer of a method that builds every level from level 0 (P = P^{0<-coarse}): P
    itself, or its rows at the nodes of level `fine`."""
    transfer = hierarchy[coarse].transfer
    if fine == 0:
        return transfer
    level0 = hierarchy.levels[0]
    return SparseTransfer(transfer.P.row_block(level0.dofs(hierarchy.levels[fine].nodes)), fine, coarse)


def dense_galerkin(S: np.ndarray, A: LevelOperator) -> LevelOperator:
    """S^T A S for a transfer kept as a dense S (exact, implicit; A any operator): the operator's
    own Galerkin product."""
    from peri_cg.linalg.operator import DenseOperator

    return as_operator(A).galerkin(DenseOperator(S))
