"""`roilqr control`: open loop, feedback and receding-horizon replans on a plant.

Truth: with plant = model and no noise, the first plan's law replays its
nominal exactly (feedback == open loop, to the bit, at the solver's certified
cost), and replanning the remaining steps from states on the optimal path can
only keep the optimum (Bellman), so mpc's plant cost equals the certified
open-loop optimum within the solver's tol; the offset-free replans' model
error is then exactly 0.  The time shift of the horizon view is checked
against the model's own stage costs, its offset against the base model's step.
Under mismatch the independent truth is the plant's own certified optimum
(the best open-loop cost on the plant): an offset-free MPC must land closer
to it than the first plan's feedback law and than replans of the model alone.
A viscosity mismatch the dynamics damp defeats the constant offset; an
adaptive MPC that re-fits the viscosity to the plant's transitions
(``estimate``) must land closer to the plant's optimum than all three.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from driver.api import control, run
from roilqr_dist import horizon as hz
from roilqr_dist.config import resolve
from roilqr_dist.cost import stage_costs, trajectory_cost
from roilqr_dist.errors import ConfigError
from roilqr_dist.estimate import offset_estimate
from roilqr_dist.problems import BurgersConfig
from roilqr_dist.rollouts import forward

SMALL = {"n_nodes": 12, "T": 6}
TOL = 1e-4  # the solver's default tol


@pytest.fixture(scope="module")
def optimum():
    """The certified open-loop optimum of the small Burgers problem."""
    result = run("burgers", set=SMALL, backend="serial", progress=False)
    assert result.success, result.message
    return result


def test_horizon_view_is_the_models_tail():
    """A shrinking view from x_bar_t under u[t:] has the model's trajectory and the tail of its stage costs."""
    model = BurgersConfig(**SMALL).build()
    controls = np.random.default_rng(0).normal(0, 0.3, (model.horizon, model.n_u))
    states = forward(model, controls)
    stages = stage_costs(model, states, controls)
    for t in (1, 3, 5):
        sub = hz.view(model, hz.HorizonSpec.of(states[t], t, model.horizon - t))
        tail = forward(sub, controls[t:])
        assert np.array_equal(tail, states[t:])
        cost = trajectory_cost(sub.cost, sub.goal, tail, controls[t:])
        assert cost == pytest.approx(stages[t:].sum(), rel=1e-12)
    with pytest.raises(ConfigError, match="shrinking horizon"):
        hz.SubProblem(model, hz.HorizonSpec.of(states[2], 2, 3))


def test_offset_view_adds_d_to_every_step_and_travels_as_plain_data():
    """A view with offset d steps as base + d (to the bit); its dict rebuilds it (what a worker gets)."""
    model = BurgersConfig(**SMALL).build()
    rng = np.random.default_rng(1)
    d = rng.normal(0, 0.1, model.n_x)
    x, u = rng.normal(0, 1, (3, model.n_x)), rng.normal(0, 0.3, (3, model.n_u))
    spec = hz.HorizonSpec.of(model.x0, 2, 4, window=True, offset=d)
    assert np.array_equal(hz.SubProblem(model, spec).step(x, u), model.step(x, u) + d)
    rebuilt = hz.HorizonSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert rebuilt == spec and hz.HorizonSpec.from_dict(hz.HorizonSpec.of(x[0], 1, 5).to_dict()).offset is None
    worker = hz.build_problem({**resolve("burgers", SMALL).to_dict(), hz.VIEW_KEY: spec.to_dict()})
    assert np.array_equal(worker.step(x, u), model.step(x, u) + d)
    with pytest.raises(ConfigError, match="offset has 3 entries"):
        hz.SubProblem(model, hz.HorizonSpec.of(model.x0, 0, 6, offset=d[:3]))


