"""Cheaper coarse dynamics on plate_pulse_smooth's level 3 (40k DOFs): the variants tried against issue
22's target (error <= 1e-2 over the long window at >= 20x less cost per simulated time than level 0).

    .venv/bin/python benchmarks/dynamics_variants.py [--modes K ...] [--radius R ...] [--skip-modes]

Level 0 and every model run central differences at 0.5 x their own critical step over the scene's
1.6e-3 s, observed at level 3's retained free DOFs, resampled to level 0's times (study.resample);
errors as study.trajectory_error (short window 8e-4 s, long 1.6e-3 s); cost = seconds per simulated
time of the best of 2 runs against level 0's, and `work` the same from stored entries per step
(machine-independent). Variants:

* guyan lumped (exact level 3): K^m with the row-summed condensed mass (the shipped model);
* craig_bampton K, consistent: the shipped Craig-Bampton (M_r = [[S^T M S, G^T], [G, I]]);
* craig_bampton K, lumped S^T M S: M_r = [[diag(rowsum(S^T M S)), G^T], [G, I]], to gain Guyan lumped's step;
* craig_bampton K, lumped M_eff: M_r = [[diag(rowsum(M_eff)) + G^T G, G^T], [G, I]], M_eff = S^T M S - G^T G
  (the mass the recursions of kernels.py invert), refused when not positive definite;
* guyan lumped on a probed level of radius R (coarsening method "probing", exact_when_dense off):
  a sparse K^m, no dense T (kernels.split(static_modes=False)).
"""
from __future__ import annotations

import sys

import petsc4py

petsc4py.init(sys.argv[:1])

import argparse  # noqa: E402
import math  # noqa: E402
import pathlib  # noqa: E402
import re  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from _scenes import context_before  # noqa: E402  (benchmarks/_scenes.py)

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENE = ROOT / "data" / "scenes" / "plate_pulse_smooth.toml"
END, SHORT = 1.6e-3, 8e-4


def context(text: str):
    """The scene's model, assembly and hierarchy (no dynamics stage), from the TOML `text`."""
    from peri_cg.app import scene

    path = pathlib.Path(tempfile.mkdtemp()) / "scene.toml"
    path.write_text(text)
    return context_before(scene.load(str(path)), "dynamics", str(path.parent / "out"))


class Bench:
    """Level 0's reference run and the rows of the variants against it."""

    def __init__(self, system, load, coarse):
        from peri_cg.dynamics.integrators import CentralDifference

        self.dt0 = 0.5 * system.critical_step()
        self.steps0 = math.ceil(END / self.dt0)
        system.observed = coarse
        self.integrator = CentralDifference
        self.reference, self.cost0 = self.timed(system, load, self.dt0, self.steps0)
        self.work0 = stored(system.K) * self.steps0
        self.times = self.dt0 * np.arange(self.steps0 + 1)
        print(f"level 0: {system.n} free DOFs, dt {self.dt0:.3g} s, {self.steps0} steps, "
              f"{self.cost0:.3g} s per simulated s", flush=True)

    def timed(self, system, load, dt, steps):
        best = np.inf
        for _ in range(2):
            t0 = time.perf_counter()
            history = self.integrator(dt).run(system, load, steps, energies=False)
            best = min(best, time.perf_counter() - t0)
        return history, best / (steps * dt)

    def row(self, name: str, system, load) -> None:
        from peri_cg.dynamics.study import resample, trajectory_error

        dt = 0.5 * system.critical_step()
        steps = math.ceil(END / dt - 1e-9)
        history, cost = self.timed(system, load, dt, steps)
        history = resample(history, self.times)
        ref = self.reference.observed
        work = (stored(system.K) + (system.n if system.lumped else system.n ** 2)) * steps
        print(f"| {name} | {dt:.3g} | {dt / self.dt0:.2f} | {steps} | 1/{self.cost0 / cost:.1f} | "
              f"1/{self.work0 / work:.1f} | {trajectory_error(history.observed, ref, int(SHORT / self.dt0) + 1):.2e} | "
              f"{trajectory_error(history.observed, ref, self.steps0 + 1):.2e} |", flush=True)


def stored(K) -> int:
    return int(K.nnz) if hasattr(K, "nnz") else int(np.asarray(K).size)


