"""problem.solve: per-level options prefixes, the unscaled dense solve, and one-line failures."""
import contextlib

import numpy as np
import pytest

import peri_cg as pc
from peri_cg import coarsening as cg
from peri_cg.errors import SingularSystem, SolverError
from peri_cg.solvers.problem import Displacement, Problem, solve

pytestmark = pytest.mark.petsc


def world():
    from petsc4py import PETSc

    return PETSc.COMM_WORLD


@contextlib.contextmanager
def options(**values):
    """PETSc options (without the dash) for the duration of the block, removed afterwards."""
    from petsc4py import PETSc

    opts = PETSc.Options()
    for name, value in values.items():
        opts.setValue(name, value)
    try:
        yield
    finally:
        for name in values:
            opts.delValue(name)


@pytest.fixture(scope="module")
def plate():
    """A clamped and pulled 16 x 8 plate, coarsened twice."""
    body = pc.grid([1.6, 0.8], 0.1)
    K = pc.stiffness(body, pc.find_bonds(body, 0.3015), pc.BondBased(youngs_modulus=1.0e9))
    left = body.select(pc.Box([0.0, 0.0], [0.15, 0.8]))
    right = body.select(pc.Box([1.45, 0.0], [1.6, 0.8]))
    problem = Problem([Displacement("left", left, [0.0, 0.0]), Displacement("right", right, [1e-3, None])],
                      body.volumes, 2, body.points)
    return cg.coarsen(body, K, 2, 2, problem.nodes_to_keep()), problem


def iterations(h, problem, m):
    return solve(h[m], problem, world()).iterations


def test_level_specific_options_reach_only_their_level(plate):
    h, problem = plate
    assert iterations(h, problem, 0) == iterations(h, problem, 1) == 1  # preonly + Cholesky
    with options(solve_l1_ksp_type="cg", solve_l1_pc_type="jacobi"):
        assert iterations(h, problem, 0) == 1
        assert iterations(h, problem, 1) > 1
        assert iterations(h, problem, 2) == 1


def test_shared_options_reach_every_level_and_specific_ones_win(plate):
    h, problem = plate
    with options(solve_ksp_type="cg", solve_pc_type="jacobi"):
        assert all(iterations(h, problem, m) > 1 for m in range(3))
        with options(solve_l0_ksp_type="preonly", solve_l0_pc_type="cholesky"):
            assert iterations(h, problem, 0) == 1
            assert iterations(h, problem, 2) > 1
    from petsc4py import PETSc

    assert not any(key.startswith("solve_") for key in PETSc.Options().getAll())


def test_unscaled_dense_solve_matches_the_scaled_one(plate):
    h, problem = plate
    for m in (1, 2):
        scaled = solve(h[m], problem, world())
        unscaled = solve(h[m], problem, world(), scaling=False)
        assert np.abs(unscaled.u - scaled.u).max() <= 1e-12 * np.abs(scaled.u).max()
        assert np.allclose(unscaled.forces["right"], scaled.forces["right"], rtol=1e-10)


@pytest.mark.mpi
def test_a_diverged_ksp_is_a_solver_error(plate):
    h, problem = plate
    with options(solve_ksp_type="cg", solve_pc_type="none", solve_ksp_max_it="2"):
        for m in (0, 1):
            with pytest.raises(SolverError, match=rf"level {m}: .*DIVERGED_ITS after 2 iterations .*-solve_l{m}_"):
                solve(h[m], problem, world())


@pytest.mark.mpi
def test_a_bad_option_value_is_a_solver_error(plate):
    h, problem = plate
    with options(solve_pc_type="doesnotexist"):
        with pytest.raises(SolverError, match=r"level 0: .*-solve_l0_.*PC type doesnotexist") as error:
            solve(h[0], problem, world())
    assert "\n" not in str(error.value)


@pytest.mark.mpi
def test_a_failed_mumps_factorization_names_infog(plate):
    h, problem = plate
    with options(solve_l0_mat_mumps_icntl_14="-95"):  # far too little workspace: INFOG(1) = -9
        with pytest.raises(SolverError, match=r"K of level 0 failed: INFOG\(1\) = -9, INFOG\(2\) = \d+"):
            solve(h[0], problem, world())


def test_dofs_without_stiffness_are_refused_before_petsc():
    # LPS on three nodes on one line: the transverse components have no stiffness at all.
    body = pc.grid([0.3, 0.1], 0.1)
    K = pc.stiffness(body, pc.find_bonds(body, 0.25), pc.LPS.from_youngs(1.0e9, 0.25))
    h = cg.coarsen(body, K, 2, 0)
    ends = [Displacement("left", np.array([0]), [0.0, 0.0]), Displacement("right", np.array([2]), [1e-3, 0.0])]
    with pytest.raises(SingularSystem, match=r"level 0: 1 free DOFs have no stiffness .*components \[1\] of "
                                             r"nodes \[1\].*fix: prescribe"):
        solve(h[0], Problem(ends, body.volumes, 2, body.points), world())
    # With every transverse component prescribed the problem is regular (and solved in place).
    held = Problem([Displacement("y", np.arange(3), [None, 0.0])] + ends, body.volumes, 2, body.points)
    assert np.allclose(solve(h[0], held, world()).u[:, 0], [0.0, 5e-4, 1e-3])


def test_a_short_mumps_workspace_is_retried_with_more(plate, monkeypatch):
    """INFOG(1) = -9 (MUMPS's workspace estimate fell short, seen on 3 oversubscribed ranks) makes
    the solve factor again with ICNTL(14) = 100: the same solution as a first-time success. The
    failure is simulated on the first factorization (it cannot be forced reliably)."""
    from peri_cg.solvers import problem as module

    h, prob = plate
    want = solve(h[0], prob, world())
    attempts, workspaces = [], []
    real_configure, real_factor = module._configure, module._factor

    class Recorder:  # the MUMPS factor, with INFOG(1) = -9 on the first attempt
        def __init__(self, factor):
            self.factor = factor

        def setMumpsIcntl(self, key, value):
            workspaces.append((key, value))
            self.factor.setMumpsIcntl(key, value)

        def getMumpsInfog(self, key):
            return -9 if key == 1 and len(attempts) == 1 else self.factor.getMumpsInfog(key)

        def __getattr__(self, name):
            return getattr(self.factor, name)

    def configure(*args):
        factor = real_configure(*args)
        return None if factor is None else Recorder(factor)

    def factor(ksp, recorder, index, prefix):
        attempts.append(index)
        if len(attempts) == 1:
            raise SolverError("level 0: simulated: MUMPS workspace too small")
        real_factor(ksp, recorder.factor, index, prefix)

    monkeypatch.setattr(module, "_configure", configure)
    monkeypatch.setattr(module, "_factor", factor)
    got = solve(h[0], prob, world())
    assert attempts == [0, 0] and workspaces == [(14, 100)]
    assert np.abs(got.u - want.u).max() <= 1e-14 * np.abs(want.u).max()
