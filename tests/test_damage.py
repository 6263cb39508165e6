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
    2D grid, all at the stretch s0: within the grid's quadrature error (0.5 per cent at delta = 3.015 h, h = 0.02)."""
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
    assert G == pytest.approx(criteria.energy_release_rate(s0, law, 2, bonds.horizon, 0.1), rel=0.02)  # 0.995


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


# --- the [damage] scene section ------------------------------------------------------------------

SCENE = {
    "scene": {"name": "small_notched_plate", "dimension": 2},
    "body": {"kind": "grid", "extent": [0.3, 0.15], "spacing": 0.01, "thickness": 0.01},
    "horizon": {"factor": 3.015},
    "material": [{"name": "glass", "law": "bond_based", "youngs_modulus": 7.2e10, "plane": "stress",
                  "density": 2500.0}],
    "crack": [{"segment": [[0.15, 0.0], [0.15, 0.04]]}],
    "region": [{"name": "left", "box": [[0.0, 0.0], [0.03, 0.15]]},
               {"name": "right", "box": [[0.27, 0.0], [0.3, 0.15]]}],
    "boundary": [{"region": "left", "displacement": [0.0, 0.0]},
                 {"region": "right", "displacement": [1.5e-5, 0.0]}],
    "damage": {"energy_release_rate": 4.0, "increments": 10, "rule": "all", "max_iterations": 200,
               "monitor": "right"},
}


def run_scene(tmp_path, scene, command="run"):
    import copy
    import io
    import contextlib

    from test_bad_inputs import dumps

    from peri_cg.app import cli

    path = tmp_path / "scene.toml"
    path.write_text(dumps(copy.deepcopy(scene)))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main([command, str(path), "--out", str(tmp_path / "out"), "--quiet"])
    return code, err.getvalue()


def test_a_scene_grows_a_crack_and_writes_every_output(tmp_path):
    import csv
    import json

    import meshio

    code, err = run_scene(tmp_path, SCENE)
    assert code == 0, err
    out = tmp_path / "out"
    report = json.loads((out / "report.json").read_text())
    d = report["damage"]
    assert d["broken"] > 0 and d["complete"] and d["separated"]
    assert d["materials"][0]["energy_release_rate"] == pytest.approx(4.0)
    rows = json.loads((out / "damage_curve.json").read_text())["rows"]
    with open(out / "damage_curve.csv") as f:
        csv_rows = list(csv.DictReader(f))
    assert len(rows) == len(csv_rows) == d["solves"] + d["scaled"]
    assert [float(r["load"]) for r in csv_rows] == [r["load"] for r in rows]
    assert abs(rows[-1]["load"]) <= 1e-9 * max(abs(r["load"]) for r in rows)
    bonds = json.loads((out / "damage_bonds.json").read_text())
    assert len(bonds) == d["broken"] and all(b["stretch"] > b["critical_stretch"] for b in bonds)
    assert len({b["bond"] for b in bonds}) == len(bonds)
    # the last VTU's damage is broken / total bonds per node, from the broken list
    from peri_cg.app import scene as scene_mod
    from peri_cg.app.build import build

    model = build(scene_mod.load(str(tmp_path / "scene.toml")))
    broken = np.bincount(model.bonds.pairs[[b["bond"] for b in bonds]].ravel(), minlength=model.body.n_nodes)
    total = model.bonds.family_sizes(model.body.n_nodes)
    last = sorted((out / "damage").glob("damage_*.vtu"))[-1]
    assert np.allclose(meshio.read(last).point_data["damage"], broken / total, rtol=0, atol=1e-15)
    assert (out / "damage.pvd").read_text().count("<DataSet") == d["increments_run"]
    for name in ("damage_curve.png", "damage_crack.png", "damage_bonds.csv"):
        assert (out / name).stat().st_size > 0
    md = (out / "report.md").read_text()
    assert "Damage (quasi-static crack at level 0" in md and "| bonds broken / total |" in md


def with_damage(**changes):
    import copy

    scene = copy.deepcopy(SCENE)
    for key, value in changes.items():
        if value is None:
            scene["damage"].pop(key, None)
        else:
            scene["damage"][key] = value
    return scene


