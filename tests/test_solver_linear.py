"""The whole loop on a linear time-invariant problem: one iteration reaches the LQ optimum.

For x_{t+1} = A x + B u the central-difference identification is exact, the
backward pass is exact, and the closed-loop cost is quadratic in the step with
its minimum at eps = 1, so the first iteration must land on the brute-force
least-squares optimum and a second one must find nothing left to gain.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from roilqr_dist import SerialBackend, solve
from roilqr_dist.config import SolverConfig, resolve
from roilqr_dist.cost import trajectory_cost
from roilqr_dist.problems.base import Problem, QuadraticCost


class LinearProblem(Problem):
    name = "linear"

    def __init__(self, n_x=5, n_u=2, horizon=8, q=1.0, qT=10.0, r=0.3, w=0.5, seed=0):
        rng = np.random.default_rng(seed)
        rot, _ = np.linalg.qr(rng.standard_normal((n_x, n_x)))
        self.a = 0.95 * rot + 0.05 * rng.standard_normal((n_x, n_x))
        self.b = rng.standard_normal((n_x, n_u))
        self.n_x, self.n_u, self.horizon = n_x, n_u, horizon
        self.x0 = rng.standard_normal(n_x)
        self.goal = rng.standard_normal(n_x)
        self.cost = QuadraticCost(q, qT, r, w)

    def step(self, states, controls):
        return states @ self.a.T + controls @ self.b.T


def brute_force(prob: LinearProblem) -> tuple[np.ndarray, float]:
    """Stack x_t = A^t x0 + sum_s A^{t-1-s} B u_s and solve the weighted least squares exactly."""
    n_x, n_u, horizon = prob.n_x, prob.n_u, prob.horizon
    c = prob.cost
    weights = [c.q * c.cell_volume] * horizon + [c.q_terminal * c.cell_volume]
    n = horizon * n_u
    f, g_mat = np.eye(n_x), np.zeros((n_x, n))
    rows, rhs = [], []
    for t in range(horizon + 1):
        s = np.sqrt(weights[t])
        rows.append(s * g_mat)
        rhs.append(s * (prob.goal - f @ prob.x0))
        if t < horizon:
            g_mat = prob.a @ g_mat
            g_mat[:, t * n_u : (t + 1) * n_u] += prob.b
            f = prob.a @ f
    rows.append(np.sqrt(c.r) * np.eye(n))
    rhs.append(np.zeros(n))
    m_mat, c_vec = np.vstack(rows), np.concatenate(rhs)
    sol, *_ = np.linalg.lstsq(m_mat, c_vec, rcond=None)
    return sol.reshape(horizon, n_u), float(np.sum((m_mat @ sol - c_vec) ** 2))


def independent_cost(prob: LinearProblem, u: np.ndarray) -> float:
    x = prob.x0.copy()
    c = prob.cost
    total = 0.0
    for t in range(prob.horizon):
        total += c.q * c.cell_volume * np.sum((x - prob.goal) ** 2) + c.r * np.sum(u[t] ** 2)
        x = prob.a @ x + prob.b @ u[t]
    return total + c.q_terminal * c.cell_volume * np.sum((x - prob.goal) ** 2)


def test_trajectory_cost_matches_independent_cost():
    prob = LinearProblem(seed=1)
    u = np.random.default_rng(2).standard_normal((prob.horizon, prob.n_u))
    states = SerialBackend(prob).forward(u)
    got = float(trajectory_cost(prob.cost, prob.goal, states, u))
    assert got == pytest.approx(independent_cost(prob, u), rel=1e-13)


def identity_config(**kw) -> SolverConfig:
    # the solver fields resolve() builds for a registered problem, with the identity basis
    base = resolve("burgers", {"basis": "identity"}).solver
    assert base == SolverConfig(basis="identity")
    return dataclasses.replace(base, **kw)


@pytest.mark.parametrize("seed, init", [(0, "random"), (1, "zeros"), (3, "random")])
def test_identity_basis_converges_in_one_iteration(seed, init):
    prob = LinearProblem(seed=seed)
    u_opt, j_opt = brute_force(prob)
    assert independent_cost(prob, u_opt) == pytest.approx(j_opt, rel=1e-10)
    cfg = identity_config(init=init, seed=seed)
    with SerialBackend(prob) as backend:
        res = solve(prob, cfg, backend)
    first = res.records[0]
    assert first.step == 1.0
    assert first.cost == pytest.approx(j_opt, rel=1e-8)
    assert res.initial_cost > 1.5 * j_opt  # there was something to gain
    for rec in res.records[1:]:
        assert rec.cost >= first.cost * (1.0 - 1e-10)
    assert res.stop_reason == "converged" and res.iterations <= 3
    assert res.final_cost == pytest.approx(j_opt, rel=1e-8)
    np.testing.assert_allclose(res.controls, u_opt, rtol=1e-5, atol=1e-6 * np.max(np.abs(u_opt)))
    assert res.final_cost == pytest.approx(independent_cost(prob, res.controls), rel=1e-12)


def test_pod_basis_spanning_the_state_space_is_also_exact():
    """A trajectory + goal that span R^n_x gives p = n_x modes: a rotated identity, still exact."""
    prob = LinearProblem(n_x=4, seed=4)
    _, j_opt = brute_force(prob)
    res = solve(prob, SolverConfig(basis="pod", energy=1.0), SerialBackend(prob))
    first = res.records[0]
    assert first.modes == prob.n_x
    assert first.cost == pytest.approx(j_opt, rel=1e-8)
    for rec in res.records[1:]:
        assert rec.cost >= first.cost * (1.0 - 1e-10)
