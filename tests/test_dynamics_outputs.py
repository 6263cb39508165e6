"""The files and figures of the dynamics stage (app/stages/dynamics_files.py, app/plot.py) and the
closing line of a run (app/cli.py closing_line), issue 22 item 7: units on every axis, legends
outside every panel, one colour per model in every figure, the models named as the scene names
them, a diffusion scene's field written as temperature, the closing line's counts.

The figures are read before they are saved: plot._save is wrapped to draw each figure and record
its axes, legends and curves.
"""
from __future__ import annotations

import copy
import re
import xml.etree.ElementTree as ET

import pytest
from conftest import bar_scene

from peri_cg.app import pipeline, plot, scene

pytestmark = pytest.mark.petsc

BAR = dict(bar_scene("outputs_bar", 0.04, 0.09, 2, {
    "integrator": "central_difference", "steps": 60, "passivity_steps": 40, "history_nodes": [[0.96], [0.52]],
    "load": [{"region": "right", "direction": [1.0], "function": "pulse", "amplitude": 1.0, "centre": 0.3,
              "width": 0.05}],
    "model": [{"approximation": "exact", "levels": [1, 2]},
              {"approximation": "guyan", "levels": [1, 2]},
              {"approximation": "damped_bath", "parameter": 1.0, "levels": [1]},
              {"approximation": "craig_bampton", "parameter": 2, "by": "participation", "levels": [1]}]},
    area=1.0e-4), outputs={"error_vs_runtime": True})


def heat_bar() -> dict:
    """The bar as nonlocal diffusion, a ramped heat rate on the right end (backward Euler)."""
    data = copy.deepcopy(BAR)
    data["scene"]["name"] = "outputs_heat"
    data["material"] = [{"name": "m", "law": "diffusion", "conductivity": 1.0, "density": 1.0}]
    data["boundary"] = [{"region": "left", "temperature": [0.0]}]
    data["dynamics"].update(integrator="backward_euler", steps=30,
                            load=[{"region": "right", "direction": [1.0], "function": "ramp", "amplitude": 1.0,
                                   "duration": 0.5}],
                            model=[{"approximation": "exact", "levels": [1]}, {"approximation": "guyan",
                                                                              "levels": [1]}])
    data["outputs"] = {}
    return data


def run_recording(data: dict, out, monkeypatch) -> tuple[dict, dict]:
    """(report, {figure file name: what it shows}), each figure drawn before it is saved."""
    figures = {}
    save = plot._save

    def recording(plt, fig, path):
        fig.tight_layout()
        fig.canvas.draw()
        figure_box = fig.bbox
        axes = [ax for ax in fig.axes]
        figures[path.rsplit("/", 1)[-1]] = {
            "xlabels": [ax.get_xlabel() for ax in axes if ax.get_xlabel()],
            "ylabels": [ax.get_ylabel() for ax in axes],
            "legends": [ax.get_legend().get_window_extent() for ax in axes if ax.get_legend() is not None],
            "axes": [ax.get_window_extent() for ax in axes],
            "figure": figure_box,
            "colours": {line.get_label(): line.get_color() for ax in axes for line in ax.get_lines()
                        if not line.get_label().startswith("_")},
            "legend_labels": [t.get_text() for ax in axes if ax.get_legend() is not None
                              for t in ax.get_legend().get_texts()]}
        return save(plt, fig, path)

    monkeypatch.setattr(plot, "_save", recording)
    report = pipeline.run(scene.parse(copy.deepcopy(data), "outputs.toml"), str(out))
    return report, figures


@pytest.fixture(scope="module")
def bar(tmp_path_factory):
    with pytest.MonkeyPatch.context() as monkeypatch:
        out = tmp_path_factory.mktemp("outputs_bar")
        report, figures = run_recording(BAR, out, monkeypatch)
    return out, report, figures


FIGURES = ("dynamics_history.png", "dynamics_energy.png", "dynamics_error_vs_runtime.png")


