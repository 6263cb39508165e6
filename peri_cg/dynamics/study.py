"""Error against run time of coarse dynamic models: rows for a table, level-0 integration the reference.

For a fine `LinearSystem` (free DOFs of level 0) with a load and a split (kernels.py), every model is
run with the same integrator as level 0, at level 0's step (`step = "common"`) or at its own
(`step = "own"`: `fraction` times the model's own limit, 2 / omega_max of its M, K for second order,
2 / lambda_max for first order; a memory model, whose limit is not an eigenvalue, and a model whose
limit is level 0's to 1e-9 run at level 0's step), its observed coordinates (and energies) resampled by
linear interpolation in time to level 0's times, and measured:

    error_short, error_long   max_{n dt <= T} ||u_c,n - u_c,n^0|| / max_{n dt <= T} ||u_c,n^0||  (the retained
                              DOFs), T the short and the long window
    energy_drift              max_n |B_n - B_0| / max_n E_n, B = stored + dissipated + absorbed - work: the
                              discrete energy identity of the run (round-off for a conforming model)
    energy_loss               (dissipated + absorbed) / work at the end: what the model's damping or memory holds
    setup_seconds             building the model (with the eigenpairs it needs, when it needs them)
    seconds_per_step          a run without energy bookkeeping, divided by its own steps (best of 3)
    memory_bytes              the model's operators and history
    critical_step             the model's own 2 / omega_max (NaN for memory models, whose limit is not an eigenvalue)
    dt, steps                 the model's step and its steps to level 0's end time
    seconds_per_time          the run's seconds per unit of simulated time (what a coarse model must save)
    cost_ratio                seconds_per_time / level 0's
    work_ratio                the same from counted work instead of clocks (machine-independent): stored
                              entries of K, of the mass solve (n lumped, n^2 dense) and of C, plus a memory
                              term's stored numbers, per step, over dt, against level 0's (`step_work`)
    shared_setup_seconds      an eigendecomposition shared by several models of a level (charged once:
                              not in setup_seconds, shown here on every row that uses it)
    initial_error             max over the initial fields x given (Runner.initial: u0, v0) of
                              ||x - lift(start(x))||_M / ||x||_M, M level 0's lumped mass on the free DOFs:
                              the part of the initial state the model cannot represent (approximations.Coarse
                              start and lift; 0 for level 0, NaN without initial fields)

Every row starts from `Runner.initial` (the fine u(0), v(0) on the free DOFs; at rest by default),
mapped onto each model's coordinates by its `start` (u0 and v0 alike).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from peri_cg.dynamics import approximations as ap
from peri_cg.dynamics import kernels as kr
from peri_cg.dynamics.integrators import History
from peri_cg.dynamics.loads import Initial, Load
from peri_cg.dynamics.systems import LinearSystem
from peri_cg.linalg.blocks import to_arrays

COLUMNS = ("method", "parameter", "level", "n_aux", "setup_seconds", "seconds_per_step", "memory_bytes",
           "error_short", "error_long", "energy_drift", "energy_loss", "critical_step")
PAY_COLUMNS = ("method", "parameter", "level", "dt", "steps", "setup_seconds", "shared_setup_seconds",
               "seconds_per_time", "cost_ratio", "work_ratio", "memory_bytes", "error_short", "error_long")
SAME_STEP = 1e-9      # a limit within this of level 0's: run at level 0's step (the same comparison times)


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
    dt: float = float("nan")
    steps: int = 0
    seconds_per_time: float = float("nan")
    cost_ratio: float = float("nan")
    shared_setup_seconds: float = 0.0
    work_ratio: float = float("nan")
    initial_error: float = float("nan")

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def trajectory_error(observed: np.ndarray, reference: np.ndarray, upto: int) -> float:
    """max_{n < upto} ||observed_n - reference_n|| / max_{n < upto} ||reference_n|| (NaN when the
    reference is zero: the error is undefined, and the dynamics stage says why in report.json)."""
    diff = np.linalg.norm(observed[:upto] - reference[:upto], axis=1)
    scale = np.linalg.norm(reference[:upto], axis=1).max()
    return float(diff.max() / scale) if scale > 0 else float("nan")


def resample(history: History, times: np.ndarray) -> History:
    """`history` (observed and energies) at `times` by linear interpolation in time (the identity on
    its own times); energies are given at times[1:] as integrators record them."""
    if len(history.times) == len(times) and np.allclose(history.times, times, rtol=0, atol=1e-12 * times[-1]):
        return history
    x = np.clip(times / history.times[1], 0, len(history.times) - 1)       # uniform steps of history.times[1]
    i = np.minimum(np.floor(x).astype(int), len(history.times) - 2)
    w = (x - i)[:, None]
    observed = (1 - w) * history.observed[i] + w * history.observed[i + 1]
    energy = {k: np.interp(times[1:], history.times[1:], v) for k, v in history.energy.items()}
    return History(np.asarray(times, float), observed, energy)


def initial_error(initial: Initial, start: Callable, lift: Callable, mass: np.ndarray) -> float:
    """max over the fields `initial` gives (u0, v0) of ||x - lift(start(x))||_M / ||x||_M with the
    lumped `mass` (0 for a zero field; NaN when none is given): what a model loses of the state."""
    def norm(x):
        return float(np.sqrt(x @ (mass * x)))

    errors = []
    for x in (initial.u0, initial.v0):
        if x is not None:
            x = np.asarray(x, float)
            errors.append(norm(x - lift(start(x))) / norm(x) if norm(x) > 0 else 0.0)
    return max(errors) if errors else float("nan")


def started(initial: Initial, start: Callable) -> Initial:
    """`initial` in a model's coordinates: `start` of u0 and of v0 (those given)."""
    return Initial(*(None if x is None else start(np.asarray(x, float)) for x in (initial.u0, initial.v0)))


