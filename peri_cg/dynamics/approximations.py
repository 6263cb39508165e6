"""Passive approximations of the exact coarse model (kernels.py), one knob each, and their registry.

Reduced bases (congruence projections u_f = T u_c + Psi z of the fine system: Rayleigh-Ritz, so the
reduced M, K stay symmetric positive definite, the central-difference energy is conserved exactly and
omega_max can only decrease: the fine step stays stable):

    lumped_static    not a projection: K^m with the level's aggregated lumped masses (the naive coarse model)
    guyan            Psi empty: K^m with the Galerkin mass S^T M S (mass="consistent"), or its row sums
                     (mass="lumped": diagonal, so a step is one sparse product with a sparse K^m; not a projection)
    craig_bampton    k fixed-interface modes, the lowest ("lowest") or those of largest participation
                     ||phi_j^T M_f T||^2 ("participation")
    block_krylov     k load-dependent Ritz vectors: span{K_ff^-1 M_f T, (K_ff^-1 M_f)^2 T, ...}, M_f-orthonormal,
                     then Rayleigh-Ritz in that span
    damped_bath      all modes, each with the dashpot 2/tau on its absolute modal velocity: the exact kernel
                     under an exponential window (a decaying, passive bath)

Kernel windows (velocity form kappa_m of kernels.py, m = 1, 2, ...): kappa^w_m = w((m - 1/2) dt) kappa_m with a
positive-definite w, so the windowed kernel stays a positive-definite (passive) sequence up to aliasing
far below round-off at dt = 0.5 / omega_max:

    gaussian_window      w(s) = exp(-s^2 / (2 tau^2)), cut where w < 1e-16
    triangular_window    w(s) = (1 - s / tau)_+  (Fejer: its transform sinc^2 >= 0)
    exponential_sum      kappa_m ~ sum_p R_p r_p^(m-1/2) cos((m - 1/2) phi_p) / cos(phi_p / 2): shared poles
                         r e^(i phi) (r <= 1) by the matrix pencil of trace kappa_m; residues R_p = sum of the
                         exact modal residues B_j^T B_j / w_j^2 of the modes whose theta_j is nearest to phi_p,
                         PSD by construction (a least-squares fit projected onto the PSD cone was worse: the
                         near-equal poles make it ill-conditioned); one complex recursion per pole

    sharp_cut            kappa_m for m <= L, nothing beyond: its transform (a sinc) changes sign, so the
                         model is not passive; kept only as the documented failing case (it is unstable)

`check_passive` runs free vibrations and raises `NotPassive`, naming the approximation and its knob,
when the energy grows.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from peri_cg.dynamics import kernels as kr
from peri_cg.dynamics.integrators import CentralDifference
from peri_cg.dynamics.loads import Initial, Load, no_load
from peri_cg.dynamics.systems import LinearSystem
from peri_cg.errors import InputError


class NotPassive(InputError):
    """An approximation's free-vibration energy grows."""


@dataclasses.dataclass(eq=False)
class Coarse:
    """A coarse model ready to run: its system, how fine free-DOF loads map onto its coordinates,
    its auxiliary coordinates, the bytes its operators hold, and how a fine state (an initial
    displacement or velocity) maps onto its coordinates (`start`) and back (`lift`): the modal
    models' ModalModel.coordinates and lift (u_c, T u_c + Psi z), the others' the kept DOFs and
    (u_c, T u_c), the floating DOFs at their static equilibrium. x - lift(start(x)) is the part of a
    fine state the model cannot represent (study.py initial_error)."""

    name: str
    parameter: object
    system: LinearSystem
    project: Callable            # fine free-DOF vector -> model coordinates (loads)
    n_aux: int
    memory_bytes: int
    start: Callable              # fine free-DOF state -> model coordinates (initial fields)
    lift: Callable               # model coordinates -> fine free-DOF state

    def load(self, load: Load) -> Load:
        return Load(self.project(load.pattern), load.function)


def from_modal(model: kr.ModalModel, parameter) -> Coarse:
    return Coarse(model.name, parameter, model.system(), model.coordinates_transpose, model.n_aux,
                  model.memory_bytes(), model.coordinates, model.lift)


