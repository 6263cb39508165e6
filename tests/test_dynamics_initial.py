"""Initial displacement and velocity fields ([[dynamics.initial]], issue 22 item 7): the exact model
started from a fine state is level 0 at the retained DOFs; Guyan's initial_error is the M-norm of
u_f - T u_c (measured independently), large for a rough field, smaller for a smooth one; a uniform
velocity of an unsupported body is a rigid translation; a free vibration keeps level 0's energy,
0.5 v^T M v; the shipped plate_initial_bump.toml runs and its report shows the initial error.
The bad inputs are tests/test_bad_dynamics.py's (REFUSED, "initial fields").
"""
from __future__ import annotations

import copy
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from peri_cg.app import pipeline
from peri_cg.app import scene as scenes
from peri_cg.dynamics import approximations as ap
from peri_cg.dynamics import integrators as it
from peri_cg.dynamics import kernels as kr
from peri_cg.dynamics import loads as ld
from peri_cg.dynamics.integrators import History
from peri_cg.dynamics.study import Runner, initial_error
from peri_cg.examples import scalar_lattice

pytestmark = pytest.mark.petsc
REPO = Path(__file__).resolve().parents[1]
CSV = 1e-11   # round-off as the CSV files hold it: 13 significant digits (dynamics_files.write_csv)


@pytest.fixture(scope="module")
def lattice(PETSc):
    """6 x 6 free nodes of the scalar wave lattice in a clamped collar; level 1 (exact) keeps every other node."""
    case = scalar_lattice(n=6)
    return case, 0.5 / np.sqrt(case.system.lambda_max())


def gaussian(case, width: float) -> np.ndarray:
    """A smooth field on the lattice's free nodes: exp(-|x - c|^2 / (2 width^2)), c the body's centre."""
    x = case.body.points[case.free]
    return np.exp(-0.5 * np.sum((x - case.body.points.mean(axis=0)) ** 2, axis=1) / width ** 2)


def runs(case, dt, initial: ld.Initial, steps: int = 300):
    """(level 0's history at level 1's retained DOFs, the exact model's row and history) from `initial`, no load."""
    s, load = case.split, ld.no_load(case.system.n)
    runner = Runner(it.CentralDifference(dt), load, steps, steps // 4, level=0, initial=initial)
    runner.level0(case.system, np.arange(case.system.n))
    reference = runner.reference
    level = Runner(it.CentralDifference(dt), load, steps, steps // 4, level=1, initial=initial, mass=runner.mass,
                   reference=History(reference.times, reference.observed[:, s.coarse]))
    row = level.coarse(lambda: ap.from_modal(kr.exact_markovian(s), "-"))
    return reference.observed[:, s.coarse], row, level.last


@pytest.mark.parametrize("field", ["displacement", "velocity"])
def test_the_exact_model_started_from_a_fine_state_is_level_0(lattice, field):
    """Started from its coordinates y = (u_c, Psi^T M_f (u_f - T u_c)) of a rough (random) fine state,
    the exact Markovian model is level 0 at the retained DOFs at every step, and holds all of the state."""
    case, dt = lattice
    x = np.random.default_rng(7).standard_normal(case.system.n)
    initial = ld.Initial(u0=x) if field == "displacement" else ld.Initial(v0=x)
    fine, row, history = runs(case, dt, initial)
    scale = np.linalg.norm(fine, axis=1).max()
    assert scale > 0 and np.linalg.norm(fine[1:] - fine[0], axis=1).max() > 0.1 * scale   # it moves
    per_step = np.linalg.norm(history.observed - fine, axis=1) / scale
    assert per_step.max() <= 1e-11, per_step.max()
    assert row.error_long <= 1e-11 and row.initial_error <= 1e-12, (row.error_long, row.initial_error)


def test_guyan_initial_error_is_the_static_residual(lattice):
    """Guyan (consistent, lumped) and the lumped static model hold only the static part T u_c: their
    initial_error is ||u_f - T u_c||_M / ||u||_M, computed here from the split; over 1 % for a rough
    field, less for a smooth Gaussian; Craig-Bampton with every mode holds it all."""
    case, _ = lattice
    s, M = case.split, case.system.M
    rough = np.random.default_rng(3).standard_normal(case.system.n)
    smooth = gaussian(case, 2.5)

    def analytic(u):
        r = u[s.floating] - s.T @ u[s.coarse]
        return np.sqrt(r @ (s.M_f * r) / (u @ (M * u)))

    models = [ap.guyan(s), ap.guyan(s, mass="lumped"), ap.lumped_static(s, case.level_masses())]
    for u in (rough, smooth):
        for model in models:
            for initial in (ld.Initial(u0=u), ld.Initial(v0=u), ld.Initial(u, 0.5 * u)):
                measured = initial_error(initial, model.start, model.lift, M)
                assert abs(measured - analytic(u)) <= 1e-12 * analytic(u), (model.name, measured, analytic(u))
    assert analytic(rough) > 0.01 and analytic(smooth) < analytic(rough), (analytic(rough), analytic(smooth))
    full = ap.craig_bampton(s, len(s.floating))
    assert initial_error(ld.Initial(u0=rough), full.start, full.lift, M) <= 1e-12
    assert np.isnan(initial_error(ld.Initial(), full.start, full.lift, M))  # no initial field


def bar(**dynamics) -> dict:
    """A 1D bar of 26 nodes clamped on the left, level 1, released from a smooth initial field."""
    return {"scene": {"name": "bar_initial", "dimension": 1},
            "body": {"kind": "grid", "extent": [1.0], "spacing": 0.04},
            "horizon": {"factor": 3.015},
            "material": [{"name": "m", "law": "bond_based", "youngs_modulus": 1.0, "density": 2.0}],
            "region": [{"name": "left", "box": [[0.0], [0.09]]}],
            "boundary": [{"region": "left", "displacement": [0.0]}],
            "coarsening": {"levels": 1},
            "dynamics": {"integrator": "central_difference", "steps": 200, "passivity_steps": 200, **dynamics}}


def run(data: dict, out: Path) -> dict:
    return pipeline.run(scenes.parse(copy.deepcopy(data), "initial.toml"), str(out))


def table(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], float)


