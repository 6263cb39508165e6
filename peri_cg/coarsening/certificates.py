"""The localized level's error bounds and estimates (coarsening/localized.py's docstring derives them).

    certificate(norm_R, lam_min, top)   the operator bound ||K^m - K*|| / ||K*|| (any load), certified
    work_error_interval(K0, P, K, ...)  an interval of the work (end-force) error of one coarse
                                        solution, from a few PCG steps on K_ff
    beyond_first_order(upper)           that interval's upper end for the exact level's solution

Operator products only: the same numbers on either layout.
"""
from __future__ import annotations

import numpy as np

# Added to the relative bound: the round-off of forming P^T K P (a patch that covers the whole
# body gives the exact level, whose computed error is this size, not the residual's square).
ROUNDOFF = 100 * np.finfo(float).eps


def certificate(norm_R: float, lam_min: float, top: float) -> dict:
    """The level's bounds (coarsening/localized.py's docstring) from an upper bound of ||R||_2, a
    certified lower bound of lambda_min(K_ff) and a lower bound `top` of lambda_max(K^m): ||K^m - K*||_2 <=
    norm_R^2 / lam_min = absolute, and ||K*|| >= top - absolute."""
    absolute = norm_R**2 / lam_min
    relative = absolute / (top - absolute) + ROUNDOFF if top > absolute else float("inf")
    return {"error_bound": float(relative), "error_bound_absolute": float(absolute),
            "transfer_bound": float(norm_R / lam_min), "lambda_min_ff": float(lam_min),
            "residual_norm": float(norm_R)}


def work_error_interval(K0, P, K, free: np.ndarray, u: np.ndarray, lam_min: float, steps: int = 5,
                        gap: float = 0.1, max_steps: int = 100):
    """[lower, upper] of the relative work error u^T (K^m - K*) u / u^T K^m u of a coarse solution
    u on the level K^m = P^T K^0 P. The error is b^T K_ff^-1 b with b = R u = (K^0 P u)_f
    (coarsening/localized.py's docstring); k Jacobi-PCG steps on K_ff x = b from 0 give b^T x_k <= b^T K_ff^-1 b <=
    b^T x_k + ||r_k||^2 / lambda_min(K_ff) (Galerkin: the energy error of x_k is r_k^T K_ff^-1 r_k),
    with the certified lower bound `lam_min`: at least `steps` steps, and more (up to `max_steps`)
    until the interval's width is within `gap` of its lower end (5 steps bracketed the seed's bar's
    level 1 to 1 %; its level 3 needed more: docs/performance.md). At the level's own solution u in
    place of the exact level's u*: first-order accurate (`work_error_bound`). Any backend
    (operator products only)."""
    u = np.asarray(u, dtype=float).ravel()
    b = (K0 @ (P @ u))[free]
    work = float(u @ (K @ u))
    if not np.any(b):  # no load (or u in the exact level's range): the level's work is exact
        return 0.0, 0.0
    if not work > 0:
        return float("inf"), float("inf")
    index = np.flatnonzero(free)
    K_ff = K0.block(index, index)
    try:
        d = K_ff.diagonal()
        x, r = np.zeros_like(b), b.copy()
        z = r / d
        p, rz = z.copy(), float(r @ z)
        for k in range(max_steps if rz > 0 else 0):
            if k >= steps and float(r @ r) / lam_min <= gap * float(b @ x):
                break
            Ap = K_ff @ p
            alpha = rz / float(p @ Ap)
            x += alpha * p
            r -= alpha * Ap
            z = r / d
            rz, previous = float(r @ z), rz
            p = z + (rz / previous) * p
    finally:
        K_ff.destroy()
    lower = float(b @ x)
    return lower / work, (lower + float(r @ r) / lam_min) / work + ROUNDOFF


def beyond_first_order(upper: float) -> float:
    """The work error of the exact level's solution u* from the interval's upper end e at the
    level's own solution u^m: with Delta the end-force work error, e(u^m) <= Delta <= e(u*) <=
    e(u^m) / (1 - sqrt(rho))^2, rho the largest relative error of K^m on the free coarse DOFs
    (Galerkin orthogonality of u^m); with rho taken as e itself (the error in the direction of the
    solution, a lower bound of rho) this is an estimate, not a proof: e (1 + 2 sqrt(e) + ...). It
    kept the measured end-force error below it where the interval alone did not (a plate at
    radius 1: 5.5e-3 measured, 5.4e-3 the upper end, 6.3e-3 this)."""
    return upper / (1.0 - np.sqrt(upper)) ** 2 if upper < 1 else float("inf")
