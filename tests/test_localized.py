"""The localized method against the exact levels: a certified bound, a stiffer (never softer) model,
exact rigid modes, errors falling with the patch radius, sparse levels, and the tolerance knob.

The exact level K* is an independent computation here (the MUMPS Schur complement of the exact
method, itself checked against dense numpy in tests/test_coarsen.py).
"""
from __future__ import annotations

import numpy as np
import pytest

import peri_cg as pc
from peri_cg.coarsening import coarsen, make
from peri_cg.errors import InputError
from peri_cg.model.assembly import stiffness_parts
from peri_cg.model.pieces import n_rigid_modes, rigid_modes_matrix

pytestmark = pytest.mark.petsc


def catalogue():
    """(name, body, bonds, law, dof, levels): 1D/2D/3D, bond-based/LPS/diffusion, composite, crack."""
    plate = pc.grid([2.4, 1.2], 0.1)
    disc = plate.with_materials([(pc.Ball([1.2, 0.6], 0.3), 1)])
    cracked = pc.cut(plate, pc.find_bonds(plate, 0.3015), [pc.SegmentCrack([1.2, 0.0], [1.2, 0.5])])
    bar = pc.grid([40.0], 1.0)
    block = pc.grid([0.8, 0.6, 0.6], 0.1)
    return [
        ("bar", bar, pc.find_bonds(bar, 3.0), pc.BondBased(youngs_modulus=1.0), 1, 2),
        ("plate", plate, pc.find_bonds(plate, 0.3015), pc.BondBased(youngs_modulus=1.0), 2, 2),
        ("plate-crack", plate, cracked, pc.BondBased(youngs_modulus=1.0), 2, 1),
        ("disc-contrast-1e3", disc, pc.find_bonds(disc, 0.3015),
         [pc.BondBased(youngs_modulus=1.0), pc.BondBased(youngs_modulus=1e3)], 2, 1),
        ("plate-lps", plate, pc.find_bonds(plate, 0.3015), pc.LPS.from_youngs(1.0, 0.3), 2, 1),
        ("plate-diffusion", plate, cracked, pc.Diffusion(1.0), 1, 2),
        ("block-lps", block, pc.find_bonds(block, 0.2015), pc.LPS.from_youngs(1.0, 0.25), 3, 1),
    ]


def clamped(body):
    return np.flatnonzero(body.points[:, 0] < body.points[:, 0].min() + 0.5 * body.h)


def pair(case, method="localized", **options):
    name, body, bonds, law, dof, levels = case
    K0 = pc.stiffness(body, bonds, law)
    keep = clamped(body)
    exact = coarsen(body, K0, dof, levels, keep)
    local = coarsen(body, K0, dof, levels, keep, method, parts=stiffness_parts(body, bonds, law), **options)
    return exact, local


def relative_error(local, exact, m):
    K, Kx = local[m].operator.to_dense(), exact[m].operator.to_dense()
    return np.linalg.norm(K - Kx, 2) / np.linalg.norm(Kx, 2), K - Kx, Kx


@pytest.fixture(scope="module", params=catalogue(), ids=lambda c: c[0])
def case(request, PETSc):
    return request.param


@pytest.mark.parametrize("radius", [1, 3])
def test_bound_is_never_below_the_true_error_and_the_model_is_stiffer(case, radius):
    exact, local = pair(case, radius=radius)
    for m in range(1, len(exact)):
        error, difference, Kx = relative_error(local, exact, m)
        bound = local[m].stats["error_bound"]
        assert error <= bound, (m, error, bound)
        # K^m - K* = D^T K_ff D is positive semi-definite: the coarse model is stiffer, never softer.
        assert np.linalg.eigvalsh(difference)[0] >= -1e-11 * np.linalg.norm(Kx, 2), m


