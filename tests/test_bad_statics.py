"""A catalogue of adversarial statics and coarsening inputs (issue 21): each is refused in one line
naming the field and the fix (exit 2, no traceback, `check` and `run` agreeing where the scene
alone decides), or runs and gives a result whose properties are checked.

Each case is (mutation of the base scene, exit code of `check`, exit code of `run`, words of the
refusal or of the run's warnings and notes, a check of the run's report.json or None). The bodies
are tiny (the base plate: 20 x 5 nodes; slivers: 20 x 2).
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from test_bad_inputs import BASE, fresh_logging, mutate, run_cli, then, write_scene  # noqa: F401  (autouse fixture)

pytestmark = pytest.mark.petsc


# --- scene builders ------------------------------------------------------------------------------

def method(name, levels=2, **options):
    return lambda s: s.update(coarsening={"levels": levels, "method": name, **options}) or s


def outputs(**extra):
    return lambda s: s["outputs"].update(extra) or s


def boundary(*conditions):
    return lambda s: s.update(boundary=list(conditions)) or s


def plain(s):
    """The base plate without its crack and hole: one piece, the end regions only."""
    s.pop("crack")
    s["region"] = s["region"][:2]
    return s


def sliver(rows=2, both_rows=False):
    """A 2D strip `rows` nodes high (20 x rows); the clamped and pulled ends on the bottom row only
    (so no boundary node holds the top row on the coarse levels) unless `both_rows`."""
    def apply(s):
        s = plain(s)
        height = 0.05 * rows
        s["body"]["extent"] = [1.0, height]
        top = height if both_rows else 0.05
        s["region"][0]["box"] = [[0.0, 0.0], [0.15, top]]
        s["region"][1]["box"] = [[0.85, 0.0], [1.0, top]]
        s["outputs"] = {"solve_levels": [0, 1], "invariance": True}
        s["coarsening"] = {"levels": 1, "method": "exact"}
        return s
    return apply


def bar_3d(s):
    """A 3D bar 20 x 2 x 2 nodes, its ends held on the bottom plane: the lattice and the boundary
    nodes keep that plane only on level 1."""
    s = plain(s)
    s["scene"]["dimension"] = 3
    s["body"] = {"kind": "grid", "extent": [1.0, 0.1, 0.1], "spacing": 0.05}
    s["region"][0]["box"] = [[0.0, 0.0, 0.0], [0.15, 0.1, 0.05]]
    s["region"][1]["box"] = [[0.85, 0.0, 0.0], [1.0, 0.1, 0.05]]
    s["boundary"] = [{"region": "left", "displacement": [0.0, 0.0, 0.0]},
                     {"region": "right", "displacement": [0.001, "free", "free"]}]
    s["outputs"] = {"solve_levels": [0, 1], "invariance": True}
    s["coarsening"] = {"levels": 1, "method": "exact"}
    return s


def nearly_all(s):
    """Boundary regions over all but the top right node: level 1 excludes that one node (a 2-DOF K_ff)."""
    s = plain(s)
    s["region"] = [{"name": "left", "box": [[0.0, 0.0], [0.95, 0.25]]},
                   {"name": "right", "box": [[0.95, 0.0], [1.0, 0.2]]}]
    s["coarsening"] = {"levels": 1, "method": "exact"}
    s["outputs"] = {"solve_levels": [0, 1], "invariance": True}
    return s


def isolated(s):
    """A node cut off from the rest by excluded boxes wider than the horizon, clamped by its own region."""
    s = plain(s)
    s["body"]["exclude"] = [{"box": [[0.3, 0.0], [0.5, 0.25]]}, {"box": [[0.55, 0.0], [0.75, 0.25]]},
                            {"box": [[0.5, 0.0], [0.55, 0.1]]}, {"box": [[0.5, 0.15], [0.55, 0.25]]}]
    s["region"].append({"name": "pin", "disc": {"center": [0.525, 0.125], "radius": 0.01}})
    s["boundary"] = [{"region": "left", "displacement": [0.0, 0.0]}, {"region": "pin", "displacement": [0.0, 0.0]},
                     {"region": "right", "displacement": [0.001, 0.0]}]
    return s


def pin(values):
    """The plate held at one interior node only (its own region), pulled by a force at the right."""
    def apply(s):
        s = plain(s)
        s["region"].append({"name": "pin", "disc": {"center": [0.525, 0.125], "radius": 0.01}})
        s["boundary"] = [{"region": "pin", "displacement": values}, {"region": "right", "force": [1.0, 0.0]}]
        return s
    return apply


def heat(s):
    """The scene as nonlocal diffusion: hot left end, cold right end."""
    s["material"] = [{"name": "m", "law": "diffusion", "conductivity": 1.0, "region": "all"}]
    s["boundary"] = [{"region": "left", "temperature": [100.0]}, {"region": "right", "temperature": [0.0]}]
    return s


def band(modulus, levels=1):
    """A soft band across the plate (in series with the rest), of the given Young's modulus (the rest 1e9)."""
    def apply(s):
        s = plain(s)
        s["material"].append({"name": "soft", "law": "bond_based", "youngs_modulus": modulus, "density": 1000.0,
                              "region": {"box": [[0.45, 0.0], [0.55, 0.25]]}})
        s["coarsening"] = {"levels": levels, "method": "exact"}
        s["outputs"] = {"solve_levels": list(range(levels + 1)), "invariance": True}
        return s
    return apply


