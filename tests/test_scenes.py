"""Scenes end to end: shipped scenes, bad scenes, what a run writes, what it leaves out, the cache,
atomic writes under SIGKILL, `peri-cg verify`, and MPI runs that report the serial numbers.

The bodies are small (a 16 x 8 grid) so that the whole file runs in well under a minute; commands
that a user would type run as subprocesses, several at a time.
"""
from __future__ import annotations

import concurrent.futures
import copy
import json
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import meshio
import numpy as np
import pytest

from peri_cg.files import scene_toml
from test_cli import clean_env, peri_cg_command

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "data" / "scenes").glob("*.toml"))

pytestmark = [pytest.mark.petsc, pytest.mark.usefixtures("PETSc")]


# --- scenes as dicts, written as TOML ----------------------------------------------------------

def base_scene(**outputs) -> dict:
    """A 2D bond-based plate 0.8 x 0.4 (16 x 8 nodes), clamped on the left, pulled on the right."""
    return {
        "scene": {"name": "small_plate", "dimension": 2},
        "body": {"kind": "grid", "extent": [0.8, 0.4], "spacing": 0.05},
        "horizon": {"factor": 3.015},
        "material": [{"name": "matrix", "law": "bond_based", "youngs_modulus": 1.0e9, "plane": "stress"}],
        "region": [{"name": "left", "box": [[0.0, 0.0], [0.05, 0.4]]},
                   {"name": "right", "box": [[0.75, 0.0], [0.8, 0.4]]}],
        "boundary": [{"region": "left", "displacement": [0.0, 0.0]},
                     {"region": "right", "displacement": [0.001, "free"]}],
        "coarsening": {"levels": 2},
        "outputs": {"solve_levels": [0, 1, 2], "invariance": True, **outputs},
    }


def composite_scene(**outputs) -> dict:
    """The base plate with a stiff layer and an edge crack."""
    data = base_scene(**outputs)
    data["material"].append({"name": "layer", "law": "bond_based", "youngs_modulus": 1.0e10, "plane": "stress",
                             "region": {"box": [[0.0, 0.15], [0.8, 0.25]]}})
    data["crack"] = [{"segment": [[0.4, 0.0], [0.4, 0.12]]}]
    return data


def write_scene(directory: Path, data: dict, name: str = "scene.toml") -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / name
    path.write_text(scene_toml.dumps(data))
    assert tomllib.loads(path.read_text()) == data  # the writer round-trips
    return path


def run_inprocess(data: dict, out: Path, source: str = "scene.toml") -> dict:
    from peri_cg.app import pipeline
    from peri_cg.app import scene

    return pipeline.run(scene.parse(copy.deepcopy(data), source), str(out))


def stages(report: dict) -> dict:
    return {s["name"]: s for s in report["stages"]}


def levels(report: dict) -> dict:
    return {r["level"]: r for r in report["levels"]}


def cli(*args, timeout: float = 120, mpi: int = 0) -> subprocess.CompletedProcess:
    launcher = ["mpiexec", "--oversubscribe", "-n", str(mpi)] if mpi else []
    return subprocess.run(launcher + peri_cg_command() + [str(a) for a in args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=clean_env())


def in_parallel(jobs: dict, workers: int = 4) -> dict:
    """{key: (args...)} -> {key: CompletedProcess}, running the commands a few at a time."""
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        futures = {key: pool.submit(cli, *args) for key, args in jobs.items()}
        return {key: future.result() for key, future in futures.items()}


def visible_files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if not p.name.startswith(".")) if directory.exists() else []


# --- 1. the shipped scenes -----------------------------------------------------------------

def test_every_shipped_scene_passes_check_and_builds():
    from peri_cg.app import scene

    assert {p.name for p in SHIPPED} >= {"composite_bar_crack.toml", "bar_1d.toml", "plate_hole_2d.toml",
                                          "block_3d.toml", "heat_crack_2d.toml"}
    results = in_parallel({p.name: ("check", p) for p in SHIPPED})
    for path in SHIPPED:
        result = results[path.name]
        assert "Traceback" not in result.stderr
        assert result.returncode == 0, f"{path.name}: {result.stderr}"
        assert f"{path}: ok:" in result.stdout, result.stdout
        loaded = scene.load(str(path))
        model = scene.build(loaded)
        assert model.body.n_nodes > 0 and model.bonds.n_bonds > 0
        assert model.dof == (1 if loaded.name == "heat_crack_2d" else loaded.dim)
        assert set(model.regions) == {r["name"] for r in loaded.section("region")}