def test_rigid_modes_exact_symmetric_and_sparse_at_every_radius(case):
    _, body, _, _, dof, _ = case
    for radius in (1, 3):
        _, local = pair(case, radius=radius)
        for m in range(1, len(local)):
            level = local[m]
            R = rigid_modes_matrix(body.points[level.nodes], dof)
            scale = np.abs(level.operator.diagonal()).max() * np.abs(R).max()
            assert np.abs(level.operator @ R).max() <= 1e-12 * scale * R.shape[1] ** 0.5, (radius, m)
            assert level.operator.kind == "sparse" and level.operator.symmetry_error() <= 1e-14
            assert R.shape[1] == n_rigid_modes(body.dim, dof)


def test_error_falls_with_the_radius(case):
    errors = [relative_error(local, exact, 1)[0] for exact, local in (pair(case, radius=r) for r in (1, 2, 4))]
    assert errors[2] < errors[1] < errors[0], errors
    assert errors[2] < 0.1 * errors[0], errors


def test_tolerance_chooses_a_radius_that_meets_it(case):
    exact, local = pair(case, tolerance=1e-6, exact_when_dense=False)  # the search, not the exact level
    for m in range(1, len(exact)):
        assert local[m].stats["error_bound"] <= 1e-6
        assert relative_error(local, exact, m)[0] <= 1e-6


def test_nonzeros_per_row_do_not_grow_with_the_body(PETSc):
    """At a fixed radius the coarse rows couple a fixed neighbourhood: nonzeros grow like N."""
    per_row = []
    for n in (40, 80):
        body = pc.grid([float(n), float(n)], 1.0)
        bonds = pc.find_bonds(body, 3.015)
        law = pc.BondBased(youngs_modulus=1.0)
        h = coarsen(body, pc.stiffness(body, bonds, law), 2, 1, clamped(body), "localized",
                    parts=stiffness_parts(body, bonds, law), radius=1)
        per_row.append(h[1].nonzeros / h[1].n_dofs)
    assert per_row[1] <= 1.25 * per_row[0], per_row
    assert per_row[1] < 0.25 * h[1].n_dofs  # far from dense


def test_bad_options_are_clear_errors():
    with pytest.raises(InputError, match="radius or tolerance"):
        coarsen(pc.grid([8.0], 1.0), None, 1, 1, method="localized", radius=2, tolerance=1e-3)
    with pytest.raises(InputError, match="whole number"):
        make("localized", radius=0)
    with pytest.raises(InputError, match="in \\(0, 1\\)"):
        make("localized", tolerance=2.0)


def test_without_parts_the_method_says_what_it_needs(PETSc):
    body = pc.grid([16.0], 1.0)
    h = coarsen(body, pc.stiffness(body, pc.find_bonds(body, 3.0), pc.BondBased(youngs_modulus=1.0)), 1, 1,
                method="localized", build=[])
    with pytest.raises(InputError, match="stiffness_parts"):
        h[1]


# --- in a scene ------------------------------------------------------------------------------

def plate_scene(**coarsening):
    return {
        "scene": {"name": "local_plate", "dimension": 2},
        "body": {"kind": "grid", "extent": [1.6, 0.8], "spacing": 0.05},
        "horizon": {"factor": 3.015},
        "material": [{"name": "matrix", "law": "bond_based", "youngs_modulus": 1.0e9, "plane": "stress"}],
        "region": [{"name": "left", "box": [[0.0, 0.0], [0.05, 0.8]]},
                   {"name": "right", "box": [[1.55, 0.0], [1.6, 0.8]]}],
        "boundary": [{"region": "left", "displacement": [0.0, 0.0]},
                     {"region": "right", "displacement": [0.001, "free"]}],
        "coarsening": {"levels": 2, **coarsening},
        "outputs": {"solve_levels": [0, 1, 2], "invariance": True, "tolerance": 1e-3, "hierarchy_file": True},
    }


def run_scene(data, out):
    import copy

    from peri_cg.app import pipeline, scene

    return pipeline.run(scene.parse(copy.deepcopy(data), "local.toml"), str(out))


