"""Coarse dynamics per simulated time, before and after issue 22 items 1-4.

    .venv/bin/python benchmarks/dynamics_pay.py [--no-write] [PETSc options]

Runs the dynamics stage (no files) on
  1. data/scenes/bar_pulse_dynamics.toml (its models, plus Guyan with the lumped condensed mass), and
  2. a 2D plate (1.0 x 0.5, spacing 0.025, bond-based, left edge clamped, an edge crack, an oblique
     Gaussian pulse on two nodes of the right edge, two levels: a driven region and the history nodes
     keep level 0's spacing on every level, and their stiff, light nodes bound the coarse limit): by
     the exact method (dense K^m) and by the localized method at radius 2 (sparse K^m) with a sharp
     pulse (width 0.05: its spectrum reaches level 0's cut-off), and by both with a smooth pulse
     (width 0.4),
each twice: "before" = every model at level 0's step (`dynamics.step = "common"`), the shared
fixed-interface decomposition charged to every model that uses it, Craig-Bampton lowest taken from
the whole decomposition (the code before issue 22); "after" = each model at its own step
(`step = "own"`, dt_fraction 0.5 of its own limit), the decomposition shown once as shared,
Craig-Bampton lowest computing only its own k modes (SLEPc above 256 floating DOFs). Cost = run seconds
per simulated time over level 0's (one BLAS thread; the machine is shared with other jobs, so these vary
by 30 % to 2x between runs); work = the numbers a step reads (study.step_work) per simulated time over
level 0's, which no clock disturbs. Writes the tables
to docs/dynamics.md between the markers dynamics-pay (unless --no-write).
"""
from __future__ import annotations

import sys

import petsc4py

petsc4py.init(sys.argv)

import argparse  # noqa: E402
import copy  # noqa: E402
import pathlib  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

from threadpoolctl import threadpool_limits  # noqa: E402

from peri_cg.app import pipeline, scene  # noqa: E402
from peri_cg.app.stages import dynamics as stage  # noqa: E402

from _docs import write_section  # noqa: E402  (benchmarks/_docs.py)

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "dynamics.md"
COMMAND = ".venv/bin/python benchmarks/dynamics_pay.py"


def bar() -> dict:
    data = copy.deepcopy(scene.load(str(ROOT / "data" / "scenes" / "bar_pulse_dynamics.toml")).data)
    data["dynamics"]["model"].insert(2, {"approximation": "guyan", "mass": "lumped", "levels": [1, 2]})
    data["dynamics"]["model"].insert(3, {"approximation": "craig_bampton", "parameter": 16, "levels": [1, 2]})
    return data


def plate(method: str, width: float = 0.05) -> dict:
    coarsening = {"levels": 2, "method": method}
    if method == "localized":
        coarsening.update(radius=2, exact_when_dense=False)
    return {"scene": {"name": f"plate_pulse_{method}_{width}", "dimension": 2},
            "body": {"kind": "grid", "extent": [1.0, 0.5], "spacing": 0.025},
            "horizon": {"factor": 3.015},
            "material": [{"name": "m", "law": "bond_based", "youngs_modulus": 1.0, "density": 1.0}],
            "crack": [{"segment": [[0.5, 0.0], [0.5, 0.2]]}],
            "region": [{"name": "left", "box": [[0.0, 0.0], [0.075, 0.5]]},
                       {"name": "right", "box": [[0.975, 0.225], [1.0, 0.275]]}],
            "boundary": [{"region": "left", "displacement": [0.0, 0.0]}],
            "coarsening": coarsening,
            "dynamics": {"integrator": "central_difference", "dt_fraction": 0.5, "end_time": 12.0,
                         "passivity_steps": 500, "history_nodes": [[0.9875, 0.2375], [0.5, 0.25]],
                         "load": [{"region": "right", "direction": [-1.0, 0.5], "function": "pulse",
                                   "amplitude": 1.0, "centre": 8 * width, "width": width}],
                         "model": [{"approximation": "exact", "levels": [1]},
                                   {"approximation": "lumped_static", "levels": [1, 2]},
                                   {"approximation": "guyan", "levels": [1, 2]},
                                   {"approximation": "guyan", "mass": "lumped", "levels": [1, 2]},
                                   {"approximation": "craig_bampton", "parameter": 32, "levels": [1, 2]},
                                   {"approximation": "craig_bampton", "parameter": 32, "by": "participation",
                                    "levels": [1]},
                                   {"approximation": "block_krylov", "parameter": 16, "start": "load",
                                    "levels": [1, 2]},
                                   {"approximation": "damped_bath", "parameter": 1.0, "levels": [1]}]}}


