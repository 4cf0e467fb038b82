"""A Ray head started by deploy/local-cluster.sh on free ports in a private state dir, for the cluster tests.

Shared by test_local_cluster.py (one head per module) and test_shared_cluster.py;
everything runs in subprocesses with a clean environment, as a user's shell would.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import urllib.error
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "deploy" / "local-cluster.sh"
BIN = Path(sys.executable).parent  # the environment's `ray`, `python`, `roilqr`


def free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def clean_env(home: Path) -> dict[str, str]:
    """This process's environment without any Ray settings, HOME in a temp dir (no ~/.ray/auth_token)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "ROILQR_"))}
    env["HOME"] = str(home)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    return env


def proc_start(pid: int) -> str | None:
    """Start time of a live (non-zombie) process, None if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    return None if fields[0] in ("Z", "X") else fields[19]


class Head:
    def __init__(self, base: Path):
        self.base = base
        self.state = base / "state"
        self.home = base / "home"
        self.home.mkdir()
        self.port, self.dashboard_port, self.client_port, self.agent_port = free_ports(4)
        self.dashboard = f"http://127.0.0.1:{self.dashboard_port}"
        self.env = clean_env(self.home)
        self.env.update(
            ROILQR_CLUSTER_DIR=str(self.state),
            ROILQR_RAY=str(BIN / "ray"),
            ROILQR_RAY_PORT=str(self.port),
            ROILQR_DASHBOARD_PORT=str(self.dashboard_port),
            ROILQR_CLIENT_SERVER_PORT=str(self.client_port),
            ROILQR_AGENT_PORT=str(self.agent_port),
            ROILQR_STOP_GRACE="10",
            ROILQR_START_TIMEOUT="60",
        )

    def script(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["bash", str(SCRIPT), *args],
            check=False,
            env=self.env,
            cwd=self.base,
            capture_output=True,
            text=True,
            timeout=timeout,
        )

    def client_env(self) -> dict[str, str]:
        """The client environment exactly as `local-cluster.sh env` prints it."""
        out = self.script("env")
        assert out.returncode == 0, out.stderr
        env = clean_env(self.home)
        for line in out.stdout.splitlines():
            if line.startswith("export "):
                key, _, value = line[len("export ") :].partition("=")
                env[key] = value
        return env

    def recorded_pids(self) -> list[tuple[int, str]]:
        rows = (self.state / "head.pids").read_text().split("\n")
        return [(int(r.split()[0]), r.split()[1]) for r in rows if r.strip()]


def http_status(url: str, headers: dict[str, str] | None = None, timeout: float = 5) -> int | None:
    """The HTTP status a GET of ``url`` answers (an error status too), None if nothing answers."""
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=timeout) as r:
            return r.status
    except urllib.error.HTTPError as answer:
        return answer.code
    except OSError:
        return None


@contextlib.contextmanager
def running_head(prefix: str, num_cpus: int, store_mb: int, start_timeout: float):
    """A head started by the script on free ports in a private state dir, stopped (and checked) at the end."""
    base = Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))  # short: Ray's unix socket paths < 107 chars
    h = Head(base)
    try:
        started = h.script(
            "start",
            "--num-cpus",
            str(num_cpus),
            "--object-store-memory",
            str(store_mb * 1024 * 1024),
            timeout=start_timeout,
        )
        assert started.returncode == 0, f"start failed:\n{started.stdout}\n{started.stderr}"
        h.start_output = started.stdout + started.stderr
        # The head's job agent, at once, before any test has waited (401 without the token).
        h.agent_code_at_start = http_status(f"http://127.0.0.1:{h.agent_port}/api/job_agent/jobs/probe/logs")
        h.pids = h.recorded_pids()
        yield h
    finally:
        stopped = h.script("stop", timeout=60)
        # Belt and braces: whatever the script left, by recorded PID (checked against its start time).
        for pid, start in getattr(h, "pids", []):
            if proc_start(pid) == start:
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(base, ignore_errors=True)
        assert stopped.returncode == 0, stopped.stderr
