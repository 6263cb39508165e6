"""The probing method (coarsening/probing.py) against independent computations: the exact level
(MUMPS Schur complement) when a column reaches the whole body, a certified bound never below the
true error at every radius, a stiffer model, rigid motions exact on every piece, the colouring's
separation, and the row-by-row rigid-mode constraint against a least-squares solve per row.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from peri_cg.coarsening.probing import colours, without_rigid_motions
from peri_cg.model.pieces import rigid_modes_matrix
from tests.test_localized import catalogue, pair, relative_error

pytestmark = pytest.mark.petsc


@pytest.fixture(scope="module", params=catalogue(), ids=lambda c: c[0])
def case(request, PETSc):
    return request.param


def test_a_column_reaching_the_whole_body_gives_the_exact_level(case):
    exact, probed = pair(case, "probing", radius=64)
    for m in range(1, len(exact)):
        assert relative_error(probed, exact, m)[0] <= 1e-11, m


@pytest.mark.parametrize("radius", [2, 4])
def test_bound_above_the_error_stiffer_model_and_exact_rigid_motions(case, radius):
    _, body, _, _, dof, _ = case
    exact, probed = pair(case, "probing", radius=radius)
    for m in range(1, len(exact)):
        error, difference, Kx = relative_error(probed, exact, m)
        assert error <= probed[m].stats["error_bound"], (m, error)
        assert np.linalg.eigvalsh(difference)[0] >= -1e-11 * np.linalg.norm(Kx, 2), m
        level = probed[m]
        R = rigid_modes_matrix(body.points[level.nodes], dof)
        scale = np.abs(level.operator.diagonal()).max() * np.abs(R).max()
        assert np.abs(level.operator @ R).max() <= 1e-12 * scale * R.shape[1] ** 0.5, m
        origin = np.zeros(body.dim)
        P, R0 = level.transfer.P.array, rigid_modes_matrix(body.points, dof, origin)
        assert np.abs(P @ rigid_modes_matrix(body.points[level.nodes], dof, origin) - R0).max() <= 1e-12 * np.abs(R0).max(), m  # P r = r, every piece


def test_the_error_falls_with_the_radius(case):
    errors = [relative_error(probed, exact, 1)[0] for exact, probed in (pair(case, "probing", radius=r)
                                                                          for r in (2, 3, 5))]
    assert errors[2] < errors[1] < errors[0] and errors[2] < 0.1 * errors[0], errors


def test_a_tolerance_is_met():
    case = catalogue()[3]  # the composite disc, contrast 1e3
    exact, probed = pair(case, "probing", tolerance=1e-6, exact_when_dense=False)  # the search, not the exact level
    assert probed[1].stats["error_bound"] <= 1e-6
    assert relative_error(probed, exact, 1)[0] <= 1e-6


def test_one_colour_holds_points_farther_apart_than_the_separation():
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.arange(30.0), np.arange(20.0)), axis=-1).reshape(-1, 2)
    points = np.vstack([grid, rng.uniform(0, 30, (80, 2))])  # off-grid points too
    colour = colours(points, 1.0, 8, 6.0)
    for c in np.unique(colour):
        members = points[colour == c]
        if len(members) > 1:
            d = np.linalg.norm(members[:, None] - members[None], axis=-1)
            assert d[np.triu_indices(len(members), 1)].min() > 6.0
    assert len(np.unique(colour)) <= 64 + 80  # the grid's 8 x 8 colours, at most one more per extra point


@pytest.mark.parametrize("dof, dim", [(1, 2), (2, 2), (3, 3)])
def test_the_constraint_is_each_rows_least_change_that_annihilates_rigid_motions(dof, dim):
    rng = np.random.default_rng(dof)
    coarse = rng.uniform(0, 5, (12, dim))
    fine = rng.uniform(0, 5, (9, dim)) + 10.0  # far from the origin: the shifts matter
    coarse = coarse + 10.0
    Z = sp.random(9 * dof, 12 * dof, density=0.7, random_state=4, format="csr")
    out = without_rigid_motions(Z, fine, coarse, dof).toarray()
    for i in range(Z.shape[0]):  # an independent computation per row: least squares on its pattern
        cols = Z[i].indices
        R = rigid_modes_matrix(coarse, dof, centre=fine[i // dof])[cols]
        z = Z[i].toarray().ravel()[cols]
        expected = z - R @ (np.linalg.pinv(R) @ z)  # z minus its projection on the span of R
        assert np.allclose(out[i, cols], expected, atol=1e-12 * max(1.0, np.abs(z).max()))
        assert np.abs(out[i, cols] @ R).max() <= 1e-11 * max(1.0, np.abs(z).max() * np.abs(R).max())
    assert np.all(out[Z.toarray() == 0] == 0)  # the pattern is kept
