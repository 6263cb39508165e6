"""Serial = parallel on shipped scenes (issue 12, item 3): the CLI run serially and under mpiexec
gives report.json files that agree to 1e-12 (`peri_cg.studies.agreement.compare`, the comparison of
benchmarks/serial_parallel.py).

Each run is a fresh process (``python -m peri_cg run``), so this test is not marked ``mpi``: it runs
in the serial suite and launches mpiexec itself (under ``mpiexec -n 2 pytest -m mpi`` it is
deselected). The scenes are the cheapest: bar_1d, plate_hole_2d and heat_crack_2d on 2 ranks, and
heat_crack_2d also on 3 (oversubscribed), and a coarser plate_distributed_2d on 2 and 3 (the
distributed route against the serial replicated one); benchmarks/serial_parallel.py runs every shipped scene. bar_1d's
level-0 reaction agreed only to 1.2e-12 before the reactions and refinement residuals were formed in
extended precision (solvers/problem.py), 8e-16 since. About 50 s on 2 cores.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from peri_cg.studies import agreement

pytestmark = [pytest.mark.petsc, pytest.mark.slow,
              pytest.mark.skipif(shutil.which("mpiexec") is None, reason="needs mpiexec (openmpi-bin)")]

SCENES = Path(__file__).resolve().parents[1] / "data" / "scenes"


@pytest.fixture(scope="module")
def serial_reports(tmp_path_factory):
    """The serial report of each scene, run once for all rank counts."""
    pytest.importorskip("petsc4py")
    cache = {}

    def get(name):
        if name not in cache:
            out = tmp_path_factory.mktemp(f"{name}_serial")
            cache[name] = agreement.run_scene(SCENES / f"{name}.toml", out, 1, timeout=300)[0]
        return cache[name]
    return get


@pytest.mark.parametrize("name, ranks", [("bar_1d", 2), ("heat_crack_2d", 2), ("heat_crack_2d", 3), ("plate_hole_2d", 2)],
                         ids=["bar_1d-n2", "heat_crack_2d-n2", "heat_crack_2d-n3", "plate_hole_2d-n2"])
def test_serial_equals_parallel(serial_reports, tmp_path, name, ranks):
    serial = serial_reports(name)
    parallel = agreement.run_scene(SCENES / f"{name}.toml", tmp_path / f"ranks{ranks}", ranks, timeout=300)[0]
    assert parallel["ranks"] == ranks and serial["ranks"] == 1
    result = agreement.compare(serial, parallel, 1e-12)
    assert result.compared > 40  # levels, end forces, displacements, invariance numbers
    assert result.passed, result.summary()


def test_the_distributed_route_equals_the_replicated_one(tmp_path):
    """plate_distributed_2d (a coarser copy: 1,250 nodes, radius 2): serially it takes the
    replicated route, on 2 and 3 ranks the distributed one, which holds only each rank's rows of
    K^0 (report "parallel"); the reports agree to 1e-12, error bounds, spectra and the refinement at
    the crack tip included. The
    explicit route = "distributed" on one rank gives the same report too."""
    import tomllib

    from peri_cg.files import scene_toml

    data = tomllib.loads((SCENES / "plate_distributed_2d.toml").read_text())
    data["body"]["spacing"] = 0.04
    data["coarsening"]["radius"] = 2
    del data["outputs"]["displacement_figure"]
    data["outputs"]["stability"] = True  # SLEPc spectra of the distributed levels
    data["outputs"]["refine"] = {"region": {"disc": {"center": [0.7, 0.45], "radius": 0.15}}, "level": 2}  # the crack tip
    data["outputs"]["micromodulus_figure"] = {"node": [1.0, 0.5]}
    scene = tmp_path / "plate_distributed_2d.toml"
    scene.write_text(scene_toml.dumps(data))
    forced = tmp_path / "forced.toml"
    forced.write_text(scene_toml.dumps({**data, "parallel": {"route": "distributed"}}))
    serial = agreement.run_scene(scene, tmp_path / "serial", 1, timeout=300)[0]
    assert serial["parallel"] == {"route": "replicated", "rows_per_rank": None}
    runs = [(ranks, agreement.run_scene(scene, tmp_path / f"ranks{ranks}", ranks, timeout=300)[0]) for ranks in (2, 3)]
    forced_report = agreement.run_scene(forced, tmp_path / "forced", 1, timeout=300)[0]
    runs.append((1, dict(forced_report, scene_sha256=serial["scene_sha256"])))  # its file has one more table
    for ranks, report in runs:
        rows = report["parallel"]["rows_per_rank"]
        assert report["parallel"]["route"] == "distributed" and len(rows) == ranks
        assert sum(rows) == 2 * report["model"]["nodes"] and (ranks == 1 or max(rows) < sum(rows))
        assert report["levels"][1]["error_bound"] > 0 and report["levels"][2]["stability"]["nullspace_is_rigid"]
        assert report["refine"]["nodes"] > 30 and report["refine"]["max_rel_displacement_diff"] > 0
        assert "micromodulus.png" in report["files"]
        result = agreement.compare(serial, report, 1e-12)
        assert result.compared > 40
        assert result.passed, (ranks, result.summary())


def test_the_distributed_matrix_free_exact_levels_equal_the_serial_ones(tmp_path):
    """The same plate with method "implicit" (the exact Schur complement, matrix-free): on 2 ranks
    its inner solves on K_ff run across the ranks (distributed route); the report agrees with the
    serial one to 1e-12 (measured 7.6e-14)."""
    import tomllib

    from peri_cg.files import scene_toml

    data = tomllib.loads((SCENES / "plate_distributed_2d.toml").read_text())
    data["body"]["spacing"] = 0.04
    data["coarsening"] = {"levels": 2, "method": "implicit", "tolerance": 1e-11, "radius": 1}
    del data["outputs"]["displacement_figure"]
    data["outputs"]["refine"] = {"region": {"disc": {"center": [0.7, 0.45], "radius": 0.15}}, "level": 2}
    scene = tmp_path / "plate_implicit.toml"
    scene.write_text(scene_toml.dumps(data))
    serial, parallel = (agreement.run_scene(scene, tmp_path / f"ranks{n}", n, timeout=300)[0] for n in (1, 2))
    assert parallel["parallel"]["route"] == "distributed" and serial["parallel"]["route"] == "replicated"
    assert parallel["levels"][1]["error_bound"] < 1e-8
    assert parallel["refine"]["max_rel_displacement_diff"] < 1e-8  # exact S: level 0 back to the solver's tolerance
    result = agreement.compare(serial, parallel, 1e-12)
    assert result.compared > 40 and result.passed, result.summary()


def test_compare_scales_and_exclusions():
    """The comparison itself: timings ignored, zeros judged against their family, relative errors
    absolutely, strings exactly."""
    a = {"ranks": 1, "stages": [{"name": "solve", "seconds": 1.0}],
         "levels": [{"level": 0, "solve_seconds": 0.1, "max_abs_displacement": 1.0, "max_rel_displacement_diff": 3e-12,
                     "end_forces": {"left": [-1e5, 1e-9], "right": [1e5, 0.0]}}]}
    b = json.loads(json.dumps(a))
    b.update(ranks=2)
    b["stages"][0]["seconds"] = 7.0
    b["levels"][0].update(solve_seconds=9.0, max_rel_displacement_diff=3.5e-12)
    b["levels"][0]["end_forces"]["left"][1] = 5e-8      # 4.9e-8 / 1e5 = 4.9e-13 of the family's scale
    result = agreement.compare(a, b)
    assert result.passed, result.summary()
    assert result.compared == 7
    b["levels"][0]["max_abs_displacement"] = 1.0 + 3e-12
    b["stages"][0]["name"] = "other"
    result = agreement.compare(a, b)
    assert [f[0] for f in result.failures] == ["levels[0].max_abs_displacement"]
    assert [m[0] for m in result.mismatches] == ["stages[0].name"]
    assert not result.passed


def test_distributed_hierarchy_on_three_ranks():
    """The distributed assembly, levels and selection (tests/test_partition.py, test_distributed_levels.py,
    test_distributed_selection.py)
    on 3 ranks, oversubscribed: each compares its distributed result with an independent serial one
    in the same process (make test-mpi runs them on 2)."""
    import subprocess
    import sys

    tests = Path(__file__).resolve().parent
    cmd = [agreement.mpiexec(), "--oversubscribe", "-n", "3", sys.executable, "-m", "pytest", "-q", "--color=no",
           "-p", "no:cacheprovider", "-m", "mpi", str(tests / "test_partition.py"), str(tests / "test_distributed_levels.py"),
           str(tests / "test_distributed_selection.py")]
    proc = subprocess.run(cmd, env=agreement.child_env(), capture_output=True, text=True, timeout=600, cwd=tests.parent)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    assert " passed" in proc.stdout and "failed" not in proc.stdout
