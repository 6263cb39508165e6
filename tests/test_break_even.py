"""When a coarse level pays (app/report.break_even): the smallest number of loads n with
B_m + F_m + n s_m <= F_0 + n s_0, checked against a direct search over n, and the factor sizes
and times that a scene's report gives for each solved level."""
from __future__ import annotations

import numpy as np
import pytest

from peri_cg.app.report import break_even, break_even_notes


def record(level, build, factor, load, entries, cached=False):
    return {"level": level, "build_seconds": build, "factor_seconds": factor, "load_seconds": load,
            "factor_entries": entries, "reused_from_cache": cached}


@pytest.mark.parametrize("build, factor, load", [(5.0, 0.1, 0.001), (0.2, 0.05, 0.004), (0.0, 0.5, 0.002),
                                                 (1.0, 0.01, 0.02), (3.0, 0.2, 0.0097)])
def test_the_break_even_is_the_first_load_count_that_pays(build, factor, load):
    levels = [record(0, 0.0, 0.3, 0.01, 1000), record(1, build, factor, load, 250)]
    break_even(levels)
    n = levels[1]["break_even_loads"]
    cost = lambda k, b, f, s: b + f + k * s  # noqa: E731
    pays = [k for k in range(1, 100_000) if cost(k, build, factor, load) <= cost(k, 0.0, 0.3, 0.01)]
    assert n == (pays[0] if pays else None), (n, pays[:1])
    assert levels[1]["factor_entries_vs_level_0"] == 0.25
    assert ("never pays" in break_even_notes(levels)[0]) == (n is None)


def test_a_cached_level_costs_no_build():
    levels = [record(0, 0.0, 0.3, 0.01, 1000), record(1, 100.0, 0.1, 0.001, 10, cached=True)]
    break_even(levels)
    assert levels[1]["break_even_loads"] == 1


def test_a_scene_reports_what_each_level_costs(tmp_path, PETSc):
    from tests.test_localized import plate_scene, run_scene

    report = run_scene(plate_scene(method="exact"), tmp_path)
    levels = report["levels"]
    for r in levels:
        assert r["factor_entries"] > 0 and 0 <= r["load_seconds"] <= r["solve_seconds"]
        assert r["factor_seconds"] + r["load_seconds"] <= r["solve_seconds"]
    for r in levels[1:]:
        assert np.isclose(r["factor_entries_vs_level_0"], r["factor_entries"] / levels[0]["factor_entries"])
        assert "break_even_loads" in r
    assert sum("pays for itself" in note or "never pays" in note for note in report["notes"]) == len(levels) - 1
    assert "| level | nonzeros vs level 0 | factor entries |" in (tmp_path / "report.md").read_text()