# --- 2. bad scenes -------------------------------------------------------------------------

def _rename_key(data, section, old, new):
    table = data[section][0] if isinstance(data[section], list) else data[section]
    table[new] = table.pop(old)


def _set(path_value):
    """A mutation setting data[a][b]... = value, indexes for arrays of tables."""
    *path, value = path_value

    def mutate(data):
        target = data
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return mutate


def _figures_then_bad_component(data):
    data["outputs"].update(micromodulus_figure={"node": [0.4, 0.2]}, displacement_figure={"component": 5})


# id -> (mutation, field path that must appear, a fix or explanation that must appear)
def _bulk_modulus_instead(data: dict):
    """A 2D bond-based material given by its bulk modulus (a 3D-only constant)."""
    material = data["material"][0]
    material.pop("youngs_modulus")
    material["bulk_modulus"] = 1.0e9


# The cases of the issue run as a user runs them, `peri-cg run` in a fresh process; the others (and
# `peri-cg check` of every case) run through cli.main in this process, which is faster.
IN_PROCESS = {"degenerate-crack", "mixed-influence", "figure-component", "refine-empty"}

BAD = {
    "unknown-key": (lambda d: _rename_key(d, "material", "youngs_modulus", "youngs_modulas"),
                    "material[0].youngs_modulas", "did you mean 'youngs_modulus'"),
    "unknown-section": (lambda d: d.__setitem__("materials", d.pop("material")),
                        "[materials]", "did you mean [material]"),
    "wrong-type": (_set(["body", "spacing", "0.1"]), "body.spacing", "a number, got '0.1'"),
    "empty-region": (_set(["region", 1, "box", [[2.0, 2.0], [3.0, 3.0]]]), "region[1]", "selects no node"),
    "undefined-region": (_set(["boundary", 1, "region", "rigth"]), "boundary[1].region", "did you mean 'right'"),
    "crack-outside": (lambda d: d.__setitem__("crack", [{"segment": [[5.0, 5.0], [6.0, 6.0]]}]),
                      "crack[0]", "outside the body"),
    "degenerate-crack": (lambda d: d.__setitem__("crack", [{"segment": [[0.4, 0.1], [0.4, 0.1]]}]),
                         "crack[0].segment", "zero length"),
    "too-many-levels": (_set(["coarsening", "levels", 9]), "coarsening.levels", "ask for fewer levels"),
    "missing-mesh": (_set(["body", {"kind": "mesh", "file": "nope.vtu"}]), "body.file", "does not exist"),
    "negative-modulus": (_set(["material", 0, "youngs_modulus", -1.0e9]), "material[0].youngs_modulus",
                         "must be positive"),
    "displacement-components": (_set(["boundary", 0, "displacement", [0.0]]), "boundary[0].displacement",
                                "needs 2 components"),
    "unknown-law": (_set(["material", 0, "law", "elastic"]), "material[0].law", "is not one of"),
    "solve-level-beyond": (_set(["outputs", "solve_levels", [0, 5]]), "outputs.solve_levels[1]",
                           "coarsening.levels = 2"),
    # The bond weights w(|xi|) are one function for the whole body: mixed influences are refused.
    "mixed-influence": (lambda d: d["material"].append({"name": "soft", "law": "bond_based", "youngs_modulus": 1e8,
                                                        "influence": "conical", "region": "left"}),
                        "material[1].influence", "same influence function"),
    # Checked before anything is written: the micromodulus figure would otherwise be on disk.
    "figure-component": (_figures_then_bad_component, "outputs.displacement_figure.component", "must be 0..1"),
    "refine-empty": (_set(["outputs", "refine", {"region": {"disc": {"center": [5.0, 5.0], "radius": 0.1}},
                                                 "level": 2}]), "outputs.refine.region", "selects no node"),
    "bulk-modulus-2d": (_bulk_modulus_instead, "material[0].bulk_modulus", "youngs_modulus"),
    "keep-not-a-name": (_set(["coarsening", "keep", [{"box": [[0, 0], [1, 1]]}]]), "coarsening.keep[0]",
                        "no region named"),
    "stability-table": (_set(["outputs", "stability", {"warnonly": True}]), "outputs.stability", "warn_only"),
}
IN_PROCESS |= {"bulk-modulus-2d", "keep-not-a-name", "stability-table"}


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory):
    """Every bad scene written out; those not IN_PROCESS run with `peri-cg run`, a few at a time."""
    root = tmp_path_factory.mktemp("bad")
    paths, jobs = {}, {}
    for name, (mutate, _, _) in BAD.items():
        data = base_scene()
        mutate(data)
        directory = root / name
        directory.mkdir()
        path = directory / "bad.toml"
        path.write_text(scene_toml.dumps(data))
        paths[name] = path
        if name not in IN_PROCESS:
            jobs[name] = ("run", path, "--out", directory / "out")
    return paths, in_parallel(jobs)


