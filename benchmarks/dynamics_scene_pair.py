"""Where coarse dynamics pays and where it cannot (issue 22 item 5): the scene pair plate_pulse_smooth /
plate_pulse_sharp.

    .venv/bin/python benchmarks/dynamics_scene_pair.py [--out DIR] [--level2] [--large] [--no-run] [--no-write] [PETSc options]

Runs `peri-cg run` on data/scenes/plate_pulse_smooth.toml and data/scenes/plate_pulse_sharp.toml (the
same cracked 2D plate, 141 x 141 nodes, 39,762 DOFs, exact method, 3 levels; a smooth and a sharp
Gaussian force pulse), each into DIR/<scene> (default out/), and collects the rows of each report.json:
model, level, dt, steps, set-up seconds, seconds per simulated time, cost per simulated time relative
to level 0, memory, errors over the short and the long window. For each scene and level it states
the case (peri_cg.dynamics.cutoff: the load's 99 % spectral frequency against the level's lowest
fixed-interface frequency sqrt(lambda_min(K_ff, M_f)), computed from the scene's model and
hierarchy, without the dynamics stage). Writes the figure DIR/dynamics_scene_pair.png (error over the
long window against cost per simulated time, every model and level, both scenes) and the tables to
docs/dynamics.md between the markers dynamics-scene-pair (unless --no-write). --level2 also runs
plate_pulse_smooth with its models on level 2 (a copy written to DIR; Craig-Bampton 128 left out), whose
exact static modes T = -K_ff^-1 K_fc (2,828 columns) take several minutes. --large also runs
plate_pulse_smooth_160k (the size of issue 22's targets: 160,178 DOFs, Guyan lumped on levels 2-4, no
dense T). --no-run reuses the
report.json files and run times (DIR/dynamics_scene_pair.json) of an earlier run in DIR (and runs
what it lacks of --large).
"""
from __future__ import annotations

import sys

import petsc4py

petsc4py.init(sys.argv)

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import pathlib  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402

import numpy as np  # noqa: E402

from _docs import write_section  # noqa: E402  (benchmarks/_docs.py)
from _scenes import context_before  # noqa: E402  (benchmarks/_scenes.py)

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "dynamics.md"
COMMAND = ".venv/bin/python benchmarks/dynamics_scene_pair.py"
SCENES = ("plate_pulse_smooth", "plate_pulse_sharp")
LARGE = "plate_pulse_smooth_160k"      # the size issue 22's targets name (--large)
TARGETS = ((3, 1e-2, 20.0), (2, 1e-3, 5.0))     # (level, error, cost saving) of issue 22


def scene_path(name: str) -> pathlib.Path:
    """A shipped scene (data/scenes), or the large one, a benchmark's input (benchmarks/scenes: its
    `check` needs about 10 GB, more than a test machine may have)."""
    return ROOT / ("benchmarks" if name == LARGE else "data") / "scenes" / f"{name}.toml"


def run_scene(name: str, out: str) -> float:
    """`peri-cg run` of the shipped scene into out/name; its wall seconds."""
    t0 = time.perf_counter()
    subprocess.run([str(ROOT / ".venv" / "bin" / "peri-cg"), "run", str(scene_path(name)),
                    "--out", os.path.join(out, name)], check=True, cwd=ROOT)
    return time.perf_counter() - t0


def cases(path, times: np.ndarray) -> list:
    """The cutoff.Case of each coarse level of the scene at `path` over the run's `times`: the model,
    assembly and hierarchy stages only (no dynamics), the floating block's K_ff and M_f on level 0's
    free DOFs."""
    from peri_cg.app import scene
    from peri_cg.app.stages import dynamics as stage
    from peri_cg.app.stages.dynamics_files import level0_dofs
    from peri_cg.dynamics import cutoff

    with tempfile.TemporaryDirectory() as out:
        context = context_before(scene.load(str(path)), "dynamics", out)
        system, free, load = stage.level0_system(context)
        hierarchy, found = context.hierarchy, []
        levels = sorted({m for spec in context.plan.dynamics["models"] for m in spec["levels"]})
        for m in levels:
            floating = np.flatnonzero(~np.isin(free, level0_dofs(hierarchy[m])))
            K = system.K.tocsr()
            block = types.SimpleNamespace(floating=floating, K_ff=K[floating][:, floating],
                                          M_f=system.M[floating])
            found.append(cutoff.classify(load.function, times, block, m))
        hierarchy.close()
    return found


def label(row: dict) -> str:
    """The model as the scene names it (report.json's `model` and `knob`), without its level."""
    name = row.get("model") or row["method"]
    knob = str(row.get("knob", row.get("parameter", "-")))
    knob = knob[3:] if knob.startswith("-, ") else knob
    return name if knob in ("-", "None", "") else f"{name} ({knob})"


