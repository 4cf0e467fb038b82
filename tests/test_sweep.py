"""Sweeps without a multi-node cluster: bad grids, a small serial sweep, a killed sweep resumed.

Every solve of a sweep is checked against the same solve run alone
(``driver.api.run``, serial backend) bit for bit: ``float.hex`` of the final
cost and the controls array.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from driver import cli
from driver.api import load, run
from driver.sweep import sweep
from driver.sweep_grid import parse_grid, parse_seeds

FIELDS = {"n_nodes": 20, "T": 8, "max_iter": 3}
SETS = [f"--set={k}={v}" for k, v in FIELDS.items()]


def solo(fields: dict, seed: int):
    return run("burgers", set=fields, seed=seed, backend="serial", progress=False)


# ---- bad grids: one line, exit 2, nothing written ------------------------------------------------

BAD = {
    "unknown key": (["--grid", "viscosity=0.01,0.02"], "unknown key 'viscosity'"),
    "empty list": (["--grid", "nu="], "--grid nu: empty value"),
    "empty entry": (["--grid", "nu=0.01,,0.02"], "--grid nu: empty value"),
    "unparsable value": (["--grid", "nu=0.01,abc"], "nu must be a number, got 'abc'"),
    "broken TOML": (["--grid", "u_min=[0.1,"], "cannot parse '[0.1,' as a TOML value"),
    "reversed seed range": (["--seeds", "5-2"], "seeds: range '5-2' ends before it starts"),
    "seed not a number": (["--seeds", "0-x"], "seeds: '0-x' is not a seed"),
    "seed as a grid key": (["--grid", "seed=1,2"], "seed is not a grid key"),
    "grid and set clash": (["--grid", "T=8,9"], "T is both a grid key and a --set field"),
    "value out of range": (["--grid", "nu=0.01,-1"], "grid nu=-1: nu must be"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_grid_is_one_line_exit_2_and_nothing_written(case, tmp_path, capsys):
    args, message = BAD[case]
    out = tmp_path / "sweep"
    rc = cli.main(["sweep", "burgers", *SETS, "--backend", "serial", "--output", str(out), *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("roilqr: error: ") and message in err, err
    assert "Traceback" not in err and not out.exists()


def test_resume_refuses_new_solves_and_a_directory_that_is_no_sweep(tmp_path, capsys):
    assert cli.main(["sweep", "--resume", str(tmp_path), "--grid", "nu=0.1"]) == 2
    assert "drop --grid" in capsys.readouterr().err
    assert cli.main(["sweep", "--resume", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "has no sweep.json" in err
    assert list(tmp_path.iterdir()) == []


def test_api_refuses_an_empty_value_list_before_writing(tmp_path):
    from roilqr_dist.errors import ConfigError

    with pytest.raises(ConfigError, match="grid: nu has an empty list of values"):
        sweep("burgers", grid={"nu": []}, set=FIELDS, backend="serial", output=tmp_path / "s")
    assert not (tmp_path / "s").exists()


def test_seed_lists_and_ranges_parse_inclusively():
    assert parse_seeds("0-3") == (0, 1, 2, 3)
    assert parse_seeds("0,3,7") == (0, 3, 7)
    assert parse_seeds("0-2,10") == (0, 1, 2, 10)
    assert parse_seeds(range(2)) == (0, 1) and parse_seeds(5) == (5,)
    for bad in ("3,3", "-1", "", [1, -2], [True]):
        with pytest.raises(ValueError):
            parse_seeds(bad)


def test_grid_values_parse_as_toml_and_lists_keep_their_commas():
    grid = parse_grid(["N=32,64", "goal=bands,checkerboard", "u_min=[0.0, 1.0],-1.5", "adapt=true,false"])
    assert grid == {
        "N": [32, 64],
        "goal": ["bands", "checkerboard"],
        "u_min": [[0.0, 1.0], -1.5],
        "adapt": [True, False],
    }


# ---- a small sweep (the smoke test) ---------------------------------------------------------------


def test_small_serial_sweep_equals_its_solo_runs_and_writes_the_table(tmp_path, capsys):
    import pyarrow.parquet as pq

    out = tmp_path / "sweep"
    result = sweep("burgers", grid={"nu": [0.01, 0.02]}, seeds="0,3", set=FIELDS, backend="serial", output=out)
    lines = [line for line in capsys.readouterr().out.splitlines() if " sweep " in line]
    assert len(lines) == 4 and all("ETA" in line for line in lines) and " sweep 4/4 " in lines[-1]
    assert [(r["point"]["nu"], r["seed"]) for r in result.rows] == [(0.01, 0), (0.01, 3), (0.02, 0), (0.02, 3)]
    table = pq.read_table(out / "sweep.parquet")
    for row, cost in zip(result.rows, table.column("final_cost").to_pylist(), strict=True):
        ref = solo({**FIELDS, "nu": row["point"]["nu"]}, row["seed"])
        got = load(row["output"])
        assert float.hex(cost) == float.hex(ref.final_cost) == float.hex(got.final_cost)
        assert np.array_equal(got.controls, ref.controls)
        assert row["simulations"] == sum(ref.simulations.values()) and row["iterations"] == ref.iterations
        assert Path(row["output"]).parent == out and Path(row["output"]).name.endswith(f"seed={row['seed']}")
    assert table.column("nu").to_pylist() == [0.01, 0.01, 0.02, 0.02]
    assert all(
        s <= f
        for s, f in zip(table.column("started_at").to_pylist(), table.column("finished_at").to_pylist(), strict=True)
    )
    info = json.loads((out / "sweep.json").read_text())
    assert info["solves"] == 4 and info["complete"] and info["seeds"] == [0, 3] and info["grid"] == {"nu": [0.01, 0.02]}
    assert (out / "sweep_convergence.png").stat().st_size > 0 and (out / "sweep_costs.png").stat().st_size > 0


def test_a_sweep_without_output_keeps_its_runs_in_memory_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = sweep("burgers", seeds="1", set=FIELDS, backend="serial", progress=False)
    assert result.output is None and list(tmp_path.iterdir()) == []
    (one,) = result.runs
    assert float.hex(one.final_cost) == float.hex(solo(FIELDS, 1).final_cost)


# ---- a killed sweep, resumed ---------------------------------------------------------------------


def _processes_with(marker: bytes) -> list[int]:
    """PIDs whose environment holds ``marker`` (the sweep's own RAY_TMPDIR: its raylet, GCS and workers)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if marker in Path(f"/proc/{entry}/environ").read_bytes().split(b"\0"):
                    pids.append(int(entry))
            except OSError:
                continue
    return pids


def _stopped(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "T"
    except (OSError, IndexError):
        return False


@pytest.mark.ray
@pytest.mark.slow
def test_a_killed_sweep_resumes_skipping_finished_solves_and_continuing_partial_ones(tmp_path):
    """`roilqr sweep` (embedded Ray, 2 solves at once) gets SIGKILL once a short solve has finished and a long one
    has a checkpoint and is held stopped in its worker; when Ray has cleaned up after it, `roilqr sweep --resume DIR`
    finishes the sweep."""
    from driver.formats import CHECKPOINT_FILE, SUMMARY_FILE
    from driver.runstore import STOP_BEFORE_ENV

    out = tmp_path / "sweep"
    exe = str(Path(sys.executable).with_name("roilqr"))
    fields = {**FIELDS, "tol": 0.0}
    fields.pop("max_iter")
    sets = [f"--set={k}={v}" for k, v in fields.items()]
    args = ["sweep", "burgers", *sets, "--grid", "max_iter=2,30", "--seeds", "0-1"]
    with tempfile.TemporaryDirectory(prefix="rqk-", dir="/tmp") as ray_tmp:
        env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_TMPDIR": ray_tmp}
        # The long seed-0 solve's worker stops itself (SIGSTOP) before its third checkpoint: it is partial when the
        # sweep is killed however fast the machine (the resumed sweep runs without the hook).
        stop = {STOP_BEFORE_ENV: f"*max_iter=30-seed=0/{CHECKPOINT_FILE}@3"}
        cmd = [exe, *args, "--workers-per-run", "0", "--num-cpus", "2", "--output", str(out)]
        proc = subprocess.Popen(
            cmd, env={**env, **stop}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
        )
        long_solve = out / "002-max_iter=30-seed=0" / CHECKPOINT_FILE
        marker = f"RAY_TMPDIR={ray_tmp}".encode()
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            rows = list((out / "rows").glob("*.json")) if (out / "rows").exists() else []
            if rows and long_solve.exists() and any(_stopped(pid) for pid in _processes_with(marker)):
                os.killpg(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.02)
        proc.wait(timeout=60)
        assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stderr.read().decode()[-3000:])
        for pid in _processes_with(marker):  # the worker the hook stopped: a stopped process sees no SIGTERM
            if _stopped(pid):
                os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 60  # Ray stops the dead driver's cluster and tasks (fate sharing)
        while _processes_with(marker) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _processes_with(marker), "processes of the killed sweep are still running"
        assert not (out / "sweep.parquet").exists()
        finished = {p.stem for p in (out / "rows").glob("*.json")}
        stamps = {name: (out / name / SUMMARY_FILE).stat().st_mtime_ns for name in finished}
        partial = {d.name for d in out.glob("0*") if (d / CHECKPOINT_FILE).exists() and not (d / SUMMARY_FILE).exists()}
        assert finished and partial, (finished, partial)
        resumed = subprocess.run(
            [exe, "sweep", "--resume", str(out), "--num-cpus", "2"],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"({len(finished)} already done)" in resumed.stdout
    for name, stamp in stamps.items():  # finished solves were not run again
        assert (out / name / SUMMARY_FILE).stat().st_mtime_ns == stamp
    for name in partial:  # partial ones continued their checkpoint
        assert json.loads((out / name / SUMMARY_FILE).read_text())["run"]["resumed"] is True
    info = json.loads((out / "sweep.json").read_text())
    assert info["complete"] and info["skipped_as_finished"] == len(finished)
    import pyarrow.parquet as pq

    rows = pq.read_table(out / "sweep.parquet").to_pylist()
    assert [(r["max_iter"], r["seed"]) for r in rows] == [(2, 0), (2, 1), (30, 0), (30, 1)]
    for row in rows:
        ref = solo({**fields, "max_iter": row["max_iter"]}, row["seed"])
        assert float.hex(row["final_cost"]) == float.hex(ref.final_cost)
        assert np.array_equal(load(row["output"]).controls, ref.controls)