def test_a_localized_scene_reports_its_bounds_and_reuses_its_cache(tmp_path, PETSc):
    """`operator_tolerance` bounds the operator's error (any load); `tolerance` the work (end-force)
    error of the scene's own loads, by a certified interval that brackets it: a smaller radius for
    the same number, and the measured end-force error inside the interval's reach."""
    radii = {}
    for key in ("operator_tolerance", "tolerance"):
        data = plate_scene(method="localized", exact_when_dense=False, **{key: 1e-6})
        first = run_scene(data, tmp_path / key)
        assert first["coarsening"].startswith("method 'localized'")
        for record in first["levels"][1:]:
            assert 0 < record["error_bound"]
            if key == "operator_tolerance":
                assert record["error_bound"] <= 1e-6 and "operator" in record["tolerance_target"]
            else:
                lower, upper = record["load_error_interval"]
                assert 0 < lower <= upper <= 1e-6 and record["tolerance_target"] == "the scene's loads"
                assert record["rel_end_force_diff"] <= 2 * upper, record  # first order in u^m for u*
            assert record["rel_end_force_diff"] <= 1e-4  # invariance within the method's accuracy
        radii[key] = [record["radius"] for record in first["levels"][1:]]
        assert first["levels"][0]["error_bound"] == 0.0
        again = run_scene(data, tmp_path / key)
        assert {s["name"]: s["ran"] for s in again["stages"]}["coarsen"] is False  # the sparse levels came back
        for a, b in zip(first["levels"], again["levels"]):
            assert a["error_bound"] == b["error_bound"] and a["end_forces"] == b["end_forces"]
    assert all(a <= b for a, b in zip(radii["tolerance"], radii["operator_tolerance"])), radii


@pytest.mark.parametrize("method", ["localized", "probing"])
def test_a_level_the_tolerance_would_make_dense_is_built_exact_and_says_so(tmp_path, method, PETSc):
    """On a plate narrower than a coarse row's reach at 1e-6, both levels are the exact Schur
    complement: no error (the invariance of the exact method, to round-off), the report says why,
    and the cached hierarchy (no P stored: the transfer is the exact one) comes back the same."""
    data = plate_scene(method=method, tolerance=1e-6)
    first = run_scene(data, tmp_path)
    for record in first["levels"][1:]:
        assert record["error_bound"] == 0.0 and "exact Schur complement" in record["exact_level"], record
        assert record["rel_end_force_diff"] <= 1e-10 and record["max_rel_displacement_diff"] <= 1e-10, record
    assert sum("built exact" in note for note in first["notes"]) == 2
    again = run_scene(data, tmp_path)
    assert {s["name"]: s["ran"] for s in again["stages"]}["coarsen"] is False
    for a, b in zip(first["levels"], again["levels"]):
        assert a["end_forces"] == b["end_forces"] and a["error_bound"] == b["error_bound"]
    off = run_scene(plate_scene(method=method, tolerance=1e-6, exact_when_dense=False), tmp_path / "off")
    assert all("exact_level" not in record and record["error_bound"] > 0 for record in off["levels"][1:])


def test_a_key_of_another_method_is_a_clear_scene_error():
    from peri_cg.app import scene

    with pytest.raises(InputError, match="coarsening.radius"):
        from peri_cg.app.plan import make_plan

        make_plan(scene.parse(plate_scene(method="exact", radius=3), "bad.toml"))


