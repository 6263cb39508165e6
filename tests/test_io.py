"""Output files: atomic writes (also under SIGKILL), VTU/PVD round trips, the hierarchy cache."""
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import meshio
import numpy as np
import pytest
import scipy.sparse as sp

import peri_cg as pc
from peri_cg.files import cache as io
from peri_cg.coarsening import Exact, coarsen

TESTS = os.path.dirname(os.path.abspath(__file__))  # for subprocesses: dying_writer

KEY = "3f2a" * 16
OTHER_KEY = "9b1c" * 16
REPO = Path(__file__).resolve().parents[1]


def parts(directory: Path) -> list:
    return sorted(directory.glob(".*.part"))


# --- atomic writes ---------------------------------------------------------------------------

def test_atomic_write_replaces_and_uses_a_part_file_next_to_the_target(tmp_path):
    target = tmp_path / "report.json"
    target.write_text("old")
    seen = []

    def write(tmp):
        seen.append(Path(tmp))
        assert target.read_text() == "old"  # the target is untouched while writing
        Path(tmp).write_text("new")

    io.atomic_write(target, write)
    assert target.read_text() == "new"
    (tmp_path_part,) = seen
    assert tmp_path_part.parent == tmp_path
    assert tmp_path_part.name.startswith(".report.json.") and tmp_path_part.name.endswith(".part")
    assert parts(tmp_path) == []


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_atomic_write_failing_writer_keeps_old_file_and_leaves_no_part(tmp_path, error):
    target = tmp_path / "level_0.vtu"
    target.write_bytes(b"previous complete content")

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(b"x" * 100_000)
        raise error("stopped midway")

    with pytest.raises(error):
        io.atomic_write(target, write)
    assert target.read_bytes() == b"previous complete content"
    assert parts(tmp_path) == []

    with pytest.raises(error):  # and with no previous file: nothing at all
        io.atomic_write(tmp_path / "new.vtu", write)
    assert not (tmp_path / "new.vtu").exists() and parts(tmp_path) == []


