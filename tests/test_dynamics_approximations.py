"""Passive approximations of the exact coarse dynamics: stability over 1e5 steps, exact energy
conservation of the reduced bases, convergence with each knob, and the sharp cut's instability."""
import numpy as np
import pytest

import peri_cg as pc
from peri_cg.dynamics import approximations as ap
from peri_cg.dynamics import integrators as it
from peri_cg.dynamics import kernels as kr
from peri_cg.dynamics import loads as ld
from peri_cg.dynamics.study import trajectory_error
from peri_cg.examples import scalar_lattice

pytestmark = pytest.mark.petsc
LONG = 100_000


@pytest.fixture(scope="module")
def lattice(PETSc):
    """8 x 8 free nodes of a scalar wave lattice in a 3-layer clamped collar, delta = 3h, every other node kept."""
    case = scalar_lattice(n=8)
    s = case.split
    dt = 0.5 / np.sqrt(case.system.lambda_max())
    return s, dt, kr.modes(s), case.point_load(ld.Pulse(1.0, 12.0, 1.5)), case.level_masses()


def passive_models(s, dt, spectrum, load, masses):
    options = dict(dt=dt, spectrum=spectrum)
    return [ap.make("lumped_static", s, masses), ap.make("guyan", s, "-"),
            ap.make("craig_bampton", s, 8, **options), ap.make("craig_bampton", s, 8, by="participation", **options),
            ap.make("block_krylov", s, 16), ap.make("block_krylov", s, 8, start="load", load=load.pattern),
            ap.make("damped_bath", s, 20.0, **options), ap.make("window", s, 5.0, kind="gaussian", **options),
            ap.make("window", s, 10.0, kind="triangular", **options),
            ap.make("exponential_sum", s, 8, fit_steps=200, **options)]


def test_every_approximation_is_stable_over_1e5_steps(lattice):
    """Free vibrations over 1e5 steps. Memory models: the energy never grows (check_passive). Reduced
    bases (congruence projections): the central-difference energy is conserved to round-off, the damped
    bath's never increases, and omega_max never exceeds level 0's (Rayleigh-Ritz)."""
    s, dt, spectrum, load, masses = lattice
    u0 = np.linspace(0.5, 1.5, s.n_c)
    fine_limit = s.system.critical_step()
    for model in passive_models(*lattice):
        if model.system.memory is not None:
            assert ap.check_passive(model, dt, LONG, u0) <= 1.0 + 1e-9, model.name
            continue
        y0 = np.concatenate([u0, np.zeros(model.n_aux)])
        h = it.CentralDifference(dt).run(model.system, ld.no_load(model.system.n), LONG, ld.Initial(y0))
        stored = h.energy["kinetic"] + h.energy["strain"]
        if model.system.C is None:
            assert h.drift() < 1e-10 and np.ptp(stored) < 1e-10 * stored[0], model.name
        else:
            assert np.all(np.diff(stored) <= 1e-13 * stored[0]) and stored[-1] < 1e-6 * stored[0]
        assert model.system.critical_step() >= fine_limit * (1 - 1e-12), model.name


def test_sharp_cut_of_the_kernel_is_unstable(lattice):
    s, dt, spectrum, load, masses = lattice
    model = ap.sharp_cut(s, 10.0, dt=dt, spectrum=spectrum)
    with pytest.raises(ap.NotPassive, match=r"sharp window with parameter 10\.0"):
        ap.check_passive(model, dt, 4000, np.linspace(0.5, 1.5, s.n_c))


def test_knobs_converge_to_the_exact_model(lattice):
    s, dt, spectrum, load, masses = lattice
    steps = 400
    s.system.observed = s.coarse
    reference = it.CentralDifference(dt).run(s.system, load, steps, energies=False).observed

    def error(model):
        history = it.CentralDifference(dt).run(model.system, model.load(load), steps, energies=False)
        return trajectory_error(history.observed, reference, steps + 1)

    n_f = len(s.floating)
    assert error(ap.craig_bampton(s, n_f, spectrum=spectrum)) < 1e-11
    assert error(ap.block_krylov(s, n_f)) < 1e-11
    assert error(ap.block_krylov(s, n_f, start="load", load=load.pattern)) < 1e-11
    for name, knobs, options in [("damped_bath", (10.0, 100.0, 1000.0), {}),
                                 ("window", (10.0, 40.0, 160.0), dict(kind="gaussian")),
                                 ("craig_bampton", (4, 16, 40), dict(by="participation"))]:
        errors = [error(ap.make(name, s, k, dt=dt, spectrum=spectrum, **options)) for k in knobs]
        assert errors[0] > errors[1] > errors[2], (name, errors)


def test_full_velocity_kernel_is_exact_and_registry(lattice):
    s, dt, spectrum, load, masses = lattice
    steps = 300
    s.system.observed = s.coarse
    reference = it.CentralDifference(dt).run(s.system, load, steps, energies=False).observed
    model = ap.window(s, steps * dt, dt=dt, kind="sharp", spectrum=spectrum)   # the whole history kept
    history = it.CentralDifference(dt).run(model.system, model.load(load), steps, energies=False)
    assert trajectory_error(history.observed, reference, steps + 1) < 1e-11
    assert set(ap.APPROXIMATIONS) >= {"guyan", "craig_bampton", "block_krylov", "damped_bath", "window",
                                      "exponential_sum", "sharp_cut", "lumped_static"}
    with pytest.raises(pc.InputError, match="unknown"):
        ap.make("pade", s, 3)
