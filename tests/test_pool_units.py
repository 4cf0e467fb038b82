"""Work units below a time step, the cost model, and hung workers (SIGSTOP).

The first tests need no Ray: a phase cut into (t, pair-block) units gives the
same bits as the whole phase in one call, and the cost model's unit counts obey
its stated bounds.  The rest run the pool on the session's 2-CPU cluster.
"""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import time

import numpy as np
import pyarrow as pa
import pytest

from roilqr_dist import SerialBackend, resolve, solve
from roilqr_dist.rollouts import Nominal, PerturbSpec, forward, perturbation_rollouts
from roilqr_dist.solver import initial_controls
from workers.costmodel import CostModel, split

AC = {"N": 24, "T": 10, "max_iter": 3}


def _nominal(problem, rc, p=5):
    controls = initial_controls(problem, rc.solver)
    states = forward(problem, controls)
    modes = np.linalg.qr(np.random.default_rng(7).standard_normal((problem.n_x, p)))[0]
    return Nominal(states, controls, modes)


def test_pair_blocks_cover_the_rows_in_order():
    from workers.pool import pair_blocks

    n_pairs = 7
    for parts in (1, 3, 16, 70):
        blocks = [b for r in split(10 * n_pairs, parts) for b in pair_blocks(r, n_pairs)]
        rows = [(t, j) for t, first, end in blocks for j in range(first, end)]
        assert rows == [(t, j) for t in range(10) for j in range(n_pairs)]
        assert all(0 <= first < end <= n_pairs for _, first, end in blocks)


@pytest.mark.parametrize(
    "overrides,modes,parts",
    [(AC, 5, 2), (AC, 5, 3), (AC, 5, 16), (AC, 5, 70), ({"dim": 3, "N": 24, "T": 10}, 1, 70)],
)  # the last: 13 824 states on one mode, where the lift and projection once depended on the block
def test_any_split_below_a_time_step_gives_the_same_bits(overrides, modes, parts):
    from workers.pool import pair_blocks

    rc = resolve("allen_cahn", overrides)
    problem = rc.build_problem()
    nominal = _nominal(problem, rc, modes)
    spec = PerturbSpec(seed=5, iteration=2, n_pairs=7, sigma=1e-4)
    whole = perturbation_rollouts(problem, nominal, spec, range(problem.horizon))
    pieces = [
        perturbation_rollouts(problem, nominal, spec, pair_blocks(r, spec.n_pairs))
        for r in split(problem.horizon * 7, parts)
    ]
    assert pa.Table.from_batches(pieces).combine_chunks().to_batches()[0].equals(whole)
    # The old call (whole steps) and blocks of whole steps agree too.
    assert perturbation_rollouts(problem, nominal, spec, [(t, 0, 7) for t in range(problem.horizon)]).equals(whole)


@pytest.mark.parametrize("entries", [1, 3 * 2 * 100, 1 << 30])
def test_simulator_calls_of_any_size_give_the_same_snapshots(monkeypatch, entries):
    """The rollouts cut their simulator calls at MAX_BATCH_ENTRIES a side (below a time step when it is
    small): one pair a call, 3 pairs a call, and everything in one call give the same snapshots."""
    import roilqr_dist.rollouts as rollouts

    rc = resolve("allen_cahn", {"N": 10, "T": 5})
    problem = rc.build_problem()
    nominal = _nominal(problem, rc, 3)
    spec = PerturbSpec(seed=1, iteration=0, n_pairs=7, sigma=1e-3)
    whole = perturbation_rollouts(problem, nominal, spec, range(problem.horizon))
    monkeypatch.setattr(rollouts, "MAX_BATCH_ENTRIES", entries)
    monkeypatch.setattr("roilqr_dist.problems.kernels.get_num_threads", lambda: 1)
    calls = rollouts.SIMULATOR.calls
    got = perturbation_rollouts(problem, nominal, spec, range(problem.horizon))
    # 100 states: 1 pair a call; 3 pairs a call (7 pairs a step: 3 + 3 + 1); all 35 pairs in one call.
    assert rollouts.SIMULATOR.calls - calls == {1: 35, 3 * 2 * 100: 15, 1 << 30: 1}[entries]
    assert got.equals(whole)