BAD = [
    (with_damage(energy_release_rate=0.0), "damage.energy_release_rate: must be a positive finite number"),
    (with_damage(energy_release_rate=-4.0), "damage.energy_release_rate: must be a positive finite number"),
    (with_damage(energy_release_rate=None, critical_stretch=float("nan")), "damage.critical_stretch: must be a finite"),
    (with_damage(energy_release_rate=None, critical_stretch=float("inf")), "damage.critical_stretch: must be a finite"),
    (with_damage(energy_release_rate=None, critical_stretch=-1e-3), "damage.critical_stretch: must be a positive"),
    (with_damage(critical_stretch=1e-3), "damage: give exactly one of critical_stretch"),
    (with_damage(energy_release_rate=None), "damage: give exactly one of critical_stretch"),
    (with_damage(increments=0), "damage.increments: must be an integer >= 1"),
    (with_damage(increments=None), "damage.increments: missing"),
    (with_damage(max_iterations=0), "damage.max_iterations: must be an integer >= 1"),
    (with_damage(rule="smallest"), "damage.rule: 'smallest' is not one of"),
    (with_damage(monitor="middle"), "damage.monitor: 'middle' is no [[boundary]] region"),
    (with_damage(unbreakable=["grip"]), "damage.unbreakable[0]: 'grip' is no [[region]]"),
    (with_damage(solver="multigrid"), "damage.solver: 'multigrid' is not one of"),
    (with_damage(level=2), "damage.level: is a key of the coarse solver; add solver = \"coarse\""),
    (with_damage(solver="low_rank", fraction=0.5), "damage.fraction: is a key of the coarse solver"),
    (with_damage(solver="coarse", level=0), "damage.level: must be an integer >= 1"),
    (with_damage(solver="coarse", fraction=0.0), "damage.fraction: must lie in (0, 1]"),
    (with_damage(solver="coarse", fraction=1.5), "damage.fraction: must lie in (0, 1]"),
    (with_damage(solver="coarse", radius=-0.1), "damage.radius: must be a finite number >= 0"),
    (with_damage(solver="coarse", keep=["notch"]), "damage.keep[0]: 'notch' is no [[region]]"),
    (with_damage(solver="coarse", level=20), "damage.level: the body gives at most 5 coarsening levels"),
]


@pytest.mark.parametrize("scene, message", BAD + [
    (dict(with_damage(), material=[{"name": "m", "law": "lps", "bulk_modulus": 1e9, "shear_modulus": 5e8}]),
     "material[0].law: a bond-stretch criterion for law 'lps' is not implemented"),
    (dict(with_damage(), material=[{"name": "m", "law": "diffusion", "conductivity": 1.0}]),
     "material[0].law: a diffusion law has no bond stretch"),
    (dict(with_damage(), crack=[{"segment": [[0.15, -0.01], [0.15, 0.16]]}],  # cut through before any load
          boundary=[{"region": "left", "displacement": [0.0, 0.0]}, {"region": "right", "force": [1e3, 0.0]}]),
     "boundary: level 0: piece 1 of the body"),
], ids=lambda v: v if isinstance(v, str) else "")
def test_bad_damage_input_is_one_line_the_same_for_check_and_run(tmp_path, scene, message):
    refused_alike(tmp_path, scene, message, ("give", "use", "add", "e.g.", "not allowed", "is not one of", "prescribe"))


def refused_alike(tmp_path, scene, message: str, fixes) -> None:
    """`check` and `run` of `scene` both exit 2 with the same one error line, holding `message` and a
    word of `fixes` (it names the fix), and the run writes no report."""
    results = [run_scene(tmp_path / command, scene, command) for command in ("check", "run")
               if (tmp_path / command).mkdir() is None]
    for code, err in results:
        lines = [line for line in err.splitlines() if line.startswith("peri-cg: error:")]
        assert code == 2 and len(lines) == 1 and message in lines[0] and "Traceback" not in err, err
        assert any(word in lines[0] for word in fixes), lines[0]  # names the fix
    same = [err.splitlines()[-1].split("scene.toml: ", 1)[1] for _, err in results]
    assert same[0] == same[1]
    assert not (tmp_path / "run" / "out" / "report.json").exists()