def cli_main(capsys, *args) -> subprocess.CompletedProcess:
    from peri_cg.app import cli as peri_cg_cli

    code = peri_cg_cli.main([str(a) for a in args])
    captured = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, captured.out, captured.err)


@pytest.mark.parametrize("case", list(BAD))
def test_bad_scene_gives_one_clear_message_and_exit_code_2(bad_runs, case, capsys):
    paths, results = bad_runs
    _, field, fix = BAD[case]
    path = paths[case]
    if case in IN_PROCESS:
        results[case] = cli_main(capsys, "run", path, "--out", path.parent / "out", "--quiet")
    checked = cli_main(capsys, "check", path, "--quiet")
    for command, result in (("run", results[case]), ("check", checked)):
        assert result.returncode == 2, (command, result.stdout, result.stderr)
        assert "Traceback" not in result.stderr, result.stderr
        errors = [line for line in result.stderr.splitlines() if line.startswith("peri-cg: error:")]
        assert len(errors) == 1, result.stderr
        (message,) = errors
        assert message.startswith(f"peri-cg: error: {path}: {field}: "), message  # the file, the field ...
        assert fix in message, message                                             # ... and what to do
        assert result.stdout == "", result.stdout
    out = path.parent / "out"
    assert not out.exists() or list(out.iterdir()) == [], "a bad scene must write nothing"


# --- 3. what a run writes ---------------------------------------------------------------------

FULL_OUTPUTS = dict(micromodulus_figure={"node": [0.4, 0.2]}, displacement_figure={"component": 0},
                    refine={"region": {"disc": {"center": [0.4, 0.12], "radius": 0.1}}, "level": 2},
                    vtu=True, hierarchy_file=True)
STAGES = ["model", "assemble", "coarsen", "solve level 0", "solve level 1", "solve level 2", "invariance", "refine",
          "micromodulus_figure", "displacement_figure", "vtu", "hierarchy_file"]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    data = composite_scene(**FULL_OUTPUTS)
    report = run_inprocess(data, out, "full.toml")
    return data, out, report