def test_cost_model_bounds():
    model = CostModel(overhead_s=1e-3)
    # Unknown per-row time: a few units per worker, never more than the granules.
    assert model.units("perturb", 100, 4, 100) == 16
    assert model.units("perturb", 100, 4, 10) == 10
    assert model.units("perturb", 100, 1, 100) == 1
    # Cheap rows: overhead caps the units, but every worker still gets one.
    model.observe("perturb", [(10, 10 * 1e-5 + 1e-3)] * 5)
    assert model.row_s["perturb"] == pytest.approx(1e-5)
    assert model.units("perturb", 100, 8, 100) == 8  # 0.05 * 100 * 1e-5 / 1e-3 < 8
    # Expensive rows: 4 units per worker; overhead share <= 5 % of the work.
    model.observe("perturb", [(10, 10 * 1e-2 + 1e-3)])
    for w in (2, 4, 16, 64):
        u = model.units("perturb", 4000, w, 4000)
        assert w <= u <= 4 * w
        assert u * model.overhead_s <= 0.05 * 4000 * model.row_s["perturb"]
    # Prediction: perfect split plus one call per round.
    assert model.predict("perturb", 400, 4, 400, row_s=0.01) == pytest.approx(4 * (1e-3 + 25 * 0.01))


# ---------------------------------------------------------------------- on Ray


def _serial(overrides, problem="allen_cahn"):
    rc = resolve(problem, overrides)
    prob = rc.build_problem()
    return solve(prob, rc.solver, SerialBackend(prob))


def _assert_same(result, ref):
    assert result.final_cost == ref.final_cost
    assert [r.cost for r in result.records] == [r.cost for r in ref.records]
    assert np.array_equal(result.controls, ref.controls)
    assert np.array_equal(result.states, ref.states)


@pytest.mark.ray
@pytest.mark.parametrize("num_workers, worker_cpus", [(1, 1.0), (2, 1.0), (3, 0.5)])
def test_allen_cahn_bit_identical_for_1_2_3_workers(ray_cluster, num_workers, worker_cpus):
    from workers.pool import WorkerPool

    rc = resolve("allen_cahn", AC)
    with WorkerPool(rc.to_dict(), num_workers=num_workers, worker_cpus=worker_cpus) as pool:
        result = solve(pool.problem, rc.solver, pool)
        stats = pool.phase_stats()
    _assert_same(result, _serial(AC))
    assert [r.workers for r in result.records] == [num_workers] * AC["max_iter"]
    assert stats["perturb"]["units"] >= num_workers and 0 < stats["perturb"]["utilisation"] <= 1.0 + 1e-9


@pytest.mark.ray
def test_a_slow_first_worker_and_its_anchor_leave_the_pool_at_its_target(ray_cluster):
    """The first worker starts slower than start() waits: an anchor joins, and the late worker is retired."""
    import ray

    from workers.slots import ActorSlots

    @ray.remote
    class Sleepy:
        def __init__(self, delay: float) -> None:
            time.sleep(delay)

        def ping(self) -> dict:
            return {"pid": os.getpid(), "node_id": ray.get_runtime_context().get_node_id()}

    def factory(cpus: float):  # the CPU-reserving worker is slow; the anchor (0 CPU) is not
        return Sleepy.options(num_cpus=cpus).remote(7.0 if cpus > 0 else 0.0)

    # The slow worker must be placed at once (with no CPU free, start() spawns only the anchor):
    # wait for a CPU that an earlier test's actors may still hold while Ray releases them.
    deadline = time.monotonic() + 30
    while ray.available_resources().get("CPU", 0.0) < 1 and time.monotonic() < deadline:
        time.sleep(0.2)
    slots = ActorSlots(factory, 1, placement_wait_s=0.0, grow_wait_s=0.0)
    try:
        slots.start()  # waits placement_wait_s + 5 s for the first, then starts the anchor
        assert len(slots.live) == 1 and len(slots.refs()) == 1  # the anchor live, the slow one starting
        ready, _ = ray.wait(slots.refs(), num_returns=1, timeout=30)
        assert ready, "the slow worker never answered"
        assert slots.answered(ready[0]) is None  # surplus: retired, not handed work
        assert len(slots.live) == 1 and slots.refs() == [] and slots.failures == 0
        slots.reconcile()
        assert len(slots.live) == 1
    finally:
        slots.close()


