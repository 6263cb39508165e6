"""A catalogue of bad inputs and faults (issue 9): each is refused with one line naming the field or
the cause, a non-zero exit code, no traceback, and the output directory left as it was.

Most cases run in-process through `peri_cg.app.cli.main` (stderr captured); a few run the real
command in a subprocess (PETSc option errors, a run killed mid-write).
"""
from __future__ import annotations

import copy
import fcntl
import hashlib
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from peri_cg.app import cli

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.petsc

BASE = {
    "scene": {"name": "bad", "dimension": 2},
    "body": {"kind": "grid", "extent": [1.0, 0.25], "spacing": 0.05, "thickness": 1.0},
    "horizon": {"factor": 3.015},
    "material": [{"name": "m", "law": "bond_based", "youngs_modulus": 1.0e9, "density": 1000.0, "region": "all"}],
    "crack": [{"segment": [[0.5, 0.0], [0.5, 0.1]]}],
    "region": [{"name": "left", "box": [[0.0, 0.0], [0.15, 0.25]]},
               {"name": "right", "box": [[0.85, 0.0], [1.0, 0.25]]},
               {"name": "hole", "disc": {"center": [0.5, 0.2], "radius": 0.06}}],
    "boundary": [{"region": "left", "displacement": [0.0, 0.0]},
                 {"region": "right", "displacement": [0.001, "free"]}],
    "coarsening": {"levels": 2, "method": "exact"},
    "outputs": {"solve_levels": [0, 1, 2], "invariance": True, "vtu": True, "hierarchy_file": True},
}


# --- a small TOML writer (tomllib only reads) ----------------------------------------------------

def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return "{ " + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + " }"


def dumps(scene: dict) -> str:
    lines = []
    for section, value in scene.items():
        for table in value if isinstance(value, list) else [value]:
            lines.append(f"[[{section}]]" if isinstance(value, list) else f"[{section}]")
            lines += [f"{k} = {toml_value(x)}" for k, x in table.items()] + [""]
    return "\n".join(lines)


def mutate(path: str, value):
    """A mutation setting `path` ("boundary[1].displacement", "body.extent") to `value` (None deletes)."""
    def apply(scene):
        keys = []
        for part in path.split("."):
            name, _, index = part.partition("[")
            keys.append(name)
            if index:
                keys.append(int(index.rstrip("]")))
        target = scene
        for key in keys[:-1]:
            target = target[key]
        if value is None:
            del target[keys[-1]]
        else:
            target[keys[-1]] = value
        return scene
    apply.__name__ = f"{path}={value!r}"
    return apply


def then(*changes):
    """The mutations applied one after another (a case that needs several)."""
    def apply(scene):
        for change in changes:
            scene = change(scene)
        return scene
    return apply


def force(value, kind="force"):
    return lambda s: s["boundary"].__setitem__(1, {"region": "right", kind: value}) or s


def outputs(**extra):
    return lambda s: s["outputs"].update(extra) or s


