"""The [nonlinear] scene section (issue 23 section 4; app/stages/nonlinear.py): a scene run writes
every file and report entry, the re-coarsened levels take level 0's Newton iterates, Newton with
the exact tangent converges quadratically, the first step of a tiny load is the linear solve with
K, a step that does not converge is a warning with the state so far written, and bad values are
one line, the same for `check` and `run`."""
from __future__ import annotations

import copy
import csv
import json

import meshio
import numpy as np
import pytest
import scipy.sparse.linalg as spla

from test_damage import refused_alike, run_scene

pytestmark = pytest.mark.petsc

# The shipped cantilever_large_deflection at twice its spacing: 20 x 4 nodes, the tip moved 0.6 across
# (30 % of the length) in 3 load steps.
SCENE = {
    "scene": {"name": "small_cantilever", "dimension": 2},
    "body": {"kind": "grid", "extent": [2.0, 0.4], "spacing": 0.1, "thickness": 0.1},
    "horizon": {"factor": 3.015},
    "material": [{"name": "aluminium", "law": "bond_based", "youngs_modulus": 7.0e10, "plane": "stress"}],
    "region": [{"name": "left", "box": [[0.0, 0.0], [0.15, 0.4]]},
               {"name": "right", "box": [[1.85, 0.0], [2.0, 0.4]]}],
    "boundary": [{"region": "left", "displacement": [0.0, 0.0]},
                 {"region": "right", "displacement": ["free", 0.6]}],
    "nonlinear": {"steps": 3, "levels": [0, 1]},
}
FILES = ("nonlinear_iterations.csv", "nonlinear_iterations.json", "nonlinear.pvd", "nonlinear_convergence.png")


def with_nonlinear(**changes) -> dict:
    """SCENE with its [nonlinear] keys changed (a key given None removed)."""
    scene = copy.deepcopy(SCENE)
    scene["nonlinear"] = {k: v for k, v in {**scene["nonlinear"], **changes}.items() if v is not None}
    return scene


@pytest.fixture(scope="module")
def cantilever(tmp_path_factory):
    """The scene's run: (report, output directory)."""
    directory = tmp_path_factory.mktemp("cantilever")
    code, err = run_scene(directory, SCENE)
    assert code == 0, err
    return json.loads((directory / "out" / "report.json").read_text()), directory / "out"


def rows_of(out) -> list[dict]:
    return json.loads((out / "nonlinear_iterations.json").read_text())["rows"]


def test_the_scene_run_writes_every_file_and_report_entry(cantilever, PETSc):
    from peri_cg.app import scene as scenes
    from peri_cg.coarsening.hierarchy import Level
    from peri_cg.model.assembly import stiffness
    from peri_cg.solvers.problem import solve

    report, out = cantilever
    d = report["nonlinear"]
    assert d["complete"] and d["levels"] == [0, 1] and d["steps"] == 3 and d["tolerance"] == 1e-10
    assert {name for name in FILES} <= set(d["files"]) <= set(report["files"])
    for name in d["files"]:
        assert (out / name).stat().st_size > 0, name
    rows = rows_of(out)
    with open(out / "nonlinear_iterations.csv") as f:
        table = list(csv.DictReader(f))
    assert len(rows) == len(table) == sum(r["iterations"] for r in d["rows"])
    assert [float(r["residual"]) for r in table] == [r["residual"] for r in rows]
    assert (out / "nonlinear.pvd").read_text().count("<DataSet") == 3
    zero, one = d["rows"]
    for r in (zero, one):
        assert r["load_factors"] == pytest.approx([1 / 3, 2 / 3, 1.0]) and max(r["residuals"]) <= 1e-10
        assert len(r["iterations_per_step"]) == 3 and sum(r["iterations_per_step"]) == r["iterations"]
        assert set(r["mean_seconds"]) == {"assemble", "coarsen", "solve", "refine"} and r["seconds"] > 0
    assert zero["mean_seconds"]["coarsen"] == 0 and one["mean_seconds"]["coarsen"] > 0
    assert one["recoarsen_vs_level0_step"] > 0 and one["level0_step_seconds"] == zero["mean_seconds"]["solve"]
    assert one["dofs"] < zero["dofs"] == 160
    last = meshio.read(out / "nonlinear" / "nonlinear_0003.vtu").point_data["displacement"]
    loaded = scenes.load(str(out.parent / "scene.toml"))
    model = scenes.build(loaded)
    right = model.regions["right"]
    np.testing.assert_allclose(last[right, 1], 0.6, rtol=0, atol=1e-12)
    assert np.abs(last[right, 0]).max() > 0.05   # the tip moves back along the axis: large rotation
    # geometrically nonlinear: the tip force differs from the linear one by more than 1 %
    level0 = Level(0, np.arange(model.body.n_nodes), model.body.volumes,
                   stiffness(model.body, model.bonds, model.materials, model.mixing), 2)
    linear = solve(level0, model.problem, PETSc.COMM_SELF).forces["right"][1]
    assert abs(zero["forces"]["right"][1] - linear) > 1e-2 * abs(linear)
    md = (out / "report.md").read_text()
    assert "Nonlinear (geometrically nonlinear Newton, 3 load steps" in md and "| re-coarsening / level-0 step |" in md
    assert "| 1 | " in md.split("Nonlinear (")[1]


