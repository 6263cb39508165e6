"""Figures of every dimension (issue 9): 1D line plots, 2D panels fitted to the body, 3D slices;
progress bars quiet off a terminal."""
from __future__ import annotations

import copy
import io
import sys

import matplotlib.image
import pytest

from peri_cg.app import scene as scenes

pytestmark = pytest.mark.petsc

COMMON = {"horizon": {"factor": 3.015}, "coarsening": {"levels": 2}}


def scene_1d():
    return {"scene": {"name": "fig1", "dimension": 1},
            "body": {"kind": "grid", "extent": [1.0], "spacing": 0.02, "area": 1.0},
            "material": [{"name": "m", "law": "bond_based", "youngs_modulus": 1.0}],
            "crack": [{"point": [0.7]}],
            "region": [{"name": "left", "interval": [[0.0], [0.06]]}, {"name": "right", "interval": [[0.94], [1.0]]}],
            "boundary": [{"region": "left", "displacement": [0.0]}, {"region": "right", "displacement": [0.01]}],
            "outputs": {"solve_levels": [0, 2], "micromodulus_figure": {"node": [0.5]},
                        "displacement_figure": {"component": 0}}, **copy.deepcopy(COMMON)}


def scene_2d_square():
    return {"scene": {"name": "fig2", "dimension": 2},
            "body": {"kind": "grid", "extent": [1.0, 1.0], "spacing": 0.05},
            "material": [{"name": "m", "law": "diffusion", "conductivity": 1.0}],
            "region": [{"name": "left", "box": [[0.0, 0.0], [0.1, 1.0]]}],
            "boundary": [{"region": "left", "displacement": [1.0]}],
            "outputs": {"solve_levels": [0, 1, 2], "micromodulus_figure": {"node": [0.5, 0.5]},
                        "displacement_figure": {"component": 0}}, **copy.deepcopy(COMMON)}


def scene_3d():
    return {"scene": {"name": "fig3", "dimension": 3},
            "body": {"kind": "grid", "extent": [0.8, 0.4, 0.4], "spacing": 0.08},
            "material": [{"name": "m", "law": "bond_based", "bulk_modulus": 1.0}],
            "crack": [{"polygon": [[0.4, 0.0, 0.1], [0.4, 0.2, 0.1], [0.4, 0.2, 0.3], [0.4, 0.0, 0.3]]}],
            "region": [{"name": "a", "box": [[0.0, 0.0, 0.0], [0.1, 0.4, 0.4]]}],
            "boundary": [{"region": "a", "displacement": [0.0, 0.0, 0.0]}],
            "outputs": {"micromodulus_figure": {"node": [0.36, 0.1, 0.2]}}, **copy.deepcopy(COMMON)}


@pytest.mark.parametrize("make, files", [(scene_1d, ["micromodulus.png", "displacement.png"]),
                                         (scene_2d_square, ["micromodulus.png", "temperature.png"]),
                                         (scene_3d, ["micromodulus.png"])], ids=["1d", "2d-square", "3d"])
def test_figures_are_drawn_in_every_dimension(tmp_path, make, files):
    from petsc4py import PETSc

    from peri_cg.app import pipeline

    report = pipeline.run(scenes.parse(make()), str(tmp_path / "out"), PETSc.COMM_WORLD)
    for name in files:
        assert name in report["files"]
        height, width = matplotlib.image.imread(tmp_path / "out" / name).shape[:2]
        assert 0.4 < height / width < 1.6, (name, width, height)  # fitted to the page, not a tall strip


def test_component_names():
    from peri_cg.app.stages.figures import component_name

    model = scenes.build(scenes.parse(scene_2d_square()))
    assert component_name(model, 0) == ("temperature", "")  # no unit: the scene has none for temperatures
    model = scenes.build(scenes.parse(scene_1d()))
    assert component_name(model, 0) == ("u_x", "m")


def test_progress_is_quiet_off_a_terminal(monkeypatch):
    from peri_cg.app.progress import progress

    monkeypatch.setattr(sys, "stderr", io.StringIO())
    bar = progress(range(3), "levels")
    assert list(bar) == [0, 1, 2] and bar.disable and sys.stderr.getvalue() == ""


def test_legends_never_cover_the_body_or_a_curve():
    """The grey gaps' legend of a 2D panel and the 1D plot's legend are drawn outside the axes
    (the issue: the micromodulus figure's legend covered the body)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from peri_cg.app.level_plots import _lines, _panels

    x, y = np.meshgrid(np.linspace(0, 2, 21), np.linspace(0, 1, 11))
    body = np.column_stack([x.ravel(), y.ravel()])
    values = np.where(body[:, 0] > 1.8, np.nan, body[:, 0])  # gaps in the upper right corner, too
    line = [body[:, :1], body[::2, :1]]
    figures = [_panels(plt, [body, body[::2]], [values, values[::2]], ["level 0", "level 1"], "C", body, 0.1,
                       None, None, "no bond", True, ["x", "y"], "m"),
               _lines(plt, line, [line[0][:, 0], line[1][:, 0]], ["level 0", "level 1"], "u", None, None, "gap", "m")]
    for fig in figures:
        fig.canvas.draw()
        legends = [(ax, ax.get_legend()) for ax in fig.axes if ax.get_legend() is not None]
        assert legends
        for ax, legend in legends:
            assert not legend.get_window_extent().overlaps(ax.get_window_extent()), ax.get_title()
        plt.close(fig)
