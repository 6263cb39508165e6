"""The exact time-nonlocal coarse model: every formulation against level 0 at every step, the static
limit K^m, and the 1D chain's kernel 2 J_2(2t)/t."""
import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp
from scipy.special import jv

import peri_cg as pc
from peri_cg import coarsening as cg
from peri_cg.dynamics import integrators as it
from peri_cg.dynamics import kernels as kr
from peri_cg.dynamics import loads as ld
from peri_cg.dynamics.study import trajectory_error
from peri_cg.dynamics.systems import LinearSystem, free_system
from peri_cg.linalg.blocks import dense

pytestmark = pytest.mark.petsc
EXACT = 1e-11
STEPS = 300

CASES = {
    "bar1d-bb": ((24,), 3.015, pc.BondBased(youngs_modulus=2.0, density=1.5), ()),
    "plate2d-bb-crack": ((10, 8), 2.015, pc.BondBased(youngs_modulus=3.0), (pc.SegmentCrack((5.0, -1.0), (5.0, 4.3)),)),
    "plate2d-lps": ((8, 6), 2.015, pc.LPS.from_youngs(3.0, 0.3), ()),
    "block3d-bb": ((5, 4, 4), 1.8, pc.BondBased(bulk_modulus=1.5), ()),
    "bar1d-diffusion": ((24,), 3.015, pc.Diffusion(1.7, density=0.8), ()),
    "plate2d-diffusion-crack": ((10, 8), 2.015, pc.Diffusion(1.7), (pc.SegmentCrack((5.0, -1.0), (5.0, 4.3)),)),
}


def build(name):
    shape, horizon, law, cracks = CASES[name]
    body = pc.grid(np.asarray(shape, float), 1.0)
    bonds = pc.cut(body, pc.find_bonds(body, horizon), list(cracks)) if cracks else pc.find_bonds(body, horizon)
    K = pc.stiffness(body, bonds, law)
    dof = 1 if isinstance(law, pc.Diffusion) or body.dim == 1 else body.dim
    clamped = np.flatnonzero(body.points[:, 0] < 2.0)
    M = pc.lumped_mass(body, law)
    hierarchy = cg.coarsen(body, K, dof, 2, keep=clamped, mass=M[::dof])
    system, free = free_system(K, M, (dof * clamped[:, None] + np.arange(dof)).ravel())
    far = hierarchy[2].nodes[np.argmax(body.points[hierarchy[2].nodes, 0])]
    pattern = np.zeros(K.shape[0])
    pattern[dof * far:dof * far + dof] = 1.0 / np.sqrt(dof)
    return body, hierarchy, system, free, pattern[free], dof


@pytest.fixture(scope="module", params=list(CASES))
def case(request, PETSc):
    return (request.param,) + build(request.param)


def smooth_state(body, free, dof, scale):
    x = body.points / body.points.max()
    u = np.repeat(np.sin(3 * x.sum(axis=1)) * x[:, 0], dof) * scale
    return u[free]


@pytest.mark.parametrize("m", [1, 2])
def test_exact_coarse_dynamics_equal_level0_at_every_step(case, m):
    name, body, hierarchy, system, free, pattern, dof = case
    s = kr.level_split(hierarchy, m, system, free)
    model = kr.exact_markovian(s)
    reduced = model.system()
    system.observed = s.coarse
    u0, v0 = smooth_state(body, free, dof, 1e-2), smooth_state(body, free, dof, -3e-3)
    initial = ld.Initial(u0, v0)
    reduced_initial = ld.Initial(model.coordinates(u0), model.coordinates(v0))
    if "diffusion" in name:
        dt_fe = 0.9 * system.first_order_limit()
        runs = [it.ForwardEuler(dt_fe), it.BackwardEuler(5 * dt_fe), it.CrankNicolson(5 * dt_fe)]
    else:
        runs = [it.CentralDifference(0.5 * system.critical_step()), it.Newmark(2 * system.critical_step())]
    load = ld.Load(pattern, ld.Pulse(1.0, 8 * 4.0 * runs[0].dt, 4.0 * runs[0].dt))
    for integrator in runs:
        fine = integrator.run(system, load, STEPS, initial, energies=False)
        coarse = integrator.run(reduced, ld.Load(model.coordinates_transpose(pattern), load.function), STEPS,
                                reduced_initial, energies=False)
        assert trajectory_error(coarse.observed, fine.observed, STEPS + 1) < EXACT, type(integrator).__name__
    if "diffusion" not in name:  # the convolution forms start at rest, loads on the retained DOFs
        verlet = runs[0]
        fine = verlet.run(system, load, STEPS, energies=False)
        coarse_load = ld.Load(pattern[s.coarse], load.function)
        oracle = verlet.run(kr.convolution_model(s, verlet.dt, STEPS), coarse_load, STEPS, energies=False)
        velocity = kr.velocity_model(s, kr.velocity_kernel(s, verlet.dt, STEPS), "velocity form")
        memory = verlet.run(velocity, coarse_load, STEPS, energies=False)
        recursion = verlet.run(kr.modal_recursion_model(s, verlet.dt), coarse_load, STEPS, energies=False)
        for run in (oracle, memory, recursion):
            assert trajectory_error(run.observed, fine.observed, STEPS + 1) < EXACT


