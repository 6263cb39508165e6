"""The contract every coarsening method keeps, run for every entry of coarsening.methods.METHODS.

For each registered method (with each option set in its EXAMPLES) on small bodies in 1D, 2D
(a composite plate with a crack, bond-based and diffusion) and 3D (LPS):

* every K^m is symmetric, and annihilates the rigid motions of every piece of the body;
* Galerkin identity: S^T K^{m-1} S u = K^m u through the method's transfer (restrict after prolong);
* invariance: the same problem solved on every level agrees with level 0 at the retained nodes,
  to round-off plus the method's own error bound (0 for exact);
* refinement round trip: a level-m solution refined to level 0 is the level-0 solution, and the
  rows of S for a region give the same values as the whole-body refinement;
* masses: the lumped mass conserves the total; the consistent mass S^T M S is symmetric and gives
  a rigid translation the kinetic energy of level 0;
* cache round trip: a saved and reloaded hierarchy has the same operators and method;
* serial = 2 ranks (under mpiexec): every level's solve agrees to 1e-12;
* both layouts (under mpiexec): every method whose entry is `distributed` builds on the
  distributed layout (coarsening/layout.py) the levels it builds on one process, to 1e-12, and
  they keep the symmetry, rigid-nullspace, Galerkin and invariance checks there.

The last tests are the worked examples of docs/architecture.md: a new method (a dense numpy
Schur complement) registered with one dictionary entry gets every check above; a new sparse
method (Galerkin levels of the linear interpolation) registered with one entry runs distributed
with no other line.
"""
from __future__ import annotations

import numpy as np
import pytest

import peri_cg as pc
from peri_cg.coarsening import METHODS, Coarsener, LevelBuild, coarsen, methods
from peri_cg.coarsening.base import SparseTransfer, from_level_0
from peri_cg.files import cache
from peri_cg.linalg.operator import DenseOperator
from peri_cg.model import pieces
from peri_cg.model.assembly import node_constants, stiffness_parts
from peri_cg.model.materials import resolve
from peri_cg.solvers.problem import Displacement, Problem, solve

pytestmark = pytest.mark.petsc
ROUNDOFF = 1e-10


def bodies():
    """(name, body, bonds, law, dof, levels)."""
    bar = pc.grid([24.0], 1.0)
    plate = pc.grid([1.6, 0.8], 0.1).with_materials([(pc.Box([0, 0.3], [1.6, 0.5]), 1)])
    cracked = pc.cut(plate, pc.find_bonds(plate, 0.3015), [pc.SegmentCrack([0.8, 0.0], [0.8, 0.35])])
    block = pc.grid([0.6, 0.4, 0.4], 0.1)
    two = [pc.BondBased(youngs_modulus=1.0, density=2.0), pc.BondBased(youngs_modulus=30.0, density=5.0)]
    return [
        ("bar", bar, pc.find_bonds(bar, 3.0), pc.BondBased(youngs_modulus=1.0), 1, 3),
        ("plate-crack-composite", plate, cracked, two, 2, 2),
        ("plate-diffusion", plate, cracked, [pc.Diffusion(1.0), pc.Diffusion(5.0)], 1, 2),
        ("block-lps", block, pc.find_bonds(block, 0.2015), pc.LPS.from_youngs(1.0, 0.25), 3, 1),
    ]


def variants(registry=METHODS):
    """Every scene method of the registry with each of its example option sets (a preconditioner's
    hierarchy, uncertified, has its own tests: test_smoothed.py)."""
    return [(name, options) for name, entry in registry.items() if entry.scene for options in entry.method.EXAMPLES]


def variant_id(variant):
    name, options = variant
    return name + "".join(f"-{v}" for v in options.values())


def pull_problem(body, dof):
    """Clamp the left layer, pull the right one along x: a problem every level can solve."""
    x = body.points[:, 0]
    left = np.flatnonzero(x < x.min() + 0.5 * body.h)
    right = np.flatnonzero(x > x.max() - 0.5 * body.h)
    return Problem([Displacement("left", left, [0.0] * dof), Displacement("right", right, [1e-3] + [0.0] * (dof - 1))],
                   body.volumes, dof, body.points)


def build(case, method, options):
    name, body, bonds, law, dof, levels = case
    K0 = pc.stiffness(body, bonds, law)
    problem = pull_problem(body, dof)
    density = node_constants(body, resolve(law, body.material), lambda material: material.density)
    return coarsen(body, K0, dof, levels, problem.nodes_to_keep(), method, comm=None,
                   mass=density * body.volumes, parts=stiffness_parts(body, bonds, law), **options), problem


