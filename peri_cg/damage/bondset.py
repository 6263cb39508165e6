"""`BondSet`: the scene's bonds with an intact mask, their stretches, and the change of K^0 when some break.

K^0 of a bond-based law is a sum of rank-one bond terms (model/assembly.py `stiffness_parts`):

    K^0 = sum_b beta_b h_b h_b^T,   h_b = (e_i - e_k) (x) n_b,   beta_b = V_i V_k c w / |xi|,

and beta_b depends on bond b alone (its length, influence, partial volume and its ends' materials),
so breaking the bonds B changes K^0 by exactly  -H_B^T diag(beta_B) H_B  (`BondChange`). That is
what a coarse level applies as a low-rank update (issue 23 section 2: the same rank-one terms when
both ends are retained, a Woodbury update through K_ff otherwise). `stiffness()` reassembles K^0 from
the intact bonds (the same entries as a fresh assembly, exactly symmetric); `BondChange.apply(K)`
subtracts the terms instead (equal to round-off; tests compare both).

A bond's stretch is linearized as everywhere in peri_cg: s_b = n_b . (u_k - u_i) / |xi_b| = (h_b . u) / -|xi_b|
with u the interleaved DOF vector.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from peri_cg.errors import InputError
from peri_cg.model import pieces
from peri_cg.model.assembly import stiffness, stiffness_parts
from peri_cg.model.bonds import Bonds


@dataclasses.dataclass(frozen=True, eq=False)
class BondChange:
    """Bonds removed at once: their indices into the BondSet and the rank-one terms K^0 loses.

    H      (len(bonds), N dof) rows h_b;  beta  (len(bonds),) their coefficients;  pairs (len(bonds), 2)
    The change of K^0 is  -H^T diag(beta) H  (rank len(bonds) at most).
    """

    bonds: np.ndarray
    pairs: np.ndarray
    H: sp.csr_matrix
    beta: np.ndarray

    @property
    def rank(self) -> int:
        return len(self.bonds)

    def delta(self) -> sp.csr_matrix:
        """The change of K^0: -H^T diag(beta) H."""
        return sp.csr_matrix(-(self.H.T @ sp.diags(self.beta) @ self.H))

    def apply(self, K: sp.spmatrix) -> sp.csr_matrix:
        """K plus the change (the bonds' terms subtracted)."""
        out = sp.csr_matrix(K + self.delta())
        out.sort_indices()
        return out


class BondSet:
    """The bonds of a body (after any scene cracks) and which of them are still intact.

    body, bonds, materials, mixing  as for model.assembly.stiffness; only a bond-based law (a
    diffusion law would assemble too, but has no stretch: damage/criteria.py refuses it first).
    """

    def __init__(self, body, bonds: Bonds, materials, mixing: str = "harmonic"):
        self.body, self.bonds, self.materials, self.mixing = body, bonds, materials, mixing
        parts = stiffness_parts(body, bonds, materials, mixing)
        if parts.H.shape[0] != bonds.n_bonds:
            raise InputError("BondSet needs a bond-based law: an LPS K^0 is not one rank-one term per bond "
                             "(damage/criteria.py LPS_REFUSAL)")
        self.H, self.beta = parts.H, parts.s
        self.dof = parts.H.shape[1] // body.n_nodes
        xi = bonds.vectors(body.points)
        self.length = np.linalg.norm(xi, axis=1)
        self.unit = xi / self.length[:, None]
        self.intact = np.ones(bonds.n_bonds, dtype=bool)
        self.total_per_node = bonds.family_sizes(body.n_nodes)
        self._loose = None      # (tolerance, intact then, {node: pinned components}): loose_directions' cache

    @property
    def n_bonds(self) -> int:
        return self.bonds.n_bonds

    @property
    def n_broken(self) -> int:
        return int(self.bonds.n_bonds - np.count_nonzero(self.intact))

    def stretch(self, u: np.ndarray) -> np.ndarray:
        """Linearized stretch of every bond (broken ones too) under u ((N, dof) or (N dof,))."""
        return -(self.H @ np.asarray(u, dtype=float).reshape(-1)) / self.length

    def change(self, indices) -> BondChange:
        """The rank-one terms of these bonds (no state changes): what removing them subtracts."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        return BondChange(idx, self.bonds.pairs[idx], self.H[idx], self.beta[idx])

    def remove(self, indices) -> BondChange:
        """Break these intact bonds (for good); returns the change of K^0 they cause."""
        idx = np.unique(np.asarray(indices, dtype=np.int64).reshape(-1))
        if len(idx) and (idx.min() < 0 or idx.max() >= self.n_bonds):
            raise InputError(f"bond indices must lie in 0..{self.n_bonds - 1}")
        if not self.intact[idx].all():
            raise InputError(f"bonds {idx[~self.intact[idx]][:8].tolist()} are already broken")
        self.intact[idx] = False
        return self.change(idx)

    def intact_bonds(self) -> Bonds:
        return self.bonds.keep(self.intact)

    def stiffness(self) -> sp.csr_matrix:
        """K^0 of the intact bonds, assembled afresh (model.assembly.stiffness)."""
        return stiffness(self.body, self.intact_bonds(), self.materials, self.mixing)

    def pieces(self) -> np.ndarray:
        """The piece of every node in the graph of the intact bonds."""
        return pieces.from_pairs(self.body.n_nodes, self.bonds.pairs[self.intact])

    def loose_directions(self, tolerance: float = 1e-10) -> list[tuple[np.ndarray, int]]:
        """(nodes, component) pairs that pin every node-local mechanism of the intact bonds.

        A node whose intact bonds do not span R^d (all along one line, or one plane in 3D; none at
        all) has a null vector z of K^0 at it alone: z is orthogonal to each of its bonds, so H z = 0
        and no bond's stretch nor any reaction depends on it. Prescribing u = 0 in the components
        chosen by a pivoted QR of the null directions removes it exactly. Its block is
        B_i = sum_b beta_b n_b n_b^T over its intact bonds; a direction is null below
        `tolerance` times the block's largest eigenvalue. Only the nodes of bonds broken since the
        last call are looked at again (a quasi-static run asks after every solve)."""
        d, n = self.body.dim, self.body.n_nodes
        if self.dof != d:
            return []
        cache = self._loose
        if cache is None or cache[0] != tolerance:
            nodes, loose = np.arange(n), {}
        else:
            nodes, loose = np.unique(self.bonds.pairs[cache[1] != self.intact]), cache[2]
        if len(nodes):
            self._look_again(nodes, tolerance, loose)
        self._loose = (tolerance, self.intact.copy(), loose)
        out = {a: [] for a in range(d)}
        for i in sorted(loose):
            for a in loose[i]:
                out[a].append(i)
        return [(np.array(nodes, dtype=np.int64), a) for a, nodes in out.items() if nodes]

    def _look_again(self, nodes: np.ndarray, tolerance: float, loose: dict) -> None:
        """loose[i] = the pinned components of node i's mechanism, for every i in `nodes` (sorted)."""
        import scipy.linalg

        d = self.body.dim
        where = np.full(self.body.n_nodes, -1, dtype=np.int64)
        where[nodes] = np.arange(len(nodes))
        at = where[self.bonds.pairs]
        chosen = self.intact & (at >= 0).any(axis=1)
        at, unit, beta = at[chosen], self.unit[chosen], self.beta[chosen]
        block = np.zeros((len(nodes), d, d))
        outer = beta[:, None, None] * unit[:, :, None] * unit[:, None, :]
        for end in (0, 1):
            mine = at[:, end] >= 0
            np.add.at(block, at[mine, end], outer[mine])
        values, vectors = np.linalg.eigh(block)
        top = values[:, -1:]
        null = values <= tolerance * top
        for i in set(loose).intersection(nodes.tolist()):
            del loose[i]
        for j in np.flatnonzero(null.any(axis=1) & (top[:, 0] > 0)):
            Z = vectors[j][:, null[j]]                          # (d, r) null directions of node nodes[j]
            _, _, pivots = scipy.linalg.qr(Z.T, pivoting=True)
            loose[int(nodes[j])] = [int(a) for a in pivots[:Z.shape[1]]]

    def damage(self) -> np.ndarray:
        """Per node: the fraction of its bonds (those of the scene, after its cracks) now broken."""
        broken = np.bincount(self.bonds.pairs[~self.intact].ravel(), minlength=self.body.n_nodes)
        total = self.total_per_node
        return np.divide(broken, total, out=np.zeros(len(total)), where=total > 0)
