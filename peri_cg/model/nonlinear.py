"""Geometric nonlinearity: the internal force of the bond-based and LPS laws at a finite
displacement u and their tangent stiffness about u (docs/nonlinear.md).

Both laws are hyperelastic in the bond extensions e_b = |Y_b| - |xi_b|, Y = xi + u_k - u_i, with
the constants peri_cg assembles K from (assembly.py, materials.py). The total strain energy is

    bond-based  E(u) = sum_b beta_b e_b^2 / 2                     (beta_b = V_i V_k c w / |xi|)
    LPS         E(u) = sum_b beta_b e_b^2 / 2 + sum_i V_i a_i theta_i^2 / 2

(LPS: beta_b = V_i V_k w (alpha_i + alpha_k), theta_i = (d/m_i) sum_k w |xi| e_k V_k, a = kappa -
alpha m / d^2: the identity of docs/theory.md section 5 holds for any extensions, so this is the
nonlinear LPS energy exactly, not only its linearization). With it

    F(u) = dE/du = -V_i L_i(u)        (L of forces.internal_force; F(0) = 0)
    T(u) = d^2E/du^2 = H(u)^T diag(s) H(u) + sum_b g_b (e_i - e_k)(e_i - e_k)^T (x) (I - M M^T)

where H(u) is assembly's H (the bond rows and, for LPS, the dilatation rows G) with the deformed
direction M = Y / |Y| in place of n = xi / |xi|, s the same coefficients as K, and g_b = f_b / |Y_b|
the bond's force magnitude over its deformed length (the geometric stiffness):
f_b = beta_b e_b (+ V_i V_k w |xi| d (a_i theta_i / m_i + a_k theta_k / m_k) for LPS). At u = 0,
M = n and f_b = 0, so T(0) = K. T is symmetric; a rigid motion of the deformed body (x + u)
leaves every e_b unchanged, so its infinitesimal rotations and translations about x + u are in
the nullspace of T(u) wherever F(u) = 0, and F is objective (a finite rotation of x + u rotates F).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from peri_cg.errors import InputError, NumericalError
from peri_cg.model.assembly import (_block_structure, _lps_rows, _pair_coefficients, bond_coefficients, directed,
                                    node_constants, weighted_volume)
from peri_cg.model.body import Body
from peri_cg.model.bonds import Bonds
from peri_cg.model.materials import LPS, Diffusion, resolve


@dataclasses.dataclass(frozen=True, eq=False)
class Deformed:
    """The state of every bond at a displacement u: what the force and the tangent share.

    stretched  |Y| per undirected bond;  extension  e = |Y| - |xi|;  M  Y / |Y|;
    force  f_b (the bond's force magnitude, > 0 in tension);  H, s  the rows and coefficients of
    the material part H^T diag(s) H;  theta  the LPS dilatation per node (None for bond-based).
    """

    body: Body
    bonds: Bonds
    stretched: np.ndarray
    extension: np.ndarray
    M: np.ndarray
    force: np.ndarray
    H: sp.csr_matrix
    s: np.ndarray
    theta: np.ndarray | None

    def energy(self) -> float:
        """E(u): the bond part sum_b beta_b e_b^2 / 2 (+ sum_i V_i a_i theta_i^2 / 2 for LPS)."""
        nb = self.bonds.n_bonds
        e = self.extension
        energy = 0.5 * float(np.sum(self.s[len(self.s) - nb:] * e * e))
        if self.theta is not None:
            energy += 0.5 * float(np.sum(self.s[:len(self.theta)] * self.theta**2))
        return energy

    def internal_force(self) -> np.ndarray:
        """F(u) = dE/du, (N d,): the force each node exerts on the body's bonds (K u at small u)."""
        n, d = self.body.n_nodes, self.body.dim
        i, k = self.bonds.pairs[:, 0], self.bonds.pairs[:, 1]
        pull = self.force[:, None] * self.M  # on node k: +f M, on node i: -f M
        F = np.stack([np.bincount(k, weights=pull[:, a], minlength=n) - np.bincount(i, weights=pull[:, a], minlength=n)
                      for a in range(d)], axis=1)
        return F.ravel()

    def tangent(self) -> sp.csr_matrix:
        """T(u) = d^2E/du^2, sparse CSR with sorted indices (the pattern of K plus the bond blocks)."""
        H, s = self.H, self.s
        sH = sp.csr_matrix((H.data * np.repeat(s, np.diff(H.indptr)), H.indices, H.indptr), shape=H.shape)
        T = H.T.tocsr() @ sH
        geometric = self.force / self.stretched  # g_b: the bond's stress over its deformed length
        d = self.body.dim
        blocks = geometric[:, None, None] * (np.eye(d)[None] - self.M[:, :, None] * self.M[:, None, :])
        T = sp.csr_matrix(T + bond_block_matrix(self.body.n_nodes, self.bonds.pairs, blocks))
        T.sort_indices()
        return T


def bond_block_matrix(n_nodes: int, pairs: np.ndarray, blocks: np.ndarray) -> sp.csr_matrix:
    """sum_b (e_i - e_k)(e_i - e_k)^T (x) B_b for symmetric d x d blocks B_b (n_bonds, d, d), as
    assembly.pair_matrix builds it for B_b = coef n n^T (BSR from one sort, then CSR)."""
    nb, d = blocks.shape[0], blocks.shape[1]
    i, k = np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])
    indptr, block_col, source = _block_structure(n_nodes, i, k, None)
    table = np.empty((nb + n_nodes, d, d))
    table[:nb] = -blocks
    for a in range(d):
        for b in range(d):
            table[nb:, a, b] = np.bincount(i, weights=np.concatenate([blocks[:, a, b]] * 2), minlength=n_nodes)
    entry = np.where(source >= nb, source - nb, source)
    return sp.bsr_matrix((table[entry], block_col, indptr), shape=(n_nodes * d, n_nodes * d)).tocsr()


