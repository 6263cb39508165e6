"""Scenes with [dynamics] (app/stages/dynamics.py) end to end, their errors, and the heat scene's time step."""
from __future__ import annotations

import copy
import csv
import json
import pathlib
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import scipy.linalg as la
from conftest import bar_scene

from peri_cg.app import pipeline, scene
from peri_cg.app.scene import SceneError

SCENES = pathlib.Path(__file__).resolve().parents[1] / "data" / "scenes"


@pytest.fixture(scope="module")
def bar_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bar_pulse")
    report = pipeline.run(scene.load(str(SCENES / "bar_pulse_dynamics.toml")), str(out))
    return out, report


def test_exact_coarse_dynamics_equals_level_0_and_the_files_exist(bar_run):
    out, report = bar_run
    rows = report["dynamics"]["rows"]
    assert rows[0]["method"] == "level 0" and rows[0]["level"] == 0
    exact = [r for r in rows if r["method"] == "exact markovian"]
    assert sorted(r["level"] for r in exact) == [1, 2]
    assert max(r["error_long"] for r in exact) <= 1e-11
    assert all(r["energy_drift"] <= 1e-8 for r in rows)
    assert all(r["error_long"] > 1e-4 for r in rows if r["method"] == "guyan")  # an approximation, visibly
    # The histories at the kept nodes: the exact models' columns are level 0's to round-off.
    with open(out / "dynamics_history.csv") as f:
        table = list(csv.reader(f))
    header, values = table[0], np.array(table[1:], dtype=float)
    level0 = [j for j, name in enumerate(header) if name.startswith("level 0 ")]
    assert len(level0) == 3
    for j in level0:
        scale = np.abs(values[:, j]).max()
        assert scale > 0
        for level in (1, 2):
            k = header.index(header[j].replace("level 0", f"exact markovian (-) level {level}"))
            assert np.abs(values[:, k] - values[:, j]).max() <= 1e-11 * scale
    for name in ("dynamics_history.png", "dynamics_energy.csv", "dynamics_energy.png", "report.md",
                 "dynamics_error_vs_runtime.json", "dynamics_error_vs_runtime.png", "dynamics_level_0.pvd"):
        assert (out / name).is_file(), name
    entries = [d.get("file") for d in ET.parse(out / "dynamics_exact_markovian_level_2.pvd").iter("DataSet")]
    assert 2 <= len(entries) <= 20 and all((out / e).is_file() for e in entries)
    assert len(json.loads((out / "dynamics_error_vs_runtime.json").read_text())) == len(rows)
    with open(out / "dynamics_energy.csv") as f:
        assert {"level 0 kinetic", "level 0 strain", "level 0 work"} <= set(next(csv.reader(f)))
    assert "| exact | - | 2 |" in (out / "report.md").read_text()  # the scene's name (issue 22 item 7)


def test_each_level_says_which_case_the_load_is_in(bar_run):
    """report.json's dynamics.cases: the pulse's spectrum against each level's cut-off (the floating
    block's lowest frequency), recomputed here with a dense eigh, and the sentence among the notes.
    The bar's pulse (width 5e-6 s) lies below both levels' cut-offs but near them (ratios 0.47 and
    0.69): Guyan's long-window errors are about the predicted (omega_p / omega_f)^2, within 5x."""
    from peri_cg.dynamics import kernels as kr
    from peri_cg.dynamics.cutoff import load_frequency

    out, report = bar_run
    cases = {c["level"]: c for c in report["dynamics"]["cases"]}
    assert sorted(cases) == [1, 2]
    pulse = lambda t: np.exp(-0.5 * ((t - 4.0e-5) / 5.0e-6) ** 2)  # noqa: E731  (the scene's load function)
    times = np.arange(report["dynamics"]["steps"] + 1) * report["dynamics"]["dt"]
    assert cases[1]["load_frequency"] == pytest.approx(load_frequency(pulse, times), rel=1e-2)
    assert cases[2]["cutoff"] < cases[1]["cutoff"]  # a coarser level floats more and resolves less
    for m, case in cases.items():
        assert case["below"] == (case["load_frequency"] < case["cutoff"])
        assert any(note == f"dynamics, level {m}: {case['sentence']}" for note in report["notes"])
    guyan = {r["level"]: r["error_long"] for r in report["dynamics"]["rows"] if r["method"] == "guyan"}
    for m, error in guyan.items():
        assert cases[m]["below"] and "but near it" in cases[m]["sentence"], cases[m]
        assert cases[m]["static_error"] / 5 <= error <= 5 * cases[m]["static_error"], (cases[m], error)