@pytest.fixture(scope="module", params=bodies(), ids=lambda case: case[0])
def case(request):
    return request.param


@pytest.fixture(scope="module", params=variants(), ids=variant_id)
def variant(request):
    return request.param


@pytest.fixture(scope="module")
def built(case, variant, PETSc):
    hierarchy, problem = build(case, *variant)
    yield hierarchy, problem
    hierarchy.close()


# --- the contract, one function per property (reused by the worked example) ----------------------

def tolerance(level) -> float:
    """Round-off plus the level's own error bound (none, NaN, for a preconditioner's hierarchy: the
    checks that use it, symmetry and the Galerkin identity, hold for any P)."""
    return ROUNDOFF + 10.0 * np.nan_to_num(level.stats.get("error_bound", 0.0), nan=0.0)


def check_symmetric_with_rigid_nullspace(hierarchy):
    points = hierarchy.body.points
    for m in range(len(hierarchy)):
        level = hierarchy[m]
        K = level.operator
        assert K.symmetry_error() <= max(1e-12, tolerance(level)), m
        for piece in np.unique(level.pieces):
            members = np.flatnonzero(level.pieces == piece)
            R = np.zeros((level.n_dofs, pieces.n_rigid_modes(points.shape[1], level.dof)))
            R[level.dofs(members)] = pieces.rigid_modes_matrix(points[level.nodes[members]], level.dof)
            scale = np.abs(K.diagonal()).max() * np.abs(R).max()
            assert np.abs(K @ R).max() <= ROUNDOFF * scale, (m, piece)


def check_galerkin_identity(hierarchy):
    """K^m = S^T K^0 S through the method's transfer to level 0 (exact for every method)."""
    rng = np.random.default_rng(0)
    for m in range(1, len(hierarchy)):
        fine, coarse, transfer = hierarchy[0], hierarchy[m], hierarchy.transfer(m, 0)
        u = rng.standard_normal(coarse.n_dofs)
        direct = coarse.operator @ u
        through = transfer.restrict(fine.operator @ transfer.prolong(u))
        assert np.abs(through - direct).max() <= tolerance(coarse) * np.abs(direct).max(), m


def check_invariance(hierarchy, problem, comm=None):
    solutions = [solve(hierarchy[m], problem, comm or pc_comm_self()) for m in range(len(hierarchy))]
    u0, f0 = solutions[0].u, solutions[0].forces["right"]
    for s in solutions[1:]:
        level = hierarchy[s.level]
        assert np.abs(s.u - u0[level.nodes]).max() <= tolerance(level) * np.abs(u0).max(), s.level
        assert np.linalg.norm(s.forces["right"] - f0) <= tolerance(level) * np.linalg.norm(f0), s.level
    return solutions


def check_refinement_round_trip(hierarchy, solutions):
    """P u^m against u^0: first order in the transfer's error D = P - S (its bound ||D||_2 is
    `transfer_bound`), second order for the operator (`error_bound`)."""
    u0 = solutions[0].u
    body = hierarchy.body
    for s in solutions[1:]:
        level = hierarchy[s.level]
        whole = hierarchy.refine(s.u, s.level, to=0)
        allowed = tolerance(level) + 10.0 * level.stats.get("transfer_bound", 0.0)
        assert np.linalg.norm(whole - u0) <= allowed * np.linalg.norm(u0), s.level
        centre = body.points.mean(axis=0)
        region = lambda p: np.linalg.norm(p - centre, axis=1) <= 3 * body.h  # noqa: E731
        regional = hierarchy.refine(s.u, s.level, to=0, region=region)
        inside = np.isfinite(regional[:, 0])
        assert inside.any() and np.abs(regional[inside] - whole[inside]).max() <= ROUNDOFF * np.abs(u0).max()


def check_masses(hierarchy):
    M0 = hierarchy.mass(0)
    dof = hierarchy.levels[0].dof
    for m in range(len(hierarchy)):
        assert hierarchy.nodal_mass(m).sum() == pytest.approx(hierarchy.mass0.sum(), rel=1e-12)
        if m == 0:
            continue
        level = hierarchy[m]
        M = hierarchy.mass(m, "consistent")
        assert M.symmetry_error() <= 1e-12
        for a in range(dof):  # a rigid translation keeps its kinetic energy
            t0, t = np.zeros(M0.n), np.zeros(level.n_dofs)
            t0[a::dof], t[a::dof] = 1.0, 1.0
            assert t @ (M @ t) == pytest.approx(t0 @ (M0 @ t0), rel=tolerance(level)), (m, a)


