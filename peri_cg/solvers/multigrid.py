"""The hierarchy as a multigrid preconditioner for level-0 solves: PETSc PCMG inside CG.

Method. A hierarchy's levels are nested node sets 0 (finest) > m1 > m2 > ... and its transfers
map a coarse level to a finer one. The localized method builds every level from level 0
directly, K^m = P_m^T K^0 P_m with P_m = P^{0<-m}; PCMG wants one interpolation between
consecutive levels. Between the chosen levels a < b we use

    P_{a<-b} = the rows of P^{0<-b} at the DOFs of level a's nodes        (a = 0: P^{0<-b} itself)

which is `hierarchy.transfer(b, a)`. For the exact method this *is* the exact transfer from b to a
(Schur complements nest: the energy-minimizing extension from b's nodes restricted to a's nodes is
the one computed on K^a), and it maps the rigid modes of level b onto those of level a exactly
(P^{0<-b} r = r), so every coarse space holds the rigid motions. The coarse operators are Galerkin,
A_b = P_{a<-b}^T A_a P_{a<-b} (PCMG's -pc_mg_galerkin both, MatPtAP): the V-cycle is then a
symmetric positive definite preconditioner whatever the quality of P, and with P = P^{0<-m}
(a two-level cycle, levels=[0, m]) A_1 is the hierarchy's own K^m. docs/multigrid.md compares the
choices.

Boundary conditions. Level 0 is the whole matrix with the constrained rows and columns replaced
by the identity (solvers/systems.py, as for the direct solves: block size and rigid near-nullspace
kept). Every interpolation is restricted to the free DOFs and carries the constrained ones by identity:

    P~ = D_a P D_b + sum_{c constrained on b} e_{a(c)} e_c^T        (D: 0 at constrained DOFs, 1 else)

so that every Galerkin operator is block diagonal: the identity on the constrained DOFs and the
free-free Galerkin block P_ff^T K_ff P_ff elsewhere (the coarse space of functions that vanish on
the constraints). The boundary nodes are on every level (coarsen(keep=problem.nodes_to_keep())).

Distribution. Each P~ is an MPIAIJ whose rows follow the node-range split of the finer level and
whose columns that of the coarser (petsc.node_range), block size = DOFs per node, from the rows
each rank holds of the hierarchy's transfer: one code for a replicated hierarchy (P in scipy on
every rank) and a distributed one (P an MPIAIJ), nothing gathered.

Options, all under the prefix (default "mg_"); defaults are set in code, the command line wins:
-mg_ksp_type cg, -mg_ksp_norm_type unpreconditioned (iterations count the true residual: the same
stopping test for every preconditioner), -mg_pc_mg_galerkin both, smoothers -mg_mg_levels_ksp_type
richardson -mg_mg_levels_pc_type sor (one symmetric SOR sweep, each rank's rows: symmetric, so the
V-cycle is; no eigenvalue estimate), coarse -mg_mg_coarse_pc_type cholesky with MUMPS. SOR's sweep
is local to each rank, so the iterations may change with the rank count; Chebyshev/Jacobi
(-mg_mg_levels_ksp_type chebyshev -mg_mg_levels_pc_type jacobi -mg_mg_levels_ksp_max_it 2, the
default before) is the same operator on any rank count, and was slower on every case of
docs/multigrid.md.
Every PETSc object is destroyed before return (petsc.destroying).
"""
from __future__ import annotations

import contextlib
import time
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from peri_cg.errors import InputError, SolverError
from peri_cg.linalg import petsc as pp
from peri_cg.linalg.operator import DenseOperator
from peri_cg.solvers.problem import Displacement, Problem, Solution, petsc_failure
from peri_cg.solvers.systems import in_place_system

KRYLOV_DEFAULTS = {"ksp_type": "cg", "ksp_norm_type": "unpreconditioned", "ksp_max_it": "1000"}
MG_DEFAULTS = {"pc_mg_galerkin": "both", "mg_levels_ksp_type": "richardson", "mg_levels_pc_type": "sor",
               "mg_levels_ksp_max_it": "1", "mg_coarse_ksp_type": "preonly", "mg_coarse_pc_type": "cholesky",
               "mg_coarse_pc_factor_mat_solver_type": "mumps"}


@contextlib.contextmanager
def option_defaults(prefix: str, defaults: dict):
    """Put ``-<prefix><key> value`` in the options database for the block, unless already set."""
    from petsc4py import PETSc

    opts, added = PETSc.Options(), []
    for key, value in defaults.items():
        if not opts.hasName(prefix + key):
            opts.setValue(prefix + key, value)
            added.append(prefix + key)
    try:
        yield
    finally:
        for name in added:
            opts.delValue(name)