def table(rows: list[dict]) -> str:
    lines = ["| model | level | dt (s) | steps | set-up s | s per simulated s | cost vs level 0 | memory MB | "
             "error short | error long |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        shared = f" (+ {r['shared_setup_seconds']:.1f} shared)" if r.get("shared_setup_seconds") else ""
        lines.append(f"| {label(r)} | {r['level']} | {r['dt']:.3g} | {r['steps']} | {r['setup_seconds']:.2f}{shared} | "
                     f"{r['seconds_per_time']:.3g} | {r['cost_ratio']:.3g} | {r['memory_bytes'] / 1e6:.1f} | "
                     f"{fmt(r['error_short'])} | {fmt(r['error_long'])} |")
    return "\n".join(lines)


def fmt(x) -> str:
    return "-" if x is None else f"{x:.2e}"


def verdicts(rows: list[dict]) -> list[str]:
    """Issue 22's targets on these rows, met or missed, with the numbers: the cheapest model within
    the error and the most accurate one within the cost."""
    out = []
    for level, error, saving in TARGETS:
        level_rows = [r for r in rows if r["level"] == level and r["error_long"] is not None]
        if not level_rows:
            continue
        target = f"level {level}, error <= {error:g} at >= {saving:g}x less cost per simulated time"
        both = [r for r in level_rows if r["error_long"] <= error and r["cost_ratio"] <= 1.0 / saving]
        if both:
            best = min(both, key=lambda r: r["cost_ratio"])
            out.append(f"{target}: **met** by {label(best)} ({best['error_long']:.2e}, {1 / best['cost_ratio']:.0f}x less)")
            continue
        said = [closest(level_rows, "error_long", error, "error", "cost_ratio"),
                closest(level_rows, "cost_ratio", 1.0 / saving, "cost", "error_long")]
        out.append(f"{target}: **missed** ({'; '.join(said)})")
    return out


def closest(rows: list[dict], key: str, bound: float, what: str, other: str) -> str:
    """Of the rows with `key` <= bound, the best by `other`; without any, the best by `key`."""
    within = [r for r in rows if r[key] <= bound]
    r = min(within or rows, key=lambda r: r[other] if within else r[key])
    ratio = r["cost_ratio"]
    cost = f"{1 / ratio:.1f}x less cost" if ratio <= 1 else f"{ratio:.1f}x level 0's cost (more)"
    numbers = f"{r['error_long']:.2e} at {cost}"
    if within:
        best = "cheapest" if other == "cost_ratio" else "most accurate"
        return f"the {best} within the {what}, {label(r)}, has {numbers}"
    return f"no model is within the {what}: the closest, {label(r)}, has {numbers}"


def level2_variant(out: str) -> str:
    """plate_pulse_smooth with its models on level 2 instead of 3 (Craig-Bampton 128 left out), run into
    out/plate_pulse_smooth_level2: its report.json."""
    text = (ROOT / "data" / "scenes" / "plate_pulse_smooth.toml").read_text()
    cut = text.index('[[dynamics.model]]\napproximation = "craig_bampton"\nparameter = 128')
    text = text[:cut] + text[text.index("[outputs]"):]
    text = text.replace("levels = [3]", "levels = [2]").replace('"plate_pulse_smooth"', '"plate_pulse_smooth_level2"')
    path = pathlib.Path(out) / "plate_pulse_smooth_level2.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    name = "plate_pulse_smooth_level2"
    t0 = time.perf_counter()
    subprocess.run([str(ROOT / ".venv" / "bin" / "peri-cg"), "run", str(path), "--out", os.path.join(out, name)],
                   check=True, cwd=ROOT)
    print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
    return os.path.join(out, name, "report.json")


def figure(reports: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12.0, 4.6), dpi=110, sharey=True)
    names = []
    for rows in reports.values():
        names += [label(r) for r in rows[1:] if label(r) not in names]
    colours = {n: plt.cm.tab10(j % 10) for j, n in enumerate(names)}
    markers = {1: "s", 2: "o", 3: "^"}
    for ax, (scene_name, rows) in zip(axes, reports.items()):
        for r in rows[1:]:
            if r["error_long"] is None:
                continue
            ax.loglog(r["cost_ratio"], max(r["error_long"], 1e-16), markers.get(r["level"], "x"), color=colours[label(r)],
                      markersize=7, label=f"{label(r)}, level {r['level']}")
        ax.axvline(1.0, color="0.6", lw=0.8)
        ax.axhline(TARGETS[0][1], color="0.6", lw=0.8, ls="--")     # level 3's target: below and left of both
        ax.axvline(1.0 / TARGETS[0][2], color="0.6", lw=0.8, ls="--")
        ax.text(1.0, ax.get_ylim()[0], " level 0", color="0.4", fontsize=7, va="bottom")
        ax.set_xlabel("cost per simulated time [x level 0's]")
        ax.set_title(scene_name)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("trajectory error, long window [-]")
    handles, texts = axes[0].get_legend_handles_labels()
    more = [(h, t) for h, t in zip(*axes[1].get_legend_handles_labels()) if t not in texts]
    fig.legend(handles + [h for h, _ in more], texts + [t for _, t in more], fontsize=7, loc="center left",
               bbox_to_anchor=(0.74, 0.5))
    fig.tight_layout(rect=(0, 0, 0.74, 1))
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def arguments():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for flag, what in (("--no-run", "reuse DIR/<scene>/report.json and DIR/dynamics_scene_pair.json"),
                       ("--no-write", "leave docs/dynamics.md"),
                       ("--level2", "also plate_pulse_smooth with its models on level 2 (about 10 min more)"),
                       ("--large", "also plate_pulse_smooth_160k (160,178 DOFs, Guyan lumped on levels 2-4; about "
                                   "30 min more); with --no-run it runs now if DIR has no run of it")):
        parser.add_argument(flag, action="store_true", help=what)
    parser.add_argument("--out", default="out", help="DIR (default out)")
    return parser.parse_known_args()[0]


