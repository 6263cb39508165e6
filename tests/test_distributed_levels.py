"""Distributed hierarchies (issue 12, items 2 and 3): every level built and held across the ranks.

Each test compares the distributed hierarchy on COMM_WORLD with an independent serial computation
in the same process: the serial localized method (scipy, coarsening/localized.py) at the same
radius and group, the exact Schur complement (dense), and the distributed route itself on
COMM_SELF (the same algorithm on one rank). Runs serially, on 2 ranks (make test-mpi) and on 3
(tests/test_serial_parallel.py).
"""
from __future__ import annotations

import numpy as np
import pytest

import peri_cg as pc
from peri_cg.coarsening.distributed_hierarchy import coarsen_distributed
from peri_cg.coarsening.hierarchy import coarsen
from peri_cg.linalg import petsc
from peri_cg.model.assembly import stiffness_parts
from peri_cg.model.discretization import Discretization
from peri_cg.solvers.problem import Displacement, Force, Problem, solve

pytestmark = [pytest.mark.mpi, pytest.mark.petsc]

H = 0.125
CRACK = pc.SegmentCrack((2.01, -1.0), (2.01, 1.1))
CASES = {
    "plate-bb-crack": lambda: (pc.grid((4.0, 2.0), H), pc.BondBased(youngs_modulus=3.0, plane="stress"), [CRACK], False),
    "plate-lps-vc": lambda: (pc.grid((4.0, 2.0), H), pc.LPS.from_youngs(3.0, 0.3), [], True),
    "plate-diffusion-composite": lambda: (
        pc.grid((4.0, 2.0), H).with_materials([(pc.Ball((2.0, 1.0), 0.6), 1)]),
        {0: pc.Diffusion(conductivity=1.0), 1: pc.Diffusion(conductivity=1e3)}, [CRACK], False),
    "block-lps": lambda: (pc.grid((2.0, 1.0, 1.0), 0.25), pc.LPS.from_youngs(3.0, 0.2), [], False),
}
RADIUS = {"block-lps": 1}


def _setup(name):
    body, law, cracks, correction = CASES[name]()
    horizon = (2.015 if body.dim == 3 else 3.015) * body.h
    disc = Discretization(body, horizon, law, cracks, correction)
    keep = np.flatnonzero(body.points[:, 0] < body.h)
    return disc, keep


def _serial(disc, keep, levels, radius, group):
    body = disc.body
    bonds = pc.cut(body, pc.find_bonds(body, disc.horizon, volume_correction=disc.volume_correction), disc.cracks)
    K0 = pc.stiffness(body, bonds, disc.materials)
    parts = stiffness_parts(body, bonds, disc.materials)
    return coarsen(body, K0, disc.dof, levels, keep, method="localized", radius=radius, group=group, parts=parts)


def _pulled_plate():
    """(disc, problem, kept nodes) of the cracked plate clamped at the left and pulled at the right."""
    disc, keep = _setup("plate-bb-crack")
    body = disc.body
    right = np.flatnonzero(body.points[:, 0] > body.points[:, 0].max() - body.h)
    problem = Problem([Displacement("left", keep, [0.0, 0.0]), Displacement("right", right, [1e-3, None])],
                      body.volumes, disc.dof, body.points)
    return disc, problem, np.union1d(keep, right)


def _relative(A, B) -> float:
    return float(abs(A - B).max() / abs(B).max())