ZERO_PULL = mutate("boundary[1].displacement", [0.0, "free"])


# --- checks of a run's report --------------------------------------------------------------------

def levels_of(report):
    return report["levels"]


def zero_solution(report):
    """Every solved level's displacements and end forces exactly zero, named in a note, no warning."""
    for level in levels_of(report):
        assert level["max_abs_displacement"] == 0.0, level
        assert all(value == 0.0 for force in level["end_forces"].values() for value in force), level
        assert level["max_rel_displacement_diff"] == 0.0 and level["rel_end_force_diff"] == 0.0, level
    assert any(note.startswith("zero load:") for note in report["notes"]), report["notes"]
    assert report["warnings"] == [], report["warnings"]


def exact_levels(tolerance=1e-10):
    """Every level force- and displacement-invariant to `tolerance`, and no warning."""
    def check(report):
        assert len(levels_of(report)) >= 2
        for level in levels_of(report):
            assert level["rel_end_force_diff"] <= tolerance and level["max_rel_displacement_diff"] <= tolerance, level
        assert report["warnings"] == [], report["warnings"]
    return check


def within_estimate(report):
    """Every coarse level's end force within its method's own estimate, and no warning calls a
    level's difference round-off."""
    coarse = levels_of(report)[1:]
    assert coarse
    for level in coarse:
        estimate = level.get("end_force_error_estimate")  # within it, or within the round-off tolerance
        bound = 1e-10 if estimate is None else max(estimate, 1e-10)
        assert level["rel_end_force_diff"] <= bound, level
    assert not any("round-off" in w for w in report["warnings"]), report["warnings"]


def approximation_named(name):
    """Some coarse level differs by its approximation, and the report says so (not round-off)."""
    def check(report):
        said = report["notes"] + report["warnings"]
        assert any(f"method '{name}'" in text and "approximation" in text for text in said), said
        assert not any("round-off in this level" in w for w in report["warnings"]), report["warnings"]
    return check


def nodes_of(*counts):
    def check(report):
        assert [level["nodes"] for level in levels_of(report)] == list(counts), levels_of(report)
    return check


def both(*checks):
    def check(report):
        for c in checks:
            c(report)
    return check


def rigid_reactions(report):
    """A piece translated rigidly: its reactions are round-off, the levels agree against the gross force."""
    assert any("the end forces are round-off" in note for note in report["notes"]), report["notes"]
    for level in levels_of(report):
        assert level["rel_end_force_diff"] <= 1e-12, level
    assert report["warnings"] == [], report["warnings"]