def deformed(body: Body, bonds: Bonds, materials, u: np.ndarray, mixing: str = "harmonic") -> Deformed:
    """The bonds' state at displacement u ((N, d) or (N d,)) for a bond-based or LPS law."""
    laws = resolve(materials, body.material)
    law = next(iter(laws.values()))
    if isinstance(law, Diffusion):
        raise InputError("diffusion is linear: its tangent is K at every state (peri_cg.stiffness); the "
                         "nonlinear force and tangent are for the BondBased and LPS laws")
    n, d, nb = body.n_nodes, body.dim, bonds.n_bonds
    u = np.asarray(u, dtype=float)
    if u.size != n * d:
        raise InputError(f"u has {u.size} entries; a body of {n} nodes in {d}D needs {n * d} ((N, d) or (N d,))")
    u = u.reshape(n, d)
    geom = directed(body, bonds, law.influence)
    Y = geom.xi[:nb] + u[bonds.pairs[:, 1]] - u[bonds.pairs[:, 0]]
    stretched = np.linalg.norm(Y, axis=1)
    if not np.all(stretched > 0):
        b = int(np.flatnonzero(~(stretched > 0))[0])
        raise NumericalError(f"bond {b} (nodes {bonds.pairs[b].tolist()}) has zero deformed length: its direction, "
                             f"force and tangent are undefined at this displacement")
    M = Y / stretched[:, None]
    e = stretched - geom.length[:nb]
    if isinstance(law, LPS):
        beta = bond_coefficients(body, bonds, laws, geom, mixing)
        m = weighted_volume(body, geom)
        theta = d / m * np.bincount(geom.i, weights=geom.w * geom.length * np.concatenate([e, e]) * geom.vk,
                                    minlength=n)
        a = node_constants(body, laws, lambda l: l.family_constants(d)[0])
        # dE_dil/de_b, from both families the bond is in: V_i V_k wt w |xi| d (a_i theta_i / m_i + a_k theta_k / m_k).
        i, k = bonds.pairs[:, 0], bonds.pairs[:, 1]
        per_node = a * theta * d / m
        dilatation = (body.volumes[i] * body.volumes[k] * bonds.weights * geom.w[:nb] * geom.length[:nb]
                      * (per_node[i] + per_node[k]))
        H = _lps_rows(body, bonds, dataclasses.replace(geom, unit=np.concatenate([M, -M])))
        return Deformed(body, bonds, stretched, e, M, beta * e + dilatation, H,
                        np.concatenate([body.volumes * a, beta]), theta)
    beta = _pair_coefficients(body, bonds, laws, geom.length[:nb], geom.w[:nb], mixing)
    values = np.stack([M, -M], axis=1).reshape(nb, 2 * d)
    columns = (d * bonds.pairs[:, :, None] + np.arange(d)).reshape(nb, 2 * d)
    H = sp.csr_matrix((values.ravel(), columns.ravel(), 2 * d * np.arange(nb + 1)), shape=(nb, n * d))
    return Deformed(body, bonds, stretched, e, M, beta * e, H, beta, None)


def internal_force(body: Body, bonds: Bonds, materials, u: np.ndarray, mixing: str = "harmonic") -> np.ndarray:
    """F(u) = dE/du = -V_i L_i(u), (N d,): equilibrium is F(u) = f (the load vector of K u = f)."""
    return deformed(body, bonds, materials, u, mixing).internal_force()


def tangent(body: Body, bonds: Bonds, materials, u: np.ndarray, mixing: str = "harmonic") -> sp.csr_matrix:
    """The tangent stiffness T(u) = dF/du about displacement u (scipy CSR); T(0) = stiffness(...)."""
    return deformed(body, bonds, materials, u, mixing).tangent()


def strain_energy(body: Body, bonds: Bonds, materials, u: np.ndarray, mixing: str = "harmonic") -> float:
    """E(u), the total strain energy whose gradient is `internal_force` (for line searches and tests)."""
    return deformed(body, bonds, materials, u, mixing).energy()
