"""The pool on a multi-node ``ray.cluster_utils.Cluster``: nodes joining and leaving mid-run.

A Cluster needs a Ray of its own, which the session's shared one (conftest)
would get in the way of, so the scenarios run in a subprocess: this file run
as a script (``python tests/test_pool_cluster.py``) starts the cluster, runs
both scenarios and prints one JSON line that the tests below check.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import pytest

pytestmark = [pytest.mark.ray, pytest.mark.slow]

GROW = {"T": 5, "max_iter": 3}
# Chunks of ~100 ms or more, so that the node goes while its worker is busy.
SHRINK = {"T": 3, "max_iter": 2, "K": 5000, "kernel": "numpy"}  # numpy kernels: slower units, so the node goes mid-unit
MANY = {"N": 24, "T": 10, "max_iter": 3}


@pytest.fixture(scope="module")
def scenarios():
    env = dict(
        os.environ,
        RAY_USAGE_STATS_ENABLED="0",
        PYTHONPATH=os.pathsep.join(
            filter(None, [os.path.dirname(os.path.dirname(os.path.abspath(__file__))), os.environ.get("PYTHONPATH")])
        ),
    )
    env.pop("RAY_ADDRESS", None)
    with tempfile.TemporaryDirectory(prefix="rqc-", dir="/tmp") as temp_dir:  # short: unix socket paths
        env["RAY_TMPDIR"] = temp_dir
        proc = subprocess.run([sys.executable, __file__], env=env, capture_output=True, text=True, timeout=420)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert proc.returncode == 0 and lines, (
        f"cluster script failed (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    )
    return json.loads(lines[-1])


def test_node_added_mid_run_grows_the_pool_with_the_same_result(scenarios):
    grow = scenarios["grow"]
    assert grow["workers"] == [2, 3, 3]  # the node joined after iteration 0
    assert grow["nodes_used"] == 3
    assert grow["same_costs"] and grow["same_controls"]
    assert grow["failures"] == 0


def test_node_removed_mid_run_reruns_its_chunks_with_the_same_result(scenarios):
    shrink = scenarios["shrink"]
    assert shrink["removed_during"] == "perturb"
    # Units are small: the victim's unit either failed with its node (re-run, or a straggler
    # copy had won already) or had just finished (the worker is dropped when the node is seen gone).
    in_flight = shrink["failures"] >= 1 and (shrink["reruns"] >= 1 or shrink["duplicates"] >= 1)
    assert in_flight or shrink["node_losses"] >= 1, shrink
    assert shrink["workers"][-1] == 2 and shrink["alive_at_end"] == 2
    assert shrink["same_costs"] and shrink["same_controls"]


def test_sixteen_workers_on_four_nodes_are_bit_identical_and_all_get_perturbation_units(scenarios):
    many = scenarios["many"]
    assert many["same_final_cost"] and many["same_costs"] and many["same_controls"] and many["same_states"]
    assert max(many["received_per_iteration"]) == 16, many["received_per_iteration"]
    assert many["nodes_used"] == 4 and many["perturb_units"] >= 16


# ---------------------------------------------------------------------- the subprocess


def _main() -> None:
    import numpy as np
    import ray
    from ray.cluster_utils import Cluster

    from roilqr_dist import SerialBackend, resolve, solve
    from workers.pool import WorkerPool

    def reference(overrides):
        rc = resolve("burgers", overrides)
        problem = rc.build_problem()
        return rc, problem, solve(problem, rc.solver, SerialBackend(problem))

    def compare(result, ref):
        return {
            "same_costs": [r.cost for r in result.records] == [r.cost for r in ref.records],
            "same_controls": bool(np.array_equal(result.controls, ref.controls)),
            "workers": [r.workers for r in result.records],
        }

    node_args = {"num_cpus": 1, "object_store_memory": 80 * 1024 * 1024}
    cluster = Cluster(
        initialize_head=True,
        connect=True,
        head_node_args={**node_args, "include_dashboard": False},
        enable_token_auth=False,  # a private throwaway cluster in this process
    )
    out = {}
    try:
        cluster.add_node(**node_args)
        cluster.wait_for_nodes()

        # (a) Grow: 2 nodes, a third joins after iteration 0.
        rc, problem, ref = reference(GROW)
        # An iteration's start waits once for a worker started since the last one (10 s by default;
        # slower ones join mid-phase). A new node's first actor can take longer than that beside a
        # loaded CI (a 3-iteration run then ended [2, 2, 2]), so this run waits as long as a start may.
        with WorkerPool(rc.to_dict(), grow_wait_s=60) as pool:
            pool.wait_for_workers(60)  # both nodes' workers before iteration 0, so that growth is the third node's

            def add_node(record, state):
                if record.iteration == 0:
                    cluster.add_node(**node_args)
                    cluster.wait_for_nodes()
                    # The node table can run ahead of the resource view; the pool reads the latter.
                    deadline = time.monotonic() + 30
                    while ray.cluster_resources().get("CPU", 0) < 3 or ray.available_resources().get("CPU", 0) < 1:
                        assert time.monotonic() < deadline, "the new node's CPU never showed up"
                        time.sleep(0.05)

            result = solve(problem, rc.solver, pool, on_iteration=add_node)
            out["grow"] = {
                **compare(result, ref),
                "nodes_used": len({w["node_id"] for w in pool.workers()}),
                "failures": pool.failures,
            }

        # (b) Shrink: 3 nodes, one (not the head) is killed while its worker runs a perturb chunk.
        rc, problem, ref = reference(SHRINK)
        head_id = cluster.head_node.node_id
        removed = []

        def remove_node(phase, dispatched):
            if removed or phase != "perturb":
                return
            victim = next((d for d in dispatched if d["node_id"] != head_id), None)
            if victim is None:
                return
            node = next(n for n in cluster.worker_nodes if n.node_id == victim["node_id"])
            cluster.remove_node(node, allow_graceful=False)
            removed.append(phase)
            # The GCS notices a killed node only after its health checks fail (seconds); wait for
            # that here, so the scenario does not depend on how fast the rest of the run is.
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and any(
                n["NodeID"] == victim["node_id"] and n["Alive"] for n in ray.nodes()
            ):
                time.sleep(0.2)

        with WorkerPool(rc.to_dict(), on_dispatch=remove_node) as pool:
            pool.wait_for_workers(60)  # a pool starts with what fits at once; this scenario needs all three
            assert pool.workers_alive() == 3, pool.workers()
            result = solve(problem, rc.solver, pool)
            out["shrink"] = {
                **compare(result, ref),
                "removed_during": removed[0] if removed else None,
                "failures": pool.failures,
                "reruns": pool.reruns,
                "duplicates": pool.duplicates,
                "node_losses": pool.node_losses,
                "alive_at_end": pool.workers_alive(),
            }

        # (c) Many: 4 nodes of 1 CPU, 16 workers of 0.25 CPU, allen_cahn (T = 10).
        while len(cluster.worker_nodes) + 1 < 4:  # the node removed in (b) is gone from worker_nodes
            cluster.add_node(**node_args)
        cluster.wait_for_nodes()
        deadline = time.monotonic() + 60  # the resource view catches up; (b)'s workers release their CPUs
        while ray.cluster_resources().get("CPU", 0) < 4 or ray.available_resources().get("CPU", 0) < 4:
            assert time.monotonic() < deadline, (ray.cluster_resources(), ray.available_resources())
            time.sleep(0.2)
        rc = resolve("allen_cahn", MANY)
        prob = rc.build_problem()
        ref = solve(prob, rc.solver, SerialBackend(prob))
        received: list[set] = [set()]

        def note(phase, dispatched):
            if phase == "perturb":
                received[-1].update(d["wid"] for d in dispatched)

        with WorkerPool(rc.to_dict(), num_workers=16, worker_cpus=0.25, on_dispatch=note) as pool:
            out["many_first_workers"] = pool.workers_alive()
            pool.wait_for_workers(120)
            result = solve(prob, rc.solver, pool, on_iteration=lambda record, state: received.append(set()))
            out["many"] = {
                **compare(result, ref),
                "same_states": bool(np.array_equal(result.states, ref.states)),
                "same_final_cost": result.final_cost == ref.final_cost,
                "received_per_iteration": [len(r) for r in received[:-1]],
                "nodes_used": len({w["node_id"] for w in pool.workers()}),
                "perturb_units": pool.phase_stats().get("perturb", {}).get("units"),
            }
    finally:
        ray.shutdown()
        cluster.shutdown()
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    _main()
