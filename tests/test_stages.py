"""The stage registry of a scene run (app/stages), the method-dependent [coarsening] keys, and what
the runner hands down: the communicator, the masses, and a hierarchy closed however the run ends.

The scenes are the small plate of tests/test_scenes.py (16 x 8 nodes).
"""
from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from test_scenes import base_scene, level3_scene, levels, run_inprocess, stages

pytestmark = [pytest.mark.petsc, pytest.mark.usefixtures("PETSc")]

ORDER = ["model", "assemble", "coarsen", "solve level 0", "solve level 1", "solve level 2", "solve level 3",
         "invariance", "dynamics", "damage", "nonlinear", "stability", "error_vs_runtime", "refine", "micromodulus_figure", "displacement_figure", "vtu", "hierarchy_file",
         "report"]


def parsed(data: dict, source: str = "s.toml"):
    from peri_cg.app import scene

    return scene.parse(copy.deepcopy(data), source)


# --- the registry and the plan ----------------------------------------------------------------

def test_the_registry_gives_the_order_and_the_plan_the_skips(tmp_path):
    from peri_cg.app import stages as registry
    from peri_cg.app.plan import make_plan

    data = level3_scene()
    steps = make_plan(parsed(data)).steps
    assert [s.name for s in steps] == ORDER
    assert [s.name for s in steps if s.wanted] == ["model", "assemble", "coarsen", "solve level 3", "report"]
    assert {s.reason for s in steps if not s.wanted} == {registry.NOT_REQUESTED}
    report = run_inprocess(data, tmp_path)  # without a cache, the run does what the plan says
    assert [(r["name"], r["ran"], r["reason"]) for r in report["stages"]] == [(s.name, s.wanted, s.reason)
                                                                             for s in steps]


def test_needs_come_from_earlier_stages_and_every_report_section_has_a_writer(tmp_path):
    from peri_cg.app.stages import REGISTRY, Context

    fields = {f.name for f in dataclasses.fields(Context)}
    provided = {"scene", "plan", "comm"}
    for stage in REGISTRY:
        assert set(stage.needs) <= provided, (stage.name, set(stage.needs) - provided)
        assert set(stage.needs) | set(stage.provides) <= fields, stage.name
        provided |= set(stage.provides)
    names = [stage.name for stage in REGISTRY]
    assert len(set(names)) == len(names)
    report = run_inprocess(base_scene(), tmp_path)
    assert set().union(*(stage.writes for stage in REGISTRY)) == set(report)


def test_a_new_stage_is_one_registry_entry(tmp_path, monkeypatch):
    from peri_cg.app import stages as registry

    seen = {}

    def run_extra(context):
        seen["levels"] = len(context.hierarchy)
        context.write("extra.txt", lambda path: Path(path).write_text("extra\n"))

    extra = registry.Stage("extra", run_extra, wanted=lambda plan: plan.invariance, needs=("hierarchy",),
                           writes=("files",))
    monkeypatch.setattr(registry, "REGISTRY", registry.REGISTRY[:-1] + (extra,) + registry.REGISTRY[-1:])
    report = run_inprocess(base_scene(), tmp_path)
    assert [s["name"] for s in report["stages"]][-2:] == ["extra", "report"] and report["stages"][-2]["ran"]
    assert seen == {"levels": 3} and "extra.txt" in report["files"]
    assert "| extra | yes |" in (tmp_path / "report.md").read_text()


# --- what the runner hands down -----------------------------------------------------------------

@pytest.fixture
def closes(monkeypatch):
    """The hierarchies closed during the test, in order."""
    from peri_cg.coarsening.hierarchy import Hierarchy

    closed, original = [], Hierarchy.close

    def close(self):
        closed.append(self)
        original(self)

    monkeypatch.setattr(Hierarchy, "close", close)
    return closed


