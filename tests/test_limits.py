"""Actuator limits as problem data: parsing, the model's defaults, bad input, and the L-BFGS-B peer's bounds."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from roilqr_dist.config import from_dict, load_toml, parse_set, resolve
from roilqr_dist.cost import state_weights
from roilqr_dist.errors import ConfigError
from roilqr_dist.lbfgs import lbfgs_reference
from roilqr_dist.limits import Limits
from roilqr_dist.problems.base import Problem, QuadraticCost

HEAT = "examples.heat_plate:HeatPlate"


def test_scalar_and_list_limits_from_set_and_toml(tmp_path):
    run = resolve("burgers", parse_set(["u_max=1.5", "u_min=-1.5"]))
    assert run.limits() == Limits((-1.5, -1.5), (1.5, 1.5))
    run = resolve("allen_cahn", parse_set(["N=20", "u_min=[0, 0, -1, -1]"]))
    n_u = run.build_problem().n_u
    assert n_u == 4 and run.limits() == Limits((0.0, 0.0, -1.0, -1.0), (math.inf,) * 4)
    toml = tmp_path / "run.toml"
    toml.write_text("[problem]\nN = 20\n[solver]\nu_max = [1, 2, 3, 4.5]\nu_min = -inf\n")
    run = resolve("allen_cahn", load_toml(toml))
    assert run.limits() == Limits((-math.inf,) * 4, (1.0, 2.0, 3.0, 4.5))
    flat = tmp_path / "flat.toml"
    flat.write_text("u_max = 2\n")
    assert resolve("burgers", load_toml(flat)).limits().upper == (2.0, 2.0)


def test_default_is_unbounded_and_round_trips():
    run = resolve("burgers", {})
    limits = run.limits()
    assert not limits.bounded and limits == Limits.unbounded(2)
    again = resolve("burgers", {"u_min": [-1, -2], "u_max": 3})
    assert from_dict(again.to_dict()).limits() == again.limits()
    assert again.limits().to_json() == {"u_min": [-1.0, -2.0], "u_max": [3.0, 3.0]}
    assert limits.to_json() == {"u_min": [None, None], "u_max": [None, None]}
    assert again.limits().describe() == "u_min = [-1, -2], u_max = 3"
    assert Limits((0.0,) * 4, (math.inf,) * 4).describe() == "u_min = 0, u_max = inf"


def test_model_default_limits_and_field_override(monkeypatch):
    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    run = resolve(HEAT, {"N": 6})
    assert run.limits() == Limits((0.0,) * 4, (math.inf,) * 4)  # heaters cannot cool
    assert resolve(HEAT, {"N": 6, "u_min": -math.inf}).limits() == Limits.unbounded(4)
    assert resolve(HEAT, {"N": 6, "u_max": 2}).limits() == Limits((0.0,) * 4, (2.0,) * 4)
    with pytest.raises(
        ConfigError, match=r"u_min\[0\] = 0 \(the model.s default\) must be below u_max\[0\] = -1 \(control 0\)"
    ):
        resolve(HEAT, {"N": 6, "u_max": -1})


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"u_max": "abc"}, r"^u_max must be a number"),
        ({"u_max": True}, r"^u_max must be a number"),
        ({"u_min": math.nan}, r"^u_min is NaN"),
        ({"u_min": [0, math.nan]}, r"^u_min\[1\] is NaN"),
        ({"u_max": [1, "x"]}, r"^u_max\[1\] must be a number"),
        ({"u_min": [0, 1, 2]}, r"^u_min has 3 entries; the problem has n_u = 2"),
        ({"u_min": [-1, 2], "u_max": 1.5}, r"^u_min\[1\] = 2 must be below u_max\[1\] = 1.5 \(control 1\)"),
        ({"u_min": 1, "u_max": 1}, r"^u_min\[0\] = 1 must be below u_max\[0\] = 1"),
        ({"u_max": []}, r"^u_max must be a number or a list of n_u numbers"),
    ],
)
def test_bad_limits_are_one_line_config_errors(overrides, message):
    with pytest.raises(ConfigError, match=message) as info:
        resolve("burgers", overrides)
    assert "\n" not in str(info.value)


class LinearProblem(Problem):
    """x' = A x + B u: J is quadratic in the stacked controls, so the bounded optimum is a BVLS problem."""

    name = "linear"

    def __init__(self, n_x=4, n_u=2, horizon=6, seed=0):
        rng = np.random.default_rng(seed)
        self.a = np.eye(n_x) + 0.2 * rng.standard_normal((n_x, n_x))
        self.b = rng.standard_normal((n_x, n_u))
        self.n_x, self.n_u, self.horizon = n_x, n_u, horizon
        self.x0 = rng.standard_normal(n_x)
        self.goal = 2.0 * rng.standard_normal(n_x)
        self.cost = QuadraticCost(1.0, 10.0, 0.1, 0.5)

    def step(self, states, controls):
        return states @ self.a.T + controls @ self.b.T

    def stacked(self):
        """J(U) = |M U - c|^2."""
        n = self.horizon * self.n_u
        w = state_weights(self.cost, self.horizon)
        f, g_mat = np.eye(self.n_x), np.zeros((self.n_x, n))
        rows, rhs = [], []
        for t in range(self.horizon + 1):
            rows.append(np.sqrt(w[t]) * g_mat)
            rhs.append(np.sqrt(w[t]) * (self.goal - f @ self.x0))
            if t < self.horizon:
                g_mat = self.a @ g_mat
                g_mat[:, t * self.n_u : (t + 1) * self.n_u] += self.b
                f = self.a @ f
        rows.append(np.sqrt(self.cost.r) * np.eye(n))
        rhs.append(np.zeros(n))
        return np.vstack(rows), np.concatenate(rhs)


