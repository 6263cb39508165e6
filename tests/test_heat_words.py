"""Nonlocal diffusion speaks of heat (issue 21 §6): a diffusion scene's boundary keys are
temperature, heat_rate and heat_source; its report, figure and VTU fields say temperature and heat
rate, with no unit the scene does not give. A solid's names still work in a diffusion scene, with a
deprecation warning (report.json, `check`'s stderr); a solid scene refuses the heat keys; heat_flux
is refused everywhere, naming what to write instead."""
from __future__ import annotations

import copy
import json

import meshio
import numpy as np
import pytest

from peri_cg.app import scene as scenes
from test_bad_inputs import BASE, fresh_logging, mutate, run_cli, write_scene  # noqa: F401 (fixture)

pytestmark = pytest.mark.petsc

HEAT = {
    "scene": {"name": "heat", "dimension": 2},
    "body": {"kind": "grid", "extent": [0.4, 0.2], "spacing": 0.02},
    "horizon": {"factor": 3.015},
    "material": [{"name": "c", "law": "diffusion", "conductivity": 50.0, "density": 3.5e6}],
    "crack": [{"segment": [[0.2, 0.0], [0.2, 0.12]]}],
    "region": [{"name": "hot", "box": [[0.0, 0.0], [0.06, 0.2]]}, {"name": "cold", "box": [[0.34, 0.0], [0.4, 0.2]]}],
    "boundary": [{"region": "hot", "temperature": [100.0]}, {"region": "cold", "temperature": [0.0]}],
    "coarsening": {"levels": 2},
    "outputs": {"solve_levels": [0, 1, 2], "invariance": True, "vtu": True, "displacement_figure": {"component": 0},
                "refine": {"region": {"disc": {"center": [0.2, 0.12], "radius": 0.05}}, "level": 2}},
}
SOLID_KEYS = ("displacement", "force", "force_density")
HEAT_KEYS = ("temperature", "heat_rate", "heat_source")


def heat(**boundary) -> dict:
    """The heat scene with boundary[1] (the cold side) set to one key."""
    data = copy.deepcopy(HEAT)
    data["boundary"][1] = {"region": "cold", **boundary}
    return data


def built(data: dict):
    return scenes.build(scenes.parse(copy.deepcopy(data), "h.toml"))


def refused(data: dict) -> str:
    with pytest.raises(scenes.SceneError) as error:
        built(data)
    text = str(error.value)
    assert "\n" not in text and text.startswith("h.toml: ")
    return text


def run(tmp_path, data: dict, name: str = "out"):
    from petsc4py import PETSc

    from peri_cg.app import pipeline

    out = tmp_path / name
    report = pipeline.run(scenes.parse(copy.deepcopy(data), "h.toml"), str(out), PETSc.COMM_WORLD)
    return report, out


@pytest.fixture(scope="module")
def heat_run(tmp_path_factory):
    return run(tmp_path_factory.mktemp("heat"), HEAT)


@pytest.fixture(scope="module")
def old_heat_run(tmp_path_factory):
    data = copy.deepcopy(HEAT)
    data["boundary"] = [{"region": b["region"], "displacement": b["temperature"]} for b in data["boundary"]]
    return run(tmp_path_factory.mktemp("old"), data)


@pytest.fixture(scope="module")
def solid_run(tmp_path_factory):
    data = copy.deepcopy(BASE)
    data["outputs"] = {"solve_levels": [0, 2], "invariance": True, "vtu": True,
                       "displacement_figure": {"component": 0},
                       "refine": {"region": {"disc": {"center": [0.5, 0.1], "radius": 0.06}}, "level": 2}}
    return run(tmp_path_factory.mktemp("solid"), data)


# --- the keys and what they become ----------------------------------------------------------------

@pytest.mark.parametrize("key, kind", [("temperature", "Displacement"), ("heat_rate", "Force"),
                                       ("heat_source", "Force")])
def test_a_heat_key_builds_its_condition_without_a_warning(key, kind):
    model = built(heat(**{key: [7.0]}))
    condition = model.problem.conditions[1]
    assert type(condition).__name__ == kind and model.physics == "diffusion" and model.deprecated == ()
    if key == "temperature":
        assert list(condition.values) == [7.0]
    else:
        assert (condition.total if key == "heat_rate" else condition.density) == [7.0]
        assert (condition.density if key == "heat_rate" else condition.total) is None