@pytest.mark.parametrize("solver", ["low_rank", "coarse"])
def test_the_scene_solvers_break_level_0s_bonds_in_level_0s_order(tmp_path, solver):
    """damage.solver = "low_rank" and "coarse" (level 1, a kept region grown by the certificate) break
    the same bonds in the same increment and iteration as "level0", with the same curve to 1e-10 of
    its peak, factoring once where level 0 factors per solve; the report names the solver."""
    import json

    runs = {}
    for name, scene in (("level0", SCENE), (solver, with_damage(solver=solver, **(
            {"level": 1, "fraction": 0.9} if solver == "coarse" else {})))):
        (tmp_path / name).mkdir()
        code, err = run_scene(tmp_path / name, scene)
        assert code == 0, err
        out = tmp_path / name / "out"
        runs[name] = (json.loads((out / "report.json").read_text())["damage"],
                      json.loads((out / "damage_bonds.json").read_text()),
                      json.loads((out / "damage_curve.json").read_text())["rows"], (out / "report.md").read_text())
    (d0, bonds0, curve0, _), (d, bonds, curve, md) = runs["level0"], runs[solver]
    assert d0["broken"] > 0 and d["solver"] == solver and d0["solver"] == "level0"
    assert [(b["bond"], b["increment"], b["iteration"]) for b in bonds] == \
           [(b["bond"], b["increment"], b["iteration"]) for b in bonds0]
    loads0 = np.array([r["load"] for r in curve0])
    assert np.abs(np.array([r["load"] for r in curve]) - loads0).max() <= 1e-10 * np.abs(loads0).max()
    assert d["factorizations"] == 1 < d0["factorizations"]
    if solver == "coarse":
        assert d["counts"]["coarse_dofs"] < d["counts"]["level0_dofs"] and d["certificate"]["checks"] > 0
        assert "Damage (quasi-static crack on a coarse-grained body" in md and "| solver (factorizations) | coarse (1) |" in md


def test_the_iteration_cap_keeps_the_state_and_marks_the_run_incomplete(tmp_path):
    import json

    code, err = run_scene(tmp_path, with_damage(max_iterations=2))
    assert code == 0, err
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert not report["damage"]["complete"] and "after 2 solves" in report["damage"]["stop"]
    assert any("raise damage.max_iterations" in w for w in report["warnings"])
    assert (tmp_path / "out" / "damage_bonds.csv").exists() and (tmp_path / "out" / "damage.pvd").exists()


# --- mechanisms a crack leaves -------------------------------------------------------------------

def test_mechanisms_left_by_broken_bonds_are_pinned_without_changing_any_stretch(comm):
    """Two nodes A, B cut out of a plate but for the links C - A - B - D: a four-bar linkage (no node
    alone is loose, so only the null pivots show it), and a node E hanging by bonds along one
    diagonal line (a node-local mechanism, BondSet.loose_directions). Level0 solves it, and every
    stretch and reaction equals the minimum-norm least-squares solution's (unique: K z = 0 => H z = 0)."""
    from peri_cg.solvers.problem import Displacement, Problem

    h = 0.1
    body = grid([1.2, 0.6], h, thickness=0.1)
    bonds = find_bonds(body, 1.5 * h)          # nearest and diagonal neighbours
    bset = BondSet(body, bonds, BondBased(youngs_modulus=1e9))
    node = lambda x, y: int(np.argmin(np.linalg.norm(body.points - [x, y], axis=1)))  # noqa: E731
    A, B, C, D, E = node(0.55, 0.35), node(0.65, 0.35), node(0.45, 0.25), node(0.75, 0.25), node(0.25, 0.45)
    pairs = [tuple(p) for p in bonds.pairs]
    keep = {tuple(sorted(p)) for p in ((C, A), (A, B), (B, D))}
    diagonal = {tuple(sorted((E, node(0.15, 0.35)))), tuple(sorted((E, node(0.35, 0.55))))}
    remove = [b for b, p in enumerate(pairs) if ((A in p or B in p) and p not in keep) or (E in p and p not in diagonal)]
    bset.remove(remove)
    x = body.points[:, 0]
    problem = Problem([Displacement("left", np.flatnonzero(x < 0.1), [0.0, 0.0]),
                       Displacement("right", np.flatnonzero(x > 1.1), [1e-4, 2e-5])], body.volumes, 2, body.points)
    assert any(E in nodes for nodes, _ in bset.loose_directions())
    solver = qs.Level0(bset, comm)
    labels = bset.pieces()
    solution = solver.solve(qs.with_fragments(problem, [], bset.loose_directions()), labels)
    assert solver.mechanism_pins >= 1                       # the linkage needed the null-pivot path
    K = bset.stiffness().toarray()
    fixed, values = problem._constraints(lambda nodes: nodes)
    free = np.setdiff1d(np.arange(K.shape[0]), fixed)
    u = np.zeros(K.shape[0])
    u[fixed] = values
    u[free] = np.linalg.lstsq(K[np.ix_(free, free)], -K[np.ix_(free, fixed)] @ values, rcond=1e-12)[0]
    scale = np.abs(bset.stretch(u)).max()
    assert np.abs((bset.stretch(solution.u) - bset.stretch(u))[bset.intact]).max() <= 1e-9 * scale
    reaction = (K @ u).reshape(-1, 2)[np.flatnonzero(x > 1.1)].sum(axis=0)
    assert solution.forces["right"] == pytest.approx(reaction, rel=1e-9)


