"""`roilqr evaluate`: keyed noise (same numbers for any chunking / worker count) and feedback beating open loop."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from driver.cli import main
from driver.formats import read_policy
from roilqr_dist.config import from_dict
from roilqr_dist.policy import evaluate_episodes


@pytest.fixture(scope="module")
def burgers_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "burgers"
    code = main(["run", "burgers", "--set", "max_iter=6", "--backend", "serial", "--quiet", "--output", str(out)])
    assert code == 0
    return out


def _problem_and_policy(directory):
    summary = json.loads((directory / "summary.json").read_text())
    return from_dict(summary["config"]).build_problem(), read_policy(directory / "policy.npz"), summary


def _evaluate(directory, *extra):
    code = main(["evaluate", str(directory), *extra])
    assert code == 0
    return pq.read_table(directory / "evaluation.parquet")


def test_serial_evaluate_is_reproducible_and_seeded(burgers_dir, capsys):
    first = _evaluate(burgers_dir, "--noise", "0.05", "--episodes", "6", "--backend", "serial", "--seed", "3")
    second = _evaluate(burgers_dir, "--noise", "0.05", "--episodes", "6", "--backend", "serial", "--seed", "3")
    assert first.equals(second)
    other = _evaluate(burgers_dir, "--noise", "0.05", "--episodes", "6", "--backend", "serial", "--seed", "4")
    assert not np.array_equal(first.column("cost_open_loop").to_numpy(), other.column("cost_open_loop").to_numpy())
    assert first.column_names == ["episode", "cost_closed_loop", "cost_open_loop"]
    meta = {k.decode(): v.decode() for k, v in first.schema.metadata.items()}
    assert (
        meta["format"] == "roilqr-evaluation/1" and json.loads(meta["noise"]) == 0.05 and json.loads(meta["seed"]) == 3
    )
    assert (burgers_dir / "evaluation.png").exists()
    out = capsys.readouterr().out
    assert "closed loop (feedback)" in out and "median ratio closed/open" in out and "\u00b1" in out


def test_episode_costs_do_not_depend_on_chunking(burgers_dir):
    problem, policy, _ = _problem_and_policy(burgers_dir)
    whole = evaluate_episodes(problem, policy, 0.05, 0, range(5))
    parts = [evaluate_episodes(problem, policy, 0.05, 0, chunk) for chunk in ([0, 1], [2], [3, 4])]
    for side in (0, 1):
        np.testing.assert_array_equal(whole[side], np.concatenate([p[side] for p in parts]))


def test_without_noise_both_loops_give_the_nominal_cost(burgers_dir):
    problem, policy, summary = _problem_and_policy(burgers_dir)
    closed, opened = evaluate_episodes(problem, policy, 0.0, 0, range(2))
    assert closed == pytest.approx([summary["final_cost"]] * 2, rel=1e-12)
    assert opened == pytest.approx([summary["final_cost"]] * 2, rel=1e-12)


def test_feedback_beats_open_loop_under_moderate_noise(burgers_dir):
    problem, policy, _ = _problem_and_policy(burgers_dir)
    closed, opened = evaluate_episodes(problem, policy, 0.05, 0, range(16))
    assert np.all(np.isfinite(closed)) and np.all(np.isfinite(opened))
    assert closed.mean() < opened.mean()
    assert np.mean(closed < opened) >= 0.75
    assert np.median(closed / opened) < 1.0


def test_ray_one_and_two_workers_match_serial(burgers_dir, ray_cluster):
    args = ["--noise", "0.05", "--episodes", "5", "--seed", "1"]
    serial = _evaluate(burgers_dir, *args, "--backend", "serial")
    one = _evaluate(burgers_dir, *args, "--backend", "ray", "--workers", "1")
    two = _evaluate(burgers_dir, *args, "--backend", "ray", "--workers", "2")
    assert one.equals(serial) and two.equals(serial)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["evaluate", "/nonexistent-results-dir", "--backend", "serial"], "no results directory"),
        (["evaluate", "DIR", "--noise", "nan", "--backend", "serial"], "noise must be"),
    ],
)
def test_bad_evaluate_input_is_one_line(argv, needle, burgers_dir, capsys):
    argv = [str(burgers_dir) if a == "DIR" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err


def test_evaluate_a_dir_without_policy_is_one_line(tmp_path, burgers_dir, capsys):
    (tmp_path / "summary.json").write_text((burgers_dir / "summary.json").read_text())
    assert main(["evaluate", str(tmp_path), "--backend", "serial"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "policy" in err, err