def test_the_recoarsened_level_takes_level_0s_iterates(cantilever):
    """Level 1 (every Newton step on the re-coarsened tangent, refined): the same iterations, the
    same residual history, the same solution as level 0."""
    report, out = cantilever
    zero, one = report["nonlinear"]["rows"]
    assert one["same_iterations"] and one["iterations_per_step"] == zero["iterations_per_step"]
    assert one["agreement"] <= 1e-9
    rows = rows_of(out)
    fine = [r for r in rows if r["level"] == 0]
    coarse = [r for r in rows if r["level"] == 1]
    assert [(r["step"], r["iteration"]) for r in coarse] == [(r["step"], r["iteration"]) for r in fine]
    for a, b in zip(fine, coarse):
        assert b["residual"] == pytest.approx(a["residual"], rel=1e-6, abs=1e-12)
    for name in ("left", "right"):
        np.testing.assert_allclose(one["forces"][name], zero["forces"][name], rtol=0,
                                   atol=1e-9 * np.abs(zero["forces"][name]).max())


def test_newton_with_the_exact_tangent_converges_quadratically(cantilever):
    """r_{k+1} <= C r_k^2 wherever r_k is well above round-off (1e-6: below it r_{k+1} is at the
    floor of about 1e-14), on every load step of both levels: Newton's rate with the exact tangent."""
    report, out = cantilever
    rows = rows_of(out)
    pairs = []
    for level in (0, 1):
        final = report["nonlinear"]["rows"][level]["residuals"]
        for step in (1, 2, 3):
            history = [r["residual"] for r in rows if r["level"] == level and r["step"] == step][1:]  # after the predictor
            history.append(final[step - 1])
            pairs += [(a, b) for a, b in zip(history, history[1:]) if a >= 1e-6]
    assert len(pairs) >= 6
    ratios = [b / a**2 for a, b in pairs]
    assert max(ratios) <= 10.0, pairs
    assert all(b <= 1e-2 * a for a, b in pairs), pairs   # far faster than linear


def test_the_first_newton_step_of_a_tiny_load_is_the_linear_solve(tmp_path):
    """A tip moved 1e-7 in one load step: the predictor (the first Newton step, T(0) = K) already
    meets a tolerance of 1e-4, and it is the linear solution K_ff u_f = f_f - K_fc u_c (scipy's
    sparse LU on peri_cg's K), on level 0 and on level 1."""
    from peri_cg.app import scene as scenes
    from peri_cg.coarsening.hierarchy import Level
    from peri_cg.model.assembly import stiffness

    scene = with_nonlinear(steps=1, tolerance=1e-4)
    scene["boundary"][1]["displacement"] = ["free", 1e-7]
    code, err = run_scene(tmp_path, scene)
    assert code == 0, err
    out = tmp_path / "out"
    zero, one = json.loads((out / "report.json").read_text())["nonlinear"]["rows"]
    assert zero["iterations_per_step"] == one["iterations_per_step"] == [1]
    u = meshio.read(out / "nonlinear" / "nonlinear_0001.vtu").point_data["displacement"][:, :2].ravel()
    model = scenes.build(scenes.load(str(tmp_path / "scene.toml")))
    K = stiffness(model.body, model.bonds, model.materials, model.mixing).tocsr()
    fixed, values = model.problem.constraints(Level(0, np.arange(model.body.n_nodes), model.body.volumes, None, 2))
    free = np.setdiff1d(np.arange(K.shape[0]), fixed)
    linear = np.zeros(K.shape[0])
    linear[fixed] = values
    linear[free] = spla.spsolve(K[free][:, free].tocsc(), -K[free][:, fixed] @ values)
    assert np.abs(u - linear).max() <= 1e-9 * np.abs(linear).max()
    assert one["agreement"] <= 1e-9