def test_offset_estimate_is_the_one_step_error():
    """d = x_t - f(x_{t-1}, u_{t-1}): exactly 0 on the model's own trajectory, the plant's step error otherwise."""
    model, plant = BurgersConfig(**SMALL).build(), BurgersConfig(**{**SMALL, "nu": 0.06}).build()
    controls = np.random.default_rng(0).normal(0, 0.3, (model.horizon, model.n_u))
    states = forward(model, controls)
    for t in (1, 4):
        assert not np.any(offset_estimate(model, states, controls, t))
    plant_states = forward(plant, controls)
    d = offset_estimate(model, plant_states, controls, 3)
    expected = plant.step(plant_states[2:3], controls[2:3])[0] - model.step(plant_states[2:3], controls[2:3])[0]
    assert np.array_equal(d, expected) and np.linalg.norm(d) > 1e-3


@pytest.mark.slow
def test_offset_mpc_lands_closest_to_the_plants_optimum():
    """Allen-Cahn, plant gamma +20 %, no noise: J(plant optimum) <= J(mpc, offset) < J(mpc, no offset), J(feedback).

    The plant's own certified optimum is the best any controller can do without noise (within tol); the
    reaction-rate mismatch's one-step error persists along the trajectory, so the offset corrects most of it.
    """
    model, plant = {"N": 10, "T": 4}, {"gamma": 0.6}
    best = run("allen_cahn", set={**model, **plant}, backend="serial", progress=False)
    assert best.success, best.message
    opts = {"set": model, "plant_set": plant, "backend": "serial", "progress": False}
    result = control("allen_cahn", **opts)
    plain = control("allen_cahn", modes=["mpc"], offset=False, **opts)
    assert result.settings["options"]["offset"] and result.summary()["replans"]["offset_simulations"] == 3
    mpc, fb, no_offset = (r.modes[m].costs[0] for r, m in ((result, "mpc"), (result, "feedback"), (plain, "mpc")))
    assert mpc >= best.final_cost * (1 - TOL)
    assert mpc - best.final_cost < 0.1 * (fb - best.final_cost), (mpc, fb, best.final_cost)
    assert mpc - best.final_cost < 0.1 * (no_offset - best.final_cost), (mpc, no_offset, best.final_cost)


@pytest.mark.slow
def test_adaptive_mpc_lands_closest_to_the_plants_optimum_where_the_offset_fails():
    """Burgers, plant nu +20 %, no noise: J(best) <= J(mpc, estimate nu), within a fifth of every other's gap.

    Measured: gaps to the plant's optimum 0.0045 (estimate), 0.042 (feedback), 0.053 (model alone), 0.15 (offset).
    """
    plant = {"nu": 0.06}
    best = run("burgers", set={**SMALL, **plant}, backend="serial", progress=False)
    assert best.success, best.message
    opts = {"set": SMALL, "plant_set": plant, "backend": "serial", "progress": False}
    adaptive = control("burgers", estimate=["nu"], **opts)
    assert adaptive.settings["options"]["offset"] is False  # off by default with estimated fields
    fitted = adaptive.summary()["replans"]["estimate"]
    assert fitted["final"][0]["nu"] == pytest.approx(0.06, rel=1e-8) and fitted["simulations"] > 0
    offset, plain = (control("burgers", modes=["mpc"], offset=o, **opts).modes["mpc"].costs[0] for o in (True, False))
    mpc, fb = adaptive.modes["mpc"].costs[0], adaptive.modes["feedback"].costs[0]
    assert mpc >= best.final_cost * (1 - TOL)
    for other in (fb, offset, plain):
        assert mpc - best.final_cost < 0.2 * (other - best.final_cost), (mpc, other, best.final_cost)


@pytest.mark.slow
def test_estimating_on_the_model_itself_changes_no_bit():
    """Plant = model, no noise: every fit returns the model's nu exactly, so the replans are the plain ones."""
    opts = {"set": SMALL, "backend": "serial", "progress": False, "episodes": 2, "modes": ["mpc"], "offset": False}
    plain, adaptive = control("burgers", **opts), control("burgers", estimate=["nu"], **opts)
    assert np.array_equal(plain.modes["mpc"].states, adaptive.modes["mpc"].states)
    assert np.all(adaptive.modes["mpc"].info[:, 1:, 5] == 0.05)


