"""Non-finite simulations: a blown-up line-search candidate is never chosen; a bad forward pass is an error."""

from __future__ import annotations

import numpy as np
import pytest

from roilqr_dist import SerialBackend, solve
from roilqr_dist.config import SolverConfig
from roilqr_dist.errors import SimulationError
from roilqr_dist.problems.base import Problem, QuadraticCost
from roilqr_dist.rollouts import Nominal, PerturbSpec


class Linear(Problem):
    name = "linear_nan"

    def __init__(self, blow_up_above=np.inf, seed=0):  # not `u_max`: that name declares actuator limits
        rng = np.random.default_rng(seed)
        self.n_x, self.n_u, self.horizon = 4, 2, 6
        self.a = np.eye(4) + 0.1 * rng.standard_normal((4, 4))
        self.b = rng.standard_normal((4, 2))
        self.x0 = rng.standard_normal(4)
        self.goal = rng.standard_normal(4)
        self.cost = QuadraticCost(1.0, 10.0, 0.1, 1.0)
        self.blow_up_above = blow_up_above

    def step(self, states, controls):
        out = states @ self.a.T + controls @ self.b.T
        big = np.any(np.abs(controls) > self.blow_up_above, axis=1)
        out[big] = np.nan  # the simulator "blows up" for large controls
        return out


class RecordingBackend(SerialBackend):
    def __init__(self, problem):
        super().__init__(problem)
        self.calls = []

    def candidates(self, gains, steps):
        costs, controls = super().candidates(gains, steps)
        self.calls.append((np.asarray(steps).copy(), costs.copy(), controls.copy()))
        return costs, controls


def test_nan_candidates_cost_inf_and_are_never_chosen():
    # the unconstrained optimum, found without a control limit
    free = Linear()
    opt = solve(free, SolverConfig(basis="identity", init="zeros"), SerialBackend(free))
    u_opt = np.max(np.abs(opt.controls))
    # NaN above 1.5 max|u*|: from u = 0 the steps 4 and 2 overshoot, step 1 does not
    prob = Linear(blow_up_above=1.5 * u_opt)
    backend = RecordingBackend(prob)
    res = solve(prob, SolverConfig(basis="identity", init="zeros"), backend)
    steps, costs, controls = backend.calls[0]
    blown = np.any(np.abs(controls) > prob.blow_up_above, axis=(1, 2))
    assert blown[steps == 4.0].all() and blown[steps == 2.0].all()
    assert np.all(np.isinf(costs[blown])) and np.all(costs[blown] > 0)
    assert np.all(np.isfinite(costs[~blown]))
    assert res.records[0].step == 1.0
    assert np.isfinite(res.final_cost)
    assert res.final_cost == pytest.approx(opt.final_cost, rel=1e-8)
    costs_seen = [res.initial_cost] + [r.cost for r in res.records]
    assert all(b <= a for a, b in zip(costs_seen, costs_seen[1:], strict=False))
    assert np.all(np.abs(res.controls) <= prob.blow_up_above)


def test_all_candidates_nan_stops_without_exception():
    """Every step blows up: the iteration records step 0, keeps the nominal and stops."""
    prob = Linear(blow_up_above=1e-3)
    backend = RecordingBackend(prob)
    res = solve(prob, SolverConfig(basis="identity", init="zeros", sigma=1e-5), backend)
    assert len(backend.calls) >= 1
    assert all(np.all(np.isinf(costs)) for _, costs, _ in backend.calls)
    assert res.stop_reason == "no admissible step"
    assert res.records[-1].step == 0.0
    assert res.final_cost == res.initial_cost
    np.testing.assert_array_equal(res.controls, np.zeros((prob.horizon, prob.n_u)))


class BadShape(Linear):
    name = "bad_shape"

    def step(self, states, controls):
        return np.zeros((states.shape[0], self.n_x + 1))


class NanAtStep(Linear):
    name = "nan_at_3"

    def __init__(self):
        super().__init__()
        self.calls = 0

    def step(self, states, controls):
        self.calls += 1
        out = super().step(states, controls)
        if self.calls == 4:  # the forward pass's 4th step: t = 3
            out[:] = np.nan
        return out


class Raises(Linear):
    name = "raises"

    def step(self, states, controls):
        raise ValueError("mesh exploded")


def test_wrong_shape_in_forward_pass_raises_simulation_error():
    prob = BadShape()
    with pytest.raises(SimulationError) as info:
        solve(prob, SolverConfig(basis="identity"), SerialBackend(prob))
    msg = str(info.value)
    assert "bad_shape" in msg and "forward pass at t = 0" in msg and "shape" in msg


