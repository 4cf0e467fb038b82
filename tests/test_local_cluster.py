"""deploy/local-cluster.sh against a real Ray head node on this machine.

One head (1 CPU, non-default ports, a private state dir) serves the whole
module; the fixture stops it however the tests end.  Everything that talks to
the cluster runs in a subprocess with a clean environment, as a user would,
so nothing here touches this process's Ray state (or conftest's cluster).
The tests run in file order: the last one stops the head and checks that
every process it recorded is gone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from local_head import BIN, free_ports, http_status, proc_start, running_head

pytestmark = [pytest.mark.ray, pytest.mark.slow]


@pytest.fixture(scope="module")
def head():
    with running_head("rqlc-", num_cpus=1, store_mb=100, start_timeout=90) as h:
        yield h


def test_status_says_up(head):
    out = head.script("status")
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout
    assert "up" in text.splitlines()[0]
    assert f"127.0.0.1:{head.port}" in text
    assert head.dashboard in text
    token_file = head.state / "auth_token"
    assert str(token_file) in text
    assert "HTTP 200" in text  # the Jobs API answered with the token
    # start returns only once the head's job agent answers too (probed the moment start returned): before
    # that the head refuses submissions.
    assert head.agent_code_at_start in (200, 401, 403, 404), head.agent_code_at_start
    # The token is private to its owner and never printed.
    assert token_file.stat().st_mode & 0o077 == 0
    token = token_file.read_text().strip()
    assert len(token) == 64
    assert token not in text and token not in head.start_output
    # start prints the exports a client needs.
    for name in ("RAY_ADDRESS=127.0.0.1:", "RAY_AUTH_MODE=token", f"RAY_AUTH_TOKEN_PATH={token_file}"):
        assert name in head.start_output
    # The recorded processes are the head's: ray start itself, the GCS and the raylet among them.
    assert len(head.pids) >= 3
    comms = {Path(f"/proc/{pid}/comm").read_text().strip() for pid, _ in head.pids if proc_start(pid)}
    assert {"gcs_server", "raylet"} <= comms


CLIENT = textwrap.dedent(
    """
    import json, sys, time
    from ray.job_submission import JobSubmissionClient, JobStatus
    t0 = time.monotonic()
    try:
        client = JobSubmissionClient(sys.argv[1])
        jobs = client.list_jobs()
    except Exception as exc:
        print(json.dumps({"error": type(exc).__name__, "message": str(exc)[:500], "seconds": time.monotonic() - t0}))
        sys.exit(0)
    result = {"jobs": len(jobs), "seconds": time.monotonic() - t0}
    if len(sys.argv) > 2:  # and run a driver on the cluster
        job = client.submit_job(entrypoint=sys.argv[2])
        deadline = time.monotonic() + 40
        while client.get_job_status(job) not in {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.STOPPED}:
            if time.monotonic() > deadline:
                break
            time.sleep(0.5)
        result.update(status=str(client.get_job_status(job).value), logs=client.get_job_logs(job))
    print(json.dumps(result))
    """
)


def _client(env: dict[str, str], *args: str, timeout: float = 60) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CLIENT, *args], check=False, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_jobs_api_with_the_token_and_a_job_runs(head):
    env = head.client_env()
    assert env["RAY_AUTH_MODE"] == "token"
    assert Path(env["RAY_AUTH_TOKEN_PATH"]) == head.state / "auth_token"
    # A driver submitted as a job joins the head (over loopback, with the token) and sees its CPU.
    probe = "python -c \"import ray; ray.init(); print('CPUS', ray.cluster_resources().get('CPU'))\""
    result = _client(env, head.dashboard, probe)
    assert "error" not in result, result
    assert result["jobs"] >= 0
    assert result["status"] == "SUCCEEDED", result
    assert "CPUS 1.0" in result["logs"]


def _roilqr(env: dict[str, str], *args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / "roilqr"), *args], check=False, env=env, capture_output=True, text=True, timeout=timeout
    )


def test_submit_burgers_job_end_to_end(head, tmp_path):
    """`roilqr submit --wait` runs burgers on the head (token auth on), then status/logs; summary.json comes back."""
    env = head.client_env()
    out_dir = tmp_path / "job-run"
    done = _roilqr(env, "submit", "burgers", "--address", head.dashboard, "--wait", "--output", str(out_dir))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    job_id = done.stdout.splitlines()[0].strip()
    assert job_id and " " not in job_id
    assert "SUCCEEDED" in done.stderr
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["problem"] == "burgers"
    assert summary["run"]["backend"] == "ray" and summary["run"]["address"] == "auto"
    assert summary["final_cost"] < summary["initial_cost"]
    assert summary["stop_reason"] == "converged"
    status = _roilqr(env, "status", job_id, "--address", head.dashboard, timeout=60)
    assert status.returncode == 0 and "SUCCEEDED" in status.stdout, status.stdout + status.stderr
    logs = _roilqr(env, "logs", job_id, "--address", head.dashboard, timeout=60)
    assert logs.returncode == 0 and "converged" in logs.stdout, logs.stdout[-2000:] + logs.stderr


@pytest.mark.ray
@pytest.mark.slow
def test_submit_to_a_store_then_fetch(head, s3_env, tmp_path):
    """`roilqr submit burgers --output s3://...` on the head, `status` names the URI, `fetch JOB` copies it down:
    the summary.json of a local run with the same seed (wall times and the run info excluded)."""
    env = head.client_env()  # carries the AWS_* variables of s3_env; the head itself has no credentials
    done = _roilqr(
        env, "submit", "burgers", "--address", head.dashboard, "--wait", "--send-credentials", "--output", s3_env.uri
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    job_id = done.stdout.splitlines()[0].strip()
    status = _roilqr(env, "status", job_id, "--address", head.dashboard, timeout=60)
    assert status.returncode == 0 and f"output: {s3_env.uri}" in status.stdout, status.stdout + status.stderr
    assert s3_env.server.secret_key not in status.stdout + status.stderr + done.stdout + done.stderr
    dest = tmp_path / "fetched"
    fetched = _roilqr(env, "fetch", job_id, str(dest), "--address", head.dashboard, timeout=60)
    assert fetched.returncode == 0, fetched.stderr
    local = _roilqr(
        env, "run", "burgers", "--backend", "serial", "--quiet", "--output", str(tmp_path / "local"), timeout=180
    )
    assert local.returncode == 0, local.stderr
    volatile = ("seconds", "seconds_by_phase", "run")  # wall times, and the run info (backend, address, workers)

    def stable(path: Path) -> dict:
        doc = json.loads(path.read_text())
        doc = {k: v for k, v in doc.items() if k not in volatile}
        # per record: wall times, and what only a pool has (its live workers, per-phase units and utilisation)
        doc["records"] = [
            {k: v for k, v in r.items() if k not in ("seconds", "simulator_seconds", "workers", "pool")}
            for r in doc["records"]
        ]
        return doc

    remote, here = stable(dest / "summary.json"), stable(tmp_path / "local" / "summary.json")
    assert remote == here
    assert json.loads((dest / "summary.json").read_text())["run"]["address"] == "auto"  # it really ran on the head
    assert {"checkpoint.json", "iterations.parquet", "trajectory.parquet", "policy.npz"} <= {
        p.name for p in dest.iterdir()
    }


SUBMIT = textwrap.dedent(
    """
    import json, sys, time
    from ray.job_submission import JobSubmissionClient, JobStatus
    client = JobSubmissionClient(sys.argv[1])
    job = client.submit_job(entrypoint=sys.argv[2], runtime_env=json.loads(sys.argv[3]))
    deadline = time.monotonic() + 240
    while client.get_job_status(job) not in {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.STOPPED}:
        if time.monotonic() > deadline:
            break
        time.sleep(0.5)
    print(json.dumps({"status": str(client.get_job_status(job).value), "logs": client.get_job_logs(job)[-3000:]}))
    """
)


def _job(env: dict[str, str], dashboard: str, entrypoint: str, runtime_env: dict) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", SUBMIT, dashboard, entrypoint, json.dumps(runtime_env)],
        check=False,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("kill", ["checkpoint.json@3", "iterations.parquet"], ids=["between", "after-last"])
def test_a_killed_job_resumed_ends_where_the_uninterrupted_run_ends(head, tmp_path, kill):
    """The job `roilqr submit` sends, SIGKILLed by its own driver at a file event (ROILQR_TEST_KILL_BEFORE in its
    runtime_env: between iterations, or after the last iteration's checkpoint), then `roilqr run --resume` as a
    second job: the final cost, records and stop reason of an uninterrupted local serial run, bit for bit."""
    from driver import remote
    from driver.cli import build_parser

    env = head.client_env()
    small = ["--set", "n_nodes=20", "--set", "T=8", "--quiet"]
    local = _roilqr(env, "run", "burgers", *small, "--backend", "serial", "--output", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    out_dir = tmp_path / "job-run"
    args = build_parser().parse_args(["submit", "burgers", *small, "--output", str(out_dir)])
    runtime_env = remote.runtime_env(args)
    runtime_env["env_vars"]["ROILQR_TEST_KILL_BEFORE"] = kill
    killed = _job(env, head.dashboard, remote.entrypoint(args), runtime_env)
    assert killed["status"] == "FAILED", killed
    assert (out_dir / "checkpoint.json").exists() and not (out_dir / "summary.json").exists()
    resumed = _job(
        env, head.dashboard, f"roilqr run --resume {out_dir} --address auto --quiet", remote.runtime_env(args)
    )
    assert resumed["status"] == "SUCCEEDED", resumed
    a = json.loads((tmp_path / "local" / "summary.json").read_text())
    b = json.loads((out_dir / "summary.json").read_text())
    assert b["run"]["resumed"] is True
    assert float(b["final_cost"]).hex() == float(a["final_cost"]).hex()
    assert [float(r["cost"]).hex() for r in b["records"]] == [float(r["cost"]).hex() for r in a["records"]]
    assert (b["stop_reason"], b["iterations"]) == (a["stop_reason"], a["iterations"])


def test_submit_with_a_wrong_token_is_one_clear_line(head):
    env = dict(head.client_env(), RAY_AUTH_TOKEN="0" * 64)
    t0 = time.monotonic()
    out = _roilqr(env, "submit", "burgers", "--address", head.dashboard, timeout=60)
    assert out.returncode == 1
    assert time.monotonic() - t0 < 30
    err = out.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("roilqr: error: authentication") and "token" in err[0].lower(), (
        out.stderr
    )


def test_submit_to_a_closed_port_is_one_clear_line(head):
    env = head.client_env()
    (port,) = free_ports(1)
    out = _roilqr(env, "status", "raysubmit_x", "--address", f"http://127.0.0.1:{port}", timeout=60)
    assert out.returncode == 1
    assert out.stderr.strip().startswith("roilqr: error: cannot reach the Ray dashboard"), out.stderr


def _session(sid: int) -> list[int]:
    """Live processes of session sid: the head and everything it started since (workers included)."""
    members = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[3] == str(sid) and fields[0] not in ("Z", "X"):
                members.append(int(entry.name))
    return members


def test_servers_listen_on_loopback_only(head):
    """After a job ran, so the workers' servers are checked too."""
    leader = int((head.state / "head.pid").read_text().split()[0])
    inodes = set()
    for pid in _session(leader):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    listening = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for row in Path(table).read_text().splitlines()[1:]:
            cols = row.split()
            if cols[3] == "0A" and cols[9] in inodes:  # LISTEN, one of ours
                listening.append(cols[1].split(":")[0])
    assert listening, "the head listens on no TCP port?"
    loopback_v6 = {"00000000000000000000000001000000"}  # ::1

    def is_loopback(hex_addr: str) -> bool:
        if len(hex_addr) == 8:  # IPv4, little-endian: 127.x.x.x ends in 7F
            return hex_addr.endswith("7F")
        return hex_addr in loopback_v6 or (hex_addr.startswith("0000000000000000FFFF0000") and hex_addr.endswith("7F"))

    assert all(is_loopback(a) for a in listening), f"non-loopback listeners: {listening}"


def test_wrong_or_missing_token_is_refused_quickly(head):
    # RAY_AUTH_TOKEN wins over RAY_AUTH_TOKEN_PATH, so the right file stays in place.
    env = head.client_env()
    wrong = dict(env, RAY_AUTH_TOKEN="0" * 64)
    t0 = time.monotonic()
    result = _client(wrong, head.dashboard, timeout=30)
    assert result.get("error") == "AuthenticationError", result
    assert "invalid" in result["message"].lower()
    assert time.monotonic() - t0 < 20

    # The raw HTTP API: 401 without a token, 403 with a wrong one, 200 with the right one.
    def get(headers: dict[str, str]) -> int | None:
        return http_status(f"{head.dashboard}/api/jobs/", headers, timeout=10)

    token = (head.state / "auth_token").read_text().strip()
    assert get({}) == 401
    assert get({"Authorization": "Bearer " + "0" * 64}) == 403
    assert get({"Authorization": f"Bearer {token}"}) == 200


def test_start_again_is_a_no_op(head):
    out = head.script("start")
    assert out.returncode == 0, out.stderr
    assert "already up" in out.stdout
    leader = int((head.state / "head.pid").read_text().split()[0])
    assert leader in {pid for pid, _ in head.pids}


def test_stop_terminates_every_recorded_process(head):
    pids = head.recorded_pids()
    leader, leader_start = (head.state / "head.pid").read_text().split()
    assert proc_start(int(leader)) == leader_start, "the head died before stop"
    out = head.script("stop", timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "stopped" in out.stdout
    deadline = time.monotonic() + 10  # zombies get reaped by init; they are dead already
    while time.monotonic() < deadline and any(proc_start(pid) == start for pid, start in pids):
        time.sleep(0.2)
    left = [pid for pid, start in pids if proc_start(pid) == start]
    assert not left, f"still running after stop: {left}"
    status = head.script("status")
    assert status.returncode == 3, status.stdout
    assert "down" in status.stdout
    assert head.script("stop").returncode == 0  # idempotent