def check_cache_round_trip(hierarchy, tmp_path):
    path = tmp_path / cache.HIERARCHY_FILE
    cache.save_hierarchy(path, hierarchy, "ab12")
    loaded = cache.load_hierarchy(path, "ab12", hierarchy.body)
    assert loaded is not None and loaded.method.describe() == hierarchy.method.describe()
    for a, b in zip(hierarchy.levels, loaded.levels):
        assert np.array_equal(a.nodes, b.nodes)
        if not a.operator.stored:  # matrix-free: nothing to store, rebuilt on first use
            assert not b.built
            continue
        assert a.operator.kind == b.operator.kind
        assert abs(a.operator.to_dense() - b.operator.to_dense()).max() == 0.0


def run_contract(hierarchy, problem, tmp_path):
    check_symmetric_with_rigid_nullspace(hierarchy)
    check_galerkin_identity(hierarchy)
    solutions = check_invariance(hierarchy, problem)
    check_refinement_round_trip(hierarchy, solutions)
    check_masses(hierarchy)
    check_cache_round_trip(hierarchy, tmp_path)


def pc_comm_self():
    from petsc4py import PETSc

    return PETSc.COMM_SELF


# --- every registered method ---------------------------------------------------------------------

def test_symmetric_with_rigid_nullspace_of_every_piece(built):
    check_symmetric_with_rigid_nullspace(built[0])


def test_galerkin_identity_through_the_transfer(built):
    check_galerkin_identity(built[0])


def test_invariance_and_refinement_round_trip(built):
    hierarchy, problem = built
    check_refinement_round_trip(hierarchy, check_invariance(hierarchy, problem))


def test_masses_lumped_and_consistent(built):
    check_masses(built[0])


def test_cache_round_trip(built, tmp_path):
    check_cache_round_trip(built[0], tmp_path)


@pytest.mark.mpi
@pytest.mark.parametrize("variant", variants(), ids=variant_id)
def test_serial_equals_distributed_solves(variant, PETSc):
    case = bodies()[1]
    hierarchy, problem = build(case, *variant)
    with hierarchy:
        for m in range(len(hierarchy)):
            serial = solve(hierarchy[m], problem, PETSc.COMM_SELF)
            distributed = solve(hierarchy[m], problem, PETSc.COMM_WORLD)
            assert np.abs(serial.u - distributed.u).max() <= 1e-12 * np.abs(serial.u).max(), m


def discretization(case):
    """The case of `bodies()` as a Discretization (the distributed layout builds from it)."""
    from peri_cg.model.discretization import Discretization

    name, body, _, law, _, _ = case
    horizon = {"bar": 3.0, "block-lps": 0.2015}.get(name, 0.3015)
    cracks = [pc.SegmentCrack([0.8, 0.0], [0.8, 0.35])] if body.dim == 2 else []
    return Discretization(body, horizon, law, cracks)


def distributed(case, method, options, comm):
    """The hierarchy of `build` on the distributed layout across `comm`."""
    from peri_cg.coarsening.distributed_hierarchy import hierarchy_on, level0

    disc = discretization(case)
    K0, labels = level0(disc, comm)
    return hierarchy_on(disc, K0, labels, comm, case[5], pull_problem(disc.body, disc.dof).nodes_to_keep(),
                        methods.make(method, **options))


def distributed_variants():
    return [(name, options) for name, entry in METHODS.items() if entry.distributed
            for options in entry.method.EXAMPLES]


@pytest.mark.mpi
@pytest.mark.parametrize("variant", distributed_variants(), ids=variant_id)
@pytest.mark.parametrize("case", bodies(), ids=lambda case: case[0])
def test_both_layouts_build_the_same_levels(case, variant, PETSc):
    serial, problem = build(case, *variant)
    with serial, distributed(case, *variant, PETSc.COMM_WORLD) as spread:
        for m in range(1, len(serial)):
            mine, want = spread[m], serial[m]
            assert np.array_equal(mine.nodes, want.nodes)
            u = np.random.default_rng(m).standard_normal(want.n_dofs)
            assert np.abs(mine.operator @ u - want.operator @ u).max() <= 1e-12 * np.abs(want.operator @ u).max()
            v = mine.transfer.prolong(u)
            assert np.abs(v - want.transfer.prolong(u)).max() <= 1e-12 * np.abs(v).max()
            bound = want.stats.get("error_bound", 0.0)
            assert mine.stats.get("error_bound", 0.0) == pytest.approx(bound, rel=1e-9, nan_ok=True)
        check_symmetric_with_rigid_nullspace(spread)
        check_galerkin_identity(spread)
        if METHODS[variant[0]].scene:
            check_invariance(spread, problem, PETSc.COMM_WORLD)


