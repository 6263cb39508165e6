"""The quasi-static crack on a coarse-grained body, exact method (issue 23 section 2).

One exact hierarchy is built once on the intact K^0 (`peri_cg.coarsen`, method "exact",
`schur_from = "level_0"`), with the kept nodes retained on its level m: the scene's boundary nodes,
any `keep` region, and the ends of bonds already broken (a `[[crack]]` is no damage). c are the
level-m DOFs, f the floating ones; K^m = K_cc - K_cf K_ff^-1 K_fc (the Schur complement) with its
dense Cholesky once (on c minus the prescribed DOFs p), and K_ff's MUMPS factorization X once
(`ExactTransfer.factor`). Neither is ever refactored.

The kept region of level 0 is c plus the grown DOFs G (floating DOFs moved in later). Growing by G
costs |G| solves with X (R_G = K_cf X E_G, minus the rows of S at G, and X_GG); that is the update
of the coarse level: the Schur complement of the intact K^0 on c + G is, with W = X_GG,

    [[K^m + R_G W^-1 R_G^T, R_G W^-1], [W^-1 R_G^T, W^-1]]

(never formed: the solve needs only its inverse's blocks), and then (K_0^-1)_{.,d} for d in c + G is coarse work alone (a Cholesky solve with K^m and the
stored R_G, X_GG). A bond breaking between kept DOFs is then the same rank-one change on the
coarse level, applied as a Woodbury update (`lowrank.LowRank`: the small system on the damaged
DOFs D); a bond with a floating end first grows the kept region by its end (and every floating
node within `radius` of a damaged bond): the Woodbury update through the existing factorization
of K_ff. Every solve refines to level 0 exactly: u_f = X (w_f - K_fc u_c), one solve with X, so
every stretch is level 0's (to round-off) and the crack follows level 0's (tests/test_damage_coarse.py).

**The certificate.** After every solve the refined displacement gives the stretch of every bond
outside the kept region (an end floating): exact for the exact method, so the bound is
s (1 + margin) + margin s0 (round-off with a wide margin). A bond whose bound reaches
`fraction` s0 has its ends moved into the kept region before the next solve; no bond outside the
region can break before it is moved in (`certificate`: the largest ratio of bound to s0 found
outside, and `jumped`: bonds found above s0 while outside, i.e. from below fraction s0 to above s0
in one solve; they too are moved in at once, before they break).
"""
from __future__ import annotations

import time

import numpy as np
import scipy.linalg
import scipy.spatial

from peri_cg.damage.bondset import BondChange, BondSet
from peri_cg.damage.lowrank import LowRank, inverse_columns, unit_columns
from peri_cg.errors import InputError