def digest(directory: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(directory.rglob("*")):
        h.update(str(path.relative_to(directory)).encode())
        if path.is_file():
            h.update(path.read_bytes())
    return h.hexdigest()


@pytest.fixture(autouse=True)
def fresh_logging():
    """cli sets up logging with basicConfig: give it this test's (captured) stderr."""
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    root.handlers = []
    yield
    root.handlers, root.level = saved[0], saved[1]


def write_scene(directory: Path, scene: dict, name="scene.toml") -> str:
    path = directory / name
    path.write_text(dumps(scene))
    return str(path)


def run_cli(args, capsys) -> tuple[int, str]:
    code = cli.main(args)
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A complete output directory of the base scene, which every refused case must leave as it is."""
    directory = tmp_path_factory.mktemp("good")
    scene = write_scene(directory, copy.deepcopy(BASE))
    out = directory / "out"
    assert cli.main(["run", scene, "--out", str(out), "--quiet"]) == 0
    return out


# --- the catalogue: (mutation, exit code, words the message must hold) ---------------------------

NAN, INF = float("nan"), float("inf")
CATALOGUE = [
    # every number finite, every boolean a boolean (schema)
    (mutate("body.extent", [NAN, 0.25]), 2, ["body.extent[0]", "finite"]),
    (mutate("body.extent", [INF, 0.25]), 2, ["body.extent[0]", "finite"]),
    (mutate("body.extent", [1.0, -INF]), 2, ["body.extent[1]", "finite"]),
    (mutate("body.extent", [True, 0.25]), 2, ["body.extent[0]", "not numbers"]),
    (mutate("body.origin", [NAN, 0.0]), 2, ["body.origin[0]", "finite"]),
    (mutate("body.origin", [False, 0.0]), 2, ["body.origin[0]", "not numbers"]),
    (mutate("body.spacing", NAN), 2, ["body.spacing", "finite"]),
    (mutate("body.spacing", INF), 2, ["body.spacing", "finite"]),
    (mutate("body.spacing", True), 2, ["body.spacing", "must be"]),
    (mutate("body.thickness", NAN), 2, ["body.thickness", "finite"]),
    (mutate("horizon.factor", NAN), 2, ["horizon.factor", "finite"]),
    (mutate("horizon.factor", INF), 2, ["horizon.factor", "finite"]),
    (mutate("horizon.factor", True), 2, ["horizon.factor", "must be"]),
    (lambda s: s["horizon"].update({"delta": NAN}) or s["horizon"].pop("factor") and s, 2, ["horizon.delta", "finite"]),
    (mutate("material[0].youngs_modulus", NAN), 2, ["material[0].youngs_modulus", "finite"]),
    (mutate("material[0].youngs_modulus", INF), 2, ["material[0].youngs_modulus", "finite"]),
    (mutate("material[0].youngs_modulus", True), 2, ["material[0].youngs_modulus", "must be"]),
    (mutate("material[0].density", NAN), 2, ["material[0].density", "finite"]),
    (mutate("material[0].density", False), 2, ["material[0].density", "must be"]),
    (mutate("boundary[1].displacement", [NAN, "free"]), 2, ["boundary[1].displacement[0]", "finite"]),
    (mutate("boundary[1].displacement", [INF, "free"]), 2, ["boundary[1].displacement[0]", "finite"]),
    (mutate("boundary[1].displacement", [-INF, 0.0]), 2, ["boundary[1].displacement[0]", "finite"]),
    (mutate("boundary[1].displacement", [True, 0.0]), 2, ["boundary[1].displacement[0]", "not numbers"]),
    (mutate("boundary[0].displacement", [0.0, False]), 2, ["boundary[0].displacement[1]", "not numbers"]),
    (force([True, False]), 2, ["boundary[1].force[0]", "not numbers"]),
    (force([NAN, 0.0]), 2, ["boundary[1].force[0]", "finite"]),
    (force([0.0, INF]), 2, ["boundary[1].force[1]", "finite"]),
    (force([NAN, 0.0], "force_density"), 2, ["boundary[1].force_density[0]", "finite"]),
    (mutate("region[0].box", [[NAN, 0.0], [0.15, 0.25]]), 2, ["region[0].box[0][0]", "finite"]),
    (mutate("region[0].box", [[True, 0.0], [0.15, 0.25]]), 2, ["region[0].box[0][0]", "not numbers"]),
    (mutate("region[2].disc", {"center": [NAN, 0.2], "radius": 0.06}), 2, ["region[2].disc.center[0]", "finite"]),
    (mutate("region[2].disc", {"center": [0.5, 0.2], "radius": NAN}), 2, ["region[2].disc.radius", "finite"]),
    (mutate("region[2].disc", {"center": [0.5, 0.2], "radius": True}), 2, ["region[2].disc.radius", "positive number"]),
    (mutate("crack[0].segment", [[NAN, 0.0], [0.5, 0.5]]), 2, ["crack[0].segment[0][0]", "finite"]),
    (mutate("crack[0].segment", [[0.5, 0.0], [INF, 0.5]]), 2, ["crack[0].segment[1][0]", "finite"]),
    (mutate("crack[0].segment", [[True, 0.0], [0.5, 0.5]]), 2, ["crack[0].segment[0][0]", "not numbers"]),
    (outputs(micromodulus_figure={"node": [NAN, 0.1]}), 2, ["micromodulus_figure.node[0]", "finite"]),
    (outputs(micromodulus_figure={"node": [True, 0.1]}), 2, ["micromodulus_figure.node[0]", "not numbers"]),
    (outputs(tolerance=NAN), 2, ["outputs.tolerance", "finite"]),
    (outputs(tolerance=INF), 2, ["outputs.tolerance", "finite"]),
    (outputs(tolerance=True), 2, ["outputs.tolerance", "must be"]),
    (outputs(refine={"region": {"disc": {"center": [NAN, 0.1], "radius": 0.1}}}), 2,
     ["outputs.refine.region.disc.center[0]", "finite"]),
    (outputs(solve_levels=[True]), 2, ["outputs.solve_levels[0]", "not numbers"]),
    (outputs(displacement_figure={"component": True}), 2, ["displacement_figure.component", "must be"]),
    (mutate("coarsening.levels", True), 2, ["coarsening.levels", "must be"]),
    (lambda s: s["body"].update(exclude=[{"box": [[NAN, 0.0], [0.1, 0.1]]}]) or s, 2,
     ["body.exclude[0].box[0][0]", "finite"]),
    (mutate("body.extent", [9007199254740993, 0.25]), 2, ["body.extent[0]", "too large"]),
    # other bad values and shapes
    (mutate("body.spacing", -0.05), 2, ["body.spacing", "positive"]),
    (mutate("body.extent", [1.0]), 2, ["body.extent", "entries"]),
    (mutate("coarsening.levels", -1), 2, ["coarsening.levels", ">= 0"]),
    (mutate("coarsening.schur_from", "sideways"), 2, ["coarsening.schur_from", "['level_0', 'previous_level']"]),
    (mutate("coarsening.route", "sideways"), 2, ["coarsening.route", "['direct', 'level']"]),
    (lambda s: s["coarsening"].update(route="level", schur_from="previous_level") or s, 2,
     ["coarsening.route", "give schur_from alone"]),
    (mutate("material[0].youngs_modulus", -1.0), 2, ["youngs_modulus", "positive"]),
    (mutate("boundary[1].displacement", [0.001]), 2, ["boundary[1].displacement", "components"]),
    (mutate("boundary[1].region", "nowhere"), 2, ["boundary[1].region", "no region"]),
    (mutate("region[0].box", [[5.0, 5.0], [6.0, 6.0]]), 2, ["region[0]", "selects no node"]),
    (mutate("crack[0].segment", [[5.0, 5.0], [6.0, 6.0]]), 2, ["crack[0]", "outside the body"]),
    (lambda s: s["body"].update(extenz=[1.0, 1.0]) or s, 2, ["body.extenz", "did you mean"]),
    (outputs(micromodulus_figure={"node": [0.5]}), 2, ["micromodulus_figure.node", "coordinates"]),
    # geometry that ruins precision, and resources
    (mutate("body.origin", [1.0e15, 0.0]), 2, ["body.origin", "from the origin"]),
    (mutate("body.extent", [30000.0, 30000.0]), 2, ["body.extent", "free memory"]),
    (lambda s: s["body"].update(extent=[3000.0, 3000.0], spacing=0.05) or s, 2, ["body.extent", "free memory"]),
    # numerical failures: overflowing moduli give non-finite results, named with the level
    (mutate("material[0].youngs_modulus", 1.0e305), 3, ["level", "non-finite", "rescale"]),
]


@pytest.mark.parametrize("change, code, words", CATALOGUE, ids=[f"{i}" for i in range(len(CATALOGUE))])
@pytest.mark.parametrize("command", ["run"])
def test_catalogue(good, tmp_path, capsys, change, code, words, command):
    scene = write_scene(tmp_path, change(copy.deepcopy(BASE)))
    before = digest(good)
    got, err = run_cli([command, scene, "--out", str(good), "--quiet"], capsys)
    assert got == code, err
    assert err.startswith("peri-cg: error: ") and err.count("\n") == 1, err
    for word in words:
        assert word in err, (word, err)
    assert "Traceback" not in err
    assert digest(good) == before


# --- files the body comes from -------------------------------------------------------------------

def text_scene(tmp_path, lines: list[str] | None, law="bond_based", boundary=True):
    scene = copy.deepcopy(BASE)
    node_file = tmp_path / "nodes.txt"
    if lines is not None:
        node_file.write_text("\n".join(lines) + "\n")
    scene["body"] = {"kind": "text", "file": str(node_file), "spacing": 0.05}
    scene.pop("crack")
    scene["region"] = [{"name": "left", "box": [[-1.0, -1.0], [0.01, 1.0]]}]
    scene["boundary"] = [{"region": "left", "displacement": [0.0, 0.0]}] if boundary else []
    scene["outputs"] = {"solve_levels": [0], "hierarchy_file": False}
    scene["coarsening"] = {"levels": 0}
    if law == "lps":
        scene["material"] = [{"name": "m", "law": "lps", "bulk_modulus": 1.0, "shear_modulus": 0.5}]
    return scene


FILE_CASES = [
    (lambda p: text_scene(p, ["0 0 0 1 0.0025", "0.05 0 0 1 0.0025", "0.05 1e-9 0 1 0.0025"]), 2,
     ["body", "near-coincident"]),
    (lambda p: text_scene(p, None), 2, ["body.file", "does not exist"]),
    (lambda p: dict(text_scene(p, None), body={"kind": "text", "file": str(p)}), 2, ["body.file", "directory"]),
    (lambda p: dict(text_scene(p, None), body={"kind": "text", "file": "/etc/passwd"}), 2, ["line", "column"]),
    (lambda p: dict(text_scene(p, ["0 0 0 1 0.0025", "0.05 0 0 1 0.0025", "0.1 0 0 1 0.0025"], law="lps"),
                    region=[{"name": "left", "box": [[-1.0, -1.0], [0.01, 1.0]]},
                            {"name": "far", "box": [[0.09, -1.0], [1.0, 1.0]]}],
                    boundary=[{"region": "left", "displacement": [0.0, 0.0]},
                              {"region": "far", "displacement": ["free", 0.0]}]), 2,
     ["body", "lie on a line, one node thick", "no stiffness across it"]),  # issue 21: refused at build
    (lambda p: text_scene(p, ["0 0 0 1 0.0025", "0.05 0 0 1 nan"]), 2, ["line", "not a finite number"]),
]


@pytest.mark.parametrize("make, code, words", FILE_CASES, ids=[f"file{i}" for i in range(len(FILE_CASES))])
def test_body_files(good, tmp_path, capsys, make, code, words):
    scene = write_scene(tmp_path, make(tmp_path))
    before = digest(good)
    got, err = run_cli(["run", scene, "--out", str(good), "--quiet"], capsys)
    assert got == code, err
    assert all(word in err for word in words), err
    assert "Traceback" not in err and "root:" not in err  # /etc/passwd's first line is not echoed
    assert digest(good) == before


def test_far_body_is_not_refused(tmp_path, capsys):
    """False refusals fixed: a small body far from the origin (relative to its size) runs."""
    scene = copy.deepcopy(BASE)
    scene["body"].update(extent=[1.0e-3, 0.25e-3], spacing=0.05e-3, origin=[1.0e3, 1.0e3])
    for region, box in zip(scene["region"][:2], ([[0, 0], [0.15, 0.25]], [[0.85, 0], [1.0, 0.25]])):
        region["box"] = [[1.0e3 + 1e-3 * x for x in corner] for corner in box]
    scene["region"].pop()
    scene["crack"] = [{"segment": [[1.0e3 + 0.5e-3, 1.0e3], [1.0e3 + 0.5e-3, 1.0e3 + 0.1e-3]]}]
    got, err = run_cli(["run", write_scene(tmp_path, scene), "--out", str(tmp_path / "out"), "--quiet"], capsys)
    assert got == 0, err


# --- the output location -------------------------------------------------------------------------

def test_out_is_a_file(good, tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    for command in ("run", "check"):
        got, err = run_cli([command, write_scene(tmp_path, BASE), "--out", str(target), "--quiet"], capsys)
        assert got == 2 and "existing file" in err and "Traceback" not in err
    assert target.read_text() == "x"


def test_out_under_a_file(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    got, err = run_cli(["run", write_scene(tmp_path, BASE), "--out", str(tmp_path / "file" / "sub")], capsys)
    assert got == 2 and "which is a file" in err and "Traceback" not in err


def test_out_in_a_read_only_place(tmp_path, capsys):
    got, err = run_cli(["run", write_scene(tmp_path, BASE), "--out", "/proc/peri_cg_out"], capsys)
    assert got == 2 and "cannot write" in err and "Traceback" not in err


def test_a_second_run_is_locked_out(good, tmp_path, capsys):
    before = digest(good)
    with open(good.parent / f".{good.name}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a live run holds it
        got, err = run_cli(["run", write_scene(tmp_path, BASE), "--out", str(good), "--quiet"], capsys)
    assert got == 2 and "another run is writing" in err and "Traceback" not in err
    assert digest(good) == before


def test_the_set_of_files_is_one_run_s(tmp_path, capsys):
    """A second run with fewer outputs leaves its own files only: no level_2.vtu of the first run."""
    out = tmp_path / "out"
    scene = copy.deepcopy(BASE)
    assert run_cli(["run", write_scene(tmp_path, scene), "--out", str(out), "--quiet"], capsys)[0] == 0
    (out / "notes.txt").write_text("mine")  # a file no run wrote survives
    scene["outputs"].update(solve_levels=[0, 1], invariance=False)
    assert run_cli(["run", write_scene(tmp_path, scene), "--out", str(out), "--quiet"], capsys)[0] == 0
    report = json.loads((out / "report.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == sorted(report["files"] + ["notes.txt"])
    assert "level_2.vtu" not in report["files"] and "hierarchy.npz" in report["files"]
    assert not list(tmp_path.glob(".out.staging-*")) and not list(tmp_path.glob(".out.old-*"))


def test_strict_json(good):
    text = (good / "report.json").read_text()
    json.loads(text, parse_constant=lambda name: pytest.fail(f"report.json holds {name}"))


# --- the cache proves itself ---------------------------------------------------------------------

def cache_inputs(good):
    from peri_cg.app.scene import build, load
    from peri_cg.files.trust import model_key
    from peri_cg.model.assembly import stiffness

    scene = load(str(good.parent / "scene.toml"))
    model = build(scene)
    K0 = stiffness(model.body, model.bonds, model.materials, model.mixing)
    return model, K0, model_key(model, K0)


def tampered(good, tmp_path, change, compressed=False) -> Path:
    from peri_cg.files.cache import checksum

    with np.load(good / "hierarchy.npz", allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    arrays.pop("checksum")
    change(arrays)
    arrays["checksum"] = np.asarray(checksum(arrays))
    path = tmp_path / "hierarchy.npz"
    with open(path, "wb") as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)
    return path


def scaled(name, factor):
    return lambda a: a.__setitem__(name, a[name] * factor)


CACHE_CASES = [
    (scaled("level1/K", 2.0), "does not match K^0"),
    (scaled("level2/K", 2.0), "does not match K^0"),
    (scaled("level0/K_data", 2.0), "not the model's K^0"),
    (lambda a: a.__setitem__("level1/nodes", a["level1/nodes"][:-3]), "volumes do not match"),
    (lambda a: a.__setitem__("level1/volumes", a["level1/volumes"][:-1]), "volumes do not match"),
    (lambda a: a["level1/nodes"].__setitem__(-1, 10**6), "not sorted level-0 nodes"),
    (lambda a: a.__setitem__("level1/volumes", a["level1/volumes"] * np.nan), "volumes"),
    (lambda a: a.__setitem__("level1/volumes", -a["level1/volumes"]), "volumes"),
    (lambda a: a.__setitem__("method", np.str_("simulated_annealing")), "unknown method"),
    (lambda a: a.__setitem__("level1/K", a["level1/K"][:-2, :-2]), "shape"),
    (lambda a: a.__setitem__("level1/nodes", a["level1/nodes"][::-1].copy()), "not sorted"),
    (lambda a: a.__setitem__("level1/K", a["level1/K"] * np.inf), "not finite"),
    (lambda a: a.__setitem__("model_key", np.str_("0" * 64)), "another model"),
    (lambda a: [a.pop(k) for k in [k for k in a if k.startswith("level2/")]], "levels"),
    (lambda a: a.__setitem__("level1/stats/error_bound", np.float64(np.nan)), "error_bound"),
]


@pytest.mark.parametrize("change, reason", CACHE_CASES, ids=[f"cache{i}" for i in range(len(CACHE_CASES))])
def test_tampered_cache_is_rejected(good, tmp_path, caplog, change, reason):
    from peri_cg.files.cache import load_hierarchy

    model, K0, key = cache_inputs(good)
    path = tampered(good, tmp_path, change)
    stored = str(np.load(path)["key"])
    with caplog.at_level(logging.INFO, logger="peri_cg.files.cache"):
        assert load_hierarchy(path, stored, model.body, model.dof, 2, key, K0, seed=1) is None
    assert reason in caplog.text, caplog.text


def test_untampered_cache_is_used(good):
    from peri_cg.files.cache import load_hierarchy

    model, K0, key = cache_inputs(good)
    stored = str(np.load(good / "hierarchy.npz")["key"])
    h = load_hierarchy(good / "hierarchy.npz", stored, model.body, model.dof, 2, key, K0, seed=1)
    assert h is not None
    h.close()


def test_huge_compressed_array_is_refused_from_its_header(good, tmp_path, caplog):
    from peri_cg.files.cache import load_hierarchy

    model, K0, key = cache_inputs(good)
    path = tampered(good, tmp_path, lambda a: a.__setitem__("level1/K", np.zeros((4000, 4000))), compressed=True)
    assert path.stat().st_size < 2_000_000  # a small file holding a 128 MB array
    t0 = time.perf_counter()
    with caplog.at_level(logging.INFO, logger="peri_cg.files.cache"):
        assert load_hierarchy(path, "0", model.body, model.dof, 2, key, K0) is None
    assert time.perf_counter() - t0 < 0.5 and "larger than any array" in caplog.text


def test_a_tampered_cache_is_rebuilt_in_a_run(good, tmp_path, capsys, caplog):
    """K of level 1 times 2, re-checksummed: the run rejects it (saying why), rebuilds, and answers right."""
    out = tmp_path / "out"
    shutil.copytree(good, out)
    shutil.copy(tampered(good, tmp_path, scaled("level1/K", 2.0)), out / "hierarchy.npz")
    got, err = run_cli(["run", str(good.parent / "scene.toml"), "--out", str(out), "--quiet"], capsys)
    assert got == 0 and "level 1's operator does not match K^0" in err + caplog.text  # the reason, logged
    new, old = (json.loads((d / "report.json").read_text()) for d in (out, good))
    assert [r["end_forces"] for r in new["levels"]] == [r["end_forces"] for r in old["levels"]]
    assert not new["levels"][1]["reused_from_cache"]


# --- a cache that is a hint, never a source of truth (issue 21) --------------------------------

def stored_selection(good):
    """The (nodes, volumes) per level of the base scene's own hierarchy file (built by the scene)."""
    with np.load(good / "hierarchy.npz", allow_pickle=False) as a:
        return [(a[f"level{m}/nodes"], a[f"level{m}/volumes"]) for m in range(int(a["n_levels"]))]


def forged_localized(arrays):
    """An exact file re-labelled 'localized': each coarse level's P = [I; 0] (the retained DOFs'
    identity, zero at the floating ones) and K^m = P^T K^0 P, a Galerkin level that is not one."""
    import scipy.sparse as sp

    K0 = sp.csr_matrix((arrays["level0/K_data"], arrays["level0/K_indices"], arrays["level0/K_indptr"]),
                       shape=tuple(arrays["level0/K_shape"]))
    dof = int(arrays["level0/dof"])
    arrays.pop("method/schur_from")
    arrays["method"] = np.asarray("localized")
    for m in range(1, int(arrays["n_levels"])):
        kept = (dof * arrays[f"level{m}/nodes"][:, None] + np.arange(dof)).ravel()
        P = sp.csr_matrix((np.ones(len(kept)), (kept, np.arange(len(kept)))), shape=(K0.shape[0], len(kept)))
        arrays[f"level{m}/K"] = (P.T @ K0 @ P).toarray()
        arrays.update({f"level{m}/transfer/P_data": P.data, f"level{m}/transfer/P_indices": P.indices,
                       f"level{m}/transfer/P_indptr": P.indptr,
                       f"level{m}/transfer/P_shape": np.asarray(P.shape, dtype=np.int64),
                       f"level{m}/stats/error_bound": np.float64(1e-15)})


def perturbed(name, relative):
    """One entry of a level's K moved by `relative` times its largest entry (symmetric pair)."""
    def change(arrays):
        K = arrays[name].copy()
        K[0, 1] += relative * np.abs(K).max()
        K[1, 0] = K[0, 1]
        arrays[name] = K
    return change


FORGED_CASES = [  # (change, method the scene asks for, words of the reason)
    (forged_localized, "exact", "it claims method 'localized', the scene asks for method 'exact'"),
    (forged_localized, "localized", "does not carry the rigid motions"),
    (perturbed("level1/K", 1e-9), "exact", "level 1's operator does not match K^0"),
    (perturbed("level2/K", 1e-9), "exact", "level 2's operator does not match K^0"),
    (scaled("level1/volumes", 2.0), "exact", "level 1's volumes differ from the scene's selection"),
    (scaled("level2/volumes", 1.0 + 1e-9), "exact", "level 2's volumes differ from the scene's selection"),
    (lambda a: a.__setitem__("method/schur_from", np.asarray("previous_level")), "exact",
     "the scene asks for method 'exact' (schur_from 'level_0')"),
]


@pytest.mark.parametrize("change, asked, reason", FORGED_CASES, ids=[f"forged{i}" for i in range(len(FORGED_CASES))])
def test_a_forged_cache_is_rejected(good, tmp_path, caplog, change, asked, reason):
    """Re-checksummed files that claim what the scene did not ask for, or hold values the scene's
    K^0 and selection contradict: each rejected with its reason, in the list the run reports."""
    from peri_cg.coarsening.exact import Exact
    from peri_cg.coarsening.localized import Localized
    from peri_cg.files.cache import load_hierarchy

    model, K0, key = cache_inputs(good)
    path = tampered(good, tmp_path, change)
    rejected = []
    method = Exact() if asked == "exact" else Localized()
    with caplog.at_level(logging.INFO, logger="peri_cg.files.cache"):
        assert load_hierarchy(path, str(np.load(path)["key"]), model.body, model.dof, 2, key, K0, seed=1,
                              method=method, selection=stored_selection(good), rejected=rejected) is None
    assert len(rejected) == 1 and reason in rejected[0], rejected
    assert reason in caplog.text


def test_the_untampered_cache_passes_every_new_check(good):
    from peri_cg.coarsening.exact import Exact
    from peri_cg.files.cache import load_hierarchy

    model, K0, key = cache_inputs(good)
    rejected = []
    h = load_hierarchy(good / "hierarchy.npz", str(np.load(good / "hierarchy.npz")["key"]), model.body, model.dof,
                       2, key, K0, seed=7, method=Exact(), selection=stored_selection(good), rejected=rejected)
    assert h is not None and rejected == []
    h.close()


def test_the_probe_sees_a_perturbation_far_below_the_old_tolerance(good, tmp_path):
    """The exact level's probe is at round-off: 1e-11 of max|K| in one entry is caught (the
    former tolerance 1e-7 let 1e-9 pass), while the untouched file's residual is far below."""
    from peri_cg.files.cache import load_hierarchy
    from peri_cg.files.trust import PROBE_TOLERANCE

    model, K0, key = cache_inputs(good)
    path = tampered(good, tmp_path, perturbed("level1/K", 1e-11))
    assert PROBE_TOLERANCE <= 1e-11
    assert load_hierarchy(path, str(np.load(path)["key"]), model.body, model.dof, 2, key, K0, seed=3) is None


@pytest.fixture(scope="module")
def good_localized(tmp_path_factory):
    directory = tmp_path_factory.mktemp("good_localized")
    scene = copy.deepcopy(BASE)
    scene["coarsening"] = {"levels": 2, "method": "localized", "radius": 2}
    out = directory / "out"
    assert cli.main(["run", write_scene(directory, scene), "--out", str(out), "--quiet"]) == 0
    return out


def test_a_localized_cache_s_bound_is_recomputed_not_read(good_localized, tmp_path):
    """A stored error bound of 1e-15 on a real localized level: the bound the run uses is the one
    recomputed from K^0 and P (equal to the honest file's), not the file's claim."""
    from peri_cg.coarsening.localized import Localized
    from peri_cg.files.cache import load_hierarchy

    model, K0, key = cache_inputs(good_localized)
    honest = load_hierarchy(good_localized / "hierarchy.npz", str(np.load(good_localized / "hierarchy.npz")["key"]),
                            model.body, model.dof, 2, key, K0, seed=2, method=Localized(radius=2))
    path = tampered(good_localized, tmp_path, lambda a: a.__setitem__("level1/stats/error_bound", np.float64(1e-15)))
    forged = load_hierarchy(path, str(np.load(path)["key"]), model.body, model.dof, 2, key, K0, seed=2,
                            method=Localized(radius=2))
    assert honest is not None and forged is not None
    bound = honest.levels[1].stats["error_bound"]
    assert bound > 1e-6 and forged.levels[1].stats["error_bound"] == pytest.approx(bound, rel=1e-10)
    honest.close()
    forged.close()


def test_a_localized_cache_that_misses_the_tolerance_is_rebuilt(good_localized, tmp_path):
    """The same file against a scene that asks for a tolerance its recomputed bound misses."""
    from peri_cg.coarsening.localized import Localized
    from peri_cg.files.cache import load_hierarchy

    model, K0, key = cache_inputs(good_localized)
    honest = good_localized / "hierarchy.npz"
    rejected = []
    method = Localized(radius=2)
    method.operator_tolerance = 1e-14  # what the recomputed certificate is compared with
    assert load_hierarchy(honest, str(np.load(honest)["key"]), model.body, model.dof, 2, key, K0, seed=2,
                          method=method, rejected=rejected) is None
    assert rejected and "recomputed bound" in rejected[0] and "misses the tolerance" in rejected[0], rejected


@pytest.mark.parametrize("change, words", [
    (forged_localized, "it claims method 'localized'"),
    (scaled("level1/volumes", 2.0), "level 1's volumes differ from the scene's selection"),
])
def test_a_forged_cache_in_a_run_is_a_warning_in_report_json(good, tmp_path, capsys, change, words):
    """The run rebuilds, answers as the untouched run did (left reaction included), and its
    report.json says which file was not used and why."""
    out = tmp_path / "out"
    shutil.copytree(good, out)
    shutil.copy(tampered(good, tmp_path, change), out / "hierarchy.npz")
    got, err = run_cli(["run", str(good.parent / "scene.toml"), "--out", str(out), "--quiet"], capsys)
    assert got == 0, err
    new, old = (json.loads((d / "report.json").read_text()) for d in (out, good))
    warnings = [w for w in new["warnings"] if "hierarchy cache" in w]
    assert len(warnings) == 1 and words in warnings[0] and "rebuilt" in warnings[0], new["warnings"]
    assert [r["end_forces"] for r in new["levels"]] == [r["end_forces"] for r in old["levels"]]
    assert not any(r["reused_from_cache"] for r in new["levels"][1:])
    assert new["coarsening"] == old["coarsening"] == "method 'exact' (schur_from 'level_0')"


# --- the exact method's option schur_from and its deprecated name route --------------------------

def test_the_old_key_route_still_runs_with_a_one_line_warning(good, tmp_path, capsys, caplog):
    """[coarsening] route = "direct" (schur_from's old name): the same levels as schur_from = "level_0"
    (the base scene's default), and one warning on stderr and in report.json naming the new key."""
    scene = copy.deepcopy(BASE)
    scene["coarsening"]["route"] = "direct"
    out = tmp_path / "out"
    got, err = run_cli(["run", write_scene(tmp_path, scene), "--out", str(out), "--quiet"], capsys)
    assert got == 0, err
    new, old = (json.loads((d / "report.json").read_text()) for d in (out, good))
    warnings = [w for w in new["warnings"] if "deprecated" in w]
    assert len(warnings) == 1 and "\n" not in warnings[0], new["warnings"]
    assert "scene.toml: coarsening.route = 'direct' is deprecated" in warnings[0]
    assert "schur_from = 'level_0'" in warnings[0]
    assert warnings[0] in err + caplog.text  # logged as well (stderr outside pytest)
    levels = lambda report: [(r["nodes"], r["end_forces"]) for r in report["levels"]]  # noqa: E731
    assert levels(new) == levels(old)


def test_a_cache_written_with_the_old_key_route_is_used(good, tmp_path):
    from peri_cg.files.cache import load_hierarchy

    model, K0, key = cache_inputs(good)

    def renamed(arrays):
        assert str(arrays.pop("method/schur_from")) == "level_0"
        arrays["method/route"] = np.asarray("direct")

    path = tampered(good, tmp_path, renamed)
    h = load_hierarchy(path, str(np.load(path)["key"]), model.body, model.dof, 2, key, K0, seed=1)
    assert h is not None and h.method.schur_from == "level_0"
    h.close()


# --- refinement of a region the conditions hold --------------------------------------------------

def test_refining_a_region_of_held_nodes_only_needs_no_solve(tmp_path, capsys):
    """outputs.refine on the clamped region: every node there is retained on level 2, so its rows
    of S are the identity and no K_ff solve runs (MUMPS refused the empty right-hand side: exit 3);
    the refined displacements are the prescribed zeros, as on level 0."""
    scene = copy.deepcopy(BASE)
    scene["outputs"]["refine"] = {"region": "left", "level": 2}
    out = tmp_path / "out"
    got, err = run_cli(["run", write_scene(tmp_path, scene), "--out", str(out), "--quiet"], capsys)
    assert got == 0, err
    refine = json.loads((out / "report.json").read_text())["refine"]
    assert refine["from_level"] == 2 and refine["nodes"] > 0 and refine["max_rel_displacement_diff"] == 0.0


# --- resources -----------------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["check", "run"])
def test_a_level_too_large_for_the_memory_is_refused(good, tmp_path, capsys, monkeypatch, command):
    from peri_cg.app import resources

    monkeypatch.setattr(resources, "available_bytes", lambda: 500 * 1024)
    before = digest(good)
    got, err = run_cli([command, str(good.parent / "scene.toml"), "--out", str(good), "--quiet"], capsys)
    assert got == 2 and "free memory" in err and "stage 'coarsen level 1'" in err and "localized" in err
    assert "Traceback" not in err and digest(good) == before


def test_check_prints_the_estimates(good, capsys):
    code = cli.main(["check", str(good.parent / "scene.toml"), "--out", str(good)])
    out = capsys.readouterr().out
    assert code == 0 and "estimated memory and time per stage" in out and "coarsen level 1" in out


# --- the real command: PETSc errors, a killed run ------------------------------------------------

def subprocess_env():
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMPI_", "PMIX_", "PMI_"))}
    env.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               PYTHONPATH=os.pathsep.join([str(REPO / "tests"), env.get("PYTHONPATH", "")]))
    return env


