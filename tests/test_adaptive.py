"""The basis-adaptation functions against closed forms and hand-built cases."""

from __future__ import annotations

import numpy as np
import pytest

from roilqr_dist import adaptive
from roilqr_dist.riccati import BackwardResult
from roilqr_dist.rollouts import Gains, snapshots_to_arrow
from roilqr_dist.sysid import identify, identify_with_holdout


def _bp(lin: float, quad: float) -> BackwardResult:
    return BackwardResult(Gains(np.zeros((1, 1)), np.zeros((1, 1, 1))), lin, quad)


def test_trust_ratio_uses_the_unit_step():
    steps = np.array([4.0, 2.0, 1.0, 0.5])
    bp = _bp(-10.0, 5.0)  # model: J(eps) - J = -10 eps + 5 eps^2 -> predicted decrease 5 at eps = 1
    costs = np.array([100.0, 96.0, 97.0, 99.0])  # actual decrease 3 at eps = 1
    ratio, predicted = adaptive.trust_ratio(100.0, costs, steps, bp)
    assert ratio == pytest.approx(3.0 / 5.0) and predicted == pytest.approx(0.05)
    assert adaptive.unit_step_index(np.array([4.0, 2.0, 0.5])) in (1, 2)  # |log 2| = |log 0.5|: either neighbour


def test_trust_ratio_without_a_prediction_is_nan():
    ratio, predicted = adaptive.trust_ratio(100.0, np.array([90.0]), np.array([1.0]), _bp(0.0, 0.0))
    assert np.isnan(ratio) and predicted == 0.0


@pytest.mark.parametrize(
    "ratio, predicted, trusted, small",
    [(0.9, 0.1, True, False), (0.2, 0.1, False, False), (float("nan"), 0.1, False, False)]
    + [(-1.0, 5e-4, False, True), (0.2, 2e-3, False, False)],
)
def test_trusted_and_small_are_apart(ratio, predicted, trusted, small):
    """A model that predicts almost nothing is small, not trusted: it cannot vouch for an optimum."""
    assert adaptive.is_trusted(ratio, threshold=0.5) is trusted
    assert adaptive.is_small(predicted, tol=1e-4) is small


def _linear_batch(a, b, n_pairs, noise_rows=()):
    """Snapshots of d_alpha' = A d_alpha + B d_u exactly (plus a disturbance on the given pair indices)."""
    horizon, p, n_u = b.shape
    rng = np.random.default_rng(0)
    cols = ([], [], [], [], [])
    for t in range(horizon):
        da, du = rng.standard_normal((n_pairs, p)), rng.standard_normal((n_pairs, n_u))
        y = da @ a[t].T + du @ b[t].T
        for i in noise_rows:
            y[i] += 0.1
        for col, block in zip(
            cols, (np.full(n_pairs, t, np.int32), np.arange(n_pairs, dtype=np.int32), da, du, y), strict=True
        ):
            col.append(block)
    return snapshots_to_arrow(p, n_u, *cols)


def test_holdout_fit_recovers_the_model_and_measures_the_held_back_rows():
    rng = np.random.default_rng(3)
    a, b = rng.standard_normal((3, 4, 4)), rng.standard_normal((3, 4, 2))
    exact = _linear_batch(a, b, n_pairs=8)
    got_a, got_b, residual = identify_with_holdout(exact, 3, holdout=2)
    np.testing.assert_allclose(got_a, a, atol=1e-12)
    np.testing.assert_allclose(got_b, b, atol=1e-12)
    assert residual < 1e-12
    # a disturbance on a held-back row leaves the fit exact and shows in the residual
    disturbed = _linear_batch(a, b, n_pairs=8, noise_rows=(7,))
    got_a, _, residual = identify_with_holdout(disturbed, 3, holdout=2)
    np.testing.assert_allclose(got_a, a, atol=1e-12)
    assert residual > 1e-3
    # holdout = 0 is the plain identification
    plain_a, plain_b = identify(exact, 3)
    h_a, h_b, res0 = identify_with_holdout(exact, 3, holdout=0)
    np.testing.assert_array_equal(h_a, plain_a) and np.testing.assert_array_equal(h_b, plain_b)
    assert np.isnan(res0)


def test_adapt_ladder_memory_then_all_modes_then_full_order_and_back():
    x1, x2 = np.ones((3, 5)), 2 * np.ones((3, 5))
    s0 = adaptive.BasisState()
    s1, changed = adaptive.adapt(s0, x1, accepted=True, trusted=False, max_memory=1)
    assert changed and len(s1.memory) == 1 and s1.level == adaptive.POD
    s2, _ = adaptive.adapt(s1, x2, accepted=True, trusted=False, max_memory=1)
    assert len(s2.memory) == 1 and s2.memory[0] is x2  # bounded: the oldest goes
    s3, changed = adaptive.adapt(s2, x2, accepted=False, trusted=False, max_memory=1)
    assert changed and s3.level == adaptive.ALL_MODES
    s4, _ = adaptive.adapt(s3, x2, accepted=False, trusted=False, max_memory=1)
    assert s4.level == adaptive.FULL_ORDER
    s5, changed = adaptive.adapt(s4, x2, accepted=False, trusted=False, max_memory=1)
    assert not changed and s5 == s4  # nothing left: the caller stops
    s6, changed = adaptive.adapt(s4, x2, accepted=True, trusted=True, max_memory=1)
    assert changed and s6.level == adaptive.POD and s6.memory == s4.memory  # shrinks back to the reduced basis
    snaps = s6.snapshots(x1, np.zeros(5))
    assert snaps.shape == (5, 3 + 1 + 3)


