"""A catalogue of adversarial [dynamics] inputs (issue 21): each bad knob, load or step is refused in
one line naming its field and the fix, by `check` and by `run` alike (exit code 2, no traceback);
each behaviour that is a result (a zero response, an approximate "exact" model, a large implicit
step) runs and is named in report.json with its number, or runs as it should.

The scene is a 1D bar of 26 nodes clamped on the left, a pulse on the right end, 40 steps.
"""
from __future__ import annotations

import copy
import json
import re

import pytest
from conftest import bar_scene
from test_bad_inputs import fresh_logging, run_cli, then, write_scene  # noqa: F401  (fresh_logging: autouse)

pytestmark = pytest.mark.petsc

PULSE = {"region": "right", "direction": [1.0], "function": "pulse", "amplitude": 1.0, "centre": 0.3,
         "width": 0.05}
BASE = bar_scene("bad_dynamics", 0.04, 0.09, 1, {"integrator": "central_difference", "steps": 40,
                                                 "passivity_steps": 40, "load": [PULSE],
                                                 "model": [{"approximation": "exact"}]})


def dyn(**changes):
    """Set keys of [dynamics] (None deletes)."""
    def apply(scene):
        for key, value in changes.items():
            scene["dynamics"].pop(key, None) if value is None else scene["dynamics"].__setitem__(key, value)
        return scene
    return apply


def model(**entry):
    """The scene's one [[dynamics.model]]."""
    return dyn(model=[entry])


def load(**changes):
    """Change the first [[dynamics.load]] (None deletes a key)."""
    def apply(scene):
        entry = scene["dynamics"]["load"][0] = dict(PULSE)
        for key, value in changes.items():
            entry.pop(key, None) if value is None else entry.__setitem__(key, value)
        return scene
    return apply


def tabulated(times, values):
    return load(function="tabulated", times=times, values=values, centre=None, width=None)


def heat(integrator, **dynamics):
    """The bar as nonlocal diffusion, a ramped heat rate on the right end."""
    def apply(scene):
        scene["material"][0] = {"name": "m", "law": "diffusion", "conductivity": 1.0, "density": 1.0}
        scene["boundary"] = [{"region": "left", "temperature": [0.0]}]
        dyn(integrator=integrator, **dynamics)(scene)
        scene["dynamics"]["load"] = [{"region": "right", "direction": [1.0], "function": "ramp", "amplitude": 1.0,
                                      "duration": 0.5}]
        return scene
    return apply


def initial(**entry):
    """The run started from one [[dynamics.initial]] (an initial displacement of the whole bar by
    default; None deletes a key), with no load."""
    def apply(scene):
        fields = {"field": "displacement", "region": "all", "direction": [1.0], **entry}
        scene["dynamics"].pop("load", None)
        scene["dynamics"]["initial"] = [{k: v for k, v in fields.items() if v is not None}]
        return scene
    return apply


def gaussian(**entry):
    return initial(**{"profile": "gaussian", "centre": [0.6], "width": 0.1, **entry})


def parameter(words=()):
    return ["dynamics.model[0].parameter", *words]


# --- refused by check and run alike: (mutation, words the one-line message must hold) ------------

