"""Exact coarsening: K^m against dense Schur complements, composition, energy, invariance, refinement."""
import numpy as np
import pytest
import scipy.sparse as sp

import peri_cg as pc
from peri_cg import coarsening as cg
from peri_cg import examples
from peri_cg.errors import SingularBlock
from peri_cg.linalg import dense, mumps
from peri_cg.solvers.problem import Displacement, Force, Problem, solve
from peri_cg.studies.invariance import compare, run_levels

pytestmark = pytest.mark.petsc


def dense_schur_reference(K, keep):
    """Independent reference: numpy solve of the full dense matrices."""
    K = K.toarray() if sp.issparse(K) else np.asarray(K)
    free = np.setdiff1d(np.arange(K.shape[0]), keep)
    return K[np.ix_(keep, keep)] - K[np.ix_(keep, free)] @ np.linalg.solve(K[np.ix_(free, free)], K[np.ix_(free, keep)])


def small_cases():
    """(name, body, bonds, law, dof) with several levels available."""
    bar = pc.grid([32.0], 1.0)
    plate = pc.grid([1.6, 0.8], 0.1).with_materials([(pc.Box([0, 0.3], [1.6, 0.5]), 1)])
    block = pc.grid([0.8, 0.8, 0.8], 0.1)
    plate_bonds = pc.cut(plate, pc.find_bonds(plate, 0.3015), [pc.SegmentCrack([0.8, 0.0], [0.8, 0.35])])
    two = [pc.BondBased(youngs_modulus=1.0), pc.BondBased(youngs_modulus=30.0)]
    return [
        ("bar-bond", bar, pc.find_bonds(bar, 3.0), pc.BondBased(youngs_modulus=1.0), 1),
        ("plate-bond-crack-composite", plate, plate_bonds, two, 2),
        ("plate-lps", plate, pc.find_bonds(plate, 0.2015), [pc.LPS.from_youngs(1.0, 0.3)] * 2, 2),
        ("plate-diffusion", plate, plate_bonds, [pc.Diffusion(1.0), pc.Diffusion(5.0)], 1),
        ("block-bond", block, pc.find_bonds(block, 0.2015), pc.BondBased(youngs_modulus=1.0), 3),
        ("block-lps", block, pc.find_bonds(block, 0.2015), pc.LPS.from_youngs(1.0, 0.2), 3),
    ]


CASES = small_cases()
IDS = [c[0] for c in CASES]


def clamped_keep(body):
    """Keep the first node layer along x so that every coarse problem can be constrained."""
    return np.flatnonzero(body.points[:, 0] < body.points[:, 0].min() + 0.5 * body.h)


@pytest.fixture(scope="module", params=CASES, ids=IDS)
def built(request):
    name, body, bonds, law, dof = request.param
    K = pc.stiffness(body, bonds, law)
    levels = 2 if body.dim == 3 else 3
    hierarchies = {source: cg.coarsen(body, K, dof, levels, clamped_keep(body), schur_from=source)
                   for source in cg.SCHUR_FROM}
    return body, K, dof, hierarchies


def test_levels_match_dense_schur_complement(built):
    body, K, dof, hierarchies = built
    for source, h in hierarchies.items():
        for level in h.levels[1:]:
            reference = dense_schur_reference(K, h[0].dofs(level.nodes))
            assert np.abs(level.K - reference).max() <= 1e-11 * np.abs(reference).max(), (source, level.index)


def test_schur_complements_from_level_0_and_from_the_previous_level_agree(built):
    _, _, _, hierarchies = built
    for direct, stepwise in zip(hierarchies["level_0"].levels[1:], hierarchies["previous_level"].levels[1:]):
        assert np.array_equal(direct.nodes, stepwise.nodes)
        assert np.abs(direct.K - stepwise.K).max() <= 1e-11 * np.abs(direct.K).max()


def test_every_level_symmetric_with_rigid_nullspace(built):
    body, _, dof, hierarchies = built
    for level in hierarchies["level_0"].levels:
        K = level.K.toarray() if sp.issparse(level.K) else level.K
        assert np.abs(K - K.T).max() <= 1e-13 * np.abs(K).max()
        R = pc.rigid_body_modes(body.points[level.nodes], dof)
        assert np.linalg.norm(K @ R) <= 1e-10 * np.linalg.norm(K) * np.linalg.norm(R)


