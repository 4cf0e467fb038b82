"""A large line search keeps the states of the step sizes nearest eps = 1 only (closed_loop.kept_rows).

Truth: a solve that keeps every candidate's states, the default below 64 MiB.  Keeping four must
change no bit of the run, and must cost one forward pass (T one-step simulations) for each accepted
candidate whose states were not kept, on the serial backend and on a Ray pool alike.
"""

from __future__ import annotations

import numpy as np
import pytest

from roilqr_dist import SerialBackend, closed_loop, solve
from roilqr_dist.config import EXPANDING_STEPS, resolve

STEPS = np.array(EXPANDING_STEPS)  # 4, 2, 1, 0.5, ..., 2^-10


def test_every_candidate_below_the_bound_else_the_four_nearest_the_unit_step():
    assert np.array_equal(closed_loop.kept_rows(STEPS, 10, 1000), np.arange(STEPS.size))
    big = closed_loop.kept_rows(STEPS, 10, 262_144)  # 13 x 11 x 262 144 doubles: 300 MB
    brute = sorted(sorted(range(STEPS.size), key=lambda i: (abs(np.log(STEPS[i])), i))[: closed_loop.KEPT_NEAREST])
    assert list(big) == brute and set(STEPS[big]) == {4.0, 2.0, 1.0, 0.5}
    assert closed_loop.kept_count(STEPS.size, 10, 262_144) == big.size == 4


def _serial(problem, overrides):
    rc = resolve(problem, overrides)
    model = rc.build_problem()
    return solve(model, rc.solver, SerialBackend(model)), model.horizon


def _misses(result) -> int:
    """Accepted candidates (line search and the certificate's refine step) whose step size was not kept."""
    kept = set(STEPS[closed_loop.kept_rows(STEPS, 1, 10**9)])
    taken = [r.step for r in result.records] + [r.refine_step for r in result.records]
    return sum(1 for s in taken if s > 0 and s not in kept)


def _assert_same_run(a, b):
    assert [r.cost for r in a.records] == [r.cost for r in b.records]
    assert [r.step for r in a.records] == [r.step for r in b.records]
    assert np.array_equal(a.controls, b.controls) and np.array_equal(a.states, b.states)
    assert a.final_cost == b.final_cost


@pytest.mark.parametrize(
    "problem, overrides", [("burgers", {"T": 6, "max_iter": 8}), ("kuramoto_sivashinsky", {"max_iter": 12})]
)
def test_keeping_four_changes_no_bit_and_counts_each_forward_pass(monkeypatch, problem, overrides):
    every, horizon = _serial(problem, overrides)
    monkeypatch.setattr(closed_loop, "KEEP_ALL_BYTES", 0)  # as if the states were larger than the bound
    four, _ = _serial(problem, overrides)
    _assert_same_run(four, every)
    extra = four.simulations["forward"] - every.simulations["forward"]
    assert extra == horizon * _misses(four)
    if problem == "kuramoto_sivashinsky":
        assert _misses(four) >= 1  # its step 0.25 at the second iteration: the re-simulation is exercised
    assert {k: v for k, v in four.simulations.items() if k != "forward"} == {
        k: v for k, v in every.simulations.items() if k != "forward"
    }


@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.usefixtures("ray_cluster")
def test_a_pool_keeps_the_same_rows_and_counts_the_same(monkeypatch):
    from workers.pool import WorkerPool

    overrides = {"max_iter": 4}  # its second step is 0.25, which is not kept: one forward pass again
    monkeypatch.setattr(closed_loop, "KEEP_ALL_BYTES", 0)  # the pool decides in the driver, for its workers
    reference, horizon = _serial("kuramoto_sivashinsky", overrides)
    assert _misses(reference) >= 1
    rc = resolve("kuramoto_sivashinsky", overrides)
    with WorkerPool(rc.to_dict(), num_workers=2) as pool:
        result = solve(pool.problem, rc.solver, pool)
    _assert_same_run(result, reference)
    assert result.simulations == reference.simulations
    assert result.simulations["forward"] == horizon * (1 + _misses(result))
