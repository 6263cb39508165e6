"""The exact time-nonlocal coarse model of a split of a level's DOFs into kept (c) and floating (f).

With a lumped mass (M_cf = 0) the fine system on its free DOFs is

    M_c u_c'' + K_cc u_c + K_cf u_f = f_c,        M_f u_f'' + K_ff u_f + K_fc u_c = f_f.

Static modes T = -K_ff^-1 K_fc, the static coarse operator K^m = K_cc + K_cf T (the Schur complement:
the level's operator of the static hierarchy), and fixed-interface modes K_ff phi_j = w_j^2 M_f phi_j,
phi^T M_f phi = I. Every linear integrator of integrators.py is invariant under a change of
coordinates u = V y (it is written with M, C, K only), so the same integrator on V^T M V, V^T K V
reproduces the fine trajectory to round-off whenever V is invertible. Two exact coarse models follow:

(a) the discrete convolution (an oracle: memory O(n_t n_c^2)). Central differences on the floating
    block, started at rest (u_f(0) = 0, v_f(0) = 0, f_f = 0, u_c(0) = 0), give u_f,n = sum_k Y_{n-k} u_c,k with

        Y_0 = 0, Y_1 = -dt^2 M_f^-1 K_fc, Y_{m+1} = (2 - dt^2 M_f^-1 K_ff) Y_m - Y_{m-1},

    so the coarse force is K_cc u_c,n - sum_{m=1}^{n} Theta_m u_c,{n-m}, Theta_m = -K_cf Y_m = K_cf G_m K_fc.

(b) the Markovian embedding (`ModalModel`): coordinates y = (u_c, z), u_f = T u_c + Psi z, Psi the
    modes. Then

        K_r = [[K^m, 0], [0, Omega^2]],   M_r = [[M_c + T^T M_f T, G^T], [G, I]],   G = Psi^T M_f T,

    i.e. the static part is exactly K^m and every floating mode is one oscillator recursion driven by
    the coarse acceleration: eliminating z-accelerations, central differences read
        M_eff Delta^2 u_c = dt^2 (f - K^m u_c + G^T Omega^2 z),    M_eff = M_c + T^T M_f (I - Psi Psi^T M_f) T,
        Delta^2 z = -dt^2 Omega^2 z - G Delta^2 u_c.
    With all modes this is the fine model (M_eff = M_c: `modal_recursion_model` runs it as these explicit
    recursions, O(n_c k) per step); fewer modes give Craig-Bampton, none Guyan (approximations.py). The floating block is a finite lossless bath: its kernel never decays.
    A constant u_c keeps z at rest: the static limit of the dynamic model is the static model K^m.

The same discrete kernel in velocity form, on the increments d_k = u_{k+1} - u_k (start at rest):

    F_n = sum_{m>=1} kappa_m d_{n-m},   kappa_m = sum_j (B_j^T B_j / w_j^2) cos((m - 1/2) theta_j) / cos(theta_j / 2),
    B_j = phi_j^T K_fc,  cos theta_j = 1 - dt^2 w_j^2 / 2,

added to M_c Delta^2 u_c / dt^2 + K^m u_c (`velocity_kernel`); the windows and exponential sums of
approximations.py approximate this kappa. Consistent masses (M_cf != 0) are not supported.

K^m (`Split.static`) is dense, or scipy CSR for a sparse level (`level_split`); T is dense (n_f x n_c).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from peri_cg.dynamics import spectra
from peri_cg.dynamics.systems import DENSE_LIMIT, LinearSystem
from peri_cg.errors import InputError
from peri_cg.linalg.blocks import block_diagonal, dense, stored_bytes


@dataclasses.dataclass(eq=False)
class Split:
    """A lumped-mass system's DOFs split into kept (`coarse`) and floating ones, with K^m and T."""

    system: LinearSystem
    coarse: np.ndarray
    floating: np.ndarray
    K_cc: np.ndarray
    K_cf: np.ndarray
    K_ff: object
    static: np.ndarray          # K^m
    T: np.ndarray | None        # -K_ff^-1 K_fc (dense n_f x n_c), or None: applied by solves (`solve_ff`)
    label: str
    solve_ff: Callable | None = None   # K_ff^-1 applied to a vector (a split without T)

    @property
    def M_c(self) -> np.ndarray:
        return self.system.M[self.coarse]

    @property
    def M_f(self) -> np.ndarray:
        return self.system.M[self.floating]

    @property
    def n_c(self) -> int:
        return len(self.coarse)

    def static_modes(self, x: np.ndarray) -> np.ndarray:
        """T x: the floating DOFs' static response to the kept displacement x (a solve without T)."""
        return self.T @ x if self.T is not None else -self.solve_ff(self.K_cf.T @ x)

    def static_modes_transpose(self, y: np.ndarray) -> np.ndarray:
        """T^T y: a floating force y carried to the kept DOFs (K_ff is symmetric)."""
        return self.T.T @ y if self.T is not None else -(self.K_cf @ self.solve_ff(y))

    def galerkin_mass(self) -> np.ndarray:
        """S^T M S = M_c + T^T M_f T (S = [I; T]): the Guyan mass."""
        if self.T is None:
            raise InputError(f"{self.label}: the consistent condensed mass needs the static modes T; build the "
                             f"split with static_modes=True")
        return np.diag(self.M_c) + self.T.T @ (self.M_f[:, None] * self.T)

    def restrict(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return u[self.coarse], u[self.floating]

    def assemble(self, u_c: np.ndarray, u_f: np.ndarray) -> np.ndarray:
        """The free-DOF vector of its kept part u_c and floating part u_f (`restrict` undone)."""
        u = np.zeros(self.system.n)
        u[self.coarse], u[self.floating] = u_c, u_f
        return u

    def static_lift(self, y: np.ndarray) -> np.ndarray:
        """The fine state of a model whose first n_c coordinates are u_c, the floating DOFs at their
        static equilibrium T u_c (the rest of y, a memory's or nothing, ignored)."""
        u_c = y[:self.n_c]
        return self.assemble(u_c, self.static_modes(u_c))


def split(system: LinearSystem, coarse, static: np.ndarray | None = None, label: str = "coarse",
          static_modes: bool = True) -> Split:
    """Split `system` (lumped M) into the kept DOFs `coarse` and the rest. `static`: K^m as the static
    hierarchy built it (its block on these DOFs); computed as the Schur complement when None.
    `static_modes=False` (with `static` given): no dense T; K_cc and K_cf stay sparse and T is applied
    by solves with one MUMPS factorization of K_ff (`Split.static_modes`): what Guyan with the lumped
    condensed mass and lumped static need (approximations.needs_static_modes), n_f n_c numbers fewer."""
    if not system.lumped:
        raise InputError("time-nonlocal coarse models need a lumped mass (M_cf = 0); "
                         "a consistent mass couples kept and floating accelerations")
    coarse = np.asarray(coarse, dtype=int)
    floating = np.setdiff1d(np.arange(system.n), coarse)
    K = sp.csr_matrix(system.K)
    K_ff = K[floating][:, floating]
    if not static_modes and static is not None:
        from peri_cg.linalg.factor import MumpsFactor

        factor = MumpsFactor(K_ff, prefix="dynamics_split_")
        return Split(system, coarse, floating, K[coarse][:, coarse].tocsr(), K[coarse][:, floating].tocsr(), K_ff,
                     static, None, label, factor.solve)
    K_cc, K_cf = K[coarse][:, coarse].toarray(), K[coarse][:, floating].toarray()
    T = -np.asarray(sp.linalg.splu(sp.csc_matrix(K_ff)).solve(K_cf.T.copy()))
    if static is None:
        K_m = K_cc + K_cf @ T
        K_m = 0.5 * (K_m + K_m.T)
    else:
        K_m = static            # dense, or scipy sparse (a sparse level's block: level_split)
    return Split(system, coarse, floating, K_cc, K_cf, K_ff, K_m, T, label)


def nbytes(A) -> int:
    """The bytes of a dense or scipy-sparse matrix's storage."""
    return stored_bytes(A)


def level_split(hierarchy, m: int, system: LinearSystem, free: np.ndarray, densify: bool = False,
                static_modes: bool = True) -> Split:
    """The split of level 0's `system` (its `free` DOFs of level 0) kept by level m of a static
    `hierarchy`; its static part is the level's operator K^m, kept sparse (scipy CSR) when the level
    stores it sparse (localized, probed or any sparse operator: the models step with sparse products)
    unless `densify` or its CSR storage exceeds half the dense one (fill above 1/3: a dense product is
    faster there). The constrained level-0 nodes must be retained on level m (pass them in
    coarsen's `keep`). `static_modes=False`: T applied by solves, not formed (`split`)."""
    level = hierarchy[m]
    retained = level.dofs()
    level0_dofs = (level.dof * level.nodes[:, None] + np.arange(level.dof)).ravel()
    positions = np.searchsorted(free, level0_dofs)
    is_free = (positions < len(free)) & (free[np.minimum(positions, len(free) - 1)] == level0_dofs)
    constrained0 = np.setdiff1d(np.arange(hierarchy.levels[0].n_dofs), free)
    if not np.isin(constrained0, level0_dofs).all():
        raise InputError(f"level {m} does not retain every constrained node: list them in coarsen's 'keep'")
    rows = retained[is_free]
    operator = level.operator
    if operator.stored and not densify:     # the level's own storage: sparse for a sparse level
        static = operator.block(rows, rows).array
        if stored_bytes(static) > 0.5 * 8 * len(rows) ** 2:   # CSR of > 1/3 fill: dense products are faster
            static = dense(static)
    else:
        static = operator.dense_block(rows, rows)
    return split(system, positions[is_free], static, label=f"level {m}", static_modes=static_modes)


def modes(s: Split, k: int | None = None, method: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The k lowest fixed-interface modes (all by default): (w^2 ascending, Phi (n_f, k)) with
    Phi^T M_f Phi = I. `method` "dense" (eigh) or "slepc" (shift-and-invert, spectra.py); by default
    dense up to DENSE_LIMIT floating DOFs or when all modes are asked for."""
    n_f = len(s.floating)
    k = n_f if k is None else min(k, n_f)
    method = method or ("dense" if n_f <= DENSE_LIMIT or k == n_f else "slepc")
    if method == "slepc":
        return spectra.lowest_modes(s.K_ff, s.M_f, k)
    return la.eigh(dense(s.K_ff), np.diag(s.M_f), subset_by_index=[0, k - 1])


@dataclasses.dataclass(eq=False)
class ModalModel:
    """The coarse model in coordinates (u_c, z): floating motion T u_c + Psi z (see the docstring).

    Psi (n_f, k) M_f-orthonormal with Psi^T K_ff Psi = diag(omega2); damping (k,) adds the centred
    dashpot 2 alpha_j on the absolute modal velocity (z + G u_c)' (a passive, decaying bath).
    """

    split: Split
    Psi: np.ndarray
    omega2: np.ndarray
    damping: np.ndarray | None = None
    name: str = "markovian"

    @property
    def n_aux(self) -> int:
        return self.Psi.shape[1]

    @property
    def G(self) -> np.ndarray:
        return self.Psi.T @ (self.split.M_f[:, None] * self.split.T)

    def system(self) -> LinearSystem:
        s, G, k = self.split, self.G, self.n_aux
        M = np.block([[s.galerkin_mass(), G.T], [G, np.eye(k)]])
        K = block_diagonal(s.static, self.omega2)   # a sparse level's K^m stays sparse
        C = None
        if self.damping is not None:
            P = np.hstack([G, np.eye(k)])
            C = P.T @ (2.0 * self.damping[:, None] * P)
        return LinearSystem(M, K, C, observed=np.arange(s.n_c), label=f"{s.label} {self.name} (k = {k})")

    def coordinates_transpose(self, x: np.ndarray) -> np.ndarray:
        """V^T x for x on the fine free DOFs (loads): (x_c + T^T x_f, Psi^T x_f)."""
        x_c, x_f = self.split.restrict(x)
        return np.concatenate([x_c + self.split.T.T @ x_f, self.Psi.T @ x_f])

    def coordinates(self, u: np.ndarray) -> np.ndarray:
        """y = (u_c, Psi^T M_f (u_f - T u_c)) of a fine state u (exact when Psi spans the floating space)."""
        u_c, u_f = self.split.restrict(u)
        return np.concatenate([u_c, self.Psi.T @ (self.split.M_f * (u_f - self.split.T @ u_c))])

    def lift(self, y: np.ndarray) -> np.ndarray:
        """The fine free-DOF state of coordinates y = (u_c, z): u_c on the kept DOFs, T u_c + Psi z on
        the floating ones (`coordinates` undone: lift(coordinates(u)) = u when Psi spans the floating space)."""
        n_c = self.split.n_c
        return self.split.assemble(y[:n_c], self.split.T @ y[:n_c] + self.Psi @ y[n_c:])

    def memory_bytes(self) -> int:
        r = self.split.n_c + self.n_aux     # the dense mass (and damping), K^m as stored, and Omega^2
        return 8 * r * r * (1 if self.damping is None else 2) + nbytes(self.split.static) + 8 * self.n_aux


def exact_markovian(s: Split) -> ModalModel:
    omega2, Phi = modes(s)
    return ModalModel(s, Phi, omega2, name="exact markovian")


def coupling(s: Split, Phi: np.ndarray) -> np.ndarray:
    """B = Phi^T K_fc (k, n_c)."""
    return Phi.T @ s.K_cf.T


def convolution_kernels(s: Split, dt: float, steps: int) -> np.ndarray:
    """Theta_1..Theta_steps (steps, n_c, n_c) of (a), by the nodal recursion (no eigenpairs)."""
    K_fc = s.K_cf.T
    A = sp.diags(dt * dt / s.M_f) @ sp.csr_matrix(s.K_ff)
    Y_prev, Y = np.zeros_like(K_fc), -(dt * dt / s.M_f)[:, None] * K_fc
    theta = np.empty((steps, s.n_c, s.n_c))
    for m in range(steps):
        theta[m] = -s.K_cf @ Y
        Y_prev, Y = Y, 2 * Y - A @ Y - Y_prev
    return theta


def velocity_kernel(s: Split, dt: float, steps: int, omega2=None, Phi=None) -> np.ndarray:
    """kappa_1..kappa_steps (steps, n_c, n_c) of the velocity form (see the module docstring)."""
    if omega2 is None:
        omega2, Phi = modes(s)
    B = coupling(s, Phi)
    theta = np.arccos(1.0 - 0.5 * dt * dt * omega2)
    lags = np.arange(1, steps + 1) - 0.5
    shapes = np.cos(np.outer(lags, theta)) / np.cos(0.5 * theta)        # (steps, k)
    weighted = B / omega2[:, None]                                        # c_j = B_j^T B_j / w_j^2
    return np.einsum("mj,ja,jb->mab", shapes, weighted, B, optimize=True)


class Convolution:
    """A memory term F_n = sign * sum_{m=1}^{L} kernels_m s_{n-m} on a signal s of the coarse DOFs:
    the displacements (signal="displacement", the oracle (a): sign -1) or the increments
    (signal="increment", the velocity form). Memory O(L n_c^2); one matrix-vector product per step."""

    def __init__(self, kernels: np.ndarray, signal: str = "increment", sign: float = 1.0):
        L, n, _ = kernels.shape
        self.flat = np.ascontiguousarray(kernels.transpose(1, 0, 2).reshape(n, L * n))
        self.L, self.n, self.signal, self.sign = L, n, signal, sign
        self.history = np.zeros(L * n)

    def reset(self, u0: np.ndarray):
        self.history = np.zeros(self.L * self.n)
        self.last = u0.copy()

    def _push(self, x: np.ndarray):
        self.history[self.n:] = self.history[:-self.n].copy()
        self.history[:self.n] = x

    def force(self) -> np.ndarray:
        return self.sign * (self.flat @ self.history)

    def record(self, u_next: np.ndarray):
        self._push(self.last if self.signal == "displacement" else u_next - self.last)
        self.last = u_next.copy()

    @property
    def n_aux(self) -> int:
        return self.L * self.n

    @property
    def memory_bytes(self) -> int:
        return int(self.flat.nbytes + self.history.nbytes)


def convolution_model(s: Split, dt: float, steps: int) -> LinearSystem:
    """The oracle (a): K_cc with the memory -sum Theta_m u_c,{n-m} (start at rest, loads on c only)."""
    memory = Convolution(convolution_kernels(s, dt, steps), "displacement", -1.0)
    return LinearSystem(s.M_c, s.K_cc, observed=None, label=f"{s.label} exact convolution", memory=memory)


class ModalRecursion:
    """The memory term of (b) with every mode, in its explicit form: F_n = -G^T Omega^2 z_n and
    z_{n+1} = (2 - dt^2 Omega^2) z_n - z_{n-1} - G (u_{n+1} - 2 u_n + u_{n-1}); O(n_c k) per step."""

    def __init__(self, G: np.ndarray, omega2: np.ndarray, dt: float):
        self.G, self.omega2, self.dt = G, omega2, dt
        self.force_map = -(G.T * omega2)

    def reset(self, u0: np.ndarray):
        self.z = self.z_prev = np.zeros(len(self.omega2))
        self.u_prev, self.u = u0.copy(), u0.copy()

    def force(self) -> np.ndarray:
        return self.force_map @ self.z

    def record(self, u_next: np.ndarray):
        acceleration = u_next - 2 * self.u + self.u_prev
        z_next = (2 - self.dt**2 * self.omega2) * self.z - self.z_prev - self.G @ acceleration
        self.z_prev, self.z = self.z, z_next
        self.u_prev, self.u = self.u, u_next.copy()

    @property
    def n_aux(self) -> int:
        return len(self.omega2)

    @property
    def memory_bytes(self) -> int:
        return int(self.G.nbytes + self.force_map.nbytes + 2 * self.omega2.nbytes)


def modal_recursion_model(s: Split, dt: float, spectrum=None) -> LinearSystem:
    """(b) with all modes as explicit recursions (M_eff = M_c, lumped): K^m plus the modal memory.
    Starts at rest with loads on the retained DOFs only (their floating share vanishes with all modes)."""
    omega2, Phi = modes(s) if spectrum is None else spectrum
    G = Phi.T @ (s.M_f[:, None] * s.T)
    memory = ModalRecursion(G, omega2, dt)
    return LinearSystem(s.M_c, s.static, label=f"{s.label} exact modal recursion", memory=memory)


def velocity_model(s: Split, kernels: np.ndarray, label: str) -> LinearSystem:
    """K^m with the memory sum kappa_m d_{n-m} (start at rest)."""
    return LinearSystem(s.M_c, s.static, label=f"{s.label} {label}", memory=Convolution(kernels))
