"""Static boundary value problems on any level of a hierarchy, solved with PETSc KSP.

Boundary conditions are defined once on level-0 node sets and applied at whatever level is
solved; their nodes must survive every level (pass `Problem.nodes_to_keep()` to `coarsen`).

* `Displacement(name, nodes, values)`: prescribed components (None leaves one free).
* `Force(name, nodes, total=...)`: a total force spread over the set by level-0 volume, or
  `Force(name, nodes, density=...)`: a body-force density b (force per volume).

The discrete equilibrium is K u = f with f_i = V_i b_i (level-0 volumes): the load vector is the
same at every level, so the forces on retained nodes are invariant. The force that a boundary
condition applies to the body is its reaction sum_{i in set} (K u - f)_i for a displacement
set (a bar stretched at its right end reports a positive x-force there) and the applied total
for a force set.

The level's operator chooses the direct solver (`LevelOperator.factor_solver`), and with it how
the constraints are posed:

* MUMPS (sparse K, level 0): the whole AIJ with the constrained rows and columns replaced by the
  identity in place (block size kept, rigid-body near-nullspace attached for -pc_type gamg);
  MUMPS's LDL^T finds null pivots itself.
* LAPACK (one rank) / ScaLAPACK (several) on a dense K: the free-free block K_ff u_f = f_f -
  K_fc u_c, scaled symmetrically to unit diagonal (D^-1/2 K_ff D^-1/2; `scaling=False` keeps
  K_ff as it is). Dense Cholesky takes any positive pivot, so the pivots are checked first.

Options: the KSP of level m reads the prefix "solve_l<m>_" first, then the shared "solve_"
(`petsc.options_inherited`), then the defaults (preonly + Cholesky): -solve_l2_ksp_type cg
changes level 2 only, -solve_ksp_type cg every level. Failures are one-line errors: a refused
problem (a free DOF without stiffness, null pivots, a loose piece) is `SingularSystem`; a PETSc
set-up error, a diverged KSP or a failed MUMPS factorization is `SolverError` naming the level,
the options prefix and PETSc's reason. Under MPI each rank owns a contiguous block of nodes
(petsc.node_range); every rank gets the whole solution back.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from typing import Sequence

import numpy as np

from peri_cg.coarsening.hierarchy import Level
from peri_cg.errors import InputError, SingularSystem, SolverError
from peri_cg.linalg import petsc as pp
from peri_cg.linalg.mumps import WORKSPACE_ERRORS, WORKSPACE_RETRIES, check_mumps, mumps_factor
from peri_cg.model import pieces
from peri_cg.solvers import support
from peri_cg.solvers.systems import System, in_place_system, matrix_free_system, reduced_system, singular

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Displacement:
    name: str
    nodes: np.ndarray
    values: Sequence[float | None]


@dataclasses.dataclass(frozen=True)
class Force:
    name: str
    nodes: np.ndarray
    total: Sequence[float] | None = None
    density: Sequence[float] | None = None

    def __post_init__(self):
        if (self.total is None) == (self.density is None):
            raise InputError(f"Force {self.name!r}: give exactly one of total or density")


@dataclasses.dataclass(frozen=True)
class Problem:
    """A set of boundary conditions on level-0 nodes (volumes are level-0 volumes).

    With the level-0 `points0`, `solve` first checks that the displacement conditions hold every
    piece of the body (a piece cut loose by a crack and held by none makes the constrained
    problem singular) and refuses with the piece's nodes otherwise.
    """

    conditions: Sequence[Displacement | Force]
    volumes0: np.ndarray
    dof: int
    points0: np.ndarray | None = None

    def __post_init__(self):
        names = [c.name for c in self.conditions]
        if len(set(names)) != len(names):
            twice = next(name for name in names if names.count(name) > 1)
            raise InputError(f"boundary condition names must be unique, got {names}: {twice!r} names two conditions "
                             f"(a scene names each by its region, and reports its force under that name); give each "
                             f"[[boundary]] entry its own region: regions may overlap, so define a second [[region]] "
                             f"with the same shape")
        for c in self.conditions:
            if len(np.atleast_1d(c.nodes)) == 0:
                raise InputError(f"boundary condition {c.name!r} selects no node")
            vec = c.values if isinstance(c, Displacement) else (c.total if c.total is not None else c.density)
            if len(vec) != self.dof:
                raise InputError(f"boundary condition {c.name!r} has {len(vec)} components; the body has "
                                 f"{self.dof} DOFs per node")
        prescribed = [c for c in self.conditions if isinstance(c, Displacement) and any(v is not None for v in c.values)]
        if self.conditions and not prescribed:
            raise InputError("no displacement condition prescribes a component: with loads alone the body's rigid "
                             "motions (translations, rotations; a uniform shift of a scalar field) are free, so K u = f "
                             "has no unique solution; add a displacement condition on a region (e.g. clamp one end)")

    def check_supported(self, level: Level) -> None:
        """InputError if some piece of this level is not held by the displacement conditions."""
        if self.points0 is None:
            return
        # Pieces are those of level 0 (a Schur complement couples no two pieces); the graph of a dense
        # coarse K would cost O(n^2) to rebuild.
        labels = level.pieces if level.pieces is not None else pieces.components(level.operator, level.dof)[1]
        self.check_held(labels, level.nodes, self.constraints(level)[0], f"level {level.index}")

    def check_level_0(self, labels: np.ndarray) -> None:
        """`check_supported` on level 0 from its pieces (a label per node, e.g. of the bond graph,
        pieces.from_pairs), before any stiffness is assembled: what `peri-cg check` can tell."""
        if self.points0 is not None and self.conditions:
            self.check_held(labels, np.arange(len(labels)), self._constraints(lambda nodes: nodes)[0], "level 0")

    def check_held(self, labels: np.ndarray, nodes: np.ndarray, fixed: np.ndarray, where: str) -> None:
        """support.check_held with this problem's points and DOFs per node."""
        support.check_held(labels, self.points0[nodes], nodes, self.dof, fixed, where)

    def nodes_to_keep(self) -> np.ndarray:
        return np.unique(np.concatenate([np.atleast_1d(c.nodes) for c in self.conditions]))

    def load(self, level: Level) -> np.ndarray:
        """Load vector f of the level (n_dofs,)."""
        f = np.zeros((level.n_nodes, self.dof))
        for c in self.conditions:
            if isinstance(c, Force):
                nodes = np.atleast_1d(c.nodes)
                v = self.volumes0[nodes]
                b = np.asarray(c.total, float) / v.sum() if c.total is not None else np.asarray(c.density, float)
                np.add.at(f, level.local(nodes), v[:, None] * b[None, :])
        return f.ravel()

    def constraints(self, level: Level) -> tuple[np.ndarray, np.ndarray]:
        """(constrained DOFs, their values) of the level."""
        return self._constraints(level.local)

    def _constraints(self, local_of) -> tuple[np.ndarray, np.ndarray]:
        """`constraints` with `local_of(level-0 nodes)` their positions on the level."""
        dofs, values = [], []
        for c in self.conditions:
            if isinstance(c, Displacement):
                local = local_of(np.atleast_1d(c.nodes))
                for a, value in enumerate(c.values):
                    if value is not None:
                        dofs.append(self.dof * local + a)
                        values.append(np.full(len(local), float(value)))
        if not dofs:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        dofs, values = np.concatenate(dofs), np.concatenate(values)
        order = np.argsort(dofs, kind="stable")
        dofs, values = dofs[order], values[order]
        first = np.ones(len(dofs), dtype=bool)
        first[1:] = dofs[1:] != dofs[:-1]
        clash = ~first & (values != np.roll(values, 1))
        if clash.any():
            raise InputError(f"two displacement conditions prescribe different values at DOF {dofs[clash][0]}")
        return dofs[first], values[first]