def modal_variants(ks: list[int]) -> None:
    from peri_cg.app.stages import dynamics as stage
    from peri_cg.dynamics import approximations as ap
    from peri_cg.dynamics import kernels as kr
    from peri_cg.dynamics.loads import Load
    from peri_cg.dynamics.systems import LinearSystem
    from peri_cg.linalg.blocks import block_diagonal

    ctx = context(SCENE.read_text())
    system, free, load = stage.level0_system(ctx)
    t0 = time.perf_counter()
    s = kr.level_split(ctx.hierarchy, 3, system, free)
    print(f"exact level 3: {s.n_c} retained free DOFs, split with T in {time.perf_counter() - t0:.0f} s", flush=True)
    bench = Bench(system, load, s.coarse)
    print("\n| model | dt (s) | dt / level 0's | steps | cost vs level 0 | work vs level 0 | error short | "
          "error long |\n|---|---:|---:|---:|---:|---:|---:|---:|")
    guyan = ap.guyan(s, mass="lumped")
    bench.row("guyan lumped", guyan.system, guyan.load(load))
    omega2, Phi = kr.modes(s, max(ks), method="slepc")
    lumped = ap.condensed_mass(s, "lumped")
    for k in ks:
        model = kr.ModalModel(s, Phi[:, :k], omega2[:k])
        G, modal_load = model.G, Load(model.coordinates_transpose(load.pattern), load.function)
        consistent = model.system()
        consistent.observed = np.arange(s.n_c)
        bench.row(f"craig_bampton {k}, consistent", consistent, modal_load)
        K = block_diagonal(s.static, omega2[:k])
        for name, top in (("lumped S^T M S", np.diag(lumped)),
                          ("lumped M_eff", np.diag(lumped - (G.T @ G).sum(axis=1)) + G.T @ G)):
            M = np.block([[top, G.T], [G, np.eye(k)]])
            try:
                np.linalg.cholesky(M)
            except np.linalg.LinAlgError:
                print(f"| craig_bampton {k}, {name} | not positive definite (min diagonal of the lumped block "
                      f"{np.diag(top).min():.3g}) | | | | | | |", flush=True)
                continue
            bench.row(f"craig_bampton {k}, {name}", LinearSystem(M, K, observed=np.arange(s.n_c)), modal_load)
    ctx.hierarchy.close()


def probed_variants(radii: list[int]) -> None:
    from peri_cg.app.stages import dynamics as stage
    from peri_cg.dynamics import approximations as ap
    from peri_cg.dynamics import kernels as kr

    print("\n| model | dt (s) | dt / level 0's | steps | cost vs level 0 | work vs level 0 | error short | "
          "error long |\n|---|---:|---:|---:|---:|---:|---:|---:|")
    for radius in radii:
        text = re.sub(r"\[coarsening\]\nlevels = 3", f'[coarsening]\nlevels = 3\nmethod = "probing"\nradius = {radius}'
                      f"\nexact_when_dense = false", SCENE.read_text())
        ctx = context(text.replace("error_vs_runtime = true", "error_vs_runtime = false"))
        system, free, load = stage.level0_system(ctx)
        s = kr.level_split(ctx.hierarchy, 3, system, free, static_modes=False)
        fill = stored(s.static) / s.n_c ** 2
        bound = ctx.hierarchy[3].stats.get("error_bound")
        bench = Bench(system, load, s.coarse)
        guyan = ap.guyan(s, mass="lumped")
        bench.row(f"guyan lumped, probed radius {radius} (K^m fill {fill:.0%}, error bound {bound:.1e})",
                  guyan.system, guyan.load(load))
        ctx.hierarchy.close()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", type=int, nargs="+", default=[4, 8, 16, 32])
    parser.add_argument("--radius", type=int, nargs="+", default=[3, 5])
    parser.add_argument("--skip-modes", action="store_true")
    args = parser.parse_args()
    from threadpoolctl import threadpool_info

    print("BLAS:", ", ".join(f"{i['internal_api']} {i.get('architecture', '')} {i['num_threads']} threads"
                             for i in threadpool_info()), "| date", time.strftime("%Y-%m-%d %H:%M"), flush=True)
    if not args.skip_modes:
        modal_variants(args.modes)
    probed_variants(args.radius)


if __name__ == "__main__":
    main()
