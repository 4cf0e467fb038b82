"""A run killed anywhere and resumed ends exactly where the uninterrupted run ends.

Each window is hit deterministically: the driver SIGKILLs itself just before it
writes a named file (``ROILQR_TEST_KILL_BEFORE``, read by driver.storage), then
``roilqr run --resume DIR`` continues.  Truth is the uninterrupted run of the
same command: final cost (``float.hex``), every record's cost, the stop reason,
and the arrays of policy.npz and trajectory.parquet, bit for bit.  (The simulation
counts may differ: a resumed run simulates its nominal once more to start.)
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ["burgers", "--set", "n_nodes=20", "--set", "T=8", "--quiet"]
SERIAL = ["--backend", "serial"]
RAY = ["--backend", "ray", "--num-cpus", "2", "--workers", "2"]
KILL = "ROILQR_TEST_KILL_BEFORE"

# window -> the write the driver is killed just before
WINDOWS = {
    "mid-checkpoint": "checkpoint.json@3",  # iteration 3's arrays are written, its manifest is not
    "before-array-file": "checkpoint-*.npz@2",
    "after-last-checkpoint": "iterations.parquet",  # every iteration done, no result written yet
    "during-results": "policy.npz",
    "during-plots": "*.png",
    "before-summary": "summary.json",
}


def _env(kill: str | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != KILL}
    env.update(PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    if kill:
        env[KILL] = kill
    return env


def roilqr(*args: str, kill: str | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """`roilqr ARGS` in its own session; whatever it started (an embedded Ray) is killed with it by group id."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "driver", *args],
        env=_env(kill),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        _kill_group(proc.pid)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)


def outcome(directory: Path) -> dict:
    """What must be identical between the uninterrupted and the resumed run."""
    summary = json.loads((directory / "summary.json").read_text())
    with np.load(directory / "policy.npz", allow_pickle=False) as policy:
        arrays = {f"policy.{k}": policy[k] for k in policy.files}
    trajectory = pq.read_table(directory / "trajectory.parquet")
    arrays["trajectory.cost_t"] = trajectory.column("cost_t").to_numpy()
    return {
        "final_cost": float(summary["final_cost"]).hex(),
        "initial_cost": float(summary["initial_cost"]).hex(),
        "costs": [float(r["cost"]).hex() for r in summary["records"]],
        "stop_reason": summary["stop_reason"],
        "iterations": summary["iterations"],
        "arrays": arrays,
    }


def assert_same(resumed: dict, straight: dict) -> None:
    for key in ("final_cost", "initial_cost", "costs", "stop_reason", "iterations"):
        assert resumed[key] == straight[key], key
    assert sorted(resumed["arrays"]) == sorted(straight["arrays"])
    for key, value in straight["arrays"].items():
        np.testing.assert_array_equal(resumed["arrays"][key], value, err_msg=key)


def checkpoint_files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("checkpoint"))


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("straight") / "run"
    done = roilqr("run", *PROBLEM, *SERIAL, "--output", str(out))
    assert done.returncode == 0, done.stderr
    result = outcome(out)
    assert result["stop_reason"] == "converged" and result["iterations"] >= 3  # every window exists
    return result


def kill_and_resume(tmp_path: Path, window: str, backend: list[str]) -> Path:
    out = tmp_path / "run"
    killed = roilqr("run", *PROBLEM, *backend, "--output", str(out), kill=WINDOWS[window])
    assert killed.returncode == -signal.SIGKILL, f"not killed at {WINDOWS[window]}: {killed.stderr[-2000:]}"
    assert not (out / "summary.json").exists()
    resumed = roilqr("run", "--resume", str(out), *backend)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert json.loads((out / "summary.json").read_text())["run"]["resumed"] is True
    return out


@pytest.mark.slow
@pytest.mark.parametrize("window", list(WINDOWS))
def test_serial_resume_ends_where_the_uninterrupted_run_ends(tmp_path, straight, window):
    out = kill_and_resume(tmp_path, window, SERIAL)
    assert_same(outcome(out), straight)
    manifest = json.loads((out / "checkpoint.json").read_text())
    referenced = {ref["$npz"] for ref in _refs(manifest["state"])}
    assert checkpoint_files(out) == sorted({"checkpoint.json", *referenced})  # no orphaned array file left


@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.parametrize("window", ["mid-checkpoint", "after-last-checkpoint", "during-results"])
def test_embedded_ray_resume_ends_where_the_serial_run_ends(tmp_path, straight, window):
    out = kill_and_resume(tmp_path, window, RAY)
    assert_same(outcome(out), straight)  # same seed, same bits: serial and the pool agree


def test_kill_before_the_first_checkpoint_leaves_a_one_line_message(tmp_path):
    out = tmp_path / "run"
    killed = roilqr("run", *PROBLEM, *SERIAL, "--output", str(out), kill="checkpoint.json")
    assert killed.returncode == -signal.SIGKILL
    assert out.is_dir() and not (out / "checkpoint.json").exists()
    resumed = roilqr("run", "--resume", str(out), *SERIAL)
    assert resumed.returncode == 2
    lines = resumed.stderr.strip().splitlines()
    assert len(lines) == 1, resumed.stderr
    assert f"{out} has no checkpoint.json: a run there stopped before its first iteration's checkpoint" in lines[0]
    assert f"roilqr run PROBLEM [--set ...] --output {out}" in lines[0]
    started = roilqr("run", *PROBLEM, *SERIAL, "--output", str(out))  # starting again there works
    assert started.returncode == 0, started.stderr


def _refs(value):
    if isinstance(value, dict):
        if "$npz" in value:
            yield value
        else:
            for v in value.values():
                yield from _refs(v)
    elif isinstance(value, list):
        for v in value:
            yield from _refs(v)
