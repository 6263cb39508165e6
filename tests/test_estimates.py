"""Estimates for every stage (issue 21 section 5): against measurements, capped by the body, and the
runs the guard refuses before any work (a catalogue: scene mutation, exit code 2, the words).

The measured cases run `peri-cg run` in a child (its peak resident memory from os.wait4, its stage
seconds from report.json) and compare them with the estimates `check` prints (app/resources.py):
memory within 2x; time within TIME_MARGIN (2.5x, 4x while the machine's load exceeds its cores:
2 cores shared by several sessions move a stage's seconds by 2-5x) where a stage takes long enough
to be measured (FLOOR), and for the whole run; the numbers are printed (pytest -s).
benchmarks/bench_estimates.py does the same on the shipped scenes (docs/performance.md).
"""
from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from test_bad_inputs import BASE, mutate, run_cli, then, write_scene

from peri_cg.app import pipeline, resources
from peri_cg.app import scene as scenes

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.petsc
FLOOR = 1.0          # seconds: a stage's time below this is fixed costs and the machine's noise
TIME_MARGIN = 2.5    # times on 2 cores shared with other work (4 when the load exceeds the cores)
GB = 2**30


def estimated(path: str) -> list[dict]:
    loaded = scenes.load(path)
    runner = pipeline.Runner(loaded, tempfile.mkdtemp())
    model = scenes.build(loaded)
    return resources.estimates(runner.plan, model, runner.level_sizes(model), runner.plan.coarsening.method)


# The run is started by a small launcher process that forks it and reports its rusage: Linux keeps
# ru_maxrss across execve, so a child forked straight from this (large) test process would report
# at least this process's own peak.
LAUNCHER = ("import os, sys\npid = os.fork()\nif pid == 0:\n    os.execv(sys.argv[1], sys.argv[1:])\n"
            "_, status, usage = os.wait4(pid, 0)\nprint(usage.ru_maxrss)\nsys.exit(os.waitstatus_to_exitcode(status))")