def translated(value):
    def check(report):
        for level in levels_of(report):
            assert level["max_abs_displacement"] == pytest.approx(value, rel=1e-15), level
    return check


def round_off_named(*levels):
    """Exactly these levels are warned about, each for round-off."""
    def check(report):
        warned = sorted(int(w.split()[1]) for w in report["warnings"] if w.startswith("level "))
        assert warned == list(levels), report["warnings"]
        assert all("round-off" in w for w in report["warnings"]), report["warnings"]
    return check


def nothing_solved(report):
    assert not any("end_forces" in level for level in levels_of(report)), levels_of(report)


def round_off_with_contrast(report):
    warned = [w for w in report["warnings"] if "round-off" in w]
    assert warned and all("stiffness contrast" in w for w in warned), report["warnings"]


def no_warnings(report):
    assert report["warnings"] == [], report["warnings"]


def balanced(report):
    """The pulled end's reaction balances the clamped end's (no other load)."""
    for level in levels_of(report):
        left, right = (np.asarray(level["end_forces"][name]) for name in ("left", "right"))
        assert np.linalg.norm(left + right) <= 1e-8 * np.linalg.norm(right), level


def sweep_rows(report, out):
    rows = json.loads((out / "error_vs_runtime.json").read_text())
    exact = [r for r in rows if r["method"] == "exact" and r["level"] == 1]
    assert exact and exact[0]["rel_end_force_diff"] <= 1e-10, exact


# --- the catalogue: (mutation, check's exit code, run's exit code, words, check of the report) ---