@pytest.mark.parametrize("m", [1, 2])
def test_static_limit_is_the_static_coarse_model(case, m):
    """The reduced static stiffness is the level's K^m; its static solve is level 0's at the retained
    DOFs; its dynamic stiffness at frequency omega (Schur complement onto the retained DOFs) equals level
    0's at every omega and tends to K^m - omega^2 S^T M^0 S as omega^2 -> 0 (the hierarchy's consistent mass)."""
    name, body, hierarchy, system, free, pattern, dof = case
    s = kr.level_split(hierarchy, m, system, free)
    model = kr.exact_markovian(s)
    reduced = model.system()
    level = hierarchy[m]
    kept = level.dofs()[np.isin((level.dof * level.nodes[:, None] + np.arange(level.dof)).ravel(), free)]
    assert np.array_equal(reduced.K[:s.n_c, :s.n_c], level.operator.dense_block(kept, kept))
    fine_static = sp.linalg.spsolve(sp.csc_matrix(system.K), pattern)[s.coarse]
    coarse_static = np.linalg.solve(reduced.K, model.coordinates_transpose(pattern))[:s.n_c]
    assert np.abs(coarse_static - fine_static).max() < 1e-10 * np.abs(fine_static).max()

    def schur(A, n_c):
        return A[:n_c, :n_c] - A[:n_c, n_c:] @ np.linalg.solve(A[n_c:, n_c:], A[n_c:, :n_c])

    order = np.concatenate([s.coarse, s.floating])
    K_fine, M_fine = system.stiffness_dense()[np.ix_(order, order)], np.diag(system.M[order])
    w_min2 = la.eigvalsh(dense(s.K_ff), np.diag(s.M_f))[0]
    for omega2 in (0.3 * w_min2, 3e-5 * w_min2):
        fine = schur(K_fine - omega2 * M_fine, s.n_c)
        coarse = schur(reduced.K - omega2 * reduced.mass_matrix(), s.n_c)
        assert np.abs(coarse - fine).max() < 1e-9 * np.abs(s.static).max()
    consistent = hierarchy.mass(m, "consistent").dense_block(kept, kept)  # S^T M^0 S through the transfer
    assert np.abs((s.static - coarse) / omega2 - consistent).max() < 1e-3 * np.abs(consistent).max()


def chain_split(n_floating: int) -> kr.Split:
    """Node 0 kept, nodes 1..n floating, unit springs and masses, the far end fixed."""
    n = n_floating + 1
    K = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csr")
    return kr.split(LinearSystem(np.ones(n), K), [0])


def test_chain_kernel_is_2_J2_over_t_to_order_dt2():
    """Theta(t) of a semi-infinite unit chain is 2 J_2(2t)/t; the discrete Theta_m / dt of central
    differences reaches it at O(dt^2) (no reflection before t = 2 n_floating)."""
    s = chain_split(80)
    t_max, errors = 20.0, []
    for dt in (0.2, 0.1, 0.05):
        steps = int(round(t_max / dt))
        theta = kr.convolution_kernels(s, dt, steps)[:, 0, 0] / dt
        t = dt * np.arange(1, steps + 1)
        errors.append(np.abs(theta - 2 * jv(2, 2 * t) / t).max())
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.allclose(rates, 2.0, atol=0.1) and errors[-1] < 1e-3


def test_chain_kernel_nodal_recursion_equals_modal_sum():
    """Theta_m from the nodal recursion equals sum_j B_j^2 dt^2 sin(m theta_j) / sin(theta_j)."""
    s, dt, steps = chain_split(40), 0.3, 200
    omega2, Phi = kr.modes(s)
    B = kr.coupling(s, Phi)[:, 0]
    theta = np.arccos(1 - 0.5 * dt * dt * omega2)
    m = np.arange(1, steps + 1)[:, None]
    modal = (B**2 * dt * dt * np.sin(m * theta) / np.sin(theta)).sum(axis=1)
    nodal = kr.convolution_kernels(s, dt, steps)[:, 0, 0]
    assert np.abs(nodal - modal).max() < 1e-12 * np.abs(modal).max()


def test_slepc_modes_match_dense(case):
    name, body, hierarchy, system, free, pattern, dof = case
    s = kr.level_split(hierarchy, 1, system, free)
    dense = kr.modes(s, 6, method="dense")
    slepc = kr.modes(s, 6, method="slepc")
    values, X = slepc
    assert np.allclose(values, dense[0], rtol=1e-9)
    residual = s.K_ff @ X - s.M_f[:, None] * X * values
    assert np.abs(residual).max() < 1e-9 * abs(s.K_ff).max()
    assert np.allclose(X.T @ (s.M_f[:, None] * X), np.eye(6), atol=1e-10)


def test_consistent_mass_is_refused():
    system = LinearSystem(np.eye(3) * 2.0, sp.eye(3, format="csr"))
    with pytest.raises(pc.InputError, match="lumped mass"):
        kr.split(system, [0])


def test_floating_block_is_a_lossless_bath(case):
    """The exact kernel of a finite floating block never decays: its late peaks match its early ones."""
    name, body, hierarchy, system, free, pattern, dof = case
    s = kr.level_split(hierarchy, 1, system, free)
    dt = 0.5 * system.critical_step()
    kappa = np.linalg.norm(kr.velocity_kernel(s, dt, 4000), axis=(1, 2))
    assert kappa[2000:].max() > 0.3 * kappa[:2000].max()


def test_level_split_needs_the_constrained_nodes_retained(PETSc):
    body = pc.grid([12.0], 1.0)
    K = pc.stiffness(body, pc.find_bonds(body, 2.015), pc.BondBased(youngs_modulus=1.0))
    hierarchy = cg.coarsen(body, K, 1, 1)
    system, free = free_system(K, np.ones(12), [1])          # node 1 is not on level 1
    with pytest.raises(pc.InputError, match="constrained node"):
        kr.level_split(hierarchy, 1, system, free)