def peri_cg(args, code_prefix=""):
    program = code_prefix + "import sys; from peri_cg.app.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", program] + args, capture_output=True, text=True, timeout=120,
                          env=subprocess_env(), cwd=REPO)


@pytest.mark.parametrize("options, words", [
    (["-solve_pc_type", "doesnotexist"], ["level 0", "prefix -solve"]),
    (["-solve_ksp_type", "cg", "-solve_pc_type", "none", "-solve_ksp_max_it", "2", "-solve_ksp_rtol", "1e-14"],
     ["did not converge", "2"]),
    (["-stability_max_eps_type", "doesnotexist"], ["stability_"]),
])
def test_petsc_failures_are_one_line(good, tmp_path, options, words):
    scene = copy.deepcopy(BASE)
    scene["outputs"]["stability"] = "stability" in options[0]
    before = digest(good)
    done = peri_cg(["run", write_scene(tmp_path, scene), "--out", str(good), "--quiet"] + options)
    assert done.returncode == 3, done.stderr
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr, done.stderr
    assert all(word in done.stderr for word in words), done.stderr
    assert digest(good) == before


def test_a_run_killed_mid_write_leaves_the_previous_set(good, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(good, out)
    before = digest(out)
    (out / ".report.json.abc.part").write_text("stray")  # a dead run's leftover, cleaned by the next run
    scene = copy.deepcopy(BASE)
    scene["outputs"]["solve_levels"] = [0, 2]  # another hierarchy file: its save is where the run dies
    scene["coarsening"]["floating"] = "keep"
    path = write_scene(tmp_path, scene)
    done = peri_cg(["run", path, "--out", str(out), "--quiet"],
                   "import dying_writer; dying_writer.kill_savez_after(20_000); ")
    assert done.returncode == -9, done.stderr
    assert digest(out) == before  # the previous complete set, untouched
    assert list(tmp_path.glob(".out.staging-*"))  # the dead run's staging directory
    assert run_cli(["run", path, "--out", str(out), "--quiet"], capsys)[0] == 0
    assert not list(tmp_path.glob(".out.staging-*")) and not list(out.glob("*.part"))
    report = json.loads((out / "report.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == sorted(report["files"])


@pytest.mark.mpi
def test_out_errors_are_collective_under_mpi(capsys):
    """Every rank returns 2 at once (no rank waits in a collective the others left)."""
    from petsc4py import PETSc

    base = Path("/tmp/peri_cg_bad_inputs_mpi")
    base.mkdir(exist_ok=True)
    (base / "file").write_text("x")
    scene = write_scene(base, BASE, f"scene-{PETSc.COMM_WORLD.getRank()}.toml")
    got, err = run_cli(["run", scene, "--out", str(base / "file"), "--quiet"], capsys)
    assert got == 2
    assert ("existing file" in err) == (PETSc.COMM_WORLD.getRank() == 0)
