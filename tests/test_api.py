"""The public Python API (driver.api): run, load, evaluate, as the README shows them."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from driver import api
from roilqr_dist.backend import SerialBackend
from roilqr_dist.config import resolve
from roilqr_dist.errors import ConfigError
from roilqr_dist.solver import LoopState, solve
from roilqr_dist.step import MAX_ATTEMPTS, ReducedModel, regularised_step

ROOT = Path(__file__).resolve().parent.parent
SMALL = {"n_nodes": 20, "T": 8, "max_iter": 6}


def _readme_block(heading: str) -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index(heading) :]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, f"no python block under {heading}"
    return match.group(1)


@pytest.mark.slow
def test_readme_python_api_example_runs_verbatim(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    exec(compile(_readme_block("### Python API"), "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert out.startswith("True converged ")
    assert (tmp_path / "runs" / "api-burgers" / "summary.json").exists()
    assert (tmp_path / "runs" / "api-burgers" / "evaluation.parquet").exists()


def test_run_serial_is_the_solver_bit_for_bit():
    run_config = resolve("burgers", SMALL)
    problem = run_config.build_problem()
    direct = solve(problem, run_config.solver, SerialBackend(problem))
    via_api = api.run("burgers", set=SMALL, backend="serial", progress=False)
    assert via_api.final_cost == direct.final_cost
    np.testing.assert_array_equal(via_api.controls, direct.controls)
    assert via_api.backend == "serial" and via_api.output is None and via_api.wall_seconds >= via_api.result.seconds


def test_on_iteration_gets_record_and_state_like_solve():
    """One signature: (record, state), as solve passes; the older one-parameter form warns and still works."""
    seen: list[tuple[int, int]] = []
    run = api.run(
        "burgers",
        set=SMALL,
        backend="serial",
        progress=False,
        on_iteration=lambda record, state: seen.append((record.iteration, state.iteration)),
    )
    assert seen == [(r.iteration, r.iteration + 1) for r in run.records] and len(seen) == run.iterations
    older: list[int] = []
    with pytest.warns(DeprecationWarning, match="on_iteration"):
        again = api.run("burgers", set=SMALL, backend="serial", progress=False, on_iteration=older.append)
    assert [r.cost for r in older] == [r.cost for r in run.records] and again.final_cost == run.final_cost


def test_run_result_declares_the_solvers_answer():
    """RunResult's scipy-style attributes are declared properties of the frozen dataclass, each its result's."""
    import dataclasses

    run = api.run("burgers", set=SMALL, backend="serial", progress=False)
    for name in ("success", "stop_reason", "message", "final_cost", "initial_cost", "iterations", "rollout_calls"):
        assert isinstance(vars(api.RunResult)[name], property)
        assert getattr(run, name) == getattr(run.result, name)
    assert run.simulations is run.result.simulations and run.records is run.result.records
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.backend = "ray"


def test_simulations_are_counted_by_the_solver():
    """Independent truth: count the rows a problem's step() really simulated."""
    run_config = resolve("allen_cahn", {"N": 10, "max_iter": 4})
    problem = run_config.build_problem()
    rows = {"n": 0}
    inner = problem.step

    def counted(states, controls):
        rows["n"] += states.shape[0]
        return inner(states, controls)

    problem.step = counted
    result = solve(problem, run_config.solver, SerialBackend(problem))
    assert result.total_simulations == rows["n"] > 0
    assert result.simulations["forward"] == problem.horizon  # the accepted candidates' states are reused
    assert result.simulations["rollouts"] == sum(problem.horizon * 2 * r.pairs for r in result.records)
    assert result.rollout_calls == 1 + 2 * len(result.records) + sum(1 for r in result.records if r.step > 0)


def test_success_and_message_say_why_it_stopped():
    done = api.run("burgers", set=dict(SMALL, max_iter=50), backend="serial", progress=False)
    assert done.success and done.stop_reason == "converged" and "tol" in done.message
    capped = api.run("burgers", set=dict(SMALL, max_iter=1, tol=0.0), backend="serial", progress=False)
    assert not capped.success and capped.stop_reason == "max_iter" and "max_iter" in capped.message


def test_load_round_trips_a_results_directory(tmp_path):
    ran = api.run("allen_cahn", set={"N": 12, "max_iter": 3}, backend="serial", output=tmp_path / "ac", progress=False)
    back = api.load(tmp_path / "ac")
    assert back.config == ran.config
    assert back.records == ran.records
    assert back.final_cost == ran.final_cost and back.initial_cost == ran.initial_cost
    assert (
        back.stop_reason == ran.stop_reason
        and back.simulations == ran.simulations
        and back.rollout_calls == ran.rollout_calls
    )
    np.testing.assert_array_equal(back.states, ran.states)
    np.testing.assert_array_equal(back.controls, ran.controls)
    np.testing.assert_array_equal(back.policy.feedback, ran.policy.feedback)
    np.testing.assert_array_equal(back.policy.Phi, ran.policy.Phi)
    np.testing.assert_array_equal(back.result.gains.feedback, ran.result.gains.feedback)
    assert back.backend == "serial"


@pytest.mark.slow
def test_resume_may_extend_max_iter_only(tmp_path):
    full = api.run("burgers", set=dict(SMALL, max_iter=4, tol=0.0), backend="serial", progress=False)
    api.run("burgers", set=dict(SMALL, max_iter=2, tol=0.0), backend="serial", output=tmp_path / "r", progress=False)
    resumed = api.run(resume=tmp_path / "r", set={"max_iter": 4}, backend="serial", progress=False)
    assert resumed.final_cost == full.final_cost and resumed.iterations == 4
    with pytest.raises(ConfigError, match="only max_iter, tol, gtol may change"):
        api.run(resume=tmp_path / "r", set={"sigma": 1e-3}, backend="serial", progress=False)