def test_resume_with_remembered_trajectories_is_bit_identical(tmp_path):
    """The checkpoint carries the adaptation's memory: a run stopped and resumed equals the uninterrupted one."""
    import dataclasses

    from driver import checkpoint
    from roilqr_dist import SerialBackend, resolve, solve

    run_config = resolve("kuramoto_sivashinsky", {"max_iter": 3})
    prob = run_config.build_problem()
    saved = {}

    def keep(record, state):
        saved["state"] = state
        checkpoint.save(tmp_path, run_config, state)

    with SerialBackend(prob) as backend:
        solve(prob, run_config.solver, backend, on_iteration=keep)
    assert saved["state"].basis_state.memory  # KS's second iteration is untrusted: something was remembered
    longer = dataclasses.replace(run_config.solver, max_iter=6)
    _, state = checkpoint.load(tmp_path)
    with SerialBackend(prob) as backend:
        resumed = solve(prob, longer, backend, resume=state)
    with SerialBackend(prob) as backend:
        straight = solve(prob, longer, backend)
    np.testing.assert_array_equal(resumed.controls, straight.controls)
    assert [r.modes for r in resumed.records] == [r.modes for r in straight.records]


def test_the_kept_snapshot_buffer_gives_the_stacked_matrix_and_its_pod_bit_for_bit():
    """BasisState.snapshots into a kept buffer, as the memory grows, shifts and shrinks and the goal comes and goes:
    np.hstack's matrix, layout and POD every time."""
    from roilqr_dist.adaptive import BasisState, SnapshotBuffer
    from roilqr_dist.pod import pod_basis

    rng = np.random.default_rng(5)
    n, t1 = 3000, 6
    goal, buffer = rng.standard_normal(n), SnapshotBuffer()
    trajectories = [rng.standard_normal((t1, n)) for _ in range(4)]
    tr = trajectories
    for memory, with_goal in [  # kept blocks are rewritten only when another array takes their place
        ((), True),
        ((tr[0],), True),
        ((tr[0],), True),  # the goal and tr[0] where they were
        ((tr[0], tr[1]), True),
        ((tr[1], tr[2]), True),  # the oldest dropped: every block moves
        ((tr[1], tr[2]), False),  # the goal gone: the memory moves up a row
        ((tr[3], tr[2]), False),  # another trajectory where tr[1] was
        ((tr[3], tr[2]), True),
        ((), True),
    ]:
        state, states = BasisState(memory), rng.standard_normal((t1, n))
        g = goal if with_goal else None
        expected = np.hstack([states.T] + ([g[:, None]] if with_goal else []) + [m.T for m in memory])
        got = state.snapshots(states, g, buffer)
        assert np.array_equal(got, expected) and got.strides == expected.strides
        a, b = pod_basis(got, 0.999999), pod_basis(expected, 0.999999)
        assert np.array_equal(a.modes, b.modes) and np.array_equal(a.eigenvalues, b.eigenvalues)
    assert np.array_equal(BasisState().snapshots(states, goal), state.snapshots(states, goal, buffer))


def test_the_ladder_ends_below_full_order_where_that_does_not_fit_the_memory_budget(monkeypatch):
    """A 1-mode model on KS climbs to the full-order rung; under a budget that fits POD but not full order it
    never takes it (at 512² that rung's least squares would want terabytes), and the solve still ends."""
    import dataclasses

    from roilqr_dist import SerialBackend, ram, resolve, solve

    run = resolve("kuramoto_sivashinsky", {"max_modes": 1, "max_iter": 12})
    prob = run.build_problem()
    sizes = (prob.n_x, prob.n_u, prob.horizon)
    reduced = ram.estimate(*sizes, run.solver).total
    full = ram.estimate(*sizes, dataclasses.replace(run.solver, basis="identity", max_modes=0)).total
    assert reduced < full and ram.full_order_fits(*sizes, run.solver)

    def levels():
        with SerialBackend(prob) as backend:
            result = solve(prob, run.solver, backend)
        return [r.basis_level for r in result.records], result

    climbed, _ = levels()
    assert "full order" in climbed and "all modes" in climbed
    monkeypatch.setenv(ram.ENV, repr((reduced + full) / 2 / 1e9))
    assert not ram.full_order_fits(*sizes, run.solver)
    capped, result = levels()
    assert "full order" not in capped and "all modes" in capped
    assert capped[: climbed.index("full order")] == climbed[: climbed.index("full order")]
    assert np.isfinite(result.final_cost) and result.stop_reason


