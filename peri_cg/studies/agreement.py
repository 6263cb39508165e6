"""Serial = parallel: compare two ``report.json`` files of the same scene, number by number.

`compare(a, b, tolerance)` flattens both reports to ``path -> leaf`` (``levels[2].end_forces.left[0]``)
and checks every number of one against the same path in the other:

    |a - b| <= tolerance * max(|a|, |b|, scale)

with ``scale`` chosen per *family* of quantities (`family`, `scale`):

* a number that should be zero is compared against the largest magnitude of its family on the
  same level, found in either report: the end forces of every region and component of a level form
  one family (a transverse reaction of 1e-9 N next to an axial 1e5 N is round-off of the 1e5); the
  eigenvalues of a level (``smallest``, ``lambda_max``, the constrained extremes, ``rigid_energy``,
  the Rayleigh quotient of the rigid motions) form one (a nullspace eigenvalue of 1e-8 next to
  lambda_max 1e10 is round-off of the 1e10: by Weyl's theorem a symmetric eigenvalue's absolute
  error is eps * ||K||, whatever its size), and so do the two unit-diagonal-scaled extremes;
* a dimensionless *relative* error (``max_rel_displacement_diff``, ``rel_end_force_diff``,
  ``error_bound``, ``rigid_residual``, ``symmetry_error``, the dynamics' ``error_*``/``energy_*``,
  ...) has scale 1: such a number is itself round-off of a ratio x/y, so two runs whose x and y
  agree to 1e-12 relative give errors that agree to about 1e-12 *absolute*, not relative (3.3e-12
  against 4.0e-12 is agreement);
* every other number (displacements, sizes, time steps, condition numbers, ...) is compared
  relatively to itself; the components of a vector (a list of numbers) share the largest one as
  scale, so a zero component compares against its siblings. Nothing is grouped across levels or
  rows: a condition number of 1.2e5 on level 1 is not judged against level 0's 4.9e5.

Not compared (`EXCLUDE`): timings (``*seconds*``) and the break-even loads they give, the
factorizations' entry counts (MUMPS's fill depends on the rank count), memory (``bytes``, ``memory_bytes``),
estimates, versions and paths, rank counts, the PETSc options, the free-text notes (they quote
measured round-off to two digits) and cache flags. Strings and booleans that are not excluded
must be equal (they are reported as mismatches, not counted as numbers); a path present in one
report only is a mismatch too.

`run_scene(scene, out, ranks)` runs ``python -m peri_cg run`` once (``mpiexec -n ranks`` when
ranks > 1) and returns the report and the wall time. This module imports no PETSc.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

TOLERANCE = 1e-12

# Paths (regular expressions, searched in the flattened path) that legitimately differ between runs.
EXCLUDE = [
    r"^versions\b", r"^source$", r"^ranks$", r"^petsc_options\b", r"^stages\[\d+\]\.seconds$",
    r"^estimates\b", r"seconds", r"bytes", r"^notes\b", r"reused_from_cache", r"^files\b",
    r"break_even_loads", r"factor_entries",
    r"(^|\.)date\b", r"(^|\.)time_stamp\b", r"(^|\.)path\b", r"(^|\.)dir\b", r"^parallel\b",
]
_EXCLUDE = [re.compile(p) for p in EXCLUDE]

# Dimensionless relative errors (leaf names): scale 1, see the module docstring.
RELATIVE = {
    "max_rel_displacement_diff", "rel_end_force_diff", "max_rel_end_force_diff", "error_bound", "force_bound",
    "rigid_residual", "symmetry_error", "error_short", "error_long", "energy_drift", "energy_loss",
}

# Families grouped across names, within one level (after a trailing list index became [*]).
_FAMILIES = [
    (re.compile(r"^(levels\[\d+\])\.end_forces\.[^.]+\[\*\]$"), r"\1.end_forces.*[*]"),
    (re.compile(r"^(levels\[\d+\])\.stability\.(smallest\[\*\]|lambda_max|lambda_min_constrained|"
                r"lambda_max_constrained|rigid_energy)$"), r"\1.stability.eigenvalues"),
    (re.compile(r"^(levels\[\d+\])\.stability\.lambda_(min|max)_scaled$"), r"\1.stability.scaled_eigenvalues"),
]


def flatten(obj, prefix: str = "") -> dict:
    """``{path: leaf}`` of a JSON value; paths like ``levels[2].end_forces.left[0]``."""
    out = {}
    if isinstance(obj, dict):
        for key, value in obj.items():
            out.update(flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    elif isinstance(obj, list):
        for i, value in enumerate(obj):
            out.update(flatten(value, f"{prefix}[{i}]"))
        if not obj:
            out[prefix] = []
    else:
        out[prefix] = obj
    return out


def excluded(path: str) -> bool:
    return any(p.search(path) for p in _EXCLUDE)


def family(path: str) -> str:
    """The family of a path: the components of a vector (a trailing list index) together, then the
    groupings of `_FAMILIES`; a scalar (``levels[1].stability.condition_constrained``) is its own."""
    generic = re.sub(r"\[\d+\]$", "[*]", path)
    for pattern, name in _FAMILIES:
        if pattern.match(generic):
            return pattern.sub(name, generic)
    return generic


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def leaf_name(path: str) -> str:
    return re.sub(r"\[\d+\]", "", path).rsplit(".", 1)[-1]


@dataclasses.dataclass
class Agreement:
    """The outcome of `compare`."""

    compared: int = 0              # numbers compared
    worst: float = 0.0             # largest |a - b| / max(|a|, |b|, scale)
    worst_key: str = ""
    worst_values: tuple = (None, None)
    tolerance: float = TOLERANCE
    failures: list = dataclasses.field(default_factory=list)    # (path, a, b, relative difference)
    mismatches: list = dataclasses.field(default_factory=list)  # (path, a, b): strings, booleans, missing

    @property
    def passed(self) -> bool:
        return not self.failures and not self.mismatches

    def summary(self) -> str:
        lines = [f"{self.compared} numbers, largest relative difference {self.worst:.2e} at {self.worst_key or '-'}"]
        lines += [f"  FAIL {p}: {a!r} vs {b!r} (relative {r:.2e})" for p, a, b, r in self.failures]
        lines += [f"  MISMATCH {p}: {a!r} vs {b!r}" for p, a, b in self.mismatches]
        return "\n".join(lines)


def relative_difference(a: float, b: float, scale: float) -> float:
    """|a - b| / max(|a|, |b|, scale); 0 when both are 0 (or equal), inf for a NaN on one side only."""
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    if math.isnan(a) or math.isnan(b) or math.isinf(a) or math.isinf(b):
        return math.inf
    return abs(a - b) / max(abs(a), abs(b), scale)


def scales(flat_a: dict, flat_b: dict) -> dict:
    """{family: largest finite magnitude of that family in either report}."""
    out: dict = {}
    for flat in (flat_a, flat_b):
        for path, value in flat.items():
            if is_number(value) and math.isfinite(value) and not excluded(path):
                fam = family(path)
                out[fam] = max(out.get(fam, 0.0), abs(float(value)))
    return out


def scale(path: str, family_scales: dict) -> float:
    if leaf_name(path) in RELATIVE:
        return 1.0
    return family_scales.get(family(path), 0.0)


def compare(a: dict, b: dict, tolerance: float = TOLERANCE) -> Agreement:
    """Compare two reports (dicts as read from report.json); see the module docstring."""
    flat_a, flat_b = flatten(a), flatten(b)
    family_scales = scales(flat_a, flat_b)
    result = Agreement(tolerance=tolerance)
    for path in sorted(set(flat_a) | set(flat_b)):
        if excluded(path):
            continue
        if path not in flat_a or path not in flat_b:
            result.mismatches.append((path, flat_a.get(path, "<missing>"), flat_b.get(path, "<missing>")))
            continue
        x, y = flat_a[path], flat_b[path]
        if is_number(x) and is_number(y):
            rel = relative_difference(float(x), float(y), scale(path, family_scales))
            result.compared += 1
            if rel > result.worst or not result.worst_key:
                result.worst, result.worst_key, result.worst_values = rel, path, (x, y)
            if not rel <= tolerance:
                result.failures.append((path, x, y, rel))
        elif x != y:
            result.mismatches.append((path, x, y))
    return result


# --- running a scene -------------------------------------------------------------------------

def mpiexec() -> str | None:
    """The mpiexec on PATH, or None."""
    return shutil.which("mpiexec")


def command(scene, out, ranks: int = 1, python: str | None = None, oversubscribe: bool = True) -> list:
    python = python or sys.executable
    cmd = [python, "-m", "peri_cg", "run", str(scene), "--out", str(out), "--quiet"]
    if ranks > 1:
        launcher = mpiexec()
        if launcher is None:
            raise FileNotFoundError("mpiexec is not on PATH")
        cmd = [launcher] + (["--oversubscribe"] if oversubscribe else []) + ["-n", str(ranks)] + cmd
    return cmd


def child_env() -> dict:
    """The environment for a child process that may itself run mpiexec: this process's without
    MPI launcher variables (a process that initialized PETSc may carry Open MPI singleton variables
    that would make the child join its job), plus OMPI_ALLOW_RUN_AS_ROOT(_CONFIRM), which Open MPI
    needs as root (CI runs as root)."""
    env = {key: value for key, value in os.environ.items()
           if not key.startswith(("OMPI_", "PMIX_", "PMI_", "ORTE_", "OPAL_", "HYDRA_"))}
    env.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    return env


def run_scene(scene, out, ranks: int = 1, python: str | None = None, timeout: float | None = None):
    """Run one scene (``ranks`` > 1: under mpiexec) in a `child_env`; returns (report dict, wall
    seconds). Raises RuntimeError with the tail of the output when the run fails."""
    cmd = command(scene, out, ranks, python)
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=child_env(), capture_output=True, text=True, timeout=timeout)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{tail}")
    with open(Path(out) / "report.json") as handle:
        return json.load(handle), seconds