def interpolation(hierarchy, problem: Problem, fine: int, coarse: int, comm):
    """P~ from level `coarse` to level `fine` as a PETSc AIJ on `comm` (see the module docstring):
    the free rows and columns of the hierarchy's transfer, the identity between the constrained
    DOFs of the two levels; rows by the node ranges of the finer level, columns by the coarser's.
    Each rank contributes the rows it holds of the transfer (`LevelOperator.local_entries`: its
    node range of a replicated P, its own rows of a distributed one); nothing is gathered."""
    transfer = hierarchy.transfer(coarse, fine)
    lf, lc = hierarchy.levels[fine], hierarchy.levels[coarse]
    P = transfer.P if hasattr(transfer, "P") else DenseOperator(transfer.matrix())
    rows, cols, data = _free_entries(*P.local_entries(comm, lf.dof), problem, lf, lc)
    if comm.getRank() == 0:  # the identity between constrained DOFs, once
        i_rows, i_cols = _constrained_identity(problem, lf, lc)
        rows, cols = np.concatenate([rows, i_rows]), np.concatenate([cols, i_cols])
        data = np.concatenate([data, np.ones(len(i_rows))])
    return pp.matrix_from_triplets(rows, cols, data, (lf.n_dofs, lc.n_dofs), lf.dof, comm)


def constrained_interpolation(hierarchy, problem: Problem, fine: int, coarse: int) -> sp.csr_matrix:
    """`interpolation` on one process, as scipy CSR (tests, figures)."""
    from petsc4py import PETSc

    with pp.destroying(interpolation(hierarchy, problem, fine, coarse, PETSc.COMM_SELF)) as M:
        return pp.gather_matrix(M)


def _free_entries(rows, cols, data, problem: Problem, lf, lc):
    """The nonzero entries (rows, cols, data) of an interpolation from level lc to level lf whose
    row and column are free DOFs (D_a P D_b of the module docstring)."""
    keep_f, keep_c = np.ones(lf.n_dofs, dtype=bool), np.ones(lc.n_dofs, dtype=bool)
    keep_f[problem.constraints(lf)[0]], keep_c[problem.constraints(lc)[0]] = False, False
    free = keep_f[rows] & keep_c[cols] & (data != 0)
    return rows[free], cols[free], data[free]


