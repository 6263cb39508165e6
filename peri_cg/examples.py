"""The catalogue of example bodies shared by the tests, the studies, the benchmarks and the docs.

Static examples are an `Example`: body, bonds, laws (`materials`), boundary value problem, size
(the body's x extent), and what a crack left (its segment, a note, a piece cut loose):

composite_bar_crack  the seed's case: a 2D bar with a stiff layer and an edge crack at mid-length,
                     clamped at the left end and pulled at the right end; `level0_stiffness` is its K^0
block                a 1D bar, 2D plate or 3D block of `shape` grid nodes at spacing h, the left
                     `clamp` node columns clamped, the right ones pulled by pull * length along x.
                     Material 1 (laws `bb(contrast)`) is chosen by a region of the points scaled to
                     the unit box (`layer`, `inclusion`, `inclusion3d`, `segment1d`); cracks
                     (`ring_crack`, `bar_crack`) cut bonds and may leave a piece loose. Thickness (2D)
                     and area (1D) scale with h: the same shape at another h is the same problem in
                     other units.

The dynamic example is a `Lattice` (`scalar_lattice`): a square 2D lattice of free nodes inside a
clamped collar with a scalar nonlocal operator, its level-0 free system and the split of level 1.
"""
from __future__ import annotations

import dataclasses

import numpy as np

import peri_cg as pc
from peri_cg import coarsening as cg
from peri_cg.dynamics import kernels as kr
from peri_cg.dynamics.loads import Load
from peri_cg.dynamics.systems import LinearSystem, free_system
from peri_cg.solvers.problem import Displacement, Force, Problem

E0 = 1.0e9      # Young's modulus of the matrix material (Pa)


@dataclasses.dataclass(frozen=True, eq=False)
class Example:
    body: pc.Body
    bonds: pc.Bonds
    materials: object
    problem: Problem
    size: float                             # the body's length (x extent)
    crack: pc.SegmentCrack | None = None    # the crack of composite_bar_crack
    note: str = ""                          # what a crack of `block` cut
    piece_nodes: np.ndarray | None = None   # a piece cut fully loose by a crack of `block`


def level0_stiffness(example: Example):
    """K^0 of an example (scipy CSR)."""
    return pc.stiffness(example.body, example.bonds, example.materials)


# --- the seed's composite bar -------------------------------------------------------------------

def composite_bar_crack(spacing: float = 0.025, length: float = 4.0, height: float = 1.0,
                        contrast: float = 10.0, horizon_factor: float = 3.015, pull: str = "displacement",
                        crack_depth: float = 0.3) -> Example:
    """Bar [0, length] x [0, height] (plane stress, bond-based), stiff layer 0.4 <= y/height <= 0.6
    with `contrast` times the matrix modulus, a crack from the bottom at mid-length, left end
    (3 node columns) clamped, right end pulled by a displacement of 1e-3 length or a total force.
    """
    body = pc.grid([length, height], spacing)
    stiff = pc.Box([0.0, 0.4 * height], [length, 0.6 * height])
    body = body.with_materials([(stiff, 1)])
    crack = pc.SegmentCrack([0.5 * length, 0.0], [0.5 * length, crack_depth * height])
    bonds = pc.cut(body, pc.find_bonds(body, horizon_factor * spacing), [crack])
    ends = 3 * spacing
    left = body.select(pc.Box([0.0, 0.0], [ends, height]))
    right = body.select(pc.Box([length - ends, 0.0], [length, height]))
    if pull == "displacement":
        pulled = Displacement("right", right, [1e-3 * length, None])
    else:
        pulled = Force("right", right, total=[1.0e3, 0.0])
    problem = Problem([Displacement("left", left, [0.0, 0.0]), pulled], body.volumes, 2, body.points)
    return Example(body, bonds, bb(contrast), problem, length, crack=crack)


# --- grid bars, plates and blocks ---------------------------------------------------------------

