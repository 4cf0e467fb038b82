"""The full-order certificate: its gradient, its measure, and the loop's use of it.

Independent truths: central differences of the whole cost from full open-loop
rollouts (the gradient), the brute-force least-squares optimum of a linear
problem (the measure is the exact relative gap there), and L-BFGS-B on a
problem whose reduced model is deliberately poor (the certificate must fail).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_solver_linear import LinearProblem, brute_force

from roilqr_dist import SerialBackend, certificate, solve
from roilqr_dist.backend import RolloutBackend
from roilqr_dist.config import SolverConfig, resolve
from roilqr_dist.cost import state_weights, trajectory_cost
from roilqr_dist.limits import Limits
from roilqr_dist.rollouts import forward, open_loop_many
from roilqr_dist.solver import LoopState

SMALL = {"n_nodes": 20, "T": 8}


def whole_cost_gradient(problem, controls: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """dJ/dU by central differences of J itself, every perturbed sequence rolled from x0."""
    n = controls.size
    bumps = np.eye(n).reshape(n, *controls.shape) * h
    batch = np.concatenate([controls + bumps, controls - bumps])
    costs = trajectory_cost(problem.cost, problem.goal, open_loop_many(problem, batch), batch)
    return ((costs[:n] - costs[n:]) / (2 * h)).reshape(controls.shape)


def test_gradient_matches_whole_rollout_differences_and_counts_its_simulations():
    problem = resolve("burgers", SMALL).build_problem()
    controls = np.random.default_rng(1).standard_normal((problem.horizon, problem.n_u)) * 0.3
    states = forward(problem, controls)
    want = whole_cost_gradient(problem, controls)
    scale = np.max(np.abs(want))
    t_, n_u = problem.horizon, problem.n_u
    central = certificate.gradient(problem, states, controls, certificate.CENTRAL)
    assert np.max(np.abs(central.gradient - want)) <= 1e-6 * scale
    assert central.simulations == n_u * t_ * (t_ + 1)
    one_sided = certificate.gradient(problem, states, controls)  # the certificate's: O(h) truncation
    assert np.max(np.abs(one_sided.gradient - want)) <= 1e-4 * scale
    assert one_sided.simulations == n_u * t_ * (t_ + 1) // 2
    for stencil in (certificate.CHECK, certificate.CENTRAL):
        by_forward = certificate.gradient_by_forward(problem, lambda u: forward(problem, u), states, controls, stencil)
        assert by_forward.simulations == len(stencil.signs) * t_ * n_u * t_
        mine = certificate.gradient(problem, states, controls, stencil).gradient
        np.testing.assert_allclose(by_forward.gradient, mine, rtol=0, atol=1e-7 * scale)


@pytest.mark.parametrize("n", [12, 96])  # 96: 9216 states, where a lone row's squared norm once summed differently
def test_gradient_rows_have_the_same_bits_in_any_split(n):
    problem = resolve("allen_cahn", {"N": n}).build_problem()
    controls = np.random.default_rng(2).standard_normal((problem.horizon, problem.n_u))
    states = forward(problem, controls)
    rows = certificate.gradient_rows(problem.horizon, problem.n_u)
    for stencil in (certificate.CHECK, certificate.CENTRAL):
        whole = certificate.tail_sums(problem, states, controls, rows, stencil)
        for parts in (2, 3, 7, len(rows)):
            chunks = certificate.balanced_chunks(rows, problem.horizon, parts)
            assert [r for c in chunks for r in c] == rows and len(chunks) <= parts
            pieces = np.concatenate([certificate.tail_sums(problem, states, controls, c, stencil) for c in chunks])
            assert np.array_equal(pieces, whole)
    work = [certificate.row_simulations(c, problem.horizon) for c in certificate.balanced_chunks(rows, 10, 4)]
    assert max(work) <= 1.5 * min(work)  # nearly equal work, although a row at t rolls T - t steps


@pytest.mark.parametrize("entries", [1, 5 * 144])  # 2 rows a simulator call; 4 (batches filled across steps)
def test_gradient_rows_have_the_same_bits_in_simulator_calls_of_any_size(monkeypatch, entries):
    import roilqr_dist.rollouts as rollouts

    problem = resolve("allen_cahn", {"N": 12, "T": 6}).build_problem()
    controls = np.random.default_rng(4).standard_normal((problem.horizon, problem.n_u))
    states = forward(problem, controls)
    rows = certificate.gradient_rows(problem.horizon, problem.n_u)
    whole = {
        s: certificate.tail_sums(problem, states, controls, rows, s) for s in (certificate.CHECK, certificate.CENTRAL)
    }
    monkeypatch.setattr(rollouts, "MAX_BATCH_ENTRIES", entries)
    monkeypatch.setattr("roilqr_dist.problems.kernels.get_num_threads", lambda: 1)
    for stencil, expected in whole.items():
        calls = rollouts.SIMULATOR.calls
        assert np.array_equal(certificate.tail_sums(problem, states, controls, rows, stencil), expected)
        assert rollouts.SIMULATOR.calls - calls > problem.horizon  # the rows did go in several batches a step


def test_projected_gradient_zeroes_what_pushes_out_of_the_box():
    limits = Limits((-1.0, 0.0), (1.0, 2.0))
    controls = np.array([[-1.0, 0.5], [1.0, 2.0], [0.0, 0.0]])
    g = np.array([[3.0, 1.0], [-2.0, 4.0], [1.0, -5.0]])
    got, free = certificate.projected(g, controls, limits)
    # at u_min with g > 0 (descent -g leaves the box): clamped; at u_max with g < 0: clamped
    assert free.tolist() == [[False, True], [False, True], [True, True]]
    assert got.tolist() == [[0.0, 1.0], [0.0, 4.0], [1.0, -5.0]]


def test_measure_is_the_exact_relative_gap_on_a_linear_problem():
    """For linear dynamics and the exact model, 1/2 g^T H^-1 g is J - J* and dU lands on the optimum."""
    prob = LinearProblem(horizon=6)
    optimum, best = brute_force(prob)
    controls = optimum + np.random.default_rng(3).standard_normal(optimum.shape)
    states = forward(prob, controls)
    cost = float(trajectory_cost(prob.cost, prob.goal, states, controls))
    grad = certificate.gradient(prob, states, controls, certificate.CENTRAL)
    a = np.repeat(prob.a[None], prob.horizon, axis=0)
    b = np.repeat(prob.b[None], prob.horizon, axis=0)
    hessian = certificate.model_hessian(a, b, state_weights(prob.cost, prob.horizon), prob.cost.r)
    cert, step = certificate.check(0, cost, grad, controls, None, hessian, 1e-4)
    assert cert.measure == pytest.approx((cost - best) / cost, rel=1e-6)
    assert not cert.certified
    np.testing.assert_allclose(controls + step, optimum, atol=1e-5)


class ForwardOnly(RolloutBackend):
    """A third-party backend: forward and candidates only, so it gets the defaults of the contract."""

    def __init__(self, problem):
        self.inner = SerialBackend(problem)

    def forward(self, controls):
        return self.inner.forward(controls)

    def set_nominal(self, nominal):
        self.inner.set_nominal(nominal)

    def perturb(self, spec):
        return self.inner.perturb(spec)

    def candidates(self, gains, step_sizes):
        return self.inner.candidates(gains, step_sizes)


def _quadratic_check(a, b, u, model_hessian, previous=None):
    """certificate.check on J(U) = 1/2 U^T A U - b^T U + c (exact gradient A U - b), with the given model Hessian."""
    flat = u.ravel()
    cost = 0.5 * flat @ a @ flat - b @ flat + 100.0
    grad = certificate.Gradient((a @ flat - b).reshape(u.shape), simulations=0)
    return certificate.check(0, cost, grad, u, None, model_hessian, 1e-5, previous=previous)[0], cost


def test_secant_scaling_recovers_the_true_gap_when_the_model_overstates_the_curvature():
    # A Gauss-Newton model that is 25x too stiff predicts 1/25 of the gap; the secant between two checks measures
    # the true curvature along the way, and the scaled gap is the exact one, 1/2 g^T A^-1 g / J (closed form).
    rng = np.random.default_rng(3)
    m = rng.standard_normal((8, 8))
    a = m @ m.T + 8 * np.eye(8)
    b = rng.standard_normal(8)
    u1, u2 = rng.standard_normal((4, 2)), rng.standard_normal((4, 2))
    first, _ = _quadratic_check(a, b, u1, 25.0 * a)
    assert first.curvature_scale == 1.0  # no secant yet: the model as it is
    second, cost = _quadratic_check(a, b, u2, 25.0 * a, previous=first)
    g = a @ u2.ravel() - b
    exact = 0.5 * g @ np.linalg.solve(a, g) / cost  # (J - J*) / J
    assert second.curvature_scale == pytest.approx(1 / 25, rel=1e-12)
    assert second.measure == pytest.approx(exact, rel=1e-10)
    # a model that understates the curvature is left alone (rho <= 1: the gap is only ever enlarged)
    third, _ = _quadratic_check(a, b, u2, 0.5 * a, previous=first)
    assert third.curvature_scale == 1.0
    # and the least scale seen along the run stands: a later secant along a stiffer way does not undo it
    u3 = rng.standard_normal((4, 2))
    fourth, _ = _quadratic_check(a, b, u3, 5.0 * a, previous=second)
    assert fourth.curvature_scale == pytest.approx(1 / 25, rel=1e-12)


def test_secant_scaling_ignores_noise_and_floors_negative_curvature():
    a, b = np.eye(8), np.zeros(8)
    u = np.ones((4, 2))
    first, _ = _quadratic_check(a, b, u, a)
    tiny = u + 1e-9  # |y| = 1e-9 |s|-scale: below the finite-difference noise of a gradient
    assert _quadratic_check(a, b, tiny, a, previous=first)[0].curvature_scale == 1.0
    bent = dataclasses.replace(first, gradient=first.gradient - 2.5)  # as if measured where J bends down
    far = u - 0.5  # s = -0.5, y = g(far) - bent.gradient: a secant curvature below zero
    cert, _ = _quadratic_check(a, b, far, a, previous=bent)
    assert cert.curvature_scale == certificate.SCALE_FLOOR and not cert.certified


def test_a_third_party_backend_gets_the_certificate_and_honest_counts():
    rc = resolve("burgers", SMALL)
    problem = rc.build_problem()
    serial = solve(problem, rc.solver, SerialBackend(problem))
    other = solve(problem, rc.solver, ForwardOnly(problem))
    assert serial.success and other.success
    assert other.final_cost == pytest.approx(serial.final_cost, rel=1e-9)
    t_, n_u, checks = problem.horizon, problem.n_u, sum(r.certificate is not None for r in other.records)
    assert other.simulations["certificate"] == checks * t_ * n_u * t_  # whole forward passes by default
    assert serial.simulations["certificate"] == checks * n_u * t_ * (t_ + 1) // 2
    accepted = sum(int(r.step > 0) + int(r.refine_step > 0) for r in other.records)
    assert other.simulations["forward"] == t_ * (1 + accepted)  # the default accepted_states simulates them again
    assert serial.simulations["forward"] == t_  # the serial backend answers them from the line search


def test_converged_needs_the_certificate_and_the_message_says_so():
    rc = resolve("burgers", SMALL)
    problem = rc.build_problem()
    res = solve(problem, rc.solver, SerialBackend(problem))
    assert res.success and res.certificate is not None and res.certificate.certified
    assert res.certificate.cost == res.final_cost and res.records[-1].certified
    assert "certified" in res.message and "gtol" in res.message
    strict = dataclasses.replace(rc.solver, gtol=1e-12, max_iter=res.iterations + 3)
    again = solve(problem, strict, SerialBackend(problem))
    assert not again.success  # a gtol below the finite-difference floor is never met: honest, not converged
    assert again.final_cost <= res.final_cost


@pytest.mark.parametrize("fields", [{"max_modes": 1, "refine": False}, {"preset": "paper"}])
def test_a_poor_reduced_model_is_never_reported_optimal(fields):
    """Burgers with a crippled basis: the reduced loop stalls above the L-BFGS-B optimum and must say so."""
    from roilqr_dist.initial import initial_controls
    from roilqr_dist.lbfgs import lbfgs_reference

    rc = resolve("burgers", {**SMALL, **fields})
    problem = rc.build_problem()
    res = solve(problem, rc.solver, SerialBackend(problem))
    best = lbfgs_reference(problem, initial_controls(problem, rc.solver)).cost
    above = res.final_cost / best - 1.0
    assert above > 1e-3, "the crippled model should not reach the optimum; the test would prove nothing"
    assert not res.success and res.stop_reason in ("stalled", "no admissible step", "max_iter")
    assert res.records[-1].certificate is not None and not res.records[-1].certified


def test_resume_after_the_last_iteration_does_not_iterate_again():
    rc = resolve("burgers", SMALL)
    problem = rc.build_problem()
    states: list[LoopState] = []

    def keep(record, work):
        states.append(dataclasses.replace(work, records=list(work.records), simulations=dict(work.simulations)))

    whole = solve(problem, rc.solver, SerialBackend(problem), on_iteration=keep)
    last = states[-1]
    assert last.stop == "converged" and last.stop_rules == (rc.solver.tol, rc.solver.gtol, rc.solver.max_iter)
    again = solve(problem, rc.solver, SerialBackend(problem), resume=dataclasses.replace(last))
    assert again.iterations == whole.iterations and again.final_cost.hex() == whole.final_cost.hex()
    assert np.array_equal(again.controls, whole.controls) and again.stop_reason == "converged"
    assert np.array_equal(again.gains.feedback, whole.gains.feedback)
    # a stricter tol reopens the stopped run; a larger max_iter alone does not
    more = dataclasses.replace(rc.solver, max_iter=rc.solver.max_iter + 5)
    assert solve(problem, more, SerialBackend(problem), resume=dataclasses.replace(last)).iterations == whole.iterations
    stricter = dataclasses.replace(rc.solver, tol=1e-9, max_iter=whole.iterations + 2)
    reopened = solve(problem, stricter, SerialBackend(problem), resume=dataclasses.replace(last))
    assert reopened.iterations > whole.iterations and reopened.final_cost <= whole.final_cost
    # between iterations: same bits as the uninterrupted run
    middle = solve(problem, rc.solver, SerialBackend(problem), resume=dataclasses.replace(states[2]))
    assert middle.final_cost.hex() == whole.final_cost.hex() and middle.iterations == whole.iterations


def test_gtol_is_validated():
    from roilqr_dist.errors import ConfigError

    for bad in (0.0, 1.0, -1e-3):
        with pytest.raises(ConfigError, match="gtol must be a number in"):
            SolverConfig(gtol=bad)


@pytest.mark.parametrize(
    "fields",
    [{"basis": "identity"}, {"u_min": -0.3, "u_max": 0.3}],
    ids=["full-order ILQR", "actuator limits"],
)
def test_full_order_and_bounded_runs_are_certified_through_the_same_path(fields):
    from roilqr_dist.initial import initial_controls
    from roilqr_dist.lbfgs import lbfgs_reference

    rc = resolve("burgers", {**SMALL, **fields})
    problem = rc.build_problem()
    res = solve(problem, rc.solver, SerialBackend(problem))
    limits = rc.solver.limits(problem)
    best = lbfgs_reference(problem, initial_controls(problem, rc.solver), limits=limits).cost
    assert res.success and res.certificate.certified and res.final_cost / best - 1.0 <= 1e-4
    if limits.bounded:
        assert limits.at_limit(res.controls) > 0  # the box is active, so the projection mattered
        assert np.all(res.certificate.gradient[res.controls <= -0.3] <= 0.0)  # nothing pushes out at u_min
        assert np.all(res.certificate.gradient[res.controls >= 0.3] >= 0.0)