def test_the_hierarchy_is_closed_after_a_run_and_after_a_failing_stage(PETSc, tmp_path, monkeypatch, closes):
    from peri_cg.app import pipeline
    from peri_cg.app import stages as registry

    data = base_scene(refine={"region": {"disc": {"center": [0.4, 0.12], "radius": 0.1}}, "level": 2})
    runner = pipeline.Runner(parsed(data), str(tmp_path / "ok"), PETSc.COMM_WORLD)
    report = runner.run()
    assert report["counts"]["factorizations"] > 0 and closes == [runner.hierarchy]

    def fail(context):
        raise RuntimeError("boom")

    broken = registry.Stage("broken", fail, needs=("hierarchy",))
    monkeypatch.setattr(registry, "REGISTRY", registry.REGISTRY[:4] + (broken,) + registry.REGISTRY[4:])
    failing = pipeline.Runner(parsed(data), str(tmp_path / "broken"), PETSc.COMM_WORLD)
    with pytest.raises(RuntimeError, match="boom"):
        failing.run()
    assert closes[-1] is failing.hierarchy and len(closes) == 2
    assert failing.stages[-1].name == "broken" and failing.stages[-1].ran and failing.stages[-1].seconds >= 0
    assert not (tmp_path / "broken").exists()

    unmet = registry.Stage("unmet", fail, needs=("refined",))  # refine runs later: an order mistake
    monkeypatch.setattr(registry, "REGISTRY", registry.REGISTRY[:4] + (unmet,) + registry.REGISTRY[5:])
    with pytest.raises(RuntimeError, match=r"stage 'unmet' needs \['refined'\]"):
        pipeline.Runner(parsed(data), str(tmp_path / "unmet"), PETSc.COMM_WORLD).run()
    assert len(closes) == 3


def test_the_communicator_and_the_masses_reach_the_hierarchy_also_from_the_cache(PETSc, tmp_path):
    from peri_cg.app import pipeline
    from peri_cg.app.stages.model import nodal_masses

    loaded = parsed(base_scene(stability=True, hierarchy_file=True))
    runs = []
    for _ in range(2):  # built, then loaded from hierarchy.npz
        runner = pipeline.Runner(loaded, str(tmp_path), PETSc.COMM_SELF)
        runs.append((runner, runner.run()))
    (built, first), (cached, second) = runs
    assert stages(first)["coarsen"]["ran"] and not stages(second)["coarsen"]["ran"]
    for runner in (built, cached):
        hierarchy = runner.hierarchy
        assert hierarchy.comm is PETSc.COMM_SELF
        np.testing.assert_array_equal(hierarchy.mass0, nodal_masses(runner.model))
        for m in range(len(hierarchy)):  # lumped masses aggregate like volumes: the total is kept
            assert np.isclose(hierarchy.nodal_mass(m).sum(), hierarchy.mass0.sum(), rtol=1e-13)
    assert [r["stability"] for r in second["levels"]] == [r["stability"] for r in first["levels"]]
    assert all(r["stability"]["critical_time_step"] > 0 for r in first["levels"])


def test_a_runner_without_a_communicator_does_not_guess_one(tmp_path):
    from peri_cg.app import pipeline

    runner = pipeline.Runner(parsed(base_scene()), str(tmp_path))  # enough for `peri-cg check`
    assert runner.plan.solve_levels == [0, 1, 2]
    with pytest.raises(TypeError, match="communicator"):
        runner.run()
    assert not tmp_path.joinpath("report.json").exists()


# --- [coarsening]: the common keys and the method's own --------------------------------------------

@pytest.fixture
def dummy_method(monkeypatch):
    """A registered method "dummy" with one option, `stride` (an integer >= 1)."""
    from peri_cg.app import schema
    from peri_cg.coarsening import methods
    from peri_cg.coarsening.base import Coarsener
    from peri_cg.errors import InputError

    class Dummy(Coarsener):
        name = "dummy"
        SCHEMA = {"stride": (int, False, None)}

        def __init__(self, stride: int = 1):
            super().__init__(stride=stride)
            if stride < 1:
                raise InputError(f"stride must be >= 1, got {stride}", field="coarsening.stride")

    monkeypatch.setitem(methods.METHODS, "dummy", methods.Entry(Dummy))
    monkeypatch.setitem(schema.SCHEMA["coarsening"][0], "method", (str, False, tuple(methods.scene_methods())))
    return Dummy