def run(data: dict, step: str) -> dict:
    data = copy.deepcopy(data)
    data["dynamics"]["step"] = step
    own_modes, write = stage.own_modes, stage.write_outputs
    stage.write_outputs = lambda *a, **k: None
    if step == "common":          # before issue 22: Craig-Bampton's modes taken from the whole decomposition
        stage.own_modes = lambda spec, n: False
    try:
        with tempfile.TemporaryDirectory() as out:
            return pipeline.run(scene.parse(data, data["scene"]["name"] + ".toml"), out)["dynamics"]
    finally:
        stage.own_modes, stage.write_outputs = own_modes, write


def table(before: dict, after: dict) -> str:
    lines = ["| model | knob | level | dt / dt0 | steps | set-up s before | set-up s after (+ shared) | "
             "cost / time before (x level 0) | cost / time after (x level 0) | work / time before | work / time after | "
             "error long before | error long after |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    dt0 = after["dt"]
    for b, a in zip(before["rows"], after["rows"]):
        name = a.get("label") or a["method"]
        charged = b["setup_seconds"] + b.get("shared_setup_seconds", 0.0)
        shared = f" (+ {a['shared_setup_seconds']:.2f})" if a.get("shared_setup_seconds") else ""
        lines.append(f"| {name} | {a['parameter']} | {a['level']} | {a['dt'] / dt0:.2f} | {a['steps']} | "
                     f"{charged:.3f} | {a['setup_seconds']:.3f}{shared} | {b['cost_ratio']:.2f} | "
                     f"{a['cost_ratio']:.2f} | {b['work_ratio']:.3f} | {a['work_ratio']:.3f} | {b['error_long']:.2e} | "
                     f"{a['error_long']:.2e} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--no-write", action="store_true")
    args, _ = parser.parse_known_args()
    t0 = time.perf_counter()
    parts = []
    with threadpool_limits(1):
        for title, data in (("bar_pulse_dynamics.toml (1D composite bar, exact levels, dense K^m)", bar()),
                            ("2D cracked plate, exact method (dense K^m)", plate("exact")),
                            ("2D cracked plate, localized method, radius 2 (K^m fill 77 % and 100 %: stepped dense)",
                             plate("localized")),
                            ("2D cracked plate, exact method, a smooth pulse (width 0.4)", plate("exact", 0.4)),
                            ("2D cracked plate, localized method, radius 2, a smooth pulse (width 0.4)",
                             plate("localized", 0.4))):
            before, after = run(data, "common"), run(data, "own")
            shared = ", ".join(f"{k} {v:.2f} s" for k, v in after["shared_setup_seconds"].items()) or "none"
            parts.append(f"### {title}\n\n{after['free_dofs']} free level-0 DOFs, dt0 = {after['dt']:.4g} "
                         f"(0.5 x level 0's 2/omega_max), {after['steps']} level-0 steps; shared fixed-interface "
                         f"decompositions (after: charged once): {shared}.\n\n{table(before, after)}")
            print(parts[-1], "\n", flush=True)
    text = f"Reproduce: `{COMMAND}` ({time.perf_counter() - t0:.0f} s).\n\n" + "\n\n".join(parts)
    if not args.no_write:
        write_section(DOC, "dynamics-pay", text)


if __name__ == "__main__":
    main()
