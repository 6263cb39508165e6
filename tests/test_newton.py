"""Newton's method for large deformations (solvers/newton.py), at level 0 and with every step on a
re-coarsened tangent (exact method): equilibrium of the nonlinear model, the linear limit, and the
re-coarsened iterates equal to level 0's."""
from __future__ import annotations

import numpy as np
import pytest

import peri_cg as pc
from peri_cg.errors import InputError
from peri_cg.coarsening.hierarchy import Level
from peri_cg.coarsening import coarsen
from peri_cg.model import forces, nonlinear
from peri_cg.solvers import newton as newton_module
from peri_cg.solvers.newton import newton
from peri_cg.solvers.problem import Displacement, Force, Problem, solve

BB = pc.BondBased(youngs_modulus=1e9)
LPS = pc.LPS.from_youngs(1e9, 0.3)


def _strip(dim: int = 2, h: float = 0.1):
    extent = [2.0, 0.4] if dim == 2 else [1.2, 0.3, 0.3]
    body = pc.grid(extent, h, thickness=0.1)
    return body, pc.find_bonds(body, 2.015 * h if dim == 3 else 3.015 * h)


def _cantilever(body, tip, pulled=None):
    """Left end clamped; the right end moved by `tip` across (its axial component free), or pulled."""
    x, d = body.points[:, 0], body.dim
    right = np.flatnonzero(x > x.max() - 0.15)
    end = Displacement("right", right, [pulled] + [tip] + [None] * (d - 2))
    return Problem([Displacement("left", np.flatnonzero(x < 0.15), [0.0] * d), end], body.volumes, dof=d,
                   points0=body.points)


def _equilibrium_error(body, bonds, law, problem, u):
    """max |F(u) - f| at the free DOFs over max |F(u)|, with F = -V L of forces.internal_force."""
    level0 = Level(0, np.arange(body.n_nodes), body.volumes, None, body.dim)
    fixed, _ = problem.constraints(level0)
    F = -(body.volumes[:, None] * forces.internal_force(body, bonds, law, u)).ravel() - problem.load(level0)
    free = np.setdiff1d(np.arange(F.size), fixed)
    return np.abs(F[free]).max() / np.abs(F).max()


@pytest.mark.parametrize("law", [BB, LPS], ids=["bond-based", "LPS"])
def test_level0_newton_reaches_equilibrium_at_large_deflection(PETSc, law):
    body, bonds = _strip()
    problem = _cantilever(body, 0.6)                    # the tip moved 30 % of the length across
    result = newton(body, bonds, law, problem, steps=3, tolerance=1e-10)
    assert result.complete and result.load_factors == [pytest.approx(1 / 3), pytest.approx(2 / 3), 1.0]
    assert max(result.residuals) <= 1e-10
    assert _equilibrium_error(body, bonds, law, problem, result.u) < 1e-9
    # Newton's rate: the last iterations of a step shrink the residual faster than linearly.
    history = [it.residual for it in result.iterations_of(3)[1:]]
    assert len(history) >= 3 and history[-1] < history[-2] ** 1.3
    # Genuinely nonlinear: the tip force differs from the linear one by more than 1 %.
    linear = solve(Level(0, np.arange(body.n_nodes), body.volumes, pc.stiffness(body, bonds, law), 2), problem,
                   PETSc.COMM_SELF).forces["right"]
    assert abs(result.forces[-1]["right"][1] - linear[1]) > 1e-2 * abs(linear[1])
    np.testing.assert_allclose(result.forces[-1]["right"], -result.forces[-1]["left"], rtol=0,
                               atol=1e-8 * np.abs(linear).max())


def test_small_displacement_is_the_linear_solution(PETSc):
    body, bonds = _strip()
    problem = _cantilever(body, 1e-7, pulled=2e-7)
    # e = |Y| - |xi| loses digits to cancellation at |u| << |xi|: eps |xi| / |u| ~ 1e-10 here.
    result = newton(body, bonds, BB, problem, steps=1, tolerance=1e-7)
    assert result.complete
    linear = solve(Level(0, np.arange(body.n_nodes), body.volumes, pc.stiffness(body, bonds, BB), 2), problem,
                   PETSc.COMM_SELF)
    assert np.abs(result.u - linear.u).max() <= 1e-5 * np.abs(linear.u).max()
    assert len(result.iterations) <= 3


@pytest.mark.parametrize("law,dim,levels", [(BB, 2, 1), (BB, 2, 2), (LPS, 2, 2), (BB, 3, 1), (LPS, 3, 1)],
                         ids=["bb-2d-l1", "bb-2d-l2", "lps-2d-l2", "bb-3d-l1", "lps-3d-l1"])
