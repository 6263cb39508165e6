"""Time-nonlocal coarse dynamics (issue 11): error against run time of the exact and approximate models.

    .venv/bin/python benchmarks/dynamics_study.py [--no-write] [PETSc options]

1. wave: a 2D scalar lattice (nonlocal Laplacian as a wave operator, unit conductivity and density),
   16 x 16 free nodes inside a 3-layer clamped collar, delta = 3h, coarse = every other node, a Gaussian
   force pulse (sigma = 1.5) on a retained node near the centre, central differences at dt = 0.5/omega_max
   to t = 300 (short window t <= 50).
2. bar: the seed's composite bar (examples.composite_bar_crack, spacing 0.05), left end clamped, a
   Gaussian pulse of x-force on the right end, level 1 against level 0: the cheapest model at 1e-3.
3. heat: nonlocal diffusion on the lattice of 1., Crank-Nicolson, a Gaussian heat pulse: how many
   exponentials (floating modes of the Craig-Bampton model) reach 1e-8.

Prints the tables and writes them to docs/dynamics.md between the study markers (unless --no-write).
"""
from __future__ import annotations

import sys

import petsc4py

petsc4py.init(sys.argv)

import argparse  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg import coarsening as cg  # noqa: E402
from peri_cg import examples  # noqa: E402
from peri_cg.app.environment import blas_kernel  # noqa: E402
from peri_cg.dynamics import approximations as ap  # noqa: E402
from peri_cg.dynamics import kernels as kr  # noqa: E402
from peri_cg.dynamics import loads as ld  # noqa: E402
from peri_cg.dynamics import study  # noqa: E402
from peri_cg.dynamics.integrators import CentralDifference, CrankNicolson  # noqa: E402
from peri_cg.dynamics.systems import free_system  # noqa: E402
from peri_cg.examples import scalar_lattice  # noqa: E402

from _docs import write_section  # noqa: E402  (benchmarks/_docs.py)

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "dynamics.md"
COMMAND = ".venv/bin/python benchmarks/dynamics_study.py"


def wave_study():
    lattice = scalar_lattice()
    system, s = lattice.system, lattice.split
    dt = 0.5 / np.sqrt(system.lambda_max())
    steps, short = int(np.ceil(300 / dt)), int(np.ceil(50 / dt))
    load = lattice.point_load(ld.Pulse(1.0, 12.0, 1.5))
    runner = study.Runner(CentralDifference(dt), load, steps, short, level=1)
    rows = [runner.level0(system, s.coarse), runner.oracle(s, dt)]
    spectrum, t_spec = study.timed_spectrum(s)
    masses = lattice.level_masses()
    options = dict(dt=dt, spectrum=spectrum)
    specs = [("lumped_static", masses, {}, 0.0), ("guyan", "-", {}, 0.0)]
    specs += [("exact", None, {}, t_spec)]
    specs += [("craig_bampton", k, dict(by=by), t_spec) for by in ("lowest", "participation") for k in (32, 64, 128)]
    specs += [("block_krylov", k, {}, 0.0) for k in (64, 128)]
    specs += [("block_krylov", k, dict(start="load", load=load.pattern), 0.0) for k in (16, 32, 64)]
    specs += [("damped_bath", tau, {}, t_spec) for tau in (100.0, 1000.0, 10000.0)]
    specs += [("window", tau, dict(kind="gaussian"), t_spec) for tau in (25.0, 100.0)]
    specs += [("window", tau, dict(kind="triangular"), t_spec) for tau in (50.0, 200.0)]
    specs += [("exponential_sum", p, dict(fit_steps=steps), t_spec) for p in (16, 64, 128)]
    recursion = lambda: ap.from_memory(s, "exact modal recursion", "-",  # noqa: E731
                                       memory=kr.modal_recursion_model(s, dt, spectrum).memory)
    rows.append(runner.coarse(recursion, t_spec))
    for name, parameter, extra, setup in specs:
        if name == "exact":
            build = lambda: ap.from_modal(kr.ModalModel(s, spectrum[1], spectrum[0], name="exact markovian"), "-")  # noqa: E731
        else:
            build = lambda: ap.make(name, s, parameter, **options, **extra)  # noqa: E731
        rows.append(runner.coarse(build, setup))
    facts = dict(dt=dt, steps=steps, n_c=s.n_c, n_f=len(s.floating), omega_max=np.sqrt(system.lambda_max()))
    return rows, facts


def bar_study(spacing=0.05):
    bar = examples.composite_bar_crack(spacing=spacing)
    body, K = bar.body, examples.level0_stiffness(bar)
    M = pc.lumped_mass(body, bar.materials)
    left, right = (c.nodes for c in bar.problem.conditions)
    hierarchy = cg.coarsen(body, K, 2, 1, keep=np.concatenate([left, right]))
    clamped = (2 * left[:, None] + np.arange(2)).ravel()
    system, free = free_system(K, M, clamped, label="level 0")
    s = kr.level_split(hierarchy, 1, system, free)
    omega_max = np.sqrt(system.lambda_max())
    dt = 0.5 / omega_max
    speed = np.sqrt(1.0e9 / 1.0)
    transit = 4.0 / speed
    steps, short = int(np.ceil(2 * transit / dt)), int(np.ceil(0.5 * transit / dt))
    pulse = ld.Pulse(1.0e3 / len(right), 8 * 0.05 * transit, 0.05 * transit)
    load = ld.nodal_load(K.shape[0], 2, right, [1.0, 0.0], pulse)
    load = ld.Load(load.pattern[free], pulse)
    runner = study.Runner(CentralDifference(dt), load, steps, short, level=1)
    rows = [runner.level0(system, s.coarse)]
    spectrum, t_spec = study.timed_spectrum(s)
    specs = [("guyan", "-", {}, 0.0)]
    specs += [("craig_bampton", k, dict(by="participation"), t_spec) for k in (64, 256, 512)]
    specs += [("block_krylov", k, dict(start="load", load=load.pattern), 0.0) for k in (16, 32, 64, 128, 256)]
    for name, parameter, extra, setup in specs:
        rows.append(runner.coarse(lambda: ap.make(name, s, parameter, dt=dt, spectrum=spectrum, **extra), setup))
    facts = dict(dt=dt, steps=steps, n_c=s.n_c, n_f=len(s.floating), omega_max=omega_max, n0=system.n)
    return rows, facts