def run_python(code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("previous", [True, False], ids=["previous-file", "no-file"])
def test_sigkill_mid_write_never_leaves_a_truncated_file(tmp_path, previous):
    target = tmp_path / "big.bin"
    old = np.random.default_rng(1).bytes(1 << 20)
    if previous:
        target.write_bytes(old)
    result = run_python(f"""
        import os, signal
        from peri_cg.files import cache as io

        def write(tmp):
            with open(tmp, "wb") as f:
                for _ in range(16):  # half of 64 MB, then die
                    f.write(b"n" * (2 << 20))
                f.flush()
                os.kill(os.getpid(), signal.SIGKILL)

        io.atomic_write({str(target)!r}, write)
    """)
    assert result.returncode == -signal.SIGKILL, result.stderr
    if previous:
        assert target.read_bytes() == old
    else:
        assert not target.exists()
    (stray,) = parts(tmp_path)  # SIGKILL leaves the partial file, under a name nobody reads
    assert stray.stat().st_size == 32 << 20


def test_json_and_text(tmp_path):
    data = {"n": np.int64(3), "x": np.float32(0.5), "ok": np.bool_(True), "u": np.arange(3.0), "s": "a"}
    io.atomic_json(tmp_path / "report.json", data)
    text = (tmp_path / "report.json").read_text()
    assert json.loads(text) == {"n": 3, "x": 0.5, "ok": True, "u": [0.0, 1.0, 2.0], "s": "a"}
    assert '\n  "n": 3' in text  # indent=2
    io.atomic_text(tmp_path / "report.md", "| level |\n")
    assert (tmp_path / "report.md").read_text() == "| level |\n"
    assert parts(tmp_path) == []


# --- ParaView --------------------------------------------------------------------------------

def test_vtu_round_trip_pads_points_and_vectors(tmp_path):
    body = pc.grid([0.4, 0.3], 0.1).with_materials([(pc.Box([0, 0], [0.2, 0.3]), 1)])
    u = np.random.default_rng(2).standard_normal((body.n_nodes, 2))
    node_id = np.arange(body.n_nodes) * 4
    io.write_vtu(tmp_path / "level_0.vtu", body.points,
                 {"displacement": u, "volume": body.volumes, "material": body.material, "node_id": node_id})
    mesh = meshio.read(tmp_path / "level_0.vtu")
    pad = np.zeros((body.n_nodes, 1))
    np.testing.assert_array_equal(mesh.points, np.hstack([body.points, pad]))
    np.testing.assert_array_equal(mesh.point_data["displacement"], np.hstack([u, pad]))
    np.testing.assert_array_equal(mesh.point_data["volume"], body.volumes)
    np.testing.assert_array_equal(mesh.point_data["material"], body.material)
    np.testing.assert_array_equal(mesh.point_data["node_id"], node_id)
    assert [block.type for block in mesh.cells] == ["vertex"]
    np.testing.assert_array_equal(mesh.cells[0].data.ravel(), np.arange(body.n_nodes))
    assert parts(tmp_path) == []


def test_pvd_is_xml_listing_the_level_files(tmp_path):
    files = [(m, f"level_{m}.vtu") for m in range(3)]
    io.write_pvd(tmp_path / "levels.pvd", files)
    root = ET.parse(tmp_path / "levels.pvd").getroot()
    assert root.tag == "VTKFile" and root.get("type") == "Collection"
    datasets = root.find("Collection").findall("DataSet")
    assert [(int(d.get("timestep")), d.get("file")) for d in datasets] == files


# --- hierarchy cache -------------------------------------------------------------------------

def small_body():
    return pc.grid([1.6, 0.8], 0.1)


def small_hierarchy(build=None):
    body = small_body()
    K = pc.stiffness(body, pc.find_bonds(body, 0.3015), pc.BondBased(youngs_modulus=1.0))
    keep = np.flatnonzero(body.points[:, 0] < 0.1)
    return body, coarsen(body, K, 2, 2, keep=keep, build=build)


@pytest.fixture(scope="module")
def built(PETSc):
    return small_hierarchy()


@pytest.fixture
def saved(built, tmp_path):
    body, h = built
    path = tmp_path / io.HIERARCHY_FILE
    io.save_hierarchy(path, h, KEY)
    return body, h, path


def assert_same_levels(loaded, original):
    assert len(loaded.levels) == len(original.levels) and loaded.method.describe() == original.method.describe()
    for a, b in zip(loaded.levels, original.levels):
        assert (a.index, a.dof, a.seconds, a.built) == (b.index, b.dof, b.seconds, b.built)
        np.testing.assert_array_equal(a.nodes, b.nodes)
        np.testing.assert_array_equal(a.volumes, b.volumes)
        if b.K is None:
            continue
        assert sp.issparse(a.K) == sp.issparse(b.K)
        if sp.issparse(b.K):
            assert a.K.shape == b.K.shape
            for name in ("data", "indices", "indptr"):
                np.testing.assert_array_equal(getattr(a.K, name), getattr(b.K, name))
        else:
            np.testing.assert_array_equal(a.K, b.K)


@pytest.mark.petsc
def test_hierarchy_round_trip_is_exact(saved, caplog):
    body, h, path = saved
    with caplog.at_level(logging.INFO, logger="peri_cg.files.cache"):
        loaded = io.load_hierarchy(path, KEY, body)
    assert loaded is not None and loaded.body is body
    assert_same_levels(loaded, h)
    assert sp.issparse(loaded.levels[0].K) and isinstance(loaded.levels[2].K, np.ndarray)
    assert "loaded" in caplog.text
    assert parts(path.parent) == []


@pytest.mark.petsc
@pytest.mark.parametrize("build", [(), (2,)], ids=["none-built", "level2-only"])
def test_unbuilt_levels_stay_unbuilt_and_build_on_access(built, tmp_path, build):
    body, full = built
    _, h = small_hierarchy(build=build)
    io.save_hierarchy(tmp_path / "h.npz", h, KEY)
    loaded = io.load_hierarchy(tmp_path / "h.npz", KEY, body)
    assert [l.built for l in loaded.levels] == [True] + [m in build for m in (1, 2)]
    assert_same_levels(loaded, h)
    np.testing.assert_allclose(loaded[1].K, full[1].K, rtol=0, atol=1e-12 * np.abs(full[1].K).max())


@pytest.mark.petsc
def test_load_rejects_missing_other_key_and_other_version(saved, tmp_path, caplog, monkeypatch):
    body, h, path = saved
    with caplog.at_level(logging.INFO, logger="peri_cg.files.cache"):
        assert io.load_hierarchy(tmp_path / "absent.npz", KEY, body) is None
        assert io.load_hierarchy(path, OTHER_KEY, body) is None
        assert io.load_hierarchy(path, KEY, pc.grid([0.8, 0.8], 0.1)) is None
        stored = io.FORMAT_VERSION
        monkeypatch.setattr(io, "FORMAT_VERSION", stored + 1)
        assert io.load_hierarchy(path, KEY, body) is None
    assert "no such file" in caplog.text and "another scene" in caplog.text
    assert "nodes" in caplog.text and f"format version {stored}" in caplog.text
    with pytest.raises(ValueError, match="hex"):
        io.save_hierarchy(tmp_path / "x.npz", h, "not a hash")


@pytest.mark.petsc
def test_load_rejects_truncated_and_corrupted_files(saved, caplog):
    body, h, path = saved
    data = path.read_bytes()
    bad = path.with_name("bad.npz")
    with caplog.at_level(logging.INFO, logger="peri_cg.files.cache"):
        for cut in (0, 100, len(data) // 2, len(data) - 1):
            bad.write_bytes(data[:cut])
            assert io.load_hierarchy(bad, KEY, body) is None, cut
        flipped = bytearray(data)
        flipped[len(data) // 2] ^= 0xFF
        bad.write_bytes(bytes(flipped))
        assert io.load_hierarchy(bad, KEY, body) is None
    assert "unreadable" in caplog.text


@pytest.mark.petsc
def test_checksum_catches_a_changed_array_in_a_well_formed_archive(saved, caplog):
    body, h, path = saved
    with np.load(path) as archive:
        arrays = {name: archive[name] for name in archive.files}
    arrays["level1/volumes"][3] = np.nextafter(arrays["level1/volumes"][3], np.inf)  # one ulp; old checksum
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    with caplog.at_level(logging.INFO, logger="peri_cg.files.cache"):
        assert io.load_hierarchy(path, KEY, body) is None
    assert "checksum mismatch" in caplog.text


@pytest.mark.petsc
@pytest.mark.parametrize("previous", [True, False], ids=["previous-file", "no-file"])
def test_sigkill_during_save_hierarchy(saved, tmp_path, previous):
    """Kill a save halfway through the archive: the cache is the previous one or absent, the .part unusable."""
    body, h, source = saved
    target = tmp_path / "cache" / io.HIERARCHY_FILE
    if previous:
        target.parent.mkdir()
        target.write_bytes(source.read_bytes())
    result = run_python(f"""
        import sys
        import peri_cg as pc
        from peri_cg.coarsening import Exact
        from peri_cg.files import cache as io

        body = pc.grid([1.6, 0.8], 0.1)
        h = io.load_hierarchy({str(source)!r}, {KEY!r}, body)
        h.method = Exact(schur_from="previous_level")  # a different archive from the previous one
        sys.path.insert(0, {TESTS!r})
        from dying_writer import kill_savez_after

        kill_savez_after({source.stat().st_size // 2})  # SIGKILL halfway through the archive
        io.save_hierarchy({str(target)!r}, h, {KEY!r})
    """)
    assert result.returncode == -signal.SIGKILL, result.stderr
    loaded = io.load_hierarchy(target, KEY, body)
    if previous:
        assert_same_levels(loaded, h)
    else:
        assert loaded is None and not target.exists()
    (stray,) = parts(target.parent)
    assert 0 < stray.stat().st_size <= source.stat().st_size // 2
    assert io.load_hierarchy(stray, KEY, body) is None