def test_every_axis_of_a_solids_figures_has_its_unit(bar):
    _, _, figures = bar
    assert set(FIGURES) <= set(figures)
    for name in FIGURES:
        shown = figures[name]
        assert shown["xlabels"] and all(re.search(r"\[s(/s)?\]$", label) for label in shown["xlabels"]), (name, shown)
        assert all(re.search(r"\[(m|J|-)\]$", label) for label in shown["ylabels"]), (name, shown["ylabels"])
    assert set(figures["dynamics_history.png"]["ylabels"]) == {"u_x [m]"}
    assert set(figures["dynamics_energy.png"]["ylabels"]) == {"energy [J]"}


def test_legends_cover_no_panel_and_stay_in_the_figure(bar):
    _, _, figures = bar
    for name in FIGURES:
        shown = figures[name]
        assert len(shown["legends"]) == 1, name
        for legend in shown["legends"]:
            assert not any(legend.overlaps(box) for box in shown["axes"]), name
            assert shown["figure"].x0 <= legend.x0 and legend.x1 <= shown["figure"].x1 + 0.5, name
            assert shown["figure"].y0 <= legend.y0 and legend.y1 <= shown["figure"].y1 + 0.5, name


def model_of(label: str) -> str:
    return re.sub(r" level \d+$", "", label)


def test_one_colour_per_model_in_every_figure(bar):
    """A curve's colour is its model's (its levels' too) in every figure, and two models never share one."""
    _, report, figures = bar
    colour = {}
    for name in FIGURES:
        for label, c in figures[name]["colours"].items():
            if label.startswith("level 0 ("):  # level 0's run time, marked in the error figure
                label = "level 0"
            colour.setdefault(model_of(label), set()).add(c)
    assert all(len(c) == 1 for c in colour.values()), colour
    models = {r["label"].rsplit(" level ", 1)[0] if r["level"] else "level 0" for r in report["dynamics"]["rows"]}
    assert set(colour) == models
    assert len({next(iter(c)) for c in colour.values()}) == len(colour)
    # every model and level is in each legend, by the same name
    labels = {r["label"] for r in report["dynamics"]["rows"]}
    assert set(figures["dynamics_history.png"]["legend_labels"]) == labels
    assert set(figures["dynamics_energy.png"]["legend_labels"]) == labels


def test_model_colours_is_fixed_by_the_table_order():
    colours = plot.model_colours(["level 0", "exact", "guyan", "exact", "damped_bath (1.0)"])
    assert colours["level 0"] == "#000000" and len(set(colours.values())) == 4
    assert plot.model_colours(["level 0", "exact", "guyan"]) == {k: colours[k] for k in ("level 0", "exact", "guyan")}
    many = plot.model_colours([f"m{j}" for j in range(25)])
    assert len(set(many.values())) >= 19  # tab10 and tab20's other colours before any repeats


def test_the_models_are_named_as_the_scene_names_them(bar):
    out, report, figures = bar
    rows = report["dynamics"]["rows"]
    assert [(r["approximation"], r["level"]) for r in rows] == [
        ("level 0", 0), ("exact", 1), ("guyan", 1), ("damped_bath", 1), ("craig_bampton", 1), ("exact", 2),
        ("guyan", 2)]
    assert next(r for r in rows if r["approximation"] == "craig_bampton")["knob"] == "2, by participation"
    assert {r["method"] for r in rows} >= {"exact markovian", "damped bath"}  # the library's name stays in `method`
    text = (out / "report.md").read_text()
    assert "| damped_bath | 1.0 | 1 |" in text and "| craig_bampton | 2, by participation | 1 |" in text
    assert "damped bath" not in text and "exponential window" not in text
    assert "damped_bath (1.0) level 1" in figures["dynamics_history.png"]["legend_labels"]