REFUSED = [
    # a bath's or a window's time: positive, and at least a step (dt from dt_fraction: check computes it)
    (model(approximation="damped_bath", parameter=0.0), parameter(["positive"])),
    (model(approximation="damped_bath", parameter=-1.0), parameter(["positive"])),
    (model(approximation="damped_bath", parameter=1e-300), parameter(["shorter than the step", "parameter >="])),
    (then(dyn(dt=0.01, dt_fraction=None), model(approximation="damped_bath", parameter=0.005)),
     parameter(["shorter than the step dt = 0.01"])),
    (model(approximation="window", parameter=0.0), parameter(["positive"])),
    (model(approximation="window", parameter=-2e-5), parameter(["positive"])),
    (model(approximation="window", parameter=1e-300), parameter(["shorter than the step"])),
    (model(approximation="window", parameter=0.0, kind="triangular"), parameter(["positive"])),
    (model(approximation="window", parameter=1e-12, kind="triangular"), parameter(["shorter than the step"])),
    # loads: positive widths and durations, numbers in tables
    (load(width=0.0), ["dynamics.load[0].width", "positive"]),
    (load(width=-0.01), ["dynamics.load[0].width", "positive"]),
    (load(function="ramp", duration=0.0, centre=None, width=None), ["dynamics.load[0].duration", "positive"]),
    (load(function="ramp", duration=-1.0, centre=None, width=None), ["dynamics.load[0].duration", "positive"]),
    (load(function="ramp", centre=None, width=None), ["dynamics.load[0]", "needs ['duration']"]),
    (dyn(load=None, prescribed=[dict(PULSE, width=0.0, amplitude=1e-3)]), ["dynamics.prescribed[0].width", "positive"]),
    (tabulated([0.0, 1.0], ["a", "b"]), ["dynamics.load[0].values[0]", "must be a number"]),
    (tabulated(["0", "1"], [0.0, 1.0]), ["dynamics.load[0].times[0]", "must be a number"]),
    (tabulated([0.0, 1.0], [0.0, {"x": 1.0}]), ["dynamics.load[0].values[1]", "must be a number"]),
    (tabulated([0.0, 1.0], [0.0, [1.0]]), ["dynamics.load[0].values[1]", "must be a number"]),
    (tabulated([0.0, 1.0, 0.5], [0.0, 1.0, 0.0]), ["dynamics.load[0].times", "increasing"]),
    (tabulated([0.0, 1.0], [0.0, 1.0, 2.0]), ["dynamics.load[0].times", "as many as values"]),
    (tabulated([], []), ["dynamics.load[0].times", "increasing"]),
    # counts: integers >= 1, no larger than the floating block (or a quarter of the steps for poles)
    (model(approximation="craig_bampton", parameter=-3), parameter(["integer >= 1", "got -3"])),
    (model(approximation="craig_bampton", parameter=0), parameter(["integer >= 1"])),
    (model(approximation="craig_bampton", parameter=2.7), parameter(["integer >= 1", "got 2.7"])),
    (model(approximation="craig_bampton", parameter=4.0), parameter(["integer >= 1", "got 4.0"])),
    (model(approximation="craig_bampton", parameter=True), parameter(["must be"])),
    (model(approximation="craig_bampton", parameter=1000), parameter(["floating DOFs of level 1"])),
    (model(approximation="craig_bampton", parameter=1000, by="participation"), parameter(["floating DOFs"])),
    (model(approximation="craig_bampton"), parameter(["needs its knob"])),
    (model(approximation="block_krylov", parameter=100_000), parameter(["100000 Ritz vectors", "floating DOFs"])),
    (model(approximation="block_krylov", parameter=100_000, start="load"), parameter(["floating DOFs"])),
    (model(approximation="block_krylov", parameter=0), parameter(["integer >= 1"])),
    (model(approximation="block_krylov", parameter=2.7), parameter(["integer >= 1"])),
    (model(approximation="exponential_sum", parameter=0), parameter(["integer >= 1", "poles"])),
    (model(approximation="exponential_sum", parameter=-2), parameter(["integer >= 1"])),
    (model(approximation="exponential_sum", parameter=2.5), parameter(["integer >= 1"])),
    (then(dyn(steps=4000), model(approximation="exponential_sum", parameter=500)), parameter(["floating DOFs"])),
    (model(approximation="exponential_sum", parameter=11), parameter(["quarter", "parameter <= 10"])),
    (then(dyn(steps=None, end_time=0.2), model(approximation="exponential_sum", parameter=9)),
     parameter(["quarter"])),
    # the sharp cut's knob is a number of lags, no more than the run's steps
    (model(approximation="sharp_cut", parameter=1.7e7), parameter(["integer >= 1", "lags"])),
    (model(approximation="sharp_cut", parameter=17_000_000), parameter(["lags is more than the run's 40 steps"])),
    (model(approximation="sharp_cut", parameter=0), parameter(["integer >= 1"])),
    (model(approximation="sharp_cut", parameter=41), parameter(["parameter <= 40"])),
    (then(dyn(steps=None, end_time=0.2), model(approximation="sharp_cut", parameter=50)),
     parameter(["lags is more than the run's"])),
    # knobs of models without one, options of another model
    (model(approximation="guyan", parameter=3), parameter(["no knob"])),
    (model(approximation="exact", parameter=1.0), parameter(["no knob"])),
    (model(approximation="craig_bampton", parameter=3, kind="gaussian"), ["dynamics.model[0].kind", "'window' only"]),
    (dyn(passivity_steps=-1), ["dynamics.passivity_steps", ">= 0"]),
    # the step: the rule of the integrator that runs
    (dyn(integrator="newmark", dt=1e300, dt_fraction=None), ["dynamics.dt", "stable at any step", "1e+06"]),
    (dyn(integrator="newmark", dt_fraction=1e7), ["dynamics.dt_fraction", "1e+06"]),
    (dyn(dt_fraction=1.5), ["dynamics.dt_fraction", "stability limit"]),
    (dyn(dt=10.0, dt_fraction=None), ["dynamics.dt", "exceeds the stability limit", "central differences"]),
    (heat("forward_euler", dt_fraction=1.0), ["dynamics.dt_fraction", "forward_euler"]),
    (heat("backward_euler", dt_fraction=1e7), ["dynamics.dt_fraction", "1e+06"]),
    (heat("crank_nicolson", dt=1e9, dt_fraction=None), ["dynamics.dt", "stable at any step"]),
    # memory kernels are central differences'; the theta schemes have no bath
    (then(dyn(integrator="newmark"), model(approximation="window", parameter=0.5)),
     ["dynamics.model[0].approximation", "central differences", "integrator = 'central_difference'"]),
    (then(dyn(integrator="newmark"), model(approximation="exponential_sum", parameter=2)),
     ["dynamics.model[0].approximation", "central differences"]),
    (then(dyn(integrator="newmark"), model(approximation="sharp_cut", parameter=3)),
     ["dynamics.model[0].approximation", "'newmark'"]),
    (then(heat("crank_nicolson"), model(approximation="damped_bath", parameter=1.0)),
     ["dynamics.model[0].approximation", "first-order"]),
    (then(heat("backward_euler"), model(approximation="window", parameter=1.0)),
     ["dynamics.model[0].approximation", "'backward_euler'"]),
    # initial fields ([[dynamics.initial]]): the physics' word, the profile's keys, the region's free DOFs
    (initial(field="pressure"), ["dynamics.initial[0].field", "'pressure' is not one of"]),
    (initial(field=None), ["dynamics.initial[0].field", "missing"]),
    (then(heat("crank_nicolson"), initial(field="velocity")),
     ["dynamics.initial[0].field", "no velocity", "field = 'temperature'"]),
    (then(heat("backward_euler"), initial(field="displacement")),
     ["dynamics.initial[0].field", "solid's word", "field = 'temperature'"]),
    (initial(field="temperature"), ["dynamics.initial[0].field", "'displacement' or 'velocity'"]),
    (gaussian(width=None), ["dynamics.initial[0].width", "needs its width"]),
    (gaussian(width=0.0), ["dynamics.initial[0].width", "positive", "got 0.0"]),
    (gaussian(width=-0.1), ["dynamics.initial[0].width", "positive"]),
    (gaussian(centre=None), ["dynamics.initial[0].centre", "needs its centre, 1 coordinate,"]),
    (gaussian(centre=[0.5, 0.5]), ["dynamics.initial[0].centre", "1 coordinate", "got [0.5, 0.5]"]),
    (initial(centre=[0.5]), ["dynamics.initial[0].centre", "profile = 'gaussian' only"]),
    (initial(width=0.1), ["dynamics.initial[0].width", "profile = 'gaussian' only"]),
    (initial(direction=[1.0, 0.0]), ["dynamics.initial[0].direction", "needs 1 numbers"]),
    (initial(amplitude=float("nan")), ["dynamics.initial[0].amplitude", "finite"]),
    (initial(amplitude=float("inf"), field="velocity"), ["dynamics.initial[0].amplitude", "finite"]),
    (initial(region="left"), ["dynamics.initial[0].region", "every DOF of its", "initial displacement"]),
    (initial(region="middle"), ["dynamics.initial[0].region", "no region named 'middle'"]),
    (initial(region={"interval": [[5.0], [6.0]]}), ["dynamics.initial[0].region", "selects no node"]),
    (then(initial(field="velocity"), model(approximation="block_krylov", parameter=2, start="load")),
     ["dynamics.model[0].start", "start = 'coarse'"]),
    (dyn(load=None), ["dynamics.load", "nothing drives the run", "[[dynamics.initial]]"]),
]