def test_load_control_stops_when_the_loaded_piece_comes_loose(comm):
    """The chain pulled by a force at its end: once the weakest bond breaks, the loaded piece is held
    by nothing (no equilibrium under load control): the run stops there, with no solve of it."""
    from peri_cg.solvers.problem import Displacement, Force, Problem

    bset, problem, settings = chain("largest")
    n = bset.body.n_nodes
    loaded = Problem([Displacement("left", np.array([0]), [0.0]), Force("right", np.array([n - 1]), total=[1500.0])],
                     bset.body.volumes, 1, bset.body.points)
    result = qs.run(bset, loaded, 2e-3, settings, comm)
    F = 1500.0 * np.array([c["factor"] for c in result.curve])
    assert [c["load"] for c in result.curve] == pytest.approx(F.tolist())
    stretch = 1500.0 / (bset.beta * 0.1)
    assert result.broken[0]["bond"] == int(np.argmax(stretch >= stretch.max() * (1 - 1e-12)))
    first = int(np.floor(2e-3 / stretch.max() * settings.increments)) + 1
    assert result.broken[0]["increment"] == first and len(result.broken) == 1
    assert result.separated and "held by no displacement condition" in result.stop
    assert result.curve[-1]["increment"] == first and not result.curve[-1]["equilibrium"]


def test_a_refused_solve_after_bonds_broke_keeps_the_state_and_marks_the_run_incomplete(comm):
    from peri_cg.errors import SingularSystem

    bset, problem, settings = chain("all")

    class Refusing(qs.Level0):
        def solve(self, problem, labels):
            if self.bondset.n_broken:
                raise SingularSystem("level 0: MUMPS found 1 null pivot(s)")
            return super().solve(problem, labels)

    result = qs.run(bset, problem, 2e-3, settings, comm, solver=Refusing(bset, comm))
    assert not result.complete and "the solve refused" in result.stop and result.broken and result.frames
    class Always(qs.Level0):
        def solve(self, problem, labels):
            raise SingularSystem("level 0: MUMPS found 1 null pivot(s)")

    fresh = chain("all")[0]
    with pytest.raises(SingularSystem):  # before any bond breaks the error is the scene's own
        qs.run(fresh, problem, 2e-3, settings, comm, solver=Always(fresh, comm))


def test_loose_directions_looked_at_again_after_breaks_equal_a_fresh_bond_sets():
    """The cached node-local mechanisms (only nodes of bonds broken since the last call are looked at
    again) equal those of a fresh BondSet with the same bonds broken, after every one of several
    rounds of random breaks that leave nodes with bonds on one line and nodes with none."""
    h = 0.1
    body = grid([1.0, 0.6], h, thickness=0.1)
    bonds = find_bonds(body, 1.5 * h)
    cached = BondSet(body, bonds, BondBased(youngs_modulus=1e9))
    rng = np.random.default_rng(3)
    assert cached.loose_directions() == []
    seen = 0
    for _ in range(6):
        cached.remove(rng.choice(np.flatnonzero(cached.intact), size=cached.n_bonds // 8, replace=False))
        fresh = BondSet(body, bonds, BondBased(youngs_modulus=1e9))
        fresh.remove(np.flatnonzero(~cached.intact))
        got, want = cached.loose_directions(), fresh.loose_directions()
        assert [(a, n.tolist()) for n, a in got] == [(a, n.tolist()) for n, a in want]
        seen += sum(len(n) for n, _ in got)
    assert seen > 0            # the rounds did leave mechanisms