def runs(args) -> dict:
    """{name: (report.json path, wall seconds, load average after it)} of the scenes run now or, with
    --no-run, before (DIR/dynamics_scene_pair.json)."""
    record = pathlib.Path(args.out) / "dynamics_scene_pair.json"
    done = json.loads(record.read_text()) if args.no_run else {}
    for name in SCENES + ((LARGE,) if args.large else ()):
        if name not in done:
            done[name] = (os.path.join(args.out, name, "report.json"), run_scene(name, args.out), os.getloadavg()[0])
    if args.level2 and not args.no_run:
        t0 = time.perf_counter()
        done["plate_pulse_smooth_level2"] = (level2_variant(args.out), time.perf_counter() - t0, os.getloadavg()[0])
    record.write_text(json.dumps(done, indent=1))
    return done


def blas(report: dict) -> str:
    """numpy's BLAS in a run's report.json (versions.blas; the coarse models' dense products run on it)."""
    for entry in report.get("versions", {}).get("blas", []):
        if "numpy" in (entry.get("library") or ""):
            return f"OpenBLAS {entry['version']} {entry['architecture']} kernel, {entry['threads']} threads"
    return "BLAS not recorded"


def part(name: str, report: dict, seconds: float, load: float) -> str:
    dynamics = report["dynamics"]
    rows = dynamics["rows"]
    scene_file = scene_path(name)
    stage = next((s["seconds"] for s in report["stages"] if s["name"] == "dynamics"), float("nan"))
    head = (f"### {name}\n\n`peri-cg run` {seconds:.0f} s (the dynamics stage {stage:.0f} s; load average "
            f"{load:.1f} after it), {dynamics['free_dofs']} free level-0 DOFs, level 0's dt = {dynamics['dt']:.3g} s "
            f"(0.5 x its 2/omega_max), {dynamics['steps']} steps to {dynamics['end_time']:.3g} s; each model at "
            f"0.5 x its own limit.")
    if scene_file.exists():
        found = cases(scene_file, dynamics["dt"] * np.arange(dynamics["steps"] + 1))
        head += "\n\nThe case (peri_cg.dynamics.cutoff):\n\n" + "\n".join(
            f"- {c.sentence()} (ratio {c.ratio:.2f})" for c in found)
    targets = "\n".join(f"- {v}" for v in verdicts(rows))
    return f"{head}\n\n{table(rows)}" + (f"\n\nTargets of issue 22:\n\n{targets}" if targets else "")


def main():
    args = arguments()
    done = runs(args)
    reports, parts, kernels = {}, [], {}
    for name, (path, seconds, load) in done.items():
        with open(path, encoding="utf-8") as f:
            report = json.load(f)
        reports[name] = report["dynamics"]["rows"]
        kernels[name] = blas(report)
        parts.append(part(name, report, seconds, load))
        print(parts[-1], "\n", flush=True)
    figure_rows = {name: reports[name] for name in SCENES}
    if "plate_pulse_smooth_level2" in reports:   # its coarse rows in the smooth panel
        figure_rows["plate_pulse_smooth"] = reports["plate_pulse_smooth"] + reports["plate_pulse_smooth_level2"][1:]
    path = os.path.join(args.out, "dynamics_scene_pair.png")
    figure(figure_rows, path)
    total = sum(seconds for _, seconds, _ in done.values())
    flags = (" --level2" if "plate_pulse_smooth_level2" in done else "") + (" --large" if LARGE in done else "")
    text = (f"Reproduce: `{COMMAND}{flags}` ({total:.0f} s of runs; figure `{path}`: the long-window error against "
            f"the cost per simulated time, every model and level, both scenes). Timings on a shared 2-core machine, "
            f"measured {time.strftime('%Y-%m-%d')}; they vary with its load. The dense products ran on "
            + "; ".join(f"{name}: {kernel}" for name, kernel in kernels.items()) + " (report.json versions.blas)."
            + "\n\n" + "\n\n".join(parts))
    if not args.no_write:
        write_section(DOC, "dynamics-scene-pair", text)


if __name__ == "__main__":
    main()