def kept(s: kr.Split) -> Callable:
    """A fine free-DOF vector's kept part: a static or memory model's start (and its loads' map)."""
    return lambda x: x[s.coarse]


def from_memory(s: kr.Split, name: str, parameter, kernels: np.ndarray | None = None, memory=None) -> Coarse:
    memory = kr.Convolution(kernels) if memory is None else memory
    system = LinearSystem(s.M_c, s.static, label=f"{s.label} {name} ({parameter})", memory=memory)
    return Coarse(name, parameter, system, kept(s), memory.n_aux, memory.memory_bytes + kr.nbytes(s.static),
                  kept(s), s.static_lift)


# -- reduced bases ----------------------------------------------------------------------------------
def lumped_static(s: kr.Split, parameter: np.ndarray, **_) -> Coarse:
    """K^m with the level's own lumped masses `parameter` (aggregated to the retained nodes, per DOF)."""
    system = LinearSystem(np.asarray(parameter, float), s.static, label=f"{s.label} lumped static")
    return Coarse("lumped static", "-", system, kept(s), 0, kr.nbytes(s.static) + system.M.nbytes, kept(s),
                  s.static_lift)


GUYAN_MASSES = ("consistent", "lumped")


def needs_static_modes(name: str, mass: str | None = None) -> bool:
    """Whether approximation `name` needs the dense static modes T (n_f x n_c) of its split: all but
    lumped static and Guyan with the lumped condensed mass, which apply T to a few vectors (solves
    with K_ff: kernels.split(static_modes=False))."""
    return not (name == "lumped_static" or (name == "guyan" and mass == "lumped"))


def level_needs_static_modes(models: list[dict], m: int) -> bool:
    """Whether a model of level m (a scene's [[dynamics.model]] entries: approximation, levels,
    options) needs the dense T; else the level's split applies T by solves."""
    return any(needs_static_modes(spec["approximation"], spec.get("options", {}).get("mass"))
               for spec in models if m in spec["levels"])


def condensed_mass(s: kr.Split, mass: str = "consistent") -> np.ndarray:
    """The condensed (Guyan) mass on the retained DOFs: S^T M S = M_c + T^T M_f T ("consistent", dense)
    or its row sums M_c + T^T M_f T 1 ("lumped", a vector: every product of a step stays sparse)."""
    if mass == "consistent":
        return s.galerkin_mass()
    if mass != "lumped":
        raise InputError(f"Guyan mass {mass!r}: use one of {list(GUYAN_MASSES)}", field="dynamics.model.mass")
    rows = s.M_c + s.static_modes_transpose(s.M_f * s.static_modes(np.ones(s.n_c)))
    if not np.all(rows > 0):
        raise InputError(f"{s.label}: the row-sum (lumped) Guyan mass has {int(np.sum(rows <= 0))} non-positive "
                         f"entries (min {rows.min():.3g}): the static modes T do not reproduce constants here; "
                         f"use mass = 'consistent'", field="dynamics.model.mass")
    return rows


def guyan(s: kr.Split, parameter="-", mass: str = "consistent", **_) -> Coarse:
    """K^m with the condensed mass S^T M S, consistent (a congruence projection) or row-summed (lumped);
    each with its own stability limit (LinearSystem.critical_step: the consistent one by its dense pencil)."""
    if mass == "lumped":
        M = condensed_mass(s, "lumped")
        system = LinearSystem(M, s.static, label=f"{s.label} guyan (lumped mass)")
        # what a step holds, as for the consistent one (ModalModel.memory_bytes): K^m and the mass; T is
        # the level's split's (shared by its models), used once to project the load's pattern
        return Coarse("guyan lumped", parameter, system, lambda x: x[s.coarse] + s.static_modes_transpose(x[s.floating]), 0,
                      kr.nbytes(s.static) + M.nbytes, kept(s), s.static_lift)
    condensed_mass(s, mass)      # names an unknown kind
    n_f = len(s.floating)
    return from_modal(kr.ModalModel(s, np.zeros((n_f, 0)), np.zeros(0), name="guyan"), parameter)


