"""Low-rank updates of an intact factorization for the quasi-static crack (issue 23 sections 2-3).

Broken bonds change K^0 by Delta = -H^T diag(beta) H (`BondChange`), supported on the DOFs D of
their ends. With K_0 the intact K^0 under the scene's own constraints (the DOFs p prescribed at g)
and its inverse applied by some exact route, the damaged problem (K_0 + Delta) u = b, plus zero
pins P (fragments, node-local mechanisms, linkages: `quasistatic.with_fragments`, `Level0.solve`)
with reactions lambda, is

    u = y - K_0^-1 (Delta u) + K_0^-1 E_P lambda,       y = K_0^-1 b   (the intact solution)

and on D (which holds P) it is a small dense system in x = u_D and lambda:

    [ I + Q Delta_DD   -Q E_P ] [x     ]   [ y_D - Q Delta_Dp g ]
    [ E_P^T             0     ] [lambda] = [ 0                  ],     Q = (K_0^-1)_DD.

Without pins (every solve but the last few of a run) the same update is kept in bond form, the
Woodbury capacitance C = diag(1/beta) - H_D Q H_D^T (r broken bonds) with its Cholesky factor
grown by a bordered block per change (O(r^2) per bond, never refactored): t = C^-1 (H y) and
w = H_D^T t. C is positive definite while the damaged problem is; a pivot that is not (a mechanism)
switches to the system above for the rest of the run.

Q grows by one column per DOF joining D, computed once (`columns`); the refined solution is one
more application of K_0^-1 to b + w, w = -Delta_DD x - Delta_Dp g + E_P lambda (`full`). Both are
exact (round-off only): every stretch is level 0's. A mechanism shows as a null pivot of the small
system (`SingularSystem`), which `Level0.solve` answers as for level 0 (pins from the null space of
the current K_ff, the same problem solved again).

`LowRank` is the common part; `Level0LowRank` applies K_0^-1 with one MUMPS factorization of the
intact K_ff (level 0 with low-rank updates, issue 23 section 3); `coarse.CoarseExact` applies it
through an exact coarse level.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from peri_cg.damage import quasistatic as qs
from peri_cg.damage.bondset import BondChange, BondSet
from peri_cg.errors import InputError, SingularSystem

PIVOT = 1e-11   # a pivot of the small system this far below its largest: a mechanism
NULL_SV = 1e-9  # its singular values this far below the largest: the mechanism's null vectors
CHUNK = 256     # columns per block solve (memory: n x CHUNK doubles)


class LowRank(qs.Level0):
    """The small system of the module docstring around an exact K_0^-1 (subclasses give it)."""

    def __init__(self, bondset: BondSet, problem, comm):
        super().__init__(bondset, comm)
        self.K0 = self.K.tocsr()
        self.n = self.K0.shape[0]
        self.p, _ = problem.constraints(self.level())
        self.is_p = np.zeros(self.n, dtype=bool)
        self.is_p[self.p] = True
        self.delta = sp.csr_matrix((self.n, self.n))
        self.D = np.zeros(0, dtype=np.int64)
        self.dpos = np.full(self.n, -1, dtype=np.int64)
        self.Q = np.zeros((0, 0))
        self.scale = float(self.K0.diagonal().max())
        self.Hd = sp.csr_matrix((0, self.n))   # rows h_b of the broken bonds, off p
        self.Hp = sp.csr_matrix((0, len(self.p)))
        self.L = np.zeros((0, 0))              # Cholesky factor of the capacitance C
        self.spd = True
        self._system = None                    # the last dense small system (for `mechanisms`)
        self.counts = {"changes": 0, "solves": 0, "columns": 0, "block_solves": 0, "largest_system": 0,
                       "bordered": 0, "dense": 0}
        self.times = {"setup": 0.0, "columns": 0.0, "small": 0.0, "refine": 0.0}

    # --- what a subclass provides ---------------------------------------------------------------
    def prepare(self, dofs: np.ndarray) -> None:
        """Make these DOFs ready to join D (the coarse solver grows its kept region)."""

    def columns(self, new: np.ndarray) -> np.ndarray:
        """(K_0^-1)[D, new] with D already holding `new` at its end."""
        raise NotImplementedError

    def intact_at(self, b: np.ndarray, g: np.ndarray) -> np.ndarray:
        """y_D of the intact solution y = K_0^-1 b (u_p = g)."""
        raise NotImplementedError

    def full(self, b: np.ndarray, g: np.ndarray, w: np.ndarray) -> np.ndarray:
        """K_0^-1 (b + E_D w) on every DOF (u_p = g)."""
        raise NotImplementedError

    def certify(self, u: np.ndarray) -> None:
        """After a solve (the coarse solver's certificate)."""

    # --- K^0 of the intact bonds: K_0 + Delta, formed only when asked for (Level0.mechanisms) --------
    @property
    def K(self):
        if self._K is None:
            self._K = sp.csr_matrix(self.K0 + self.delta)
            self._K.sort_indices()
        return self._K

    @K.setter
    def K(self, value):
        self._K = value

    def level(self, labels=None, K=None):
        """Level 0 for the problem's constraints and loads (which read no entry of K): on K_0, so that
        asking for them forms no damaged K^0."""
        return super().level(labels, self.K0 if K is None else K)

    # --- the protocol of quasistatic.run --------------------------------------------------------
    def update(self, change: BondChange) -> None:
        self._K = None
        self.delta = sp.csr_matrix(self.delta + change.delta())
        self.counts["changes"] += 1
        self.need(self.bond_dofs(change.pairs))
        if self.spd:
            t0 = time.perf_counter()
            self.border(change)
            self.times["small"] += time.perf_counter() - t0

    def border(self, change: BondChange) -> None:
        """The capacitance's Cholesky factor bordered by the new bonds' rows."""
        H = sp.csr_matrix(change.H)
        Hp = sp.csr_matrix(H[:, self.p])
        Hn_full = sp.csr_matrix(H.multiply(~self.is_p[None, :]))
        D = self.D
        new_D = sp.csr_matrix(Hn_full[:, D])
        X = np.asarray(new_D @ self.Q)                              # (Q H_n^T)^T
        C_nn = np.diag(1.0 / change.beta) - np.asarray(new_D @ X.T)
        r = self.L.shape[0]
        if r:
            C_on = -np.asarray(sp.csr_matrix(self.Hd[:, D]) @ X.T)
            ell = scipy.linalg.solve_triangular(self.L, C_on, lower=True, check_finite=False)
            S = C_nn - ell.T @ ell
        else:
            ell, S = np.zeros((0, len(change.beta))), C_nn
        try:
            Ls = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            Ls = None
        if Ls is None or np.min(np.diag(Ls) ** 2 / np.diag(C_nn)) <= PIVOT:
            self.spd = False
            return
        k = len(change.beta)
        L = np.zeros((r + k, r + k))
        L[:r, :r] = self.L
        L[r:, :r] = ell.T
        L[r:, r:] = Ls
        self.L = L
        self.Hd = sp.vstack([self.Hd, Hn_full]).tocsr()
        self.Hp = sp.vstack([self.Hp, Hp]).tocsr()

    def mechanisms(self, problem) -> np.ndarray:
        """Pins for the null space of the damaged K_ff from the small system's: a null vector (x, lambda)
        gives z = K_0^-1 w(x, lambda) with K z zero off the pins (z_D = x); the DOFs are chosen by a
        pivoted QR of those z as `Level0.mechanisms` does (any such choice gives the same stretches).
        Level0's own search (Lanczos on K_ff) when the small system shows none."""
        if self._system is None:
            return super().mechanisms(problem)
        A, dd, iP = self._system
        self._system = None
        _, values, Vt = np.linalg.svd(A)
        null = Vt[values <= NULL_SV * values[0]]
        if not len(null):
            return super().mechanisms(problem)
        k = len(self.D)
        Z = []
        for v in null:
            w = -(dd @ v[:k])
            np.add.at(w, iP, self.scale * v[k:])
            Z.append(self.full(np.zeros(self.n), np.zeros(len(self.p)), w))
        fixed, _ = problem.constraints(self.level())
        free = np.setdiff1d(np.arange(self.n), fixed)
        Z = np.array(Z)[:, free]
        _, _, pivots = scipy.linalg.qr(Z, pivoting=True, mode="economic")
        self.counts["null_vectors"] = self.counts.get("null_vectors", 0) + len(null)
        return np.sort(free[pivots[:len(null)]])

    def bond_dofs(self, pairs: np.ndarray) -> np.ndarray:
        nodes = np.unique(np.asarray(pairs).ravel())
        return (self.bondset.dof * nodes[:, None] + np.arange(self.bondset.dof)).ravel()

    def need(self, dofs: np.ndarray) -> None:
        """D gains these DOFs (the prescribed ones excepted) and Q their columns."""
        dofs = np.unique(np.asarray(dofs, dtype=np.int64))
        new = dofs[(self.dpos[dofs] < 0) & ~self.is_p[dofs]]
        if not len(new):
            return
        t0 = time.perf_counter()
        self.prepare(new)
        old = len(self.D)
        self.D = np.concatenate([self.D, new])
        self.dpos[new] = np.arange(old, len(self.D))
        Qn = self.columns(new)
        Q = np.empty((len(self.D), len(self.D)))
        Q[:old, :old] = self.Q
        Q[:, old:] = Qn
        Q[old:, :old] = Qn[:old].T
        self.Q = Q
        self.counts["columns"] += len(new)
        self.times["columns"] += time.perf_counter() - t0

    def _solve(self, problem, labels):
        from peri_cg.solvers.problem import Displacement, Solution

        t0 = time.perf_counter()
        level = self.level()
        fixed, values = problem.constraints(level)
        b = problem.load(level)
        own = self.is_p[fixed]
        if own.sum() != len(self.p):
            raise InputError("the problem no longer prescribes every DOF the solver was built with")
        g, P, vP = values[own], fixed[~own], values[~own]
        self.need(P)
        y = self.intact_at(b, g)
        D, k = self.D, len(self.D)
        w = np.zeros(k)
        if k and self.spd and not len(P):
            t1 = time.perf_counter()
            HD = sp.csr_matrix(self.Hd[:, D])
            rhs = HD @ y + (self.Hp @ g if len(self.p) else 0.0)
            t = scipy.linalg.cho_solve((self.L, True), rhs, check_finite=False)
            w = HD.T @ t
            self.counts["bordered"] += 1
            self.times["small"] += time.perf_counter() - t1
        elif k:
            self.counts["dense"] += 1
            t1 = time.perf_counter()
            rows = self.delta[D]
            dd = sp.csc_matrix(rows[:, D])     # sparse: a broken bond couples its two nodes alone
            dp = rows[:, self.p] @ g if len(self.p) else np.zeros(k)
            iP = self.dpos[P]
            A = np.zeros((k + len(P), k + len(P)))
            A[:k, :k] = (dd.T @ self.Q.T).T    # Q dd: k nnz(dd), not k^3
            A[np.arange(k), np.arange(k)] += 1.0
            A[:k, k:] = -self.scale * self.Q[:, iP]
            A[k + np.arange(len(P)), iP] = 1.0
            rhs = np.concatenate([y - self.Q @ dp, vP])
            self._system = (A, dd, iP)
            lu, piv = scipy.linalg.lu_factor(A, check_finite=False)
            pivots = np.abs(np.diag(lu))
            if pivots.min() <= PIVOT * pivots.max():
                raise SingularSystem(f"a mechanism of the damaged body: pivot {pivots.min():.2e} of the low-rank "
                                     f"system against {pivots.max():.2e}")
            sol = scipy.linalg.lu_solve((lu, piv), rhs, check_finite=False)
            x, lam = sol[:k], self.scale * sol[k:]
            w = -(dd @ x) - dp
            np.add.at(w, iP, lam)
            self.counts["largest_system"] = max(self.counts["largest_system"], len(A))
            self.times["small"] += time.perf_counter() - t1
        t2 = time.perf_counter()
        u = self.full(b, g, w)
        self.times["refine"] += time.perf_counter() - t2
        residual = self.K0 @ u + self.delta @ u - b
        dof = self.bondset.dof
        forces = {}
        for c in problem.conditions:
            total = residual if isinstance(c, Displacement) else b
            forces[c.name] = np.asarray(total.reshape(-1, dof)[np.atleast_1d(c.nodes)].sum(axis=0), dtype=float)
        self.counts["solves"] += 1
        self.certify(u)
        return Solution(0, u.reshape(-1, dof), forces, time.perf_counter() - t0, 1)


def unit_columns(n: int, rows: np.ndarray) -> np.ndarray:
    E = np.zeros((n, len(rows)))
    E[rows, np.arange(len(rows))] = 1.0
    return E


def inverse_columns(factor, n: int, rows: np.ndarray):
    """The columns of A^-1 at `rows` (positions in A's n unknowns), CHUNK at a time through A's
    factorization: yields (first column, Z of shape (n, chunk))."""
    for s in range(0, len(rows), CHUNK):
        yield s, factor.solve(unit_columns(n, rows[s:s + CHUNK])).reshape(n, -1)


class Level0LowRank(LowRank):
    """Level 0 with low-rank updates: K_0^-1 by one MUMPS factorization of the intact free block
    (every column of Q a solve with it; two solves per damaged solve: y and the refined u)."""

    def __init__(self, bondset: BondSet, problem, comm):
        from peri_cg.linalg.factor import MumpsFactor

        super().__init__(bondset, problem, comm)
        t0 = time.perf_counter()
        self.U = np.flatnonzero(~self.is_p)
        self.upos = np.full(self.n, -1, dtype=np.int64)
        self.upos[self.U] = np.arange(len(self.U))
        self.K_Up = self.K0[self.U][:, self.p]
        self.factor = MumpsFactor(self.K0[self.U][:, self.U].tocsr(), prefix="lowrank_")
        self.factorizations += 1
        self.times["setup"] = time.perf_counter() - t0

    def columns(self, new):
        out = np.empty((len(self.D), len(new)))
        for s, Z in inverse_columns(self.factor, len(self.U), self.upos[new]):
            out[:, s:s + Z.shape[1]] = Z[self.upos[self.D]]
            self.counts["block_solves"] += 1
        return out

    def _rhs(self, b, g):
        return b[self.U] - (self.K_Up @ g if len(self.p) else 0.0)

    def intact_at(self, b, g):
        return self.factor.solve(self._rhs(b, g))[self.upos[self.D]] if len(self.D) else np.zeros(0)

    def full(self, b, g, w):
        rhs = self._rhs(b, g)
        rhs[self.upos[self.D]] += w
        u = np.empty(self.n)
        u[self.U] = self.factor.solve(rhs)
        u[self.p] = g
        return u