CATALOGUE = [
    # every tolerance > 0 (outputs and coarsening), refused on load: check and run agree
    (outputs(tolerance=-1), 2, 2, ["outputs.tolerance", "positive", "-1"], None),
    (outputs(tolerance=0), 2, 2, ["outputs.tolerance", "positive"], None),
    (outputs(tolerance=0.0), 2, 2, ["outputs.tolerance", "positive"], None),
    (outputs(tolerance=-1e-12), 2, 2, ["outputs.tolerance", "positive"], None),
    (method("localized", tolerance=-1e-3), 2, 2, ["coarsening.tolerance", "positive"], None),
    (method("localized", tolerance=0), 2, 2, ["coarsening.tolerance", "positive"], None),
    (method("localized", operator_tolerance=-1.0), 2, 2, ["coarsening.operator_tolerance", "positive"], None),
    (method("probing", operator_tolerance=0.0), 2, 2, ["coarsening.operator_tolerance", "positive"], None),
    (method("probing", tolerance=-1), 2, 2, ["coarsening.tolerance", "positive"], None),
    (method("implicit", tolerance=0), 2, 2, ["coarsening.tolerance", "positive"], None),
    (method("implicit", tolerance=-1e-10), 2, 2, ["coarsening.tolerance", "positive"], None),
    (method("localized", tolerance=2.0), 2, 2, ["coarsening.tolerance", "(0, 1)"], None),
    (method("implicit", tolerance=1.0), 2, 2, ["coarsening.tolerance", "(0, 1)"], None),
    # ... and their accepted neighbours: a tiny tolerance flags the exact levels' round-off as such
    (outputs(tolerance=1e-300), 0, 0, ["round-off"], round_off_named(1, 2)),
    (outputs(tolerance=1e-3), 0, 0, [], exact_levels(1e-3)),
    (outputs(tolerance=1), 0, 0, [], no_warnings),
    # error_vs_runtime needs coarse levels (was: a max() traceback)
    (then(mutate("coarsening", {"levels": 0}), outputs(solve_levels=[0], invariance=False, error_vs_runtime=True)),
     2, 2, ["outputs.error_vs_runtime", "coarsening.levels = 0", "levels = 1 or more"], None),
    (then(mutate("coarsening", None), outputs(solve_levels=[0], invariance=False, error_vs_runtime=True)),
     2, 2, ["outputs.error_vs_runtime", "coarsening.levels = 1 or more"], None),
    (then(mutate("coarsening", {"levels": 0}), outputs(solve_levels=[0], invariance=True, error_vs_runtime=False)),
     0, 0, [], nodes_of(100)),
    (then(plain, mutate("coarsening", {"levels": 1}), outputs(solve_levels=[0, 1], error_vs_runtime=True,
                                                              vtu=False, hierarchy_file=False)),
     0, 0, [], "sweep"),
    # a two-row sliver (was: "fine nodes cannot be interpolated linearly", a traceback)
    (sliver(), 0, 0, [], both(exact_levels(), nodes_of(40, 23))),
    (then(sliver(), method("localized", levels=1)), 0, 0, [], both(within_estimate, nodes_of(40, 23))),
    (then(sliver(), method("localized", levels=1, radius=1)), 0, 0, [], within_estimate),
    (then(sliver(), method("probing", levels=1)), 0, 0, [], within_estimate),
    (then(sliver(), method("implicit", levels=1, tolerance=1e-12), outputs(tolerance=1e-14)), 0, 0, [],
     approximation_named("implicit")),
    (then(sliver(), method("implicit", levels=1)), 0, 0, ["approximation of the implicit method, not round-off",
                                                          "coarsening.tolerance"], approximation_named("implicit")),
    (then(sliver(), method("localized", levels=2), outputs(solve_levels=[0, 1, 2])), 0, 0, [],
     both(within_estimate, nodes_of(40, 23, 15))),
    (then(sliver(), method("exact", levels=2), outputs(solve_levels=[0, 1, 2])), 0, 0, [], exact_levels()),
    (then(sliver(both_rows=True), method("localized", levels=1)), 0, 0, [], within_estimate),
    (then(sliver(rows=3), method("localized", levels=2), outputs(solve_levels=[0, 1, 2])), 0, 0, [],
     within_estimate),
    (then(sliver(rows=3), method("exact", levels=2), outputs(solve_levels=[0, 1, 2])), 0, 0, [], exact_levels()),
    (bar_3d, 0, 0, [], both(exact_levels(), nodes_of(80, 29))),
    (then(bar_3d, method("localized", levels=1)), 0, 0, [], within_estimate),
    # a solid one node thick: no stiffness across it on any level; refused by check and run alike
    (then(sliver(rows=1), method("localized", levels=1)), 2, 2, ["body", "20 nodes lie on a line", "one node thick",
                                                                 "two or more nodes across"], None),
    (then(sliver(rows=1), method("implicit", levels=1)), 2, 2, ["body", "one node thick"], None),
    (then(sliver(rows=1), method("exact", levels=1)), 2, 2, ["body", "one node thick", "make the scene 1D"], None),
    (then(sliver(rows=1), mutate("coarsening", {"levels": 0}), outputs(solve_levels=[0])), 2, 2,
     ["body", "one node thick"], None),
    (then(bar_3d, mutate("body.extent", [1.0, 0.1, 0.05])), 2, 2, ["body", "lie on a plane"], None),
    # ... while a scalar field on a line of nodes is well posed: interpolated along its own line
    (then(sliver(rows=1), heat, method("localized", levels=2), outputs(solve_levels=[0, 1, 2])), 0, 0, [],
     within_estimate),
    (then(sliver(rows=1), heat, method("exact", levels=2), outputs(solve_levels=[0, 1, 2])), 0, 0, [],
     exact_levels()),
    # a level that keeps nearly every node (was: MUMPS INFOG(1) = -8 on the 2-DOF K_ff)
    (nearly_all, 0, 0, [], both(exact_levels(), nodes_of(100, 99))),
    (then(nearly_all, method("exact", levels=1, schur_from="previous_level")), 0, 0, [], exact_levels()),
    (then(nearly_all, outputs(vtu=True, displacement_figure={"component": 0})), 0, 0, [], exact_levels()),
    (then(nearly_all, method("localized", levels=1)), 0, 0, [], within_estimate),
    (then(nearly_all, method("probing", levels=1)), 0, 0, [], within_estimate),
    (then(nearly_all, method("implicit", levels=1)), 0, 0, [], nodes_of(100, 99)),
    (then(nearly_all, mutate("region[1].box", [[0.95, 0.0], [1.0, 0.1]])), 0, 0, [],
     both(exact_levels(), nodes_of(100, 97))),
    # zero loads (was: exit 3, "non-finite ... rescale the units")
    (ZERO_PULL, 0, 0, ["zero load"], zero_solution),
    (mutate("boundary[1].displacement", [0.0, 0.0]), 0, 0, [], zero_solution),
    (then(plain, boundary({"region": "left", "displacement": [0.0, 0.0]},
                           {"region": "right", "force": [0.0, 0.0]})), 0, 0, [], zero_solution),
    (then(plain, boundary({"region": "left", "displacement": [0.0, 0.0]},
                           {"region": "right", "force_density": [0.0, 0.0]})), 0, 0, [], zero_solution),
    (then(ZERO_PULL, method("localized")), 0, 0, [], zero_solution),
    (then(ZERO_PULL, method("probing")), 0, 0, [], zero_solution),
    (then(ZERO_PULL, method("implicit")), 0, 0, [], zero_solution),
    (then(ZERO_PULL, method("localized", tolerance=1e-6)), 0, 0, [], zero_solution),
    (then(ZERO_PULL, method("probing", tolerance=1e-6)), 0, 0, [], zero_solution),
    (then(plain, boundary({"region": "left", "displacement": [0.0, 0.0]})), 0, 0, [], zero_solution),
    # a node clamped by its own region (was: "not held by any displacement condition"); a piece held
    # too little is refused by check as by run (the pieces of the bond graph)
    (isolated, 0, 0, [], rigid_reactions),
    (then(isolated, mutate("coarsening", {"levels": 2, "method": "exact", "floating": "refuse"})), 0, 0, [],
     rigid_reactions),
    (then(isolated, mutate("coarsening", {"levels": 0}), outputs(solve_levels=[0])), 0, 0, [], nodes_of(56)),
    (then(isolated, method("localized")), 0, 0, [], within_estimate),
    (then(isolated, mutate("boundary[1].displacement", [0.0, "free"])), 2, 2,
     ["boundary", "piece 2", "1 nodes: [28]", "only 1 of its nodes (1 DOFs)", "prescribe every component"], None),
    (then(isolated, lambda s: s["boundary"].pop(1) and s), 2, 2,
     ["boundary", "piece 2", "not held by any displacement condition"], None),
    (pin([0.0, 0.0]), 2, 2, ["boundary", "only 1 of its nodes (2 DOFs)", "the rotation", "two nodes or more"], None),
    (pin(["free", 0.0]), 2, 2, ["boundary", "only 1 of its nodes (1 DOFs)"], None),
    (then(boundary({"region": "all", "displacement": [0.0, 0.0]}), mutate("coarsening", {"levels": 0}),
           outputs(solve_levels=[0])), 0, 0, [], zero_solution),
    (then(boundary({"region": "all", "displacement": [0.001, 0.0]}), mutate("coarsening", {"levels": 0}),
           outputs(solve_levels=[0])), 0, 0, [], translated(0.001)),
    (boundary({"region": "all", "displacement": [0.0, 0.0]}), 2, 2, ["coarsening.levels", "at most 0"], None),
    # one region in two [[boundary]] entries: the fix is a second region (the forces are reported by region)
    (lambda s: s["boundary"].append({"region": "right", "force": [0.0, 10.0]}) or s, 2, 2,
     ["boundary", "'right' names two conditions", "define a second [[region]]"], None),
    (lambda s: s["region"].append({"name": "right_y", "box": [[0.85, 0.0], [1.0, 0.25]]})
     or s["boundary"].append({"region": "right_y", "force": [0.0, 10.0]}) or s, 0, 0, [], no_warnings),
    # no displacement condition at all (was: check said ok)
    (then(plain, boundary({"region": "right", "force": [1.0, 0.0]})), 2, 2,
     ["boundary", "no displacement condition", "rigid", "add a displacement condition"], None),
    (then(plain, boundary({"region": "right", "force": [1.0, 0.0]}, {"region": "left", "force_density": [0.0, 1.0]})),
     2, 2, ["boundary", "no displacement condition"], None),
    (then(plain, boundary({"region": "left", "displacement": ["free", "free"]},
                           {"region": "right", "force": [1.0, 0.0]})), 2, 2, ["no displacement condition"], None),
    (then(plain, boundary(), mutate("outputs", {"solve_levels": []})), 0, 0, [], nothing_solved),
    # a stiffness contrast in series: its real cause, not "a zero-energy mechanism"
    (band(1e-3), 0, 2, ["material", "stiffness contrast of 1.5e+12", "condition number", "not a zero-energy mechanism",
                        "fix"], None),
    (band(1e-6), 0, 2, ["material", "stiffness contrast of 1.5e+15"], None),
    (band(1.0), 0, 0, ["round-off", "stiffness contrast"], round_off_with_contrast),
    (band(1e6), 0, 0, [], both(no_warnings, balanced)),
    (band(1e-3, levels=0), 0, 0, [], balanced),
    # invariance of approximate levels: their approximation, never "round-off"
    (method("implicit", tolerance=1e-4), 0, 0, ["approximation"], approximation_named("implicit")),
    (method("localized", radius=1), 0, 0, ["approximation"], both(within_estimate, approximation_named("localized"))),
    (method("probing"), 0, 0, [], within_estimate),
    (method("exact"), 0, 0, [], exact_levels()),
]