class CoarseExact(LowRank):
    """A `quasistatic.run` solver on the exact level `levels` with a growing kept region of level 0.

    s0: the critical stretch per bond (for the certificate); radius: floating nodes within it of a
    damaged bond's ends join the kept region (default: the horizon); fraction: the certificate's
    threshold as a fraction of s0; keep: level-0 nodes to retain from the start.
    """

    def __init__(self, bondset: BondSet, problem, s0, comm, levels: int = 2, radius: float | None = None,
                 fraction: float = 0.5, margin: float = 1e-6, keep=()):
        from peri_cg.coarsening.hierarchy import coarsen

        super().__init__(bondset, problem, comm)
        if not 0.0 < fraction <= 1.0:
            raise InputError(f"fraction must lie in (0, 1], got {fraction!r}")
        t0 = time.perf_counter()
        body, dof = bondset.body, bondset.dof
        self.s0 = np.broadcast_to(np.asarray(s0, dtype=float), (bondset.n_bonds,))
        self.radius = float(bondset.bonds.horizon if radius is None else radius)
        self.fraction, self.margin = float(fraction), float(margin)
        broken = bondset.bonds.pairs[~bondset.intact].ravel()
        keep_nodes = np.unique(np.concatenate([problem.nodes_to_keep(), np.asarray(keep, dtype=np.int64), broken]))
        self.hierarchy = coarsen(body, self.K0, dof, levels, keep=keep_nodes, build=[levels])
        self.transfer = self.hierarchy.transfer(levels, 0)
        c, f = np.asarray(self.transfer.kept), np.asarray(self.transfer.free)
        if not self.is_p[c].sum() == len(self.p):
            raise InputError("every prescribed DOF must be retained on the coarse level")
        self.c, self.f = c, f
        self.cpos = np.full(self.n, -1, dtype=np.int64)
        self.cpos[c] = np.arange(len(c))
        self.fpos = np.full(self.n, -1, dtype=np.int64)
        self.fpos[f] = np.arange(len(f))
        a = c[~self.is_p[c]]
        self.a, self.ia, self.ip = a, self.cpos[a], self.cpos[self.p]
        self.apos = np.full(self.n, -1, dtype=np.int64)
        self.apos[a] = np.arange(len(a))
        Km = self.hierarchy[levels].operator.to_dense()
        self.K_ap = Km[np.ix_(self.ia, self.ip)]
        self.chol = scipy.linalg.cho_factor(Km[np.ix_(self.ia, self.ia)], lower=True, check_finite=False)
        del Km
        self.K_fc = self.K0[f][:, c].tocsr()
        self.K_cf = self.K_fc.T.tocsr()
        self.X = self.transfer.factor
        self.factorizations += 1
        # the grown DOFs G: R = K_cf X E_G (c rows), X_GG
        self.G = np.zeros(0, dtype=np.int64)
        self.gpos = np.full(self.n, -1, dtype=np.int64)
        self.R = np.zeros((len(c), 0))
        self.XGG = np.zeros((0, 0))
        self.kept = np.zeros(body.n_nodes, dtype=bool)
        self.kept[c // dof] = True
        self.tree = scipy.spatial.cKDTree(body.points)
        self.pending = np.zeros(body.n_nodes, dtype=bool)   # the certificate's nodes, grown with the next growth
        self.certificate = {"largest_outside": 0.0, "moved_in": 0, "jumped": 0, "checks": 0}
        self.counts.update({"coarse_dofs": len(c), "level0_dofs": self.n, "grown": 0})
        self.times["setup"] = time.perf_counter() - t0

    # --- the kept region ----------------------------------------------------------------------------
    def grow(self, nodes: np.ndarray) -> None:
        """Move these level-0 nodes into the kept region (their floating DOFs join G): |G| solves with X."""
        dof = self.bondset.dof
        nodes = np.union1d(np.asarray(nodes, dtype=np.int64), np.flatnonzero(self.pending))
        self.pending[nodes] = False
        nodes = nodes[~self.kept[nodes]]
        if not len(nodes):
            return
        new = (dof * nodes[:, None] + np.arange(dof)).ravel()
        old = len(self.G)
        self.G = np.concatenate([self.G, new])
        self.gpos[new] = np.arange(old, len(self.G))
        R = np.empty((len(self.c), len(new)))
        XGn = np.empty((len(self.G), len(new)))
        for s, Z in inverse_columns(self.X, len(self.f), self.fpos[new]):
            R[:, s:s + Z.shape[1]] = self.K_cf @ Z
            XGn[:, s:s + Z.shape[1]] = Z[self.fpos[self.G]]
            self.counts["block_solves"] += 1
        self.R = np.hstack([self.R, R])
        XGG = np.empty((len(self.G), len(self.G)))
        XGG[:old, :old] = self.XGG
        XGG[:, old:] = XGn
        XGG[old:, :old] = XGn[:old].T
        self.XGG = XGG
        self.kept[nodes] = True
        self.counts["grown"] += len(new)

    def prepare(self, dofs):
        floating = dofs[(self.cpos[dofs] < 0) & (self.gpos[dofs] < 0)]
        if len(floating):
            self.grow(floating // self.bondset.dof)

    def update(self, change: BondChange) -> None:
        nodes = np.unique(change.pairs.ravel())
        near = self.tree.query_ball_point(self.bondset.body.points[nodes], self.radius)
        t0 = time.perf_counter()
        self.grow(np.unique(np.concatenate([nodes] + [np.asarray(n, dtype=np.int64) for n in near])))
        self.times["columns"] += time.perf_counter() - t0
        super().update(change)

    # --- K_0^-1 through the coarse level ------------------------------------------------------------
    def _M(self, B: np.ndarray) -> np.ndarray:
        return scipy.linalg.cho_solve(self.chol, B, check_finite=False)

    def columns(self, new):
        ina = self.apos[new] >= 0
        Vn = np.empty((len(self.a), len(new)))
        if ina.any():
            Vn[:, ina] = self._M(unit_columns(len(self.a), self.apos[new[ina]]))
        if (~ina).any():
            Vn[:, ~ina] = -self._M(self.R[np.ix_(self.ia, self.gpos[new[~ina]])])
        D = self.D
        rows_a = self.apos[D] >= 0
        out = np.empty((len(D), len(new)))
        out[rows_a] = Vn[self.apos[D[rows_a]]]
        jg = self.gpos[D[~rows_a]]
        out[~rows_a] = -self.R[np.ix_(self.ia, jg)].T @ Vn
        gn = self.gpos[new]
        is_g = gn >= 0
        if is_g.any():
            out[np.ix_(~rows_a, is_g)] += self.XGG[np.ix_(jg, gn[is_g])]
        return out

    def _check_floating_load(self, b):
        if np.any(b[self.f]):
            raise InputError("a load on a floating DOF: load only retained nodes (Problem.nodes_to_keep does)")

    def _coarse(self, r_a, g):
        u_c = np.empty(len(self.c))
        u_c[self.ia] = self._M(r_a)
        u_c[self.ip] = g
        return u_c

    def intact_at(self, b, g):
        self._check_floating_load(b)
        if not len(self.D):
            return np.zeros(0)
        u_c = self._coarse(b[self.a] - self.K_ap @ g, g)
        D = self.D
        out = np.empty(len(D))
        rows_a = self.apos[D] >= 0
        out[rows_a] = u_c[self.cpos[D[rows_a]]]
        out[~rows_a] = -self.R[:, self.gpos[D[~rows_a]]].T @ u_c
        return out

    def full(self, b, g, w):
        self._check_floating_load(b)
        r_a = b[self.a] - self.K_ap @ g
        D = self.D
        on_a = self.apos[D] >= 0 if len(D) else np.zeros(0, dtype=bool)
        np.add.at(r_a, self.apos[D[on_a]], w[on_a])
        w_f = np.zeros(len(self.f))
        if (~on_a).any():
            jg = self.gpos[D[~on_a]]
            r_a -= self.R[np.ix_(self.ia, jg)] @ w[~on_a]
            np.add.at(w_f, self.fpos[D[~on_a]], w[~on_a])
        u_c = self._coarse(r_a, g)
        u = np.empty(self.n)
        u[self.c] = u_c
        u[self.f] = self.X.solve(w_f - self.K_fc @ u_c)
        return u

    # --- the certificate ----------------------------------------------------------------------------
    def certify(self, u):
        """Bounds on the stretch of every intact bond with a floating end; those reaching fraction s0
        bring their ends into the kept region before the next solve: with the next change's growth (one
        pass through K_ff's factor for both: a block solve costs about one pass whatever its columns),
        or alone when the next solve comes first (`_solve`)."""
        pairs = self.bondset.bonds.pairs
        region = self.kept | self.pending
        outside = self.bondset.intact & ~(region[pairs[:, 0]] & region[pairs[:, 1]])
        self.certificate["checks"] += 1
        if not outside.any():
            return
        s = self.bondset.stretch(u)[outside]
        bound = s + self.margin * (np.abs(s) + self.s0[outside])
        ratio = bound / self.s0[outside]
        self.certificate["largest_outside"] = max(self.certificate["largest_outside"], float(ratio.max()))
        self.certificate["jumped"] += int(np.count_nonzero(s > self.s0[outside]))
        hot = np.flatnonzero(outside)[ratio >= self.fraction]
        if len(hot):   # moved in with the next growth (the change's), at the latest before the next solve
            self.certificate["moved_in"] += len(hot)
            self.pending[pairs[hot].ravel()] = True

    def _solve(self, problem, labels):
        if self.pending.any():   # the certificate's nodes not grown with a change since
            t0 = time.perf_counter()
            self.grow(np.zeros(0, dtype=np.int64))
            self.times["columns"] += time.perf_counter() - t0
        return super()._solve(problem, labels)