def test_nan_in_forward_pass_raises_simulation_error_naming_step():
    prob = NanAtStep()
    with pytest.raises(SimulationError) as info:
        solve(prob, SolverConfig(basis="identity"), SerialBackend(prob))
    msg = str(info.value)
    assert "nan_at_3" in msg and "forward pass at t = 3" in msg and "non-finite" in msg


def test_step_that_raises_becomes_simulation_error():
    prob = Raises()
    with pytest.raises(SimulationError) as info:
        SerialBackend(prob).forward(np.zeros((prob.horizon, prob.n_u)))
    msg = str(info.value)
    assert "raises" in msg and "mesh exploded" in msg and "t = 0" in msg
    assert isinstance(info.value.__cause__, ValueError)


def test_wrong_shape_in_perturbation_rollouts_and_line_search():
    good = Linear()
    u = np.zeros((good.horizon, good.n_u))
    nominal = Nominal(SerialBackend(good).forward(u), u, None)
    bad = BadShape()
    backend = SerialBackend(bad)
    backend.set_nominal(nominal)
    with pytest.raises(SimulationError, match="bad_shape.*perturbation rollouts"):
        backend.perturb(PerturbSpec(0, 0, 6, 1e-4))
    from roilqr_dist.rollouts import Gains

    gains = Gains(np.zeros((bad.horizon, bad.n_u)), np.zeros((bad.horizon, bad.n_u, bad.n_x)))
    with pytest.raises(SimulationError, match="bad_shape.*line search"):
        backend.candidates(gains, np.array([1.0, 0.5]))


class Poisoned(Linear):
    """Writes ``value`` into entry 0 of batch row ``row`` of every step's result (``value_b`` into row ``row_b``)."""

    name = "poisoned"

    def __init__(self, row, value, row_b=None, value_b=None):
        super().__init__()
        self.row, self.value, self.row_b, self.value_b = row, value, row_b, value_b

    def step(self, states, controls):
        out = super().step(states, controls)
        if out.shape[0] > self.row:
            out[self.row, 0] = self.value
        if self.row_b is not None and out.shape[0] > self.row_b:
            out[self.row_b, 0] = self.value_b
        return out


def _nominal(problem):
    u = np.zeros((problem.horizon, problem.n_u))
    return Nominal(SerialBackend(Linear()).forward(u), u, None)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_perturbation_rollout_or_certificate_row_is_an_error(value):
    # the check reads a sum over each row first (a NaN or inf entry makes it NaN or inf): still an error
    from roilqr_dist.certificate import gradient_rows, tail_sums

    prob = Poisoned(row=1, value=value)
    backend = SerialBackend(prob)
    nominal = _nominal(prob)
    backend.set_nominal(nominal)
    with pytest.raises(SimulationError, match="poisoned.*non-finite.*perturbation rollouts"):
        backend.perturb(PerturbSpec(0, 0, 3, 1e-4))
    with pytest.raises(SimulationError, match="poisoned.*non-finite.*certificate"):
        tail_sums(prob, nominal.states, nominal.controls, gradient_rows(prob.horizon, prob.n_u))


def test_finite_states_whose_sums_overflow_are_no_error():
    # x+ = 1e308, x- = -1e308: their half difference overflows to inf, |x - g|^2 too, yet every state is finite
    from roilqr_dist.certificate import gradient_rows, tail_sums

    prob = Poisoned(row=0, value=1e308, row_b=18, value_b=-1e308)  # 6 steps x 3 pairs: row 18 is the first minus
    backend = SerialBackend(prob)
    nominal = _nominal(prob)
    backend.set_nominal(nominal)
    batch = backend.perturb(PerturbSpec(0, 0, 3, 1e-4))
    dy = np.asarray(batch.column("d_alpha_next").flatten()).reshape(batch.num_rows, -1)
    assert np.isinf(dy).any() and np.isfinite(dy[1:]).all()
    sums = tail_sums(prob, nominal.states, nominal.controls, gradient_rows(prob.horizon, prob.n_u))
    assert np.isinf(sums).any()


def test_a_line_search_row_dies_on_a_non_finite_entry_not_on_an_overflowing_cost():
    from roilqr_dist.closed_loop import closed_loop

    prob = Poisoned(row=0, value=1e200, row_b=1, value_b=np.inf)
    nominal = _nominal(prob)
    costs, _, states = closed_loop(prob, nominal, None, np.zeros((3, prob.horizon, prob.n_u)))
    assert np.isinf(costs[:2]).all() and np.isfinite(costs[2])
    truth_finite = np.isfinite(prob.step(states[:, 0], np.zeros((3, prob.n_u)))).all(axis=1)  # brute force
    assert list(truth_finite) == [True, False, True]
    assert np.all(states[0, 1:, 0] == 1e200)  # alive: its states are the model's, 1e200 each step
    assert np.array_equal(states[1, 1], prob.x0) and np.array_equal(states[1, -1], prob.x0)  # dead: held at x0