@pytest.mark.parametrize("name", list(CASES))
def test_levels_equal_the_serial_localized_levels(PETSc, name):
    disc, keep = _setup(name)
    radius = RADIUS.get(name, 2)
    serial = _serial(disc, keep, 2, radius, 1)
    with coarsen_distributed(disc, PETSc.COMM_WORLD, 2, keep, radius=radius, group=1, certify=False) as dist:
        for m in range(3):
            level = dist[m]
            assert np.array_equal(level.nodes, serial[m].nodes)
            assert np.allclose(level.volumes, serial[m].volumes, rtol=1e-14, atol=0)
            assert _relative(level.K, serial[m].K) <= 1e-12  # level.K: gathered from the distributed Mat
            if m:
                assert _relative(level.transfer.P.array, serial[m].transfer.P.array) <= 1e-12
                # Held across the ranks: each rank has its own rows of P and K^m only.
                first, stop = petsc.node_range(level.nodes.size, PETSc.COMM_WORLD)
                assert level.operator.mat.getOwnershipRange() == (disc.dof * first, disc.dof * stop)
        assert np.array_equal(dist.pieces, serial[0].pieces)


def test_error_bounds_are_the_same_on_any_rank_count_and_route_and_certify(PETSc):
    """The distributed certificate on COMM_WORLD equals the one on COMM_SELF and the serial
    (scipy) localized method's to 1e-12, and lies above the true error ||K^m - K*|| / ||K*|| of
    the exact Schur complement K*."""
    disc, keep = _setup("plate-bb-crack")
    stats = {}
    for name, comm in (("world", PETSc.COMM_WORLD), ("self", PETSc.COMM_SELF)):
        with coarsen_distributed(disc, comm, 1, keep, radius=3, group=1) as dist:
            stats[name] = dist[1].stats
            K1 = dist[1].K.toarray()
            nodes = dist[1].nodes
    exact = _serial(disc, keep, 1, radius=3, group=1)
    stats["serial"] = exact[1].stats
    for key in ("error_bound", "error_bound_absolute", "transfer_bound", "lambda_min_ff"):
        for name in ("self", "serial"):
            a, b = stats["world"][key], stats[name][key]
            assert abs(a - b) <= 1e-12 * abs(b), (key, name)
    K0 = exact[0].K.toarray()
    kept = (disc.dof * nodes[:, None] + np.arange(disc.dof)).ravel()
    free = np.setdiff1d(np.arange(K0.shape[0]), kept)
    star = K0[np.ix_(kept, kept)] - K0[np.ix_(kept, free)] @ np.linalg.solve(K0[np.ix_(free, free)],
                                                                            K0[np.ix_(free, kept)])
    true = np.linalg.norm(K1 - star, 2) / np.linalg.norm(star, 2)
    assert 0 < true <= stats["world"]["error_bound"]
    assert np.linalg.eigvalsh(K1 - star).min() >= -1e-12 * np.abs(star).max()  # stiffer, never softer


@pytest.mark.parametrize("name", ["plate-bb-crack", "plate-lps-vc", "block-lps"])
def test_solutions_and_end_forces_equal_the_serial_ones(PETSc, name):
    """Direct solves on the distributed levels (MUMPS across the ranks) against the serial
    localized hierarchy's solves: displacements and end forces to 1e-12, and refinement with P
    (whole, and in a region from the rows of P)."""
    disc, keep = _setup(name)
    body = disc.body
    x = body.points[:, 0]
    right = np.flatnonzero(x > x.max() - body.h)
    zeros = [0.0] * disc.dof
    top = np.flatnonzero(body.points[:, -1] > body.points[:, -1].max() - body.h)
    problem = Problem([Displacement("left", keep, zeros), Displacement("right", right, [1e-3] + [None] * (disc.dof - 1)),
                       Force("top", top, total=[0.0] + [-1e-2] * (disc.dof - 1))], body.volumes, disc.dof, body.points)
    radius = RADIUS.get(name, 2)
    keep_all = np.union1d(np.union1d(keep, right), top)
    serial = _serial(disc, keep_all, 2, radius, 1)
    with coarsen_distributed(disc, PETSc.COMM_WORLD, 2, keep_all, radius=radius, group=1, certify=False) as dist:
        for m in range(3):
            mine = solve(dist[m], problem, PETSc.COMM_WORLD)
            want = solve(serial[m], problem, PETSc.COMM_SELF)
            scale = np.abs(want.u).max()
            assert np.abs(mine.u - want.u).max() <= 1e-12 * scale
            for key, force in want.forces.items():
                assert np.abs(mine.forces[key] - force).max() <= 1e-12 * np.abs(want.forces["right"]).max(), key
            refined = dist.prolong(mine.u.ravel(), m)
            expected = want.u.ravel() if m == 0 else serial[m].transfer.prolong(want.u.ravel())
            assert np.abs(refined - expected).max() <= 1e-12 * scale
            if m > 0:  # in a region: each rank's own rows of P, gathered
                region = lambda p: np.linalg.norm(p - p.mean(axis=0), axis=1) < 0.5  # noqa: E731
                local = dist.refine(mine.u, m, region=region)
                inside = np.isfinite(local[:, 0])
                assert 0 < inside.sum() < body.n_nodes
                assert np.abs(local[inside] - serial.refine(want.u, m, region=region)[inside]).max() <= 1e-12 * scale


