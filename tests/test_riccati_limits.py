"""The control-limited backward pass.

1. With infinite limits it is today's pass, bit for bit (a verbatim copy of the
   pass before limits existed is the reference, compared with ==).
2. On a box-constrained linear-quadratic problem (known linear dynamics, so the
   reduced model is exact), the constrained backward pass plus a clamped
   closed-loop rollout, iterated, reaches the optimum of the direct QP over the
   whole control sequence: J(U) = |M U - c|^2 over the box, solved by scipy's
   lsq_linear (BVLS), which is exact for it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from roilqr_dist.riccati import backward_pass


def backward_pass_before_limits(a, b, l_a, l_aa, l_u, l_uu, mu):
    """roilqr_dist.riccati.backward_pass as it was before actuator limits (commit 14fd10a), verbatim but for the inlined
    solve."""
    horizon, p, m = b.shape
    v, vv = l_a[horizon].copy(), l_aa[horizon] * np.eye(p)
    k_all = np.empty((horizon, m))
    gain_all = np.empty((horizon, m, p))
    lin = quad = 0.0
    eye = np.eye(m)
    for t in range(horizon - 1, -1, -1):
        at, bt = a[t], b[t]
        vb = vv @ bt
        q_a = l_a[t] + at.T @ v
        q_u = l_u[t] + bt.T @ v
        q_aa = at.T @ vv @ at
        q_aa[np.diag_indices(p)] += l_aa[t]
        q_uu = l_uu + bt.T @ vb
        q_ua = vb.T @ at
        q_uu = 0.5 * (q_uu + q_uu.T)
        chol = np.linalg.cholesky(q_uu + mu * eye)
        k = -np.linalg.solve(chol.T, np.linalg.solve(chol, q_u))
        gain = -np.linalg.solve(chol.T, np.linalg.solve(chol, q_ua))
        v = q_a + gain.T @ q_uu @ k + gain.T @ q_u + q_ua.T @ k
        vv = q_aa + gain.T @ q_uu @ gain + gain.T @ q_ua + q_ua.T @ gain
        vv = 0.5 * (vv + vv.T)
        k_all[t], gain_all[t] = k, gain
        lin += float(k @ q_u)
        quad += 0.5 * float(k @ q_uu @ k)
    return k_all, gain_all, lin, quad


class BoxLQ:
    """x_{t+1} = A_t x_t + B_t u_t, J = sum_{t<T} w_t |x_t - g|^2 + r |u_t|^2 + w_T |x_T - g|^2, lower <= u_t <=
    upper."""

    def __init__(self, seed, p=4, m=3, horizon=8, r=0.05):
        rng = np.random.default_rng(seed)
        self.p, self.m, self.T, self.r = p, m, horizon, r
        self.a = np.eye(p) + 0.2 * rng.standard_normal((horizon, p, p))
        self.b = rng.standard_normal((horizon, p, m))
        self.x0 = rng.standard_normal(p)
        self.g = 2.0 * rng.standard_normal(p)
        self.weights = np.full(horizon + 1, 1.3)
        self.weights[-1] = 8.0

    def rollout(self, u, xbar=None, ubar=None, gains=None, lower=None, upper=None):
        """Open loop, or closed loop u_t = clip(ubar_t + k_t + K_t (x_t - xbar_t)) when gains are given."""
        x = np.empty((self.T + 1, self.p))
        x[0] = self.x0
        applied = np.array(u, dtype=float)
        for t in range(self.T):
            if gains is not None:
                applied[t] = np.clip(
                    ubar[t] + gains.feedforward[t] + gains.feedback[t] @ (x[t] - xbar[t]), lower, upper
                )
            x[t + 1] = self.a[t] @ x[t] + self.b[t] @ applied[t]
        return x, applied

    def cost(self, u):
        x, _ = self.rollout(u)
        return float(np.sum(self.weights * np.sum((x - self.g) ** 2, axis=1)) + self.r * np.sum(u * u))

    def derivatives(self, xbar, ubar):
        return (
            2.0 * self.weights[:, None] * (xbar - self.g),
            2.0 * self.weights,
            2.0 * self.r * ubar,
            2.0 * self.r * np.eye(self.m),
        )

    def least_squares(self):
        """J(U) = |M U - c|^2 with the trajectory affine in the stacked controls U."""
        n = self.T * self.m
        f, g_mat = np.eye(self.p), np.zeros((self.p, n))
        rows, rhs = [], []
        for t in range(self.T + 1):
            s = np.sqrt(self.weights[t])
            rows.append(s * g_mat)
            rhs.append(s * (self.g - f @ self.x0))
            if t < self.T:
                g_mat = self.a[t] @ g_mat
                g_mat[:, t * self.m : (t + 1) * self.m] += self.b[t]
                f = self.a[t] @ f
        rows.append(np.sqrt(self.r) * np.eye(n))
        rhs.append(np.zeros(n))
        return np.vstack(rows), np.concatenate(rhs)

    def direct_qp(self, lower, upper):
        m_mat, c = self.least_squares()
        bounds = (np.tile(lower, self.T), np.tile(upper, self.T))
        res = lsq_linear(m_mat, c, bounds=bounds, method="bvls", tol=1e-15, lsmr_tol=None)
        assert res.success
        return res.x.reshape(self.T, self.m)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("mu", [0.0, 1e-3, 2.5])
def test_infinite_limits_run_todays_pass_bit_for_bit(seed, mu):
    rng = np.random.default_rng(seed)
    p, m, horizon = 2 + seed, 1 + seed % 3, 3 + seed
    a = np.eye(p) + 0.3 * rng.standard_normal((horizon, p, p))
    b = rng.standard_normal((horizon, p, m))
    l_a = rng.standard_normal((horizon + 1, p))
    l_aa = rng.uniform(0.5, 3.0, horizon + 1)
    l_u = rng.standard_normal((horizon, m))
    l_uu = 0.1 * np.eye(m)
    k0, gain0, lin0, quad0 = backward_pass_before_limits(a, b, l_a, l_aa, l_u, l_uu, mu)
    inf = np.full((horizon, m), np.inf)
    for kwargs in (
        {},
        {"lower": -inf, "upper": inf},
        {"lower": -inf, "upper": inf, "warm_start": rng.standard_normal((horizon, m))},
        {"upper": np.inf},
    ):
        res = backward_pass(a, b, l_a, l_aa, l_u, l_uu, mu, **kwargs)
        assert np.array_equal(res.gains.feedforward, k0) and np.array_equal(res.gains.feedback, gain0)
        assert res.expected_linear == lin0 and res.expected_quadratic == quad0


def test_inactive_finite_limits_agree_with_the_unconstrained_pass():
    lq = BoxLQ(3)
    ubar = np.zeros((lq.T, lq.m))
    xbar, _ = lq.rollout(ubar)
    d = lq.derivatives(xbar, ubar)
    free = backward_pass(lq.a, lq.b, *d, mu=0.0)
    boxed = backward_pass(lq.a, lq.b, *d, mu=0.0, lower=np.full((lq.T, lq.m), -1e6), upper=np.full((lq.T, lq.m), 1e6))
    np.testing.assert_allclose(boxed.gains.feedforward, free.gains.feedforward, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(boxed.gains.feedback, free.gains.feedback, rtol=1e-10, atol=1e-12)


def solve_by_constrained_ilqr(lq, lower, upper, max_iter=100):
    """Constrained backward pass + clamped closed-loop rollout (eps = 1), iterated until the controls stop changing."""
    ubar = np.clip(np.zeros((lq.T, lq.m)), lower, upper)
    xbar, _ = lq.rollout(ubar)
    warm = None
    for it in range(1, max_iter + 1):
        res = backward_pass(
            lq.a, lq.b, *lq.derivatives(xbar, ubar), mu=0.0, lower=lower - ubar, upper=upper - ubar, warm_start=warm
        )
        x_new, u_new = lq.rollout(ubar, xbar, ubar, res.gains, lower, upper)
        assert lq.cost(u_new) <= lq.cost(ubar) * (1 + 1e-12)  # never worse: the step is exact on the model
        change = np.max(np.abs(u_new - ubar))
        ubar, xbar, warm = u_new, x_new, res.gains.feedforward
        if change < 1e-13:
            return ubar, res, it
    raise AssertionError(f"no convergence in {max_iter} iterations (last change {change:g})")


@pytest.mark.parametrize("seed", range(6))
def test_constrained_lq_reaches_the_direct_qp_optimum(seed):
    lq = BoxLQ(seed, p=3 + seed % 3, m=1 + seed % 3, horizon=6 + seed)
    m_mat, c = lq.least_squares()
    u_free = np.linalg.lstsq(m_mat, c, rcond=None)[0].reshape(lq.T, lq.m)
    # limits active at the optimum: a mix of per-control widths, one control bounded on one side only
    span = np.max(np.abs(u_free), axis=0)
    lower = -0.4 * span
    upper = 0.6 * span
    if lq.m > 1:
        lower[-1] = -np.inf
    u_qp = lq.direct_qp(lower, upper)
    at_bound = np.isclose(u_qp, lower) | np.isclose(u_qp, upper)
    assert 0 < np.count_nonzero(at_bound) < u_qp.size  # the reference optimum has active and inactive limits
    u_ilqr, last, _ = solve_by_constrained_ilqr(lq, lower, upper)
    scale = np.max(np.abs(u_qp))
    np.testing.assert_allclose(u_ilqr, u_qp, rtol=0, atol=1e-8 * scale)
    assert lq.cost(u_ilqr) == pytest.approx(lq.cost(u_qp), rel=1e-12)
    assert np.all(u_ilqr >= lower) and np.all(u_ilqr <= upper)
    # at the fixed point the feed-forward vanishes, and a control held at its limit gets no feedback
    np.testing.assert_allclose(last.gains.feedforward, 0.0, atol=1e-10 * scale)
    held = (u_ilqr == lower) | (u_ilqr == upper)
    assert held.any()
    np.testing.assert_array_equal(last.gains.feedback[held], 0.0)
    assert np.all(np.any(last.gains.feedback[~held] != 0.0, axis=-1))