def test_report_json_holds_scene_versions_stages_and_levels(full_run):
    from peri_cg.app import scene

    data, out, returned = full_run
    report = json.loads((out / "report.json").read_text())
    assert report["scene"] == "small_plate"
    assert report["scene_sha256"] == scene.parse(copy.deepcopy(data), "full.toml").digest
    assert re.fullmatch(r"[0-9a-f]{64}", report["scene_sha256"])
    for package in ("peri_cg", "PETSc", "SLEPc", "petsc4py", "numpy", "MPI"):
        assert report["versions"][package], package
    assert report["ranks"] == 1 and isinstance(report["petsc_options"], dict)
    # The stages these outputs need ran, in order; any other stage (e.g. spectra) was skipped with a
    # reason. The report stage is listed too (it ran; its seconds are known only in the returned dict).
    names = [s["name"] for s in report["stages"]]
    assert [name for name in names if name in STAGES] == STAGES
    assert names[-1] == "report" and report["stages"][-1]["ran"] is True
    assert [s["name"] for s in returned["stages"]] == names
    for s in report["stages"][:-1]:
        if s["name"] in STAGES:
            assert s["ran"] is True and s["reason"] == "" and s["seconds"] >= 0.0, s
        else:
            assert s["ran"] is False and s["reason"] and s["seconds"] == 0.0, s
    by_level = levels(report)
    assert sorted(by_level) == [0, 1, 2]
    for m, r in by_level.items():
        for key in ("level", "nodes", "dofs", "nonzeros", "build_seconds", "solve_seconds", "end_forces",
                    "max_rel_displacement_diff", "rel_end_force_diff"):
            assert key in r, (m, key)
        assert r["built"] and r["dofs"] == 2 * r["nodes"] and r["nonzeros"] > 0
        assert r["max_rel_displacement_diff"] < 1e-10 and r["rel_end_force_diff"] < 1e-10, r
        assert set(r["end_forces"]) == {"left", "right"}
        right, left = np.array(r["end_forces"]["right"]), np.array(r["end_forces"]["left"])
        assert right.shape == (2,) and right[0] > 0, "a bar stretched at its right end pulls there in +x"
        assert np.allclose(left, -right, rtol=0, atol=1e-9 * abs(right[0])), "the left reaction balances it"
    assert by_level[0]["nodes"] > by_level[1]["nodes"] > by_level[2]["nodes"]
    assert report["invariance"]["passed"] and report["invariance"]["tolerance"] == 1e-10
    assert report["refine"]["from_level"] == 2 and report["refine"]["max_rel_displacement_diff"] < 1e-10
    assert report["counts"]["solution_operators"] == 0  # regional refinement uses rows of S only
    assert sorted(report["files"]) == visible_files(out)


