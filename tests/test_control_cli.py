"""`roilqr control` on the command line: bad input is one line (exit 2, 1 for a failed plant) with nothing
written, and a run SIGKILLed just before a checkpoint write resumes to the uninterrupted run's bits."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from driver.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--set", "n_nodes=12", "--set", "T=6", "--backend", "serial", "--quiet"]
KILL = "ROILQR_TEST_KILL_BEFORE"


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--plant-set", "viscosity=0.06"], "unknown plant field 'viscosity'"),
        (["--plant-set", "n_nodes=10"], "(n_x, n_u) = (10, 2)"),
        (["--replan-every", "0"], "replan_every must be an integer >= 1"),
        (["--horizon", "0"], "horizon must be an integer >= 1"),
        (["--noise", "-0.1"], "noise must be a finite number >= 0"),
        (["--modes", "mpc", "closed"], "modes must be one of open_loop, feedback, mpc"),
        (["--steps", "9"], "steps needs horizon"),
        (["--estimate", "viscosity"], "estimate: unknown field 'viscosity' for burgers; real-valued fields: nu, dt"),
        (["--estimate", "T"], "estimate: field 'T' = 6; only a real-valued"),
        (["--estimate", "r"], "estimate: field 'r' does not change the model's step"),
        (["--estimate", "nu", "--modes", "feedback"], "estimate: only the mpc mode replans"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(extra, needle, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["control", "burgers", *SMALL, *extra, "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    "extra, needle",
    [(["--episodes", "5"], "--episodes"), (["--plant-set", "nu=0.06"], "--plant-set"), (["--no-offset"], "--offset")],
)
def test_resume_refuses_a_changed_setting_in_one_line(extra, needle, tmp_path, capsys):
    """--resume continues with the run's own settings: a flag that would change them is refused, nothing touched."""
    run_dir = tmp_path / "ctl"
    run_dir.mkdir()
    assert main(["control", "--resume", str(run_dir), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{needle} cannot be given with --resume" in err, err
    assert not any(run_dir.iterdir())


def test_a_control_run_of_an_earlier_version_is_refused_on_resume(tmp_path, capsys):
    """Settings without this version's format (replans then climbed the basis ladder): one line, exit 2."""
    old = tmp_path / "old"
    old.mkdir()
    (old / "control-settings.json").write_text(json.dumps({"source": "burgers", "options": {"offset": True}}))
    before = sorted(p.name for p in old.iterdir())
    assert main(["control", "--resume", str(old)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "roilqr-control-settings/1" in err and "start it again" in err, err
    assert sorted(p.name for p in old.iterdir()) == before


@pytest.mark.slow
@pytest.mark.parametrize("how, needle", [("raise", "the rig tripped"), ("nonfinite", "non-finite")])
def test_a_failing_plant_is_one_line_exit_1(how, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    out = tmp_path / "out"
    argv = ["control", "burgers", *SMALL, "--plant", "control_plants:FailingBurgers", "--plant-set", f"how={how}"]
    assert main([*argv, "--plant-set", "n_nodes=12", "--output", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "open_loop mode of episode 0" in err, err
    assert not out.exists()


def _control(*args: str, kill: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != KILL}
    env.update(PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    if kill:
        env[KILL] = kill
    return subprocess.run(
        [sys.executable, "-m", "driver", "control", *args],
        env=env, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("extra", [[], ["--estimate", "nu"]], ids=["offset", "estimate"])
def test_resume_after_sigkill_gives_the_same_bits(extra, tmp_path):
    """Killed just before its 4th checkpoint (episode 1's second replan), resumed: the same costs and rows."""
    args = [
        "burgers", *SMALL, "--plant-set", "nu=0.06", "--noise", "0.01", "--episodes", "2",
        "--replan-every", "2", "--replan-iterations", "2", *extra,
    ]  # fmt: skip
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert _control(*args, "--output", str(whole)).returncode == 0
    proc = _control(*args, "--output", str(killed), kill="control-checkpoint.npz@4")
    assert proc.returncode == -9, proc.stderr
    assert not (killed / "control.json").exists() and (killed / "control-checkpoint.npz").exists()
    proc = _control("--resume", str(killed), "--quiet")
    assert proc.returncode == 0, proc.stderr
    a, b = (json.loads((d / "control.json").read_text()) for d in (whole, killed))
    for mode in ("open_loop", "feedback", "mpc"):
        assert [c.hex() for c in a["modes"][mode]["costs"]] == [c.hex() for c in b["modes"][mode]["costs"]]
    drop = ["replan_seconds"]  # wall time
    ta, tb = (pq.read_table(d / "control.parquet").drop_columns(drop) for d in (whole, killed))
    assert ta.equals(tb)
    assert a["replans"]["count"] == b["replans"]["count"] == 2 * 2


@pytest.mark.slow
def test_no_offset_replans_the_model_alone(tmp_path):
    """--no-offset: the settings say so, no offset simulations; the replans differ from the offset-free ones."""
    runs = {}
    for name, extra in (("plain", ["--no-offset"]), ("offset", [])):
        out = tmp_path / name
        argv = ["control", "burgers", *SMALL, "--plant-set", "nu=0.06", "--modes", "mpc", "--output", str(out)]
        assert main([*argv, *extra]) == 0
        runs[name] = json.loads((out / "control.json").read_text())
    plain, offset = runs["plain"], runs["offset"]
    assert plain["settings"]["options"]["offset"] is False and offset["settings"]["options"]["offset"] is True
    assert plain["replans"]["offset_simulations"] == 0 and offset["replans"]["offset_simulations"] == 5
    assert plain["modes"]["mpc"]["costs"] != offset["modes"]["mpc"]["costs"]


def _tree(path: Path) -> dict[str, int]:
    return {str(p.relative_to(path)): p.stat().st_mtime_ns for p in path.rglob("*")} if path.exists() else {}


@pytest.mark.slow
def test_benchmark_quick_writes_only_its_out(tmp_path):
    """benchmarks/control.py --quick: every case and timing row, into --out, nothing into benchmarks/results/."""
    results = ROOT / "benchmarks" / "results"
    before = _tree(results)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "control.py"), "--quick", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=600, cwd=ROOT, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert _tree(results) == before
    data = json.loads((tmp_path / "control.json").read_text())
    assert set(data["problems"]) == {"burgers", "allen_cahn"}
    for problem in data["problems"].values():
        assert len(problem["cases"]) == 2  # one plant, noise 0 and small
        for case in problem["cases"]:
            assert all(case[m]["mean"] > 0 for m in ("open_loop", "feedback", "mpc_1", "mpc_2", "mpc_5"))
            assert case["mpc_1_offset"]["mean"] > 0 and case["mpc_1_no_offset"]["mean"] > 0
            assert case["plant_optimum"]["certified"] and len(case["estimate_final"]) == 2
            # no controller beats the plant's own optimum without noise (within the solver's tol 1e-4)
            if case["noise"] == 0:
                assert min(
                    case[m]["mean"] for m in ("open_loop", "feedback", "mpc_1", "mpc_1_offset", "mpc_1_no_offset")
                ) >= (case["plant_optimum"]["cost"] * (1 - 1e-4))
        assert problem["timing"][0]["backend"] == "serial" and problem["timing"][0]["replan_seconds"] > 0
    assert (tmp_path / "control.md").read_text().startswith("# Receding-horizon control")