@pytest.mark.parametrize("name", ["plate-bb-crack", "block-lps"])
def test_first_guess_from_the_coarse_nodes_near_each_rank_equals_the_whole_levels(PETSc, name):
    """P_0's weights at each rank's local nodes from the coarse nodes near them only
    (distributed.local_weights) equal those from the whole level: the nearest coarse nodes, ties
    (equidistant on the lattice) to the lower index, are the same."""
    from peri_cg.coarsening.layout import local_weights, patch_reach
    from peri_cg.coarsening.interpolation import TIE, linear_weights
    from peri_cg.coarsening.selection import level_nodes

    disc, keep = _setup(name)
    body = disc.body
    for m in (1, 2):
        nodes = level_nodes(body, m, keep)[m][0]
        local = disc.local(PETSc.COMM_WORLD, patch_reach(disc, m, 1, 1))
        whole = linear_weights(body.points[nodes], local.body.points, TIE * body.h)
        near = local_weights(body, nodes, local.body.points, m)
        assert near.shape == whole.shape
        assert abs(near - whole).max() <= 1e-14, m
        assert near.nnz == whole.nnz


def test_micromodulus_rows_equal_the_serial_ones(PETSc):
    """C^m(x, .) of a node (the micromodulus figure's rows) from the distributed levels against
    the serial localized hierarchy, every level, to 1e-12 of the row's largest block."""
    disc, keep = _setup("plate-bb-crack")
    x0 = int(np.argmin(np.linalg.norm(disc.body.points - [1.0, 1.0], axis=1)))
    keep = np.union1d(keep, [x0])
    serial = _serial(disc, keep, 2, 2, 1)
    with coarsen_distributed(disc, PETSc.COMM_WORLD, 2, keep, radius=2, group=1, certify=False) as dist:
        for m in range(3):
            x = int(serial[m].local([x0])[0])
            want, have = serial[m].micromodulus(x), dist[m].micromodulus(x)
            assert np.abs(have - want).max() <= 1e-12 * np.abs(want).max(), m
        assert all(np.array_equal(np.isnan(a), np.isnan(b)) for a, b in zip(dist.log_micromodulus(x0),
                                                                              serial.log_micromodulus(x0)))


def test_no_rank_holds_all_of_the_level_zero_model(PETSc):
    """On several ranks each local model is a part of the body (ghosts included) and K^0's rows
    are split; serially the local model is the body."""
    from peri_cg.coarsening.distributed_hierarchy import level0

    body = pc.grid((8.0, 2.0), H)
    disc = Discretization(body, 3.015 * H, pc.BondBased(youngs_modulus=1.0))
    local = disc.local(PETSc.COMM_WORLD, disc.stencil())
    K0, _ = level0(disc, PETSc.COMM_WORLD, local)
    try:
        size = PETSc.COMM_WORLD.getSize()
        assert local.n_owned == np.diff(petsc.node_range(body.n_nodes, PETSc.COMM_WORLD))[0]
        if size > 1:
            assert len(local.nodes) < body.n_nodes
        else:
            assert len(local.nodes) == body.n_nodes
        rows = K0.getOwnershipRange()
        assert rows[1] - rows[0] == 2 * local.n_owned
    finally:
        K0.destroy()


