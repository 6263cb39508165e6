"""The docs as a user reads them: docs/api.md's examples run as they stand and print what the page
shows, and docs/scenes.md's table of shipped scenes lists every file of data/scenes.

Each ```python block of docs/api.md is written to a file in a temporary directory and run there
with this interpreter (the examples initialize petsc4py themselves), once per session; the
```text block after it is its printed output, compared line by line (`same_output`) with two
tolerances only: the timing columns ("build s", "solve s") may take any value, and a number the
page prints below 1e-11 (a difference at round-off) need only be below 1e-11 too. The multilevel
and distributed examples also run under ``mpiexec -n 2``, launched from this (serial) test.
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

REPO = Path(__file__).resolve().parents[1]
API = REPO / "docs" / "api.md"
SCENES_MD = REPO / "docs" / "scenes.md"
MULTILEVEL = "The seed's study in a few lines"
TIMING_COLUMNS = {"build s", "solve s"}
ROUND_OFF = 1e-11
NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", API.read_text(), flags=re.M | re.S)


def documented_outputs() -> list[str | None]:
    """The ```text block after each ```python block (before the next one), None if there is none."""
    text = API.read_text()
    starts = [m.start() for m in re.finditer(r"^```python\n", text, flags=re.M)]
    outputs = []
    for k, start in enumerate(starts):
        stop = starts[k + 1] if k + 1 < len(starts) else len(text)
        found = re.search(r"^```text\n(.*?)^```$", text[start:stop], flags=re.M | re.S)
        outputs.append(found.group(1) if found else None)
    return outputs


def run_block(code: str, tmp_path: Path, launcher: list[str] = ()) -> subprocess.CompletedProcess:
    script = tmp_path / "example.py"
    script.write_text(code)
    result = subprocess.run([*launcher, sys.executable, str(script)], cwd=tmp_path, env=clean_env(),
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"exit code {result.returncode}\n{result.stdout}\n{result.stderr}"
    return result


_SERIAL: dict[int, str] = {}


def serial_output(index: int, tmp_path_factory) -> str:
    """The serial stdout of block `index` (run once per session)."""
    if index not in _SERIAL:
        _SERIAL[index] = run_block(python_blocks()[index], tmp_path_factory.mktemp(f"block{index}")).stdout
    return _SERIAL[index]


def _cells(line: str) -> list[str]:
    return re.split(r"\s{2,}", line.strip())


def same_output(documented: str, printed: str) -> list[str]:
    """The differences between a documented output and a printed one (empty: the same), line by
    line: the words exactly, the numbers exactly as printed except in a timing column of a table
    (its header names it: any value) and below 1e-11 on the page (round-off: below 1e-11 too)."""
    doc_lines, out_lines = documented.rstrip("\n").splitlines(), printed.rstrip("\n").splitlines()
    if len(doc_lines) != len(out_lines):
        return [f"{len(doc_lines)} lines documented, {len(out_lines)} printed:\n{printed}"]
    problems, timing = [], set()
    for n, (doc, out) in enumerate(zip(doc_lines, out_lines), start=1):
        if any(name in doc for name in TIMING_COLUMNS) and not NUMBER.search(doc.replace("build s", "")
                                                                                .replace("solve s", "")):
            header = _cells(doc)  # a table header: its timing columns, by position among the cells
            timing = {j for j, cell in enumerate(header) if cell in TIMING_COLUMNS}
            width = len(header)
        elif timing and len(doc.split()) != width:
            timing = set()
        doc_words, out_words = NUMBER.split(doc), NUMBER.split(out)
        doc_numbers, out_numbers = NUMBER.findall(doc), NUMBER.findall(out)
        if doc_words != out_words or len(doc_numbers) != len(out_numbers):
            problems.append(f"line {n}: documented {doc!r}, printed {out!r}")
            continue
        cells = doc.split() if timing else []
        for j, (a, b) in enumerate(zip(doc_numbers, out_numbers)):
            if timing and j < len(cells) and j in timing and cells[j] == a:
                continue
            if a == b:
                continue
            if ("e" in a.lower() or "." in a) and abs(float(a)) < ROUND_OFF and abs(float(b)) < ROUND_OFF:
                continue
            problems.append(f"line {n}: documented {a}, printed {b} in {out!r}")
    return problems


def test_api_md_has_the_examples():
    blocks = python_blocks()
    assert len(blocks) >= 4, len(blocks)
    assert sum(MULTILEVEL in block for block in blocks) == 1
    assert any('method="localized"' in block for block in blocks)
    missing = [k for k, output in enumerate(documented_outputs()) if output is None]
    assert not missing, f"python blocks {missing} of docs/api.md show no output (a ```text block after them)"


@pytest.mark.parametrize("index", range(len(python_blocks())), ids=lambda i: f"block{i}")
def test_python_block_prints_its_documented_output(index, tmp_path_factory):
    printed = serial_output(index, tmp_path_factory)
    documented = documented_outputs()[index]
    assert documented is not None
    problems = same_output(documented, printed)
    assert not problems, "docs/api.md block {} prints otherwise than documented:\n{}\nprinted:\n{}".format(
        index, "\n".join(problems), printed)


@pytest.mark.parametrize("documented, printed, same", [
    ("a 12 b\n", "a 12 b\n", True),
    ("a 12 CG iterations\n", "a 13 CG iterations\n", False),                   # a count
    ("bound 1.3e-07\n", "bound 1.2e-07\n", False),                             # a number above round-off
    ("diff 6.26e-14\n", "diff 4.80e-14\n", True),                              # round-off
    ("diff 6.26e-14\n", "diff 4.80e-10\n", False),                             # no longer round-off
    ("level  build s  nonzeros\n    1    0.185    371234\n", "level  build s  nonzeros\n    1    9.000    371234\n", True),
    ("level  build s  nonzeros\n    1    0.185    371234\n", "level  build s  nonzeros\n    1    0.185    369600\n", False),
    ("x took 0.185\n", "x took 0.186\n", False),                               # not in a timing column
    ("one line\n", "one line\nanother\n", False),
], ids=["same", "count", "bound", "round_off", "not_round_off", "timing", "nonzeros", "not_timing", "lines"])
def test_same_output(documented, printed, same):
    assert (same_output(documented, printed) == []) is same


def test_multilevel_example_runs_on_two_ranks(tmp_path):
    mpiexec = shutil.which("mpiexec")
    if mpiexec is None:
        pytest.skip("mpiexec not found")
    index = next(k for k, block in enumerate(python_blocks()) if MULTILEVEL in block)
    result = run_block(python_blocks()[index], tmp_path, [mpiexec, "--oversubscribe", "-n", "2"])
    assert result.stdout.count("Hierarchy (4 levels") == 1  # PETSc.Sys.Print: rank 0 only
    assert same_output(documented_outputs()[index], result.stdout) == []  # the same numbers, to round-off


def test_distributed_example_runs_on_two_ranks(tmp_path, tmp_path_factory):
    """The distributed example prints the same numbers serially and on 2 ranks; only the rows
    rank 0 holds differ (it holds about half of them)."""
    mpiexec = shutil.which("mpiexec")
    if mpiexec is None:
        pytest.skip("mpiexec not found")
    index = next(k for k, block in enumerate(python_blocks()) if "coarsen_distributed" in block)
    serial = serial_output(index, tmp_path_factory)
    parallel = run_block(python_blocks()[index], tmp_path, [mpiexec, "--oversubscribe", "-n", "2"]).stdout
    rows = lambda text: [int(r) for r in re.findall(r"rows (\d+) on rank 0", text)]  # noqa: E731
    drop = lambda text: re.sub(r"rows \d+ on rank 0", "", text)  # noqa: E731
    assert drop(serial) == drop(parallel)
    assert [2 * r for r in rows(parallel)] == rows(serial)


# --- docs/scenes.md ------------------------------------------------------------------------------

def shipped_scenes_table() -> list[str]:
    """The scene file names in the first column of docs/scenes.md's "Shipped scenes" table."""
    text = SCENES_MD.read_text()
    section = text[text.index("## Shipped scenes"):]
    section = section[:section.index("\n## ", 1)] if "\n## " in section[1:] else section
    return re.findall(r"^\| `([^`]+\.toml)` \|", section, flags=re.M)


