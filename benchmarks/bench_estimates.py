"""Estimates against measurements (issue 21 section 5): every shipped scene, `check`'s estimate of
each stage's time and of the run's peak memory next to what its run took.

    .venv/bin/python benchmarks/bench_estimates.py [--scenes bar_1d block_3d ...] [--save FILE]
                                                   [--load FILE] [--write-docs]

Each scene (data/scenes/*.toml) runs as `peri-cg run` in a child process (its peak resident memory
from os.wait4's rusage, its stage seconds from its report.json); the estimates are recomputed here
from the scene alone (app/resources.py, as `check` prints them), so that `--load FILE` (the
measurements of an earlier `--save FILE`) compares new estimates without rerunning anything.
plate_localized_2d is measured as its scene's own comment suggests, with solve_levels = [0, 3]
(level 3 alone, built exact): its full run builds level 1 for about 1,000 s at 18 GB, more than
this machine's share. The load average when each scene ran is printed with its whole run: on 2
cores shared with other work the dense LAPACK solves slow by up to 10x (block_3d's level 1: 0.26 s
alone, 3.2 s at a load of 6), which no estimate from the sizes can know. Stages that took less than FLOOR seconds are listed without a ratio (their
time is Python's and PETSc's fixed cost, not the work the estimate counts); the peak memory
compares the estimate's peak (the process's baseline plus the stages held) with ru_maxrss.
`--write-docs` puts the table into docs/performance.md (section `estimates`). The machine is shared
(2 cores): the seconds move by tens of percent between runs.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
FLOOR = 0.5            # seconds: below, a stage's time is fixed costs
SCENES = ("bar_1d", "bar_pulse_dynamics", "block_3d", "composite_bar_crack", "heat_crack_2d",
          "plate_distributed_2d", "plate_hole_2d", "plate_localized_2d")
REDUCED = {"plate_localized_2d": ("solve_levels = [0, 3] (its full run: level 1 alone about 1,000 s and 18 GB)",
                                  {"outputs": {"solve_levels": [0, 3], "hierarchy_file": False}})}


def scene_dict(name: str) -> tuple[dict, str]:
    with open(REPO / "data" / "scenes" / f"{name}.toml", "rb") as f:
        scene = tomllib.load(f)
    note = ""
    if name in REDUCED:
        note, change = REDUCED[name]
        for section, values in change.items():
            scene[section].update(values)
    return scene, note


def write(scene: dict, directory: str) -> str:
    from test_bad_inputs import dumps

    path = os.path.join(directory, "scene.toml")
    Path(path).write_text(dumps(scene))
    return path


def measure(path: str, out: str) -> dict:
    """Run the scene in a child: wall seconds, peak resident bytes, the stages' seconds."""
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    child = subprocess.Popen([str(REPO / ".venv" / "bin" / "peri-cg"), "run", path, "--out", out, "--quiet"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=REPO)
    _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - t0
    err = child.stderr.read().decode()
    if status != 0:
        return {"failed": err.strip().splitlines()[-1] if err.strip() else f"status {status}"}
    with open(os.path.join(out, "report.json")) as f:
        report = json.load(f)
    return {"wall": seconds, "peak": usage.ru_maxrss * 1024.0, "load": max(load, os.getloadavg()[0]),
            "stages": {s["name"]: s["seconds"] for s in report["stages"] if s["ran"]}}


def estimate(path: str) -> tuple[list[dict], float]:
    """The estimates `check` prints, and their peak (baseline plus the memory held)."""
    from peri_cg.app import pipeline, resources
    from peri_cg.app import scene as scenes

    loaded = scenes.load(path)
    runner = pipeline.Runner(loaded, tempfile.mkdtemp())
    model = scenes.build(loaded)
    rows = resources.estimates(runner.plan, model, runner.level_sizes(model), runner.plan.coarsening.method)
    return rows, resources.peak_bytes(rows)


def grouped(rows: list[dict]) -> dict[str, float]:
    """Estimated seconds by the run's stage names (the coarsen levels together)."""
    out: dict[str, float] = {}
    for r in rows:
        name = "coarsen" if r["stage"].startswith("coarsen") else r["stage"]
        out[name] = out.get(name, 0.0) + r["seconds"]
    return out


def table(results: dict, short: bool = False) -> tuple[str, list[str]]:
    """The table and the misses of 2x; `short`: without the stages under FLOOR (the docs')."""
    from peri_cg.app import resources

    lines = ["| scene | stage | estimated s | measured s | ratio |", "|---|---|---:|---:|---:|"]
    misses = []
    for name, (rows, peak, measured, note) in results.items():
        if "failed" in measured:
            lines.append(f"| {name} | (run failed: {measured['failed']}) | | | |")
            continue
        est = grouped(rows)
        for stage, seconds in measured["stages"].items():
            if stage not in est:
                continue
            if seconds < FLOOR:
                if not short:
                    lines.append(f"| {name} | {stage} | {est[stage]:.3g} | {seconds:.3g} | (under {FLOOR} s) |")
                continue
            r = est[stage] / seconds
            lines.append(f"| {name} | {stage} | {est[stage]:.3g} | {seconds:.3g} | {r:.2f} |")
            if not 0.5 <= r <= 2.0:
                misses.append(f"{name} {stage}: {r:.2f}")
        total = resources.total_seconds(rows)
        r = total / measured["wall"]
        busy = f" (load {measured['load']:.1f} on {os.cpu_count()} cores)" if "load" in measured else ""
        lines.append(f"| {name} | **whole run**{busy} | {total:.3g} | {measured['wall']:.3g} | {r:.2f} |")
        if measured["wall"] >= FLOOR and not 0.5 <= r <= 2.0:
            misses.append(f"{name} whole run: {r:.2f}")
        r = peak / measured["peak"]
        lines.append(f"| {name} | **peak memory** | {peak / 2**20:.0f} MB | {measured['peak'] / 2**20:.0f} MB | "
                     f"{r:.2f} |")
        if not 0.5 <= r <= 2.0:
            misses.append(f"{name} peak memory: {r:.2f}")
        if note:
            lines.append(f"| {name} | (measured with {note}) | | | |")
    return "\n".join(lines), misses


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    parser.add_argument("--save", help="write the measurements to this JSON file")
    parser.add_argument("--load", help="read the measurements from this JSON file instead of running")
    parser.add_argument("--write-docs", action="store_true", help="the table into docs/performance.md")
    args = parser.parse_args()
    measured_all = json.load(open(args.load)) if args.load else {}
    results = {}
    for name in args.scenes:
        scene, note = scene_dict(name)
        with tempfile.TemporaryDirectory() as directory:
            path = write(scene, directory)
            if name not in measured_all:
                print(f"running {name} ...", file=sys.stderr, flush=True)
                measured_all[name] = measure(path, os.path.join(directory, "out"))
                if args.save:
                    with open(args.save, "w") as f:
                        json.dump(measured_all, f, indent=1)
            rows, peak = estimate(path)
        results[name] = (rows, peak, measured_all[name], note)
    command = "    .venv/bin/python benchmarks/bench_estimates.py --write-docs"

    def body(short: bool) -> str:
        text, misses = table(results, short)
        return "\n".join([f"Measured {time.strftime('%Y-%m-%d', time.gmtime())} on this machine (2 shared cores):",
                          "", command, "", text, "",
                          "Outside 2x: " + ("; ".join(misses) if misses else "none") + "."])
    print(body(False))
    if args.save:
        with open(args.save, "w") as f:
            json.dump(measured_all, f, indent=1)
    if args.write_docs:
        sys.path.insert(0, str(REPO / "benchmarks"))
        from _docs import write_section

        write_section(REPO / "docs" / "performance.md", "estimates", body(True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
