"""Brittle bonds and a quasi-static crack at level 0 (issue 23 section 1): peri_cg/damage and the
[damage] scene section (app/stages/damage.py)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from peri_cg.damage import criteria, quasistatic as qs
from peri_cg.damage.bondset import BondSet
from peri_cg.errors import InputError
from peri_cg.model.body import grid
from peri_cg.model.bonds import SegmentCrack, cut, find_bonds
from peri_cg.model.materials import LPS, BondBased, Diffusion

pytestmark = [pytest.mark.petsc, pytest.mark.usefixtures("PETSc")]


@pytest.fixture
def comm(PETSc):
    return PETSc.COMM_SELF


# --- the critical stretch -------------------------------------------------------------------------

@pytest.mark.parametrize("dim, plane", [(3, "stress"), (2, "stress"), (2, "strain"), (1, "stress")])
def test_G0_to_s0_is_the_published_relation(dim, plane):
    """The general count of the bonds crossing a unit area (any influence) against the closed forms
    of Silling & Askari 2005 (3D) and Ha & Bobaru 2010 (2D), constant influence."""
    law = BondBased(youngs_modulus=7.0e10, plane=plane)
    delta, G0 = 3e-3, 250.0
    s0 = criteria.critical_stretch(G0, law, dim, delta, section=0.01 if dim < 3 else 1.0)
    assert s0 == pytest.approx(criteria.closed_form(G0, law, dim, delta), rel=1e-13)
    if dim == 3:  # the textbook form with the bulk modulus, K = E / 1.5 at nu = 1/4
        assert s0 == pytest.approx(np.sqrt(5 * G0 / (9 * (7.0e10 / 1.5) * delta)), rel=1e-13)
    if dim == 2 and plane == "stress":
        assert s0 == pytest.approx(np.sqrt(4 * np.pi * G0 / (9 * 7.0e10 * delta)), rel=1e-13)
    # G0 = F s0^2 both ways; a non-constant influence changes c and F, and G0(s0) stays consistent
    assert criteria.energy_release_rate(s0, law, dim, delta, 0.01 if dim < 3 else 1.0) == pytest.approx(G0, rel=1e-13)
    conical = BondBased(youngs_modulus=7.0e10, plane=plane, influence="conical")
    s_c = criteria.critical_stretch(G0, conical, dim, delta, section=0.01 if dim < 3 else 1.0)
    assert criteria.energy_release_rate(s_c, conical, dim, delta, 0.01 if dim < 3 else 1.0) == pytest.approx(G0)
    assert s_c != pytest.approx(s0, rel=1e-3)


def test_the_energy_count_matches_a_discrete_crack():
    """G0 from the continuum count against the discrete energy of the bonds a straight crack cuts in a
    2D grid, all at the stretch s0: within the grid's quadrature error (a few per cent at delta = 3h)."""
    law = BondBased(youngs_modulus=1.0e9)
    body = grid([2.0, 2.0], 0.02, thickness=0.1)
    bonds = find_bonds(body, 3.015 * 0.02)
    crossing = bonds.n_bonds - cut(body, bonds, [SegmentCrack([1.0, -1.0], [1.0, 3.0])]).n_bonds
    s0 = 1e-3
    bset = BondSet(body, bonds, law)
    cut_mask = SegmentCrack([1.0, -1.0], [1.0, 3.0]).cuts(body.points[bonds.pairs[:, 0]], body.points[bonds.pairs[:, 1]])
    energy = 0.5 * np.sum(bset.beta[cut_mask] * (s0 * bset.length[cut_mask]) ** 2)
    assert crossing == np.count_nonzero(cut_mask)
    G = energy / (2.0 * 0.1)  # per crack area: length 2, thickness 0.1
    assert G == pytest.approx(criteria.energy_release_rate(s0, law, 2, bonds.horizon, 0.1), rel=0.08)


def test_laws_without_a_criterion_and_bad_values_are_refused():
    with pytest.raises(InputError, match="lps.*not implemented"):
        criteria.check_law(LPS(1e9, 5e8))
    with pytest.raises(InputError, match="diffusion law has no bond stretch"):
        criteria.check_law(Diffusion(1.0))
    for bad in (0.0, -1e-3, float("nan"), float("inf")):
        with pytest.raises(InputError, match="critical_stretch must be a positive finite number"):
            criteria.Criterion(critical_stretch=bad)
        with pytest.raises(InputError, match="energy_release_rate must be a positive finite number"):
            criteria.Criterion(energy_release_rate=bad)
    with pytest.raises(InputError, match="exactly one"):
        criteria.Criterion(critical_stretch=1e-3, energy_release_rate=1.0)
    with pytest.raises(InputError, match="increments must be an integer >= 1"):
        qs.Settings(increments=0)
    with pytest.raises(InputError, match="max_iterations"):
        qs.Settings(increments=3, max_iterations=0)
    with pytest.raises(InputError, match="rule must be one of"):
        qs.Settings(increments=3, rule="smallest")