def test_vtu_files_read_back_and_map_to_level_0(full_run):
    from peri_cg.app import scene

    data, out, report = full_run
    model = scene.build(scene.parse(copy.deepcopy(data), "full.toml"))
    with np.load(out / "hierarchy.npz", allow_pickle=False) as archive:
        hierarchy_nodes = {m: archive[f"level{m}/nodes"] for m in range(int(archive["n_levels"]))}
        hierarchy_volumes = {m: archive[f"level{m}/volumes"] for m in hierarchy_nodes}
    entries = [(float(d.get("timestep")), d.get("file")) for d in ET.parse(out / "levels.pvd").iter("DataSet")]
    assert entries == [(m, f"level_{m}.vtu") for m in (0, 1, 2)]
    for m in (0, 1, 2):
        mesh = meshio.read(out / f"level_{m}.vtu")
        n = report["levels"][m]["nodes"]
        node_id = mesh.point_data["node_id"].astype(np.int64)
        np.testing.assert_array_equal(node_id, hierarchy_nodes[m])
        assert mesh.points.shape == (n, 3) and np.all(mesh.points[:, 2] == 0)
        np.testing.assert_allclose(mesh.points[:, :2], model.body.points[node_id], rtol=0, atol=1e-15)
        u = mesh.point_data["displacement"]
        assert u.shape == (n, 3) and np.all(u[:, 2] == 0), "displacement padded to 3 components"
        np.testing.assert_allclose(mesh.point_data["volume"], hierarchy_volumes[m], rtol=1e-15)
        assert np.isclose(mesh.point_data["volume"].sum(), model.body.volumes.sum(), rtol=1e-12)
        np.testing.assert_array_equal(mesh.point_data["material"], model.body.material[node_id])
        if m == 0:
            u0, ids0 = u, node_id
        else:  # exact coarsening: the retained nodes move as on level 0
            at = np.searchsorted(ids0, node_id)
            assert np.abs(u - u0[at]).max() < 1e-10 * np.abs(u0).max()
    right = model.regions["right"]
    assert np.allclose(u0[right, 0], 0.001), "the prescribed displacement is in the file"
    refined = meshio.read(out / "refined_level_0.vtu")
    ids = refined.point_data["node_id"].astype(np.int64)
    assert np.abs(refined.point_data["displacement"] - u0[ids]).max() < 1e-10 * np.abs(u0).max()
    for png in ("micromodulus.png", "displacement.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.endswith(".part")]


def test_report_md_has_one_row_per_level(full_run):
    _, out, report = full_run
    text = (out / "report.md").read_text()
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| level | nodes |"))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append(line)
    assert [int(row.split("|")[1]) for row in rows] == [0, 1, 2]
    for row, r in zip(rows, report["levels"]):
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert int(cells[1]) == r["nodes"] and int(cells[2]) == r["dofs"] and int(cells[3]) == r["nonzeros"]
        assert float(cells[6]) == pytest.approx(r["max_rel_displacement_diff"], rel=1e-2, abs=1e-17)
    assert "Invariance:" in text and "(pass at tolerance" in text


# --- 4. only what the scene needs ---------------------------------------------------------------

def level3_scene(**outputs) -> dict:
    data = base_scene()
    data["coarsening"]["levels"] = 3
    data["outputs"] = {"solve_levels": [3], **outputs}
    return data


def test_level_3_end_force_alone_factors_level_0_once_and_forms_no_S(tmp_path):
    report = run_inprocess(level3_scene(), tmp_path)
    s = stages(report)
    assert s["solve level 0"]["ran"] is False and "not requested" in s["solve level 0"]["reason"]
    for name in ("solve level 1", "solve level 2", "invariance", "refine", "micromodulus_figure",
                 "displacement_figure", "vtu", "hierarchy_file"):
        assert s[name]["ran"] is False and s[name]["reason"], name
        assert s[name]["seconds"] == 0.0
    assert s["solve level 3"]["ran"] and s["assemble"]["ran"] and s["coarsen"]["ran"]
    counts = report["counts"]
    assert counts["schur_from_level0"] == 1, "K^0 is factored once, with the level-3 DOFs as Schur block"
    assert counts["schur_from_dense"] == 0 and counts["factorizations"] == 0
    assert counts["solution_operators"] == 0, "no explicit S^m"
    by_level = levels(report)
    assert [by_level[m]["built"] for m in range(4)] == [True, False, False, True]
    assert "end_forces" in by_level[3] and by_level[3]["end_forces"]["right"][0] > 0
    assert "end_forces" not in by_level[0] and "max_rel_displacement_diff" not in by_level[3]
    assert report["invariance"] is None
    assert visible_files(tmp_path) == ["report.json", "report.md"]


def test_invariance_solves_level_0(tmp_path):
    report = run_inprocess(level3_scene(invariance=True), tmp_path)
    s = stages(report)
    assert s["solve level 0"]["ran"] and s["invariance"]["ran"] and s["solve level 3"]["ran"]
    assert not s["solve level 1"]["ran"] and not s["solve level 2"]["ran"]
    by_level = levels(report)
    assert [by_level[m]["built"] for m in range(4)] == [True, False, False, True]
    assert by_level[3]["max_rel_displacement_diff"] < 1e-10 and by_level[3]["rel_end_force_diff"] < 1e-10
    assert report["counts"]["schur_from_level0"] == 1 and report["counts"]["solution_operators"] == 0


# --- 5. the cache -----------------------------------------------------------------------------

def numbers(report: dict) -> dict:
    return {r["level"]: (r.get("end_forces"), r.get("max_rel_displacement_diff"), r.get("rel_end_force_diff"))
            for r in report["levels"]}


def test_cache_is_reused_for_the_same_content_and_only_then(tmp_path):
    data = composite_scene(hierarchy_file=True)
    data["outputs"]["solve_levels"] = [0, 2]
    first = run_inprocess(data, tmp_path)
    assert stages(first)["assemble"]["ran"] and stages(first)["hierarchy_file"]["ran"]
    cache = tmp_path / "hierarchy.npz"
    assert cache.is_file()

    # Same content (another name and other outputs do not matter): reused, the same numbers.
    again = copy.deepcopy(data)
    again["scene"]["name"] = "renamed"
    again["outputs"]["vtu"] = True
    second = run_inprocess(again, tmp_path)
    s = stages(second)
    for name in ("assemble", "coarsen", "hierarchy_file"):
        assert s[name]["ran"] is False and "reused" in s[name]["reason"], (name, s[name])
    assert numbers(second) == numbers(first)
    assert all(r["reused_from_cache"] for r in second["levels"] if r["built"])

    # Another modulus: a different key, rebuilt, other forces; the cache now holds the new scene.
    stiffer = copy.deepcopy(data)
    stiffer["material"][1]["youngs_modulus"] = 2.0e10
    third = run_inprocess(stiffer, tmp_path)
    assert stages(third)["assemble"]["ran"] and stages(third)["coarsen"]["ran"]
    assert not any(r["reused_from_cache"] for r in third["levels"])
    assert levels(third)[0]["end_forces"]["right"][0] > levels(first)[0]["end_forces"]["right"][0]

    # A corrupted cache (a few bytes flipped in the middle) is rebuilt, not trusted.
    blob = bytearray(cache.read_bytes())
    for i in range(len(blob) // 2, len(blob) // 2 + 16):
        blob[i] ^= 0xFF
    cache.write_bytes(bytes(blob))
    fourth = run_inprocess(stiffer, tmp_path)
    assert stages(fourth)["assemble"]["ran"] and stages(fourth)["hierarchy_file"]["ran"]
    assert numbers(fourth) == numbers(third)
    fifth = run_inprocess(stiffer, tmp_path)  # and the rewritten cache is good again
    assert not stages(fifth)["assemble"]["ran"] and numbers(fifth) == numbers(third)


def test_cache_follows_the_mesh_file_not_only_its_name(tmp_path):
    """A mesh body: moving the file's points (same name, same node count) must not reuse the cache."""
    def write_mesh(stretch):
        nx, ny = 8, 4
        x, y = np.meshgrid(np.arange(nx + 1) * 0.1, np.arange(ny + 1) * 0.1 * stretch, indexing="ij")
        index = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
        quads = np.stack([index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]], -1).reshape(-1, 4)
        meshio.write(tmp_path / "plate.vtu", meshio.Mesh(np.stack([x.ravel(), y.ravel(), 0 * x.ravel()], 1),
                                                         [("quad", quads)]))

    data = base_scene(hierarchy_file=True)
    data["body"] = {"kind": "mesh", "file": "plate.vtu"}
    data["horizon"] = {"delta": 0.301}
    data["region"] = [{"name": "left", "box": [[0.0, 0.0], [0.1, 1.0]]},
                      {"name": "right", "box": [[0.7, 0.0], [0.8, 1.0]]}]
    data["coarsening"]["levels"] = 1
    data["outputs"]["solve_levels"] = [0, 1]
    source = str(tmp_path / "mesh.toml")
    write_mesh(1.0)
    first = run_inprocess(data, tmp_path / "out", source)
    assert stages(run_inprocess(data, tmp_path / "out", source))["assemble"]["ran"] is False
    write_mesh(1.05)
    moved = run_inprocess(data, tmp_path / "out", source)
    assert stages(moved)["assemble"]["ran"], "a changed mesh file must not reuse the old hierarchy"
    assert levels(moved)[0]["end_forces"] != levels(first)[0]["end_forces"]


KILL_DURING_SAVE = """
    import sys
    sys.path.insert(0, sys.argv[3])
    from dying_writer import kill_savez_after
    from peri_cg.app import cli

    kill_savez_after(20000)  # bytes of hierarchy.npz that reach the disk before the process dies
    sys.exit(cli.main(["run", sys.argv[1], "--out", sys.argv[2], "--quiet"]))
"""


def assert_complete_or_absent(out: Path, body) -> None:
    """Every file a run leaves is complete: it parses, or (the cache) is rejected, never half-trusted."""
    from peri_cg.files import cache as io

    for path in out.iterdir():
        if path.name.startswith("."):
            assert path.name.endswith(".part"), path  # a killed writer's scratch file, read by nobody
            assert io.load_hierarchy(path, "0" * 64, body) is None
        elif path.suffix == ".json":
            json.loads(path.read_text())
        elif path.suffix == ".md":
            assert path.read_text().endswith("\n")
        elif path.suffix == ".vtu":
            mesh = meshio.read(path)
            assert len(mesh.points) == len(mesh.point_data["node_id"]) > 0
        elif path.suffix == ".pvd":
            ET.parse(path)
        elif path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                key = str(archive["key"])
            assert io.load_hierarchy(path, key, body) is not None, "a complete cache loads with its own key"
        else:
            raise AssertionError(f"unexpected file {path}")


@pytest.mark.parametrize("previous", [False, True], ids=["fresh-dir", "previous-run"])
def test_sigkill_while_writing_the_cache_leaves_no_truncated_file(tmp_path, previous):
    from peri_cg.app import scene

    out = tmp_path / "out"
    data = composite_scene(vtu=True, hierarchy_file=True)
    if previous:  # a complete earlier run of a softer scene, then a kill while caching the new one
        softer = copy.deepcopy(data)
        softer["material"][0]["youngs_modulus"] = 5.0e8
        run_inprocess(softer, out)
        old_report = (out / "report.json").read_text()
        old_cache = (out / "hierarchy.npz").read_bytes()
    path = write_scene(tmp_path, data)
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(KILL_DURING_SAVE), str(path), str(out),
                             str(Path(__file__).resolve().parent)],
                            capture_output=True, text=True, timeout=120, cwd=REPO, env=clean_env())
    assert result.returncode == -signal.SIGKILL, result.stderr
    # The run wrote into its staging directory (app/outdir.py): the stray is there, not in out.
    strays = list(tmp_path.glob(".out.staging-*/.*.part"))
    assert len(strays) == 1 and 0 < strays[0].stat().st_size <= 20000, "the kill came mid-write"
    body = scene.build(scene.load(str(path))).body
    if previous:  # the earlier set is untouched, and the old cache does not pass for the new scene
        assert_complete_or_absent(out, body)
        assert (out / "report.json").read_text() == old_report
        assert (out / "hierarchy.npz").read_bytes() == old_cache
    else:  # nothing at all: the killed run's level files never left its staging directory
        assert visible_files(out) == []

    report = run_inprocess(data, out, str(path))  # a following normal run: succeeds, trusts nothing broken
    assert stages(report)["assemble"]["ran"] and stages(report)["hierarchy_file"]["ran"]
    assert report["invariance"]["passed"]
    assert_complete_or_absent(out, body)
    assert not stages(run_inprocess(data, out, str(path)))["assemble"]["ran"]  # its cache is good