def test_the_memory_is_capped_where_remembered_trajectories_would_not_fit_the_budget(monkeypatch):
    """The check before a run counts no remembered trajectories; during the solve the adaptation remembers
    only as many as the budget holds (each (T + 1) n_x twice, and a basis up to the larger set's rank)."""
    from roilqr_dist import SerialBackend, ram, resolve, solve

    run = resolve("kuramoto_sivashinsky", {"max_modes": 1, "max_iter": 12})
    prob = run.build_problem()
    sizes = (prob.n_x, prob.n_u, prob.horizon)
    peaks = [ram.estimate(*sizes, run.solver, remembered=m).total for m in range(4)]
    assert peaks == sorted(peaks) and peaks[0] == ram.estimate(*sizes, run.solver).total
    assert adaptive.ladder(*sizes, run.solver).memory == run.solver.memory  # the default budget holds all 20

    def memories():
        with SerialBackend(prob) as backend:
            return [r.memory for r in solve(prob, run.solver, backend).records]

    assert max(memories()) >= 3
    monkeypatch.setenv(ram.ENV, repr((peaks[1] + peaks[2]) / 2 / 1e9))
    assert adaptive.ladder(*sizes, run.solver) == adaptive.Ladder(adaptive.ALL_MODES, 1)
    assert max(memories()) == 1


def test_a_resume_under_a_smaller_budget_keeps_the_newest_trajectories_and_the_summary_says_so(monkeypatch):
    """A checkpoint holding more remembered trajectories than a smaller budget allows (ROILQR_MEMORY_BUDGET_GB
    changed) keeps the newest ones from the first resumed iteration on; summary.json reports the caps."""
    import dataclasses

    from driver.results import summary
    from roilqr_dist import SerialBackend, ram, resolve, solve

    a, b, c = (np.full((2, 3), v) for v in (1.0, 2.0, 3.0))
    state = adaptive.BasisState((a, b, c), adaptive.ALL_MODES)
    assert state.within(5) is state and state.within(0) == adaptive.BasisState((), adaptive.ALL_MODES)
    assert [m[0, 0] for m in state.within(2).memory] == [2.0, 3.0] and state.within(2).level == adaptive.ALL_MODES

    monkeypatch.delenv(ram.ENV, raising=False)
    run = resolve("kuramoto_sivashinsky", {"max_modes": 1, "max_iter": 8})
    prob = run.build_problem()
    saved = {}
    with SerialBackend(prob) as backend:
        solve(prob, run.solver, backend, on_iteration=lambda record, work: saved.update(work=work))
    work = saved["work"]
    assert len(work.basis_state.memory) >= 2
    peaks = [ram.estimate(prob.n_x, prob.n_u, prob.horizon, run.solver, remembered=m).total for m in (1, 2)]
    monkeypatch.setenv(ram.ENV, repr(sum(peaks) / 2 / 1e9))  # room for one
    longer = dataclasses.replace(run.solver, max_iter=10, tol=1e-12)
    with SerialBackend(prob) as backend:
        resumed = solve(prob, longer, backend, resume=work)
    assert [r.memory for r in resumed.records[8:]] and max(r.memory for r in resumed.records[8:]) <= 1
    block = summary(dataclasses.replace(run, solver=longer), resumed, {})["adaptation"]
    assert block["memory"] == 1 and block["memory_configured"] == run.solver.memory
    assert block["top"] == "all modes" and ram.ENV in block["budget_from"]


def test_a_warm_start_without_adaptation_keeps_its_remembered_trajectory():
    """A receding-horizon replan (driver.control) warm-starts solve() with the last plan's path in the memory and
    adapt = false: the trim to the adaptation's memory cap is for adapting resumes only, so the path stays, even with
    memory = 0, and enters the first basis."""
    import dataclasses

    from roilqr_dist import SerialBackend, resolve, solve
    from roilqr_dist.solver import LoopState, initial_controls

    run = resolve("burgers", {"max_iter": 2})
    prob = run.build_problem()
    cfg = dataclasses.replace(run.solver, adapt=False, memory=0)
    with SerialBackend(prob) as backend:
        first = solve(prob, dataclasses.replace(cfg, max_iter=1), backend)
    runs = []
    for memory in ((first.states,), ()):
        warm = LoopState(0, initial_controls(prob, cfg) * 0.5, cfg.mu_init, float("nan"))
        warm.basis_state = adaptive.BasisState(memory)
        with SerialBackend(prob) as backend:
            runs.append(solve(prob, cfg, backend, resume=warm).records)
    assert [r.memory for r in runs[0]] == [1, 1] and [r.memory for r in runs[1]] == [0, 0]
    assert runs[0][0].modes > runs[1][0].modes  # the remembered path widened the first basis