# --- bonds removed from K^0 ----------------------------------------------------------------------

def plate(n=(12, 6)):
    h = 0.1
    body = grid([n[0] * h, n[1] * h], h, thickness=0.1)
    body = dataclasses.replace(body, material=(body.points[:, 1] > 0.3).astype(np.int64))
    laws = {0: BondBased(youngs_modulus=1e9), 1: BondBased(youngs_modulus=5e9)}
    return body, find_bonds(body, 3.015 * h), laws


def test_removing_bonds_keeps_K_symmetric_with_the_rigid_motions_in_its_nullspace():
    from peri_cg.model.assembly import rigid_body_modes, stiffness

    body, bonds, laws = plate()
    bset = BondSet(body, bonds, laws)
    K = bset.stiffness()
    rng = np.random.default_rng(3)
    chosen = rng.choice(bonds.n_bonds, size=40, replace=False)
    change = bset.remove(chosen)
    updated = change.apply(K)                 # the rank-one terms subtracted
    fresh = bset.stiffness()                  # reassembled from the intact bonds
    direct = stiffness(body, bonds.keep(np.setdiff1d(np.arange(bonds.n_bonds), chosen)), laws)
    assert abs(fresh - direct).max() == 0.0
    scale = abs(K).max()
    assert abs(updated - fresh).max() <= 1e-13 * scale
    assert change.rank == 40 and np.linalg.matrix_rank(change.delta().toarray()) <= 40
    R = rigid_body_modes(body.points, 2)
    for M in (fresh, updated):
        assert abs(M - M.T).max() <= 1e-15 * scale
        assert np.abs(M @ R).max() <= 1e-12 * scale
    assert abs(fresh - K).max() > 0  # something changed
    with pytest.raises(InputError, match="already broken"):
        bset.remove(chosen[:1])


def test_the_damage_field_is_broken_over_total_bonds_per_node():
    body, bonds, laws = plate()
    bset = BondSet(body, bonds, laws)
    chosen = np.arange(0, bonds.n_bonds, 7)
    bset.remove(chosen)
    total = np.zeros(body.n_nodes)
    broken = np.zeros(body.n_nodes)
    for b, (i, k) in enumerate(bonds.pairs):
        total[[i, k]] += 1
        if b % 7 == 0:
            broken[[i, k]] += 1
    assert np.array_equal(bset.damage(), broken / total)
    assert bset.n_broken == len(chosen)


def test_an_LPS_body_is_refused_by_the_bond_set():
    body, bonds, _ = plate()
    with pytest.raises(InputError, match="bond-based law"):
        BondSet(body, bonds, LPS(1e9, 5e8))


# --- the quasi-static run ------------------------------------------------------------------------

def chain(rule="all", increments=10):
    """A 1D chain (horizon = spacing: nearest-neighbour bonds in series), stiff left half, soft right
    half, clamped at node 0 and pulled at the last node: every bond carries the same force
    F = U / sum(1 / beta_b), so the stretch of bond b is F / (beta_b h), exactly."""
    from peri_cg.solvers.problem import Displacement, Problem

    n, h = 20, 0.1
    body = grid([n * h], h, area=1e-4)
    body = dataclasses.replace(body, material=(body.points[:, 0] > 1.0).astype(np.int64))
    bonds = find_bonds(body, 1.0 * h)
    laws = {0: BondBased(youngs_modulus=2e9), 1: BondBased(youngs_modulus=1e9)}
    problem = Problem([Displacement("left", np.array([0]), [0.0]), Displacement("right", np.array([n - 1]), [0.01])],
                      body.volumes, 1, body.points)
    return BondSet(body, bonds, laws), problem, qs.Settings(increments=increments, rule=rule)