def test_error_vs_runtime_output(tmp_path, PETSc):
    import json

    data = plate_scene()
    data["outputs"]["error_vs_runtime"] = True
    report = run_scene(data, tmp_path)
    rows = json.loads((tmp_path / "error_vs_runtime.json").read_text())
    assert (tmp_path / "error_vs_runtime.png").stat().st_size > 0 and "Error against run time" in \
        (tmp_path / "report.md").read_text()
    keys = {"method", "parameter", "level", "build_seconds", "solve_seconds", "nonzeros", "memory_bytes",
            "rel_end_force_diff", "max_rel_displacement_diff", "error_bound"}
    assert all(keys <= set(r) for r in rows) and report["error_vs_runtime"] == rows
    exact = [r for r in rows if r["method"] == "exact"]
    assert len(exact) == 2 and all(r["rel_end_force_diff"] <= 1e-10 for r in exact)
    for m in (1, 2):  # tighter tolerances: smaller bounds and errors
        local = [r for r in rows if r["method"] == "localized" and r["level"] == m]
        bounds = [r["error_bound"] for r in local]
        assert all(b >= c * (1 - 1e-9) for b, c in zip(bounds, bounds[1:])) and bounds[-1] <= 1e-10
        assert local[-1]["rel_end_force_diff"] <= 1e-8
    assert any(r["method"] == "probing" for r in rows)
    cost = lambda r, n: r["build_seconds"] + r["factor_seconds"] + n * r["load_seconds"]  # noqa: E731
    live = [r for r in rows if not r["skipped"]]
    for r in live:  # the one-load front, recomputed: no other row as cheap and as accurate, better in one
        dominated = any(cost(q, 1) <= cost(r, 1) and q["rel_end_force_diff"] <= r["rel_end_force_diff"] and
                        (cost(q, 1), q["rel_end_force_diff"]) != (cost(r, 1), r["rel_end_force_diff"]) for q in live)
        assert r["pareto"] == (not dominated), r
    assert report["recommendation"] and "What to use" in (tmp_path / "report.md").read_text()
    for rec in report["recommendation"]:  # the cheapest row that delivered the error, for that many loads
        fit = [cost(r, rec["loads"]) for r in live if r["rel_end_force_diff"] <= rec["error"]]
        assert rec["measured_error"] <= rec["error"] and np.isclose(rec["seconds"], min(fit))


def test_the_first_guess_breaks_ties_by_index_not_by_the_search_tree():
    """Equidistant coarse nodes (a lattice's, around a fine node) go to the lower positions, for
    any order the tree was built in and any coarse set that holds them: the first guess's weights
    depend only on the coarse nodes near each fine node (what the distributed route relies on)."""
    from scipy.spatial import cKDTree

    from peri_cg.coarsening.interpolation import linear_weights, nearest

    ring = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [0.7071067811865476, 0.7071067811865476]])
    for leafsize in (1, 16):
        for order in (np.arange(5), np.array([3, 2, 1, 0, 4])):
            distance, index, looked = nearest(cKDTree(ring[order], leafsize=leafsize), np.zeros((1, 2)), 2, 1e-9)
            assert np.allclose(distance, 1.0) and index.tolist() == [[0, 1]] and looked == pytest.approx(1.0)
    # A coarse lattice and a fine one: the weights from all of it and from the part near a region.
    coarse = pc.grid((2.0, 1.0), 0.2).points
    fine = pc.grid((2.0, 1.0), 0.1).points
    region = fine[np.linalg.norm(fine - [0.7, 0.5], axis=1) < 0.3]
    near = np.flatnonzero(np.linalg.norm(coarse - [0.7, 0.5], axis=1) < 1.0)
    whole = linear_weights(coarse, region, 1e-8)
    part = linear_weights(coarse[near], region, 1e-8)
    assert abs(whole[:, near] - part).max() <= 1e-14 and whole[:, near].nnz == whole.nnz


def test_a_reused_patch_factorization_is_one_of_the_same_matrix_not_of_a_multiple():
    """The reuse key of the patch factorizations (coarsening/patches.py) holds each row's scale:
    a block and a multiple of it (a patch inside a stiffer disc) are factored apart, a translate
    of a block (the same values) is reused."""
    import scipy.sparse as sp

    from peri_cg.coarsening.patches import PatchFactors

    rng = np.random.default_rng(1)
    G = rng.standard_normal((6, 6))
    A = G @ G.T + 6 * np.eye(6)
    b = rng.standard_normal((6, 2))
    for block in (A, sp.csr_matrix(A)):
        factors = PatchFactors()
        x = factors.solve(block, b)
        assert np.allclose(factors.solve(1e6 * block, b), x / 1e6, rtol=1e-12)
        D = np.diag(np.r_[1e6, np.ones(5)])
        scaled = D @ A @ D if not sp.issparse(block) else sp.csr_matrix(D @ A @ D)  # one stiff row and column
        assert np.allclose(factors.solve(scaled, b), np.linalg.solve(D @ A @ D, b), rtol=1e-10)
        again = factors.solve(block.copy(), b)
        assert factors.hits == 1 and factors.misses == 3 and np.array_equal(again, x)


