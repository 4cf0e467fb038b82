"""Three jobs at once on one 2-CPU head (deploy/local-cluster.sh): all progress from the start.

Each pool starts with the workers that fit now (at least one, a worker that
reserves no CPU when others hold them all) and grows as CPUs free up, so no
job sits out a spawn timeout while another holds the cluster.  The head runs
on non-default free ports with a private state dir, as in test_local_cluster.
"""

from __future__ import annotations

import inspect
import json
import subprocess
import time

import pytest
from local_head import BIN, running_head

from roilqr_dist import SerialBackend, resolve, solve
from workers.pool import WorkerPool

pytestmark = [pytest.mark.ray, pytest.mark.slow]

JOB = {"N": 64}


@pytest.fixture(scope="module")
def head2():
    with running_head("rqsh-", num_cpus=2, store_mb=150, start_timeout=120) as h:
        yield h


def test_three_jobs_at_once_all_succeed_equal_serial_and_none_waits_for_a_worker(head2, tmp_path):
    env = head2.client_env()
    sets = [arg for k, v in JOB.items() for arg in ("--set", f"{k}={v}")]
    procs = []
    for i in range(3):
        out_dir = tmp_path / f"job{i}"
        argv = [
            str(BIN / "roilqr"),
            "submit",
            "allen_cahn",
            *sets,
            "--address",
            head2.dashboard,
            "--wait",
            "--output",
            str(out_dir),
        ]
        procs.append(
            (out_dir, subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        )
    deadline = time.monotonic() + 420
    outs = []
    for out_dir, proc in procs:
        stdout, stderr = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        outs.append((out_dir, proc.returncode, stdout, stderr))
    rc = resolve("allen_cahn", JOB)
    problem = rc.build_problem()
    ref = solve(problem, rc.solver, SerialBackend(problem))
    waits = []
    for out_dir, code, stdout, stderr in outs:
        assert code == 0, stdout[-2000:] + stderr[-3000:]
        summary = json.loads((out_dir / "summary.json").read_text())
        assert summary["final_cost"] == ref.final_cost
        assert summary["iterations"] == ref.iterations
        assert [r["cost"] for r in summary["records"]] == [r.cost for r in ref.records]
        waits.append(summary["run"]["first_worker_seconds"])
    # A pool that sat out the others' CPUs would give its first worker up after the spawn timeout (60 s) and
    # fail, or start it only when another job's pool let go.  Starting the workers themselves (three jobs'
    # drivers and actors on 2 cores, beside a second test process) took 12-32 s in full CI runs: the bound is
    # the timeout itself, and every job finished with the serial run's bits above.
    spawn_timeout = inspect.signature(WorkerPool).parameters["spawn_timeout_s"].default
    assert max(waits) < spawn_timeout, waits