@pytest.mark.slow
def test_plant_equals_model_serial(optimum, tmp_path):
    out = tmp_path / "ctl"
    result = control("burgers", set=SMALL, backend="serial", episodes=2, output=out, progress=False)
    modes = result.modes
    assert np.array_equal(modes["feedback"].costs, modes["open_loop"].costs)
    assert np.array_equal(modes["feedback"].states, modes["open_loop"].states)
    assert modes["open_loop"].costs[0] == pytest.approx(optimum.final_cost, rel=1e-12)
    mpc = modes["mpc"].costs
    assert np.all(np.abs(mpc / optimum.final_cost - 1.0) <= TOL), (mpc, optimum.final_cost)
    data = json.loads((out / "control.json").read_text())
    assert set(data["modes"]) == {"open_loop", "feedback", "mpc"}
    assert data["modes"]["mpc"]["costs"] == [float(c) for c in mpc]
    assert data["replans"]["count"] == 2 * (SMALL["T"] - 1)
    table = pq.read_table(out / "control.parquet")
    assert table.num_rows == 3 * 2 * (SMALL["T"] + 1)
    rows = table.filter(pc.equal(table["mode"], "mpc")).to_pydict()
    stage = np.array(rows["stage_cost"]).reshape(2, SMALL["T"] + 1)
    assert stage.sum(axis=1) == pytest.approx(mpc, rel=1e-12)
    assert sum(rows["replanned"]) == 2 * (SMALL["T"] - 1)
    assert (out / "control.png").stat().st_size > 0


@pytest.mark.slow
def test_run_dir_is_the_first_plan(optimum, tmp_path):
    """A finished run's result is the first plan: open loop replays its final cost exactly."""
    run_dir = tmp_path / "run"
    run("burgers", set=SMALL, backend="serial", progress=False, output=run_dir)
    result = control(run_dir, backend="serial", modes=["open_loop"], progress=False)
    assert result.first_plan.iterations == optimum.iterations
    assert result.modes["open_loop"].costs[0] == pytest.approx(optimum.final_cost, rel=1e-12)


@pytest.mark.slow
def test_window_mode_regulates_past_the_models_horizon():
    """--horizon H --steps S > T: every replan plans H steps ahead with the goal held; the plant stays near it."""
    result = control(
        "burgers", set=SMALL, backend="serial", horizon=4, steps=10, modes=["mpc"], replan_every=2, progress=False
    )
    ep = result.modes["mpc"]
    assert ep.states.shape == (1, 11, SMALL["n_nodes"])
    assert ep.info[0, :, 0].sum() == 4  # replans at t = 2, 4, 6, 8
    start, end = (np.linalg.norm(ep.states[0, t] - result.first_plan.policy.goal) for t in (0, 10))
    assert end < 0.5 * start


@pytest.mark.ray
def test_plant_equals_model_on_two_workers_matches_serial(optimum, ray_cluster):
    options = {"set": SMALL, "episodes": 1, "plant_set": {"nu": 0.06}, "noise": 0.01, "progress": False}
    serial = control("burgers", backend="serial", **options)
    pooled = control("burgers", backend="ray", workers=2, **options)
    assert pooled.settings["workers"] == 2 and pooled.modes["mpc"].info[0, :, 0].sum() == SMALL["T"] - 1
    for mode in serial.modes:
        assert np.array_equal(serial.modes[mode].states, pooled.modes[mode].states), mode
    adaptive = {**options, "modes": ["mpc"], "estimate": ["nu"]}  # workers rebuild the model with the estimate
    serial, pooled = (control("burgers", backend=b, workers=w, **adaptive) for b, w in (("serial", None), ("ray", 2)))
    assert np.array_equal(serial.modes["mpc"].states, pooled.modes["mpc"].states)
    assert np.array_equal(serial.modes["mpc"].info[..., 4:], pooled.modes["mpc"].info[..., 4:])
    same = control("burgers", set=SMALL, backend="ray", workers=2, progress=False)
    assert abs(same.modes["mpc"].costs[0] / optimum.final_cost - 1.0) <= TOL
    assert np.array_equal(same.modes["feedback"].costs, same.modes["open_loop"].costs)