@pytest.mark.parametrize("table, field, text", [
    ({"method": "dummy", "schur_from": "previous_level"}, "coarsening.schur_from", "only for method 'exact'"),
    ({"stride": 2}, "coarsening.stride", "only for method 'dummy'"),
    ({"method": "dummy", "strid": 2}, "coarsening.strid", "unknown key; did you mean 'stride'?"),
    ({"method": "dummy", "stride": "2"}, "coarsening.stride", "must be an integer"),
    ({"method": "nope", "schur_from": "previous_level"}, "coarsening.method", "'nope' is not one of"),
    ({"schur_from": "sideways"}, "coarsening.schur_from", "is not one of ['level_0', 'previous_level']"),
], ids=["other-method's-key", "key-of-a-method-not-chosen", "typo", "type", "unknown-method", "choice"])
def test_coarsening_keys_are_the_common_ones_and_the_methods(dummy_method, table, field, text):
    from peri_cg.app import scene

    data = base_scene()
    data["coarsening"].update(table)
    with pytest.raises(scene.SceneError) as info:
        parsed(data)
    assert str(info.value).startswith(f"s.toml: {field}: ") and text in str(info.value), str(info.value)


def test_the_method_and_its_options_come_from_the_scene(dummy_method):
    from peri_cg.app import scene
    from peri_cg.app.plan import make_plan
    from peri_cg.coarsening.methods import from_scene

    data = base_scene()
    data["coarsening"].update(method="dummy", stride=2)
    method = from_scene(parsed(data).section("coarsening"))
    assert isinstance(method, dummy_method) and method.options == {"stride": 2}
    data["coarsening"]["stride"] = 0  # the right shape, a bad value: refused by the plan, before any stage
    with pytest.raises(scene.SceneError, match=r"^s\.toml: coarsening\.stride: stride must be >= 1, got 0$"):
        make_plan(parsed(data))


def test_the_cache_key_follows_the_method_and_its_options(dummy_method):
    tables = {"default": {}, "level_0": {"schur_from": "level_0"}, "previous_level": {"schur_from": "previous_level"},
              "dummy": {"method": "dummy"}, "dummy-2": {"method": "dummy", "stride": 2}}
    keys = {}
    for name, table in tables.items():
        data = base_scene()
        data["coarsening"].update(table)
        keys[name] = parsed(data).hierarchy_key(np.arange(4))
    assert len(set(keys.values())) == len(keys), keys
    assert parsed(base_scene()).hierarchy_key(np.arange(4)) == keys["default"]


# --- report.md ------------------------------------------------------------------------------------

def test_report_md_shows_the_sections_that_have_content():
    from peri_cg.app.report import markdown

    report = {"scene": "tiny", "ranks": 2, "parallel": {"route": "distributed"}, "scene_sha256": "0123456789abcdef" * 4,
              "model": {"nodes": 4, "bonds": 3, "horizon": 0.30000001},
              "levels": [{"level": 0, "nodes": 4, "dofs": 4, "built": True, "nonzeros": 10, "build_seconds": 0.0},
                         {"level": 1, "nodes": 2, "dofs": 2, "built": False, "nonzeros": 0, "build_seconds": 0.0}],
              "invariance": None, "refine": None, "warnings": ["mind the gap"],
              "stages": [{"name": "model", "ran": True, "seconds": 0.25, "reason": ""},
                         {"name": "vtu", "ran": False, "seconds": 0.0, "reason": "not requested"}]}
    assert markdown(report) == "\n".join([
        "# tiny", "", "4 level-0 nodes, 3 bonds, horizon 0.3, 2 rank(s), distributed route; scene sha256 `0123456789abcdef`", "",
        "| level | nodes | DOFs | nonzeros | build s | solve s | max rel du vs level 0 | rel dF vs level 0 | "
        "error bound |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        "| 0 | 4 | 4 | 10 | 0.000 | - | - | - | - |",
        "| 1 | 2 | 2 | - | 0.000 | - | - | - | - |",
        "", "Warnings:", "", "- mind the gap",
        "", "| stage | ran | seconds | reason skipped |", "|---|---|---:|---|",
        "| model | yes | 0.250 |  |", "| vtu | no | 0.000 | not requested |", ""])


# --- the route of a run under MPI (plan.route) --------------------------------------------------

def localized_scene(**outputs) -> dict:
    data = base_scene(**outputs)
    data["coarsening"] = {"levels": 2, "method": "localized", "radius": 2}
    return data