def outcome(tmp_path, capsys, change, command):
    tmp_path.mkdir(parents=True, exist_ok=True)
    scene = write_scene(tmp_path, change(copy.deepcopy(BASE)))
    out = tmp_path / "out"
    code, err = run_cli([command, scene, "--out", str(out), "--quiet"], capsys)
    return code, err, out


@pytest.mark.parametrize("change, words", REFUSED, ids=[f"refused{i}" for i in range(len(REFUSED))])
@pytest.mark.parametrize("command", ["check", "run"])
def test_refused(tmp_path, capsys, change, words, command):
    code, err, out = outcome(tmp_path, capsys, change, command)
    assert code == 2, err
    assert err.startswith("peri-cg: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for word in words:
        assert word in err, (word, err)
    assert not out.exists()


# --- refused by the run only: what a model does (its energy grows), with its number ---------------

RUN_REFUSED = [
    (model(approximation="sharp_cut", parameter=6), ["dynamics.model[0]", "parameter 6", "not passive"]),
    (then(dyn(passivity_steps=0, steps=200), model(approximation="sharp_cut", parameter=6)),
     ["dynamics.model[0]", "stored energy peaked at", "x level 0's"]),
]


@pytest.mark.parametrize("change, words", RUN_REFUSED, ids=[f"run_refused{i}" for i in range(len(RUN_REFUSED))])
def test_refused_by_the_run(tmp_path, capsys, change, words):
    assert outcome(tmp_path, capsys, change, "check")[0] == 0
    code, err, _ = outcome(tmp_path, capsys, change, "run")
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert all(word in err for word in words), err


# --- results: the run succeeds, and report.json says what it is ----------------------------------

def rows(report):
    return {row["method"]: row for row in report["dynamics"]["rows"]}


def zero(cause):
    def expect(report):
        warned = [w for w in report["warnings"] if "response is zero" in w]
        assert len(warned) == 1 and cause in warned[0], report["warnings"]
        assert all(row["error_long"] is None for row in report["dynamics"]["rows"])  # 0/0: null, and said why
    return expect


def exact_to_round_off(report):
    assert rows(report)["exact markovian"]["error_long"] < 1e-10
    assert not report["warnings"], report["warnings"]


def exact_model(method, tolerance=1e-10):
    def expect(report):
        assert rows(report)[method]["error_long"] < tolerance, rows(report)
    return expect


def stable_at_any_step(report):
    d = report["dynamics"]
    assert d["stable_at_any_step"] and d["dt"] > 4.9 * d["limit"]
    assert rows(report)["exact markovian"]["error_long"] < 1e-9
    assert all(row["energy_drift"] < 1e-8 for row in d["rows"])


def approximate_exact(report):
    row = rows(report)["markovian on a localized level"]
    warned = [w for w in report["warnings"] if "approximation 'exact' on level 1" in w]
    assert len(warned) == 1 and "'localized'" in warned[0], report["warnings"]
    bound = float(re.search(r"error bound \(error_bound\) of ([0-9.e+-]+)", warned[0]).group(1))
    assert bound > 0 and f"{row['error_long']:.2e}" in warned[0]
    assert row["error_long"] > 1e-12  # not exact, as the warning says


def named(method, parameter):
    def expect(report):
        assert method in rows(report) and rows(report)[method]["parameter"] == parameter, rows(report)
        assert not any("exponential window" in name for name in rows(report))
    return expect


def heat_runs(report):
    d = report["dynamics"]
    assert d["stable_at_any_step"] and d["dt"] > 4.9 * d["limit"]
    assert rows(report)["exact markovian"]["error_long"] < 1e-10


RESULTS = [
    (load(amplitude=0.0), zero("dynamics.load[0].amplitude is 0")),
    (load(region="left"), zero("held by a [[boundary]] displacement")),
    (load(direction=[0.0]), zero("dynamics.load[0].direction is zero")),
    (load(function="harmonic", frequency=0.0, centre=None, width=None), zero("harmonic is zero at every step")),
    (tabulated([0.0, 1.0], [0.0, 0.0]), zero("tabulated is zero at every step")),
    (dyn(load=None, prescribed=[dict(PULSE, amplitude=0.0)]), zero("dynamics.prescribed[0].amplitude is 0")),
    (initial(amplitude=0.0), zero("dynamics.initial[0].amplitude is 0")),
    (gaussian(field="velocity"), exact_to_round_off),
    (lambda s: s, exact_to_round_off),
    (dyn(integrator="newmark", dt_fraction=5.0), stable_at_any_step),
    (then(dyn(integrator="newmark", dt_fraction=5.0),
          dyn(model=[{"approximation": "exact"}, {"approximation": "craig_bampton", "parameter": 3},
                     {"approximation": "damped_bath", "parameter": 2.0}])), stable_at_any_step),
    (heat("backward_euler", dt_fraction=5.0), heat_runs),
    (heat("crank_nicolson", dt_fraction=50.0), heat_runs),
    (lambda s: s["coarsening"].update(method="localized") or s, approximate_exact),
    (model(approximation="damped_bath", parameter=1.0), named("damped bath", 1.0)),
    (model(approximation="window", parameter=1e6), exact_model("gaussian window", 1e-9)),  # lags: the run's
    (model(approximation="block_krylov", parameter=1), named("block krylov coarse", 1)),
]


@pytest.mark.parametrize("change, expect", RESULTS, ids=[f"result{i}" for i in range(len(RESULTS))])
def test_result(tmp_path, capsys, change, expect):
    code, err, out = outcome(tmp_path, capsys, change, "run")
    assert code == 0, err
    expect(json.loads((out / "report.json").read_text()))


@pytest.mark.parametrize("approximation, options, method", [
    ("block_krylov", {}, "block krylov coarse"),
    ("block_krylov", {"start": "load"}, "block krylov load"),
    ("craig_bampton", {}, "craig-bampton lowest"),
])
def test_a_count_of_the_whole_floating_block_is_exact_and_one_more_is_refused(tmp_path, capsys, approximation,
                                                                               options, method):
    """The bound `check` states is the run's floating block: a count equal to it spans the whole block
    (the model is exact), one more is refused by both."""
    code, err, _ = outcome(tmp_path, capsys, model(approximation=approximation, parameter=10_000, **options), "check")
    n = int(re.search(r"use parameter <= (\d+)", err).group(1))
    assert code == 2 and 5 < n < 26, err
    code, err, out = outcome(tmp_path / "n", capsys, model(approximation=approximation, parameter=n, **options), "run")
    assert code == 0, err
    assert rows(json.loads((out / "report.json").read_text()))[method]["error_long"] < 1e-10
    for command in ("check", "run"):
        code, err, _ = outcome(tmp_path / command, capsys,
                               model(approximation=approximation, parameter=n + 1, **options), command)
        assert code == 2 and f"use parameter <= {n}" in err, err


def test_a_krylov_space_larger_than_the_floating_block_stops_at_its_dimension(PETSc):
    """The library itself (no scene check in front): 100,000 vectors asked of a small floating block
    give the whole block at once, exact, instead of growing a basis of round-off forever."""
    import time

    import numpy as np

    from peri_cg.dynamics import approximations as ap
    from peri_cg.examples import scalar_lattice

    s = scalar_lattice(n=4).split
    n_f = len(s.floating)
    t0 = time.perf_counter()
    for start, options in (("coarse", {}), ("load", {"load": np.ones(s.system.n)})):
        coarse = ap.block_krylov(s, 100_000, start=start, **options)
        assert coarse.n_aux <= n_f, (start, coarse.n_aux, n_f)
        assert np.all(np.isfinite(coarse.system.K))
    assert time.perf_counter() - t0 < 10
    assert ap.block_krylov(s, 100_000).n_aux == n_f  # from T the whole block is reached