def test_multigrid_on_the_distributed_hierarchy(PETSc):
    """PCMG with the distributed P's: the interpolations equal the serial ones (constrained), and
    CG takes the same iterations to the same solution as on the serial hierarchy."""
    from peri_cg.solvers.multigrid import constrained_interpolation, interpolation, solve_multigrid

    disc, problem, keep_all = _pulled_plate()
    body = disc.body
    serial = _serial(disc, keep_all, 2, 2, 1)
    with coarsen_distributed(disc, PETSc.COMM_WORLD, 2, keep_all, radius=2, group=1, certify=False) as dist:
        for fine, coarse in ((0, 1), (1, 2), (0, 2)):
            P = interpolation(dist, problem, fine, coarse, PETSc.COMM_WORLD)
            try:
                want = constrained_interpolation(serial, problem, fine, coarse)
                assert _relative(petsc.gather_matrix(P), want) <= 1e-12
            finally:
                P.destroy()
        runs = [(solve_multigrid(dist, problem, PETSc.COMM_WORLD, levels=levels),
                 solve_multigrid(serial, problem, PETSc.COMM_SELF, levels=levels)) for levels in (None, [0, 2])]
    # [0, 2]: the coarse operator is the hierarchy's K^2, not a Galerkin product: the same operator.
    for (mine, stats), (want, want_stats) in runs:
        assert abs(stats["iterations"] - want_stats["iterations"]) <= 1
        assert stats["relative_residual"] <= 1e-10
        assert np.abs(mine.u - want.u).max() <= 1e-8 * np.abs(want.u).max()


@pytest.mark.parametrize("name", list(CASES))
def test_smoothed_levels_equal_the_serial_smoothed_levels(PETSc, name):
    """The smoothed method (coarsening/smoothed.py) across the ranks: P (with its Gershgorin
    damping reduced over the ranks) and K^m equal the serial ones to 1e-12, each rank holding its
    own rows."""
    from peri_cg.coarsening.distributed_hierarchy import hierarchy_on, level0
    from peri_cg.coarsening.smoothed import Smoothed

    disc, keep = _setup(name)
    body = disc.body
    bonds = pc.cut(body, pc.find_bonds(body, disc.horizon, volume_correction=disc.volume_correction), disc.cracks)
    K0_serial = pc.stiffness(body, bonds, disc.materials)
    for sweeps in (0, 2):
        serial = coarsen(body, K0_serial, disc.dof, 2, keep, Smoothed(sweeps))
        K0, labels = level0(disc, PETSc.COMM_WORLD)
        with hierarchy_on(disc, K0, labels, PETSc.COMM_WORLD, 2, keep, Smoothed(sweeps)) as dist:
            for m in (1, 2):
                level = dist[m]
                assert np.array_equal(level.nodes, serial[m].nodes)
                assert _relative(level.transfer.P.array, serial[m].transfer.P.array) <= 1e-12, (sweeps, m)
                assert _relative(level.K, serial[m].K) <= 1e-12, (sweeps, m)
                assert np.isclose(level.stats["omega"], serial[m].stats["omega"], rtol=1e-14, atol=0)
                first, stop = petsc.node_range(body.n_nodes, PETSc.COMM_WORLD)
                assert level.transfer.P.mat.getOwnershipRange() == (disc.dof * first, disc.dof * stop)



