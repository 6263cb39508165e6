"""Time integrators of a `LinearSystem`, with energy histories, and their registry.

Second order, M u'' + C u' + K u = f:

    central differences (Stoermer-Verlet)   M (u_{n+1} - 2u_n + u_{n-1}) / dt^2 + C (u_{n+1} - u_{n-1}) / (2 dt)
                                            + K u_n = f_n - F_n,      started with u_{-1} = u_0 - dt v_0 + dt^2 a_0 / 2
        (F_n: the force of a memory term, `LinearSystem.memory`; explicit with a lumped M). Stable for
        dt < 2 / omega_max; a larger dt raises `StepTooLarge` naming the system and the limit.
        Exactly conserved for C = 0, F = 0:  H_{n+1/2} = 1/2 d^T M d / dt^2 + 1/2 u_{n+1}^T K u_n,  d = u_{n+1} - u_n;
        H_{n+1/2} - H_{n-1/2} = (f_n - F_n)^T (u_{n+1} - u_{n-1}) / 2 - (u_{n+1} - u_{n-1})^T C (u_{n+1} - u_{n-1}) / (4 dt).
    Newmark average acceleration (beta = 1/4, gamma = 1/2): unconditionally stable;
        1/2 v^T M v + 1/2 u^T K u changes by exactly the work (f_n + f_{n+1})^T (u_{n+1} - u_n) / 2 less the
        dissipated dt v-bar^T C v-bar, v-bar = (v_n + v_{n+1}) / 2. A memory term (`LinearSystem.memory`, a
        kernel of central differences) is refused: it would be left out.

First order, M u' + K u = f (theta scheme, u-bar = theta u_{n+1} + (1 - theta) u_n):

    (M / dt + theta K) u_{n+1} = (M / dt - (1 - theta) K) u_n + theta f_{n+1} + (1 - theta) f_n
    forward Euler (theta = 0, needs dt < 2 / lambda_max(M^-1 K)), Crank-Nicolson (1/2), backward Euler (1).
    Energies: stored 1/2 u^T M u, dissipated sum dt u-bar^T K u-bar, work sum dt f-bar^T u-bar (exact balance for CN).

Every `run(system, load, steps, initial)` returns a `History`: times, the observed coordinates at every
step and the energies. `INTEGRATORS` maps a name to its class (like coarsening/methods.py).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from peri_cg.dynamics.loads import Initial, Load
from peri_cg.dynamics.systems import LinearSystem
from peri_cg.errors import InputError
from peri_cg.linalg.blocks import lu_solver


class StepTooLarge(InputError):
    """The time step exceeds the stability limit of an explicit integrator on a system."""


@dataclasses.dataclass
class History:
    times: np.ndarray
    observed: np.ndarray                      # (steps + 1, n_observed)
    energy: dict = dataclasses.field(default_factory=dict)

    def balance(self) -> np.ndarray:
        """Energy minus the work done on the system: constant for a lossless system."""
        e = self.energy
        if "kinetic" in e:
            return e["kinetic"] + e["strain"] - e["work"] + e.get("dissipated", 0.0) + e.get("absorbed", 0.0)
        return e["stored"] + e["dissipated"] - e["work"]

    def drift(self) -> float:
        """max |balance - balance_0| / max stored energy."""
        stored = self.energy.get("kinetic", 0.0) + self.energy.get("strain", self.energy.get("stored", 0.0))
        b = self.balance()
        return float(np.max(np.abs(b - b[0])) / max(np.max(np.abs(stored)), np.finfo(float).tiny))


class CentralDifference:
    order = 2

    def __init__(self, dt: float):
        self.dt = float(dt)

    def check(self, system: LinearSystem):
        limit = system.critical_step()
        if self.dt >= limit:
            raise StepTooLarge(f"central differences: dt = {self.dt:.6g} exceeds the critical step "
                               f"2/omega_max = {limit:.6g} of {system.label}")

    def run(self, system: LinearSystem, load: Load, steps: int, initial: Initial = Initial(),
            energies: bool = True) -> History:
        self.check(system)
        dt, K = self.dt, system.K
        u, v = initial.state(system.n)
        memory = getattr(system, "memory", None)
        if memory is not None:
            memory.reset(u)
        damped = system.C is not None
        if system.lumped and not damped:
            solve = lambda b: b / system.M  # noqa: E731
        elif not damped:  # a small dense reduced mass: one product per step
            inverse = la.inv(system.mass_matrix())
            solve = lambda b: inverse @ b  # noqa: E731
        else:
            solve = lu_solver(system.mass_matrix() + (0.5 * dt * system.C if damped else 0.0))
        f = load(0.0)
        mass_solve = solve if not damped else lu_solver(system.mass_matrix())
        a0 = mass_solve(f - K @ u - (system.C @ v if damped else 0.0))
        previous = u - dt * v + 0.5 * dt * dt * a0
        observed = [system.observe(u)]
        names = ("kinetic", "strain", "work", "dissipated", "absorbed")
        e = {name: np.zeros(steps) for name in names} if energies else {}
        totals = dict.fromkeys(names, 0.0)
        for n in range(steps):
            f = load(n * dt)
            Ku = K @ u
            rhs = f - Ku
            if memory is not None:
                F = memory.force()
                rhs = rhs - F
            if damped:
                nxt = solve(system.times_mass(2 * u - previous) + 0.5 * dt * system.C @ previous + dt * dt * rhs)
            elif system.lumped:
                nxt = 2 * u - previous + dt * dt * rhs / system.M
            else:
                nxt = 2 * u - previous + dt * dt * solve(rhs)
            if memory is not None:
                memory.record(nxt)
            if energies:
                d, span = nxt - u, nxt - previous
                totals["work"] += 0.5 * f @ span
                if memory is not None:
                    totals["absorbed"] += 0.5 * F @ span
                if damped:
                    totals["dissipated"] += span @ (system.C @ span) / (4 * dt)
                e["kinetic"][n] = 0.5 * d @ system.times_mass(d) / dt**2
                e["strain"][n] = 0.5 * nxt @ Ku
                for name in ("work", "dissipated", "absorbed"):
                    e[name][n] = totals[name]
            previous, u = u, nxt
            observed.append(system.observe(u))
        return History(dt * np.arange(steps + 1), np.array(observed), e)


class Newmark:
    order = 2

    def __init__(self, dt: float, beta: float = 0.25, gamma: float = 0.5):
        self.dt, self.beta, self.gamma = float(dt), beta, gamma

    def run(self, system: LinearSystem, load: Load, steps: int, initial: Initial = Initial(),
            energies: bool = True) -> History:
        if getattr(system, "memory", None) is not None:
            raise InputError(f"Newmark cannot run {system.label}: its memory term is a kernel of central "
                             f"differences; use integrator 'central_difference'")
        dt, b, g, K = self.dt, self.beta, self.gamma, system.K
        M = sp.diags(system.M) if system.lumped else system.mass_matrix()
        C = 0.0 if system.C is None else system.C
        solve = lu_solver(M + g * dt * C + b * dt * dt * K)
        u, v = initial.state(system.n)
        f = load(0.0)
        a = lu_solver(M)(f - K @ u - (C @ v if system.C is not None else 0.0))
        observed = [system.observe(u)]
        names = ("kinetic", "strain", "work") + (("dissipated",) if system.C is not None else ())
        e = {name: np.zeros(steps) for name in names} if energies else {}
        work = dissipated = 0.0
        for n in range(steps):
            f_next = load((n + 1) * dt)
            u_pred = u + dt * v + (0.5 - b) * dt * dt * a
            v_pred = v + (1 - g) * dt * a
            a_next = solve(f_next - K @ u_pred - (C @ v_pred if system.C is not None else 0.0))
            v_next = v_pred + g * dt * a_next
            u_next = u_pred + b * dt * dt * a_next
            if energies:
                work += 0.5 * (f + f_next) @ (u_next - u)
                if system.C is not None:
                    v_bar = 0.5 * (v + v_next)
                    dissipated += dt * v_bar @ (C @ v_bar)
                    e["dissipated"][n] = dissipated
                e["kinetic"][n] = 0.5 * v_next @ (M @ v_next)
                e["strain"][n] = 0.5 * u_next @ (K @ u_next)
                e["work"][n] = work
            u, v, a, f = u_next, v_next, a_next, f_next
            observed.append(system.observe(u))
        return History(dt * np.arange(steps + 1), np.array(observed), e)


class ThetaScheme:
    """First-order systems M u' + K u = f; subclasses fix theta."""

    order = 1
    theta = 0.5

    def __init__(self, dt: float):
        self.dt = float(dt)

    def check(self, system: LinearSystem):
        pass

    def run(self, system: LinearSystem, load: Load, steps: int, initial: Initial = Initial(),
            energies: bool = True) -> History:
        self.check(system)
        if getattr(system, "memory", None) is not None or system.C is not None:
            raise InputError(f"{type(self).__name__} cannot run {system.label}: its memory or damping belongs to "
                             f"second-order (central difference) models")
        dt, th, K = self.dt, self.theta, system.K
        M = sp.diags(system.M) if system.lumped else system.mass_matrix()
        if th == 0.0 and system.lumped:
            solve = lambda b: b * dt / system.M  # noqa: E731
        else:
            solve = lu_solver(M / dt + th * K)
        u, _ = initial.state(system.n)
        f = load(0.0)
        observed = [system.observe(u)]
        e = {name: np.zeros(steps) for name in ("stored", "dissipated", "work")} if energies else {}
        dissipated = work = 0.0
        for n in range(steps):
            f_next = load((n + 1) * dt)
            f_bar = th * f_next + (1 - th) * f
            u_next = solve(M @ u / dt - (1 - th) * (K @ u) + f_bar)
            if energies:
                u_bar = th * u_next + (1 - th) * u
                dissipated += dt * u_bar @ (K @ u_bar)
                work += dt * f_bar @ u_bar
                e["stored"][n], e["dissipated"][n], e["work"][n] = 0.5 * u_next @ (M @ u_next), dissipated, work
            u, f = u_next, f_next
            observed.append(system.observe(u))
        return History(dt * np.arange(steps + 1), np.array(observed), e)


class ForwardEuler(ThetaScheme):
    theta = 0.0

    def check(self, system: LinearSystem):
        limit = system.first_order_limit()
        if self.dt >= limit:
            raise StepTooLarge(f"forward Euler: dt = {self.dt:.6g} exceeds the limit 2/lambda_max(M^-1 K) = "
                               f"{limit:.6g} of {system.label}")


class CrankNicolson(ThetaScheme):
    theta = 0.5


class BackwardEuler(ThetaScheme):
    theta = 1.0


INTEGRATORS = {
    "central_difference": CentralDifference,
    "newmark": Newmark,
    "forward_euler": ForwardEuler,
    "backward_euler": BackwardEuler,
    "crank_nicolson": CrankNicolson,
}


def make(name: str, dt: float, **options):
    if name not in INTEGRATORS:
        raise InputError(f"integrator {name!r} is unknown; use one of {sorted(INTEGRATORS)}", field="dynamics.integrator")
    return INTEGRATORS[name](dt, **options)
