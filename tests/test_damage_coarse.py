"""The quasi-static crack on a coarse-grained body, exact method (issue 23 sections 2-3):
peri_cg/damage/coarse.py (CoarseExact) and peri_cg/damage/lowrank.py (Level0LowRank) against the
level-0 reference (quasistatic.Level0, a refactorization per change)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from peri_cg.damage import quasistatic as qs
from peri_cg.damage.bondset import BondSet
from peri_cg.damage.coarse import CoarseExact
from peri_cg.damage.lowrank import Level0LowRank
from peri_cg.errors import InputError
from peri_cg.model.body import grid
from peri_cg.model.bonds import SegmentCrack, cut, find_bonds
from peri_cg.model.materials import BondBased

pytestmark = [pytest.mark.petsc, pytest.mark.usefixtures("PETSc")]
H = 0.1
S0 = 1e-3


@pytest.fixture
def comm(PETSc):
    return PETSc.COMM_SELF


def notched_plate(n=(24, 12), inclusion=False):
    """A plate pulled at its right edge, clamped at its left, with a notch from the bottom edge at
    mid-length; with `inclusion`, a stiff disc (5x) ahead of the notch tip, off its line."""
    from peri_cg.solvers.problem import Displacement, Problem

    L = n[0] * H
    body = grid([L, n[1] * H], H, thickness=0.1)
    laws = {0: BondBased(youngs_modulus=1e9)}
    if inclusion:
        inside = np.linalg.norm(body.points - [L / 2 + 0.25, 0.75], axis=1) < 0.22
        body = dataclasses.replace(body, material=inside.astype(np.int64))
        laws[1] = BondBased(youngs_modulus=5e9)
    bonds = cut(body, find_bonds(body, 3.015 * H), [SegmentCrack([L / 2, -1.0], [L / 2, 0.35])])
    x = body.points[:, 0]
    problem = Problem([Displacement("left", np.flatnonzero(x < 0.25), [0.0, 0.0]),
                       Displacement("right", np.flatnonzero(x > L - 0.25), [2e-3, 0.0])], body.volumes, 2, body.points)
    return body, bonds, laws, problem


def crack(which, comm, rule="all", inclusion=False, **options):
    body, bonds, laws, problem = notched_plate(inclusion=inclusion)
    bset = BondSet(body, bonds, laws)
    solver = {"level0": lambda: None,
              "lowrank": lambda: Level0LowRank(bset, problem, comm),
              "coarse": lambda: CoarseExact(bset, problem, S0, comm, **options)}[which]()
    result = qs.run(bset, problem, S0, qs.Settings(increments=10, rule=rule, max_iterations=300), comm, solver=solver)
    return result, solver, bset


def loads(result):
    return np.array([c["load"] for c in result.curve])


def agree(reference, other):
    """The same broken-bond sequence and the load-displacement curves to 1e-10 of the peak."""
    assert other.sequence() == reference.sequence() and len(reference.sequence()) > 50
    assert [(c["increment"], c["iteration"]) for c in other.curve] == \
           [(c["increment"], c["iteration"]) for c in reference.curve]
    assert [c["displacement"] for c in other.curve] == [c["displacement"] for c in reference.curve]
    a, b = loads(reference), loads(other)
    assert np.abs(a - b).max() <= 1e-10 * np.abs(a).max()
    assert other.stop.split(":")[0] == reference.stop.split(":")[0] and other.separated == reference.separated


@pytest.mark.parametrize("inclusion, rule", [(False, "all"), (True, "all"), (True, "largest")])
def test_the_exact_coarse_run_breaks_level_0s_bonds_in_level_0s_order(comm, inclusion, rule):
    reference, _, _ = crack("level0", comm, rule, inclusion)
    coarse, solver, bset = crack("coarse", comm, rule, inclusion, levels=2)
    agree(reference, coarse)
    lowrank, _, _ = crack("lowrank", comm, rule, inclusion)
    agree(reference, lowrank)
    # one hierarchy, one Schur complement, one K_ff factorization: every change an update
    assert solver.hierarchy.counts["schur_from_level0"] == 1 and solver.hierarchy.counts["factorizations"] == 1
    assert solver.factorizations == 1 and solver.counts["changes"] > 1   # X = K_ff^-1, never refactored
    assert solver.counts["bordered"] > 0.8 * solver.counts["solves"]     # the capacitance's factor, bordered
    # the kept region grew (by updates) and covers every broken bond and every bond its certificate flagged
    pairs = bset.bonds.pairs
    assert solver.counts["grown"] > 0 and solver.kept[pairs[~bset.intact]].all()
    # a bond may jump from below fraction s0 to above s0 in one solve (counted, moved in at once: still exact)
    assert solver.certificate["jumped"] <= 0.02 * len(coarse.sequence())


def test_the_certificate_bounds_every_bond_outside_the_kept_region(comm):
    """After the run no intact bond outside the kept region has a bound at fraction s0; a higher
    fraction keeps a smaller region and the same crack."""
    reference, _, _ = crack("level0", comm)
    low, solver_low, bset = crack("coarse", comm, fraction=0.3, radius=0.0)
    high, solver_high, _ = crack("coarse", comm, fraction=0.9, radius=0.0)
    agree(reference, low)
    agree(reference, high)
    assert solver_high.counts["grown"] < solver_low.counts["grown"]
    u = reference.frames[-1][1]
    pairs = bset.bonds.pairs
    outside = bset.intact & ~(solver_low.kept[pairs[:, 0]] & solver_low.kept[pairs[:, 1]])
    assert np.all(bset.stretch(u)[outside] < 0.3 * S0)
    assert solver_low.certificate["largest_outside"] > 0.3
    # the unstable run jumps: a lower fraction lets fewer bonds pass s0 while still outside
    assert solver_low.certificate["jumped"] <= solver_high.certificate["jumped"]


def test_a_refined_solution_is_level_0s_and_bad_options_are_refused(comm):
    from peri_cg.solvers.problem import solve

    body, bonds, laws, problem = notched_plate()
    bset = BondSet(body, bonds, laws)
    solver = CoarseExact(bset, problem, S0, comm, levels=3)
    solver.update(bset.remove(np.arange(0, bset.n_bonds, 37)))
    mine = solver.solve(problem, bset.pieces())
    level0 = qs.Level0(bset, comm)
    ref = solve(level0.level(bset.pieces()), problem, comm)
    assert np.abs(mine.u - ref.u).max() <= 1e-11 * np.abs(ref.u).max()
    assert np.allclose(mine.forces["right"], ref.forces["right"], rtol=1e-11)
    with pytest.raises(InputError, match="fraction"):
        CoarseExact(BondSet(body, bonds, laws), problem, S0, comm, fraction=0.0)


def test_mechanisms_of_the_damaged_body_are_pinned_from_the_small_system(comm):
    """A 2 x 1 plate, 30 nodes across (benchmarks/damage_cost.py): its crack leaves linkages that
    Level0 pins from Lanczos on K_ff; the low-rank solvers find them from the small system's null
    vectors and break the same bonds in the same order."""
    from peri_cg.solvers.problem import Displacement, Problem

    h = 1.0 / 30
    body = grid([2.0, 1.0], h, thickness=0.01)
    bonds = cut(body, find_bonds(body, 3.015 * h), [SegmentCrack([1.0, -1.0], [1.0, 0.3])])
    x = body.points[:, 0]
    problem = Problem([Displacement("left", np.flatnonzero(x < 2.5 * h), [0.0, 0.0]),
                       Displacement("right", np.flatnonzero(x > 2.0 - 2.5 * h), [2e-3, 0.0])], body.volumes, 2,
                      body.points)
    laws = {0: BondBased(youngs_modulus=1e9)}
    runs = {}
    for kind in ("level0", "coarse"):
        bset = BondSet(body, bonds, laws)
        solver = None if kind == "level0" else CoarseExact(bset, problem, S0, comm, levels=3, radius=0.0, fraction=0.9)
        runs[kind] = (qs.run(bset, problem, S0, qs.Settings(increments=10, max_iterations=1000), comm, solver=solver),
                      solver)
    agree(runs["level0"][0], runs["coarse"][0])
    solver = runs["coarse"][1]
    assert solver.counts.get("null_vectors", 0) > 0 and solver.mechanism_pins > 0 and solver.counts["dense"] > 0