def messages(report) -> str:
    return " ".join(report["warnings"] + report["notes"])


@pytest.mark.parametrize("change, check_code, run_code, words, verify", CATALOGUE,
                         ids=[f"{i}" for i in range(len(CATALOGUE))])
def test_catalogue(tmp_path, capsys, change, check_code, run_code, words, verify):
    scene = write_scene(tmp_path, change(copy.deepcopy(BASE)))
    out = tmp_path / "out"
    for command, code in (("check", check_code), ("run", run_code)):
        got, err = run_cli([command, scene, "--out", str(out), "--quiet"], capsys)
        assert got == code and "Traceback" not in err, (command, err)
        if code:  # refused in one line holding the words
            assert err.startswith("peri-cg: error: ") and err.count("\n") == 1, err
            assert all(word in err for word in words), (words, err)
    if run_code:
        assert not out.exists()
        return
    report = json.loads((out / "report.json").read_text())
    assert all(word in messages(report) for word in words), (words, messages(report))
    if verify == "sweep":
        sweep_rows(report, out)
    elif verify is not None:
        verify(report)


def test_the_catalogue_is_large_enough():
    assert len(CATALOGUE) >= 60


# --- the pieces behind the catalogue -------------------------------------------------------------

def test_a_sliver_level_spans_both_rows_on_the_lattice():
    """Level 1 of a two-row strip keeps every other node of both rows (the far row by the same
    rule), level 2 every fourth; a wide plate is left as the lattice rule makes it."""
    from peri_cg.coarsening.selection import level_nodes, spanned
    from peri_cg.model.body import grid

    strip = grid([1.0, 0.1], 0.05)
    for m, (nodes, volumes) in enumerate(level_nodes(strip, 2)):
        index = np.rint((strip.points[nodes] - strip.points.min(axis=0)) / strip.h).astype(int)
        assert spanned(strip.points[nodes], strip.h)[0] == 2
        assert sorted(set(index[:, 1])) == [0, 1]
        assert np.all(index[:, 0] % 2**m == 0)
        assert volumes.sum() == pytest.approx(strip.volumes.sum(), rel=1e-14)
    plate = grid([1.0, 0.5], 0.05)
    index = np.rint((plate.points - plate.points.min(axis=0)) / plate.h).astype(int)
    nodes, _ = level_nodes(plate, 1)[1]
    assert np.array_equal(nodes, np.flatnonzero(np.all(index % 2 == 0, axis=1)))


