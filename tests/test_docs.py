"""The examples of docs/api.md run as they stand: every ```python block in a fresh process.

Each block is written to a file in a temporary directory and run there with this interpreter
(the examples initialize petsc4py themselves); the multilevel example also runs under
``mpiexec -n 2``, launched from this (serial) test.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from test_cli import clean_env

pytestmark = pytest.mark.petsc

API = Path(__file__).resolve().parents[1] / "docs" / "api.md"
MULTILEVEL = "The seed's study in a few lines"


def python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", API.read_text(), flags=re.M | re.S)


def run_block(code: str, tmp_path: Path, launcher: list[str] = ()) -> subprocess.CompletedProcess:
    script = tmp_path / "example.py"
    script.write_text(code)
    result = subprocess.run([*launcher, sys.executable, str(script)], cwd=tmp_path, env=clean_env(),
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"exit code {result.returncode}\n{result.stdout}\n{result.stderr}"
    return result


def test_api_md_has_the_examples():
    blocks = python_blocks()
    assert len(blocks) >= 4, len(blocks)
    assert sum(MULTILEVEL in block for block in blocks) == 1
    assert any('method="localized"' in block for block in blocks)


@pytest.mark.parametrize("index", range(len(python_blocks())), ids=lambda i: f"block{i}")
def test_python_block_runs(index, tmp_path):
    run_block(python_blocks()[index], tmp_path)


def test_multilevel_example_runs_on_two_ranks(tmp_path):
    mpiexec = shutil.which("mpiexec")
    if mpiexec is None:
        pytest.skip("mpiexec not found")
    code = next(block for block in python_blocks() if MULTILEVEL in block)
    result = run_block(code, tmp_path, [mpiexec, "--oversubscribe", "-n", "2"])
    assert result.stdout.count("Hierarchy (4 levels") == 1  # PETSc.Sys.Print: rank 0 only
    assert "null dim 3 (rigid: True)" in result.stdout


def test_distributed_example_runs_on_two_ranks(tmp_path):
    """The distributed example prints the same numbers serially and on 2 ranks; only the rows
    rank 0 holds differ (it holds about half of them)."""
    mpiexec = shutil.which("mpiexec")
    if mpiexec is None:
        pytest.skip("mpiexec not found")
    code = next(block for block in python_blocks() if "coarsen_distributed" in block)
    serial = run_block(code, tmp_path).stdout
    parallel = run_block(code, tmp_path, [mpiexec, "--oversubscribe", "-n", "2"]).stdout
    rows = lambda text: [int(r) for r in re.findall(r"rows (\d+) on rank 0", text)]  # noqa: E731
    drop = lambda text: re.sub(r"rows \d+ on rank 0", "", text)  # noqa: E731
    assert drop(serial) == drop(parallel)
    assert [2 * r for r in rows(parallel)] == rows(serial)
