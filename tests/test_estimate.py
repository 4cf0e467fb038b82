"""Online field estimates (roilqr_dist.estimate): what an adaptive replan re-fits to the plant's transitions.

Truth: the plant is the model with other field values, so on a noise-free
plant trajectory the least-squares fit must return the plant's values (to
1e-8 relative: the residual is exactly zero there, and the fit is scipy's
trust-region least squares); on the model's own trajectory it must return
the model's values bit for bit (zero residual, nothing to fit).  Under noise
the fit is unbiased in the limit; with 18 transitions of a 12-node Burgers
at sigma = 1e-3 it is within 2 % of the plant's viscosity (measured 0.2-0.6 %
over seeds), while the model's value is 20 % off.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from roilqr_dist import estimate as est
from roilqr_dist import horizon as hz
from roilqr_dist.config import resolve
from roilqr_dist.errors import ConfigError
from roilqr_dist.rollouts import forward

SMALL = {"n_nodes": 12, "T": 6}


def _trajectory(problem: str, sets: dict, seed: int = 0):
    plant = resolve(problem, sets).build_problem()
    controls = np.random.default_rng(seed).normal(0, 0.3, (plant.horizon, plant.n_u))
    return forward(plant, controls), controls


def test_fit_recovers_the_plants_viscosity_and_keeps_the_models_own():
    model = resolve("burgers", SMALL)
    states, controls = _trajectory("burgers", {**SMALL, "nu": 0.06})
    for t in (1, 3, 6):  # from one transition on
        fields, simulations = est.fit_fields(model, ["nu"], states[: t + 1], controls[:t])
        assert fields[0][0] == "nu" and fields[0][1] == pytest.approx(0.06, rel=1e-8), (t, fields)
        assert simulations >= 2 * t  # at least the start and one difference
    own, _ = _trajectory("burgers", SMALL)
    fields, simulations = est.fit_fields(model, ["nu"], own, controls)
    assert fields == (("nu", 0.05),) and simulations == SMALL["T"]  # one residual: zero, nothing fitted


def test_fit_recovers_two_fields_at_once():
    """Allen-Cahn with plant mobility +10 % and reaction rate +20 %: both come back from one fit."""
    sets = {"N": 10, "T": 4}
    model = resolve("allen_cahn", sets)
    states, controls = _trajectory("allen_cahn", {**sets, "M": 1.1, "gamma": 0.6})
    fields, _ = est.fit_fields(model, ["M", "gamma"], states, controls)
    assert dict(fields) == pytest.approx({"M": 1.1, "gamma": 0.6}, rel=1e-7)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_under_noise_is_close(seed):
    model = resolve("burgers", {"n_nodes": 12, "T": 18})
    plant = resolve("burgers", {"n_nodes": 12, "T": 18, "nu": 0.06}).build_problem()
    rng = np.random.default_rng(seed)
    controls = rng.normal(0, 0.3, (18, plant.n_u))
    states = np.empty((19, plant.n_x))
    states[0] = plant.x0
    for t in range(18):
        states[t + 1] = plant.step(states[t : t + 1], controls[t : t + 1])[0] + rng.normal(0, 1e-3, plant.n_x)
    fields, _ = est.fit_fields(model, ["nu"], states, controls)
    assert dict(fields)["nu"] == pytest.approx(0.06, rel=0.02), fields


@pytest.mark.parametrize(
    "names, needle",
    [
        (["viscosity"], "unknown field 'viscosity' for burgers; real-valued fields: nu, dt, q, qT, r, goal_value"),
        (["n_nodes"], "field 'n_nodes' = 100; only a real-valued"),
        (["kernel"], "only a real-valued"),
        (["nu", "nu"], "named twice"),
        (["q"], "field 'q' does not change the model's step"),
        (["goal_value"], "field 'goal_value' does not change the model's step"),
    ],
)
def test_check_fields_refuses_what_cannot_be_estimated(names, needle):
    with pytest.raises(ConfigError, match=needle):
        est.check_fields(resolve("burgers", {}), names)


def test_check_fields_refuses_a_zero_field():
    with pytest.raises(ConfigError, match="non-zero"):
        est.check_fields(resolve("burgers", {"goal_value": 0.0}), ["goal_value"])


def test_view_with_fields_travels_as_plain_data_and_steps_as_the_plant():
    """A worker rebuilds a view with estimated fields from plain data: it steps as the plant does, to the bit."""
    plant = resolve("burgers", {**SMALL, "nu": 0.06}).build_problem()
    model = resolve("burgers", SMALL)
    spec = hz.HorizonSpec.of(plant.x0, 2, 4, window=True, fields=(("nu", 0.06),))
    rebuilt = hz.HorizonSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert rebuilt == spec
    worker = hz.build_problem({**model.to_dict(), hz.VIEW_KEY: spec.to_dict()})
    rng = np.random.default_rng(3)
    x, u = rng.normal(0, 1, (3, plant.n_x)), rng.normal(0, 0.3, (3, plant.n_u))
    assert np.array_equal(worker.step(x, u), plant.step(x, u))
    assert np.array_equal(est.model_with(model, spec.fields).step(x, u), plant.step(x, u))
    with pytest.raises(ConfigError, match="needs its model built with it"):
        hz.SubProblem(model.build_problem(), spec)  # the model's own values under a spec that names others


def test_a_refused_trial_value_is_stepped_back_from_not_an_error():
    """Burgers at 100 nodes refuses nu >= 0.1 (its explicit scheme's limit); a plant at nu = 0.095 is fitted."""
    model = resolve("burgers", {"T": 4})
    with pytest.raises(ConfigError, match="nu"):
        resolve("burgers", {"T": 4, "nu": 0.1})
    states, controls = _trajectory("burgers", {"T": 4, "nu": 0.095})
    fields, _ = est.fit_fields(model, ["nu"], states, controls)
    assert dict(fields)["nu"] == pytest.approx(0.095, rel=1e-8)


def test_a_negative_field_of_a_users_model_is_fitted_on_its_side_of_zero(monkeypatch):
    """A model by import path whose drift field is negative: bounds [10 d, d / 10], and the plant's value back."""
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    sets = {**SMALL, "drift": -0.02}
    model = resolve("control_plants:DriftingBurgers", sets)
    est.check_fields(model, ["drift", "nu"])
    states, controls = _trajectory("control_plants:DriftingBurgers", {**sets, "drift": -0.03, "nu": 0.055})
    fields, _ = est.fit_fields(model, ["drift", "nu"], states, controls)
    assert dict(fields) == pytest.approx({"drift": -0.03, "nu": 0.055}, rel=1e-7)


def test_the_fit_simulates_each_trial_once_and_counts_every_step():
    """The first trial, the model's own value, is not simulated twice (least_squares starts by evaluating it)."""
    from control_plants import RecordingBurgers

    model = resolve("control_plants:RecordingBurgers", SMALL)
    states, controls = _trajectory("burgers", {**SMALL, "nu": 0.06})
    RecordingBurgers.stepped_nu.clear()
    fields, simulations = est.fit_fields(model, ["nu"], states, controls)
    trials = RecordingBurgers.stepped_nu
    assert fields[0][1] == pytest.approx(0.06, rel=1e-8)
    assert simulations == len(trials) * SMALL["T"]  # one batched step of the T transitions per trial
    assert trials.count(0.05) == 1 and trials[0] == 0.05  # theta0 once, first