@dataclasses.dataclass
class Solution:
    level: int
    u: np.ndarray                # (n_m, dof)
    forces: dict[str, np.ndarray]  # per condition: the force it applies to the body
    seconds: float
    iterations: int
    factor_seconds: float = 0.0    # of `seconds`: the factorization (or the preconditioner's set-up)
    load_seconds: float = 0.0      # of `seconds`: the solve of the load with it, refinement included
    factor_entries: int = 0        # entries of the factors (MUMPS INFOG(29); dense: n (n + 1) / 2)


def _check_stiffness(level: Level, fixed: np.ndarray) -> None:
    """SingularSystem if a free DOF has no stiffness (diagonal of K^m not positive)."""
    free = np.ones(level.n_dofs, dtype=bool)
    free[fixed] = False
    weak = np.flatnonzero(free & ~(level.operator.diagonal() > 0))
    if len(weak):
        nodes = np.unique(level.nodes[weak // level.dof])
        raise SingularSystem(f"level {level.index}: {len(weak)} free DOFs have no stiffness (diagonal of K not "
                             f"positive; components {np.unique(weak % level.dof).tolist()} of nodes "
                             f"{nodes[:12].tolist()}{' ...' if len(nodes) > 12 else ''}); likely cause: no bond "
                             f"along those directions (a body of two nodes, nodes on one line in 2D); fix: "
                             f"prescribe those components with a Displacement condition, or widen the body")


def petsc_failure(level: int, what: str, prefix: str, error) -> SolverError:
    """A PETSc.Error as a one-line SolverError: the level, what failed, the options prefix, and
    PETSc's own messages (most specific first, without its call stack) and error code."""
    lines = [line for line in getattr(error, "_traceback_", []) if "() at " not in line]
    return SolverError(f"level {level}: {what} (options prefix -{prefix}): {'; '.join(reversed(lines))} "
                       f"(PETSc error {getattr(error, 'ierr', '?')})")


def _reason_name(reason: int) -> str:
    from petsc4py import PETSc

    names = {value: name for name, value in vars(PETSc.KSP.ConvergedReason).items() if name.isupper()}
    names[-3] = "DIVERGED_ITS"  # petsc4py's DIVERGED_MAX_IT, under the name -ksp_converged_reason prints
    return names.get(reason, str(reason))


_ZERO_PIVOT = 71  # PETSC_ERR_MAT_LU_ZRPVT / PETSC_ERR_MAT_CH_ZRPVT


def _configure(ksp, system: System, index: int, prefix: str):
    """Preonly + Cholesky with the system's solver; options under `prefix` win. Returns the MUMPS
    factor (null-pivot detection on; the caller destroys it) or None for another PC."""
    from petsc4py import PETSc

    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(system.A, system.P if system.P is not None else system.A)
    ksp.setType(system.ksp_type)
    if system.ksp_type != "preonly":
        ksp.setTolerances(rtol=system.rtol, atol=0.0, max_it=1000)
    pc = ksp.getPC()
    pc.setType("cholesky")
    pc.setFactorSolverType(system.solver)
    try:
        ksp.setFromOptions()
        if pc.getType() in ("cholesky", "lu") and pc.getFactorSolverType() == "mumps":
            return mumps_factor(pc, prefix)
    except PETSc.Error as error:
        raise petsc_failure(index, "PETSc could not set up the solve", prefix, error) from None
    return None


def _factor(ksp, factor, index: int, prefix: str) -> None:
    """ksp.setUp (the factorization), with MUMPS's INFOG(1)/INFOG(2) and null pivots checked:
    MUMPS marks a failed factor rather than raising."""
    from petsc4py import PETSc

    failure = None
    try:
        ksp.setUp()
    except PETSc.Error as error:
        failure = error
    if factor is not None:
        check_mumps(factor, f"K of level {index}", prefix, lambda text: singular(index, text))
    if failure is not None and failure.ierr == _ZERO_PIVOT:
        raise singular(index, "the factorization found a zero pivot") from None
    if failure is not None:
        raise petsc_failure(index, "the factorization failed", prefix, failure) from None


def _run(ksp, b, x, index: int, prefix: str) -> None:
    """ksp.solve, with PETSc errors and a diverged KSP as SolverError."""
    from petsc4py import PETSc

    try:
        ksp.solve(b, x)
    except PETSc.Error as error:
        raise petsc_failure(index, "the solve failed", prefix, error) from None
    reason = ksp.getConvergedReason()
    if reason < 0:
        raise SolverError(f"level {index}: the solve did not converge: {_reason_name(reason)} after "
                          f"{ksp.getIterationNumber()} iterations (options prefix -{prefix})")


def _system_residual(op, f: np.ndarray, fixed: np.ndarray, system: System, reduced: bool):
    """The residual b - A x of the system, formed from the level's u = system.full(x) as f - K u
    with K u in extended precision (`LevelOperator.extended_product`), zero at the constrained DOFs.

    A working-precision residual carries round-off eps |K| |u| per row, as large as the residual of
    the solve itself, so refinement with it stops where the factorization left u: 1- and 2-process
    MUMPS factorizations of the 1D bar gave u 8e-13 apart and clamp reactions 1.2e-12 apart. With
    this one, refinement converges to the solution of the stored K whatever the factorization.
    The system space is the level's DOFs (in place) or, `reduced`, the free DOFs scaled by `scale`
    (A = S K_ff S, x = S^-1 u_f, so b - A x = S (f - K u)_f); `full` is u_free = scale * x, so
    full(1) gives the scale."""
    free = np.setdiff1d(np.arange(op.n), fixed)
    scale = None
    if reduced:
        with pp.destroying(system.x.duplicate()) as ones:
            ones.set(1.0)
            scale = system.full(ones)[free]

    def residual(x, out) -> None:
        r = np.asarray(f - op.extended_product(system.full(x)), dtype=float)
        if reduced:
            r = scale * r[free]
        else:
            r[fixed] = 0.0
        lo, hi = out.getOwnershipRange()
        out.setArray(r[lo:hi])

    return residual


def _ksp_solve(system: System, index: int, prefix: str, comm, refinement_steps: int,
               residual=None) -> tuple[np.ndarray, int, dict]:
    """(u of the level, KSP iterations, the work: `factor_seconds`, `load_seconds`,
    `factor_entries`) of the PETSc system, then `refinement_steps` of iterative
    refinement x += A^-1 (b - A x) reusing a direct factorization (skipped with an iterative
    -solve_ksp_type, where it would be a second full solve). `residual(x, out)` writes b - A x
    into `out` (default: A.mult in working precision)."""
    from petsc4py import PETSc

    for workspace in WORKSPACE_RETRIES:
        with pp.destroying(PETSc.KSP().create(comm)) as ksp, \
                pp.destroying(_configure(ksp, system, index, prefix)) as factor:
            if workspace is not None and factor is not None:
                factor.setMumpsIcntl(14, workspace)
            t0 = time.perf_counter()
            try:
                _factor(ksp, factor, index, prefix)
            except SolverError:
                if (factor is None or factor.getMumpsInfog(1) not in WORKSPACE_ERRORS
                        or workspace == WORKSPACE_RETRIES[-1]):
                    raise
                log.info("level %d: MUMPS workspace too small (INFOG(1) = %d); factoring again with ICNTL(14) = %d",
                         index, factor.getMumpsInfog(1), WORKSPACE_RETRIES[WORKSPACE_RETRIES.index(workspace) + 1])
                continue
            t1 = time.perf_counter()
            _run(ksp, system.b, system.x, index, prefix)
            iterations = ksp.getIterationNumber()
            if ksp.getType() == "preonly" and refinement_steps > 0:
                with pp.destroying(system.b.duplicate(), system.x.duplicate()) as (r, correction):
                    for _ in range(refinement_steps):
                        if residual is None:
                            system.A.mult(system.x, r)
                            r.aypx(-1.0, system.b)
                        else:
                            residual(system.x, r)
                        _run(ksp, r, correction, index, prefix)
                        system.x.axpy(1.0, correction)
            return system.full(system.x), iterations, {"factor_seconds": t1 - t0, "load_seconds": time.perf_counter() - t1,
                                                       "factor_entries": factor_entries(factor, system.A)
                                                       if ksp.getType() == "preonly" else 0}


def factor_entries(factor, A) -> int:
    """Entries of a factorization: MUMPS's INFOG(29) (negative: millions, summed over the
    processes), or n (n + 1) / 2 for a dense Cholesky of the n x n system."""
    if factor is not None:
        count = int(factor.getMumpsInfog(29))
        return count if count >= 0 else -count * 10**6
    n = A.getSize()[0]
    return n * (n + 1) // 2


# MUMPS's estimate of its workspace can fall short when pivots are delayed (null-pivot detection,
# several processes: INFOG(1) = -9 on 3 oversubscribed ranks for heat_crack_2d's level 0, measured);
# the factorization is then repeated with ICNTL(14), MUMPS's extra workspace in percent (default 20):
# linalg/mumps.py's WORKSPACE_ERRORS and WORKSPACE_RETRIES, which its Schur complements use too.


def solve(level: Level, problem: Problem, comm, prefix: str = "solve_", refinement_steps: int = 1,
          scaling: bool = True) -> Solution:
    """Solve K^m u = f with the problem's constraints on one level, distributed over `comm`.

    The system and its direct solver follow the level's operator (see the module docstring);
    `scaling=False` solves a dense level's free-free block without the unit-diagonal scaling. The
    KSP reads options under f"{prefix}l{m}_", then `prefix`. `refinement_steps` of iterative
    refinement follow the solve, with the residual f - K u accumulated in extended precision
    (`_system_residual`; in working precision it cut the level-0 vs level-1 difference of a
    load-driven solve on the composite bar from 2.5e-11 to 4.7e-12). The reactions are sums of
    K u - f over each displacement set, formed the same way: a clamped end's reaction is a sum of
    terms that cancel (on the 1D bar, 1- and 2-process runs gave 1000 N to 1.2e-12 in working
    precision, 1e-15 apart with both).
    """
    t0 = time.perf_counter()
    problem.check_supported(level)
    op = level.operator
    f = problem.load(level)
    fixed, values = problem.constraints(level)
    _check_stiffness(level, fixed)
    kind = op.factor_solver(comm)
    try:  # null pivots (in the dense pivot check or the factorization): their cause, contrast or mechanism
        if kind == "mumps":  # a sparse factorization: the constraints stay in place
            points = None if problem.points0 is None else problem.points0[level.nodes]
            system = in_place_system(op, f, fixed, values, level.dof, comm, points)
        elif kind == "iterative":  # matrix-free: CG, preconditioned by a factored nearby level
            system = matrix_free_system(op, f, fixed, values, comm)
        else:
            system = reduced_system(op, f, fixed, values, comm, scaling, level.index)
        specific = f"{prefix}l{level.index}_"
        with pp.destroying(system.A, system.b, system.x, system.P), pp.options_inherited(prefix, specific):
            refine = _system_residual(op, f, fixed, system, kind != "mumps") if system.ksp_type == "preonly" else None
            u, iterations, work = _ksp_solve(system, level.index, specific, comm, refinement_steps, refine)
    except SingularSystem as error:
        raise support.contrast_cause(error, op.diagonal(), fixed) from None
    residual = op.extended_product(u) - f
    forces = {}
    for c in problem.conditions:
        local = level.local(np.atleast_1d(c.nodes))
        total = residual if isinstance(c, Displacement) else f
        forces[c.name] = np.asarray(total.reshape(-1, level.dof)[local].sum(axis=0), dtype=float)
    return Solution(level.index, u.reshape(level.n_nodes, level.dof), forces, time.perf_counter() - t0, iterations,
                    **work)