@pytest.mark.parametrize("rule", ["all", "largest"])
def test_a_chain_breaks_the_bonds_the_analytic_stretch_predicts_at_the_predicted_increment(rule, comm):
    bset, problem, settings = chain(rule)
    beta, h, U, s0 = bset.beta, 0.1, 0.01, 2e-3
    stretch = U / np.sum(1.0 / beta) / (beta * h)        # at lambda = 1
    weakest = np.flatnonzero(np.isclose(stretch, stretch.max(), rtol=1e-12))
    increment = int(np.floor(s0 / stretch.max() * settings.increments)) + 1   # first lambda_n s_max > s0
    result = qs.run(bset, problem, s0, settings, comm)
    expected = weakest if rule == "all" else weakest[:1]       # "largest": ties by the lowest index
    assert [r["bond"] for r in result.broken] == expected.tolist()
    assert {r["increment"] for r in result.broken} == {increment} and {r["iteration"] for r in result.broken} == {0}
    before = [c for c in result.curve if c["increment"] < increment]
    assert [c["load"] for c in before] == pytest.approx([c["factor"] * U / np.sum(1 / beta) for c in before], rel=1e-10)
    # separated: the reaction of the last solve vanishes, and the run stops there
    assert result.separated and result.complete and "separated" in result.stop
    assert abs(result.curve[-1]["load"]) <= 1e-12 * max(abs(c["load"]) for c in result.curve)
    assert result.curve[-1]["increment"] == increment


def linear_bar(s_weak=5e-4, increments=8):
    """A 1D bar, horizon 3h, with u = eps x prescribed node by node in end zones a horizon wide: the
    interior solution is exactly u = eps x (every family symmetric), so every bond's stretch is eps.
    The bonds crossing x = 1 have the lower s0."""
    from peri_cg.model.bonds import PointCrack
    from peri_cg.solvers.problem import Displacement, Problem

    h, eps = 0.05, 1e-3
    body = grid([2.0], h, area=1e-4)
    bonds = find_bonds(body, 3.015 * h)
    x = body.points[:, 0]
    ends = np.flatnonzero((x < 3.1 * h) | (x > 2.0 - 3.1 * h))
    problem = Problem([Displacement(f"n{j}", np.array([j]), [eps * (x[j] - 1.0)]) for j in ends],
                      body.volumes, 1, body.points)
    crossing = PointCrack(1.0).cuts(body.points[bonds.pairs[:, 0]], body.points[bonds.pairs[:, 1]])
    s0 = np.where(crossing, s_weak, 10 * s_weak)
    return BondSet(body, bonds, BondBased(youngs_modulus=1e9)), problem, s0, crossing, eps, increments


def test_a_bar_under_a_linear_field_breaks_the_weak_section_then_carries_nothing(comm):
    bset, problem, s0, crossing, eps, increments = linear_bar()
    result = qs.run(bset, problem, s0, qs.Settings(increments=increments, monitor="n0"), comm)
    predicted = int(np.floor(5e-4 / eps * increments)) + 1
    assert sorted(r["bond"] for r in result.broken) == np.flatnonzero(crossing).tolist()
    assert {(r["increment"], r["iteration"]) for r in result.broken} == {(predicted, 0)}
    assert all(r["stretch"] == pytest.approx(predicted / increments * eps, rel=1e-9) for r in result.broken)
    # every end node is its own condition, so the pieces still join conditions: no topological
    # separation; the force the left zone passes to the rest, the sum of its reactions, vanishes
    from peri_cg.model.assembly import stiffness

    x = bset.body.points[:, 0]
    left = np.flatnonzero(x < 0.2)
    n, u, _ = result.frames[-1]
    transmitted = (bset.stiffness() @ u.ravel())[left].sum()
    before = (stiffness(bset.body, bset.bonds, bset.materials) @ (eps * (x - 1.0)))[left].sum()
    assert n == increments and not result.separated and result.complete
    assert abs(transmitted) <= 1e-12 * abs(before) and abs(before) > 0


def test_two_runs_give_the_same_sequence_and_the_cap_marks_the_run_incomplete(comm):
    def crack(rule, cap=200):
        from peri_cg.solvers.problem import Displacement, Problem

        body, bonds, laws = plate((16, 8))
        bonds = cut(body, bonds, [SegmentCrack([0.8, 0.0], [0.8, 0.25])])
        x = body.points[:, 0]
        problem = Problem([Displacement("left", np.flatnonzero(x < 0.3), [0.0, 0.0]),
                           Displacement("right", np.flatnonzero(x > 1.3), [2e-3, 0.0])], body.volumes, 2, body.points)
        bset = BondSet(body, bonds, laws)
        return qs.run(bset, problem, 1e-3, qs.Settings(increments=6, rule=rule, max_iterations=cap), comm)

    for rule in ("all", "largest"):
        first, second = crack(rule), crack(rule)
        assert first.sequence() == second.sequence() and len(first.sequence()) > 0
        assert [c["load"] for c in first.curve] == [c["load"] for c in second.curve]
    capped = crack("largest", cap=2)
    assert not capped.complete and "after 2 solves" in capped.stop and capped.frames
