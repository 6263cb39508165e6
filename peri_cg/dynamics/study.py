"""Error against run time of coarse dynamic models: rows for a table, level-0 integration the reference.

For a fine `LinearSystem` (free DOFs of level 0) with a load and a split (kernels.py), every model is
run with the same integrator and step as level 0 and measured:

    error_short, error_long   max_{n dt <= T} ||u_c,n - u_c,n^0|| / max_{n dt <= T} ||u_c,n^0||  (the retained
                              DOFs), T the short and the long window
    energy_drift              max_n |B_n - B_0| / max_n E_n, B = stored + dissipated + absorbed - work: the
                              discrete energy identity of the run (round-off for a conforming model)
    energy_loss               (dissipated + absorbed) / work at the end: what the model's damping or memory holds
    setup_seconds             building the model (with the eigenpairs it needs, when it needs them)
    seconds_per_step          a run without energy bookkeeping, divided by the steps (best of 3)
    memory_bytes              the model's operators and history
    critical_step             the model's own 2 / omega_max (NaN for memory models, whose limit is not an eigenvalue)
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from peri_cg.dynamics import approximations as ap
from peri_cg.dynamics import kernels as kr
from peri_cg.dynamics.integrators import History
from peri_cg.dynamics.loads import Load
from peri_cg.dynamics.systems import LinearSystem

COLUMNS = ("method", "parameter", "level", "n_aux", "setup_seconds", "seconds_per_step", "memory_bytes",
           "error_short", "error_long", "energy_drift", "energy_loss", "critical_step")


@dataclasses.dataclass
class Row:
    method: str
    parameter: object
    level: int
    n_aux: int
    setup_seconds: float
    seconds_per_step: float
    memory_bytes: int
    error_short: float
    error_long: float
    energy_drift: float
    energy_loss: float
    critical_step: float = float("nan")

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def trajectory_error(observed: np.ndarray, reference: np.ndarray, upto: int) -> float:
    """max_{n < upto} ||observed_n - reference_n|| / max_{n < upto} ||reference_n|| (NaN when the
    reference is zero: the error is undefined, and the dynamics stage says why in report.json)."""
    diff = np.linalg.norm(observed[:upto] - reference[:upto], axis=1)
    scale = np.linalg.norm(reference[:upto], axis=1).max()
    return float(diff.max() / scale) if scale > 0 else float("nan")


def energy_loss(history: History) -> float:
    e = history.energy
    held = sum(e[name][-1] for name in ("dissipated", "absorbed") if name in e)
    return float(held / e["work"][-1]) if e["work"][-1] != 0 else float(held)


@dataclasses.dataclass
class Runner:
    """The integrator, load, steps and windows shared by every row; `reference` the level-0 history."""

    integrator: object
    load: Load
    steps: int
    short: int
    level: int
    reference: History | None = None

    repeats: int = 3
    last: History | None = None      # the run with energies of the latest row (for files and plots)

    def timed(self, system: LinearSystem, load: Load) -> tuple[History, float]:
        """A run without energies, and its seconds per step (the best of `repeats` runs)."""
        best = np.inf
        for _ in range(self.repeats):
            t0 = time.perf_counter()
            history = self.integrator.run(system, load, self.steps, energies=False)
            best = min(best, time.perf_counter() - t0)
        return history, best / self.steps

    def row(self, method: str, parameter, system: LinearSystem, load: Load, setup: float, n_aux: int,
            memory_bytes: int, level: int) -> Row:
        history, per_step = self.timed(system, load)
        energies = self.last = self.integrator.run(system, load, self.steps)
        ref = history.observed if self.reference is None else self.reference.observed
        limit = system.critical_step() if system.memory is None and self.integrator.order == 2 else float("nan")
        return Row(method, parameter, level, n_aux, setup, per_step, memory_bytes,
                   trajectory_error(history.observed, ref, self.short + 1),
                   trajectory_error(history.observed, ref, self.steps + 1), energies.drift(), energy_loss(energies),
                   limit)

    def level0(self, system: LinearSystem, coarse: np.ndarray) -> Row:
        """The reference row: level 0 observed at the retained DOFs."""
        system.observed = coarse
        self.reference, _ = self.timed(system, self.load)
        K = system.K
        memory = int(getattr(K, "data", K).nbytes + getattr(K, "indices", np.zeros(0)).nbytes + system.M.nbytes)
        return self.row("level 0", "-", system, self.load, 0.0, 0, memory, 0)

    def coarse(self, build: Callable[[], ap.Coarse], extra_setup: float = 0.0) -> Row:
        t0 = time.perf_counter()
        model = build()
        setup = time.perf_counter() - t0 + extra_setup
        return self.row(model.name, model.parameter, model.system, model.load(self.load), setup, model.n_aux,
                        model.memory_bytes, self.level)

    def oracle(self, s: kr.Split, dt: float) -> Row:
        t0 = time.perf_counter()
        system = kr.convolution_model(s, dt, self.steps)
        setup = time.perf_counter() - t0
        load = Load(self.load.pattern[s.coarse], self.load.function)
        return self.row("exact convolution", "-", system, load, setup, system.memory.n_aux,
                        system.memory.memory_bytes + s.K_cc.nbytes, self.level)


def timed_spectrum(s: kr.Split):
    t0 = time.perf_counter()
    spectrum = kr.modes(s)
    return spectrum, time.perf_counter() - t0


def cheapest(rows: list[Row], tolerance: float, key: str = "error_long") -> Row | None:
    """The row of least time per step (coarse rows only) with `key` below `tolerance`."""
    fits = [r for r in rows if r.level > 0 and getattr(r, key) <= tolerance]
    return min(fits, key=lambda r: r.seconds_per_step) if fits else None


def markdown(rows: list[Row], columns=COLUMNS) -> str:
    def cell(value):
        if isinstance(value, float):
            return f"{value:.2e}"
        return str(value)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(getattr(r, c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
