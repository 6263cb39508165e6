"""dynamics/cutoff.py: which case a scene is in (issue 22), the load's spectrum against a level's
cut-off, checked on a 1D bar (a scalar wave chain) against the measured Guyan errors."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.special import erfinv

import peri_cg as pc
from peri_cg import coarsening as cg
from peri_cg.dynamics import approximations as ap
from peri_cg.dynamics import cutoff
from peri_cg.dynamics import integrators as it
from peri_cg.dynamics import kernels as kr
from peri_cg.dynamics import loads as ld
from peri_cg.dynamics import study
from peri_cg.dynamics.integrators import History
from peri_cg.dynamics.systems import free_system

pytestmark = pytest.mark.petsc


@pytest.fixture(scope="module")
def bar(PETSc):
    """A 1D chain of 161 nodes (spacing 1, horizon 3), clamped at its 3 left nodes, a point load on
    the right end; level 1 of the exact hierarchy (79 retained, 79 floating DOFs)."""
    body = pc.grid([161.0], 1.0)
    n = body.n_nodes
    law = pc.Diffusion(1.0)
    K = pc.stiffness(body, pc.find_bonds(body, 3.0 * (1 + 1e-9)), law)
    M = pc.lumped_mass(body, law)
    clamped = np.arange(3)
    hierarchy = cg.coarsen(body, K, 1, 1, keep=np.concatenate([clamped, [n - 1]]), mass=M)
    system, free = free_system(K, M, clamped)
    pattern = np.zeros(system.n)
    pattern[np.searchsorted(free, n - 1)] = 1.0
    return system, kr.level_split(hierarchy, 1, system, free), pattern


def guyan_error(system, s, pattern, sigma):
    """(Case, Guyan's long-window error) for a Gaussian pulse of width sigma, two transits after it."""
    load = ld.Load(pattern, ld.Pulse(1.0, 6 * sigma, sigma))
    dt = 0.5 * system.critical_step()
    steps = int(np.ceil((6 * sigma + 320.0) / dt))
    runner = study.Runner(it.CentralDifference(dt), load, steps, steps // 4, level=0, step="own", fraction=0.5,
                          repeats=1)
    row0 = runner.level0(system, np.arange(system.n))
    reference = History(runner.reference.times, runner.reference.observed[:, s.coarse])
    level = study.Runner(it.CentralDifference(dt), load, steps, steps // 4, level=1, step="own", fraction=0.5,
                         repeats=1, reference=reference, seconds_per_time0=row0.seconds_per_time)
    row = level.coarse(lambda: ap.guyan(s, mass="consistent"))
    return cutoff.classify(load.function, runner.reference.times, s, 1), row.error_long


def test_the_load_frequency_of_a_gaussian_pulse():
    """|G(w)|^2 of a Gaussian of width sigma is exp(-w^2 sigma^2): 99 % of its energy lies below
    erfinv(0.99) / sigma."""
    times = np.arange(4000) * 0.05
    for sigma in (1.0, 4.0):
        w = cutoff.load_frequency(ld.Pulse(3.0, 40.0, sigma), times)
        assert w == pytest.approx(erfinv(0.99) / sigma, rel=1e-3)
        assert cutoff.load_frequency(ld.Pulse(3.0, 40.0, sigma), times, fraction=0.5) == pytest.approx(
            erfinv(0.5) / sigma, rel=1e-3)
    with pytest.raises(ValueError, match="zero over the run"):
        cutoff.load_frequency(lambda t: 0.0, times)


def test_the_cutoff_is_the_lowest_fixed_interface_frequency(bar, monkeypatch):
    """sqrt(lambda_min(K_ff, M_f)), dense and by SLEPc alike, below level 0's omega_max."""
    system, s, _ = bar
    omega2, _ = kr.modes(s)
    dense = cutoff.level_cutoff(s)
    assert dense == pytest.approx(np.sqrt(omega2[0]), rel=1e-10)
    monkeypatch.setattr(cutoff, "DENSE", 0)
    assert cutoff.level_cutoff(s) == pytest.approx(dense, rel=1e-8)
    assert dense < 2.0 / system.critical_step()


def test_smooth_pulse_below_sharp_above_as_guyan_measures(bar):
    """A smooth pulse (sigma = 32) lies below level 1's cut-off and Guyan is accurate there (long
    error ~1e-3); a sharp one (sigma = 2) excites frequencies above it and Guyan is not (~0.2)."""
    system, s, pattern = bar
    smooth, smooth_error = guyan_error(system, s, pattern, 32.0)
    sharp, sharp_error = guyan_error(system, s, pattern, 2.0)
    assert smooth.below and smooth.ratio < 0.2
    assert not sharp.below and sharp.ratio > 1.0
    assert smooth_error < 1e-2 < 0.1 < sharp_error, (smooth_error, sharp_error)
    assert smooth.sentence().startswith("the load's spectrum (99 % below ")
    assert "lies well below level 1's cut-off" in smooth.sentence() and "can be accurate" in smooth.sentence()
    assert smooth.static_error == smooth.ratio**2 and smooth_error <= 3 * smooth.static_error
    assert "no coarse model of this level can be both cheap and accurate" in sharp.sentence()
    assert sharp.as_dict()["below"] is False and sharp.as_dict()["sentence"] == sharp.sentence()


def test_the_sentences():
    """One line each, numbers with two digits and a plain exponent."""
    assert cutoff.Case(3, 9.1e3, 7.2e4).sentence() == (
        "the load's spectrum (99 % below 9.1e3 rad/s) lies well below level 3's cut-off 7.2e4 rad/s: "
        "coarse models can be accurate (static condensation about 2e-02)")
    assert cutoff.Case(3, 2.1e4, 8.7e4).sentence() == (
        "the load's spectrum (99 % below 2.1e4 rad/s) lies below level 3's cut-off 8.7e4 rad/s but near it "
        "(ratio 0.24): static condensation errs about 6e-02; accuracy needs the floating block's modes "
        "(craig_bampton, block_krylov) or a finer level")
    assert cutoff.Case(3, 6.1e5, 7.2e4).sentence() == (
        "the load's spectrum (99 % below 6.1e5 rad/s) excites frequencies above level 3's cut-off 7.2e4 rad/s: "
        "no coarse model of this level can be both cheap and accurate")
    assert cutoff.rate(9.09e-1) == "9.1e-1"