# --- 6. peri-cg verify ------------------------------------------------------------------------

VERIFY_LINE = re.compile(r"^invariance: max_rel_displacement_diff=(\S+) max_rel_end_force_diff=(\S+) levels=(\d+)$",
                         re.MULTILINE)


def test_verify_passes_on_bar_1d_and_fails_an_impossible_tolerance(tmp_path):
    strict = base_scene(tolerance=1e-30)
    path = write_scene(tmp_path, strict, "strict.toml")
    results = in_parallel({"bar": ("verify", REPO / "data" / "scenes" / "bar_1d.toml", "--out", tmp_path / "bar"),
                           "strict": ("verify", path, "--out", tmp_path / "strict")})
    bar, impossible = results["bar"], results["strict"]
    assert bar.returncode == 0, bar.stderr
    match = VERIFY_LINE.search(bar.stdout)
    assert match, bar.stdout
    assert float(match[1]) < 1e-10 and float(match[2]) < 1e-10 and match[3] == "4"
    assert impossible.returncode == 1, impossible.stderr
    assert "Traceback" not in impossible.stderr
    match = VERIFY_LINE.search(impossible.stdout)
    assert match and match[3] == "2" and max(float(match[1]), float(match[2])) > 1e-30
    assert json.loads((tmp_path / "strict" / "report.json").read_text())["invariance"]["passed"] is False