def test_scenes_table_lists_every_shipped_scene():
    shipped = sorted(p.name for p in (REPO / "data" / "scenes").glob("*.toml"))
    listed = shipped_scenes_table()
    assert sorted(listed) == shipped, f"not in the table: {sorted(set(shipped) - set(listed))}; " \
                                      f"not shipped: {sorted(set(listed) - set(shipped))}"
    assert len(listed) == len(set(listed))


# --- timings: measured, dated -------------------------------------------------------------------

DURATION = re.compile(r"\b\d[\d,.]*(?:–\d[\d,.]*)? (?:s|min)\b")
MEASURED = re.compile(r"measured 20\d\d-\d\d-\d\d")


def test_readme_timings_are_measured_and_dated():
    """A paragraph of README.md that states a run's duration says when it was measured (and the
    figures come from that measurement, not an estimate): "about 15 s" undated fails."""
    readme = (REPO / "README.md").read_text()
    paragraphs = [p for p in re.split(r"\n\s*\n", readme) if not p.lstrip().startswith(("|", "```"))]
    timed = [p for p in paragraphs if DURATION.search(p)]
    assert timed, "README.md states no timing (the demo's run time belongs in the quick start)"
    undated = [p for p in timed if not MEASURED.search(p)]
    assert not undated, f"timings without a measurement date: {undated}"


def test_scene_table_timings_are_measured_or_cited():
    text = SCENES_MD.read_text()
    rows = [row for row in text[text.index("## Shipped scenes"):].splitlines() if row.startswith("| `")]
    timed = [row for row in rows if DURATION.search(row)]
    assert any("bar_pulse_dynamics" in row for row in timed)
    unsourced = [row for row in timed if not (MEASURED.search(row) or "docs/performance.md" in row
                                             or "benchmarks/" in row)]
    assert not unsourced, f"timings with no date or source: {unsourced}"