def test_interpolation_within_a_lower_dimensional_body():
    """Nodes on a line in 2D (or a plane in 3D) are interpolated in their own coordinates, linear
    fields reproduced; fine nodes off the coarse nodes' line are refused with the field and a fix."""
    from peri_cg.coarsening.interpolation import linear_weights
    from peri_cg.errors import InputError

    x = np.linspace(0.0, 1.0, 21)
    for fine in (np.column_stack([x, 0.3 + 0 * x]), np.column_stack([x, 2 * x, 0.5 - x])):
        W = linear_weights(fine[::2], fine).toarray()
        assert np.abs(W @ fine[::2] - fine).max() <= 1e-14 and np.abs(W.sum(axis=1) - 1).max() <= 1e-14
    plane = np.array([[i, j, 0.0] for i in range(6) for j in range(6)]) * 0.1
    coarse = plane[::2]
    assert np.abs(linear_weights(coarse, plane).toarray() @ coarse - plane).max() <= 1e-14
    with pytest.raises(InputError, match="coarsening.keep") as caught:
        linear_weights(np.column_stack([x, 0 * x])[::2], np.array([[0.5, 0.4]]))
    assert caught.value.field == "coarsening.method"


def test_a_2x2_bar_level_spans_three_dimensions():
    from peri_cg.coarsening.selection import level_nodes, spanned
    from peri_cg.model.body import grid

    bar = grid([1.0, 0.1, 0.1], 0.05)
    for nodes, _ in level_nodes(bar, 2):
        assert spanned(bar.points[nodes], bar.h)[0] == 3