def participation(s: kr.Split, omega2: np.ndarray, Phi: np.ndarray) -> np.ndarray:
    """||phi_j^T M_f T||^2 of every mode."""
    return np.sum((Phi.T @ (s.M_f[:, None] * s.T)) ** 2, axis=1)


def craig_bampton(s: kr.Split, parameter: int, by: str = "lowest", spectrum=None, **_) -> Coarse:
    omega2, Phi = kr.modes(s) if spectrum is None else spectrum
    if by == "lowest":
        chosen = np.arange(min(parameter, len(omega2)))
    elif by == "participation":
        chosen = np.sort(np.argsort(-participation(s, omega2, Phi), kind="stable")[:parameter])
    else:
        raise InputError(f"Craig-Bampton modes by {by!r}: use 'lowest' or 'participation'")
    model = kr.ModalModel(s, Phi[:, chosen], omega2[chosen], name=f"craig-bampton {by}")
    return from_modal(model, parameter)


def _m_orthonormal(X: np.ndarray, M: np.ndarray, against: np.ndarray, tol: float = 1e-10) -> np.ndarray:
    """Columns of X made M-orthonormal to `against` and to each other (twice), rank-revealing: a
    direction is kept when its part outside `against` exceeds `tol` times the M-norm of X before the
    projection (so what remains of a block already in the span, round-off, is dropped)."""
    scale = np.sqrt(M)[:, None]
    size = np.linalg.norm(scale * X, 2) if X.size else 0.0
    for _ in range(2):
        if against.shape[1]:
            X = X - against @ (against.T @ (M[:, None] * X))
    U, sigma, _ = la.svd(scale * X, full_matrices=False)
    keep = sigma > tol * max(size, np.finfo(float).tiny) if len(sigma) else []
    return U[:, keep][:, :max(0, len(M) - against.shape[1])] / scale


def krylov_basis(solve, M: np.ndarray, start: np.ndarray, k: int) -> np.ndarray:
    """An M-orthonormal basis of span{A X, A^2 X, ...}, A = solve(M .), X = `start`: k columns at most
    (and never more than the dimension)."""
    basis = np.zeros((len(M), 0))
    block = solve(M[:, None] * start)
    k = min(k, len(M))
    while basis.shape[1] < k:
        block = _m_orthonormal(block, M, basis)
        if block.shape[1] == 0:
            break
        basis = np.hstack([basis, block[:, :k - basis.shape[1]]])
        block = solve(M[:, None] * block)
    return basis


def block_krylov(s: kr.Split, parameter: int, start: str = "coarse", load: np.ndarray | None = None, **_) -> Coarse:
    """`parameter` Ritz vectors of the floating block: the block Krylov space of K_ff^-1 M_f from the
    static modes T (start="coarse"), or load-dependent (start="load": the fine space span{K^-1 M K^-1 p, ...}
    of the load pattern p (`load`, on the free DOFs), each vector's floating part less its static part)."""
    if start == "coarse":
        Q = krylov_basis(sp.linalg.splu(sp.csc_matrix(s.K_ff)).solve, s.M_f, s.T, parameter)
    elif start == "load":
        solve = sp.linalg.splu(sp.csc_matrix(s.system.K)).solve
        p = solve(np.asarray(load, float).reshape(s.system.n, -1)) / s.system.M[:, None]
        X = krylov_basis(solve, s.system.M, p, parameter + 1)
        Q = _m_orthonormal(X[s.floating] - s.T @ X[s.coarse], s.M_f, np.zeros((len(s.floating), 0)))[:, :parameter]
    else:
        raise InputError(f"block Krylov start {start!r}: use 'coarse' or 'load'")
    omega2, Y = la.eigh(Q.T @ (s.K_ff @ Q))
    return from_modal(kr.ModalModel(s, Q @ Y, omega2, name=f"block krylov {start}"), parameter)


def positive_time(name: str, parameter) -> float:
    if isinstance(parameter, bool) or not isinstance(parameter, (int, float)) or not 0 < parameter < np.inf:
        raise InputError(f"{name}: the parameter is a time and must be positive, got {parameter!r}")
    return float(parameter)


