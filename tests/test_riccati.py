"""The Riccati backward pass vs the finite-horizon LQ problem solved as one least-squares problem.

Cost (no 1/2): J = sum_{t<T} [q w |x_t - g|^2 + r |u_t|^2] + qT w |x_T - g|^2,
dynamics x_{t+1} = A_t x_t + B_t u_t.  The trajectory is affine in the stacked
controls U, so J(U) = |M U - c|^2 and the optimum is numpy's lstsq solution.
"""

from __future__ import annotations

import numpy as np
import pytest

from roilqr_dist.riccati import NotPositiveDefinite, backward_pass


class LQ:
    def __init__(self, p=4, m=2, horizon=6, q=1.3, qT=7.0, r=0.4, w=0.5, seed=0):
        rng = np.random.default_rng(seed)
        self.p, self.m, self.T = p, m, horizon
        self.a = np.eye(p) + 0.3 * rng.standard_normal((horizon, p, p))
        self.b = rng.standard_normal((horizon, p, m))
        self.x0 = rng.standard_normal(p)
        self.g = rng.standard_normal(p)
        self.r = r
        self.weights = np.full(horizon + 1, q * w)
        self.weights[-1] = qT * w

    def rollout(self, u: np.ndarray) -> np.ndarray:
        x = np.empty((self.T + 1, self.p))
        x[0] = self.x0
        for t in range(self.T):
            x[t + 1] = self.a[t] @ x[t] + self.b[t] @ u[t]
        return x

    def cost(self, u: np.ndarray) -> float:
        x = self.rollout(u)
        return float(np.sum(self.weights * np.sum((x - self.g) ** 2, axis=1)) + self.r * np.sum(u * u))

    def brute_force(self) -> np.ndarray:
        """Stack x_t = F_t x0 + G_t U and minimise |M U - c|^2 exactly."""
        p, m, horizon = self.p, self.m, self.T
        n = horizon * m
        f = np.eye(p)
        g_mat = np.zeros((p, n))
        rows, rhs = [], []
        for t in range(horizon + 1):
            s = np.sqrt(self.weights[t])
            rows.append(s * g_mat)
            rhs.append(s * (self.g - f @ self.x0))
            if t < horizon:
                g_mat = self.a[t] @ g_mat
                g_mat[:, t * m : (t + 1) * m] += self.b[t]
                f = self.a[t] @ f
        rows.append(np.sqrt(self.r) * np.eye(n))
        rhs.append(np.zeros(n))
        sol, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
        return sol.reshape(horizon, m)

    def derivatives(self, xbar, ubar):
        l_a = 2.0 * self.weights[:, None] * (xbar - self.g)
        l_aa = 2.0 * self.weights
        l_u = 2.0 * self.r * ubar
        l_uu = 2.0 * self.r * np.eye(self.m)
        return l_a, l_aa, l_u, l_uu

    def closed_loop(self, xbar, ubar, k, gain, step=1.0):
        x = self.x0.copy()
        u = np.empty_like(ubar)
        for t in range(self.T):
            u[t] = ubar[t] + step * k[t] + gain[t] @ (x - xbar[t])
            x = self.a[t] @ x + self.b[t] @ u[t]
        return u