@pytest.mark.parametrize("change, field", [
    (lambda d: d["coarsening"].update(method="exact", radius=None), "coarsening.method"),
    (lambda d: d["outputs"].update(error_vs_runtime=True), "outputs.error_vs_runtime"),
    (lambda d: d["outputs"].update(hierarchy_file=True), "outputs.hierarchy_file"),
])
def test_auto_takes_the_distributed_route_on_several_ranks_unless_the_scene_needs_the_other(change, field):
    """"auto": distributed on 2 ranks for a localized scene at a fixed radius; each output or
    option the distributed route lacks keeps the replicated route, with a note naming it; the
    explicit "distributed" is then refused, naming parallel.route and the blocking field."""
    from peri_cg.app.plan import make_plan
    from peri_cg.app.scene import SceneError

    data = localized_scene()
    assert (make_plan(parsed(data), ranks=2).route, make_plan(parsed(data), ranks=1).route) == ("distributed",
                                                                                                "replicated")
    change(data)
    data["coarsening"] = {k: v for k, v in data["coarsening"].items() if v is not None}
    plan = make_plan(parsed(data), ranks=2)
    assert plan.route == "replicated" and field in plan.route_note and "2 ranks" in plan.route_note
    assert make_plan(parsed(data), ranks=1).route_note == ""
    data["parallel"] = {"route": "distributed"}
    with pytest.raises(SceneError, match="parallel.route") as error:
        make_plan(parsed(data), ranks=2)
    assert field in str(error.value)
    data["parallel"] = {"route": "replicated"}
    assert make_plan(parsed(data), ranks=2).route == "replicated"


def test_a_level0_scene_takes_the_distributed_route_with_any_method():
    from peri_cg.app.plan import make_plan

    data = base_scene()
    data["coarsening"] = {"levels": 0}
    data["outputs"] = {"solve_levels": [0]}
    assert make_plan(parsed(data), ranks=2).route == "distributed"


@pytest.mark.parametrize("coarsening", [{"method": "localized", "radius": 2},
                                        {"method": "implicit", "tolerance": 1e-11, "radius": 1}],
                         ids=["localized", "implicit"])
def test_the_distributed_route_in_process_on_one_rank_matches_the_replicated_run(tmp_path, coarsening):
    """route = "distributed" on one rank (the same stages, no global bonds): the same levels,
    forces, bounds and spectra (outputs.stability) as the replicated run, to 1e-12; the report says
    which route ran. The implicit (matrix-free exact) levels agree too."""
    from peri_cg.studies import agreement

    data = localized_scene(vtu=True, stability=coarsening["method"] == "localized")  # (no spectra of implicit levels)
    data["coarsening"] = {"levels": 2, **coarsening}
    data["crack"] = [{"segment": [[0.4, 0.0], [0.4, 0.12]]}]
    replicated = run_inprocess(data, tmp_path / "replicated")
    data["parallel"] = {"route": "distributed"}
    distributed = run_inprocess(data, tmp_path / "distributed")
    assert (replicated["parallel"]["route"], distributed["parallel"]["route"]) == ("replicated", "distributed")
    assert distributed["model"]["bonds"] == replicated["model"]["bonds"] > 0
    result = agreement.compare(replicated, dict(distributed, scene_sha256=replicated["scene_sha256"]), 1e-12)
    assert result.compared > 30 and result.passed, result.summary()


def test_spectra_of_matrix_free_levels_are_refused_before_anything_runs():
    """outputs.stability with the implicit method: SLEPc's shift and invert needs a stored K^m;
    refused naming the field (it used to fail inside the eigensolver, "method duplicate()")."""
    from peri_cg.app.plan import make_plan
    from peri_cg.app.scene import SceneError

    data = base_scene(stability=True)
    data["coarsening"] = {"levels": 2, "method": "implicit"}
    with pytest.raises(SceneError, match="outputs.stability: the spectra need stored levels"):
        make_plan(parsed(data))