def block(shape, h=0.03, horizon=3.015, laws=None, region=None, offset=0.0, crack=None, pull=1e-3,
          clamp=2, thickness_per_h=10.0, pulled_end=None) -> Example:
    """A 1D bar, 2D plate or 3D block of `shape` nodes, spacing h, horizon `horizon` h.

    laws      {0: law, 1: law} (default: bond-based E0); region: material 1, a function of
              the points scaled to the unit box (x / length, y / length ...)
    offset    coordinates offset by offset * length along every axis
    crack     a function (body, bonds) -> (bonds, note, loose piece nodes or None)
    Left `clamp` node columns clamped, right `clamp` columns pulled by pull * length along x
    (other components free); `pulled_end` (a node column) moves the pulled columns inwards.
    Thickness (2D) / area (1D) scale with h, so that the same shape at another h is the same
    problem in other units.
    """
    shape = tuple(shape)
    dim = len(shape)
    length = shape[0] * h
    t = thickness_per_h * h
    origin = np.full(dim, offset * length)
    body = pc.grid(np.asarray(shape, float) * h, h, origin=origin, thickness=t, area=t * t)
    if region is not None:
        unit = lambda points: region((points - origin) / length)  # noqa: E731
        body = body.with_materials([(unit, 1)])
    laws = laws or {0: pc.BondBased(youngs_modulus=E0)}
    bonds = pc.find_bonds(body, horizon * h)
    note, loose = "", None
    if crack is not None:
        bonds, note, loose = crack(body, bonds)
    column = cg.lattice_index(body)[:, 0]
    left = np.flatnonzero(column < clamp)
    end = shape[0] if pulled_end is None else pulled_end
    right = np.flatnonzero((column >= end - clamp) & (column < end))
    dof = 1 if isinstance(laws[0], pc.Diffusion) or dim == 1 else dim
    conditions = [Displacement("left", left, [0.0] * dof),
                  Displacement("right", right, [pull * length] + [None] * (dof - 1))]
    problem = Problem(conditions, body.volumes, dof, body.points)
    return Example(body, bonds, laws, problem, length, note=note, piece_nodes=loose)


def layer(points):        # a stiff band 0.4 <= y/height <= 0.6 from end to end (2D: height = length/2)
    return (points[:, 1] >= 0.2) & (points[:, 1] <= 0.3)


def inclusion(points):    # a stiff disc of radius 0.15 length at the centre of a 2:1 plate
    return np.sum((points - [0.5, 0.25]) ** 2, axis=1) <= 0.15**2


def inclusion3d(points):  # a stiff ball at the centre of a 2:1:1 block
    return np.sum((points - [0.5, 0.25, 0.25]) ** 2, axis=1) <= 0.15**2


def segment1d(points):    # the middle fifth of a bar
    return (points[:, 0] >= 0.4) & (points[:, 0] <= 0.6)


def bb(contrast):
    """Bond-based laws: material 0 with E0, material 1 `contrast` times stiffer."""
    return {0: pc.BondBased(youngs_modulus=E0), 1: pc.BondBased(youngs_modulus=contrast * E0)}


def ring_crack(lo, hi, left_bonds=0, nx=64):
    """Cracks around the box of node indices lo..hi (inclusive) of a 2D plate; `left_bonds` of the
    cut bonds are put back (1: one bond on the right side; 3: one on each of three sides)."""
    def crack(body, bonds):
        h = body.h
        o = body.points.min(axis=0) - 0.5 * h
        (x0, y0), (x1, y1) = o + np.asarray(lo) * h, o + (np.asarray(hi) + 1) * h
        ring = [pc.SegmentCrack([x0, y0], [x1, y0]), pc.SegmentCrack([x1, y0], [x1, y1]),
                pc.SegmentCrack([x1, y1], [x0, y1]), pc.SegmentCrack([x0, y1], [x0, y0])]
        p, q = body.points[bonds.pairs[:, 0]], body.points[bonds.pairs[:, 1]]
        crossing = np.zeros(bonds.n_bonds, dtype=bool)
        for c in ring:
            crossing |= c.cuts(p, q)
        node = lambda i, j: i + nx * j  # noqa: E731
        mid_x, mid_y = (lo[0] + hi[0]) // 2, (lo[1] + hi[1]) // 2
        back = [(node(hi[0], mid_y), node(hi[0] + 1, mid_y)),      # right side, horizontal
                (node(mid_x, hi[1]), node(mid_x, hi[1] + 1)),      # top side, vertical
                (node(lo[0], lo[1] + 1), node(lo[0] - 1, lo[1] + 1))][:left_bonds]  # left side
        kept = np.zeros(bonds.n_bonds, dtype=bool)
        for a, b in back:
            k = np.flatnonzero((bonds.pairs[:, 0] == min(a, b)) & (bonds.pairs[:, 1] == max(a, b)))
            assert len(k) == 1 and crossing[k[0]], (a, b)
            kept[k[0]] = True
        index = cg.lattice_index(body)
        inside = np.all((index >= lo) & (index <= hi), axis=1)
        note = f"{crossing.sum() - kept.sum()} bonds cut, {kept.sum()} left"
        return bonds.keep(~crossing | kept), note, (np.flatnonzero(inside) if left_bonds == 0 else None)
    return crack