# --- the worked examples of docs/architecture.md: a new method in a few lines --------------------

class NumpySchur(Coarsener):
    """Exact condensation with numpy alone: K^m = S^T K^{m-1} S with S = [I; -K_ff^-1 K_fc] dense."""

    name = "numpy_schur"

    def build(self, hierarchy, m):
        fine, coarse = hierarchy[m - 1], hierarchy.levels[m]
        K = fine.operator.to_dense()
        kept = fine.dofs(fine.local(coarse.nodes))
        free = np.setdiff1d(np.arange(len(K)), kept)
        S = np.zeros((len(K), len(kept)))
        S[kept] = np.eye(len(kept))
        S[free] = -np.linalg.solve(K[np.ix_(free, free)], K[np.ix_(free, kept)])
        return LevelBuild(fine.operator.galerkin(DenseOperator(S)), DenseTransfer(S, m), {"error_bound": 0.0})


class DenseTransfer:
    def __init__(self, S, m):
        self.S, self.fine, self.coarse = S, m - 1, m

    def prolong(self, u):
        return self.S @ u

    def restrict(self, f):
        return self.S.T @ f

    def matrix(self):
        return self.S

    def rows(self, fine_dofs):
        return self.S[fine_dofs]

    def galerkin(self, A):
        return A.galerkin(DenseOperator(self.S))


def test_a_new_method_registered_in_one_line_passes_the_contract(monkeypatch, tmp_path, PETSc):
    monkeypatch.setitem(METHODS, "numpy_schur", methods.Entry(NumpySchur))         # the one registry line
    assert isinstance(methods.from_scene({"levels": 2, "method": "numpy_schur"}), NumpySchur)
    for case in bodies()[:2]:
        hierarchy, problem = build(case, "numpy_schur", {})
        assert isinstance(hierarchy[1].operator, DenseOperator)
        run_contract(hierarchy, problem, tmp_path)
        # ... and it agrees with the exact method.
        exact, _ = build(case, "exact", {})
        for m in range(1, len(hierarchy)):
            A, B = hierarchy[m].operator.to_dense(), exact[m].operator.to_dense()
            assert np.abs(A - B).max() <= 1e-10 * np.abs(B).max()
        exact.close()


class LinearGalerkin(Coarsener):
    """A sparse level on any layout: K^m = P_0^T K^0 P_0, P_0 the linear interpolation."""

    name = "linear_galerkin"

    def build(self, hierarchy, m):
        P = hierarchy.layout.first_guess(hierarchy, m)    # an operator on the hierarchy's layout
        K = hierarchy.levels[0].operator.galerkin(P)       # the one P^T K P, on any backend
        self.built += [P, K]                               # destroyed when the hierarchy closes
        return LevelBuild(K, SparseTransfer(P, 0, m), {"error_bound": float("nan")})

    def transfer(self, hierarchy, fine, coarse):
        return from_level_0(hierarchy, fine, coarse)


@pytest.mark.mpi
def test_a_new_sparse_method_registered_in_one_line_runs_distributed(monkeypatch, PETSc):
    monkeypatch.setitem(METHODS, "linear_galerkin", methods.Entry(LinearGalerkin, scene=False, distributed=True))
    for case in bodies():
        serial, _ = build(case, "linear_galerkin", {})
        with serial, distributed(case, "linear_galerkin", {}, PETSc.COMM_WORLD) as spread:
            for m in range(1, len(serial)):
                A, B = spread[m].K, serial[m].K  # .K of a distributed level: gathered
                assert abs(A - B).max() <= 1e-12 * abs(B).max(), (case[0], m)
            check_symmetric_with_rigid_nullspace(spread)
            check_galerkin_identity(spread)


def test_the_worked_examples_are_the_code_of_docs_architecture_md():
    """docs/architecture.md shows these classes as they are: the same source, line for line."""
    import inspect
    import pathlib

    doc = (pathlib.Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    for cls in (NumpySchur, DenseTransfer, LinearGalerkin):
        assert inspect.getsource(cls).rstrip() in doc, cls.__name__