def test_the_localized_level_of_a_stiff_inclusion_does_not_depend_on_the_reuse(monkeypatch):
    """A plate with a disc 1e6 times stiffer, whose interior patches are multiples of the soft
    ones: P with the factorizations reused equals P with every patch factored (it was 5e5 off,
    relative, when the reuse key lacked the scale)."""
    from peri_cg.coarsening import patches

    body = pc.grid((2.0, 1.0), 1 / 32).with_materials([(pc.Ball((1.0, 0.5), 0.35), 1)])
    laws = {0: pc.BondBased(youngs_modulus=1.0, plane="stress"), 1: pc.BondBased(youngs_modulus=1e6, plane="stress")}
    bonds = pc.find_bonds(body, 3.015 / 32)
    K0, parts = pc.stiffness(body, bonds, laws), stiffness_parts(body, bonds, laws)
    keep = np.flatnonzero(body.points[:, 0] < 1 / 32)

    def prolongation():
        h = coarsen(body, K0, 2, 2, keep, "localized", radius=1, parts=parts, build=[1, 2])
        return [h[m].transfer.matrix() for m in (1, 2)], h.method

    reused, method = prolongation()
    monkeypatch.setattr(patches, "CACHE_BYTES", 0)
    fresh, _ = prolongation()
    for A, B in zip(reused, fresh):
        assert np.abs(A - B).max() <= 1e-12 * np.abs(B).max()


@pytest.mark.parametrize("radius", [1, 2, 4])
def test_the_load_error_interval_brackets_the_exact_work_error(radius, PETSc):
    """work_error_interval against the exact level (the dense Schur complement K*): for a coarse
    displacement u, lower <= u^T (K^m - K*) u / u^T K^m u <= upper, the interval within 10 % of
    its lower end, on a cracked composite plate whose error falls by orders with the radius."""
    from peri_cg.coarsening.layout import free_mask
    from peri_cg.coarsening.certificates import work_error_interval

    plate = pc.grid([1.6, 0.8], 0.05).with_materials([(pc.Box([0, 0.3], [1.6, 0.5]), 1)])
    bonds = pc.cut(plate, pc.find_bonds(plate, 0.15075), [pc.SegmentCrack([0.8, 0.0], [0.8, 0.35])])
    laws = [pc.BondBased(youngs_modulus=1.0), pc.BondBased(youngs_modulus=30.0)]
    K0 = pc.stiffness(plate, bonds, laws)
    keep = clamped(plate)
    local = coarsen(plate, K0, 2, 1, keep, "localized", radius=radius, parts=stiffness_parts(plate, bonds, laws))
    exact = coarsen(plate, K0, 2, 1, keep, "exact")
    level, star = local[1], exact[1].operator.to_dense()
    u = np.random.default_rng(radius).standard_normal(level.n_dofs)
    Km = level.operator.to_dense()
    truth = float(u @ (Km - star) @ u) / float(u @ Km @ u)
    lower, upper = work_error_interval(local[0].operator, level.transfer.P, level.operator, free_mask(local, 1), u,
                                       level.stats["lambda_min_ff"])
    assert lower <= truth * (1 + 1e-9) and truth <= upper, (lower, truth, upper)
    assert upper - lower <= 0.1 * lower + 1e-12, (lower, upper)