@pytest.mark.parametrize("old, new", list(zip(SOLID_KEYS, HEAT_KEYS)))
def test_a_solid_name_in_a_diffusion_scene_is_read_as_the_heat_key_with_a_deprecation(old, new):
    model, same = built(heat(**{old: [7.0]})), built(heat(**{new: [7.0]}))
    assert repr(model.problem.conditions[1]) == repr(same.problem.conditions[1])
    assert len(model.deprecated) == 1
    line = model.deprecated[0]
    assert line.startswith("h.toml: boundary[1].") and f"boundary[1].{old}" in line
    assert f"{new} = [7.0]" in line and "deprecated" in line and "\n" not in line


@pytest.mark.parametrize("key, solid", list(zip(HEAT_KEYS, SOLID_KEYS)))
def test_a_solid_scene_refuses_the_heat_keys_naming_its_own(key, solid):
    data = copy.deepcopy(BASE)
    data["boundary"][1] = {"region": "right", key: [0.001, 0.0]}
    text = refused(data)
    assert f"boundary[1].{key}" in text and "diffusion" in text and f"give {solid} = " in text
    assert "'bond_based'" in text


@pytest.mark.parametrize("law", ["diffusion", "bond_based"])
def test_heat_flux_is_refused_naming_what_to_write(law):
    if law == "diffusion":
        text = refused(heat(heat_flux=[5.0]))
        assert "heat_rate" in text and "heat_source" in text
    else:
        data = copy.deepcopy(BASE)
        data["boundary"][1] = {"region": "right", "heat_flux": [5.0, 0.0]}
        text = refused(data)
        assert "force" in text and "'bond_based'" in text
    assert "boundary[1].heat_flux" in text


def test_a_heat_key_and_its_old_name_together_are_refused():
    text = refused(heat(temperature=[0.0], displacement=[0.0]))
    assert "boundary[1]" in text and "exactly one of temperature, heat_rate, heat_source" in text


def test_a_solid_scene_still_says_its_own_keys():
    data = copy.deepcopy(BASE)
    data["boundary"][1] = {"region": "right"}
    assert "exactly one of displacement, force, force_density" in refused(data)
    assert built(BASE).physics == "solid" and built(BASE).deprecated == ()


def test_a_temperature_needs_one_component():
    assert "boundary[1].temperature: needs 1 components" in refused(heat(temperature=[0.0, 0.0]))


def test_a_misspelt_temperature_is_named_with_the_fix():
    with pytest.raises(scenes.SceneError, match=r"boundary\[1\]\.temprature: unknown key; did you mean 'temperature'"):
        scenes.parse(heat(temprature=[0.0]), "h.toml")


def test_a_temperature_that_is_a_boolean_is_refused():
    with pytest.raises(scenes.SceneError, match=r"boundary\[1\]\.temperature\[0\]: must be a number"):
        scenes.parse(heat(temperature=[True]), "h.toml")


def test_a_temperature_is_a_number_or_free():
    text = refused(heat(temperature=["hot"]))
    assert "boundary[1].temperature: components must be numbers or \"free\"" in text
    assert built(heat(temperature=["free"])).problem.conditions[1].values == [None]


def test_check_prints_the_deprecation_and_refuses_heat_keys_on_a_solid(tmp_path, capsys, caplog):
    old = copy.deepcopy(HEAT)
    old["boundary"][0] = {"region": "hot", "displacement": [100.0]}
    code, err = run_cli(["check", write_scene(tmp_path, old, "old.toml"), "--out", str(tmp_path / "o")], capsys)
    logged = err + caplog.text  # a warning on stderr (pytest's log capture may take it first)
    assert code == 0 and "boundary[0].displacement: is a solid's name" in logged and "temperature = [100.0]" in logged
    solid = mutate("boundary[1]", {"region": "right", "temperature": [1.0, 0.0]})(copy.deepcopy(BASE))
    code, err = run_cli(["check", write_scene(tmp_path, solid, "solid.toml"), "--out", str(tmp_path / "s")], capsys)
    assert code == 2 and err.count("\n") == 1 and "boundary[1].temperature: is a key of diffusion scenes" in err


# --- what a run writes ------------------------------------------------------------------------------

def test_a_heat_run_writes_temperature_png_not_displacement_png(heat_run):
    report, out = heat_run
    assert "temperature.png" in report["files"] and "displacement.png" not in report["files"]
    assert (out / "temperature.png").read_bytes()[:4] == b"\x89PNG" and not (out / "displacement.png").exists()