def test_multigrid_on_the_distributed_smoothed_hierarchy(PETSc):
    """PCMG on the distributed smoothed levels: the same iterations (to one) and solution as on the
    serial smoothed hierarchy, two-level [0, 1] and [0, 2]."""
    from peri_cg.coarsening.distributed_hierarchy import hierarchy_on, level0
    from peri_cg.coarsening.smoothed import Smoothed
    from peri_cg.solvers.multigrid import solve_multigrid

    disc, problem, keep_all = _pulled_plate()
    body = disc.body
    bonds = pc.cut(body, pc.find_bonds(body, disc.horizon), disc.cracks)
    serial = coarsen(body, pc.stiffness(body, bonds, disc.materials), disc.dof, 2, keep_all, Smoothed(1))
    K0, labels = level0(disc, PETSc.COMM_WORLD)
    with hierarchy_on(disc, K0, labels, PETSc.COMM_WORLD, 2, keep_all, Smoothed(1)) as dist:
        for levels in ([0, 1], [0, 2]):
            mine, stats = solve_multigrid(dist, problem, PETSc.COMM_WORLD, levels=levels)
            want, want_stats = solve_multigrid(serial, problem, PETSc.COMM_SELF, levels=levels)
            assert abs(stats["iterations"] - want_stats["iterations"]) <= 1, (stats, want_stats)
            assert stats["relative_residual"] <= 1e-10
            assert np.abs(mine.u - want.u).max() <= 1e-8 * np.abs(want.u).max()


@pytest.mark.parametrize("knobs", [{"radius": 0}, {"radius": 2.5}, {"group": -1}])
def test_bad_knobs_are_refused_before_any_work(PETSc, knobs):
    """The distributed route checks its radius and group as the serial method does."""
    disc, keep = _setup("plate-bb-crack")
    with pytest.raises(pc.InputError, match="whole number >= 1") as error:
        coarsen_distributed(disc, PETSc.COMM_WORLD, 1, keep, **{"radius": 2, **knobs}, certify=False)
    assert error.value.field == f"coarsening.{next(iter(knobs))}"


def test_an_error_on_one_rank_is_raised_on_every_rank(PETSc):
    """Local work (a rank's local model, its patch solves) that fails on one rank raises that
    rank's error, with its field, on every rank: no rank is left waiting in the next collective."""
    comm = PETSc.COMM_WORLD
    last = comm.getSize() - 1

    def fails_on_the_last_rank():
        if comm.getRank() == last:
            raise pc.InputError(f"rank {last} found a singular patch", field="horizon")
        return comm.getRank()

    with pytest.raises(pc.InputError, match=f"rank {last} found a singular patch") as error:
        petsc.on_every_rank(comm, fails_on_the_last_rank)
    assert error.value.field == "horizon"
    assert petsc.on_every_rank(comm, comm.getRank) == comm.getRank()
    comm.barrier()  # every rank got here


def test_the_tolerance_search_chooses_the_serial_radii(PETSc):
    """coarsening.tolerance on the distributed route: the serial method's radius search on the
    same bounds, so the same radii tried, the same level and the same bound, to 1e-12."""
    disc, keep = _setup("plate-bb-crack")
    body = disc.body
    bonds = pc.cut(body, pc.find_bonds(body, disc.horizon), disc.cracks)
    serial = coarsen(body, pc.stiffness(body, bonds, disc.materials), disc.dof, 1, keep, method="localized",
                     tolerance=1e-3, group=1, exact_when_dense=False, parts=stiffness_parts(body, bonds, disc.materials))
    with coarsen_distributed(disc, PETSc.COMM_WORLD, 1, keep, group=1, tolerance=1e-3) as dist:
        mine, want = dist[1].stats, serial[1].stats
        assert mine["radii_tried"] == want["radii_tried"] and len(want["radii_tried"]) >= 2
        assert abs(mine["error_bound"] - want["error_bound"]) <= 1e-12 * want["error_bound"] <= 1e-3
        assert _relative(dist[1].K, serial[1].K) <= 1e-12


