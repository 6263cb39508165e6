"""The hierarchy as a multigrid preconditioner (solvers/multigrid.py): CG with PCMG over the
localized levels gives the direct level-0 solution, in fewer iterations than Jacobi or no
preconditioner; constrained DOFs are carried by identity; options reach the KSP; and 2 ranks
give the serial solution (run also under mpiexec -n 2).
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import peri_cg as pc
from peri_cg.coarsening import coarsen
from peri_cg.errors import InputError
from peri_cg.model.assembly import stiffness_parts
from peri_cg.coarsening.localized import Localized
from peri_cg.solvers.multigrid import (constrained_interpolation, krylov_solve,
                                       solve_multigrid)
from peri_cg.solvers.problem import Displacement, Force, Problem, solve

pytestmark = pytest.mark.petsc


def plate():
    """A 2.4 x 1.2 plate, stiff disc (contrast 1e3), a crack from the bottom; bond-based."""
    body = pc.grid([2.4, 1.2], 0.075).with_materials([(pc.Ball([1.2, 0.6], 0.3), 1)])
    bonds = pc.cut(body, pc.find_bonds(body, 3.015 * 0.075), [pc.SegmentCrack([0.8, 0.0], [0.8, 0.5])])
    laws = {0: pc.BondBased(youngs_modulus=1.0), 1: pc.BondBased(youngs_modulus=1e3)}
    return body, bonds, laws, 2


def block():
    """A 0.8 x 0.4 x 0.4 LPS block, horizon 2 spacings."""
    body = pc.grid([0.8, 0.4, 0.4], 0.08)
    return body, pc.find_bonds(body, 2.015 * 0.08), pc.LPS.from_youngs(1.0, 0.25), 3


def clamped_and_pulled(body, dof):
    x = body.points[:, 0]
    left = np.flatnonzero(x < x.min() + 1.5 * body.h)
    right = np.flatnonzero(x > x.max() - 1.5 * body.h)
    return Problem([Displacement("left", left, [0.0] * dof), Displacement("right", right, [1e-3] + [None] * (dof - 1)),
                    Force("top", np.flatnonzero(x > x.max() - 3.5 * body.h), total=[0.0] + [1e-3] * (dof - 1))],
                   body.volumes, dof, body.points)


def setup(case, levels, radius=1):
    body, bonds, laws, dof = case()
    problem = clamped_and_pulled(body, dof)
    K0 = pc.stiffness(body, bonds, laws)
    method = Localized(radius=radius, certify=False)
    hierarchy = coarsen(body, K0, dof, levels, problem.nodes_to_keep(), method,
                        parts=stiffness_parts(body, bonds, laws))
    return hierarchy, problem


@pytest.fixture(scope="module", params=[(plate, 2), (block, 1)], ids=["plate-crack-bb", "block-lps"])
def built(request, PETSc):
    case, levels = request.param
    return setup(case, levels)


def relative(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def test_multigrid_cg_equals_the_direct_level0_solve(built, PETSc):
    hierarchy, problem = built
    direct = solve(hierarchy[0], problem, PETSc.COMM_SELF)
    mg, stats = solve_multigrid(hierarchy, problem, PETSc.COMM_SELF, rtol=1e-12)
    assert relative(mg.u, direct.u) < 1e-9, stats
    assert stats["relative_residual"] < 1e-11
    for name, force in direct.forces.items():
        assert np.allclose(mg.forces[name], force, rtol=1e-8, atol=1e-9 * np.abs(force).max()), name
    assert stats["levels"] == list(range(len(hierarchy)))
    assert 1.0 < stats["operator_complexity"] < 6.0  # 3D: the localized K^1 is denser than K^0


def test_iterations_bounded_and_below_jacobi_and_plain_cg(built, PETSc):
    hierarchy, problem = built
    comm = PETSc.COMM_SELF
    _, mg = solve_multigrid(hierarchy, problem, comm)
    _, jacobi = krylov_solve(hierarchy[0], problem, comm, "jac_", lambda ksp, A, owned: ksp.getPC().setType("jacobi"))
    _, plain = krylov_solve(hierarchy[0], problem, comm, "none_", lambda ksp, A, owned: ksp.getPC().setType("none"))
    assert mg["iterations"] <= 25, mg
    assert 3 * mg["iterations"] < jacobi["iterations"] <= plain["iterations"], (mg, jacobi, plain)
    _, two_level = solve_multigrid(hierarchy, problem, comm, levels=[0, 1])
    assert two_level["iterations"] <= 25 and two_level["levels"] == [0, 1]


def test_constrained_dofs_are_carried_by_identity(built):
    hierarchy, problem = built
    fine, coarse = hierarchy.levels[0], hierarchy.levels[1]
    P = constrained_interpolation(hierarchy, problem, 0, 1)
    fixed_f, fixed_c = problem.constraints(fine)[0], problem.constraints(coarse)[0]
    A = sp.lil_matrix(hierarchy[0].K)  # the in-place system: identity rows and columns at fixed DOFs
    A[fixed_f, :] = 0
    A[:, fixed_f] = 0
    A[fixed_f, fixed_f] = 1.0
    G = (P.T @ A.tocsr() @ P).toarray()
    free_c = np.setdiff1d(np.arange(coarse.n_dofs), fixed_c)
    assert np.array_equal(G[np.ix_(fixed_c, fixed_c)], np.eye(len(fixed_c)))
    assert np.abs(G[np.ix_(fixed_c, free_c)]).max() == 0.0
    # Rows at constrained fine DOFs: a unit entry on the same node's coarse DOF, or nothing.
    rows = P[fixed_f].toarray()
    assert set(np.count_nonzero(rows, axis=1)) <= {0, 1} and set(rows[rows != 0]) == {1.0}
    # The free block is the Galerkin product of the free rows and columns of the hierarchy's P.
    free_f = np.setdiff1d(np.arange(fine.n_dofs), fixed_f)
    P0 = hierarchy.transfer(1, 0).P.array
    K = hierarchy[0].K
    expected = (P0[free_f][:, free_c].T @ K[free_f][:, free_f] @ P0[free_f][:, free_c]).toarray()
    assert np.allclose(G[np.ix_(free_c, free_c)], expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def test_the_two_level_coarse_operator_is_the_galerkin_product(built, PETSc):
    """A two-level cycle takes the hierarchy's K^m (constrained rows and columns: the identity) as
    its coarse operator instead of MatPtAP (solvers/multigrid.use_coarse_operator). That is the
    Galerkin product P~^T A P~ of the constrained K^0, to round-off; and CG with either takes the
    same iterations to the same solution."""
    hierarchy, problem = built
    fine, coarse = hierarchy.levels[0], hierarchy[1]
    P = constrained_interpolation(hierarchy, problem, 0, 1)
    fixed_f, fixed_c = problem.constraints(fine)[0], problem.constraints(coarse)[0]
    A = sp.lil_matrix(hierarchy[0].K)
    A[fixed_f, :], A[:, fixed_f] = 0, 0
    A[fixed_f, fixed_f] = 1.0
    galerkin = (P.T @ A.tocsr() @ P).toarray()
    Km = sp.lil_matrix(coarse.operator.array)
    Km[fixed_c, :], Km[:, fixed_c] = 0, 0
    Km[fixed_c, fixed_c] = 1.0
    assert np.abs(Km.toarray() - galerkin).max() <= 1e-12 * np.abs(galerkin).max()
    mine, stats = solve_multigrid(hierarchy, problem, PETSc.COMM_WORLD, prefix="mgk_", levels=[0, 1])
    PETSc.Options().setValue("mgg_pc_mg_galerkin", "both")  # PCMG's own PtAP
    try:
        theirs, galerkin_stats = solve_multigrid(hierarchy, problem, PETSc.COMM_WORLD, prefix="mgg_", levels=[0, 1])
    finally:
        PETSc.Options().delValue("mgg_pc_mg_galerkin")
    assert abs(stats["iterations"] - galerkin_stats["iterations"]) <= 1
    assert relative(mine.u, theirs.u) <= 1e-9


def test_options_under_the_prefix_reach_the_ksp(built, PETSc):
    hierarchy, problem = built
    opts = PETSc.Options()
    given = {"opt_ksp_type": "gmres", "opt_mg_levels_ksp_type": "richardson", "opt_mg_levels_pc_type": "sor"}
    for key, value in given.items():
        opts[key] = value
    try:
        solution, stats = solve_multigrid(hierarchy, problem, PETSc.COMM_SELF, prefix="opt_")
    finally:
        for key in given:
            opts.delValue(key)
    assert stats["ksp_type"] == "gmres" and stats["smoother"] == "richardson", stats
    assert not any(key.startswith("opt_") for key in opts.getAll())  # the defaults set in code are gone too


def test_levels_must_start_at_zero(built, PETSc):
    hierarchy, problem = built
    with pytest.raises(InputError, match="must include 0"):
        solve_multigrid(hierarchy, problem, PETSc.COMM_SELF, levels=[1])


def test_exact_hierarchy_as_two_level_preconditioner(PETSc):
    body, bonds, laws, dof = block()
    problem = clamped_and_pulled(body, dof)
    hierarchy = coarsen(body, pc.stiffness(body, bonds, laws), dof, 1, problem.nodes_to_keep())
    direct = solve(hierarchy[0], problem, PETSc.COMM_SELF)
    mg, stats = solve_multigrid(hierarchy, problem, PETSc.COMM_SELF, rtol=1e-12)
    assert relative(mg.u, direct.u) < 1e-9 and stats["iterations"] <= 25, stats


@pytest.mark.mpi
@pytest.mark.parametrize("case", [plate, block], ids=["plate-crack-bb", "block-lps"])
def test_serial_equals_two_ranks(case, PETSc):
    hierarchy, problem = setup(case, 1)
    serial, _ = solve_multigrid(hierarchy, problem, PETSc.COMM_SELF, rtol=1e-13)
    distributed, stats = solve_multigrid(hierarchy, problem, PETSc.COMM_WORLD, rtol=1e-13)
    assert relative(distributed.u, serial.u) < 1e-10, stats