def _longest_call(pool) -> float:
    return max(stats["longest_call_s"] for stats in pool.phase_stats().values())


@pytest.mark.ray
@pytest.mark.slow
def test_sigstopped_worker_is_declared_hung_replaced_and_the_run_finishes(ray_cluster, caplog):
    """SIGSTOP one worker while it runs a perturbation unit: same result, replaced, bounded extra time."""
    import logging

    from workers.pool import WorkerPool

    overrides = {
        "N": 48,
        "T": 10,
        "max_iter": 10,
        "K": 100,
        "tol": 0.0,
        "kernel": "numpy",
    }  # numpy kernels: units long enough to stop one mid-unit
    rc = resolve("allen_cahn", overrides)
    ref = _serial(overrides)

    # The timeout sits well above the longest call this machine makes undisturbed, fresh workers'
    # first calls included (on a loaded CI machine a healthy unit can take over 2 s), so that only
    # the stopped worker is hung.  A warm-up solve first compiles the kernels into the disk cache
    # (on a fresh clone a first call compiled for 16 s), which later workers load.
    with WorkerPool(rc.to_dict(), num_workers=2, worker_timeout_s=120.0) as pool:
        solve(pool.problem, dataclasses.replace(rc.solver, max_iter=2), pool)
    longest: list[float] = []
    started = time.monotonic()
    with WorkerPool(rc.to_dict(), num_workers=2, worker_timeout_s=60.0) as pool:
        t0 = time.monotonic()
        solve(pool.problem, rc.solver, pool, on_iteration=lambda record, state: longest.append(_longest_call(pool)))
        undisturbed = time.monotonic() - t0
    assert time.monotonic() - started < 90
    # At least 6 s: beside the floors step of a fresh-clone CI, a healthy perturbation unit ran past
    # 2.5 s (4x the longest undisturbed call of the minute before), and was declared hung too.
    timeout = max(6.0, 4.0 * max(longest))

    stopped: list[dict] = []
    waited: list[float] = []

    def stop_one(phase, dispatched):
        if phase == "perturb" and not stopped and len(dispatched) >= 2:
            os.kill(dispatched[0]["pid"], signal.SIGSTOP)
            stopped.append({**dispatched[0], "at": time.monotonic()})

    def outlast_the_timeout(record, state):
        # A straggler copy finishes the stopped unit, so the solve need not wait for the hang; on a slow
        # machine (a long timeout) it could end before the stopped call passes its deadline and is found
        # hung.  After the stop, one iteration's end waits until the deadline has passed: the next phase
        # must declare it hung.
        if stopped and not waited:
            waited.append(max(0.0, stopped[0]["at"] + timeout + 0.5 - time.monotonic()))
            time.sleep(waited[0])

    try:
        pool = WorkerPool(rc.to_dict(), num_workers=2, worker_timeout_s=timeout, on_dispatch=stop_one)
        with pool, caplog.at_level(logging.WARNING, logger="workers.slots"):
            t0 = time.monotonic()
            result = solve(pool.problem, rc.solver, pool, on_iteration=outlast_the_timeout)
            disturbed = time.monotonic() - t0
            assert stopped, "no perturbation round reached two workers"
            assert pool.hung == 1 and pool.failures == 1, (pool.hung, pool.failures, disturbed, waited, timeout)
            assert stopped[0]["pid"] not in {w["pid"] for w in pool.workers()}
            assert pool.workers_alive() == 2, (disturbed, undisturbed)  # replaced
            (replacement_start,) = [w["start_s"] for w in pool.workers() if w["wid"] == stopped[0]["wid"]]
    finally:
        for s in stopped:  # never leave a stopped process behind
            try:
                os.kill(s["pid"], signal.SIGKILL)
            except ProcessLookupError:
                pass
    _assert_same(result, ref)
    hung_lines = [r.getMessage() for r in caplog.records if "is hung" in r.getMessage()]
    assert len(hung_lines) == 1 and f"worker {stopped[0]['wid']} (pid {stopped[0]['pid']}" in hung_lines[0]
    # Declared hung promptly once its deadline passed, whatever the load: the test's wait ends 0.5 s after the
    # deadline and the next phase checks (6.5 s against a 6 s timeout, beside CI's floors step).
    (ran,) = [float(x) for x in re.findall(r"ran ([0-9.]+) s", hung_lines[0])]
    assert timeout - 0.05 <= ran <= 1.5 * timeout + 2.0, (ran, timeout)  # logged to 0.1 s
    # Documented bound: the worker timeout, the replacement's start (as the pool measured it) and a few seconds.
    # (The test's own wait, at most the timeout, is part of that bound: it stands for a solve that outlasts it.)
    # The few seconds scale with the machine's speed at the time, measured by the undisturbed solve: the
    # stopped unit's work is redone and the replacement's first calls are slow on a loaded machine. Quiet, the
    # solves took 4.7 s and 11.3 s (timeout 6 s, start 0.8 s; 13.0 s with an empty numba cache: no compile on
    # this path). Beside the floors step of two fresh-clone CIs, 12.1 s and 32.6 s, then 8.4 s and 32.5 s: 12.9 s
    # and 16.4 s beyond the timeout and the start, up to 2.0x the undisturbed solve, as the load moved between
    # the two. A pool that never declares the worker hung never ends, and one that declares it late fails the
    # check of the hung line's time above, which does not depend on the load.
    slack = 8.0 + 2.0 * undisturbed
    assert disturbed - undisturbed <= timeout + replacement_start + slack, (disturbed, undisturbed, waited)