@pytest.mark.parametrize("seed, p, m, horizon", [(0, 4, 2, 6), (1, 3, 3, 5), (2, 6, 1, 8), (3, 2, 2, 1)])
def test_backward_pass_gives_the_lq_optimum(seed, p, m, horizon):
    lq = LQ(p=p, m=m, horizon=horizon, seed=seed)
    rng = np.random.default_rng(100 + seed)
    ubar = rng.standard_normal((horizon, m))
    xbar = lq.rollout(ubar)  # zero-gap nominal
    res = backward_pass(lq.a, lq.b, *lq.derivatives(xbar, ubar), mu=0.0)
    assert res.gains.feedforward.shape == (horizon, m) and res.gains.feedback.shape == (horizon, m, p)
    u_star = lq.closed_loop(xbar, ubar, res.gains.feedforward, res.gains.feedback)
    u_bf = lq.brute_force()
    np.testing.assert_allclose(u_star, u_bf, rtol=1e-8, atol=1e-10 * np.max(np.abs(u_bf)))
    # the brute-force optimum really is optimal (sanity of the reference): random directions only increase J
    j_opt = lq.cost(u_bf)
    for _ in range(5):
        assert lq.cost(u_bf + 1e-3 * rng.standard_normal(u_bf.shape)) > j_opt
    # the open-loop update ubar + k is the first-order step: with the feedback it must be the optimum
    # (checked above); the feed-forward at t = 0 alone already equals it, since x_0 has no deviation
    np.testing.assert_allclose(ubar[0] + res.gains.feedforward[0], u_bf[0], rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expected_decrease_equals_true_cost_change(seed):
    lq = LQ(seed=seed)
    rng = np.random.default_rng(200 + seed)
    ubar = rng.standard_normal((lq.T, lq.m))
    xbar = lq.rollout(ubar)
    res = backward_pass(lq.a, lq.b, *lq.derivatives(xbar, ubar), mu=0.0)
    j0 = lq.cost(ubar)
    j1 = lq.cost(lq.closed_loop(xbar, ubar, res.gains.feedforward, res.gains.feedback, step=1.0))
    assert res.expected_linear < 0.0
    assert float(res.expected_decrease(1.0)) == pytest.approx(j1 - j0, rel=1e-8)
    assert j1 == pytest.approx(lq.cost(lq.brute_force()), rel=1e-10)
    # at a partial step eps the quadratic model of the closed-loop cost is exact too:
    # J(eps) - J(0) = eps * lin + eps^2 * quad for an LQ problem
    for eps in (0.25, 0.5, 2.0):
        j_eps = lq.cost(lq.closed_loop(xbar, ubar, res.gains.feedforward, res.gains.feedback, step=eps))
        assert float(res.expected_decrease(eps)) == pytest.approx(j_eps - j0, rel=1e-8)


def test_nominal_at_the_optimum_gives_zero_feed_forward():
    lq = LQ(seed=5)
    u_bf = lq.brute_force()
    res = backward_pass(lq.a, lq.b, *lq.derivatives(lq.rollout(u_bf), u_bf), mu=0.0)
    np.testing.assert_allclose(res.gains.feedforward, 0.0, rtol=0, atol=1e-10 * np.max(np.abs(u_bf)))
    assert abs(res.expected_decrease(1.0)) <= 1e-12 * lq.cost(u_bf)


def test_regularisation_shrinks_the_step():
    lq = LQ(seed=6)
    ubar = np.zeros((lq.T, lq.m))
    xbar = lq.rollout(ubar)
    d = lq.derivatives(xbar, ubar)
    free = backward_pass(lq.a, lq.b, *d, mu=0.0)
    damped = backward_pass(lq.a, lq.b, *d, mu=1e3)
    assert np.linalg.norm(damped.gains.feedforward) < 0.1 * np.linalg.norm(free.gains.feedforward)
    assert damped.expected_linear < 0.0  # still a descent direction


def test_indefinite_control_hessian_raises():
    lq = LQ(seed=7, r=0.4)
    ubar = np.zeros((lq.T, lq.m))
    l_a, l_aa, l_u, _ = lq.derivatives(lq.rollout(ubar), ubar)
    with pytest.raises(NotPositiveDefinite):
        backward_pass(lq.a, lq.b, l_a, np.zeros_like(l_aa), l_u, -np.eye(lq.m), mu=0.0)
    # enough regularisation makes it positive definite again
    backward_pass(lq.a, lq.b, l_a, np.zeros_like(l_aa), l_u, -np.eye(lq.m), mu=2.0)
