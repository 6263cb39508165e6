"""The level-operator type: one interface (linalg/operator_base.py) over scipy sparse and dense
numpy on one process (linalg/local.py) and distributed PETSc matrices (linalg/petsc_operator.py).

`as_operator` is the one place that looks at the storage type.
"""
from __future__ import annotations

import scipy.sparse as sp

from peri_cg.linalg.local import DenseOperator, SparseOperator
from peri_cg.linalg.operator_base import LevelOperator
from peri_cg.linalg.petsc_operator import PetscOperator, index_set

__all__ = ["DenseOperator", "LevelOperator", "PetscOperator", "SparseOperator", "as_operator", "index_set"]


def as_operator(K) -> LevelOperator:
    """Wrap a stiffness: an operator stays as it is, scipy sparse becomes CSR, a PETSc Mat is
    wrapped distributed, anything else is a dense ndarray. The one type dispatch of the package."""
    if isinstance(K, LevelOperator):
        return K
    if sp.issparse(K):
        return SparseOperator(K)
    if type(K).__module__.startswith("petsc4py"):
        return PetscOperator(K)
    return DenseOperator(K)