def test_lbfgs_peer_respects_the_bounds_and_finds_the_bounded_optimum():
    prob = LinearProblem()
    m_mat, c = prob.stacked()
    free = np.linalg.lstsq(m_mat, c, rcond=None)[0].reshape(prob.horizon, prob.n_u)
    span = np.max(np.abs(free), axis=0)
    limits = Limits(tuple(-0.3 * span), (math.inf, float(0.5 * span[1])))
    lo = np.tile(limits.lower_array, prob.horizon)
    hi = np.tile(limits.upper_array, prob.horizon)
    exact = lsq_linear(m_mat, c, bounds=(lo, hi), method="bvls", tol=1e-15, lsmr_tol=None)
    j_exact = float(np.sum((m_mat @ exact.x - c) ** 2))
    start = np.random.default_rng(1).standard_normal((prob.horizon, prob.n_u)) * 3.0  # partly outside the box
    res = lbfgs_reference(prob, start, limits=limits)
    assert limits.contains(res.controls)
    assert limits.at_limit(res.controls) > 0
    assert res.cost == pytest.approx(j_exact, rel=1e-8)
    np.testing.assert_allclose(res.controls.ravel(), exact.x, atol=1e-5 * np.max(np.abs(exact.x)))
    unbounded = lbfgs_reference(prob, start)
    assert unbounded.cost < j_exact * (1 - 1e-3)  # the limits are active: without them the cost is lower


def test_submit_sends_toml_limits_as_set_pairs_that_parse_back(tmp_path):
    """`roilqr submit --config` inlines the file as --set pairs; infinite limits must survive (JSON has no inf)."""
    import shlex

    from driver.cli import build_parser
    from driver.remote import entrypoint

    toml = tmp_path / "limits.toml"
    toml.write_text("[solver]\nu_min = -inf\nu_max = [1.5, inf]\n")
    args = build_parser().parse_args(["submit", "burgers", "--config", str(toml), "--address", "http://127.0.0.1:8265"])
    words = shlex.split(entrypoint(args))
    pairs = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    run = resolve("burgers", parse_set(pairs))
    assert run.limits() == Limits((-math.inf, -math.inf), (1.5, math.inf))


def test_infinite_limits_are_strict_json_and_round_trip(tmp_path):
    """summary.json / checkpoint.json carry the config: an infinite limit must not become JSON's non-standard
    Infinity."""
    import json

    def strict(constant):
        raise AssertionError(f"non-standard JSON constant {constant}")

    run = resolve(HEAT, {"N": 6, "u_min": -math.inf, "u_max": [1, 2, math.inf, 3]})
    text = json.dumps(run.to_dict())
    data = json.loads(text, parse_constant=strict)
    assert data["solver"]["u_min"] == "-inf" and data["solver"]["u_max"] == [1.0, 2.0, "inf", 3.0]
    assert from_dict(data).limits() == run.limits() == Limits((-math.inf,) * 4, (1.0, 2.0, math.inf, 3.0))
