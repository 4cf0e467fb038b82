"""The memory budget: too-large problems are refused up front, in one line; the estimate covers a real solve's peak."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from roilqr_dist import SerialBackend, ram, resolve, solve
from roilqr_dist.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]

TOO_LARGE = [
    ("allen_cahn", ["N=20000"]),  # 2-D, 4e8 states (unchecked: a 32.8 GiB MemoryError)
    ("allen_cahn", ["N=100000"]),  # 2-D, 1e10 states (149 GiB)
    ("cahn_hilliard", ["dim=3", "N=1000"]),  # 3-D, 1e9 states
    ("examples.heat_plate:HeatPlate", ["N=100000"]),  # a user model that declares state_size()
]


def cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0", **(env or {}))
    return subprocess.run(
        [sys.executable, "-m", "driver", *args],
        cwd=ROOT,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.parametrize("problem, sets", TOO_LARGE, ids=[f"{p}-{'-'.join(s)}" for p, s in TOO_LARGE])
def test_cli_refuses_too_large_problem_in_one_line(problem, sets, tmp_path):
    args = ["run", problem, "--backend", "serial", "--output", str(tmp_path / "out")]
    for s in sets:
        args += ["--set", s]
    proc = cli(*args)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert line.startswith("roilqr: error: ") and "GB peak" in line and "memory budget" in line and "n_x = " in line
    assert "Traceback" not in proc.stderr and not (tmp_path / "out").exists()


@pytest.mark.parametrize("problem, sets", TOO_LARGE, ids=[f"{p}-{'-'.join(s)}" for p, s in TOO_LARGE])
def test_refusal_is_fast_and_allocates_nothing_large(problem, sets):
    overrides = {k: int(v) for k, v in (s.split("=") for s in sets)}
    cwd = os.getcwd()
    os.chdir(ROOT)  # the user model is imported from the current directory, as the CLI does
    try:
        tracemalloc.start()
        started = time.perf_counter()
        with pytest.raises(ConfigError, match="memory budget"):
            resolve(problem, overrides)
        elapsed = time.perf_counter() - started
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        os.chdir(cwd)
    assert elapsed < 1.0
    assert peak < 20e6  # bytes: nothing of the problem's size was allocated


def test_budget_env_var_overrides_and_is_validated(monkeypatch):
    monkeypatch.setenv(ram.ENV, "0.001")  # 1 MB: even the default burgers (~0.1 MB of states) needs more
    with pytest.raises(ConfigError, match=ram.ENV):
        resolve("allen_cahn", {})
    monkeypatch.setenv(ram.ENV, "50")
    assert resolve("allen_cahn", {"N": 20000 // 10}).problem_config.N == 2000  # 4e6 states: ~17 GB estimated, under 50
    monkeypatch.setenv(ram.ENV, "lots")
    with pytest.raises(ConfigError, match=f"{ram.ENV} must be a number"):
        resolve("burgers", {})


def test_large_demonstration_problems_fit_this_budget():
    for problem, overrides in (
        ("allen_cahn", {"N": 512}),
        ("allen_cahn", {"dim": 3, "N": 64}),
        ("cahn_hilliard", {"dim": 3, "N": 64}),
    ):
        run = resolve(problem, overrides)
        est = ram.check(problem, run.problem_config, run.solver)
        assert est is not None and est.total < 4e9  # 262 144 states: about 1-2 GB


def test_full_order_at_a_large_grid_is_refused():
    with pytest.raises(ConfigError, match="identification and gains"):  # 65 536^2 Riccati matrices
        resolve("allen_cahn", {"N": 256, "basis": "identity"})


def test_worker_share_is_smaller_than_the_driver_estimate():
    solver = dataclasses.replace(resolve("allen_cahn", {"N": 256}).solver, basis="identity")
    driver = ram.estimate(256 * 256, 4, 10, solver, "driver")
    worker = ram.estimate(256 * 256, 4, 10, solver, "worker")
    assert worker.total < driver.total
    assert "identification and gains" in driver.parts and "identification and gains" not in worker.parts


def test_estimate_bounds_the_measured_peak_of_a_solve():
    """tracemalloc sees every numpy array the loop allocates; the estimate must cover their peak, without being
    absurd."""
    run = resolve("allen_cahn", {"N": 96, "max_iter": 2})
    prob = run.build_problem()
    est = ram.estimate(prob.n_x, prob.n_u, prob.horizon, run.solver, threads=1)
    prob.step(
        np.repeat(prob.x0[None], 2, axis=0), np.zeros((2, 4))
    )  # compile (or load) the kernels outside the measurement
    tracemalloc.start()
    try:
        with SerialBackend(prob) as backend:
            solve(prob, run.solver, backend)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak <= est.total, f"measured {peak / 1e6:.1f} MB > estimate {est.total / 1e6:.1f} MB"
    assert est.total <= 4 * peak, f"estimate {est.total / 1e6:.1f} MB is over 4x the measured {peak / 1e6:.1f} MB"


def test_the_old_module_name_is_the_same_module():
    """``roilqr_dist.memory`` (the name before ``ram``) is an alias: the same module object, so patches reach both."""
    import importlib

    assert importlib.import_module("roilqr_dist.memory") is ram


def test_the_adaptations_budget_is_stable_the_checks_is_what_is_available(monkeypatch):
    """The ladder's limits decide the iterates, so their budget is of physical memory (or ROILQR_MEMORY_BUDGET_GB),
    never of what happens to be free: a resumed or pooled run must take the serial one's path."""
    monkeypatch.delenv(ram.ENV, raising=False)
    physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    assert ram.budget_bytes(stable=True)[0] == ram.BUDGET_FRACTION * physical
    assert ram.budget_bytes()[0] <= ram.BUDGET_FRACTION * physical  # MemAvailable, at most the physical memory
    hog = np.ones(1 << 27)  # 1 GB touched: what is available falls, the stable budget does not
    try:
        assert ram.budget_bytes(stable=True)[0] == ram.BUDGET_FRACTION * physical
    finally:
        del hog
    monkeypatch.setenv(ram.ENV, "2.5")
    assert ram.budget_bytes(stable=True)[0] == ram.budget_bytes()[0] == 2.5e9