def heat_study(tolerance=1e-8):
    lattice = scalar_lattice()
    system, s = lattice.system, lattice.split
    dt, steps = 0.5, 600
    load = lattice.point_load(ld.Pulse(1.0, 12.0, 1.5))
    runner = study.Runner(CrankNicolson(dt), load, steps, 100, level=1)
    rows = [runner.level0(system, s.coarse)]
    spectrum, t_spec = study.timed_spectrum(s)
    n_f, found = len(s.floating), {}
    candidates = {"lowest": list(range(8, n_f, 8)) + [n_f], "participation": list(range(8, n_f, 8)) + [n_f],
                  "load": list(range(1, n_f + 1))}
    for by, ks in candidates.items():
        for k in ks:
            if by == "load":
                row = runner.coarse(lambda: ap.block_krylov(s, k, start="load", load=load.pattern))
            else:
                row = runner.coarse(lambda: ap.craig_bampton(s, k, by=by, spectrum=spectrum), t_spec)
            if row.error_long <= tolerance or k == n_f:
                rows.append(row)
                found[by] = k
                break
    return rows, dict(found=found, n_c=s.n_c, n_f=len(s.floating), dt=dt, steps=steps,
                      fe_limit=system.first_order_limit())


NAMES = {"lowest": "fixed-interface modes, lowest first", "participation": "fixed-interface modes by participation",
         "load": "load-dependent Ritz vectors"}


def report(wave, bar, heat, seconds) -> str:
    (w_rows, w), (b_rows, b), (h_rows, h) = wave, bar, heat
    best = study.cheapest(b_rows, 1e-3)
    ref = b_rows[0]
    krylov = [r for r in w_rows if r.method.startswith("block krylov") and r.n_aux <= 128 and r.error_long <= 1e-3]
    lines = [f"Reproduce: `{COMMAND}` ({seconds:.0f} s). BLAS (1 thread): {blas_kernel()}.", "",
             f"### Wave: 2D scalar lattice, {w['n_c']} retained + {w['n_f']} floating DOFs, "
             f"omega_max = {w['omega_max']:.4f}, dt = 0.5/omega_max = {w['dt']:.4f}, {w['steps']} steps to t = 300 "
             f"(short window t <= 50)", "", study.markdown(w_rows), "",
             "Target (block Krylov or better at <= 1e-3 with <= 128 auxiliary DOFs, long window): "
             + (f"met by {', '.join(f'{r.method} k = {r.parameter} ({r.error_long:.1e})' for r in krylov)}"
                if krylov else "missed"), "",
             f"### Composite bar (spacing 0.05): level 1, {b['n_c']} retained + {b['n_f']} floating DOFs "
             f"(level 0: {b['n0']} free DOFs), dt = {b['dt']:.3e} s, {b['steps']} steps (two transits)", "",
             study.markdown(b_rows), ""]
    if best is None:
        lines.append("No coarse model reached 1e-3 (long window).")
    else:
        per_time = (best.seconds_per_step / best.critical_step) / (ref.seconds_per_step / ref.critical_step)
        lines.append(f"Cheapest at 1e-3 (long window): {best.method} k = {best.parameter}, error {best.error_long:.1e}, "
                     f"{best.seconds_per_step * 1e6:.0f} us per step against level 0's {ref.seconds_per_step * 1e6:.0f} us "
                     f"({best.seconds_per_step / ref.seconds_per_step:.2f} x), set-up {best.setup_seconds:.2f} s; its own "
                     f"critical step is {best.critical_step / ref.critical_step:.2f} x level 0's, so at the same fraction "
                     f"of each critical step it costs {per_time:.2f} x level 0 per unit of simulated time.")
    lines += ["", f"### Heat: nonlocal diffusion on the lattice, Crank-Nicolson dt = {h['dt']}, {h['steps']} steps "
              f"(forward Euler limit {h['fe_limit']:.3f})", "", study.markdown(h_rows), "",
              "Exponentials to reach 1e-8 (long window; each kept mode or Ritz vector is one decaying exponential "
              "of the kernel): " + ", ".join(f"{NAMES[by]}: {k} of {h['n_f']}" for by, k in h["found"].items())]
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--no-write", action="store_true", help="print only")
    args, _ = parser.parse_known_args(argv)
    t0 = time.perf_counter()
    with threadpool_limits(limits=1):  # level 0's sparse products run on one thread: so do the dense ones
        text = report(wave_study(), bar_study(), heat_study(), time.perf_counter() - t0)
    print(text)
    if not args.no_write:
        write_section(DOC, "dynamics-study", text)


if __name__ == "__main__":
    main()
