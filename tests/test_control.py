"""`roilqr control`: open loop, feedback and receding-horizon replans on a plant.

Truth: with plant = model and no noise, the first plan's law replays its
nominal exactly (feedback == open loop, to the bit, at the solver's certified
cost), and replanning the remaining steps from states on the optimal path can
only keep the optimum (Bellman), so mpc's plant cost equals the certified
open-loop optimum within the solver's tol.  The time shift of the horizon view
is checked against the model's own stage costs.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from driver.api import control, run
from roilqr_dist import horizon as hz
from roilqr_dist.cost import stage_costs, trajectory_cost
from roilqr_dist.errors import ConfigError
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
    same = control("burgers", set=SMALL, backend="ray", workers=2, progress=False)
    assert abs(same.modes["mpc"].costs[0] / optimum.final_cost - 1.0) <= TOL
    assert np.array_equal(same.modes["feedback"].costs, same.modes["open_loop"].costs)