def test_a_single_node_piece_is_held_by_its_own_clamp():
    from peri_cg.model.pieces import pins_rigid_motion, unpinned

    point = np.array([[0.3, 0.7]])
    assert pins_rigid_motion(point, 2, 2, np.array([[True, True]]))
    assert not pins_rigid_motion(point, 2, 2, np.array([[True, False]]))
    line = np.array([[0.0, 0.0], [0.1, 0.0]])
    assert not pins_rigid_motion(line, 2, 2, np.array([[True, True], [False, False]]))  # it can rotate
    assert pins_rigid_motion(line, 2, 2, np.array([[True, True], [True, True]]))
    points = np.array([[0.0, 0.0], [0.05, 0.0], [0.0, 0.05], [0.5, 0.5]])
    labels = np.array([0, 0, 0, 1])  # piece 1 is one node, retained: held
    assert unpinned(labels, np.arange(4), np.array([0, 1, 2, 3]), points, 2) == []
    assert [p for p, _ in unpinned(labels, np.arange(4), np.array([0, 1, 2]), points, 2)] == [1]


@pytest.mark.parametrize("excluded", [1, 2, 5, 64, 65, 90])
def test_the_dense_schur_path_equals_mumps(monkeypatch, excluded):
    """A small excluded block is condensed densely; the result equals MUMPS's (which does the
    larger ones, retrying with more workspace) and K_cc - K_cf K_ff^-1 K_fc in dense algebra."""
    import scipy.sparse as sp

    from peri_cg.linalg import mumps

    rng = np.random.default_rng(excluded)
    n = 120
    A = sp.random(n, n, density=0.05, random_state=rng)
    K = sp.csr_matrix(A @ A.T + sp.identity(n) * 5.0)
    keep = np.sort(rng.choice(n, n - excluded, replace=False))
    free = np.setdiff1d(np.arange(n), keep)
    D = K.toarray()
    expected = D[np.ix_(keep, keep)] - D[np.ix_(keep, free)] @ np.linalg.solve(D[np.ix_(free, free)],
                                                                             D[np.ix_(free, keep)])
    got = mumps.mumps_schur(K, keep)
    assert mumps.last_stats["factor_type"] == ("dense" if excluded <= mumps.DENSE_EXCLUDED else "cholesky")
    monkeypatch.setattr(mumps, "DENSE_EXCLUDED", 0)
    through_mumps = mumps.mumps_schur(K, keep)
    scale = np.abs(expected).max()
    assert np.abs(got - expected).max() <= 1e-12 * scale
    assert np.abs(through_mumps - expected).max() <= 1e-12 * scale


