"""The Ray worker pool: Arrow output, bit-identical results, faults (real process kills)."""

from __future__ import annotations

import logging
import os
import signal

import numpy as np
import pytest

from roilqr_dist import SerialBackend, resolve, solve
from roilqr_dist.errors import RoilqrError, SimulationError
from roilqr_dist.rollouts import Nominal, PerturbSpec, snapshot_schema
from roilqr_dist.solver import initial_controls

pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.usefixtures("ray_cluster")]

FAST = {"T": 5, "max_iter": 3}
# Chunks of ~50-100 ms, so that a kill right after dispatch lands while the chunk runs.
SLOW = {"T": 4, "max_iter": 2, "K": 3000}

_serial_cache: dict = {}


def serial(overrides, problem="burgers"):
    key = (problem, *sorted(overrides.items()))
    if key not in _serial_cache:
        rc = resolve(problem, overrides)
        problem = rc.build_problem()
        _serial_cache[key] = solve(problem, rc.solver, SerialBackend(problem))
    return _serial_cache[key]


def pooled(overrides, problem="burgers", **pool_kw):
    from workers.pool import WorkerPool

    rc = resolve(problem, overrides)
    return rc, WorkerPool(rc.to_dict(), **pool_kw)


def assert_same_run(result, reference):
    assert [r.cost for r in result.records] == [r.cost for r in reference.records]
    assert [r.step for r in result.records] == [r.step for r in reference.records]
    assert np.array_equal(result.controls, reference.controls)
    assert np.array_equal(result.states, reference.states)
    assert result.final_cost == reference.final_cost


class KillDuringPerturb:
    """An ``on_dispatch`` callback: SIGKILL a worker right after a perturb unit was sent to it, ``times`` times."""

    def __init__(self, times=1, wid=None):
        self.times, self.wid, self.killed = times, wid, []

    def __call__(self, phase, dispatched):
        if phase != "perturb" or len(self.killed) >= self.times:
            return
        victims = [
            d
            for d in dispatched
            if (self.wid is None or d["wid"] == self.wid) and d["pid"] not in {k["pid"] for k in self.killed}
        ]
        if victims:
            os.kill(victims[0]["pid"], signal.SIGKILL)
            self.killed.append(victims[0])


def test_perturb_is_arrow_in_the_snapshot_schema_and_equals_serial():
    rc, pool = pooled(FAST, num_workers=2)
    problem = rc.build_problem()
    controls = initial_controls(problem, rc.solver)
    serial_backend = SerialBackend(problem)
    states = serial_backend.forward(controls)
    with pool:
        assert np.array_equal(pool.forward(controls), states)
        modes = np.linalg.qr(np.random.default_rng(1).standard_normal((problem.n_x, 4)))[0]
        nominal = Nominal(states, controls, modes)
        pool.set_nominal(nominal)
        serial_backend.set_nominal(nominal)
        spec = PerturbSpec(seed=3, iteration=1, n_pairs=6, sigma=1e-4)
        batch = pool.perturb(spec)
        assert batch.schema.equals(snapshot_schema(4, problem.n_u), check_metadata=True)
        assert batch.num_rows == problem.horizon * 6
        assert batch.equals(serial_backend.perturb(spec))
        info = pool.workers()
        assert len(info) == pool.workers_alive() == 2
        assert all(isinstance(w["pid"], int) and w["node_id"] for w in info)
        assert all(0.0 < w["start_s"] < pool.slots.spawn_timeout_s for w in info)  # when each answered its ping
        actors = [s.actor for s in pool.slots.live]
    import time

    import ray

    # close() killed them.  ray.kill is asynchronous: a ping sent at once may still
    # be answered, so poll until every actor is reported dead.
    deadline = time.monotonic() + 30
    alive = list(actors)
    while alive and time.monotonic() < deadline:
        still = []
        for actor in alive:
            try:
                ray.get(actor.ping.remote(), timeout=10)
                still.append(actor)
            except ray.exceptions.RayActorError:
                pass
        alive = still
        if alive:
            time.sleep(0.2)
    assert not alive, f"{len(alive)} actor(s) still answer 30 s after close()"