@pytest.mark.parametrize("name", ["plate-bb-crack", "block-lps"])
def test_the_distributed_implicit_level_is_the_exact_schur_complement(PETSc, name):
    """The matrix-free exact level on a distributed K^0 (inner CG across the ranks): its products
    equal the dense Schur complement's, and its solve and end forces the exact serial level's,
    to the inner tolerance; its transfer is the exact S."""
    from peri_cg.coarsening.distributed_hierarchy import hierarchy_on, level0
    from peri_cg.coarsening.implicit import Implicit

    disc, keep = _setup(name)
    body = disc.body
    x = body.points[:, 0]
    right = np.flatnonzero(x > x.max() - body.h)
    problem = Problem([Displacement("left", keep, [0.0] * disc.dof),
                       Displacement("right", right, [1e-3] + [None] * (disc.dof - 1))], body.volumes, disc.dof,
                      body.points)
    keep_all = np.union1d(keep, right)
    comm = PETSc.COMM_WORLD
    K0, labels = level0(disc, comm)
    exact = coarsen(body, petsc.gather_matrix(K0), disc.dof, 1, keep_all, method="exact")
    with hierarchy_on(disc, K0, labels, comm, 1, keep_all, Implicit(tolerance=1e-11, radius=1)) as dist:
        level = dist[1]
        assert np.array_equal(level.nodes, exact[1].nodes)
        star = exact[1].K
        v = np.random.default_rng(1).standard_normal(level.n_dofs)
        assert np.abs(level.operator @ v - star @ v).max() <= 1e-8 * np.abs(star @ v).max()
        mine, want = solve(level, problem, comm), solve(exact[1], problem, PETSc.COMM_SELF)
        assert np.abs(mine.u - want.u).max() <= 1e-8 * np.abs(want.u).max()
        assert np.abs(mine.forces["right"] - want.forces["right"]).max() <= 1e-8 * np.abs(want.forces["right"]).max()
        refined = dist.prolong(want.u.ravel(), 1)
        assert np.abs(refined - exact.refine(want.u, 1).ravel()).max() <= 1e-8 * np.abs(want.u).max()
        assert 0 < level.stats["error_bound"] < 1e-6


def test_thesymmetric_copy_of_a_level_takes_entries_outside_the_transposed_pattern(PETSc):
    """(K + K^T) / 2 of a Mat whose stored pattern is not symmetric (products on several ranks
    stored a few entries whose transposes they did not, 3D on 2 ranks): equal to the dense sum."""
    import scipy.sparse as sp

    n = 12
    rng = np.random.default_rng(3)
    dense = np.triu(rng.standard_normal((n, n)))  # entries above the diagonal only: not symmetric
    dense[np.abs(dense) < 0.5] = 0.0
    first, stop = petsc.node_range(n, PETSc.COMM_WORLD)
    K = petsc.matrix_from_rows(sp.csr_matrix(dense[first:stop]), n, 1, PETSc.COMM_WORLD)
    with petsc.destroying(petsc.symmetric_copy(K)) as S:
        assert np.abs(petsc.gather_matrix(S).toarray() - 0.5 * (dense + dense.T)).max() <= 1e-15


def test_the_distributed_transfer_restricts_with_the_transpose(PETSc):
    """A distributed SparseTransfer's restrict is P^T f: equal to the serial transfer's, and adjoint to
    prolong (f . P u = P^T f . u), to round-off."""
    disc, keep = _setup("plate-bb-crack")
    serial = _serial(disc, keep, 1, 2, 1)
    with coarsen_distributed(disc, PETSc.COMM_WORLD, 1, keep, radius=2, group=1, certify=False) as dist:
        transfer = dist[1].transfer
        rng = np.random.default_rng(5)
        f, u = rng.standard_normal(dist[0].n_dofs), rng.standard_normal(dist[1].n_dofs)
        restricted = transfer.restrict(f)
        want = serial[1].transfer.restrict(f)
        assert np.abs(restricted - want).max() <= 1e-12 * np.abs(want).max()
        assert abs(f @ transfer.prolong(u) - restricted @ u) <= 1e-12 * np.abs(f).sum() * np.abs(want).max()
