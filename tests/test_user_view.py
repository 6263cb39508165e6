"""The user's view (issue 21, section 6), as a catalogue of (input, expected outcome):

* PETSc options that no solver read are warnings in report.json, naming the nearest valid option;
* progress off a terminal is plain periodic lines (a bar on a terminal);
* --out through a symbolic link writes into its target and leaves the link; a scene name stays
  inside out/;
* route = "auto" on more ranks than nodes falls back to the replicated route with a note;
* the distributed K^0 has the serial K^0's nonzeros (the same entries, bit for bit);
* a cached rerun says it reused hierarchy.npz instead of "wrote" it.

The PETSc-option runs and the MPI runs are subprocesses (an option set in this process would stay
in its options database for the tests after it).
"""
from __future__ import annotations

import copy
import io
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from test_bad_inputs import BASE, mutate, write_scene, run_cli  # noqa: F401 (fresh_logging is autouse there)
from test_bad_inputs import fresh_logging  # noqa: F401
from test_cli import clean_env, peri_cg_command

pytestmark = pytest.mark.petsc
REPO = Path(__file__).resolve().parents[1]
MPIEXEC = shutil.which("mpiexec")
needs_mpiexec = pytest.mark.skipif(MPIEXEC is None, reason="needs mpiexec (openmpi-bin)")


def small(**changes) -> dict:
    """The base scene on one coarse level, quick to run."""
    scene = copy.deepcopy(BASE)
    scene["coarsening"]["levels"] = 1
    scene["outputs"] = {"solve_levels": [0, 1], "invariance": True, "hierarchy_file": True}
    for path, value in changes.items():
        scene = mutate(path, value)(scene)
    return scene


