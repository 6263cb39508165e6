"""Coarse dynamics that pay per simulated time (issue 22 items 1-4): each model at its own stable
step (resampled to level 0's times), sparse coarse operators, condensed (Guyan) masses consistent
and lumped with their own limits, k SLEPc modes, and a shared decomposition charged once."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as la
from conftest import bar_scene

import peri_cg as pc
from peri_cg import coarsening as cg
from peri_cg.dynamics import approximations as ap
from peri_cg.dynamics import integrators as it
from peri_cg.dynamics import kernels as kr
from peri_cg.dynamics import loads as ld
from peri_cg.dynamics import study
from peri_cg.dynamics.systems import free_system
from peri_cg.model.assembly import stiffness_parts

pytestmark = pytest.mark.petsc


def chain(method="exact", levels=3, n=161):
    """A 1D scalar wave chain (spacing 1, horizon 3), clamped at its 3 left nodes, a pulse on the right end."""
    body = pc.grid([float(n)], 1.0)
    n = body.n_nodes
    law = pc.Diffusion(1.0)
    bonds = pc.find_bonds(body, 3.0 * (1 + 1e-9))
    K = pc.stiffness(body, bonds, law)
    M = pc.lumped_mass(body, law)
    clamped, end = np.arange(3), np.array([n - 1])
    options = {} if method == "exact" else dict(parts=stiffness_parts(body, bonds, law), radius=2,
                                                 exact_when_dense=False)
    hierarchy = cg.coarsen(body, K, 1, levels, keep=np.concatenate([clamped, end]), method=method, mass=M,
                           **options)
    system, free = free_system(K, M, clamped)
    pattern = np.zeros(system.n)
    pattern[np.searchsorted(free, n - 1)] = 1.0
    return hierarchy, system, free, ld.Load(pattern, ld.Pulse(1.0, 60.0, 8.0))


@pytest.fixture(scope="module")
def exact_chain(PETSc):
    return chain()


def runner(system, load, fraction, end=400.0, step="own"):
    dt = fraction * system.critical_step()
    steps = int(np.ceil(end / dt))
    return study.Runner(it.CentralDifference(dt), load, steps, steps // 4, level=0, step=step, fraction=fraction,
                        repeats=1)


def test_the_coarse_critical_step_grows_with_the_level(exact_chain):
    """Guyan's limit with the lumped condensed mass grows with the level, roughly 2^m in 1D (measured
    1.47, 2.11, 4.18 x level 0's on levels 1-3: a horizon of 3h bounds omega_max of the fine chain
    below its 2/h, so the first level gains less), the consistent one less (a consistent mass raises
    omega_max); each is computed with its own lambda_max and respected."""
    hierarchy, system, free, load = exact_chain
    limit0 = system.critical_step()
    lumped, consistent = [limit0], [limit0]
    for m in (1, 2, 3):
        s = kr.level_split(hierarchy, m, system, free)
        for kind, out in (("lumped", lumped), ("consistent", consistent)):
            model = ap.guyan(s, mass=kind)
            M = np.diag(model.system.M) if model.system.lumped else model.system.M
            expected = 2.0 / np.sqrt(la.eigvalsh(kr.dense(model.system.K), M)[-1])
            assert model.system.critical_step() == pytest.approx(expected, rel=1e-10)
            out.append(model.system.critical_step())
            with pytest.raises(it.StepTooLarge):       # respected: a step just above it is refused
                it.CentralDifference(1.001 * out[-1]).run(model.system, model.load(load), 2)
    growth = np.array(lumped[1:]) / np.array(lumped[:-1])
    assert np.all(growth > 1.3) and np.all(growth < 2.4), growth
    assert all(lumped[m] >= 2 ** (m - 1) * limit0 for m in (1, 2, 3)), np.array(lumped) / limit0
    assert np.all(np.array(consistent[1:]) > np.array(consistent[:-1]))
    assert np.all(np.array(consistent) <= np.array(lumped) * (1 + 1e-12))


def test_own_step_agrees_with_the_common_step_to_the_time_error(exact_chain):
    """Guyan (lumped mass) on level 2 at its own step vs at level 0's: both stable (energy balance
    to round-off); their difference, resampled to level 0's times, falls as dt^2 (factor ~4 when
    dt_fraction is halved)."""
    hierarchy, system, free, load = exact_chain
    s = kr.level_split(hierarchy, 2, system, free)
    gaps = []
    for fraction in (0.4, 0.2):
        rows = {}
        for step in ("own", "common"):
            r = runner(system, load, fraction, step=step)
            r.level0(system, s.coarse)
            row = r.coarse(lambda: ap.guyan(s, mass="lumped"))
            assert row.energy_drift < 1e-10
            rows[step] = (row, r.last.observed)
        own, common = rows["own"][0], rows["common"][0]
        assert own.dt > 1.5 * common.dt and own.steps < common.steps
        assert own.dt == pytest.approx(fraction * own.critical_step, rel=1e-12)
        assert own.cost_ratio > 0 and own.seconds_per_time > 0
        assert own.work_ratio == pytest.approx(common.work_ratio * common.dt / own.dt, rel=1e-12)
        diff = np.abs(rows["own"][1] - rows["common"][1]).max() / np.abs(rows["common"][1]).max()
        assert abs(own.error_long - common.error_long) <= 2 * diff + 1e-12
        gaps.append(diff)
    assert 2.5 < gaps[0] / gaps[1] < 5.5, gaps


def test_the_exact_model_keeps_level_0s_step(exact_chain):
    hierarchy, system, free, load = exact_chain
    s = kr.level_split(hierarchy, 1, system, free)
    r = runner(system, load, 0.5)
    level0 = r.level0(system, s.coarse)
    row = r.coarse(lambda: ap.from_modal(kr.exact_markovian(s), "-"))
    assert row.dt == level0.dt and row.steps == level0.steps and row.error_long <= 1e-11


def test_a_sparse_level_runs_like_its_densified_operator(PETSc):
    """The localized level stores K^m sparse: lumped static, Guyan (both masses), Craig-Bampton, the
    damped bath, block Krylov and a Gaussian window step with its sparse product, and their
    trajectories equal those of the same operator densified to 1e-12."""
    hierarchy, system, free, load = chain("localized", levels=2, n=321)
    sparse, dense = (kr.level_split(hierarchy, 2, system, free, densify=d) for d in (False, True))
    assert hasattr(sparse.static, "tocsr") and isinstance(dense.static, np.ndarray)
    assert np.abs(sparse.static.toarray() - dense.static).max() == 0
    assert sparse.static.nnz < sparse.n_c ** 2 / 3          # sparser than the densify threshold
    dt = 0.4 * system.critical_step()
    masses = np.repeat(hierarchy.nodal_mass(2), 1)[np.isin(hierarchy[2].nodes, free)]
    spectrum = kr.modes(sparse)
    builds = [lambda s: ap.lumped_static(s, masses), lambda s: ap.guyan(s, mass="lumped"),
              lambda s: ap.guyan(s), lambda s: ap.craig_bampton(s, 4, spectrum=spectrum),
              lambda s: ap.damped_bath(s, 50.0, spectrum=spectrum), lambda s: ap.block_krylov(s, 8),
              lambda s: ap.window(s, 20.0, dt, spectrum=spectrum)]
    for build in builds:
        a, b = build(sparse), build(dense)
        assert hasattr(a.system.K, "tocsr"), a.name
        ha = it.CentralDifference(dt).run(a.system, a.load(load), 600)
        hb = it.CentralDifference(dt).run(b.system, b.load(load), 600)
        scale = np.abs(hb.observed).max()
        assert scale > 0 and np.abs(ha.observed - hb.observed).max() <= 1e-12 * scale, a.name


def test_a_split_without_static_modes_gives_guyan_lumped_and_lumped_static_exactly(PETSc):
    """Without the dense T (static_modes=False: T applied by MUMPS solves with K_ff), the lumped
    condensed mass, the load's projection and the trajectories of Guyan lumped and lumped static equal
    those of the split with T to 1e-12, on a sparse level and an exact one; the consistent mass, which
    needs T, is refused with the reason; the stage asks for T only where a level's models need it."""
    for method, levels, n in (("localized", 2, 321), ("exact", 2, 161)):
        hierarchy, system, free, load = chain(method, levels=levels, n=n)
        with_T, without = (kr.level_split(hierarchy, 2, system, free, static_modes=t) for t in (True, False))
        assert without.T is None and with_T.T is not None
        x = np.random.default_rng(0).standard_normal(with_T.n_c)
        assert np.allclose(without.static_modes(x), with_T.T @ x, rtol=0, atol=1e-12 * np.abs(with_T.T @ x).max())
        mass = [ap.condensed_mass(s, "lumped") for s in (with_T, without)]
        assert np.abs(mass[0] - mass[1]).max() <= 1e-12 * mass[0].max()
        dt = 0.4 * system.critical_step()
        masses = hierarchy.nodal_mass(2)[np.isin(hierarchy[2].nodes, free)]
        for build in (lambda s: ap.guyan(s, mass="lumped"), lambda s: ap.lumped_static(s, masses)):
            a, b = build(without), build(with_T)
            ha = it.CentralDifference(dt).run(a.system, a.load(load), 600)
            hb = it.CentralDifference(dt).run(b.system, b.load(load), 600)
            scale = np.abs(hb.observed).max()
            assert scale > 0 and np.abs(ha.observed - hb.observed).max() <= 1e-12 * scale, (method, a.name)
        with pytest.raises(pc.InputError, match="needs the static modes T"):
            ap.guyan(without)
    spec = lambda name, mass=None: {"approximation": name, "levels": [1], "options": {"mass": mass} if mass else {}}  # noqa: E731
    assert not ap.level_needs_static_modes([spec("guyan", "lumped"), spec("lumped_static")], 1)
    assert ap.level_needs_static_modes([spec("guyan", "lumped"), spec("guyan")], 1)
    assert not ap.level_needs_static_modes([spec("craig_bampton")], 2)


