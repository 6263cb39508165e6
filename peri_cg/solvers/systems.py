"""The constrained system of one level as PETSc objects, chosen by the level's operator.

* `in_place_system`: a sparse level (MUMPS): the whole matrix with the constraints applied in
  place (zeroRowsColumns), block size and rigid-body near-nullspace kept;
* `reduced_system`: a dense level (LAPACK/ScaLAPACK): the free-free block, scaled to unit
  diagonal (Cholesky without pivoting then loses far less to round-off at high contrast);
* `matrix_free_system`: a matrix-free level (op @ x its only access): the free-free block as a
  PETSc shell Mat, solved by CG, preconditioned by a factored nearby level (`op.preconditioner`).

Each returns a `System`: A x = b, the default solver, and the map from x back to the level's u.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from peri_cg.errors import SingularBlock, SingularSystem
from peri_cg.linalg import petsc as pp
from peri_cg.linalg.dense import cholesky
from peri_cg.linalg.operator import LevelOperator, as_operator


@dataclasses.dataclass
class System:
    """A constrained system A x = b in PETSc, and the map from the solution x back to the level's u."""

    A: object
    b: object
    x: object
    solver: str                  # the default factor solver type
    full: Callable[[object], np.ndarray]
    P: object = None             # the matrix the preconditioner factors, when A is matrix-free
    ksp_type: str = "preonly"
    rtol: float = 1e-10


def in_place_system(op: LevelOperator, f, fixed, values, dof: int, comm, points) -> System:
    """The whole matrix with the constraints applied in place (block size kept, and the rigid-body
    near-nullspace attached for -solve_pc_type gamg and friends)."""
    from petsc4py import PETSc

    x_full = np.zeros(op.n)
    x_full[fixed] = values
    # Not flagged SPD: MUMPS then factors LDL^T (SYM=2), the variant that reports null pivots.
    A = op.to_petsc(comm, dof)
    b, x = pp.vector(A, f), pp.vector(A, x_full)
    try:
        lo, hi = A.getOwnershipRange()
        own = fixed[(fixed >= lo) & (fixed < hi)].astype(PETSc.IntType)
        # zeroRowsColumns needs a stored diagonal entry in every row it zeroes (a DOF without
        # stiffness, e.g. the transverse component of nodes on one line, may have none).
        A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
        for row in own[op.diagonal()[own] == 0]:
            A.setValue(row, row, 0.0, addv=PETSc.InsertMode.ADD_VALUES)
        A.assemble()
        A.zeroRowsColumns(own, diag=1.0, x=x, b=b)
        if points is not None:
            from peri_cg.model.assembly import rigid_body_modes

            with pp.destroying(pp.nullspace(rigid_body_modes(points, dof), A)) as modes:
                A.setNearNullSpace(modes)  # A keeps its own reference
    except BaseException:
        for obj in (A, b, x):
            obj.destroy()
        raise
    return System(A, b, x, op.factor_solver(comm), pp.gather_vector)


def reduced_system(op: LevelOperator, f, fixed, values, comm, scaling: bool, index: int) -> System:
    """The dense free-free block, scaled to unit diagonal unless `scaling` is False: Cholesky
    without pivoting then loses far less to round-off on high-contrast levels."""
    from petsc4py import PETSc

    free = np.setdiff1d(np.arange(op.n), fixed)
    scale = 1.0 / np.sqrt(op.diagonal()[free]) if scaling else np.ones(len(free))
    rhs = scale * (f[free] - op.block(free, fixed) @ values)
    K_ff = scale[:, None] * op.dense_block(free, free) * scale[None, :]
    # Dense Cholesky (LAPACK/ScaLAPACK) takes any positive pivot: look at the pivots first (an O(n^3)
    # pass of its own, like the solve), so that a mechanism or a piece held by a single bond is
    # refused rather than solved into round-off.
    try:
        cholesky(K_ff, "the constrained coarse matrix")
    except SingularBlock:
        raise singular(index, "null pivots in the dense Cholesky") from None
    K_ff = as_operator(K_ff)
    A = K_ff.to_petsc(comm)
    solver = K_ff.factor_solver(comm)
    if solver == "petsc":  # SEQDENSE factors with potrf only when flagged SPD (sytrf otherwise)
        A.setOption(PETSc.Mat.Option.SPD, True)
    b, x, full = _free_vectors(A, rhs, op.n, free, fixed, values, scale)
    return System(A, b, x, solver, full)


def matrix_free_system(op: LevelOperator, f, fixed, values, comm) -> System:
    """The free-free block of a matrix-free level (op @ x its only access) as a PETSc shell Mat,
    solved by CG; the preconditioner factors the free block of `op.preconditioner` (MUMPS)."""
    free = np.setdiff1d(np.arange(op.n), fixed)
    lifted = np.zeros(op.n)
    lifted[fixed] = values
    rhs = f[free] - (op @ lifted)[free]
    P = op.preconditioner.block(free, free).to_petsc(comm)
    A = FreeBlock(op, free).to_petsc(comm, P.getLocalSize()[0])  # laid out as P (distributed or not)
    b, x, full = _free_vectors(A, rhs, op.n, free, fixed, values, 1.0)
    return System(A, b, x, "mumps", full, P=P, ksp_type="cg", rtol=getattr(op, "rtol", 1e-10))


def _free_vectors(A, rhs, n: int, free, fixed, values, scale):
    """b (this rank's part of rhs) and x of A, and the map from x (free DOFs, times `scale`) to the
    level's whole u with the prescribed `values` at `fixed`."""
    b, x = A.createVecLeft(), A.createVecRight()
    lo, hi = b.getOwnershipRange()
    b.setArray(rhs[lo:hi])

    def full(x_vec):
        u = np.empty(n)
        u[fixed] = values
        u[free] = scale * pp.gather_vector(x_vec)
        return u

    return b, x, full


class FreeBlock:
    """y = (op @ [x; 0])_free: the free-free block of a matrix-free operator, as a PETSc shell."""

    def __init__(self, op: LevelOperator, free: np.ndarray):
        self.op, self.free = op, free

    def to_petsc(self, comm, local_rows: int | None = None):
        """The shell on `comm`: this rank's `local_rows` (default: its node range's) of the free DOFs."""
        from petsc4py import PETSc

        if local_rows is None:
            first, stop = pp.node_range(len(self.free), comm)
            local_rows = stop - first
        sizes = ((local_rows, len(self.free)), (local_rows, len(self.free)))
        A = PETSc.Mat().createPython(sizes, context=self, comm=comm)
        A.setUp()
        return A

    def mult(self, mat, x, y):
        full = np.zeros(self.op.n)
        full[self.free] = pp.gather_vector(x)
        lo, hi = y.getOwnershipRange()
        y.setArray((self.op @ full)[self.free][lo:hi])


def singular(index: int, detail: str) -> SingularSystem:
    return SingularSystem(f"level {index}: the constrained problem is singular ({detail}); likely cause: a "
                          f"zero-energy mechanism (a horizon below about 2 spacings, a part held by a single "
                          f"bond) or a piece held by no displacement condition")