def run_process(args: list[str], cwd: Path, launcher: list[str] = (), timeout: float = 120):
    env = dict(clean_env(), OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    return subprocess.run([*launcher, *peri_cg_command(), *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=timeout)


# --- PETSc options no solver read -----------------------------------------------------------------

MISSPELT = ["-solve_ksp_tpye", "cg", "-solve_pc_tyep", "lu", "-log_veiw", "-stability_max_eps_nev", "3",
            "-zzz_qqq", "1"]


@pytest.fixture(scope="module")
def misspelt_run(tmp_path_factory):
    directory = tmp_path_factory.mktemp("options")
    scene = write_scene(directory, small())
    result = run_process(["run", scene, "--out", str(directory / "out"), "--quiet", *MISSPELT], directory)
    assert result.returncode == 0, result.stderr
    report = json.loads((directory / "out" / "report.json").read_text())
    return report, result.stderr


@pytest.mark.parametrize("option, words", [
    ("-solve_ksp_tpye cg", "the nearest valid option is -solve_ksp_type"),
    ("-solve_pc_tyep lu", "the nearest valid option is -solve_pc_type"),
    ("-log_veiw", "the nearest valid option is -log_view"),
    ("-stability_max_eps_nev 3", "a valid option name, but no solver of this run read it"),
    ("-zzz_qqq 1", "no valid option is near it"),
], ids=["ksp_type", "pc_type", "log_view", "valid_unused", "nothing_near"])
def test_unused_option_is_a_warning(misspelt_run, option, words):
    report, stderr = misspelt_run
    found = [w for w in report["warnings"] if w.startswith(f"PETSc option {option} was not used")]
    assert len(found) == 1 and words in found[0], report["warnings"]
    assert f"PETSc option {option} " in stderr  # and told on stderr, --quiet or not (a warning)


def test_options_that_were_read_are_not_warned_about(tmp_path):
    """Used options, and the ones PETSc reads only when it finalizes: no warning."""
    scene = write_scene(tmp_path, small())
    result = run_process(["run", scene, "--out", str(tmp_path / "out"), "--quiet", "-solve_l0_ksp_type", "preonly",
                          "-solve_l0_pc_factor_mat_solver_type", "mumps", "-options_left", "0"], tmp_path)
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["petsc_options"].get("solve_l0_ksp_type") == "preonly"  # given, so the check below can fail
    assert not [w for w in report["warnings"] if w.startswith("PETSc option")], report["warnings"]


def test_unused_options_is_petsc_s_own_list(PETSc):
    from peri_cg.app.environment import unused_options

    options = PETSc.Options()
    options.setValue("-peri_cg_user_view_probe", "7")
    try:
        assert ("peri_cg_user_view_probe", "7") in unused_options()
        assert options.getInt("peri_cg_user_view_probe") == 7
        assert "peri_cg_user_view_probe" not in dict(unused_options())  # read: no longer unused
    finally:
        options.delValue("-peri_cg_user_view_probe")


def test_known_options_come_from_petsc_help(PETSc):
    """In a fresh process, as the CLI calls it (PETSc prints an object's -help once per process, so
    inside a test session that already set up solvers the capture can be partial)."""
    program = ("import json, petsc4py; petsc4py.init([]); from petsc4py import PETSc; "
               "from peri_cg.app.environment import known_options; known = known_options(); "
               "print(json.dumps([known, PETSc.Options().hasName('help')]))")
    done = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    known, help_left = json.loads(done.stdout.strip().splitlines()[-1])
    for name in ("ksp_type", "ksp_rtol", "pc_type", "pc_factor_mat_solver_type", "mat_mumps_icntl_14", "eps_nev",
                 "st_type", "log_view"):
        assert name in known, name
    assert not help_left  # the -help it set for the capture is gone


@pytest.mark.parametrize("name, nearest", [
    ("solve_ksp_tpye", "solve_ksp_type"),
    ("solve_l1_ksp_rtoll", "solve_l1_ksp_rtol"),
    ("stability_min_eps_tpe", "stability_min_eps_type"),
    ("solve_mat_mumsp_icntl_14", "solve_mat_mumps_icntl_14"),
    ("completely_unrelated_words", None),
])
def test_nearest_option(name, nearest):
    from peri_cg.app.environment import nearest_option

    known = ["ksp_type", "ksp_rtol", "eps_type", "pc_type", "mat_mumps_icntl_14", "mat_mumps_icntl_4"]
    assert nearest_option(name, known) == nearest


def test_options_of_an_earlier_command_are_not_this_run_s(PETSc):
    from peri_cg.app.cli import options_before

    options = PETSc.Options()
    options.setValue("-peri_cg_earlier_a", "1")
    options.setValue("-peri_cg_earlier_b", "1")
    try:
        before = options_before(["-peri_cg_earlier_b", "2"])
        assert "peri_cg_earlier_a" in before and "peri_cg_earlier_b" not in before
    finally:
        options.delValue("-peri_cg_earlier_a")
        options.delValue("-peri_cg_earlier_b")


# --- progress off a terminal ----------------------------------------------------------------------

class Terminal(io.StringIO):
    def isatty(self):
        return True


@pytest.fixture
def progress_lines(caplog):
    caplog.set_level(logging.INFO, logger="peri_cg.app.progress")
    return lambda: [r.getMessage() for r in caplog.records if r.name == "peri_cg.app.progress"]


def test_progress_off_a_terminal_is_a_line_per_level(progress_lines):
    from peri_cg.app.progress import progress

    stream = io.StringIO()
    items = list(progress([0, 1, 2], "coarsen", stream=stream))
    lines = progress_lines()
    assert items == [0, 1, 2] and stream.getvalue() == ""  # no bar drawn
    assert [line.split(",")[0] for line in lines] == [f"coarsen: {k}/3 levels done" for k in (1, 2, 3)], lines
    assert "left" in lines[0] and "left" not in lines[-1]


def test_progress_heartbeat_while_a_level_runs(progress_lines):
    """A long item shows lines while it runs (every `interval` seconds), not only when it ends."""
    from peri_cg.app.progress import progress

    for m in progress([0, 1], "coarsen", interval=0.1, stream=io.StringIO()):
        if m == 1:
            time.sleep(0.45)
    running = [line for line in progress_lines() if "the next running for" in line]
    assert len(running) >= 2 and running[0].startswith("coarsen: 1/2 levels done"), progress_lines()


def test_progress_many_items_every_tenth(progress_lines):
    from peri_cg.app.progress import progress

    assert sum(progress(range(100), "sweep", unit="case", interval=60, stream=io.StringIO())) == 4950
    lines = progress_lines()
    assert len(lines) == 10 and lines[-1].startswith("sweep: 100/100 cases done"), lines


def test_progress_of_unknown_length(progress_lines):
    from peri_cg.app.progress import progress

    assert list(progress((k for k in range(3)), "spectra", stream=io.StringIO())) == [0, 1, 2]
    assert progress_lines() and progress_lines()[-1].startswith("spectra: 3 levels done"), progress_lines()


def test_progress_on_a_terminal_is_a_bar(progress_lines):
    from peri_cg.app.progress import Plain, progress

    stream = Terminal()
    bar = progress(range(3), "coarsen", stream=stream)
    assert not isinstance(bar, Plain) and list(bar) == [0, 1, 2]
    assert "peri-cg: coarsen" in stream.getvalue() and progress_lines() == []


def test_progress_on_other_ranks_is_silent(progress_lines):
    from peri_cg.app.progress import progress

    class Rank1:
        def getRank(self):
            return 1

    assert list(progress(range(3), "coarsen", Rank1(), stream=io.StringIO())) == [0, 1, 2]
    assert progress_lines() == []


def test_progress_heartbeat_stops_when_the_loop_fails(progress_lines):
    from peri_cg.app.progress import progress

    with pytest.raises(RuntimeError):
        for m in progress([0, 1, 2], "coarsen", interval=0.05, stream=io.StringIO()):
            if m == 1:
                raise RuntimeError("a failed build")
    time.sleep(0.2)
    assert not [t for t in threading.enumerate() if t.name.startswith("peri-cg progress")]


def test_a_long_stage_has_a_heartbeat(progress_lines):
    """A stage with nothing to count (dynamics, a sweep, one factorization): a line every
    `interval` seconds while it runs, and none after it ended."""
    from peri_cg.app.progress import running

    with running("stage dynamics", interval=0.1, stream=io.StringIO()):
        time.sleep(0.35)
    lines = progress_lines()
    assert len(lines) >= 2 and all(line.startswith("stage dynamics: running for ") for line in lines), lines
    time.sleep(0.25)
    assert len(progress_lines()) == len(lines)


def test_a_stage_heartbeat_is_quiet_on_a_terminal_and_under_a_progress_loop(progress_lines):
    from peri_cg.app.progress import progress, running

    with running("stage spectra", interval=0.05, stream=Terminal()):
        time.sleep(0.2)
    assert progress_lines() == []
    with running("stage coarsen", interval=0.05, stream=io.StringIO()):
        for _ in progress([0], "coarsen", interval=60, stream=io.StringIO()):
            time.sleep(0.3)
    assert not [line for line in progress_lines() if line.startswith("stage coarsen")], progress_lines()


def test_a_run_logged_to_a_file_shows_the_levels(tmp_path):
    """peri-cg run with stderr a pipe (not a terminal): plain progress lines; --quiet: none."""
    scene = write_scene(tmp_path, small())
    result = run_process(["run", scene, "--out", str(tmp_path / "a")], tmp_path)
    assert result.returncode == 0 and "peri-cg: coarsen: 2/2 levels done" in result.stderr, result.stderr
    result = run_process(["run", scene, "--out", str(tmp_path / "b"), "--quiet"], tmp_path)
    assert result.returncode == 0 and "levels done" not in result.stderr, result.stderr


# --- where the files go ---------------------------------------------------------------------------

@pytest.mark.parametrize("name, words", [
    ("../evil", "'/'"),
    ("a/b", "'/'"),
    ("..", "leading dot"),
    (".hidden", "leading dot"),
    ("back\\slash", "'\\'"),
    ("tab\there", "control character"),
    ("x" * 300, "255 bytes"),
    ("", "empty"),
    ("   ", "empty"),
], ids=["dotdot_slash", "slash", "dotdot", "hidden", "backslash", "control", "long", "empty", "blank"])
def test_scene_name_outside_out_is_refused(tmp_path, capsys, monkeypatch, name, words):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "work").mkdir()
    monkeypatch.chdir(tmp_path / "work")
    scene = write_scene(tmp_path, small(**{"scene.name": name}))
    code, err = run_cli(["run", scene], capsys)
    assert code == 2 and "scene.name" in err and words in err and "name = " in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.toml", "work"]  # nothing written outside
    assert not (tmp_path / "work" / "out").exists()


@pytest.mark.parametrize("name", ["bar-1.2", "my scene", "plaque_é", "a..b"])
def test_plain_scene_names_run(tmp_path, capsys, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    scene = write_scene(tmp_path, small(**{"scene.name": name}))
    code, err = run_cli(["check", scene], capsys)
    assert code == 0, err


def _no_strays(directory: Path) -> list[str]:
    return [p.name for p in directory.iterdir() if ".old-" in p.name or ".staging-" in p.name]


def test_out_symlink_writes_into_its_target(tmp_path, capsys):
    scene = write_scene(tmp_path, small())
    real = tmp_path / "real"
    real.mkdir()
    (real / "mine.txt").write_text("a file of the user's")
    link = tmp_path / "link"
    link.symlink_to(real)
    for _ in range(2):  # a first run and a rerun (the swap of a previous set)
        code, err = run_cli(["run", scene, "--out", str(link), "--quiet"], capsys)
        assert code == 0, err
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert (real / "report.json").is_file() and (real / "mine.txt").read_text() == "a file of the user's"
    assert _no_strays(tmp_path) == [], sorted(p.name for p in tmp_path.iterdir())


def test_out_dangling_symlink_creates_its_target(tmp_path, capsys):
    scene = write_scene(tmp_path, small())
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "made")
    code, err = run_cli(["run", scene, "--out", str(link), "--quiet"], capsys)
    assert code == 0, err
    assert link.is_symlink() and (tmp_path / "made" / "report.json").is_file() and _no_strays(tmp_path) == []


def test_out_symlink_to_a_file_is_refused(tmp_path, capsys):
    scene = write_scene(tmp_path, small())
    (tmp_path / "file").write_text("x")
    (tmp_path / "link").symlink_to(tmp_path / "file")
    code, err = run_cli(["run", scene, "--out", str(tmp_path / "link"), "--quiet"], capsys)
    assert code == 2 and "existing file" in err, err
    assert (tmp_path / "link").is_symlink() and (tmp_path / "file").read_text() == "x"


def test_out_under_a_symlinked_directory(tmp_path, capsys):
    scene = write_scene(tmp_path, small())
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    code, err = run_cli(["run", scene, "--out", str(tmp_path / "link" / "sub"), "--quiet"], capsys)
    assert code == 0, err
    assert (tmp_path / "real" / "sub" / "report.json").is_file() and _no_strays(tmp_path / "real") == []


def test_a_stale_old_link_is_removed(tmp_path, capsys):
    """A `.name.old-*` link that an earlier version left (it renamed the link aside) goes; its target stays."""
    scene = write_scene(tmp_path, small())
    (tmp_path / "real").mkdir()
    (tmp_path / "real" / "keep.txt").write_text("k")
    (tmp_path / ".out.old-1-abcd").symlink_to(tmp_path / "real")
    code, err = run_cli(["run", scene, "--out", str(tmp_path / "out"), "--quiet"], capsys)
    assert code == 0, err
    assert not os.path.lexists(tmp_path / ".out.old-1-abcd") and (tmp_path / "real" / "keep.txt").is_file()


# --- a cached rerun -------------------------------------------------------------------------------

def cli_main_out(args, capsys) -> str:
    """The closing line ("wrote ...") of a peri-cg command run in this process."""
    from peri_cg.app import cli

    code = cli.main(args)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return [line for line in captured.out.splitlines() if line.startswith("wrote ")][-1]


def test_a_cached_rerun_says_reused(tmp_path, capsys):
    scene = write_scene(tmp_path, small())
    args = ["run", scene, "--out", str(tmp_path / "out"), "--quiet"]
    first, again = cli_main_out(args, capsys), cli_main_out(args, capsys)
    assert "1 hierarchy.npz" in first.split(";")[0], first
    assert "hierarchy.npz" not in again.split(";")[0], again
    assert again.endswith("; reused hierarchy.npz (same scene content, not rewritten)"), again


def test_a_first_run_says_wrote_the_cache(tmp_path, capsys):
    scene = write_scene(tmp_path, small())
    line = cli_main_out(["run", scene, "--out", str(tmp_path / "out"), "--quiet"], capsys)
    assert "1 hierarchy.npz" in line.split(";")[0] and "reused" not in line, line


@pytest.mark.parametrize("stages, files, expected", [
    ([{"name": "hierarchy_file", "ran": False, "reason": "reused /x/hierarchy.npz (same scene content, key ab)"}],
     ["hierarchy.npz", "report.json"],
     "wrote 1 file to d: 1 report.json; reused hierarchy.npz (same scene content, not rewritten)"),
    ([{"name": "hierarchy_file", "ran": True, "reason": ""}], ["hierarchy.npz", "report.json"],
     "wrote 2 files to d: 1 report.json, 1 hierarchy.npz"),
    ([{"name": "hierarchy_file", "ran": False, "reason": "not requested by the scene's outputs"}], ["report.json"],
     "wrote 1 file to d: 1 report.json"),
    ([], ["report.json", "report.md", "a.png", "dynamics/x_0.vtu", "dynamics/x_1.vtu", "x.pvd", "h.csv"],
     "wrote 7 files to d: 1 report.json, 1 report.md, 2 .vtu, 1 .csv, 1 .png, 1 .pvd"),
])
def test_closing_line(stages, files, expected):
    from peri_cg.app.cli import closing_line

    assert closing_line({"stages": stages, "files": files}, "d") == expected


# --- route = "auto" on more ranks than nodes --------------------------------------------------------

TINY = {
    "scene": {"name": "tiny", "dimension": 1},
    "body": {"kind": "grid", "extent": [0.02], "spacing": 0.01, "area": 1e-4},
    "horizon": {"factor": 3.015},
    "material": [{"name": "steel", "law": "bond_based", "youngs_modulus": 2e11, "density": 7800.0}],
    "region": [{"name": "left", "box": [[0.0], [0.005]]}, {"name": "right", "box": [[0.015], [0.02]]}],
    "boundary": [{"region": "left", "displacement": [0.0]}, {"region": "right", "force": [1000.0]}],
    "coarsening": {"levels": 0},
    "outputs": {"solve_levels": [0]},
}


@needs_mpiexec
@pytest.mark.parametrize("route, code, words", [
    ("auto", 0, "route = 'auto' fell back"),
    ("distributed", 2, "parallel.route"),
])
def test_more_ranks_than_nodes(tmp_path, route, code, words):
    scene = write_scene(tmp_path, dict(copy.deepcopy(TINY), parallel={"route": route}))
    result = run_process(["run", scene, "--out", str(tmp_path / "out"), "--quiet"], tmp_path,
                         [MPIEXEC, "--oversubscribe", "-n", "3"])
    assert result.returncode == code, result.stderr
    if code == 0:
        report = json.loads((tmp_path / "out" / "report.json").read_text())
        assert report["parallel"]["route"] == "replicated" and report["model"]["nodes"] == 2
        assert any(words in note for note in report["notes"]), report["notes"]
        assert report["levels"][0]["end_forces"]["right"] == pytest.approx([1000.0], rel=1e-9)
    else:
        assert words in result.stderr and "at most 2 ranks" in result.stderr, result.stderr


@needs_mpiexec
def test_no_coarse_level_runs_distributed_with_any_method(tmp_path):
    """levels = 0: the scene's method never runs, so the distributed route takes it (it refused 'exact')."""
    scene = write_scene(tmp_path, copy.deepcopy(TINY))
    result = run_process(["run", scene, "--out", str(tmp_path / "out"), "--quiet"], tmp_path,
                         [MPIEXEC, "--oversubscribe", "-n", "2"])
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["parallel"]["route"] == "distributed" and report["parallel"]["rows_per_rank"] == [1, 1]


# --- the distributed K^0's nonzeros ---------------------------------------------------------------

BLOCK = {
    "scene": {"name": "block", "dimension": 3},
    "body": {"kind": "grid", "extent": [0.48, 0.24, 0.24], "spacing": 0.04},
    "horizon": {"factor": 2.015},
    "material": [{"name": "rock", "law": "lps", "youngs_modulus": 5.0e10, "poisson_ratio": 0.3, "density": 2600.0}],
    "crack": [{"polygon": [[0.24, 0.0, 0.04], [0.24, 0.12, 0.04], [0.24, 0.12, 0.2], [0.24, 0.0, 0.2]]}],
    "region": [{"name": "a", "box": [[0.0, 0.0, 0.0], [0.08, 0.24, 0.24]]},
               {"name": "b", "box": [[0.40, 0.0, 0.0], [0.48, 0.24, 0.24]]}],
    "boundary": [{"region": "a", "displacement": [0.0, 0.0, 0.0]},
                 {"region": "b", "displacement": [-1.0e-4, "free", "free"]}],
    "coarsening": {"levels": 0},
    "outputs": {"solve_levels": [0]},
}


class FakeRank:
    def __init__(self, rank, size):
        self.rank, self.size = rank, size

    def getRank(self):
        return self.rank

    def getSize(self):
        return self.size


@pytest.mark.parametrize("size", [2, 3])
def test_owned_rows_are_the_serial_rows_bit_for_bit(size):
    """Each rank's rows of K^0, assembled from its local model, are the serial K^0's rows: the same
    stored entries (no round-off entry where the serial sum cancels) and the same values."""
    from peri_cg.app import scene as scenes
    from peri_cg.model import partition
    from peri_cg.model.assembly import stiffness

    model = scenes.build(scenes.parse(copy.deepcopy(BLOCK)))
    K = stiffness(model.body, model.bonds, model.materials, model.mixing)
    disc = model.discretization()
    for rank in range(size):
        local = partition.local_model(model.body, model.horizon, FakeRank(rank, size), disc.stencil(), model.cracks)
        body, bonds, nodes, first = partition.in_global_order(local)
        rows = stiffness(body, bonds, model.materials, model.mixing, rows=(first, first + local.n_owned))
        dofs = 3 * nodes[rows.indices // 3] + rows.indices % 3
        lo = 3 * int(local.nodes[0])
        serial = K[lo:lo + rows.shape[0]]
        assert np.array_equal(np.diff(rows.indptr), np.diff(serial.indptr))
        order = np.concatenate([np.argsort(dofs[a:b]) + a for a, b in zip(rows.indptr[:-1], rows.indptr[1:])])
        assert np.array_equal(dofs[order], serial.indices) and np.array_equal(rows.data[order], serial.data)


@pytest.mark.mpi
def test_distributed_nonzeros_are_the_serial_count(PETSc):
    from peri_cg.app import scene as scenes
    from peri_cg.model import partition
    from peri_cg.model.assembly import stiffness

    comm = PETSc.COMM_WORLD
    model = scenes.build(scenes.parse(copy.deepcopy(BLOCK)))
    K = stiffness(model.body, model.bonds, model.materials, model.mixing)
    disc = model.discretization()
    A = partition.distributed_stiffness(disc.local(comm, disc.stencil()), model.body.n_nodes, model.materials, comm)
    try:
        assert int(A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"]) == K.nnz
    finally:
        A.destroy()


def test_auto_falls_back_in_process():
    """The stage itself (a fake communicator of 200 ranks on the 2-node bar): the replicated route,
    the model rebuilt with its bonds, and the note; no error."""
    from peri_cg.app import scene as scenes
    from peri_cg.app.plan import make_plan
    from peri_cg.app.stages import Context
    from peri_cg.app.stages import distributed as route

    class ManyRanks:
        def getSize(self):
            return 200

        def getRank(self):
            return 0

    scene = scenes.parse(copy.deepcopy(TINY))
    plan = make_plan(scene, ranks=200)
    assert plan.route == "distributed"  # the plan cannot know the body's size: the model stage decides
    context = Context(scene, plan, ManyRanks())
    context.model = scenes.build(scene, bonds=False)
    route.run_model(context)
    assert plan.route == "replicated" and context.model.bonds is not None and context.n_bonds == 1
    assert context.notes == [plan.route_note] and "200 ranks" in plan.route_note and "2 node(s)" in plan.route_note
