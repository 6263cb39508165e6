"""Linearized stiffness K and lumped mass M from a body, its bonds and material laws (scipy).

Sign and scaling convention: the discrete equilibrium at node i is
    L_i + b_i = 0,   L_i = sum_k C(x_i, x_k) (u_k - u_i) V_k,
and K is assembled so that (K u)_i = -V_i L_i. K is then symmetric positive semi-definite and
1/2 u^T K u is the total strain energy sum_i V_i W_i. DOFs are node-major and interleaved:
DOF ``dof * i + a`` is component a of node i.

Everything is vectorized over bonds (numpy, scipy.sparse); no Python loop over nodes or bonds.
`rows` = (first, stop) restricts the result to the rows of nodes first..stop-1 (each MPI rank
assembles its own rows; the entries are the same as in the full matrix).
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import scipy.sparse as sp

from .body import Body
from .bonds import Bonds
from .materials import LPS, BondBased, Diffusion, dofs_per_node, influence, mix, resolve

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, eq=False)
class Directed:
    """Every bond in both directions (i -> k and k -> i), with its geometry.

    i, k    (2 n_bonds,) centre node and neighbour
    xi      (2 n_bonds, d) x_k - x_i;  length |xi|;  unit xi / |xi|
    w       influence w(|xi|);  vk  neighbour volume V_k times the partial-volume weight
    """

    i: np.ndarray
    k: np.ndarray
    xi: np.ndarray
    length: np.ndarray
    unit: np.ndarray
    w: np.ndarray
    vk: np.ndarray

    @property
    def n_undirected(self) -> int:
        return len(self.i) // 2


def directed(body: Body, bonds: Bonds, influence_spec="constant") -> Directed:
    p0, p1 = bonds.pairs[:, 0], bonds.pairs[:, 1]
    i, k = np.concatenate([p0, p1]), np.concatenate([p1, p0])
    xi = body.points[k] - body.points[i]
    length = np.linalg.norm(xi, axis=1)
    weight = np.concatenate([bonds.weights, bonds.weights])
    return Directed(i, k, xi, length, xi / length[:, None], influence(influence_spec, length, bonds.horizon),
                    body.volumes[k] * weight)


def node_constants(body: Body, laws: dict, getter) -> np.ndarray:
    """Per-node array of a material constant (`getter(law)`), looked up by material id."""
    table = np.zeros(int(body.material.max()) + 1)
    for mat_id, law in laws.items():
        table[mat_id] = getter(law)
    return table[body.material]


def weighted_volume(body: Body, geom: Directed) -> np.ndarray:
    """m_i = sum_k w |xi|^2 V_k of each family (LPS)."""
    return np.bincount(geom.i, weights=geom.w * geom.length**2 * geom.vk, minlength=body.n_nodes)


def bond_coefficients(body: Body, bonds: Bonds, laws: dict, geom: Directed, mixing: str) -> np.ndarray:
    """Scalar coefficient of each undirected bond in the energy sum_b beta_b (n . eta)^2 / 2.

    Bond-based: V_i V_k c w / |xi| (a scalar bond conductance for diffusion);
    LPS (deviatoric-like part): V_i V_k w (alpha_i + alpha_k).
    """
    nb = bonds.n_bonds
    i, k, w, r = geom.i[:nb], geom.k[:nb], geom.w[:nb], geom.length[:nb]
    vol = body.volumes[i] * body.volumes[k] * bonds.weights
    law = next(iter(laws.values()))
    if isinstance(law, LPS):
        alpha = node_constants(body, laws, lambda l: l.family_constants(body.dim)[1]) / weighted_volume(body, geom)
        return vol * w * (alpha[i] + alpha[k])
    c = node_constants(body, laws, lambda l: l.bond_constant(body.dim, bonds.horizon, body.section))
    return vol * mix(c[i], c[k], mixing) * w / r


def pair_matrix(n_nodes: int, pairs: np.ndarray, coef: np.ndarray, unit: np.ndarray | None,
                rows: tuple[int, int] | None = None) -> sp.csr_matrix:
    """sum_b coef_b (e_i - e_k)(e_i - e_k)^T (x) (n n^T), n = unit_b (scalar if unit is None)."""
    r0, r1 = rows or (0, n_nodes)
    nr = r1 - r0
    i, k = np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])
    c = np.concatenate([coef, coef])
    if unit is None:
        blocks = c[:, None, None]
    else:
        u = np.concatenate([unit, unit])
        blocks = c[:, None, None] * (u[:, :, None] * u[:, None, :])
    if rows is not None:
        own = (i >= r0) & (i < r1)
        i, k, blocks = i[own], k[own], blocks[own]
    dof = blocks.shape[1]
    local = i - r0
    diag = np.empty((nr, dof, dof))
    for a in range(dof):
        for b in range(dof):
            diag[:, a, b] = np.bincount(local, weights=blocks[:, a, b], minlength=nr)
    block_row = np.concatenate([local, np.arange(nr)])
    block_col = np.concatenate([k, np.arange(r0, r1)])
    data = np.concatenate([-blocks, diag])
    order = np.lexsort((block_col, block_row))
    indptr = np.concatenate([[0], np.cumsum(np.bincount(block_row, minlength=nr))])
    bsr = sp.bsr_matrix((data[order], block_col[order], indptr), shape=(nr * dof, n_nodes * dof))
    return bsr.tocsr()


def dilatation_operator(body: Body, geom: Directed) -> sp.csr_matrix:
    """G with (G u)_i = theta_i = (d/m_i) sum_k w |xi| V_k n . (u_k - u_i): (N, N d)."""
    d, n = body.dim, body.n_nodes
    m = weighted_volume(body, geom)
    g = (d / m[geom.i] * geom.w * geom.length * geom.vk)[:, None] * geom.unit  # (nd, d)
    comps = np.arange(d)
    rows = np.repeat(geom.i, d)
    cols_k = (d * geom.k[:, None] + comps).ravel()
    cols_i = (d * geom.i[:, None] + comps).ravel()
    G = sp.coo_matrix((np.concatenate([g.ravel(), -g.ravel()]),
                       (np.concatenate([rows, rows]), np.concatenate([cols_k, cols_i]))), shape=(n, n * d))
    return G.tocsr()


def stiffness(body: Body, bonds: Bonds, materials, mixing: str = "harmonic",
              rows: tuple[int, int] | None = None) -> sp.csr_matrix:
    """Stiffness K (or the conductance matrix for `Diffusion`), (N dof, N dof) or the given rows."""
    laws = resolve(materials, body.material)
    law = next(iter(laws.values()))
    geom = directed(body, bonds, law.influence)
    nb = bonds.n_bonds
    coef = bond_coefficients(body, bonds, laws, geom, mixing)
    unit = None if isinstance(law, Diffusion) else geom.unit[:nb]
    K = pair_matrix(body.n_nodes, bonds.pairs, coef, unit, rows)
    if isinstance(law, LPS):
        # Dilatation part: sum over families j of V_j a_j g_j g_j^T, i.e. G^T diag(V a) G.
        a = node_constants(body, laws, lambda l: l.family_constants(body.dim)[0])
        G = dilatation_operator(body, geom)
        Gt = G.T.tocsr() if rows is None else G.tocsc()[:, rows[0] * body.dim:rows[1] * body.dim].T.tocsr()
        K = K + Gt @ sp.diags(body.volumes * a) @ G
    K = sp.csr_matrix(K)
    K.sort_indices()
    return K


def lumped_mass(body: Body, materials) -> np.ndarray:
    """Diagonal of the lumped mass (heat capacity for diffusion): rho_i V_i per DOF."""
    laws = resolve(materials, body.material)
    dof = dofs_per_node(next(iter(laws.values())), body.dim)
    rho = node_constants(body, laws, lambda l: l.density)
    return np.repeat(rho * body.volumes, dof)


def rigid_body_modes(points: np.ndarray, dof: int) -> np.ndarray:
    """Orthonormal basis of the rigid motions, (N dof, n_modes): translations and rotations.

    For a scalar field (dof = 1) the only mode is the constant. Rotations are about the centroid.
    """
    n, d = points.shape
    if dof == 1:
        modes = [np.ones(n)]
    else:
        x = points - points.mean(axis=0)
        modes = []
        for a in range(d):
            t = np.zeros((n, d))
            t[:, a] = 1.0
            modes.append(t.ravel())
        for a, b in ([(0, 1)] if d == 2 else [(0, 1), (1, 2), (0, 2)] if d == 3 else []):
            r = np.zeros((n, d))
            r[:, a], r[:, b] = -x[:, b], x[:, a]
            modes.append(r.ravel())
    Q, _ = np.linalg.qr(np.stack(modes, axis=1))
    return Q