def test_a_row_is_matched_to_the_scene_model_by_level_words_and_knob():
    from peri_cg.app.stages.dynamics_files import scene_names

    models = [{"approximation": "exact", "parameter": "-", "levels": [1], "options": {}},
              {"approximation": "damped_bath", "parameter": 1e-3, "levels": [1], "options": {}},
              {"approximation": "damped_bath", "parameter": 2e-3, "levels": [1], "options": {}},
              {"approximation": "window", "parameter": 0.5, "levels": [1], "options": {"kind": "gaussian"}}]
    rows = [{"method": "level 0", "parameter": "-", "level": 0},
            {"method": "markovian on a localized level", "parameter": "-", "level": 1},
            {"method": "exponential window", "parameter": 2e-3, "level": 1},  # a library name that is no rewording
            {"method": "damped bath", "parameter": 1e-3, "level": 1},
            {"method": "gaussian window", "parameter": 0.5, "level": 1}]
    names = scene_names(models, rows)
    assert [n["approximation"] for n in names] == ["level 0", "exact", "damped_bath", "damped_bath", "window"]
    assert [n["knob"] for n in names[2:]] == ["0.002", "0.001", "0.5, kind gaussian"]
    assert names[1]["model"] == "exact [markovian on a localized level]"  # not exact: said so
    assert names[3]["label"] == "damped_bath (0.001) level 1" and names[1]["label"].endswith("level 1")


def test_the_closing_line_counts_every_file_of_report_json(bar):
    from peri_cg.app.cli import closing_line

    out, report, _ = bar
    line = closing_line(report, str(out))
    kinds = line.split(";")[0].split(f"{out}: ", 1)[1].split(", ")
    counts = [int(kind.split(" ", 1)[0]) for kind in kinds]
    total = int(re.match(r"wrote (\d+) files? to ", line).group(1))
    assert sum(counts) == total == len(report["files"]), line
    assert ", ".join(report["files"]) not in line and "1 report.json" in line and " .vtu" in line, line


def test_a_heat_scene_writes_temperature(tmp_path, monkeypatch):
    report, figures = run_recording(heat_bar(), tmp_path, monkeypatch)
    vtu = next(name for name in report["files"] if name.endswith(".vtu"))
    arrays = {a.get("Name") for a in ET.parse(tmp_path / vtu).iter("DataArray")}
    assert "temperature" in arrays and "displacement" not in arrays, arrays
    header = (tmp_path / "dynamics_history.csv").read_text().splitlines()[0]
    assert header.endswith('temperature"') and " u0" not in header, header
    history = figures["dynamics_history.png"]
    assert set(history["ylabels"]) == {"temperature"} and history["xlabels"] == ["time [s]"]
    assert not any("displacement" in label or "[J]" in label for label in figures["dynamics_energy.png"]["ylabels"])


def test_the_error_figure_and_run_seconds_read_the_columns_that_exist(tmp_path, monkeypatch):
    """A table without seconds per simulated time (every model at level 0's step) draws one panel,
    with it two; run seconds from a model's own steps where the row has them, else the run's."""
    from peri_cg.app.stages.dynamics_files import run_seconds

    info = {"steps": 100, "end_time": 1e-3}
    old = {"level": 1, "setup_seconds": 1.0, "seconds_per_step": 0.01, "error_short": 1e-3, "error_long": 1e-2,
           "label": "guyan level 1", "colour": "guyan"}
    new = dict(old, steps=10, seconds_per_time=100.0)
    assert run_seconds(old, info) == pytest.approx(2.0) and run_seconds(new, info) == pytest.approx(1.1)
    assert run_seconds({"setup_seconds": 1.0, "seconds_per_step": None, "seconds_per_time": 1e3}, info) == 2.0
    panels = {}
    monkeypatch.setattr(plot, "_save", lambda plt, fig, path: panels.__setitem__(path, len(fig.axes)) or
                        plt.close(fig))
    level0 = {"level": 0, "setup_seconds": 0.0, "seconds_per_step": 0.001, "label": "level 0", "colour": "level 0"}
    colours = plot.model_colours(["level 0", "guyan"])
    for name, rows in (("old", [level0, old]), ("new", [dict(level0, steps=100, seconds_per_time=100.0), new])):
        rows = [dict(r, run_seconds=run_seconds(r, info)) for r in rows]
        plot.dynamics_error_vs_runtime(rows, str(tmp_path / name), colours)
    assert panels == {str(tmp_path / "old"): 1, str(tmp_path / "new"): 2}
