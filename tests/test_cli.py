"""The peri-cg command line, run as a user runs it: in a fresh process (and under mpiexec)."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import peri_cg
from peri_cg.app.cli import is_petsc_option, split_argv

REPO = Path(__file__).resolve().parents[1]


def clean_env() -> dict:
    """The environment without MPI launcher variables this pytest process may carry.

    If PETSc was initialized in this process (other tests do), Open MPI's singleton start may have
    left OMPI_/PMIX_ variables that would make a child think it belongs to this job.
    """
    from peri_cg.studies.agreement import child_env

    return child_env()


def peri_cg_command() -> list[str]:
    """The installed console script next to this interpreter, else ``python -m peri_cg``."""
    script = Path(sys.executable).parent / "peri-cg"
    return [str(script)] if script.exists() else [sys.executable, "-m", "peri_cg"]


def run(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=REPO, env=clean_env())


def table(stdout: str) -> dict[str, list[str]]:
    """``name  value`` lines of ``peri-cg info`` as name -> values (BLAS may appear twice)."""
    rows: dict[str, list[str]] = {}
    for line in stdout.splitlines():
        name, _, value = line.partition("  ")
        if value:
            rows.setdefault(name.strip(), []).append(value.strip())
    return rows


# --- argument splitting (pure Python, no PETSc) ------------------------------------------------

@pytest.mark.parametrize("argv, own, petsc", [
    (["info"], ["info"], []),
    (["info", "-log_view"], ["info"], ["-log_view"]),
    (["info", "--json", "-ksp_type", "cg", "-pc_type", "gamg"], ["info", "--json"],
     ["-ksp_type", "cg", "-pc_type", "gamg"]),
    (["info", "-help"], ["info"], ["-help"]),                      # PETSc's -help, not argparse's -h
    (["info", "-h"], ["info", "-h"], []),                          # one-letter options stay with peri-cg
    (["run", "--shift", "-1.5", "-log_view"], ["run", "--shift", "-1.5"], ["-log_view"]),
    (["info", "--", "-options_file", "x.opts"], ["info"], ["-options_file", "x.opts"]),
])
def test_split_argv(argv, own, petsc):
    assert split_argv(argv) == (own, petsc)


def test_is_petsc_option():
    assert is_petsc_option("-ksp_type") and is_petsc_option("-log_view") and is_petsc_option("-_x")
    for token in ("-h", "--json", "-1", "-1.5e3", "info", "-", "--"):
        assert not is_petsc_option(token), token


# --- the commands, in fresh processes -------------------------------------------------------------

@pytest.mark.petsc
def test_info_console_script():
    result = run(peri_cg_command() + ["info"])
    assert result.returncode == 0, result.stderr
    rows = table(result.stdout)
    assert re.fullmatch(r"3\.18(\.\d+)?", rows["PETSc"][0]), result.stdout
    assert rows["SLEPc"][0].startswith("3.18"), result.stdout
    assert rows["MUMPS"] == ["yes"], result.stdout
    assert rows["peri_cg"] == [peri_cg.__version__]
    assert rows["ranks"] == ["1"]
    for name in ("petsc4py", "slepc4py", "numpy", "scipy", "mpi4py", "MPI", "PETSC_DIR", "SLEPC_DIR",
                 "SuperLU_dist", "hypre", "BLAS"):
        assert name in rows, f"{name} missing from:\n{result.stdout}"
    assert int(rows["numpy"][0].split(".")[0]) < 2
    assert Path(rows["PETSC_DIR"][0]).is_dir() and Path(rows["SLEPC_DIR"][0]).is_dir()


@pytest.mark.petsc
def test_info_json_via_python_m():
    result = run([sys.executable, "-m", "peri_cg", "info", "--json"])
    assert result.returncode == 0, result.stderr
    env = json.loads(result.stdout)
    assert env["PETSc"].startswith("3.18.") and env["petsc4py"].startswith("3.18")
    assert env["external"]["MUMPS"] is True
    assert env["ranks"] == 1 and "\x00" not in env["MPI"]
    assert env["blas"], "threadpoolctl found no BLAS at all"


@pytest.mark.petsc
def test_petsc_options_reach_the_options_database():
    result = run(peri_cg_command() + ["info", "-options_view", "-peri_cg_test_flag", "7"])
    assert result.returncode == 0, result.stderr
    assert "-peri_cg_test_flag 7" in result.stdout, result.stdout


def test_help_and_usage_errors_need_no_petsc():
    result = run(peri_cg_command() + ["--help"])
    assert result.returncode == 0 and "info" in result.stdout, result.stderr
    result = run(peri_cg_command())
    assert result.returncode == 2 and "COMMAND" in result.stderr
    result = run(peri_cg_command() + ["no-such-command"])
    assert result.returncode == 2 and "invalid choice" in result.stderr


def test_import_does_not_initialize_petsc():
    code = ("import sys, importlib, pkgutil, peri_cg; "
            "[importlib.import_module(m.name) for m in pkgutil.walk_packages(peri_cg.__path__, 'peri_cg.')]; "
            "assert 'petsc4py.PETSc' not in sys.modules, 'importing peri_cg initialized PETSc'; "
            "assert 'slepc4py.SLEPc' not in sys.modules, 'importing peri_cg initialized SLEPc'; "
            "print('clean')")
    result = run([sys.executable, "-c", code])
    assert result.returncode == 0 and result.stdout.strip() == "clean", result.stderr


@pytest.mark.petsc
@pytest.mark.skipif(shutil.which("mpiexec") is None, reason="needs mpiexec (openmpi-bin)")
def test_info_under_mpiexec_prints_once_on_rank_0():
    result = run(["mpiexec", "--oversubscribe", "-n", "2"] + peri_cg_command() + ["info"])
    assert result.returncode == 0, result.stderr
    rows = table(result.stdout)
    assert rows["ranks"] == ["2"], result.stdout
    assert len(rows["PETSc"]) == 1, "info must print on rank 0 only"
