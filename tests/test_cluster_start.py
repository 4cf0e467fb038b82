"""The embedded cluster's start when Ray's raylet misses its fixed 30 s registration wait.

Ray raises a bare ``Exception("The current node timed out during startup ...")``
and leaves the GCS, raylet and helpers it started running.  ``connect`` kills
exactly those processes and starts once more; a second miss is one
RoilqrError line.  The wait itself is not sat out here: ``get_node`` (what
the wait loop polls) raises Ray's own exception on chosen calls, after the
real processes have started, so the cleanup is tested against real orphans.
Each case runs in a subprocess of its own, away from conftest's cluster.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = [pytest.mark.ray, pytest.mark.slow]

SCRIPT = textwrap.dedent(
    """
    import json, os, sys, time
    import ray, ray._private.services as services
    from roilqr_dist.errors import RoilqrError
    from workers import cluster

    fail_calls, calls, real = int(sys.argv[1]), [0], services.get_node
    def get_node(*args, **kwargs):  # Ray's wait loop polls this until the raylet registers
        calls[0] += 1
        if calls[0] <= fail_calls:
            raise Exception("The current node timed out during startup. This could happen because ...")
        return real(*args, **kwargs)
    services.get_node = get_node

    def live():  # this process's live descendants (killed ones stay as zombies until reaped)
        out = set()
        for pid in cluster._descendants(os.getpid()):
            try:
                with open(f"/proc/{pid}/stat") as f:
                    if f.read().rsplit(")", 1)[1].split()[0] != "Z":
                        out.add(pid)
            except OSError:
                pass
        return out

    report = {}
    try:
        shutdown = cluster.connect(None, 1)
    except RoilqrError as exc:
        report["error"] = str(exc)
    else:
        report["cpus"] = ray.cluster_resources().get("CPU")
        report["answer"] = ray.get(ray.remote(lambda: 6 * 7).remote())
        shutdown()
    deadline = time.monotonic() + 20
    while live() and time.monotonic() < deadline:
        time.sleep(0.2)
    report["left"] = sorted(live())
    report["tmpdir"] = os.path.exists(f"/tmp/roilqr-ray-{os.getpid()}")
    print(json.dumps(report))
    """
)


def _run(fail_calls: int) -> tuple[dict, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_MODE="disabled")
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(fail_calls)], capture_output=True, text=True, timeout=180, env=env
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def test_a_missed_raylet_wait_is_cleaned_up_and_started_again():
    report, stderr = _run(1)
    assert report.get("error") is None, report
    assert report["cpus"] == 1.0 and report["answer"] == 42
    # The first node's GCS, raylet and helpers were killed: nothing outlives the shutdown.
    assert report["left"] == [], report
    assert not report["tmpdir"]
    assert "starting again" in stderr


def test_two_missed_waits_are_one_line_and_leave_nothing_running():
    report, _ = _run(2)
    assert report["error"].startswith("cannot start Ray (embedded): its raylet did not register"), report
    assert "\n" not in report["error"]
    assert report["left"] == [], report
    assert not report["tmpdir"]


MONITOR_SCRIPT = textwrap.dedent(
    """
    import json, os
    import ray
    from ray._private import ray_constants, worker
    from workers import cluster

    shutdown = cluster.connect(None, 1)
    processes = worker._global_node.all_processes
    (info,) = processes[ray_constants.PROCESS_TYPE_MONITOR]
    (raylet,) = processes[ray_constants.PROCESS_TYPE_RAYLET]
    monitor, seen, real = info.process, {}, ray.shutdown
    def ray_shutdown(*args, **kwargs):  # what Ray's own shutdown finds when it starts
        seen["monitor_exit_code"] = monitor.poll()
        seen["raylet_alive"] = raylet.process.poll() is None
        return real(*args, **kwargs)
    cluster.ray.shutdown = ray_shutdown
    seen["answer"] = ray.get(ray.remote(lambda: 6 * 7).remote())
    shutdown()
    seen["monitor_pid_left"] = os.path.exists(f"/proc/{monitor.pid}")
    print(json.dumps(seen))
    """
)


def test_the_embedded_shutdown_kills_the_autoscaler_monitor_before_ray_waits_on_it():
    # Ray's shutdown stops the GCS and then gives the monitor a 1 s grace period that it never uses
    # (its SIGTERM handler reports to the stopped GCS); connect's shutdown kills it first instead.
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_MODE="disabled")
    proc = subprocess.run([sys.executable, "-c", MONITOR_SCRIPT], capture_output=True, text=True, timeout=180, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    assert seen["answer"] == 42
    assert seen["monitor_exit_code"] == -9, seen  # killed and reaped before ray.shutdown began
    assert seen["raylet_alive"], seen  # the rest of the cluster is left to Ray's own graceful order
    assert not seen["monitor_pid_left"], seen  # reaped: no zombie