def bar_crack(at, left_bonds=0):
    """A 1D bar cut at x = at * length; `left_bonds` of the cut bonds put back (the shortest)."""
    def crack(body, bonds):
        x = body.points[:, 0]
        position = x.min() - 0.5 * body.h + at * (x.max() - x.min() + body.h)
        crossing = pc.PointCrack(position).cuts(body.points[bonds.pairs[:, 0]], body.points[bonds.pairs[:, 1]])
        kept = np.zeros(bonds.n_bonds, dtype=bool)
        if left_bonds:
            cut = np.flatnonzero(crossing)
            length = np.abs(x[bonds.pairs[cut, 1]] - x[bonds.pairs[cut, 0]])
            kept[cut[np.argsort(length, kind="stable")[:left_bonds]]] = True
        note = f"{crossing.sum() - kept.sum()} bonds cut, {kept.sum()} left"
        loose = np.flatnonzero(x > position) if left_bonds == 0 else None
        return bonds.keep(~crossing | kept), note, loose
    return crack


# --- the dynamic lattice ------------------------------------------------------------------------

@dataclasses.dataclass(eq=False)
class Lattice:
    body: pc.Body
    hierarchy: cg.Hierarchy
    system: LinearSystem          # level 0 on the free nodes
    free: np.ndarray
    split: kr.Split               # level 1
    centre: int                   # level-0 node id

    def point_load(self, function) -> Load:
        """A unit load on the centre node (free DOF numbering) times function(t)."""
        pattern = np.zeros(self.system.n)
        pattern[np.searchsorted(self.free, self.centre)] = 1.0
        return Load(pattern, function)

    def level_masses(self) -> np.ndarray:
        """Level 1's aggregated lumped masses on its free nodes (the split's coarse order)."""
        return self.hierarchy.nodal_mass(1)[np.isin(self.hierarchy[1].nodes, self.free)]


def scalar_lattice(n: int = 16, collar: int = 3, horizon: float = 3.0, law=None) -> Lattice:
    """A square 2D lattice (spacing 1) of n x n free nodes inside a clamped collar of `collar` node
    layers, a scalar nonlocal operator (`law`, default Diffusion: used as a wave operator with
    central differences, or as heat conduction), horizon `horizon`, level 1 keeping every other
    node (and the collar); its level-0 free system, the split of level 1 and the retained free
    node nearest the centre."""
    side = n + 2 * collar
    body = pc.grid([float(side)] * 2, 1.0)
    law = law or pc.Diffusion(1.0)
    K = pc.stiffness(body, pc.find_bonds(body, horizon * (1 + 1e-9)), law)
    index = cg.lattice_index(body)
    clamped = np.flatnonzero(np.any((index < collar) | (index >= side - collar), axis=1))
    M = pc.lumped_mass(body, law)
    hierarchy = cg.coarsen(body, K, 1, 1, keep=clamped, mass=M)
    system, free = free_system(K, M, clamped, label="level 0")
    retained = np.setdiff1d(hierarchy[1].nodes, clamped)
    centre = retained[np.argmin(np.linalg.norm(body.points[retained] - body.points.mean(axis=0), axis=1))]
    return Lattice(body, hierarchy, system, free, kr.level_split(hierarchy, 1, system, free), int(centre))