def step_work(system: LinearSystem) -> float:
    """Numbers a central-difference step reads: K's stored entries, the mass solve's (n for a lumped
    mass, n^2 for a dense one's inverse), C's (n^2) and a memory term's stored numbers."""
    arrays = to_arrays(system.K)
    work = float(np.asarray(arrays.get("K_data", arrays.get("K"))).size)
    work += system.n if system.lumped else system.n ** 2
    work += 0 if system.C is None else 2 * system.n ** 2
    return work + (0 if system.memory is None else system.memory.memory_bytes / 8)


def energy_loss(history: History) -> float:
    e = history.energy
    held = sum(e[name][-1] for name in ("dissipated", "absorbed") if name in e)
    return float(held / e["work"][-1]) if e["work"][-1] != 0 else float(held)


@dataclasses.dataclass
class Runner:
    """The integrator, load, steps and windows shared by every row; `reference` the level-0 history;
    `initial` the fine state every row starts from (on level 0's free DOFs), `mass` level 0's lumped
    masses there (initial_error; set by level0())."""

    integrator: object
    load: Load
    steps: int
    short: int
    level: int
    reference: History | None = None

    repeats: int = 3
    last: History | None = None      # the run with energies of the latest row, at level 0's times (files, plots)
    step: str = "common"             # "own": each model at `fraction` times its own limit; "common": level 0's dt
    fraction: float | None = None    # dt / level 0's limit (own steps); None: taken from the level-0 system
    seconds_per_time0: float | None = None   # level 0's (cost_ratio); set by level0()
    work_per_time0: float | None = None      # level 0's (work_ratio); set by level0()
    native: History | None = None    # the latest row's run with energies at its own step
    integrator_of: object = None     # the latest row's integrator (its own dt)
    initial: Initial = dataclasses.field(default_factory=Initial)   # u(0), v(0) on level 0's free DOFs
    mass: np.ndarray | None = None   # level 0's lumped masses on its free DOFs (initial_error)

    def limit(self, system: LinearSystem) -> float:
        """The system's stability limit for this integrator's order (NaN for a memory model)."""
        if system.memory is not None:
            return float("nan")
        return system.critical_step() if self.integrator.order == 2 else system.first_order_limit()

    def model_step(self, system: LinearSystem) -> float:
        """The step a model runs at (the module docstring): level 0's, or `fraction` of its own limit."""
        dt0 = self.integrator.dt
        limit = self.limit(system)
        if self.step != "own" or not np.isfinite(limit):
            return dt0
        dt = self.fraction * limit
        return dt0 if abs(dt / dt0 - 1.0) <= SAME_STEP else dt

    def timed(self, system: LinearSystem, load: Load, integrator=None, steps: int | None = None,
              initial: Initial | None = None):
        """A run without energies from `initial` (default: the runner's), and its seconds per step (the
        best of `repeats` runs)."""
        integrator, steps = integrator or self.integrator, steps or self.steps
        initial = self.initial if initial is None else initial
        best = np.inf
        for _ in range(self.repeats):
            t0 = time.perf_counter()
            history = integrator.run(system, load, steps, initial, energies=False)
            best = min(best, time.perf_counter() - t0)
        return history, best / steps

    def row(self, method: str, parameter, system: LinearSystem, load: Load, setup: float, n_aux: int,
            memory_bytes: int, level: int, shared: float = 0.0, initial: Initial | None = None,
            lost: float = float("nan")) -> Row:
        """A model's row, run from `initial` (its coordinates; default the runner's), `lost` its initial_error."""
        dt0, end = self.integrator.dt, self.steps * self.integrator.dt
        dt = self.model_step(system)
        integrator = self.integrator if dt == dt0 else type(self.integrator)(dt)
        steps = self.steps if dt == dt0 else int(np.ceil(end / dt - 1e-9))
        self.integrator_of = integrator
        initial = self.initial if initial is None else initial
        history, per_step = self.timed(system, load, integrator, steps, initial)
        energies = self.native = integrator.run(system, load, steps, initial)
        times = dt0 * np.arange(self.steps + 1)
        history, self.last = resample(history, times), resample(energies, times)
        ref = history.observed if self.reference is None else self.reference.observed
        limit = system.critical_step() if system.memory is None and self.integrator.order == 2 else float("nan")
        per_time, work = per_step / dt, step_work(system) / dt
        if self.seconds_per_time0 is None:
            self.seconds_per_time0 = per_time
        if self.work_per_time0 is None:
            self.work_per_time0 = work
        return Row(method, parameter, level, n_aux, setup, per_step, memory_bytes,
                   trajectory_error(history.observed, ref, self.short + 1),
                   trajectory_error(history.observed, ref, self.steps + 1), energies.drift(), energy_loss(energies),
                   limit, dt, steps, per_time, per_time / self.seconds_per_time0, shared, work / self.work_per_time0,
                   lost)

    def level0(self, system: LinearSystem, coarse: np.ndarray) -> Row:
        """The reference row: level 0 observed at the retained DOFs, run from `initial`."""
        system.observed = coarse
        if self.mass is None:
            self.mass = system.M
        if self.fraction is None:
            self.fraction = self.integrator.dt / self.limit(system)
        self.reference, _ = self.timed(system, self.load)
        K = system.K
        memory = int(getattr(K, "data", K).nbytes + getattr(K, "indices", np.zeros(0)).nbytes + system.M.nbytes)
        self.seconds_per_time0 = self.work_per_time0 = None
        same = lambda x: x  # noqa: E731  (level 0 holds every state)
        return self.row("level 0", "-", system, self.load, 0.0, 0, memory, 0,
                        lost=initial_error(self.initial, same, same, self.mass))

    def coarse(self, build: Callable[[], ap.Coarse], extra_setup: float = 0.0, shared: float = 0.0) -> Row:
        """A coarse model's row: `extra_setup` seconds are charged to it, `shared` seconds (a decomposition
        several models use) are shown apart, in shared_setup_seconds."""
        t0 = time.perf_counter()
        model = build()
        setup = time.perf_counter() - t0 + extra_setup
        return self.row(model.name, model.parameter, model.system, model.load(self.load), setup, model.n_aux,
                        model.memory_bytes, self.level, shared, *self.mapped(model.start, model.lift))

    def mapped(self, start: Callable, lift: Callable) -> tuple[Initial, float]:
        """(the runner's initial state in a model's coordinates, the model's initial_error)."""
        if self.mass is None and (self.initial.u0 is not None or self.initial.v0 is not None):
            raise ValueError("Runner.mass: level 0's lumped masses on the free DOFs are needed to measure "
                             "initial_error; run level0() first or pass mass=")
        return started(self.initial, start), initial_error(self.initial, start, lift, self.mass)

    def oracle(self, s: kr.Split, dt: float) -> Row:
        t0 = time.perf_counter()
        system = kr.convolution_model(s, dt, self.steps)
        setup = time.perf_counter() - t0
        load = Load(self.load.pattern[s.coarse], self.load.function)
        return self.row("exact convolution", "-", system, load, setup, system.memory.n_aux,
                        system.memory.memory_bytes + s.K_cc.nbytes, self.level, 0.0,
                        *self.mapped(ap.kept(s), s.static_lift))


def timed_spectrum(s: kr.Split):
    t0 = time.perf_counter()
    spectrum = kr.modes(s)
    return spectrum, time.perf_counter() - t0


def cheapest(rows: list[Row], tolerance: float, key: str = "error_long") -> Row | None:
    """The row of least time per simulated time (coarse rows only) with `key` below `tolerance`."""
    fits = [r for r in rows if r.level > 0 and getattr(r, key) <= tolerance]
    return min(fits, key=lambda r: r.seconds_per_time) if fits else None


def markdown(rows: list[Row], columns=COLUMNS) -> str:
    def cell(value):
        if isinstance(value, float):
            return f"{value:.2e}"
        return str(value)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(getattr(r, c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