def test_energy_equality_through_solution_operator(built):
    _, _, _, hierarchies = built
    h = hierarchies["level_0"]
    rng = np.random.default_rng(1)
    for m in range(1, len(h)):
        S = h.solution_operator(m)
        u = rng.standard_normal(h[m].n_dofs)
        fine = h[m - 1].K @ (S @ u)
        assert u @ h[m].K @ u == pytest.approx((S @ u) @ fine, rel=1e-10)
        # S^m restricted to the retained DOFs is the identity, and S^mT K^{m-1} S^m = K^m.
        kept = h.transfer(m).kept
        assert np.array_equal(S[kept], np.eye(len(kept)))


def test_volumes_conserved_and_nested(built):
    body, _, _, hierarchies = built
    h = hierarchies["level_0"]
    for below, level in zip(h.levels, h.levels[1:]):
        assert level.volumes.sum() == pytest.approx(body.volumes.sum(), rel=1e-13)
        assert np.all(np.isin(level.nodes, below.nodes))
        assert np.all(level.volumes > 0)


def test_grid_selection_keeps_every_other_node():
    body = pc.grid([3.2, 1.6], 0.1)  # 32 x 16 nodes
    h = cg.coarsen(body, pc.stiffness(body, pc.find_bonds(body, 0.3015), pc.BondBased(youngs_modulus=1.0)), 2, 3)
    assert [lev.n_nodes for lev in h.levels] == [512, 128, 32, 8]
    ij = np.rint(body.points / 0.1 - 0.5).astype(int)
    for lev in h.levels:
        assert np.all(ij[lev.nodes] % 2**lev.index == 0)


def test_unstructured_selection_ratio():
    rng = np.random.default_rng(3)
    points = rng.uniform(0, 1, size=(2000, 2))
    body = pc.Body(points, np.full(2000, 1.0 / 2000))
    nodes = cg.select_retained(body, np.arange(2000), 1, np.array([], dtype=int), cg.lattice_index(body))
    assert cg.lattice_index(body) is None
    assert 0.15 < len(nodes) / 2000 < 0.35  # one node per 2h cell: about 1/4 in 2D
    again = cg.select_retained(body, np.arange(2000), 1, np.array([], dtype=int), None)
    assert np.array_equal(nodes, again)  # deterministic


def test_volume_aggregation_tie_rule():
    # 1D: fine nodes 0..4, coarse 0, 2, 4: node 1 is equidistant from 0 and 2 and goes to 0.
    points = np.arange(5.0)[:, None]
    volumes = cg.aggregate_volumes(points, np.ones(5), np.arange(5), np.array([0, 2, 4]))
    assert volumes.tolist() == [2.0, 2.0, 1.0]


def test_micromodulus_zero_across_crack_at_level_0_and_nonzero_after():
    body = pc.grid([1.6, 0.8], 0.1)
    crack = pc.SegmentCrack([0.8, 0.0], [0.8, 0.8])  # cuts the plate in two
    bonds = pc.cut(body, pc.find_bonds(body, 0.3015), [crack])
    left = body.points[:, 0] < 0.8
    keep = np.concatenate([clamped_keep(body), np.flatnonzero(body.points[:, 0] > 1.5)])
    h = cg.coarsen(body, pc.stiffness(body, bonds, pc.BondBased(youngs_modulus=1.0)), 2, 2, keep)
    for lev in h.levels:
        x = int(np.flatnonzero(left[lev.nodes])[0])
        C = lev.micromodulus(x)
        across = ~left[lev.nodes]
        # Two disconnected pieces stay uncoupled at every level: C = 0 across the crack.
        assert np.abs(C[across]).max() == 0.0
    x = h[0].local([int(np.flatnonzero(left)[0])])[0]
    assert np.count_nonzero(np.abs(h[0].micromodulus(x)).sum(axis=(1, 2))) < 30  # level 0 is local
    # The coarse micromodulus is nonlocal: x couples to every node of its own piece.
    x1 = int(np.flatnonzero(left[h[1].nodes])[0])
    C1 = h[1].micromodulus(x1)
    assert np.all(np.abs(C1[left[h[1].nodes]]).sum(axis=(1, 2)) > 0)


def test_micromodulus_matches_level0_bond_based_formula():
    body = pc.grid([1.0, 1.0], 0.1)
    law = pc.BondBased(youngs_modulus=2.0)
    bonds = pc.find_bonds(body, 0.3015)
    h = cg.coarsen(body, pc.stiffness(body, bonds, law), 2, 0)
    i, k = bonds.pairs[7]
    xi = body.points[k] - body.points[i]
    c = law.bond_constant(2, bonds.horizon, body.section)
    expected = c * np.outer(xi, xi) / np.linalg.norm(xi) ** 3
    assert np.allclose(h[0].micromodulus(i, [k])[0], expected, rtol=1e-13)