def test_a_zero_coarse_solution_has_no_load_error(PETSc):
    """With no load the coarse solution is zero and so is its work error: the interval is [0, 0]
    (a tolerance search would otherwise chase an undefined 0/0 to the largest radius)."""
    from peri_cg.coarsening.layout import free_mask
    from peri_cg.coarsening.certificates import work_error_interval

    body = pc.grid([1.6, 0.8], 0.1)
    bonds = pc.find_bonds(body, 0.3015)
    law = pc.BondBased(youngs_modulus=1.0)
    h = coarsen(body, pc.stiffness(body, bonds, law), 2, 1, clamped(body), "localized", radius=1,
                parts=stiffness_parts(body, bonds, law))
    level = h[1]
    assert work_error_interval(h[0].operator, level.transfer.P, level.operator, free_mask(h, 1),
                               np.zeros(level.n_dofs), level.stats["lambda_min_ff"]) == (0.0, 0.0)


def test_a_tolerance_met_far_over_steps_back_to_the_radius_the_decay_predicts():
    """search_radius on a bound that falls 10x per cell from 0.1 at radius 2: the first
    prediction (decay 0.15) overshoots to radius 9 (1e-8 against 1e-6 asked); the step back
    takes radius 7 (1e-6), and every other try is discarded."""
    from peri_cg.coarsening.localized import search_radius

    tried, discarded = [], []

    def attempt(radius):
        tried.append(radius)
        return f"level at {radius}", {"error_bound": 0.1 * 0.1 ** (radius - 2)}

    built, stats = search_radius(attempt, 1e-6 * (1 + 1e-9), 1, discard=discarded.append, first=2, decay=0.15)
    assert tried == [2, 9, 7] and built == "level at 7" and stats["radii_tried"] == [2, 7, 9]
    assert sorted(discarded) == ["level at 2", "level at 9"]
    # a bound that misses at the step back: a second step between the failing and the passing one
    tried.clear(), discarded.clear()
    built, stats = search_radius(lambda r: attempt(r) if r != 7 else (tried.append(7), ("level at 7", {
        "error_bound": 1e-5}))[1], 1e-6 * (1 + 1e-9), 1, discard=discarded.append, first=2, decay=0.15)
    assert tried == [2, 9, 7, 8] and built == "level at 8" and {"level at 7", "level at 9"} <= set(discarded)


@pytest.mark.parametrize("method", ["localized", "probing"])
def test_a_scene_builds_only_the_levels_it_solves(tmp_path, method, PETSc):
    """solve_levels = [0, 2]: level 2 is built straight from level 0 and level 1 is never built
    (these methods build every level from level 0), with level 2 the same as in a full run."""
    data = plate_scene(method=method, radius=3)
    data["outputs"]["solve_levels"] = [0, 2]
    data["outputs"]["hierarchy_file"] = False
    only = run_scene(data, tmp_path / "only")
    assert [r["built"] for r in only["levels"]] == [True, False, True]
    full = run_scene(plate_scene(method=method, radius=3), tmp_path / "full")
    assert only["levels"][2]["nonzeros"] == full["levels"][2]["nonzeros"]
    assert np.allclose(only["levels"][2]["end_forces"]["right"], full["levels"][2]["end_forces"]["right"],
                       rtol=1e-12, atol=0)


def test_the_step_back_halves_the_gap_when_the_failing_bound_is_not_finite():
    from peri_cg.coarsening.localized import search_radius

    tried = []

    def attempt(radius):
        tried.append(radius)
        return radius, {"error_bound": float("inf") if radius < 8 else 1e-12 * 0.1 ** (radius - 8)}

    built, stats = search_radius(attempt, 1e-4, 1, first=4, decay=0.25)
    assert tried == [4, 6, 8, 7] and built == 8  # no finite bound below 8: 7 halves the gap, fails, 8 stays
    tried.clear()
    built, _ = search_radius(lambda r: attempt(r) if r != 7 else (tried.append(7), (7, {"error_bound": 1e-5}))[1],
                             1e-4, 1, first=4, decay=0.25)
    assert built == 7