def test_a_model_instance_runs_like_its_import_path():
    from examples.heat_plate import HeatPlateConfig

    model = HeatPlateConfig(N=8).build()
    by_instance = api.run(model, set={"max_iter": 3}, backend="serial", progress=False)
    by_path = api.run("examples.heat_plate:HeatPlate", set={"N": 8, "max_iter": 3}, backend="serial", progress=False)
    assert by_instance.final_cost == by_path.final_cost
    assert by_instance.config.problem == "examples.heat_plate:HeatPlate"


def test_bad_arguments_are_config_errors():
    with pytest.raises(ConfigError, match="backend must be one of ray, serial"):
        api.run("burgers", backend="gpu")
    with pytest.raises(ConfigError, match="workers must be an integer >= 1"):
        api.run("burgers", workers=0)
    with pytest.raises(ConfigError, match="needs a `Config` dataclass"):
        api.run(object(), backend="serial")
    with pytest.raises(ConfigError, match="run needs a problem"):
        api.run()


class _NoStep(SerialBackend):
    """A backend whose line search never decreases the cost, counting its calls."""

    def __init__(self, problem):
        super().__init__(problem)
        self.searches = 0

    def candidates(self, gains, step_sizes):
        self.searches += 1
        return np.full(len(step_sizes), np.inf), np.zeros((len(step_sizes), self.problem.horizon, self.problem.n_u))


def _quadratic_model(m: int = 2, p: int = 3, horizon: int = 4, curvature: float = 1.0):
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((horizon, p, p)) * 0.1, rng.standard_normal((horizon, p, m))
    derivatives = (
        rng.standard_normal((horizon + 1, p)),
        np.ones(horizon + 1),
        rng.standard_normal((horizon, m)),
        curvature * np.eye(m),
    )
    return a, b, derivatives


def test_regularisation_stops_once_mu_is_pinned():
    run_config = resolve("burgers", dict(SMALL, mu_init=1e10, mu_max=1e10))
    problem = run_config.build_problem()
    backend = _NoStep(problem)
    a, b, derivatives = _quadratic_model()
    work = LoopState(0, np.zeros((problem.horizon, problem.n_u)), 1e10, 1.0)
    attempt = regularised_step(
        run_config.solver, backend, ReducedModel(a, b, derivatives), cost=1.0, mu=1e10,
        step_sizes=np.array([1.0, 0.5]), work=work, lap=lambda _: None,
    )  # fmt: skip
    assert not attempt.accepted and attempt.reason == "no admissible step"
    assert backend.searches == 1  # a second search at the same mu would repeat the first exactly


def test_every_cholesky_failing_is_regularisation_exhausted():
    run_config = resolve("burgers", dict(SMALL, mu_init=1e-6, mu_max=1.0))
    problem = run_config.build_problem()
    backend = _NoStep(problem)
    a, b, derivatives = _quadratic_model(curvature=-1e6)  # Q_uu far from positive definite for every mu <= mu_max
    work = LoopState(0, np.zeros((problem.horizon, problem.n_u)), 1e-6, 1.0)
    attempt = regularised_step(
        run_config.solver, backend, ReducedModel(a, b, derivatives), cost=1.0, mu=1e-6,
        step_sizes=np.array([1.0]), work=work, lap=lambda _: None,
    )  # fmt: skip
    assert not attempt.accepted and attempt.reason == "regularisation exhausted" and backend.searches == 0
    assert attempt.mu <= 1.0 and MAX_ATTEMPTS >= 2


# Two runs on embedded clusters in one fresh process, then the Ray processes it started are counted.
TWICE = textwrap.dedent(
    """
    import json, os, time
    from driver import api

    def descendants(root):
        children = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat") as fh:
                        ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
                except OSError:
                    continue
                children.setdefault(ppid, []).append(int(entry))
        found, todo = [], [root]
        while todo:
            for child in children.get(todo.pop(), []):
                found.append(child)
                todo.append(child)
        return found

    small = {"n_nodes": 20, "T": 8, "max_iter": 4}
    ray_run = lambda: api.run("burgers", set=small, backend="ray", num_cpus=2, workers=2, progress=False)
    costs = [ray_run().final_cost for _ in range(2)]
    serial = api.run("burgers", set=small, backend="serial", progress=False).final_cost
    deadline = time.monotonic() + 20
    while descendants(os.getpid()) and time.monotonic() < deadline:
        time.sleep(0.5)
    left = len(descendants(os.getpid()))
    print(json.dumps({"costs": [c.hex() for c in costs], "serial": serial.hex(), "left": left}))
    """
)


@pytest.mark.ray
@pytest.mark.slow
def test_two_ray_runs_in_one_process_leave_no_ray_processes():
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_MODE="disabled", PYTHONPATH=str(ROOT))
    env.pop("RAY_ADDRESS", None)
    done = subprocess.run([sys.executable, "-c", TWICE], capture_output=True, text=True, timeout=240, cwd=ROOT, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    data = json.loads(done.stdout.strip().splitlines()[-1])
    assert data["costs"] == [data["serial"], data["serial"]]  # the embedded pool is bit-identical to serial, twice
    assert data["left"] == 0