def measured(path: str, out: Path) -> dict:
    done = subprocess.run([sys.executable, "-c", LAUNCHER, str(REPO / ".venv" / "bin" / "peri-cg"), "run", path,
                           "--out", str(out), "--quiet"], capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    return {"peak": int(done.stdout.strip().splitlines()[-1]) * 1024.0,
            "stages": {s["name"]: s["seconds"] for s in report["stages"] if s["ran"]}, "report": report}


def dynamics_scene(**change) -> dict:
    """BASE with a [dynamics] section: a pulse on the right end, level 0 and two coarse models."""
    scene = copy.deepcopy(BASE)
    scene["boundary"] = [{"region": "left", "displacement": [0.0, 0.0]}]
    scene["outputs"] = {}
    scene["dynamics"] = {"integrator": "central_difference", "end_time": 2.0e-3, "dt_fraction": 0.5,
                         "load": [{"region": "right", "direction": [1.0, 0.0], "function": "pulse",
                                   "amplitude": 1.0e3, "centre": 2.0e-4, "width": 5.0e-5}],
                         "model": [{"approximation": "guyan", "levels": [1]},
                                   {"approximation": "craig_bampton", "parameter": 8, "levels": [1, 2]}]}
    scene["dynamics"].update(change)
    return scene


# --- estimates against measurements ----------------------------------------------------------------

MEASURED = {
    "exact, spectra and figures": lambda: dict(copy.deepcopy(BASE), body=dict(BASE["body"], spacing=0.025),
                                               outputs=dict(BASE["outputs"], stability=True,
                                                            displacement_figure={"component": 0})),
    "localized radius 3": lambda: dict(copy.deepcopy(BASE), body=dict(BASE["body"], spacing=0.025),
                                       coarsening={"levels": 2, "method": "localized", "radius": 3}),
    "probing at a tolerance": lambda: dict(copy.deepcopy(BASE), body=dict(BASE["body"], spacing=0.025),
                                           coarsening={"levels": 2, "method": "probing", "tolerance": 1e-6,
                                                       "exact_when_dense": False}),
    "implicit": lambda: dict(copy.deepcopy(BASE), body=dict(BASE["body"], spacing=0.025),
                             coarsening={"levels": 2, "method": "implicit"}),
    "dynamics": lambda: dynamics_scene(),
    "error_vs_runtime": lambda: dict(copy.deepcopy(BASE), outputs=dict(BASE["outputs"], error_vs_runtime=True)),
}


@pytest.mark.parametrize("name", list(MEASURED))
def test_the_estimates_are_within_2x_of_the_measured_time_and_memory(tmp_path, name):
    path = write_scene(tmp_path, MEASURED[name]())
    rows = estimated(path)
    run = measured(path, tmp_path / "out")
    by_stage: dict[str, float] = {}
    for r in rows:
        key = "coarsen" if r["stage"].startswith("coarsen") else r["stage"]
        by_stage[key] = by_stage.get(key, 0.0) + r["seconds"]
    assert set(by_stage) <= set(run["stages"]), (by_stage, run["stages"])
    peak = resources.peak_bytes(rows)
    lines = [f"{name}: peak {peak / 2**20:.0f} MB estimated, {run['peak'] / 2**20:.0f} MB measured"]
    for stage, seconds in run["stages"].items():
        if stage in by_stage:
            lines.append(f"  {stage}: {by_stage[stage]:.3g} s estimated, {seconds:.3g} s measured")
    print("\n".join(lines))
    assert 0.5 <= peak / run["peak"] <= 2.0, lines
    margin = TIME_MARGIN if os.getloadavg()[0] <= (os.cpu_count() or 1) else 4.0
    for stage, seconds in run["stages"].items():
        if stage in by_stage and seconds >= FLOOR:
            assert 1 / margin <= by_stage[stage] / seconds <= margin, lines
    wall = sum(run["stages"].values()) + resources.START_SECONDS
    assert 1 / margin <= resources.total_seconds(rows) / wall <= margin, lines
    assert run["report"]["estimates"] and {r["stage"] for r in run["report"]["estimates"]} >= set(
        r["stage"] for r in rows if r["stage"] in ("dynamics", "stability"))


def test_the_dynamics_estimate_counts_the_steps_of_the_run(tmp_path):
    """The steps the estimate assumes (end_time / dt, dt from a power iteration's lambda_max) are the
    run's within 10%: the time and the histories scale with them."""
    path = write_scene(tmp_path, dynamics_scene(model=[]))
    loaded = scenes.load(path)
    plan = pipeline.Runner(loaded, str(tmp_path / "o")).plan
    steps, field = resources.dynamics_steps(plan, scenes.build(loaded))
    run = measured(path, tmp_path / "out")
    assert field == "dynamics.dt_fraction"
    assert 1.0 <= steps / run["report"]["dynamics"]["steps"] <= 1.1


# --- capped by the body ----------------------------------------------------------------------------

@pytest.mark.parametrize("change, most", [
    (mutate("horizon.factor", 1000.0), 50 * 2**20),     # every node bonded to every other: 100 nodes
    (lambda s: dict(s, coarsening={"levels": 2, "method": "localized", "radius": 1000}), 50 * 2**20),
    (lambda s: dict(s, coarsening={"levels": 2, "method": "probing", "radius": 1000}), 50 * 2**20),
    (lambda s: dict(s, coarsening={"levels": 2, "method": "localized", "tolerance": 1e-12}), 50 * 2**20),
])
def test_estimates_are_capped_by_the_body(tmp_path, change, most):
    """A horizon factor of 1000 on 100 nodes (was "37.5 GB"), a localized radius of 1000 (was "26.9
    GB"): families and patches cannot exceed the body, nor a level its dense size."""
    path = write_scene(tmp_path, change(copy.deepcopy(BASE)))
    rows = estimated(path)
    assert resources.peak_bytes(rows) - resources.BASELINE_BYTES < most, rows
    n = 21 * 6
    assert resources.body_bytes(n, 2, 1000.0) <= n * (resources.NODE_BYTES + resources.BOND_BYTES * (n - 1))


def test_the_cache_file_estimate_counts_only_the_levels_the_run_builds(tmp_path):
    """plate_localized_2d as shipped builds level 3 only: its hierarchy.npz holds K^0 and one dense
    level (measured 1.9 s to write), not the dense levels 1 and 2 it never builds (was 77 s)."""
    def cache_seconds(solve_levels):
        scene = copy.deepcopy(BASE)
        scene["outputs"]["solve_levels"] = solve_levels
        (tmp_path / str(len(solve_levels))).mkdir()
        rows = estimated(write_scene(tmp_path / str(len(solve_levels)), scene))
        return next(r["seconds"] for r in rows if r["stage"] == "hierarchy_file")

    assert cache_seconds([0]) < cache_seconds([0, 2]) < cache_seconds([0, 1, 2])


def test_the_damage_stage_is_estimated_from_its_increments():
    """[damage]: one reassembly and level-0 factorization per expected solve (4 per increment with
    rule 'all', 12 with 'largest'); measured on the shipped scenes: notched_plate_crack 10 s
    estimated against 10.2 s, composite_bar_crack_growth 34 s against 21-51 s (by load)."""
    rows = {r["stage"]: r for r in estimated(str(REPO / "data" / "scenes" / "notched_plate_crack.toml"))}
    damage, assemble = rows["damage"], rows["assemble"]
    assert damage["field"] == "damage.increments" and damage["bytes"] > assemble["bytes"]
    loaded = scenes.load(str(REPO / "data" / "scenes" / "notched_plate_crack.toml"))
    settings = pipeline.Runner(loaded, tempfile.mkdtemp()).plan.damage
    level0 = {"flops": 1e11, "bytes": 1e6}  # 10 s a solve: the fixed costs (figures) negligible
    one = resources.damage_estimate(dict(settings, increments=10), assemble, level0, 1800)
    two = resources.damage_estimate(dict(settings, increments=20), assemble, level0, 1800)
    largest = resources.damage_estimate(dict(settings, increments=10, rule="largest"), assemble, level0, 1800)
    assert 1.9 < two["seconds"] / one["seconds"] <= 2.0 < largest["seconds"] / one["seconds"]


def test_check_prints_a_row_for_every_stage_it_runs(tmp_path, capsys):
    from peri_cg.app import cli

    scene = dynamics_scene()
    scene["outputs"] = {"stability": True}
    code = cli.main(["check", write_scene(tmp_path, scene), "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 0 and "  dynamics " in out and "  stability " in out and "peak about" in out, out


# --- refused before any work: the catalogue ---------------------------------------------------------

def big_body(spacing: float):
    return lambda s: dict(s, body=dict(s["body"], spacing=spacing), crack=[])


def outputs(**values):
    return lambda s: dict(s, outputs=dict(s["outputs"], **values))


def coarsening(**values):
    return lambda s: dict(s, coarsening=dict(values), outputs=dict(s["outputs"],
                                                                   solve_levels=list(range(values["levels"] + 1))))


def dynamics(**values):
    """BASE's [dynamics] scene with these settings (None removes a key); it replaces the scene it is given."""
    return lambda s: dynamics_scene(**values)


def case(label: str, change, words: list[str], free: float | None = None):
    """One refused case: the scene mutation of BASE, the words its one-line message must hold, the free
    memory the machine is taken to have (FREE unless given)."""
    return pytest.param(change, words, free, id=label)


REFUSED = [
    # [dynamics]: every step's displacements are kept (the histories): the steps' memory
    case("steps 1e9", dynamics(steps=1_000_000_000, end_time=None, dt_fraction=None),
         ["dynamics.steps", "free memory", "1e+09 time steps"]),
    case("steps 3e8", dynamics(steps=300_000_000, end_time=None, dt_fraction=None),
         ["dynamics.steps", "free memory", "fewer"]),
    case("steps 1e12", dynamics(steps=10**12, end_time=None, dt_fraction=None), ["dynamics.steps", "stage 'dynamics'"]),
    case("steps 1e5 on 20,000 DOFs", then(dynamics(steps=100_000, end_time=None, dt_fraction=None),
                                           big_body(0.005)), ["dynamics.steps", "free memory"]),
    case("dt_fraction 1e-7", dynamics(dt_fraction=1e-7), ["dynamics.dt_fraction", "free memory",
                                                          "larger dynamics.dt_fraction"]),
    case("dt_fraction 1e-9", dynamics(dt_fraction=1e-9), ["dynamics.dt_fraction", "stage 'dynamics'"]),
    case("dt_fraction 1e-6, level 0 alone", dynamics(dt_fraction=1e-6, model=[]), ["dynamics.dt_fraction",
                                                                                   "free memory"]),
    case("end_time 1e3", dynamics(end_time=1.0e3), ["dynamics.dt_fraction", "shorter dynamics.end_time"]),
    case("end_time 50, level 0 alone", dynamics(end_time=50.0, model=[]), ["dynamics.dt_fraction", "free memory"]),
    case("exact dynamic model on 20,000 DOFs", then(dynamics(steps=100, end_time=None, dt_fraction=None,
                                                             model=[{"approximation": "exact", "levels": [1]}]),
                                                    big_body(0.005)),
         ["dynamics.model[0]", "free memory", "'exact' on level 1", "guyan"]),
    case("dt 1e-13", dynamics(dt=1e-13, dt_fraction=None), ["dynamics.dt", "free memory"]),
    case("dt 1e-15 newmark", dynamics(dt=1e-15, dt_fraction=None, integrator="newmark"),
         ["dynamics.dt", "stage 'dynamics'"]),
    # a body whose nodes and bonds alone do not fit (a huge horizon factor, a tiny spacing)
    case("horizon factor 100 on 250,000 nodes", then(big_body(0.001), mutate("horizon.factor", 100.0)),
         ["body", "bonds need about", "body.spacing"]),
    case("horizon factor 30 on 10^6 nodes", then(big_body(0.0005), mutate("horizon.factor", 30.0)),
         ["body", "free memory", "body.spacing"]),
    case("6.3 million nodes", then(big_body(0.0002)), ["body", "free memory"]),
    # levels that do not fit: dense exact levels on a big body, a huge patch radius on a big body
    case("exact levels of 40,000 nodes", big_body(0.0025), ["coarsening", "stage 'coarsen level 1'",
                                                            "method = 'localized'"]),
    case("an exact level of 63,000 nodes", then(big_body(0.002), coarsening(levels=1)),
         ["coarsening", "coarsen level 1", "free memory"]),
    case("localized radius 1000 on 40,000 nodes", then(big_body(0.0025), coarsening(levels=2, method="localized",
                                                                                     radius=1000)),
         ["coarsening", "stage 'coarsen level 1'", "smaller coarsening.radius"]),
    case("probing radius 1000 on 40,000 nodes", then(big_body(0.0025), coarsening(levels=2, method="probing",
                                                                                   radius=1000)),
         ["coarsening", "coarsen level 1", "probing method"]),
    case("localized 1e-12 on 40,000 nodes", then(big_body(0.0025), coarsening(
        levels=1, method="localized", tolerance=1e-12, exact_when_dense=False)),
         ["coarsening", "coarsen level 1", "coarser coarsening.tolerance"]),
    # error against run time: every method's levels on a body whose own run fits
    case("error_vs_runtime on 10,000 nodes", then(big_body(0.005), outputs(error_vs_runtime=True)),
         ["outputs.error_vs_runtime", "stage 'error_vs_runtime'", "drop outputs.error_vs_runtime"]),
    case("error_vs_runtime on 2,500 nodes, 2 GB", then(big_body(0.01), outputs(error_vs_runtime=True)),
         ["outputs.error_vs_runtime", "free memory"], 2 * GB),
    case("error_vs_runtime, 3 localized levels, 3 GB", then(big_body(0.01), coarsening(levels=3, method="localized",
                                                                                        radius=4),
                                                             outputs(error_vs_runtime=True)),
         ["outputs.error_vs_runtime", "fewer coarsening levels"], 3 * GB),
    # the spectra: three factorizations of every level
    case("spectra of exact levels of 10,000 nodes", then(big_body(0.005), outputs(stability=True)),
         ["outputs.stability", "stage 'stability'", "drop outputs.stability"]),
    case("spectra of one exact level, 3 GB", then(big_body(0.005), coarsening(levels=1), outputs(stability=True)),
         ["outputs.stability", "free memory"], 3 * GB),
]
FREE = 4 * GB   # the machine the catalogue assumes (resources.available_bytes monkeypatched), unless a case says


@pytest.mark.parametrize("command", ["check", "run"])
@pytest.mark.parametrize("change, words, free", REFUSED)
def test_a_run_that_does_not_fit_is_refused_before_any_work(tmp_path, capsys, monkeypatch, change, words, free,
                                                            command):
    monkeypatch.setattr(resources, "available_bytes", lambda: int(free or FREE))
    scene = change(copy.deepcopy(BASE))
    if "dynamics" in scene:
        scene["dynamics"] = {k: v for k, v in scene["dynamics"].items() if v is not None}
    path = write_scene(tmp_path, scene)
    out = tmp_path / "out"
    code, err = run_cli([command, path, "--out", str(out), "--quiet"], capsys)
    assert code == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for word in words:
        assert word in err, (word, err)
    assert not (out / "report.json").exists()


def test_the_catalogue_holds_at_least_20_refusals():
    assert len(REFUSED) >= 20


@pytest.mark.parametrize("change", [
    mutate("horizon.factor", 1000.0),
    coarsening(levels=2, method="localized", radius=1000),
    dynamics(steps=20_000, end_time=None, dt_fraction=None),
    then(big_body(0.01), coarsening(levels=2, method="localized", radius=2), outputs(error_vs_runtime=True)),
], ids=["horizon 1000 on 126 nodes", "radius 1000", "20,000 steps", "error_vs_runtime on 2500 nodes"])
def test_what_fits_is_not_refused(tmp_path, capsys, monkeypatch, change):
    """No false refusal: a huge horizon or radius on a small body, a long but affordable dynamics run."""
    monkeypatch.setattr(resources, "available_bytes", lambda: FREE)
    scene = change(copy.deepcopy(BASE))
    if "dynamics" in scene:
        scene["dynamics"] = {k: v for k, v in scene["dynamics"].items() if v is not None}
    code, err = run_cli(["check", write_scene(tmp_path, scene), "--out", str(tmp_path / "out"), "--quiet"], capsys)
    assert code == 0, err