@pytest.mark.parametrize("num_workers, worker_cpus", [(1, 1.0), (2, 1.0), (4, 0.5)])
def test_bit_identical_to_serial_for_any_worker_count(num_workers, worker_cpus):
    rc, pool = pooled(FAST, num_workers=num_workers, worker_cpus=worker_cpus)
    with pool:
        result = solve(pool.problem, rc.solver, pool)
    assert_same_run(result, serial(FAST))
    assert [r.workers for r in result.records] == [num_workers] * FAST["max_iter"]


def test_large_nominal_through_the_object_store():
    # 7 x 2500 states (140 kB) go through plasma: the workers see read-only arrays.
    overrides = {"N": 50, "T": 6, "max_iter": 2}
    rc, pool = pooled(overrides, "allen_cahn", num_workers=2)
    with pool:
        result = solve(pool.problem, rc.solver, pool)
    assert_same_run(result, serial(overrides, "allen_cahn"))


def test_worker_killed_during_perturb_reruns_its_chunk():
    hook = KillDuringPerturb()
    rc, pool = pooled(SLOW, num_workers=2, on_dispatch=hook)
    with pool:
        killed = hook.killed
        result = solve(pool.problem, rc.solver, pool)
        assert len(killed) == 1
        assert pool.failures == 1 and pool.reruns >= 1 and pool.dropped == 0
        assert pool.wait_for_workers(60) == 2  # replaced (on a loaded machine it may join after the last phase)
        assert killed[0]["pid"] not in {w["pid"] for w in pool.workers()}
    assert_same_run(result, serial(SLOW))


def test_worker_that_keeps_failing_is_dropped(caplog):
    hook = KillDuringPerturb(times=2, wid=0)  # the worker, then its replacement
    rc, pool = pooled(SLOW, num_workers=2, max_failures_per_worker=1, on_dispatch=hook)
    with pool, caplog.at_level(logging.WARNING, logger="workers.slots"):
        killed = hook.killed

        def replacement_joined(record, state):
            # The replacement must take part in the second iteration's perturbation to be killed there; on a
            # loaded machine it could still be starting, and the other worker would run every unit.
            if len(killed) == 1:
                assert pool.wait_for_workers(60) == 2

        result = solve(pool.problem, rc.solver, pool, on_iteration=replacement_joined)
        assert len(killed) == 2 and killed[0]["pid"] != killed[1]["pid"]
        assert pool.failures == 2 and pool.dropped == 1
        assert pool.workers_alive() == 1 and [w["wid"] for w in pool.workers()] == [1]
    assert any("dropping it" in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
    assert_same_run(result, serial(SLOW))


def test_no_workers_left():
    from workers.pool import NoWorkersLeft

    rc, pool = pooled(SLOW, num_workers=1, max_failures_per_worker=0, on_dispatch=KillDuringPerturb())
    with pool:
        with pytest.raises(NoWorkersLeft, match="no rollout workers left") as err:
            solve(pool.problem, rc.solver, pool)
    assert isinstance(err.value, RoilqrError)
    assert "max_failures_per_worker = 0" in str(err.value)


def test_simulation_error_is_reraised_as_itself():
    rc, pool = pooled(FAST, num_workers=1)
    problem = rc.build_problem()
    blowup = np.full((problem.horizon, problem.n_u), 1e200)
    with pytest.raises(SimulationError) as expected:
        SerialBackend(problem).forward(blowup)
    with pool:
        with pytest.raises(SimulationError) as got:
            pool.forward(blowup)
        assert pool.failures == 0 and pool.workers_alive() == 1  # not a worker fault
    assert type(got.value) is SimulationError
    assert str(got.value) == str(expected.value)