def small_bar(**dynamics) -> dict:
    data = bar_scene("small_bar", 0.02, 0.06, 1, {
        "integrator": "central_difference", "steps": 300,
        "load": [{"region": "right", "direction": [1.0], "function": "pulse", "amplitude": 1.0, "centre": 0.2,
                  "width": 0.03}]})
    data["dynamics"].update(dynamics)
    return data


@pytest.mark.parametrize("change, field", [
    ({"integrator": "leapfrog"}, "dynamics.integrator"),
    ({"dt_fraction": 1.5}, "dynamics.dt_fraction"),
    ({"dt": 10.0}, "dynamics.dt"),
    ({"mass": "consistent"}, "dynamics.mass"),
    ({"integrator": "crank_nicolson"}, "dynamics.integrator"),
    ({"model": [{"approximation": "craig_bampton"}]}, "dynamics.model[0].parameter"),
    ({"model": [{"approximation": "sharp_cut", "parameter": 6}]}, "dynamics.model[0]"),
])
def test_a_bad_dynamics_section_names_its_field(tmp_path, change, field):
    with pytest.raises(SceneError) as error:
        pipeline.run(scene.parse(small_bar(**change), "small.toml"), str(tmp_path))
    assert f"small.toml: {field}" in str(error.value)
    if "sharp_cut" in str(change):
        assert "'sharp_cut' with parameter 6" in str(error.value) and "not passive" in str(error.value)


def test_a_prescribed_displacement_drives_level_0_and_the_exact_model(tmp_path):
    data = small_bar(model=[{"approximation": "exact"}], load=[],
                     prescribed=[{"region": "right", "direction": [1.0], "function": "ramp", "amplitude": 1e-3,
                                  "duration": 0.5}])
    rows = pipeline.run(scene.parse(data, "small.toml"), str(tmp_path))["dynamics"]["rows"]
    assert rows[1]["error_long"] <= 1e-11


def test_heat_scene_reports_the_forward_euler_limit(tmp_path):
    data = {"scene": {"name": "heat", "dimension": 2},
            "body": {"kind": "grid", "extent": [0.4, 0.2], "spacing": 0.02},
            "horizon": {"factor": 3.015},
            "material": [{"name": "c", "law": "diffusion", "conductivity": 50.0, "density": 3.5e6}],
            "region": [{"name": "hot", "box": [[0.0, 0.0], [0.06, 0.2]]}],
            "boundary": [{"region": "hot", "displacement": [100.0]}],
            "coarsening": {"levels": 1}, "outputs": {"stability": True}}
    sc = scene.parse(copy.deepcopy(data), "heat.toml")
    runner = pipeline.Runner(sc, str(tmp_path), __import__("petsc4py.PETSc").PETSc.COMM_WORLD)
    report = runner.run()
    level0 = runner.hierarchy[0]
    K = level0.K.toarray()
    M = np.repeat(runner.hierarchy.nodal_mass(0), 1)
    expected = 2.0 / la.eigvalsh(K, np.diag(M))[-1]
    spectrum = report["levels"][0]["stability"]
    assert spectrum["critical_time_step"] == pytest.approx(expected, rel=1e-8)
    assert spectrum["time_step_rule"].startswith("forward Euler") and spectrum["omega_max"] is None
    assert "forward Euler 2/lambda_max(M^-1 K)" in (tmp_path / "report.md").read_text()