def test_recoarsened_steps_follow_level0(PETSc, law, dim, levels):
    """Each step on the exact level m of the re-coarsened tangent, refined to level 0: the same
    iterates as level 0 (iteration counts, residual history, displacements, reactions)."""
    body, bonds = _strip(dim)
    problem = _cantilever(body, 0.5 if dim == 2 else 0.25)
    fine = newton(body, bonds, law, problem, steps=2, tolerance=1e-10)
    coarse = newton(body, bonds, law, problem, steps=2, tolerance=1e-10, levels=levels)
    assert fine.complete and coarse.complete and coarse.levels == levels
    assert [(it.step, it.iteration) for it in coarse.iterations] == [(it.step, it.iteration) for it in fine.iterations]
    for a, b in zip(fine.iterations, coarse.iterations):
        assert b.residual == pytest.approx(a.residual, rel=1e-6, abs=1e-12)
        assert b.coarsen_seconds > 0 and a.coarsen_seconds == 0
    assert np.abs(coarse.u - fine.u).max() <= 1e-10 * np.abs(fine.u).max()
    for name in ("left", "right"):
        np.testing.assert_allclose(coarse.forces[-1][name], fine.forces[-1][name], rtol=0,
                                   atol=1e-9 * np.abs(fine.forces[-1][name]).max())


@pytest.mark.parametrize("law", [BB, LPS], ids=["bond-based", "LPS"])
def test_one_recoarsened_step_is_the_level0_step(PETSc, law, rng=np.random.default_rng(7)):
    """One tangent system with a residual at every DOF and a prescribed increment: the coarse
    correction on exact level 2, refined with the particular part T_ff^-1 b_f, is the level-0 step;
    without that part (the refinement of a coarse solution alone) it is not."""
    body, bonds = _strip()
    problem = _cantilever(body, 0.3)
    u = (body.points @ np.array([[0.1, 0.2], [0.0, 0.05]]).T + 1e-3 * rng.standard_normal((body.n_nodes, 2))).ravel()
    state = nonlinear.deformed(body, bonds, law, u)
    T, b = state.tangent(), -state.internal_force()
    level0 = Level(0, np.arange(body.n_nodes), body.volumes, None, 2)
    fixed, values = problem.constraints(level0)
    delta = values - u[fixed]
    fine, _ = newton_module._step_level0(T, b, fixed, delta, "test_")
    coarse, seconds = newton_module._step_coarse(body, T, b, problem, fixed, delta, 2, {}, "test_")
    assert np.abs(coarse - fine).max() <= 1e-10 * np.abs(fine).max()
    assert set(seconds) == {"coarsen_seconds", "solve_seconds", "refine_seconds"}
    free = np.setdiff1d(np.arange(T.shape[0]), fixed)
    np.testing.assert_allclose((T @ fine)[free], b[free], rtol=0, atol=1e-9 * np.abs(b).max())
    with coarsen(body, T, 2, 2, keep=problem.nodes_to_keep(), build=[2]) as hierarchy:  # no particular part
        kept = hierarchy.transfer(2, 0).kept
        homogeneous = hierarchy.refine(fine[kept].reshape(-1, 2), 2, to=0).ravel()
    assert np.abs(homogeneous - fine).max() > 1e-3 * np.abs(fine).max()


def test_dead_load_and_line_search(PETSc):
    """A force at the tip (a dead load) with line search, at level 0 and re-coarsened."""
    body, bonds = _strip()
    x = body.points[:, 0]
    problem = Problem([Displacement("left", np.flatnonzero(x < 0.15), [0.0, 0.0]),
                       Force("tip", np.flatnonzero(x > 1.85), total=[0.0, 2e5])], body.volumes, dof=2,
                      points0=body.points)
    fine = newton(body, bonds, BB, problem, steps=3, line_search=True)
    coarse = newton(body, bonds, BB, problem, steps=3, line_search=True, levels=1)
    plain = newton(body, bonds, BB, problem, steps=3)
    assert fine.complete and coarse.complete and plain.complete
    assert any(it.alpha < 1 for it in fine.iterations) and all(it.alpha == 1 for it in plain.iterations)
    assert np.abs(plain.u - fine.u).max() <= 1e-8 * np.abs(fine.u).max()   # the same equilibrium
    assert _equilibrium_error(body, bonds, BB, problem, fine.u) < 1e-9
    assert np.abs(fine.u[:, 1]).max() > 0.1                 # a large deflection
    assert np.abs(coarse.u - fine.u).max() <= 1e-10 * np.abs(fine.u).max()
    np.testing.assert_allclose(fine.forces[-1]["left"], [0.0, -2e5], rtol=0, atol=1e-6 * 2e5)


def test_incomplete_and_refusals(PETSc):
    body, bonds = _strip()
    problem = _cantilever(body, 0.6)
    partial = newton(body, bonds, BB, problem, steps=2, max_iterations=2)
    assert not partial.complete and len(partial.load_factors) < 2
    for bad in ({"steps": 0}, {"tolerance": -1.0}, {"max_iterations": 0}, {"levels": -1}, {"tolerance": np.nan}):
        with pytest.raises(InputError, match=next(iter(bad))):
            newton(body, bonds, BB, problem, **bad)
    with pytest.raises(InputError, match="DOFs per node"):
        newton(body, bonds, BB, Problem([Displacement("left", [0], [0.0])], body.volumes, dof=1), steps=1)