def damped_bath(s: kr.Split, parameter: float, spectrum=None, **_) -> Coarse:
    tau = positive_time("damped_bath", parameter)
    omega2, Phi = kr.modes(s) if spectrum is None else spectrum
    model = kr.ModalModel(s, Phi, omega2, np.full(len(omega2), 1.0 / tau), name="exponential window")
    return from_modal(model, parameter)


# -- kernel windows and exponential sums -------------------------------------------------------------
WINDOWS = {
    "gaussian": (lambda s, tau: np.exp(-0.5 * (s / tau) ** 2), lambda tau: tau * np.sqrt(2 * np.log(1e16))),
    "triangular": (lambda s, tau: np.clip(1.0 - s / tau, 0.0, None), lambda tau: tau),
    "sharp": (lambda s, tau: np.ones_like(s), lambda tau: tau),
}


def window_lags(parameter: float, dt: float, kind: str = "gaussian", horizon: int | None = None) -> int:
    """The lags the window `kind` of width `parameter` keeps at step dt: its support over dt, and no
    more than `horizon` (the steps of the longest run of the model: later lags are never used)."""
    lags = max(1, int(min(np.ceil(WINDOWS[kind][1](positive_time(f"{kind} window", parameter)) / dt), 2**62)))
    return lags if horizon is None else min(lags, max(1, int(horizon)))


def window(s: kr.Split, parameter: float, dt: float, kind: str = "gaussian", spectrum=None,
           horizon: int | None = None, lags: int | None = None, **_) -> Coarse:
    """The velocity kernel under the window `kind` of width `parameter` (time units), on at most
    `horizon` lags (`window_lags`); `lags` sets their number instead (the sharp cut of a scene)."""
    shape, _ = WINDOWS[kind]
    steps = window_lags(parameter, dt, kind, horizon) if lags is None else int(lags)
    omega2, Phi = kr.modes(s) if spectrum is None else spectrum
    kappa = kr.velocity_kernel(s, dt, steps, omega2, Phi)
    weights = shape((np.arange(1, steps + 1) - 0.5) * dt, parameter)
    return from_memory(s, f"{kind} window", parameter, kappa * weights[:, None, None])


def sharp_cut(s: kr.Split, parameter: float, dt: float, spectrum=None, lags: int | None = None, **_) -> Coarse:
    """Not passive: the documented failing case. `parameter` the cut in time units, or `lags` the
    number of lags kept (a scene's knob: app/stages/dynamics.py passes parameter = lags * dt)."""
    return window(s, parameter, dt, "sharp", spectrum, lags=lags)


def matrix_pencil(y: np.ndarray, rank: int) -> np.ndarray:
    """Poles z of y_m ~ sum c z^m (rank of the Hankel matrix kept)."""
    L = len(y)
    pencil = L // 2
    H = la.hankel(y[:L - pencil], y[L - pencil - 1:])
    _, _, Vh = la.svd(H, full_matrices=False)
    V = Vh[:rank].conj().T
    return la.eigvals(la.lstsq(V[:-1], V[1:])[0])


class ExponentialMemory:
    """F_n = sum_p R_p Re(c_p S_p,n), S_p,{n+1} = z_p (S_p,n + d_n): one recursion per pole."""

    def __init__(self, poles: np.ndarray, residues: np.ndarray):
        self.poles, self.residues = poles, residues
        self.z = np.zeros((len(poles), residues.shape[1]), dtype=complex)
        phi = np.angle(poles)
        self.c = poles ** -0.5 / np.cos(0.5 * phi)

    def reset(self, u0):
        self.z = np.zeros((len(self.poles), len(u0)), dtype=complex)
        self.last = u0.copy()

    def force(self):
        return np.einsum("pab,pb->a", self.residues, (self.c[:, None] * self.z).real)

    def record(self, u_next):
        self.z = self.poles[:, None] * (self.z + (u_next - self.last))
        self.last = u_next.copy()

    @property
    def n_aux(self) -> int:
        return 2 * self.z.size

    @property
    def memory_bytes(self) -> int:
        return int(self.residues.nbytes + self.z.nbytes)