def test_more_ranks_than_nodes_is_a_clear_error_on_the_distributed_route():
    """A rank that would own no node: refused naming parallel.route before any work (it used to
    surface as "Body.points is empty" about the horizon)."""
    from peri_cg.app.plan import make_plan
    from peri_cg.app.scene import SceneError, build
    from peri_cg.app.stages import Context
    from peri_cg.app.stages import distributed as route
    from peri_cg.app.stages.base import Remap, remapped
    from peri_cg.errors import InputError

    class ManyRanks:  # more ranks than the plate's 128 nodes
        def getSize(self):
            return 200

        def getRank(self):
            return 0

    data = base_scene()
    data["outputs"], data["coarsening"] = {"solve_levels": [0]}, {"levels": 0}
    data["parallel"] = {"route": "distributed"}  # asked for: "auto" falls back instead (tests/test_user_view.py)
    scene = parsed(data)
    plan = make_plan(scene, ranks=200)
    context = Context(scene, plan, ManyRanks())
    context.model = build(scene, bonds=False)
    with pytest.raises(SceneError, match=r"parallel.route: 200 ranks for a body of 128 nodes"):
        with remapped(scene, (Remap(InputError, "horizon"),)):
            route.run_model(context)


# --- invariance of an approximate level: its own error estimate, not round-off -----------------

def test_an_approximate_level_is_judged_by_its_error_estimate_not_called_round_off(tmp_path, monkeypatch):
    """A localized level differs from level 0 by its approximation (far above the 1e-10 invariance
    tolerance): the report records the end-force error estimate, which bounds the measured one,
    names the approximation in a note, and warns of nothing. A bound that failed (forced here by a
    method whose bound is 1e-14) is a warning naming the bound, not round-off."""
    from peri_cg.coarsening.localized import Localized

    data = base_scene()
    data["coarsening"].update(method="localized", radius=1)
    report = run_inprocess(data, tmp_path / "honest")
    assert not any("round-off" in w for w in report["warnings"]), report["warnings"]
    for m in (1, 2):
        row = levels(report)[m]
        assert 1e-10 < row["rel_end_force_diff"] <= row["end_force_error_estimate"] < 1.0, row
    assert any("approximation" in note and "not round-off" in note for note in report["notes"]), report["notes"]
    inv = report["invariance"]  # the summary judges each level by what its method promises
    assert inv["passed"] and inv["approximate_levels"] == inv["within_estimate"] == [1, 2], inv
    assert inv["max_rel_end_force_diff"] > inv["tolerance"]
    line = next(x for x in (tmp_path / "honest" / "report.md").read_text().splitlines() if x.startswith("Invariance"))
    assert "(pass: exact levels at tolerance 1e-10, approximate level(s) 1, 2" in line and "not round-off" in line

    monkeypatch.setattr(Localized, "work_error_bound", lambda self, hierarchy, m, u: 1e-14)
    report = run_inprocess(data, tmp_path / "forged")
    failed = [w for w in report["warnings"] if "bound failed" in w]
    assert len(failed) == 2 and not any("round-off" in w for w in report["warnings"]), report["warnings"]
    inv = report["invariance"]
    assert not inv["passed"] and inv["within_estimate"] == [], inv
    line = next(x for x in (tmp_path / "forged" / "report.md").read_text().splitlines() if x.startswith("Invariance"))
    assert line.endswith("; outside it: level(s) 1, 2)"), line


def test_a_level_denser_than_level_0_is_said_not_to_pay(tmp_path):
    """report.json gives each level's nonzeros against level 0's, and a note for each coarse level
    denser than level 0 (the exact method's dense levels) naming its uses; none for the others.
    The plate at 40 x 20 nodes: its dense level 1 has more nonzeros than level 0, level 2 fewer."""
    data = base_scene()
    data["body"]["spacing"] = 0.02
    report = run_inprocess(data, tmp_path)
    rows = levels(report)
    assert rows[0]["nonzeros_vs_level_0"] == 1.0
    denser = {m for m, r in rows.items() if m > 0 and r["nonzeros"] > rows[0]["nonzeros"]}
    noted = {m for m in rows if any(n.startswith(f"level {m}: ") and "denser than level 0" in n
                                    for n in report["notes"])}
    assert noted == denser and 0 < len(denser) < 2, (noted, {m: r["nonzeros"] for m, r in rows.items()})
    for m in denser:
        assert rows[m]["nonzeros_vs_level_0"] == pytest.approx(rows[m]["nonzeros"] / rows[0]["nonzeros"])
        note = next(n for n in report["notes"] if n.startswith(f"level {m}: ") and "denser than level 0" in n)
        assert ("does not pay" in note) == (rows[m].get("break_even_loads") is None), (note, rows[m])