def test_schur_singular_block_is_refused():
    # Two nodes bonded to each other only, both excluded: K_ff singular (a floating piece).
    body = pc.Body(np.array([[0.0], [1.0], [5.0], [6.0]]), np.ones(4))
    bonds = pc.find_bonds(body, 1.5)
    K = pc.stiffness(body, bonds, pc.BondBased(youngs_modulus=1.0))
    with pytest.raises(SingularBlock):
        mumps.mumps_schur(K, np.array([0, 1]))
    with pytest.raises(SingularBlock):
        dense.dense_schur(K.toarray(), np.array([0, 1]))


def test_too_many_levels_is_a_clear_error():
    body = pc.grid([0.8, 0.8], 0.1)
    K = pc.stiffness(body, pc.find_bonds(body, 0.3015), pc.BondBased(youngs_modulus=1.0))
    with pytest.raises(pc.InputError, match="coarsening levels"):
        cg.coarsen(body, K, 2, 5)


# --- static problems and force invariance ---------------------------------------------------

@pytest.mark.mpi
@pytest.mark.parametrize("pull", ["displacement", "force"])
def test_force_invariance_composite_bar(pull):
    study = examples.composite_bar_crack(spacing=0.05, pull=pull)
    K0 = examples.level0_stiffness(study)
    hierarchy, solutions = run_levels(study.body, K0, 2, study.problem, 3)
    results = compare(solutions, hierarchy, "right")
    for r in results[1:]:
        assert r.max_rel_displacement_diff < 1e-10, r
        assert r.rel_end_force_diff < 1e-10, r
    # The reactions balance the applied end force, and a pulled bar reports a positive end force.
    for s in solutions:
        assert s.forces["right"][0] > 0
        assert np.allclose(s.forces["left"] + s.forces["right"], 0.0, atol=1e-9 * abs(s.forces["right"][0]))


@pytest.mark.mpi
def test_level0_solve_matches_dense_numpy_solve():
    study = examples.composite_bar_crack(spacing=0.1, pull="force")
    K0 = examples.level0_stiffness(study)
    h = cg.coarsen(study.body, K0, 2, 0)
    sol = solve(h[0], study.problem, _world())
    fixed, values = study.problem.constraints(h[0])
    f = study.problem.load(h[0])
    free = np.setdiff1d(np.arange(h[0].n_dofs), fixed)
    K = K0.toarray()
    u = np.zeros(h[0].n_dofs)
    u[free] = np.linalg.solve(K[np.ix_(free, free)], f[free])
    assert np.abs(sol.u.ravel() - u).max() <= 1e-10 * np.abs(u).max()


def test_refinement_round_trip_whole_body_and_region():
    study = examples.composite_bar_crack(spacing=0.05, pull="displacement")
    K0 = examples.level0_stiffness(study)
    hierarchy, solutions = run_levels(study.body, K0, 2, study.problem, 3)
    u0 = solutions[0].u
    for m in (1, 2, 3):
        for to in range(m):
            whole = hierarchy.refine(solutions[m].u, m, to=to)
            assert np.abs(whole - u0[hierarchy[to].nodes]).max() <= 1e-10 * np.abs(u0).max()
    region = pc.Ball([2.0, 0.3], 0.25)
    for to in (0, 1):
        local = hierarchy.refine(solutions[3].u, 3, to=to, region=region)
        solved = np.isfinite(local[:, 0])
        on_level = study.body.points[hierarchy[to].nodes]
        assert np.array_equal(solved, np.linalg.norm(on_level - [2.0, 0.3], axis=1) <= 0.25)
        assert np.abs(local[solved] - u0[hierarchy[to].nodes][solved]).max() <= 1e-10 * np.abs(u0).max()


def test_problem_input_errors():
    body = pc.grid([0.8, 0.4], 0.1)
    with pytest.raises(pc.InputError, match="components"):
        Problem([Displacement("left", np.array([0]), [0.0])], body.volumes, 2)
    with pytest.raises(pc.InputError, match="selects no node"):
        Problem([Force("right", np.array([], dtype=int), total=[1.0, 0.0])], body.volumes, 2)
    with pytest.raises(pc.InputError, match="unique"):
        Problem([Displacement("a", np.array([0]), [0.0, 0.0]), Displacement("a", np.array([1]), [0.0, 0.0])],
                body.volumes, 2)
    K = pc.stiffness(body, pc.find_bonds(body, 0.3015), pc.BondBased(youngs_modulus=1.0))
    h = cg.coarsen(body, K, 2, 1)
    dropped = np.setdiff1d(np.arange(body.n_nodes), h[1].nodes)[:1]
    with pytest.raises(pc.InputError, match="keep"):
        Problem([Displacement("a", dropped, [0.0, 0.0])], body.volumes, 2).constraints(h[1])