def exponential_sum(s: kr.Split, parameter: int, dt: float, fit_steps: int, spectrum=None, **_) -> Coarse:
    """`parameter` shared poles fitted to kappa_1..kappa_fit_steps (see the module docstring)."""
    omega2, Phi = kr.modes(s) if spectrum is None else spectrum
    if isinstance(parameter, bool) or not isinstance(parameter, (int, np.integer)) or not 1 <= parameter <= \
            max_poles(len(s.floating), fit_steps):
        raise InputError(f"exponential_sum: the number of poles must be an integer from 1 to "
                         f"{max_poles(len(s.floating), fit_steps)} (the floating DOFs, and a quarter of the "
                         f"{fit_steps} fitted steps), got {parameter!r}")
    kappa = kr.velocity_kernel(s, dt, fit_steps, omega2, Phi)
    z = matrix_pencil(np.trace(kappa, axis1=1, axis2=2), 2 * parameter)
    z = z[(z.imag >= 0) & (np.abs(np.angle(z)) < 0.99 * np.pi) & (np.abs(z) > 1e-3)]
    if not len(z):
        raise InputError(f"exponential_sum with {parameter} poles: no pole of the fit lies inside the unit "
                         f"disc (the kernel's trace is too short or too flat to fit); use more poles or more steps")
    z = np.minimum(np.abs(z), 1.0) * np.exp(1j * np.angle(z))
    theta = np.arccos(1.0 - 0.5 * dt * dt * omega2)
    owner = np.argmin(np.abs(theta[:, None] - np.angle(z)[None, :]), axis=1)
    B = kr.coupling(s, Phi)
    residues = np.array([(B[owner == p] / omega2[owner == p, None]).T @ B[owner == p] for p in range(len(z))])
    return from_memory(s, "exponential sum", parameter, memory=ExponentialMemory(z, residues))


def max_poles(n_floating: int, fit_steps: int) -> int:
    """The most poles an exponential sum fits: one per floating DOF, and 2 poles a rank of the
    Hankel matrix of the fitted trace (fit_steps // 2 rows or columns at least)."""
    return max(0, min(n_floating, (fit_steps // 2) // 2))


APPROXIMATIONS: dict[str, Callable] = {
    "lumped_static": lumped_static,
    "guyan": guyan,
    "craig_bampton": craig_bampton,
    "block_krylov": block_krylov,
    "damped_bath": damped_bath,
    "window": window,
    "exponential_sum": exponential_sum,
    "sharp_cut": sharp_cut,
}


def make(name: str, s: kr.Split, parameter, **options) -> Coarse:
    if name not in APPROXIMATIONS:
        raise InputError(f"approximation {name!r} is unknown; use one of {sorted(APPROXIMATIONS)}",
                         field="dynamics.approximation")
    return APPROXIMATIONS[name](s, parameter, **options)


def free_energy(model: Coarse, dt: float, steps: int, u0: np.ndarray, integrator=None) -> np.ndarray:
    """Free vibration from the coarse displacement u0 (floating at static equilibrium, at rest):
    the energy of the model's coordinates at every step (kinetic + strain, K^m for memory models),
    integrated by `integrator` (central differences at dt by default: the one a run uses)."""
    y0 = np.zeros(model.system.n)
    y0[:len(u0)] = u0
    integrator = CentralDifference(dt) if integrator is None else integrator
    history = integrator.run(model.system, no_load(model.system.n), steps, Initial(y0))
    return history.energy["kinetic"] + history.energy["strain"]


def check_passive(model: Coarse, dt: float, steps: int, u0: np.ndarray, growth: float = 1.05,
                  integrator=None) -> float:
    """The ratio of the largest energy in the last quarter of a free vibration to that of the first
    quarter; `NotPassive` naming the model and its knob above `growth`. `integrator`: the run's (its
    stability rule applies: Newmark's average acceleration takes any dt)."""
    with np.errstate(over="ignore", invalid="ignore"):  # an unstable model overflows: that is the finding
        energy = free_energy(model, dt, steps, u0, integrator)
    quarter = max(1, steps // 4)
    ratio = float(np.max(energy[-quarter:]) / np.max(energy[:quarter]))
    if not np.isfinite(ratio) or ratio > growth:
        raise NotPassive(f"{model.name} with parameter {model.parameter!r}: the free-vibration energy grew by "
                         f"{ratio:.3g} over {steps} steps (not passive)")
    return ratio
