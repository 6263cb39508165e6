"""A quasi-static crack at level 0: proportional load increments, brittle bonds broken by a stated rule.

Increment n = 1..N scales every boundary value of the problem (prescribed displacements and forces
alike) by lambda_n = n / N. At each increment:

1. solve K^0 u = f with the intact bonds (iteration 0, 1, ... of the increment); when no bond broke
   since the last solve, K^0 is the same and u is the last solution times the ratio of the load
   factors (the problem is linear and the loading proportional): no factorization;
2. the candidates are the intact bonds with stretch s_b > s0_b (tension only);
3. none: the increment is in equilibrium, go on; else break them by the rule
   * "all": every candidate at once;
   * "largest": the one with the largest s_b / s0_b alone (ties, ratios within TIE = 1e-12 relative
     of the largest, since equal stretches differ by the solve's round-off: the lowest bond index),
   record each with (increment, iteration, stretch, s0), and re-solve (back to 1).
A bond never heals. The run stops when the body separates (no piece of the intact bond graph joins
a driving condition, a non-zero displacement or a force, to another displacement condition), with
one last solve when the pieces are still held (its reaction is the vanishing load), or when under
displacement control the reaction of an equilibrium vanishes (below VANISHING times the peak: intact
bonds may still join the pieces through a linkage whose first-order motion stretches none of them,
so they carry nothing and never break in the linearized model), or after the last increment. An
increment still breaking bonds after `max_iterations` solves stops the run: the state so far is
kept and `complete` is False (the caller says which field to raise); so is a solve the solver
refuses once bonds have broken (a mechanism its pins did not remove).

Pieces held by no condition and carrying no load (fragments cut out by the crack) have their DOFs
held at zero: with no load their bonds carry no stretch; so are the node-local mechanisms a
crack leaves (a node whose intact bonds all lie on one line: BondSet.loose_directions), exactly,
since no stretch or reaction depends on them. Every solve goes through a `solver`
(default `Level0`: K^0 reassembled from the intact bonds after every `BondChange`, solved by
solvers.problem.solve); issue 23 section 2 passes one that applies the same change as a low-rank
update of a coarse level instead.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from peri_cg.damage.bondset import BondChange, BondSet
from peri_cg.damage.criteria import RULES
from peri_cg.errors import InputError, SingularSystem
from peri_cg.model.pieces import pins_rigid_motion


TIE = 1e-12
VANISHING = 1e-9   # a reaction this small against the peak: separated, though bonds still join the pieces


class Level0:
    """The level-0 solver: K^0 of the intact bonds (reassembled on each change), solved with PETSc.

    A crack can leave a mechanism that no node alone shows (a linkage of damaged nodes, a chunk
    hanging from one node): a null vector z of the free block K_ff. K z = 0 means H z = 0, so no
    stretch or reaction depends on it, and prescribing u = 0 at DOFs chosen by a pivoted QR of the
    null basis solves the same problem exactly. When the solve refuses with null pivots the
    null vectors are found (`mechanisms`: shift-and-invert Lanczos on K_ff, eigenvalues below
    NULL times the largest diagonal entry) and the solve is repeated with those pins.
    """

    NULL = 1e-10

    def __init__(self, bondset: BondSet, comm):
        self.bondset, self.comm = bondset, comm
        self.K = bondset.stiffness()
        self.factorizations = 0
        self.mechanism_pins = 0
        self.pins = []          # the mechanisms' pins found so far (Displacement conditions at zero)

    def update(self, change: BondChange) -> None:
        self.K = self.bondset.stiffness()

    def level(self, labels=None, K=None):
        """Level 0 with the current K^0, or `K` (and the pieces `labels`, when given)."""
        from peri_cg.coarsening.hierarchy import Level

        body = self.bondset.body
        return Level(0, np.arange(body.n_nodes), body.volumes.copy(), self.K if K is None else K, self.bondset.dof,
                     pieces=labels)

    def _solve(self, problem, labels):
        from peri_cg.solvers.problem import solve

        self.factorizations += 1
        return solve(self.level(labels), problem, self.comm)

    def solve(self, problem, labels):
        """The problem with every mechanism pin found so far, and new pins when the solve meets a new
        mechanism. Pins are kept: a null vector of K_ff stays one when more bonds break (K only
        decreases: z^T K' z <= z^T K z = 0), so pins that once removed it still do, and a run meets
        each mechanism once instead of at every solve after it appears."""
        if self.pins:
            problem = dataclasses.replace(problem, conditions=list(problem.conditions) + self.pins)
        for attempt in range(3):
            try:
                return self._solve(problem, labels)
            except SingularSystem:
                dofs = self.mechanisms(problem)
                if attempt == 2 or not len(dofs):
                    raise
                self.mechanism_pins += len(dofs)
                dof = self.bondset.dof
                extra = [pin(f"_linkage_{len(self.pins)}_{a}", dofs[dofs % dof == a] // dof, a, dof)
                         for a in range(dof) if np.any(dofs % dof == a)]
                self.pins = self.pins + extra
                problem = dataclasses.replace(problem, conditions=list(problem.conditions) + extra)

    def mechanisms(self, problem) -> np.ndarray:
        """DOFs whose prescription at zero removes the null space of K_ff (empty if none is found)."""
        import scipy.linalg
        import scipy.sparse.linalg as sla

        fixed, _ = problem.constraints(self.level())
        free = np.setdiff1d(np.arange(self.K.shape[0]), fixed)
        Kff = self.K[free][:, free].tocsc()
        scale = float(self.K.diagonal().max())
        zero_diagonal = free[Kff.diagonal() <= self.NULL * scale]
        if len(zero_diagonal):
            return zero_diagonal
        k = 8
        while True:
            k = min(k, Kff.shape[0] - 2)
            values, vectors = sla.eigsh(Kff, k=k, sigma=-1e-6 * scale, which="LM")
            null = values <= self.NULL * scale
            if not null.all() or k >= min(512, Kff.shape[0] - 2):
                break
            k *= 2
        Z = vectors[:, null]
        if Z.shape[1] == 0:
            return np.zeros(0, dtype=np.int64)
        _, _, pivots = scipy.linalg.qr(Z.T, pivoting=True, mode="economic")
        return np.sort(free[pivots[:Z.shape[1]]])


@dataclasses.dataclass(frozen=True)
class Settings:
    increments: int
    rule: str = "all"
    max_iterations: int = 100
    monitor: str | None = None   # the boundary condition whose load and displacement make the curve

    def __post_init__(self):
        for name in ("increments", "max_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"{name} must be an integer >= 1, got {value!r}")
        if self.rule not in RULES:
            raise InputError(f"rule must be one of {list(RULES)}, got {self.rule!r}")


@dataclasses.dataclass
class Result:
    """What a run found. curve: one row per solve (increment, iteration, factor, displacement,
    load, broken so far, equilibrium: no bond above s0 after it); broken: one row per bond in the
    order broken; frames: (increment, u, damage) at the end of every increment and at the stop."""

    curve: list = dataclasses.field(default_factory=list)
    broken: list = dataclasses.field(default_factory=list)
    frames: list = dataclasses.field(default_factory=list)
    complete: bool = True
    separated: bool = False
    stop: str = ""
    solves: int = 0
    scaled: int = 0      # increments whose K^0 had not changed: the last solution times the load ratio
    seconds: float = 0.0
    monitor: dict = dataclasses.field(default_factory=dict)

    def sequence(self) -> list[tuple[int, int, int]]:
        """(bond, increment, iteration) of every broken bond, in order: what two runs compare."""
        return [(r["bond"], r["increment"], r["iteration"]) for r in self.broken]


def driver(problem, name: str | None):
    """(condition, component, kind) whose load and displacement the curve follows: `name`, or the
    first condition with a non-zero value."""
    from peri_cg.solvers.problem import Displacement

    chosen = None
    for c in problem.conditions:
        values = c.values if isinstance(c, Displacement) else (c.total if c.total is not None else c.density)
        numbers = np.array([0.0 if v is None else float(v) for v in values])
        if (name is None and np.any(numbers)) or c.name == name:
            chosen = (c, int(np.argmax(np.abs(numbers))), "displacement" if isinstance(c, Displacement) else "force")
            break
    if chosen is None:
        known = [c.name for c in problem.conditions]
        raise InputError(f"monitor {name!r} names no boundary condition; use one of {known}" if name else
                         "every boundary value is zero: no increment loads the body; give a non-zero displacement "
                         "or force")
    return chosen


def scaled(problem, factor: float):
    """The problem with every boundary value times `factor`."""
    from peri_cg.solvers.problem import Displacement, Force

    def times(values):
        return None if values is None else [None if v is None else factor * float(v) for v in values]

    conditions = [Displacement(c.name, c.nodes, times(c.values)) if isinstance(c, Displacement)
                  else Force(c.name, c.nodes, times(c.total), times(c.density)) for c in problem.conditions]
    return dataclasses.replace(problem, conditions=conditions)


def held_pieces(problem, labels: np.ndarray, points: np.ndarray):
    """(separated, solvable, fragments, why): whether the body lost its load path, whether its pieces
    are still held (a last solve is possible), the nodes of the pieces no condition touches and no
    load reaches (held at zero), and why it separated."""
    from peri_cg.solvers.problem import Displacement

    dof = problem.dof
    constrained = np.zeros((len(labels), dof), dtype=bool)
    touched = np.zeros(len(labels), dtype=bool)
    loaded, drivers, supports = np.zeros(len(labels), dtype=bool), [], []
    for c in problem.conditions:
        nodes = np.atleast_1d(c.nodes)
        touched[nodes] = True
        if isinstance(c, Displacement):
            for a, v in enumerate(c.values):
                constrained[nodes, a] |= v is not None
            supports.append((c.name, set(labels[nodes].tolist())))
            if any(v not in (None, 0, 0.0) for v in c.values):
                drivers.append((c.name, set(labels[nodes].tolist())))
        else:
            loaded[nodes] = True
            drivers.append((c.name, set(labels[nodes].tolist())))
    fragments = []
    for piece in np.unique(labels):
        members = np.flatnonzero(labels == piece)
        if pins_rigid_motion(points[members], dof, points.shape[1], constrained[members]):
            continue
        if loaded[members].any():
            return True, False, [], f"a loaded piece ({len(members)} nodes) is held by no displacement condition"
        if touched[members].any():
            return True, False, [], f"a driven piece ({len(members)} nodes) is no longer held in every direction"
        fragments.append(members)
    path = any(pieces & other for name, pieces in drivers for other_name, other in supports if other_name != name)
    return (not path), True, fragments, ("" if path else "no piece of the intact bonds joins the driven boundary to a "
                                                   "support: the body has separated")


def pin(name: str, nodes, component: int, dof: int):
    """A zero displacement of one component at `nodes`, the others left free (a mechanism's pin)."""
    from peri_cg.solvers.problem import Displacement

    return Displacement(name, nodes, [0.0 if b == component else None for b in range(dof)])


def with_fragments(problem, fragments, loose=()):
    """The problem with the fragments held at zero, and each node-local mechanism's components
    (BondSet.loose_directions) too where no condition already touches the node."""
    from peri_cg.solvers.problem import Displacement

    extra = [Displacement("_fragments", np.concatenate(fragments), [0.0] * problem.dof)] if fragments else []
    touched = np.unique(np.concatenate([np.atleast_1d(c.nodes) for c in problem.conditions] +
                                       [np.zeros(0, dtype=np.int64)] + list(fragments)))
    for nodes, a in loose:
        nodes = np.setdiff1d(nodes, touched)
        if len(nodes):
            extra.append(pin(f"_mechanism_{a}", nodes, a, problem.dof))
    return dataclasses.replace(problem, conditions=list(problem.conditions) + extra) if extra else problem


def run(bondset: BondSet, problem, s0: np.ndarray, settings: Settings, comm, solver=None) -> Result:
    """The quasi-static run of the module docstring; `problem` at lambda = 1 (the scene's values)."""
    t0 = time.perf_counter()
    solver = solver or Level0(bondset, comm)
    last = None  # (factor, solution, bonds broken) of the last solve
    condition, component, kind = driver(problem, settings.monitor)
    result = Result(monitor={"condition": condition.name, "component": component, "kind": kind})
    points = bondset.body.points
    s0 = np.broadcast_to(np.asarray(s0, dtype=float), (bondset.n_bonds,))

    def point(n, it, factor, solution, equilibrium):
        load = float(solution.forces[condition.name][component])
        if kind == "displacement":
            displacement = factor * float(condition.values[component])
        else:
            displacement = float(solution.u[np.atleast_1d(condition.nodes), component].mean())
        result.curve.append({"increment": n, "iteration": it, "factor": factor, "displacement": displacement,
                             "load": load, "broken": bondset.n_broken, "equilibrium": equilibrium})

    for n in range(1, settings.increments + 1):
        factor = n / settings.increments
        loaded = scaled(problem, factor)
        it, solution = 0, None
        while True:
            labels = bondset.pieces()
            separated, solvable, fragments, why = held_pieces(loaded, labels, points)
            if separated and not solvable:
                result.separated, result.stop = True, f"increment {n}, iteration {it}: {why}"
                break
            if last is not None and last[2] == bondset.n_broken:  # K^0 unchanged: the solution scales with the load
                ratio = factor / last[0]
                solution = dataclasses.replace(last[1], u=ratio * last[1].u,
                                               forces={k: ratio * v for k, v in last[1].forces.items()})
                result.scaled += 1
            else:
                try:
                    solution = solver.solve(with_fragments(loaded, fragments, bondset.loose_directions()), labels)
                except SingularSystem as error:
                    if not bondset.n_broken:  # the scene's own problem: its error as it is
                        raise
                    result.complete = False
                    result.stop = f"increment {n}, iteration {it}: the solve refused: {error}"
                    break
                result.solves += 1
            last = (factor, solution, bondset.n_broken)
            stretch = bondset.stretch(solution.u)
            over = np.flatnonzero(bondset.intact & (stretch > s0))
            point(n, it, factor, solution, equilibrium=not len(over))
            if separated:  # the last solve, once the load path is gone: its reaction is the vanishing load
                result.separated, result.stop = True, f"increment {n}, iteration {it}: {why}"
                break
            if not len(over):
                peak = max(abs(c["load"]) for c in result.curve)
                if kind == "displacement" and bondset.n_broken and abs(result.curve[-1]["load"]) <= VANISHING * peak:
                    result.separated = True
                    result.stop = (f"increment {n}, iteration {it}: the reaction vanished ({result.curve[-1]['load']:.3g}"
                                   f" against the peak {peak:.3g}): the intact bonds still joining the pieces carry "
                                   f"no load (a linkage whose first-order motion stretches no bond)")
                break
            if it + 1 >= settings.max_iterations:
                result.complete = False
                result.stop = (f"increment {n}: bonds still above s0 after {settings.max_iterations} solves "
                               f"({len(over)} candidates left)")
                break
            if settings.rule == "largest":
                ratio = stretch[over] / s0[over]
                over = over[[int(np.flatnonzero(ratio >= ratio.max() * (1.0 - TIE))[0])]]  # the lowest index of ties
            for b in over:
                i, k = bondset.bonds.pairs[b]
                result.broken.append({"bond": int(b), "i": int(i), "k": int(k), "increment": n, "iteration": it,
                                      "stretch": float(stretch[b]), "critical_stretch": float(s0[b])})
            solver.update(bondset.remove(over))
            it += 1
        u = solution.u.copy() if solution is not None else np.zeros((bondset.body.n_nodes, bondset.dof))
        result.frames.append((n, u, bondset.damage()))
        if result.separated or not result.complete:
            break
    else:
        result.stop = f"last increment ({settings.increments}) reached"
    result.seconds = time.perf_counter() - t0
    return result