# --- 7. MPI -----------------------------------------------------------------------------------

@pytest.mark.mpi
def test_pipeline_under_mpi_keeps_invariance(PETSc, tmp_path):
    comm = PETSc.COMM_WORLD
    out = Path(comm.tompi4py().bcast(str(tmp_path), root=0))  # rank 0 writes; every rank names the same dir
    report = run_inprocess(composite_scene(vtu=True), out / "mpi")
    assert report["ranks"] == comm.getSize()
    assert report["invariance"]["passed"]
    for r in report["levels"]:
        assert r["max_rel_displacement_diff"] < 1e-10 and r["rel_end_force_diff"] < 1e-10, r
    if comm.getRank() == 0:
        assert json.loads((out / "mpi" / "report.json").read_text())["ranks"] == comm.getSize()
        assert (out / "mpi" / "level_2.vtu").is_file()
    comm.barrier()


@pytest.mark.skipif(shutil.which("mpiexec") is None, reason="needs mpiexec (openmpi-bin)")
def test_mpiexec_run_reports_the_serial_numbers(PETSc, tmp_path):
    if PETSc.COMM_WORLD.getSize() > 1:
        pytest.skip("launches mpiexec itself; run serially")
    data = composite_scene()
    data["boundary"][1] = {"region": "right", "force": [1.0e4, 0.0]}  # load-driven, as well as clamped
    path = write_scene(tmp_path, data)
    result = cli("run", path, "--out", tmp_path / "mpi", "--quiet", mpi=2)
    assert result.returncode == 0, result.stderr
    parallel = json.loads((tmp_path / "mpi" / "report.json").read_text())
    assert parallel["ranks"] == 2
    from peri_cg.app import scene
    from peri_cg.app import pipeline

    serial = pipeline.run(scene.load(str(path)), str(tmp_path / "serial"))
    assert serial["ranks"] == 1 and serial["scene_sha256"] == parallel["scene_sha256"]
    for p, s in zip(parallel["levels"], serial["levels"]):
        assert p["level"] == s["level"] and p["nodes"] == s["nodes"] and p["nonzeros"] == s["nonzeros"]
        scale = max(np.linalg.norm(f) for f in s["end_forces"].values())
        for name in s["end_forces"]:
            assert np.abs(np.subtract(p["end_forces"][name], s["end_forces"][name])).max() <= 1e-12 * scale, name
        for key in ("max_rel_displacement_diff", "rel_end_force_diff"):  # relative numbers: same to 1e-12
            assert abs(p[key] - s[key]) <= 1e-12, (key, p[key], s[key])


