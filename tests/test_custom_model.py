"""Bring your own simulator: `roilqr run pkg.module:ClassName`, end to end, and one-line errors for broken models."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from driver.cli import main
from driver.formats import read_policy
from roilqr_dist.config import from_dict, resolve
from roilqr_dist.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
HEAT = "examples.heat_plate:HeatPlate"

# Broken models, written to a module of their own on sys.path (as a user's would be).
MODELS = textwrap.dedent(
    '''
    from dataclasses import dataclass

    import numpy as np

    from roilqr_dist.problems import Problem, QuadraticCost


    class Decay(Problem):
        """x <- 0.9 x + B u on 6 states: fine unless a subclass breaks step."""

        @dataclass(frozen=True)
        class Config:
            n: int = 6
            T: int = 5
            fail_at: int = 2  # forward-pass step at which the broken models misbehave

            def build(self):
                return MODEL(self)

        def __init__(self, config):
            self.config = config
            self.n_x, self.n_u, self.horizon = config.n, 2, config.T
            self.x0 = np.ones(config.n)
            self.goal = np.zeros(config.n)
            self.cost = QuadraticCost(1.0, 10.0, 0.1, 1.0)
            self.calls = 0

        def step(self, states, controls):
            self.calls += 1
            return 0.9 * states + controls[:, :1] - 0.5 * controls[:, 1:]

    def _bind(cls):
        cls.Config = type(cls.__name__ + "Config", (Decay.Config,), {"build": lambda self, c=cls: c(self)})
        cls.Config = dataclass(frozen=True)(cls.Config)
        return cls

    MODEL = Decay


    @_bind
    class WrongShape(Decay):
        def step(self, states, controls):
            return super().step(states, controls)[:, :-1]


    @_bind
    class MakesNaN(Decay):
        def step(self, states, controls):
            out = super().step(states, controls)
            if self.calls > self.config.fail_at:
                out[:, 0] = np.nan
            return out


    @_bind
    class Raises(Decay):
        def step(self, states, controls):
            if self.calls >= self.config.fail_at:
                raise RuntimeError("solver diverged inside the model")
            return super().step(states, controls)


    @_bind
    class BadGoal(Decay):
        def __init__(self, config):
            super().__init__(config)
            self.goal = np.zeros(config.n + 1)


    class Plain:
        """Duck-typed: no Problem base class, no name, no stability_limit."""

        @dataclass(frozen=True)
        class Config:
            gain: float = 0.5

            def build(self):
                return Plain(self)

        def __init__(self, config):
            self.n_x, self.n_u, self.horizon = 3, 1, 4
            self.x0, self.goal = np.ones(3), np.zeros(3)
            self.cost = QuadraticCost(1.0, 5.0, 0.1, 1.0)
            self.gain = config.gain

        def step(self, states, controls):
            return self.gain * states + controls


    class NoConfig(Problem):
        def step(self, states, controls):
            return states
    '''
)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    directory = tmp_path_factory.mktemp("usermodels")
    (directory / "roilqr_user_models.py").write_text(MODELS)
    return directory


@pytest.fixture
def on_path(models, monkeypatch):
    monkeypatch.syspath_prepend(str(models))
    return "roilqr_user_models"


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("roilqr: error:"), err
    return err


def test_heat_plate_end_to_end_through_the_cli(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # `examples` is importable from the repository root, as for `python -m`
    out = tmp_path / "heat"
    code = main(["run", HEAT, "--set", "N=12", "--set", "T=10", "--backend", "serial", "--quiet", "--output", str(out)])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["problem"] == HEAT
    assert summary["config"]["problem"] == HEAT
    assert summary["config"]["problem_config"]["N"] == 12 and summary["config"]["problem_config"]["T"] == 10
    assert summary["n_x"] == 144 and summary["n_u"] == 4 and summary["horizon"] == 10
    assert summary["final_cost"] < 0.2 * summary["initial_cost"]
    for name in ("iterations.parquet", "trajectory.parquet", "policy.npz", "state.png", "controls.png"):
        assert (out / name).exists(), name
    # what a worker does: rebuild the model from the run-config dict, by import path
    problem = from_dict(summary["config"]).build_problem()
    assert type(problem).__name__ == "HeatPlate" and problem.n_x == 144
    policy = read_policy(out / "policy.npz")
    np.testing.assert_array_equal(policy.rollout(problem, 0.0, 1).states[0], policy.x_bar)
    assert main(["evaluate", str(out), "--noise", "0.02", "--episodes", "4", "--backend", "serial"]) == 0


def test_heat_plate_config_is_validated(monkeypatch):
    monkeypatch.chdir(ROOT)
    run = resolve(HEAT, {"N": 10, "max_iter": 3})
    assert run.problem_config.N == 10 and run.solver.max_iter == 3
    problem = run.build_problem()
    k, dt = run.problem_config.substeps()
    assert k * dt == pytest.approx(run.problem_config.tau) and dt <= problem.stability_limit()
    with pytest.raises(ConfigError, match="stability limit"):
        resolve(HEAT, {"N": 10, "dt": 0.01})
    with pytest.raises(ConfigError, match="unknown key 'bogus'"):
        resolve(HEAT, {"bogus": 1})
    with pytest.raises(ConfigError, match="goal must be one of"):
        resolve(HEAT, {"goal": "stripes"})


@pytest.mark.parametrize(
    "cls, needles",
    [
        ("WrongShape", ["roilqr_user_models:WrongShape", "step returned shape (1, 5)", "forward pass at t = 0"]),
        ("MakesNaN", ["roilqr_user_models:MakesNaN", "non-finite", "forward pass at t = 2"]),
        (
            "Raises",
            ["roilqr_user_models:Raises", "RuntimeError: solver diverged inside the model", "forward pass at t = 2"],
        ),
    ],
)
def test_broken_model_fails_with_one_line_naming_model_and_step(cls, needles, on_path, tmp_path, capsys):
    code = main(["run", f"{on_path}:{cls}", "--backend", "serial", "--quiet", "--output", str(tmp_path / cls)])
    assert code == 1
    err = _one_line_error(capsys)
    for needle in needles:
        assert needle in err, err


@pytest.mark.parametrize(
    "problem, needle",
    [
        ("roilqr_user_models:BadGoal", "goal has shape (7,), expected (n_x,) = (6,)"),
        ("roilqr_user_models:NoConfig", "needs a `Config` attribute"),
        ("roilqr_user_models:Missing", "has no attribute 'Missing'"),
        ("no_such_module_here:Model", "no module named 'no_such_module_here'"),
        ("not an import path:", "not an import path"),
    ],
)
def test_bad_model_spec_is_one_line_exit_2(problem, needle, on_path, capsys):
    assert main(["run", problem, "--backend", "serial", "--quiet"]) == 2
    err = _one_line_error(capsys)
    assert needle in err, err


def test_set_keys_are_the_config_fields(on_path, capsys):
    assert main(["run", f"{on_path}:Decay", "--set", "n=oops", "--backend", "serial", "--quiet"]) == 2
    assert "n must be an integer" in _one_line_error(capsys)
    run = resolve(f"{on_path}:Decay", {"n": 3, "T": 4, "seed": 2})
    assert run.problem_config.n == 3 and run.solver.seed == 2
    assert from_dict(run.to_dict()) == run


def test_duck_typed_model_runs_and_is_named_by_its_path(on_path, tmp_path):
    out = tmp_path / "plain"
    assert (
        main(["run", f"{on_path}:Plain", "--set", "gain=0.8", "--backend", "serial", "--quiet", "--output", str(out)])
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_cost"] < summary["initial_cost"]
    assert resolve(f"{on_path}:Plain").build_problem().name == f"{on_path}:Plain"


def test_docs_carry_the_whole_heat_plate_example():
    doc = (ROOT / "docs" / "results.md").read_text()
    assert (ROOT / "examples" / "heat_plate.py").read_text() in doc