def test_k_slepc_modes_match_dense_eigh(exact_chain):
    hierarchy, system, free, load = exact_chain
    s = kr.level_split(hierarchy, 1, system, free)
    k = 12
    w_s, P_s = kr.modes(s, k, method="slepc")
    w_d, P_d = kr.modes(s, k, method="dense")
    assert np.abs(w_s - w_d).max() <= 1e-10 * w_d.max()
    overlap = P_s.T @ (s.M_f[:, None] * P_d)            # M-orthonormal, the same vectors up to sign
    assert np.abs(np.abs(overlap) - np.eye(k)).max() <= 1e-8


def test_a_shared_decomposition_is_charged_once(tmp_path, PETSc):
    """In a scene: the models using a level's fixed-interface modes show the decomposition as shared
    (its seconds in shared_setup_seconds, not in their own set-up); Craig-Bampton lowest computes its
    own k modes and shares nothing."""
    from peri_cg.app import pipeline, scene
    from peri_cg.app.stages import dynamics as stage

    data = bar_scene("pay", 0.01, 0.03, 2, {
        "integrator": "central_difference", "end_time": 1.0, "passivity_steps": 200,
        "load": [{"region": "right", "direction": [1.0], "function": "pulse", "amplitude": 1.0, "centre": 0.2,
                  "width": 0.03}],
        "model": [{"approximation": "exact", "levels": [1]},
                  {"approximation": "damped_bath", "parameter": 10.0, "levels": [1]},
                  {"approximation": "craig_bampton", "parameter": 8, "levels": [1]},
                  {"approximation": "guyan", "mass": "lumped", "levels": [1, 2]}]})
    written = []
    original = stage.write_outputs
    stage.write_outputs = lambda *a, **k: written.append(a)
    try:
        report = pipeline.run(scene.parse(data, "pay.toml"), str(tmp_path))
    finally:
        stage.write_outputs = original
    d = report["dynamics"]
    rows = {(r["method"], r["level"]): r for r in d["rows"]}
    shared = d["shared_setup_seconds"]["level 1"]
    assert shared > 0 and list(d["shared_setup_seconds"]) == ["level 1"]
    for key in (("exact markovian", 1), ("damped bath", 1)):
        assert rows[key]["shared_setup_seconds"] == shared and rows[key]["setup_seconds"] < shared + 1.0
    cb = rows[("craig-bampton lowest", 1)]
    assert cb["shared_setup_seconds"] == 0 and cb["n_aux"] == 8
    g1, g2 = rows[("guyan lumped", 1)], rows[("guyan lumped", 2)]
    assert d["step"] == "own" and g2["dt"] > g1["dt"] > d["dt"] and g2["steps"] < g1["steps"] < d["steps"]
    assert rows[("exact markovian", 1)]["dt"] == d["dt"] and rows[("exact markovian", 1)]["error_long"] < 1e-11
    assert all(len(h.observed) == d["steps"] + 1 for *_, h in written[0][1])   # resampled to level 0's times
