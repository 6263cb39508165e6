"""Smoothed interpolation (coarsening/smoothed.py): exact rigid motions and identity rows at every
number of steps, a Galerkin error that is positive semi-definite and falls at every step towards
the exact Schur complement (an independent MUMPS computation, the exact method), a damping inside
Jacobi's convergence range, and, as PCMG's hierarchy, the direct level-0 solution in far fewer
iterations than Jacobi; bad input named.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import peri_cg as pc
from peri_cg.coarsening import coarsen
from peri_cg.coarsening.smoothed import DAMPING, Smoothed, gershgorin_bound, smoothed_prolongation
from peri_cg.linalg.operator import as_operator
from peri_cg.errors import InputError, SingularBlock
from peri_cg.model.pieces import rigid_modes_matrix
from peri_cg.solvers.multigrid import krylov_solve, solve_multigrid
from peri_cg.solvers.problem import solve

from test_multigrid import block, clamped_and_pulled, plate, relative

pytestmark = pytest.mark.petsc


def small_plate():
    """A cracked composite plate small enough for dense exact levels (bond-based, contrast 10)."""
    body = pc.grid([1.6, 0.8], 0.1).with_materials([(pc.Ball([0.8, 0.4], 0.2), 1)])
    bonds = pc.cut(body, pc.find_bonds(body, 0.3015), [pc.SegmentCrack([0.5, 0.0], [0.5, 0.4])])
    return body, bonds, {0: pc.BondBased(youngs_modulus=1.0), 1: pc.BondBased(youngs_modulus=10.0)}, 2


@pytest.mark.parametrize("case", [small_plate, block], ids=["plate-crack-bb", "block-lps"])
@pytest.mark.parametrize("sweeps", [0, 1, 3])
def test_rigid_motions_are_exact_and_retained_rows_the_identity(case, sweeps):
    body, bonds, laws, dof = case()
    K0 = pc.stiffness(body, bonds, laws)
    hierarchy = coarsen(body, K0, dof, 1, method=Smoothed(sweeps))
    fine, coarse = hierarchy.levels[0], hierarchy[1]
    P = coarse.transfer.P.array
    modes = rigid_modes_matrix(body.points, dof)
    coarse_modes = rigid_modes_matrix(body.points[coarse.nodes], dof, centre=body.points.mean(axis=0))
    assert np.abs(P @ coarse_modes - modes).max() < 1e-12 * np.abs(modes).max()
    K = coarse.operator.array
    assert np.abs(K @ coarse_modes).max() < 1e-10 * abs(K).max() * np.abs(coarse_modes).max()
    kept = fine.dofs(coarse.nodes)
    assert (abs(P[kept] - sp.identity(len(kept))) > 0).nnz == 0  # exactly the identity
    assert abs(K - K.T).max() == 0.0


def test_galerkin_error_is_semidefinite_and_falls_at_every_step():
    body, bonds, laws, dof = small_plate()
    K0 = pc.stiffness(body, bonds, laws)
    exact = coarsen(body, K0, dof, 1, method="exact")
    K_exact = np.asarray(exact[1].operator.array)
    errors = []
    for sweeps in (0, 1, 2, 4, 8, 32):
        K = coarsen(body, K0, dof, 1, method=Smoothed(sweeps))[1].operator.array.toarray()
        E = K - K_exact
        lowest = np.linalg.eigvalsh(0.5 * (E + E.T))[0]
        assert lowest > -1e-10 * np.abs(K_exact).max(), (sweeps, lowest)  # stiffer, never softer
        errors.append(np.linalg.norm(E, 2) / np.linalg.norm(K_exact, 2))
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.2 * errors[0], errors  # slowly (Jacobi), but towards the exact level


def test_the_damping_is_inside_jacobis_convergence_range():
    body, bonds, laws, dof = plate()
    K = sp.csr_matrix(pc.stiffness(body, bonds, laws))
    free = np.ones(K.shape[0])
    free[:40] = 0.0
    rows = np.flatnonzero(free)
    D = 1.0 / np.sqrt(K.diagonal()[rows])
    block = (D[:, None] * K[rows][:, rows].toarray() * D[None, :])
    top = np.linalg.eigvalsh(block)[-1]
    bound = gershgorin_bound(as_operator(K), free > 0)
    assert top <= bound < 2.5 * top  # an upper bound, and not a wild one
    _, omega = smoothed_prolongation(as_operator(K), as_operator(sp.identity(K.shape[0], format="csr")[:, :40]),
                                     free > 0, 1)
    assert omega * top <= DAMPING < 2.0


@pytest.mark.parametrize("case, levels", [(plate, [0, 1]), (plate, [0, 2]), (block, [0, 1])],
                         ids=["plate-01", "plate-02", "block-01"])
def test_as_multigrid_hierarchy_gives_the_direct_solution_in_few_iterations(case, levels, PETSc):
    body, bonds, laws, dof = case()
    problem = clamped_and_pulled(body, dof)
    K0 = pc.stiffness(body, bonds, laws)
    comm = PETSc.COMM_SELF
    direct_level = coarsen(body, K0, dof, 0)[0]
    direct = solve(direct_level, problem, comm)
    _, jacobi = krylov_solve(direct_level, problem, comm, "jac_", lambda ksp, A, owned: ksp.getPC().setType("jacobi"))
    for sweeps in (0, 1):
        hierarchy = coarsen(body, K0, dof, levels[-1], problem.nodes_to_keep(), Smoothed(sweeps), build=levels[1:])
        mg, stats = solve_multigrid(hierarchy, problem, comm, rtol=1e-12, levels=levels)
        assert relative(mg.u, direct.u) < 1e-8, stats
        assert 3 * stats["iterations"] < jacobi["iterations"], (stats, jacobi)


@pytest.mark.parametrize("sweeps", [-1, 1.5, True, "2"])
def test_bad_sweeps_are_named(sweeps):
    with pytest.raises(InputError, match="whole number") as error:
        Smoothed(sweeps)
    assert error.value.field == "coarsening.sweeps"


def test_an_excluded_dof_without_stiffness_is_refused():
    K = sp.csr_matrix(sp.diags([2.0, 0.0, 2.0, 2.0]))
    with pytest.raises(SingularBlock, match="without stiffness"):
        smoothed_prolongation(as_operator(K), as_operator(sp.csr_matrix(np.ones((4, 1)))), np.arange(4) != 0, 1)


def test_a_level_that_retains_every_dof_is_left_as_the_identity():
    K = sp.csr_matrix(sp.diags([2.0, 3.0, 4.0]) - 0.5 * sp.eye(3, k=1) - 0.5 * sp.eye(3, k=-1))
    P, omega = smoothed_prolongation(as_operator(K), as_operator(sp.identity(3, format="csr")), np.zeros(3, bool), 2)
    assert omega == 0.0 and (abs(P.array - sp.identity(3)) > 0).nnz == 0