def test_a_singular_small_block_is_refused():
    import scipy.sparse as sp

    from peri_cg.errors import SingularBlock
    from peri_cg.linalg.mumps import mumps_schur

    K = sp.csr_matrix(np.diag([1.0, 2.0, 3.0, 0.0]))  # the excluded DOF 3 has no stiffness
    with pytest.raises(SingularBlock, match="singular"):
        mumps_schur(K, np.array([0, 1, 2]))


def test_zero_and_round_off_differences():
    from peri_cg.studies.invariance import force_difference, ratio, relative_difference

    assert ratio(0.0, 0.0) == 0.0 and ratio(1.0, 0.0) == np.inf and ratio(1.0, 4.0) == 0.25
    assert relative_difference(np.zeros(3), np.zeros(3), 0.0) == 0.0
    zero = {"a": np.zeros(2), "b": np.zeros(2)}
    assert force_difference(zero, zero, "a") == 0.0
    moved = {"a": np.array([1e-10, 0.0]), "b": np.zeros(2)}
    assert force_difference(moved, zero, "a") == np.inf
    assert force_difference(moved, zero, "a", scale=1e2) == pytest.approx(1e-12)


def test_the_sweep_refuses_no_coarse_level():
    from peri_cg.errors import InputError
    from peri_cg.studies.error_runtime import sweep

    with pytest.raises(InputError, match="levels >= 1"):
        sweep(None, None, 2, None, 0, None)


def test_the_scene_catalogue_leaves_no_stray_output(tmp_path, capsys):
    """A refused run (here: the contrast band) writes nothing at --out."""
    scene = write_scene(tmp_path, band(1e-3)(copy.deepcopy(BASE)))
    got, _ = run_cli(["run", scene, "--out", str(tmp_path / "out"), "--quiet"], capsys)
    assert got == 2 and not (tmp_path / "out").exists()
    assert not list(Path(tmp_path).glob(".out.staging-*"))


def test_a_k_ff_factor_short_of_workspace_is_factored_again(monkeypatch):
    """MumpsFactor (the exact transfer's K_ff) retries a workspace failure with ICNTL(14) = 100,
    as the solves and the Schur complements do; another failure is raised at once."""
    import scipy.sparse as sp

    from peri_cg.errors import SolverError
    from peri_cg.linalg import factor

    real, tries = factor.MumpsFactor._set_up, []

    def short_once(self, prefix, workspace):
        tries.append(workspace)
        if len(tries) == 1:
            error = SolverError("MUMPS factorization of K_ff failed: INFOG(1) = -9")
            error.infog = -9
            raise error
        real(self, prefix, workspace)

    monkeypatch.setattr(factor.MumpsFactor, "_set_up", short_once)
    K = sp.csr_matrix(np.array([[2.0, -1.0], [-1.0, 2.0]]))
    with factor.MumpsFactor(K) as F:
        assert np.allclose(F.solve(np.array([1.0, 1.0])), [1.0, 1.0], rtol=1e-14)
    assert tries == [None, 100]

    def broken(self, prefix, workspace):
        tries.append(workspace)
        error = SolverError("MUMPS factorization of K_ff failed: INFOG(1) = -5")
        error.infog = -5
        raise error

    monkeypatch.setattr(factor.MumpsFactor, "_set_up", broken)
    tries.clear()
    with pytest.raises(SolverError, match="-5"):
        factor.MumpsFactor(K)
    assert tries == [None]