def test_a_uniform_velocity_of_an_unsupported_body_is_a_rigid_translation(PETSc, tmp_path):
    """No [[boundary]], no load: v0 uniform on every node gives u(t) = v t at level 0 (a translation
    strains no bond); the history node defaults to the initial region's centroid."""
    v = np.array([0.6, -0.4])
    data = {"scene": {"name": "free_plate", "dimension": 2},
            "body": {"kind": "grid", "extent": [1.0, 0.5], "spacing": 0.1},
            "horizon": {"factor": 3.015},
            "material": [{"name": "m", "law": "bond_based", "youngs_modulus": 1.0, "density": 1.0,
                          "plane": "stress"}],
            "dynamics": {"integrator": "central_difference", "steps": 50,
                         "initial": [{"field": "velocity", "region": "all", "direction": [0.3, -0.2],
                                      "amplitude": 2.0}]}}
    report = run(data, tmp_path)
    header, values = table(tmp_path / "dynamics_history.csv")
    t = values[:, 0]
    assert len(header) == 3 and all(h.startswith("level 0 node ") for h in header[1:]), header  # the centroid
    for a in range(2):
        u = values[:, 1 + a]
        assert np.abs(u - v[a] * t).max() <= CSV * abs(v[a]) * t[-1], (a, np.abs(u - v[a] * t).max())
    assert report["dynamics"]["rows"][0]["energy_drift"] < 1e-12


def test_a_free_vibration_keeps_half_v_m_v(PETSc, tmp_path):
    """No load, an initial Gaussian velocity: level 0's stored energy (kinetic + strain) starts at
    0.5 v^T M v (M = rho V of the free nodes, computed from the body) and stays there to round-off
    (the report's energy_drift; the CSV's to its 13 digits)."""
    entry = {"field": "velocity", "region": "all", "direction": [1.0], "amplitude": 0.3, "profile": "gaussian",
             "centre": [0.6], "width": 0.1}
    data = bar(initial=[entry], model=[{"approximation": "exact"}, {"approximation": "guyan"}])
    report = run(data, tmp_path)
    body = scenes.build(scenes.parse(copy.deepcopy(data), "initial.toml")).body
    x = body.points[:, 0]
    free = x > 0.09
    v = 0.3 * np.exp(-0.5 * (x - 0.6) ** 2 / 0.1 ** 2)
    expected = 0.5 * np.sum(2.0 * body.volumes[free] * v[free] ** 2)
    header, values = table(tmp_path / "dynamics_energy.csv")
    stored = values[:, header.index("level 0 kinetic")] + values[:, header.index("level 0 strain")]
    assert abs(stored[0] - expected) <= CSV * expected, (stored[0], expected)
    assert np.abs(stored - expected).max() <= CSV * expected
    rows = {r["method"]: r for r in report["dynamics"]["rows"]}
    assert rows["level 0"]["energy_drift"] < 1e-12 and rows["level 0"]["initial_error"] == 0.0
    assert rows["exact markovian"]["error_long"] < 1e-11 and rows["exact markovian"]["initial_error"] < 1e-12
    assert rows["guyan"]["initial_error"] > 1e-3


def test_the_shipped_initial_bump_scene(PETSc, tmp_path):
    """plate_initial_bump.toml: the exact model is level 0 (and holds the whole bump), Guyan holds
    part of it; report.md's dynamics table has the initial error column."""
    report = pipeline.run(scenes.load(str(REPO / "data" / "scenes" / "plate_initial_bump.toml")), str(tmp_path))
    rows = {r["method"]: r for r in report["dynamics"]["rows"]}
    assert report["dynamics"]["initial"] == ["displacement"] and not report["warnings"], report["warnings"]
    assert rows["exact markovian"]["error_long"] < 1e-11 and rows["exact markovian"]["initial_error"] < 1e-12
    assert 0.01 < rows["guyan"]["initial_error"] < 1
    assert "| initial error |" in (tmp_path / "report.md").read_text()
    assert json.loads((tmp_path / "report.json").read_text())["dynamics"]["rows"][0]["initial_error"] == 0.0
