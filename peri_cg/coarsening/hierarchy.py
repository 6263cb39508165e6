"""A multilevel hierarchy: which levels exist, when each is built, and what they hold (any method).

Level 0 is the finest. `coarsen` chooses the node sets and volumes of every level at once
(coarsening/selection.py) and hands the building of each level's operator to a coarsening method
(coarsening/methods.py): the `Hierarchy` decides only which levels exist and when each is built
(``hierarchy[m]`` builds level m on first use, so a study that solves only on level 3 with the
exact method with schur_from = "level_0" factors K^0 once). Transfers between levels, refinement of a coarse solution
and masses are asked of the method's transfer objects (coarsening/base.py).

    C^m(x, q) = -K^m_xq / (V^m_x V^m_q)   (3x3, 2x2 or 1x1 block: the coarsened micromodulus)

Masses: the lumped mass of level m aggregates the level-0 nodal masses to the nearest retained
node, like the volumes (total mass conserved across levels and materials); the consistent
(Galerkin) mass is S^T M^0 S with S the transfer from level m to level 0.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from peri_cg.coarsening.base import Coarsener, Transfer
from peri_cg.coarsening.layout import Replicated
from peri_cg.coarsening.methods import DEFAULT_METHOD, make
from peri_cg.coarsening.selection import DEFAULT_FLOATING, Selection, level_nodes
from peri_cg.errors import InputError
from peri_cg.linalg.operator import LevelOperator, SparseOperator, as_operator
from peri_cg.model import pieces
from peri_cg.model.body import Body, Region, select

log = logging.getLogger(__name__)


@dataclasses.dataclass(eq=False)
class Level:
    """One level of a hierarchy.

    index     m (0 = finest)
    nodes     (n_m,) indices of this level's nodes into level 0, increasing
    volumes   (n_m,) level-m volumes
    operator  K^m as a LevelOperator (any storage given is wrapped); None until built
    dof       DOFs per node
    seconds   time to build this level's operator
    pieces    the piece (connected component of K^0's graph) of each node
    stats     what the method measured building it (error_bound, ...)
    transfer  the method's transfer from this level to level m-1, if it keeps one per level
    """

    index: int
    nodes: np.ndarray
    volumes: np.ndarray
    operator: LevelOperator | None
    dof: int
    seconds: float = 0.0
    pieces: np.ndarray | None = None
    stats: dict = dataclasses.field(default_factory=dict)
    transfer: Transfer | None = None
    lumped_mass: np.ndarray | None = None  # (n_m,) nodal masses, filled by Hierarchy.mass

    def __post_init__(self):
        if self.operator is not None:
            self.operator = as_operator(self.operator)

    @property
    def K(self):
        """The operator's storage (scipy CSR, dense ndarray): for files, tests and numpy users."""
        return None if self.operator is None else self.operator.array

    @property
    def built(self) -> bool:
        return self.operator is not None

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_dofs(self) -> int:
        return self.n_nodes * self.dof

    @property
    def nonzeros(self) -> int:
        return 0 if self.operator is None else self.operator.nonzeros

    @property
    def memory_bytes(self) -> int:
        return 0 if self.operator is None else self.operator.memory_bytes

    def dofs(self, local_nodes: np.ndarray | None = None) -> np.ndarray:
        """DOF indices (interleaved) of the given local node positions (all by default)."""
        local = np.arange(self.n_nodes) if local_nodes is None else np.asarray(local_nodes)
        return (self.dof * local[:, None] + np.arange(self.dof)).ravel()

    def local(self, level0_nodes: np.ndarray) -> np.ndarray:
        """Positions in this level of level-0 node indices (all of which must be on this level)."""
        level0_nodes = np.asarray(level0_nodes)
        pos = np.searchsorted(self.nodes, level0_nodes)
        pos = np.minimum(pos, self.n_nodes - 1)
        if np.any(self.nodes[pos] != level0_nodes):
            missing = level0_nodes[self.nodes[pos] != level0_nodes]
            raise InputError(f"level {self.index} does not hold level-0 nodes {missing[:10].tolist()}; "
                             f"list them in the coarsening 'keep' set to keep them on every level")
        return pos

    def micromodulus(self, x: int, q: np.ndarray | None = None) -> np.ndarray:
        """C^m(x, q) = -K^m_xq / (V_x V_q) for local node x and local nodes q: (n_q, dof, dof)."""
        q = np.arange(self.n_nodes) if q is None else np.atleast_1d(q)
        block = self.operator.dense_block(self.dofs([x]), self.dofs(q))
        block = block.reshape(self.dof, len(q), self.dof).transpose(1, 0, 2)
        return -block / (self.volumes[x] * self.volumes[q])[:, None, None]


class Hierarchy:
    """Levels of a coarsening, ``levels[0]`` the finest (PyAMG style), built by `method`.

    Node sets and volumes of every level are fixed at construction; a level's operator K^m is
    built by the method when first needed (``hierarchy[m]``). `counts` records what was computed.
    `comm` is the communicator the hierarchy's PETSc work runs on (None: each process holds every
    level, as the exact method does today). `mass0`, the level-0 nodal masses (rho V), enables
    `mass`. `close()` (or ``with``) frees what the method holds (factorizations) at once.
    `layout` says where level 0 lives (coarsening/layout.py: `Replicated`, the default, or
    `Distributed`); the methods build every level through it.
    """

    def __init__(self, body: Body, levels: list[Level], method: Coarsener, comm=None,
                 mass0: np.ndarray | None = None, parts=None, layout=None):
        self.body = body
        self.layout = layout or Replicated()
        self.parts = parts  # K^0 in rank-one parts (model.assembly.StiffnessParts), for local methods
        # The coarse solution of the user's loads on a level (a Level in, its DOF vector out), when
        # there is a problem: a method whose tolerance targets the loads' error solves with it.
        self.load_solution: Callable[[Level], np.ndarray] | None = None
        # What a method computes once per level of this hierarchy (e.g. a certified lambda_min(K_ff)).
        self.memo: dict = {}
        self.levels = levels
        self.method = method
        self.comm = comm
        self.mass0 = None if mass0 is None else np.asarray(mass0, dtype=float)
        if levels[0].pieces is None:  # e.g. a hierarchy read back from a cache file
            labels = pieces.components(levels[0].operator, levels[0].dof)[1]
            for level in levels:
                level.pieces = labels[level.nodes]
        self.counts = dict(method.COUNTERS)  # what the method counts of its work on this hierarchy

    def __len__(self) -> int:
        return len(self.levels)

    def __getitem__(self, m: int) -> Level:
        level = self.levels[m]
        if level.operator is None:
            self._build(m)
        return level

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self):
        self.method.release()
        self.layout.release()

    def _build(self, m: int):
        from petsc4py import PETSc

        stage = PETSc.Log.Stage(f"build level {m}")  # -log_view: the cost of each level
        stage.push()
        try:
            t0 = time.perf_counter()
            built = self.method.build(self, m)
            level = self.levels[m]
            level.operator, level.transfer = built.operator, built.transfer
            level.stats = dict(built.stats)
            level.seconds = time.perf_counter() - t0
        finally:
            stage.pop()
        log.info("level %d: %d nodes, %d DOFs, operator in %.3f s", m, level.n_nodes, level.n_dofs, level.seconds)

    def summary(self) -> str:
        n0 = self.levels[0].n_dofs
        lines = [f"Hierarchy ({len(self.levels)} levels, {self.method.describe()}):",
                 f"{'level':>5} {'nodes':>8} {'DOFs':>8} {'nonzeros':>12} {'fill':>8} {'build s':>9} {'memory MB':>10}"]
        for lev in self.levels:
            if not lev.built:
                lines.append(f"{lev.index:>5} {lev.n_nodes:>8} {lev.n_dofs:>8} {'(not built)':>12}")
                continue
            fill = lev.nonzeros / float(lev.n_dofs) ** 2
            lines.append(f"{lev.index:>5} {lev.n_nodes:>8} {lev.n_dofs:>8} {lev.nonzeros:>12} {fill:>8.4f} "
                         f"{lev.seconds:>9.3f} {lev.memory_bytes / 2**20:>10.2f}")
        lines.append(f"operator complexity (sum of nonzeros / level-0 nonzeros): "
                     f"{sum(l.nonzeros for l in self.levels) / self.levels[0].nonzeros:.2f}; level-0 DOFs {n0}")
        return "\n".join(lines)

    __repr__ = summary

    def log_micromodulus(self, x0: int) -> list[np.ndarray]:
        """log10 |C^m(x, q)| (Frobenius norm of the block) over every node q of each level m, for
        the level-0 node x0 (kept on every level); NaN where C^m is zero and at q = x itself."""
        maps = []
        for m in range(len(self.levels)):
            level = self[m]
            x = int(level.local([x0])[0])
            C = level.micromodulus(x)
            norm = np.linalg.norm(C.reshape(len(C), -1), axis=1)
            norm[x] = 0.0  # C(x, x) is not a bond
            with np.errstate(divide="ignore"):
                maps.append(np.where(norm > 0, np.log10(norm), np.nan))
        return maps

    # -- transfers ---------------------------------------------------------------------------------
    def _check_pair(self, m: int, to: int):
        if not 0 <= to < m < len(self.levels):
            raise InputError(f"refinement goes from a coarse level m to a finer level: need 0 <= to < m < "
                             f"{len(self.levels)}, got m={m}, to={to}")

    def transfer(self, m: int, to: int | None = None):
        """The method's transfer S from level m to level `to` (default m-1): u^to = S u^m."""
        to = m - 1 if to is None else to
        self._check_pair(m, to)
        return self.method.transfer(self, to, m)

    def step_transfer(self, m: int):
        """The transfer kept with level m (to level m-1), building the level if needed."""
        return self[m].transfer

    def solution_operator(self, m: int, fine: int | None = None) -> np.ndarray:
        """Dense S mapping level-m DOFs to level-`fine` DOFs (default m-1): u^fine = S u^m."""
        fine = m - 1 if fine is None else fine
        if not 0 <= fine < m < len(self.levels):
            raise InputError(f"solution_operator needs 0 <= fine < m < {len(self.levels)}, got fine={fine}, m={m}")
        return self.transfer(m, fine).matrix()

    def regional_operator(self, m: int, to: int, region: Region) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the solution operator S (level m -> level `to`) for the nodes in `region`.

        Returns (local node positions on level `to`, S_R of shape (n_R dof, n_m dof)); the cost
        follows the region (see the method's `Transfer.rows`).
        """
        self._check_pair(m, to)
        lf = self[to]
        inside = np.flatnonzero(select(self.body.points[lf.nodes], region))
        if len(inside) == 0:
            raise InputError("refine: the region holds no node of the target level")
        return inside, self.transfer(m, to).rows(lf.dofs(inside))

    def refine(self, u: np.ndarray, m: int, to: int = 0, region: Region | None = None) -> np.ndarray:
        """Displacements on level `to` (< m) reconstructed from a level-m solution u (n_m, dof).

        Whole body: u^to = S u (the method's transfer). In a region: the region's rows of S
        (`regional_operator`); the other nodes are NaN.
        """
        self._check_pair(m, to)
        lc, lf = self.levels[m], self[to]
        u = np.asarray(u, dtype=float).reshape(lc.n_nodes, lc.dof)
        if region is not None:
            inside, S_R = self.regional_operator(m, to, region)
            out = np.full((lf.n_nodes, lf.dof), np.nan)
            out[inside] = (S_R @ u.ravel()).reshape(len(inside), lf.dof)
            return out
        return self.transfer(m, to).prolong(u.ravel()).reshape(lf.n_nodes, lf.dof)

    # -- masses ----------------------------------------------------------------------------------
    def mass(self, m: int, kind: str = "lumped") -> LevelOperator:
        """The mass matrix of level m (per DOF): "lumped" (diagonal, aggregated like the volumes)
        or "consistent" (Galerkin, S^T M^0 S with the transfer from level m to level 0)."""
        if self.mass0 is None:
            raise InputError("this hierarchy has no masses: pass the level-0 nodal masses to coarsen(mass=...)")
        level = self.levels[m]
        if kind == "lumped":
            return SparseOperator(sp.diags(np.repeat(self.nodal_mass(m), level.dof)))
        if kind == "consistent":
            return self.mass(0) if m == 0 else self.transfer(m, 0).galerkin(self.mass(0))
        raise InputError(f"mass kind {kind!r} is unknown; use 'lumped' or 'consistent'")

    def nodal_mass(self, m: int) -> np.ndarray:
        """(n_m,) lumped nodal masses of level m: level m-1's, aggregated to the nearest retained node."""
        level = self.levels[m]
        if level.lumped_mass is None:
            if m == 0:
                level.lumped_mass = self.mass0.copy()
            else:
                below = self.levels[m - 1]
                level.lumped_mass = self.selection().aggregate(below.nodes, self.nodal_mass(m - 1), level.nodes, m)
        return level.lumped_mass

    def trial_level(self, m: int, operator: LevelOperator, transfer: Transfer) -> Level:
        """Level m with a candidate operator and transfer, not stored (a method trying a knob
        solves the loads on it, `load_solution`)."""
        level = self.levels[m]
        return Level(m, level.nodes, level.volumes, operator, level.dof, pieces=level.pieces, transfer=transfer)

    def selection(self) -> Selection:
        """The node-selection rules the levels were chosen by (their aggregation gives the masses)."""
        return Selection(self.body)


def check_levels(levels) -> None:
    """InputError (field coarsening.levels) unless `levels` is a whole number >= 0."""
    if not isinstance(levels, (int, np.integer)) or levels < 0:
        raise InputError(f"coarsening levels must be a whole number >= 0, got {levels!r}", field="coarsening.levels")


def coarsen(body: Body, K0, dof: int, levels: int, keep: Sequence[int] | np.ndarray = (),
            method: str | Coarsener = DEFAULT_METHOD, build: Sequence[int] | None = None, floating: str = DEFAULT_FLOATING,
            comm=None, mass: np.ndarray | None = None, parts=None, **options) -> Hierarchy:
    """Levels 0..`levels` from the level-0 stiffness K0 (scipy sparse, as assembled).

    Node sets and volumes are chosen for every level (pieces cut loose by cracks are handled by
    the `floating` rule, see `selection.level_nodes`); `method` is a registered name (options
    such as ``schur_from="previous_level"`` for "exact" go in `options`) or a `Coarsener`; operators are built
    for the levels in `build` (default: all) and for any other level when first accessed. `mass`:
    the level-0 nodal masses, for `Hierarchy.mass`; `parts`: K0 as rank-one parts
    (`model.assembly.stiffness_parts`), which the localized method needs.
    """
    method = method if isinstance(method, Coarsener) else make(method, **options)
    check_levels(levels)
    if K0.shape != (body.n_nodes * dof, body.n_nodes * dof):
        raise InputError(f"K0 has shape {K0.shape}; a body of {body.n_nodes} nodes with {dof} DOFs "
                         f"per node needs {(body.n_nodes * dof,) * 2}")
    K0 = as_operator(K0)
    labels = pieces.components(K0, dof)[1]
    records = [Level(0, np.arange(body.n_nodes), body.volumes.copy(), K0, dof, pieces=labels)]
    for m, (nodes, volumes) in enumerate(level_nodes(body, levels, keep, labels, dof, floating)[1:], start=1):
        records.append(Level(m, nodes, volumes, None, dof, pieces=labels[nodes]))
    hierarchy = Hierarchy(body, records, method, comm, mass, parts)
    for m in (range(1, levels + 1) if build is None else build):
        hierarchy[m]
    return hierarchy