def test_a_step_that_does_not_converge_is_a_warning_with_the_state_so_far(tmp_path):
    code, err = run_scene(tmp_path, with_nonlinear(max_iterations=2, levels=[0]))
    assert code == 0 and "Traceback" not in err, err
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    d = report["nonlinear"]
    assert not d["complete"] and not d["rows"][0]["complete"] and d["rows"][0]["load_factors"] == []
    warning = next(w for w in report["warnings"] if w.startswith("nonlinear:"))
    assert "nonlinear.max_iterations" in warning and "nonlinear.steps" in warning and "load step 1 of 3" in warning
    for name in FILES:
        assert (tmp_path / "out" / name).exists()
    assert "NO (state so far written)" in (tmp_path / "out" / "report.md").read_text()


def test_the_stage_is_estimated_from_its_steps_and_levels():
    from peri_cg.app.newton_estimate import nonlinear_estimate

    assemble, level0 = {"bytes": 1e6, "seconds": 0.01}, {"bytes": 2e6, "flops": 1e8}
    one = nonlinear_estimate({"steps": 4, "levels": [0]}, assemble, level0, 1e10, 640, 2)
    two = nonlinear_estimate({"steps": 4, "levels": [0, 1]}, assemble, level0, 1e10, 640, 2)
    more = nonlinear_estimate({"steps": 8, "levels": [0]}, assemble, level0, 1e10, 640, 2)
    assert one["stage"] == "nonlinear" and one["field"] == "nonlinear.steps"
    assert one["seconds"] < two["seconds"] and one["seconds"] < more["seconds"] and one["bytes"] < two["bytes"]


BAD = [
    (with_nonlinear(steps=None), "nonlinear.steps: missing; add steps = 5"),
    (with_nonlinear(steps=0), "nonlinear.steps: must be an integer >= 1"),
    (with_nonlinear(max_iterations=0), "nonlinear.max_iterations: must be an integer >= 1"),
    (with_nonlinear(tolerance=0.0), "nonlinear.tolerance: must be a positive finite number"),
    (with_nonlinear(tolerance=float("nan")), "nonlinear.tolerance: must be a finite number"),
    (with_nonlinear(tolerance=-1e-8), "nonlinear.tolerance: must be a positive finite number"),
    (with_nonlinear(levels=[]), "nonlinear.levels: is empty"),
    (with_nonlinear(levels=[0, -1]), "nonlinear.levels[1]: must be an integer >= 0"),
    (with_nonlinear(levels=[0, 1.5]), "nonlinear.levels[1]: must be an integer >= 0"),
    (with_nonlinear(levels=[1, 1]), "nonlinear.levels[1]: level 1 is given twice"),
    (with_nonlinear(levels=[0, 20]), "nonlinear.levels[1]: the body gives at most"),
    (with_nonlinear(line_search="yes"), "nonlinear.line_search"),
    (with_nonlinear(substeps=2), "nonlinear.substeps"),
    (dict(with_nonlinear(), material=[{"name": "m", "law": "diffusion", "conductivity": 1.0}],
          boundary=[{"region": "left", "temperature": [0.0]}, {"region": "right", "temperature": [1.0]}]),
     "material[0].law: a diffusion law is linear"),
    (dict(with_nonlinear(), boundary=[]), "nonlinear: needs a [[boundary]] problem"),
]


@pytest.mark.parametrize("scene, message", BAD, ids=[message for _, message in BAD])
def test_bad_nonlinear_input_is_one_line_the_same_for_check_and_run(tmp_path, scene, message):
    refused_alike(tmp_path, scene, message, ("give", "use", "add", "e.g.", "remove", "not allowed", "must be",
                                             "unknown"))
