"""The nonlinear internal force and the tangent stiffness about a deformed state (model/nonlinear.py).

On every bond-based and LPS case of conftest.py's catalogue (1D, 2D, 3D; composites, cracks,
volume correction, influence functions, mixing rules): T(0) = K; F = -V L against the bond-by-bond
force state of forces.internal_force; F = dE/du and T = dF/du against central differences at a
finite deformation; T symmetric; translations and the infinitesimal rotations of the deformed
body (about x + u) in its nullspace at a state of zero force, T (W y) = W F in general; F objective.
"""
from __future__ import annotations

import numpy as np
import pytest

import peri_cg as pc
from peri_cg.errors import InputError, NumericalError
from peri_cg.model import forces
from peri_cg.model import nonlinear as nl
from peri_cg.model.assembly import rigid_body_modes

from conftest import CASES


def _rotation(dim: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if dim == 2:
        return np.array([[c, -s], [s, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _finite(case, body, rng):
    """A finite deformation: a 15 % homogeneous stretch and shear plus noise of 5 % of h."""
    d = body.dim
    grad = np.eye(d) * 0.15 + (0.1 * np.triu(np.ones((d, d)), 1) if d > 1 else 0.0)
    return body.points @ grad.T + 0.05 * case.h * rng.standard_normal(body.points.shape)


def _generators(dim: int) -> list[np.ndarray]:
    """Skew matrices W spanning the infinitesimal rotations."""
    out = []
    for a in range(dim):
        for b in range(a + 1, dim):
            W = np.zeros((dim, dim))
            W[a, b], W[b, a] = -1.0, 1.0
            out.append(W)
    return out


def test_tangent_at_zero_is_stiffness(solid_case):
    case = solid_case
    body, bonds = case.build()
    K = case.stiffness(body, bonds)
    T = nl.tangent(body, bonds, case.materials, np.zeros(body.n_nodes * body.dim), mixing=case.mixing)
    assert T.shape == K.shape
    assert abs(T - K).max() <= 1e-12 * abs(K).max()
    assert nl.internal_force(body, bonds, case.materials, np.zeros((body.n_nodes, body.dim)), case.mixing).any() == 0


def test_force_is_minus_volume_times_force_density(solid_case, rng):
    """F(u) = -V_i L_i(u), L the force state of forces.internal_force (an independent code path)."""
    case = solid_case
    body, bonds = case.build()
    u = _finite(case, body, rng)
    F = nl.internal_force(body, bonds, case.materials, u, mixing=case.mixing)
    L = forces.internal_force(body, bonds, case.materials, u, mixing=case.mixing)
    reference = -(body.volumes[:, None] * L).ravel()
    assert np.abs(F - reference).max() <= 1e-12 * np.abs(reference).max()


def test_tangent_against_central_differences(solid_case, rng):
    """T(u) v against central differences of F along v, and F . v against the energy's, at a finite u."""
    case = solid_case
    body, bonds = case.build()
    u = _finite(case, body, rng).ravel()
    state = nl.deformed(body, bonds, case.materials, u, mixing=case.mixing)
    T, F = state.tangent(), state.internal_force()
    # The model is nonlinear here: the tangent is not K (in 1D only through no bond flipping: it is K).
    K = case.stiffness(body, bonds)
    if body.dim > 1:
        assert abs(T - K).max() > 1e-3 * abs(K).max()
    t = 1e-3 * case.h

    def central(f, v):  # the five-point central difference (error O(t^4)) of f along v
        return (8 * (f(u + t * v) - f(u - t * v)) - (f(u + 2 * t * v) - f(u - 2 * t * v))) / (12 * t)

    for _ in range(2):
        v = rng.standard_normal(u.size)
        Tv = T @ v
        error = np.abs(central(lambda x: nl.internal_force(body, bonds, case.materials, x, case.mixing), v) - Tv).max()
        assert error <= 1e-7 * np.abs(Tv).max(), f"relative error {error / np.abs(Tv).max():.2e}"
        slope = central(lambda x: nl.strain_energy(body, bonds, case.materials, x, case.mixing), v)
        assert abs(slope - F @ v) <= 1e-7 * np.abs(F).sum() * np.abs(v).max()


def test_tangent_is_symmetric(solid_case, rng):
    case = solid_case
    body, bonds = case.build()
    T = nl.tangent(body, bonds, case.materials, _finite(case, body, rng), mixing=case.mixing)
    assert abs(T - T.T).max() <= 1e-13 * abs(T).max()


def test_rigid_motions_of_the_deformed_body(solid_case, rng):
    """Translations: T t = 0 at any u. Rotations about the deformed configuration y = x + u:
    T (W y) = W F (differentiate F(R y) = R F(y)), so they are in the nullspace where F = 0: at
    a finite rigid rotation, all the rigid modes of the rotated body are."""
    case = solid_case
    body, bonds = case.build()
    d, n = body.dim, body.n_nodes
    u = _finite(case, body, rng)
    state = nl.deformed(body, bonds, case.materials, u, mixing=case.mixing)
    T, F = state.tangent(), state.internal_force().reshape(n, d)
    scale = abs(T).max() * np.abs(body.points + u).max()
    for a in range(d):
        shift = np.zeros((n, d))
        shift[:, a] = 1.0
        assert np.abs(T @ shift.ravel()).max() <= 1e-12 * abs(T).max()
    y = body.points + u
    for W in _generators(d):
        assert np.abs(T @ (y @ W.T).ravel() - (F @ W.T).ravel()).max() <= 1e-12 * scale
    if d == 1:
        return
    Q = _rotation(d, 0.9)
    rotated = body.points @ Q.T - body.points + 0.4           # a finite rigid motion: F = 0
    state = nl.deformed(body, bonds, case.materials, rotated, mixing=case.mixing)
    T = state.tangent()
    assert np.abs(state.internal_force()).max() <= 1e-12 * abs(T).max() * case.h
    modes = rigid_body_modes(body.points + rotated, d)       # about the rotated body
    assert np.linalg.norm(T @ modes, 2) <= 1e-12 * abs(T).max() * np.sqrt(n)
    # ... and not those of the reference body, whose rotations about x are not rigid for y = Q x.
    assert np.linalg.norm(T @ rigid_body_modes(body.points, d)[:, d:], 2) > 1e-3 * abs(T).max()


def test_force_is_objective(solid_case, rng):
    """F(Q y - x) = Q F(y - x) for a finite rotation Q of the deformed body y = x + u."""
    case = solid_case
    body, bonds = case.build()
    if body.dim == 1:
        pytest.skip("no rotation in 1D")
    u = _finite(case, body, rng)
    Q = _rotation(body.dim, 1.1)
    y = body.points + u
    F = nl.internal_force(body, bonds, case.materials, u, mixing=case.mixing).reshape(-1, body.dim)
    F_rot = nl.internal_force(body, bonds, case.materials, y @ Q.T - body.points, mixing=case.mixing)
    assert np.abs(F_rot - (F @ Q.T).ravel()).max() <= 1e-12 * np.abs(F).max()
    E = nl.strain_energy(body, bonds, case.materials, u, case.mixing)
    rotated = nl.strain_energy(body, bonds, case.materials, y @ Q.T - body.points, case.mixing)
    assert rotated == pytest.approx(E, rel=1e-12)


def test_refusals():
    case = CASES["plate2d-bb-stress"]
    body, bonds = case.build()
    with pytest.raises(InputError, match="diffusion is linear"):
        nl.tangent(body, bonds, pc.Diffusion(1.0), np.zeros((body.n_nodes, 1)))
    with pytest.raises(InputError, match="needs"):
        nl.tangent(body, bonds, case.materials, np.zeros(body.n_nodes))
    collapse = np.zeros((body.n_nodes, 2))
    i, k = bonds.pairs[0]
    collapse[k] = body.points[i] - body.points[k]            # node k onto node i
    with pytest.raises(NumericalError, match="zero deformed length"):
        nl.internal_force(body, bonds, case.materials, collapse)