def _constrained_identity(problem: Problem, lf, lc):
    """(rows, cols) of the identity between the constrained DOFs of level lc and the same DOFs of lf."""
    fixed_c = problem.constraints(lc)[0]
    return lc.dof * lf.local(lc.nodes[fixed_c // lc.dof]) + fixed_c % lc.dof, fixed_c


def operator_complexity(pc) -> float:
    """Sum of the nonzeros of every level's operator over those of the finest (PCMG or GAMG)."""
    from petsc4py import PETSc

    n = pc.getMGLevels()
    nnz = [pc.getMGSmoother(l).getOperators()[0].getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"]
           for l in range(n)]
    return float(sum(nnz) / nnz[-1])


def forces(level, problem: Problem, u: np.ndarray, f: np.ndarray) -> dict[str, np.ndarray]:
    """The force each condition applies to the body (reactions of displacement sets)."""
    residual = (level.operator @ u - f).reshape(-1, level.dof)
    out = {}
    for c in problem.conditions:
        total = residual if isinstance(c, Displacement) else f.reshape(-1, level.dof)
        out[c.name] = total[level.local(np.atleast_1d(c.nodes))].sum(axis=0)
    return out


def krylov_solve(level, problem: Problem, comm, prefix: str, configure: Callable, rtol: float = 1e-10,
                 defaults: dict | None = None) -> tuple[Solution, dict]:
    """CG on the constrained level-0 system with the PC that `configure(ksp, A, owned)` sets up.

    `configure` appends the PETSc objects it makes to `owned` (destroyed at the end, also after an
    error); `defaults` are more option defaults; options under `prefix` win over both. Returns
    the Solution and stats: iterations, setup_seconds (configure + KSPSetUp), solve_seconds,
    ksp_type, pc_type, reason, relative_residual (true, unpreconditioned).
    """
    from petsc4py import PETSc

    t0 = time.perf_counter()
    problem.check_supported(level)
    f = problem.load(level)
    fixed, values = problem.constraints(level)
    points = None if problem.points0 is None else problem.points0[level.nodes]
    system = in_place_system(level.operator, f, fixed, values, level.dof, comm, points)
    owned: list = []
    settings = dict(KRYLOV_DEFAULTS, **(defaults or {}))
    with pp.destroying(system.A, system.b, system.x), option_defaults(prefix, settings):
        ksp = PETSc.KSP().create(comm)
        try:
            ksp.setOptionsPrefix(prefix)
            ksp.setOperators(system.A)
            ksp.setTolerances(rtol=rtol, atol=0.0)
            t_setup = time.perf_counter()
            try:
                configure(ksp, system.A, owned)
                ksp.setFromOptions()
                ksp.setUp()
            except PETSc.Error as error:
                raise petsc_failure(level.index, "the preconditioner set-up failed", prefix, error) from None
            setup = time.perf_counter() - t_setup
            x0 = system.x.duplicate()
            system.x.copy(x0)  # the constrained values, zero elsewhere: the initial guess
            owned.append(x0)
            ksp.setInitialGuessNonzero(True)
            t_solve = time.perf_counter()
            ksp.solve(system.b, system.x)
            solve_s = time.perf_counter() - t_solve
            reason = ksp.getConvergedReason()
            if reason < 0:
                raise SolverError(f"level {level.index}: CG did not converge (reason {reason}) after "
                                  f"{ksp.getIterationNumber()} iterations (options prefix -{prefix})")
            with pp.destroying(system.b.duplicate()) as r:
                system.A.mult(system.x, r)
                r.aypx(-1.0, system.b)
                relative = r.norm() / system.b.norm()
            stats = {"iterations": ksp.getIterationNumber(), "setup_seconds": setup, "solve_seconds": solve_s,
                     "ksp_type": ksp.getType(), "pc_type": ksp.getPC().getType(), "reason": reason,
                     "relative_residual": float(relative)}
            if stats["pc_type"] in ("mg", "gamg"):
                stats["operator_complexity"] = operator_complexity(ksp.getPC())
                stats["smoother"] = ksp.getPC().getMGSmoother(ksp.getPC().getMGLevels() - 1).getType()
            u = system.full(system.x)
        finally:
            ksp.destroy()
            for obj in reversed(owned):
                obj.destroy()
    solution = Solution(level.index, u.reshape(level.n_nodes, level.dof), forces(level, problem, u, f),
                        time.perf_counter() - t0, stats["iterations"])
    return solution, stats


def mg_levels(hierarchy, levels: Sequence[int] | None) -> list[int]:
    """The hierarchy levels the V-cycle visits, finest first (default: all); must start at 0."""
    chosen = list(range(len(hierarchy))) if levels is None else sorted(set(int(m) for m in levels))
    if not chosen or chosen[0] != 0 or chosen[-1] >= len(hierarchy) or len(chosen) < 2:
        raise InputError(f"multigrid levels must include 0 and one coarser level of the {len(hierarchy)}-level "
                         f"hierarchy, got {levels!r}")
    return chosen


def solve_multigrid(hierarchy, problem: Problem, comm, prefix: str = "mg_", levels: Sequence[int] | None = None,
                    rtol: float = 1e-10) -> tuple[Solution, dict]:
    """K^0 u = f with CG preconditioned by a PCMG V-cycle over the hierarchy's `levels`.

    `levels` lists hierarchy levels, 0 first (default: all; [0, m] is a two-level cycle with the
    coarse space of P^{0<-m}). Returns (Solution on level 0, stats): iterations, setup_seconds
    (interpolations, Galerkin products, smoother set-up, coarse factorization; not the hierarchy's
    own build, in `hierarchy[m].seconds`), solve_seconds, operator_complexity, relative_residual.
    """
    chosen = mg_levels(hierarchy, levels)
    for m in chosen:
        hierarchy[m]  # build before the clock starts (the hierarchy's own time)
    two_level = len(chosen) == 2 and hierarchy[chosen[-1]].operator.stored

    def configure(ksp, A, owned):
        pc = ksp.getPC()
        pc.setType("mg")
        pc.setMGLevels(len(chosen))
        coarse_to_fine = chosen[::-1]  # PETSc numbers its levels from the coarsest (0)
        for l in range(1, len(chosen)):
            owned.append(interpolation(hierarchy, problem, coarse_to_fine[l], coarse_to_fine[l - 1], comm))
            pc.setMGInterpolation(l, owned[-1])  # the PC keeps its own reference
        if two_level:
            use_coarse_operator(pc, A, hierarchy[chosen[-1]], problem, comm, owned)

    solution, stats = krylov_solve(hierarchy[0], problem, comm, prefix, configure, rtol,
                                   {"pc_type": "mg", **MG_DEFAULTS, **({"pc_mg_galerkin": "none"} if two_level else {})})
    stats["levels"] = chosen
    return solution, stats


def use_coarse_operator(pc, A, coarse, problem: Problem, comm, owned: list) -> None:
    """A two-level cycle's coarse operator: the level's stored K^m, its constrained rows and
    columns replaced by the identity, instead of PETSc's Galerkin product. The two are the same:
    P^{0<-m} has identity rows at the retained DOFs, constrained ones included, so
    P~^T A P~ = K^m there and the identity at the constraints; MatPtAP is skipped (on 2 ranks its
    product data were most of the distributed solve's memory). The finest level's smoother gets
    the constrained K^0 `A`, which PCMG would otherwise take from the Galerkin set-up."""
    fixed = problem.constraints(coarse)[0]
    free = np.ones(coarse.n_dofs, dtype=bool)
    free[fixed] = False
    rows, cols, data = coarse.operator.local_entries(comm, coarse.dof)
    inside = free[rows] & free[cols]  # the constrained couplings dropped, not stored as zeros
    first, stop = (b * coarse.dof for b in pp.node_range(coarse.n_nodes, comm))
    mine = fixed[(fixed >= first) & (fixed < stop)]
    local = sp.csr_matrix((np.concatenate([data[inside], np.ones(len(mine))]),
                           (np.concatenate([rows[inside], mine]) - first, np.concatenate([cols[inside], mine]))),
                          shape=(stop - first, coarse.n_dofs))
    Am = pp.matrix_from_rows(local, coarse.n_dofs, coarse.dof, comm)
    owned.append(Am)
    pc.getMGCoarseSolve().setOperators(Am)
    pc.getMGSmoother(1).setOperators(A)
