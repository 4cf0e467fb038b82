"""The projected-Newton box QP against scipy's bounded least squares (BVLS, an exact active-set method).

With H = L L^T, 1/2 x^T H x + g^T x = 1/2 |L^T x + L^{-1} g|^2 - const, so
lsq_linear(L^T, -L^{-1} g, bounds) minimises the same function over the same box.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from roilqr_dist.boxqp import ALL_CLAMPED, INSIDE, NOT_POSITIVE_DEFINITE, box_qp


def spd(rng, n, cond=50.0):
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return q @ np.diag(np.geomspace(1.0, cond, n)) @ q.T


def reference(h, g, lower, upper):
    chol = np.linalg.cholesky(h)
    res = lsq_linear(chol.T, -np.linalg.solve(chol, g), bounds=(lower, upper), method="bvls", tol=1e-15, lsmr_tol=None)
    assert res.success
    return res.x


def planted(rng, n):
    """A convex QP whose minimiser has a chosen mix of free, lower- and upper-clamped controls (strict
    complementarity)."""
    h = spd(rng, n)
    lower = -rng.uniform(0.5, 2.0, n)
    upper = rng.uniform(0.5, 2.0, n)
    kind = rng.permutation(np.arange(n) % 3)  # 0 free, 1 at lower, 2 at upper: at least one of each for n >= 3
    x_star = np.where(kind == 1, lower, np.where(kind == 2, upper, rng.uniform(-0.4, 0.4, n)))
    multiplier = rng.uniform(0.5, 3.0, n)
    grad = np.where(kind == 1, multiplier, np.where(kind == 2, -multiplier, 0.0))  # KKT: grad = H x* + g
    g = grad - h @ x_star
    return h, g, lower, upper, x_star, kind


@pytest.mark.parametrize("seed", range(12))
def test_planted_mix_of_free_and_clamped_controls(seed):
    rng = np.random.default_rng(seed)
    n = 3 + seed % 6
    h, g, lower, upper, x_star, kind = planted(rng, n)
    ref = reference(h, g, lower, upper)
    np.testing.assert_allclose(ref, x_star, rtol=0, atol=1e-9)  # the reference agrees with the planted KKT point
    res = box_qp(h, g, lower, upper)
    assert res.ok
    np.testing.assert_allclose(res.x, ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(res.free, kind == 0)
    assert np.all(res.x >= lower) and np.all(res.x <= upper)
    assert np.all(res.x[kind == 1] == lower[kind == 1]) and np.all(res.x[kind == 2] == upper[kind == 2])
    # the factor is that of H restricted to the free controls
    free = kind == 0
    np.testing.assert_allclose(res.chol @ res.chol.T, h[np.ix_(free, free)], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_random_problems_with_infinite_sides_and_warm_starts(seed):
    rng = np.random.default_rng(1000 + seed)
    n = int(rng.integers(1, 9))
    h = spd(rng, n, cond=float(rng.uniform(1.0, 1e3)))
    g = 3.0 * rng.standard_normal(n)
    lower = np.where(rng.random(n) < 0.25, -np.inf, -rng.uniform(0.0, 1.5, n))
    upper = np.where(rng.random(n) < 0.25, np.inf, rng.uniform(0.01, 1.5, n))
    ref = reference(h, g, lower, upper)
    for x0 in (None, rng.standard_normal(n) * 3.0, ref):
        res = box_qp(h, g, lower, upper, x0)
        np.testing.assert_allclose(res.x, ref, rtol=0, atol=1e-9)
        assert np.all(res.x >= lower) and np.all(res.x <= upper)
        # the free set is where the gradient vanishes or the control is strictly inside the box
        grad = g + h @ res.x
        inside = (res.x > lower) & (res.x < upper)
        assert np.all(res.free[inside])
        assert np.all(np.abs(grad[res.free]) < 1e-8)


def test_unbounded_box_gives_the_newton_step():
    rng = np.random.default_rng(7)
    h, g = spd(rng, 5), rng.standard_normal(5)
    res = box_qp(h, g, np.full(5, -np.inf), np.full(5, np.inf), rng.standard_normal(5))
    np.testing.assert_allclose(res.x, -np.linalg.solve(h, g), rtol=1e-12, atol=1e-12)
    assert res.free.all() and res.status == INSIDE
    # finite but inactive bounds: the same point, and the same bits whatever the warm start
    newton = res.x
    lo, hi = newton - 1.0, newton + 1.0
    for x0 in (None, lo, hi):
        inner = box_qp(h, g, lo, hi, x0)
        assert inner.status == INSIDE and np.array_equal(inner.x, newton)


def test_all_clamped_and_indefinite():
    h = np.eye(2)
    res = box_qp(h, np.array([5.0, -5.0]), np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    assert res.status == ALL_CLAMPED and not res.free.any() and res.chol is None
    np.testing.assert_array_equal(res.x, [-1.0, 1.0])
    # indefinite on the free set: reported, never silently "solved"
    res = box_qp(np.diag([1.0, -1.0]), np.array([0.1, 0.1]), np.array([-1.0, -1.0]), np.array([1.0, 1.0]), np.zeros(2))
    assert res.status == NOT_POSITIVE_DEFINITE and not res.ok