def test_a_heat_vtu_holds_a_scalar_temperature_field(heat_run):
    report, out = heat_run
    model = built(HEAT)
    for m in (0, 2):
        mesh = meshio.read(out / f"level_{m}.vtu")
        assert "displacement" not in mesh.point_data
        temperature, ids = mesh.point_data["temperature"], mesh.point_data["node_id"].astype(np.int64)
        assert temperature.shape == (report["levels"][m]["nodes"],)
        hot = np.isin(ids, model.regions["hot"])
        assert np.allclose(temperature[hot], 100.0) and temperature.min() >= -1e-9 and temperature.max() <= 100 + 1e-9
    refined = meshio.read(out / "refined_level_0.vtu")
    assert "temperature" in refined.point_data and "displacement" not in refined.point_data


def test_a_heat_report_speaks_of_temperature_and_heat_rates(heat_run):
    report, out = heat_run
    text = (out / "report.md").read_text()
    assert "End heat rates (heat rate each boundary condition puts into the body):" in text
    assert "End forces" not in text and "[K]" not in text and "max_rel_displacement_diff" not in text
    assert "max rel dT vs level 0 | rel dQ vs level 0" in text and "max rel du" not in text
    assert "Invariance: max rel temperature diff = " in text and "max rel dT vs the level-0 solve" in text
    saved = json.loads((out / "report.json").read_text())
    assert saved["model"]["physics"] == "diffusion" and saved["model"]["field"] == "temperature"
    assert saved["model"]["end_forces"] == "heat rate" and saved["warnings"] == []
    hot, cold = (saved["levels"][0]["end_forces"][k][0] for k in ("hot", "cold"))
    assert hot > 0 and cold == pytest.approx(-hot, rel=1e-9), "heat enters at the hot side, leaves at the cold"


def test_old_names_run_the_same_and_warn_in_report_json(heat_run, old_heat_run):
    new, _ = heat_run
    old, out = old_heat_run
    deprecations = [w for w in old["warnings"] if "is a solid's name" in w]
    assert len(deprecations) == 2 and "boundary[0].displacement" in deprecations[0]
    assert "boundary[0].displacement" in (out / "report.md").read_text()
    for a, b in zip(new["levels"], old["levels"]):
        assert a["end_forces"] == b["end_forces"]


def test_a_solid_report_is_unchanged_in_its_words(solid_run):
    report, out = solid_run
    text = (out / "report.md").read_text()
    assert "End forces (force each boundary condition applies to the body):" in text
    assert "max rel du vs level 0 | rel dF vs level 0" in text and "Invariance: max_rel_displacement_diff = " in text
    assert "heat" not in text and "temperature" not in text
    assert "displacement.png" in report["files"] and "temperature.png" not in report["files"]
    assert report["model"]["physics"] == "solid" and report["model"]["end_forces"] == "force"
    mesh = meshio.read(out / "level_0.vtu")
    assert mesh.point_data["displacement"].shape == (report["levels"][0]["nodes"], 3)
    assert "temperature" not in mesh.point_data


def test_a_heat_rate_is_reported_as_given(tmp_path):
    data = heat(heat_rate=[-250.0])
    data["outputs"] = {"solve_levels": [0, 1]}
    data["coarsening"]["levels"] = 1
    report, out = run(tmp_path, data)
    for level in report["levels"]:
        assert level["end_forces"]["cold"] == pytest.approx([-250.0], rel=1e-12)
        assert level["end_forces"]["hot"] == pytest.approx([250.0], rel=1e-8), "what leaves enters at the hot side"


def test_figure_labels_carry_no_unit_the_scene_lacks():
    from peri_cg.app.stages.figures import component_name, labelled

    assert labelled(*component_name(built(HEAT), 0)) == "temperature"
    assert labelled(*component_name(built(BASE), 1)) == "u_y [m]"


def test_markdown_takes_its_words_from_the_physics():
    from peri_cg.app.report import markdown

    level = {"level": 0, "nodes": 4, "dofs": 4, "built": True, "nonzeros": 10, "build_seconds": 0.0,
             "end_forces": {"a": [1.5]}}
    report = {"scene": "t", "ranks": 1, "scene_sha256": "0" * 64, "model": {"nodes": 4, "bonds": 3, "horizon": 0.3},
              "levels": [level], "invariance": {"max_rel_displacement_diff": 0.0, "max_rel_end_force_diff": 0.0,
                                                "tolerance": 1e-10, "passed": True}, "stages": []}
    solid = markdown(report)
    report["model"]["physics"] = "diffusion"
    diffusion = markdown(report)
    assert "End forces" in solid and "End forces" not in diffusion and "End heat rates" in diffusion
    assert solid.count("du") and "dT" in diffusion and "| [1.500000e+00] |" in diffusion