@pytest.mark.ray
def test_api_run_writes_per_phase_pool_stats_and_takes_a_worker_timeout(ray_cluster, tmp_path, capsys):
    import json
    import re

    from driver import api
    from roilqr_dist.errors import ConfigError

    out = tmp_path / "run"
    result = api.run("allen_cahn", set={"N": 16, "T": 10, "max_iter": 2}, workers=2, worker_timeout=30.0, output=out)
    ref = _serial({"N": 16, "T": 10, "max_iter": 2})
    assert result.final_cost == ref.final_cost
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["first_worker_seconds"] >= 0
    # The driver steps nothing on a pool; its (at most 2) workers' steps fit in their share of the solve.
    assert summary["seconds_by_phase"]["simulator"] == 0.0
    assert 0.0 < summary["run"]["simulator_seconds"] <= 2 * summary["seconds"]
    for record in summary["records"]:
        pool = record["pool"]
        assert set(pool) >= {"perturb", "candidates", "forward"}
        assert pool["perturb"]["units"] >= record["workers"] >= 1
        assert 0 < pool["perturb"]["utilisation"] <= 1.0 + 1e-9
    assert re.search(r"backend ray, workers [12] live", capsys.readouterr().out)
    with pytest.raises(ConfigError, match="worker_timeout must be a number of seconds > 0"):
        api.run("allen_cahn", set={"N": 16}, worker_timeout=0)