def test_material_by_file_tag(tmp_path):
    """A Peridigm block id (or gmsh physical group) selects a material with region = { tag = k }."""
    path = tmp_path / "bar.txt"
    path.write_text("\n".join(f"{(i + 0.5) * 0.1} 0 0 {1 if i < 10 else 2} 0.1" for i in range(20)))
    data = {"scene": {"name": "tags", "dimension": 1}, "body": {"kind": "text", "file": str(path)},
            "horizon": {"factor": 3.015},
            "material": [{"name": "a", "law": "bond_based", "youngs_modulus": 1.0, "region": {"tag": 1}},
                         {"name": "b", "law": "bond_based", "youngs_modulus": 2.0, "region": {"tag": 2}}]}
    from peri_cg.app import scene

    model = scene.build(scene.parse(data, str(tmp_path / "s.toml")))
    assert model.body.material.tolist() == [0] * 10 + [1] * 10
    data["material"][1]["region"] = {"tag": 7}
    with pytest.raises(scene.SceneError, match=r"material\[1\]\.region: no node has tag 7"):
        scene.build(scene.parse(data, str(tmp_path / "s.toml")))


def test_mechanism_in_coarsening_is_one_clear_error(tmp_path, capsys):
    """delta = 1.01 h: K_ff is singular (shear mechanisms): exit 2 with the field, no traceback."""
    data = base_scene()
    data["horizon"] = {"factor": 1.01}
    path = write_scene(tmp_path, data)
    result = cli_main(capsys, "run", path, "--out", tmp_path / "out", "--quiet")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert f"peri-cg: error: {path}: horizon: " in result.stderr and "mechanism" in result.stderr


def test_tag_regions_in_outputs_use_the_file_tags(tmp_path):
    text = tmp_path / "plate.txt"
    points = [((i + 0.5) * 0.05, (j + 0.5) * 0.05) for j in range(8) for i in range(16)]
    text.write_text("\n".join(f"{x} {y} 0 {3 if x < 0.4 else 7} 0.0025" for x, y in points))
    data = base_scene(refine={"region": {"tag": 7}, "level": 2})
    data["body"] = {"kind": "text", "file": str(text), "spacing": 0.05}
    report = run_inprocess(data, tmp_path / "out", str(tmp_path / "s.toml"))
    assert report["refine"]["nodes"] == 64 and report["refine"]["max_rel_displacement_diff"] < 1e-10