def test_operators_are_built_only_when_needed():
    body = pc.grid([1.6, 0.8], 0.1)
    K = pc.stiffness(body, pc.find_bonds(body, 0.3015), pc.BondBased(youngs_modulus=1.0))
    h = cg.coarsen(body, K, 2, 3, clamped_keep(body), schur_from="level_0", build=[])
    assert [lev.built for lev in h.levels] == [True, False, False, False]
    h[3]
    assert [lev.built for lev in h.levels] == [True, False, False, True]
    assert h.counts == {"schur_from_level0": 1, "schur_from_dense": 0, "solution_operators": 0, "factorizations": 0}
    stepwise = cg.coarsen(body, K, 2, 3, clamped_keep(body), schur_from="previous_level", build=[])
    stepwise[3]
    assert stepwise.counts["schur_from_level0"] == 1 and stepwise.counts["schur_from_dense"] == 2
    assert np.abs(stepwise[3].K - h[3].K).max() <= 1e-11 * np.abs(h[3].K).max()


@pytest.mark.parametrize("old, new", [("direct", "level_0"), ("level", "previous_level")])
def test_the_old_option_route_still_works_with_a_deprecation_warning(old, new):
    """route = "direct" | "level" (the exact method's option before schur_from) is mapped to schur_from
    with a one-line DeprecationWarning naming the new key and value; the levels are the same."""
    body = pc.grid([1.6, 0.8], 0.1)
    K = pc.stiffness(body, pc.find_bonds(body, 0.3015), pc.BondBased(youngs_modulus=1.0))
    with pytest.warns(DeprecationWarning) as caught:
        before = cg.coarsen(body, K, 2, 3, clamped_keep(body), route=old)
    message = str(caught[0].message)
    assert len(caught) == 1 and "\n" not in message, message
    assert f"coarsening.route = {old!r} is deprecated" in message and f"schur_from = {new!r}" in message
    after = cg.coarsen(body, K, 2, 3, clamped_keep(body), schur_from=new)
    assert before.method.options == after.method.options == {"schur_from": new}
    assert before.method.describe() == after.method.describe() == f"method 'exact' (schur_from {new!r})"
    assert before.counts == after.counts
    for a, b in zip(before.levels, after.levels):
        assert np.array_equal(a.nodes, b.nodes) and np.array_equal(a.volumes, b.volumes)
        assert np.abs(a.K - b.K).max() <= 1e-14 * np.abs(b.K).max()


@pytest.mark.parametrize("options, field, words", [
    ({"schur_from": "sideways"}, "coarsening.schur_from",
     ["schur_from", "'sideways'", "['level_0', 'previous_level']"]),
    ({"route": "sideways"}, "coarsening.route", ["'sideways'", "schur_from", "['level_0', 'previous_level']"]),
    ({"route": "level", "schur_from": "previous_level"}, "coarsening.route", ["give schur_from alone"]),
])
def test_a_bad_schur_from_names_the_field_and_the_valid_values(options, field, words):
    with pytest.raises(pc.InputError) as error:
        cg.make("exact", **options)
    assert error.value.field == field
    for word in words:
        assert word in str(error.value), (word, str(error.value))


def test_a_cache_written_with_the_old_option_name_loads_as_the_same_method():
    method = cg.Exact.from_cache({"route": np.asarray("level")})
    assert method.schur_from == "previous_level" and method.describe() == cg.Exact("previous_level").describe()
    assert set(cg.Exact().cache_fields()) == {"schur_from"}


@pytest.mark.mpi
def test_distributed_solves_equal_serial_solves():
    """Every level solved on all ranks (COMM_WORLD) equals the same solve on one process (COMM_SELF)."""
    from petsc4py import PETSc

    study = examples.composite_bar_crack(spacing=0.1, pull="force")
    K0 = examples.level0_stiffness(study)
    h = cg.coarsen(study.body, K0, 2, 2, study.problem.nodes_to_keep())
    for m in range(3):
        world = solve(h[m], study.problem, PETSc.COMM_WORLD)
        alone = solve(h[m], study.problem, PETSc.COMM_SELF)
        assert np.abs(world.u - alone.u).max() <= 1e-12 * np.abs(alone.u).max()
        for name in alone.forces:
            assert np.allclose(world.forces[name], alone.forces[name], rtol=1e-12, atol=1e-12 * 1e3)


def _world():
    from petsc4py import PETSc

    return PETSc.COMM_WORLD
