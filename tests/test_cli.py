"""The `roilqr` CLI: one-line errors with exit 2, summary.json, and resume after a killed driver."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from driver import checkpoint
from driver.cli import main

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    return subprocess.run(
        [sys.executable, "-m", "driver", *argv], capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT
    )


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["run", "no_such_problem"], "unknown problem"),
        (["run", "allen_cahn", "--set", "N=-4"], "N must be"),
        (["run", "allen_cahn", "--set", "dt=0.9"], "stability limit"),
        (["run", "cahn_hilliard", "--set", "dt=0.05"], "stability limit"),
        (["run", "burgers", "--set", "nu=0.5"], "stability limit"),
        (["run", "burgers", "--set", "bogus=1"], "unknown key 'bogus'"),
        (["run", "burgers", "--set", "max_iter=abc"], "max_iter must be an integer"),
        (["run", "burgers", "--set", "energy=2"], "energy must be in (0, 1]"),
        (["run", "burgers", "--set", "noequals"], "--set takes key=value"),
        (["run", "burgers", "--workers", "0"], "--workers"),
        (["run", "burgers", "--config", "/nonexistent.toml"], "no such file"),
        (["run", "--resume", "/nonexistent-dir"], "no results directory '/nonexistent-dir'"),
        (["run", "burgers", "--output", str(ROOT / "pyproject.toml")], "cannot be used as a results directory"),
        (["run", "burgers", "--set", "init=/nonexistent/u.npy"], "cannot read control sequence"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, needle, capsys):
    with pytest.raises(SystemExit) as exit_info:
        code = main(argv + ["--backend", "serial", "--quiet"])
        raise SystemExit(code)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("roilqr: error:") and needle in err, err


def test_run_writes_summary(tmp_path):
    out = tmp_path / "run"
    code = main(
        [
            "run",
            "allen_cahn",
            "--set",
            "N=16",
            "--set",
            "max_iter=4",
            "--backend",
            "serial",
            "--quiet",
            "--output",
            str(out),
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["problem"] == "allen_cahn"
    assert summary["config"]["problem_config"]["N"] == 16
    assert summary["config"]["problem_config"]["r"] == pytest.approx(10 * (16 / 50) ** 2)
    assert summary["config"]["solver"]["max_iter"] == 4
    assert summary["iterations"] == len(summary["records"])
    assert 1 <= summary["iterations"] <= 4
    # max_iter = 4 stops it at exactly 4 iterations, and any other stop comes earlier or at 4 with its own reason
    assert summary["stop_reason"] in ("max_iter", "converged", "no admissible step", "regularisation exhausted")
    if summary["stop_reason"] == "max_iter":
        assert summary["iterations"] == 4
    if summary["iterations"] < 4:
        assert summary["stop_reason"] != "max_iter"
    assert summary["final_cost"] < summary["initial_cost"]
    assert summary["final_cost"] == summary["records"][-1]["cost"]
    costs = [r["cost"] for r in summary["records"]]
    assert all(b <= a for a, b in zip(costs, costs[1:], strict=False))
    assert set(summary["seconds_by_phase"]) >= {
        "forward",
        "rollouts",
        "identification",
        "backward",
        "line_search",
        "overhead",
    }
    assert summary["seconds"] > 0


def test_toml_config_and_set_precedence(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text("[problem]\nN = 12\ngoal = 'checkerboard'\n[solver]\nmax_iter = 2\nseed = 7\n")
    out = tmp_path / "run"
    code = main(
        [
            "run",
            "allen_cahn",
            "--config",
            str(cfg),
            "--set",
            "max_iter=3",
            "--seed",
            "9",
            "--backend",
            "serial",
            "--quiet",
            "--output",
            str(out),
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["problem_config"]["goal"] == "checkerboard"
    assert summary["config"]["problem_config"]["N"] == 12
    assert summary["config"]["solver"]["max_iter"] == 3
    assert summary["seed"] == 9


@pytest.mark.slow
def test_resume_after_killing_the_driver(tmp_path):
    """SIGKILL the driver mid-run, resume from its checkpoint: same result as an uninterrupted run."""
    args = ["allen_cahn", "--set", "N=48", "--set", "tol=0", "--set", "max_iter=12", "--backend", "serial", "--quiet"]
    full = run_cli("run", *args, "--output", str(tmp_path / "full"))
    assert full.returncode == 0, full.stderr
    killed_dir = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    proc = subprocess.Popen(
        [sys.executable, "-m", "driver", "run", *args, "--output", str(killed_dir)], env=env, cwd=ROOT
    )
    ckpt = killed_dir / "checkpoint.json"
    deadline = time.time() + 90
    try:
        while time.time() < deadline:
            if ckpt.exists() and json.loads(ckpt.read_text())["state"]["iteration"] >= 3:
                break
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert 3 <= checkpoint.load(killed_dir)[1].iteration < 12, "the driver was not killed mid-run"
    assert not (killed_dir / "summary.json").exists()
    resumed = run_cli("run", "--resume", str(killed_dir), "--backend", "serial", "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    a = json.loads((tmp_path / "full" / "summary.json").read_text())
    b = json.loads((killed_dir / "summary.json").read_text())
    assert b["run"]["resumed"] is True
    assert [r["cost"] for r in a["records"]] == [r["cost"] for r in b["records"]]
    assert a["final_cost"] == b["final_cost"] and a["initial_cost"] == b["initial_cost"]
    np.testing.assert_array_equal(
        checkpoint.load(tmp_path / "full")[1].controls, checkpoint.load(killed_dir)[1].controls
    )


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.ray
def test_default_backend_is_an_embedded_ray_cluster(tmp_path):
    """`roilqr run burgers` with no backend options: starts a local Ray cluster, solves on the pool, shuts it down."""
    out = tmp_path / "ray-run"
    small = ["--set", "n_nodes=20", "--set", "T=8", "--set", "max_iter=3"]  # the backend is what is tested
    done = run_cli("run", "burgers", *small, "--num-cpus", "2", "--quiet", "--output", str(out), timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["backend"] == "ray" and summary["run"]["address"] == "embedded"
    assert summary["run"]["workers"] == 2
    serial = run_cli("run", "burgers", *small, "--backend", "serial", "--quiet", "--output", str(tmp_path / "serial"))
    assert serial.returncode == 0, serial.stderr
    reference = json.loads((tmp_path / "serial" / "summary.json").read_text())
    assert [r["cost"] for r in summary["records"]] == [r["cost"] for r in reference["records"]]


def test_unreachable_cluster_is_one_line_and_leaves_no_directory(tmp_path):
    out = tmp_path / "never"
    done = run_cli(
        "run", "burgers", "--address", f"127.0.0.1:{_free_port()}", "--quiet", "--output", str(out), timeout=60
    )
    assert done.returncode == 1
    err = done.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("roilqr: error: cannot reach the Ray cluster"), done.stderr
    assert not out.exists()
