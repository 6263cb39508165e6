"""Newton's method for geometrically nonlinear peridynamics (docs/nonlinear.md), at level 0 or
with every Newton step solved on a re-coarsened tangent.

The equilibrium F(u) = f (model/nonlinear.py's internal force, the Problem's load vector) is
reached in `steps` load steps: at step j the prescribed displacements and the loads are j/steps
of the Problem's. Each Newton iteration solves the tangent system

    T(u) du = -R,   R = F(u) - f,   du = (prescribed value - u) at the constrained DOFs

(the first iteration of a step carries the increment of the prescribed values: a linear
predictor), optionally backtracks along du (`line_search`: Armijo on the potential E(u) - f . u),
and stops when the residual at the free DOFs is at most `tolerance` times the larger of the
reactions' norm (R at the constrained DOFs) and the load's.

`levels = 0` solves each step with a MUMPS factorization of T_ff. `levels = m > 0` re-coarsens
the tangent at every iteration with the exact method (Silling's condensation, coarsening.coarsen
with `keep` = the Problem's nodes): K^m = T_cc - T_cf T_ff^-1 T_fc on the retained DOFs c, the
coarse right-hand side S^T b (the residual on the condensed DOFs moved to the retained ones,
`ExactTransfer.restrict`), the coarse correction on level m, refined to level 0 as
du = S du_c + [0; T_ff^-1 b_f]. For the exact method this is the level-0 Newton step (to
round-off), so both runs take the same iterates; the refinement's particular part T_ff^-1 b_f is
what the residual at the floating DOFs needs (a Newton residual, unlike a load, lives everywhere).
Every iteration records the time of its assembly, re-coarsening, solve and refinement.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from peri_cg.coarsening.hierarchy import Level, coarsen
from peri_cg.errors import InputError, NumericalError
from peri_cg.linalg.operator import as_operator
from peri_cg.model import nonlinear
from peri_cg.solvers.problem import Displacement, Problem


@dataclasses.dataclass(frozen=True)
class Iteration:
    """One Newton iteration: its step and number, the relative residual before it, the step
    length taken, and seconds: assembly (F and T, the bond state at the new iterate and any line
    search's trials), re-coarsening (level m's Schur complement and the factor of T_ff the
    refinement uses; 0 at level 0), the solve (level 0: the factorization of T_ff and its solve;
    level m: the dense coarse solve) and the transfer (level m: the restriction S^T b and the
    refinement S du_c + [0; T_ff^-1 b_f])."""

    step: int
    iteration: int
    residual: float
    alpha: float
    assemble_seconds: float
    coarsen_seconds: float
    solve_seconds: float
    refine_seconds: float


@dataclasses.dataclass
class NewtonResult:
    u: np.ndarray                        # (N, dof) the last converged state (of the last step tried)
    load_factors: list[float]            # of the converged steps
    forces: list[dict[str, np.ndarray]]  # per converged step: the force each displacement set applies
    iterations: list[Iteration]
    residuals: list[float]               # per converged step: the final relative residual
    complete: bool                       # every step converged within max_iterations
    levels: int = 0
    displacements: list[np.ndarray] = dataclasses.field(default_factory=list)  # (N, dof) per converged step

    def iterations_of(self, step: int) -> list[Iteration]:
        return [it for it in self.iterations if it.step == step]


def _step_level0(T, b: np.ndarray, fixed: np.ndarray, delta: np.ndarray, prefix: str) -> tuple[np.ndarray, dict]:
    t0 = time.perf_counter()
    op = as_operator(T)
    free = np.setdiff1d(np.arange(op.n), fixed)
    du = np.zeros(op.n)
    du[fixed] = delta
    with op.block(free, free).factor(prefix) as factor:
        du[free] = factor.solve(b[free] - op.block(free, fixed) @ delta)
    return du, {"solve_seconds": time.perf_counter() - t0}


def _step_coarse(body, T, b: np.ndarray, problem: Problem, fixed: np.ndarray, delta: np.ndarray, levels: int,
                 options: dict, prefix: str) -> tuple[np.ndarray, dict]:
    """The Newton step on level `levels` of the exact hierarchy of the tangent T, refined to level 0."""
    t0 = time.perf_counter()
    with coarsen(body, T, problem.dof, levels, keep=problem.nodes_to_keep(), method="exact", build=[levels],
                 **options) as hierarchy:
        level = hierarchy[levels]
        transfer = hierarchy.transfer(levels, 0)
        transfer.factor  # T_ff of the refinement, factored once: part of the re-coarsening
        t1 = time.perf_counter()
        b_c = transfer.restrict(b)                        # S^T b
        t2 = time.perf_counter()
        fixed_c, _ = problem.constraints(level)
        delta_c = np.zeros(level.n_dofs)
        delta_c[fixed_c] = delta[np.searchsorted(fixed, transfer.kept[fixed_c])]   # kept: level-0 DOFs of level m
        free_c = np.setdiff1d(np.arange(level.n_dofs), fixed_c)
        op = level.operator
        du_c = delta_c.copy()
        with op.block(free_c, free_c).factor(prefix) as factor:
            du_c[free_c] = factor.solve(b_c[free_c] - op.block(free_c, fixed_c) @ delta_c[fixed_c])
        t3 = time.perf_counter()
        du = transfer.prolong(du_c)
        du[transfer.free] += transfer.factor.solve(b[transfer.free])
        t4 = time.perf_counter()
    return du, {"coarsen_seconds": t1 - t0, "solve_seconds": t3 - t2, "refine_seconds": (t2 - t1) + (t4 - t3)}


def newton(body, bonds, materials, problem: Problem, steps: int = 5, tolerance: float = 1e-10,
           max_iterations: int = 25, line_search: bool = False, levels: int = 0, mixing: str = "harmonic",
           prefix: str = "newton_", **options) -> NewtonResult:
    """Solve F(u) = f with the Problem's conditions in `steps` load steps (see the module docstring).

    `levels = m > 0`: each Newton step on the exact level m of the re-coarsened tangent (`options`
    go to the exact method, e.g. schur_from). Needs an initialized petsc4py (MUMPS). A step that
    does not converge in `max_iterations` ends the run: the result keeps the converged steps and
    says `complete = False`.
    """
    for name, value, low in (("steps", steps, 1), ("max_iterations", max_iterations, 1), ("levels", levels, 0)):
        if not isinstance(value, (int, np.integer)) or value < low:
            raise InputError(f"newton: {name} must be an integer >= {low}, got {value!r}", field=name)
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise InputError(f"newton: tolerance must be a positive number, got {tolerance!r}", field="tolerance")
    if problem.dof != body.dim:
        raise InputError(f"newton: the problem has {problem.dof} DOFs per node, a {body.dim}D solid needs {body.dim}")
    n, d = body.n_nodes, body.dim
    level0 = Level(0, np.arange(n), body.volumes, None, d)
    fixed, values = problem.constraints(level0)
    free = np.setdiff1d(np.arange(n * d), fixed)
    load = problem.load(level0)
    u = np.zeros(n * d)
    result = NewtonResult(u.reshape(n, d).copy(), [], [], [], [], True, levels)
    for step in range(1, steps + 1):
        load_factor = step / steps
        target, f = load_factor * values, load_factor * load
        trial = u.copy()
        state = nonlinear.deformed(body, bonds, materials, trial, mixing)
        for iteration in range(max_iterations + 1):
            t0 = time.perf_counter()
            R = state.internal_force() - f
            scale = max(np.linalg.norm(R[fixed]), np.linalg.norm(f))
            norm = np.linalg.norm(R[free])
            relative = norm / scale if scale > 0 else (0.0 if norm == 0 else np.inf)
            delta = target - trial[fixed]
            if relative <= tolerance and not delta.any():
                break
            if iteration == max_iterations:
                result.complete = False
                return result
            T = state.tangent()
            assemble = time.perf_counter() - t0
            b = -R
            if levels == 0:
                du, seconds = _step_level0(T, b, fixed, delta, prefix)
            else:
                du, seconds = _step_coarse(body, T, b, problem, fixed, delta, levels, options, prefix)
            t1 = time.perf_counter()
            alpha, state = _advance(body, bonds, materials, mixing, trial, du, f, R, free, delta, line_search)
            assemble += time.perf_counter() - t1  # the bond state at the new iterate (and the line search's)
            trial = trial + alpha * du
            result.iterations.append(Iteration(step, iteration, float(relative), alpha, assemble,
                                               seconds.get("coarsen_seconds", 0.0), seconds["solve_seconds"],
                                               seconds.get("refine_seconds", 0.0)))
        u = trial
        forces = {}
        for c in problem.conditions:
            if isinstance(c, Displacement):
                nodes = np.atleast_1d(c.nodes)
                forces[c.name] = R.reshape(n, d)[nodes].sum(axis=0)
        result.u, result.load_factors, result.forces = u.reshape(n, d).copy(), result.load_factors + [load_factor], \
            result.forces + [forces]
        result.residuals.append(float(relative))
        result.displacements.append(result.u)
    return result


def _advance(body, bonds, materials, mixing, u, du, f, R, free, delta, line_search: bool):
    """(alpha, the state at u + alpha du). With `line_search`, on an equilibrium iteration (no
    prescribed increment) whose du descends the potential P(u) = E(u) - f . u (R . du < 0, T_ff
    positive along du), alpha is halved (up to 10 times) until P(u + alpha du) <= P(u) +
    1e-4 alpha R . du (Armijo) or the free residual drops (near the solution the change of P is
    below its round-off); any step is halved while a bond would collapse to zero length."""
    slope = float(R[free] @ du[free])
    search = line_search and not delta.any() and slope < 0
    potential = (nonlinear.strain_energy(body, bonds, materials, u, mixing) - f @ u) if search else 0.0
    alpha = 1.0
    for _ in range(10):
        try:
            state = nonlinear.deformed(body, bonds, materials, u + alpha * du, mixing)
        except NumericalError:  # a bond of zero length: a shorter step
            alpha *= 0.5
            continue
        if not search or state.energy() - f @ (u + alpha * du) <= potential + 1e-4 * alpha * slope \
                or np.linalg.norm((state.internal_force() - f)[free]) < np.linalg.norm(R[free]):
            return alpha, state
        alpha *= 0.5
    return alpha * 2.0, nonlinear.deformed(body, bonds, materials, u + alpha * 2.0 * du, mixing)
