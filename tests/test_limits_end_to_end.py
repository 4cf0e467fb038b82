"""Box-constrained RO-ILQR end to end: quality against bounded L-BFGS-B, saved files inside the box,
serial vs Ray pool, resume, and the CLI's bad-input lines.

The limits below are active at the optimum (unbounded, burgers reaches |u| = 2.8 and
allen_cahn N = 20 reaches |u| > 4).  L-BFGS-B with scipy's native bounds is the
independent truth; RO-ILQR must end within 0.1 % of it, from the random and the zero guess.
"""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from driver import api, checkpoint
from driver import formats as f
from driver.cli import main
from roilqr_dist import SerialBackend, resolve, solve
from roilqr_dist.lbfgs import lbfgs_reference
from roilqr_dist.solver import initial_controls

BOUNDED = {
    "burgers": {"u_min": -1.5, "u_max": 1.5},
    "allen_cahn": {"N": 20, "u_min": -4, "u_max": 4},
}
REL = 1e-3


@pytest.fixture(scope="module")
def bounded_optimum():
    """Bounded L-BFGS-B optimum per problem, from the zero guess."""
    out = {}
    for name, limits_and_size in BOUNDED.items():
        run = resolve(name, {**limits_and_size, "init": "zeros"})
        problem = run.build_problem()
        limits = run.solver.limits(problem)
        ref = lbfgs_reference(problem, initial_controls(problem, run.solver), limits=limits)
        assert "CONVERGENCE" in ref.message, ref.message
        assert (
            limits.contains(ref.controls) and limits.at_limit(ref.controls) > 0
        )  # the limits are active at the optimum
        out[name] = ref.cost
    return out


@pytest.mark.slow
@pytest.mark.parametrize("init", ["random", "zeros"])
@pytest.mark.parametrize("name", list(BOUNDED))
def test_bounded_roilqr_reaches_the_bounded_lbfgs_optimum(bounded_optimum, name, init, tmp_path):
    out = tmp_path / "run"
    ran = api.run(name, set={**BOUNDED[name], "init": init}, backend="serial", output=out, progress=False)
    res = ran.result
    limits = res.limits
    costs = [res.initial_cost] + [r.cost for r in res.records]
    assert all(b <= a for a, b in itertools.pairwise(costs))
    gap = (res.final_cost - bounded_optimum[name]) / bounded_optimum[name]
    assert -REL <= gap <= REL, (
        f"{name}/{init}: RO-ILQR {res.final_cost!r} vs bounded L-BFGS-B {bounded_optimum[name]!r} (gap {gap:.3e})"
    )
    assert limits.contains(res.controls) and res.records[-1].clamped == limits.at_limit(res.controls) > 0
    files, _ = saved_controls(out)
    for file, u in files.items():  # every control in every saved file, exactly within the limits
        assert limits.contains(u), file
    # and the limits matter: unbounded, the same problem ends below the bounded optimum
    free = resolve(name, {k: v for k, v in BOUNDED[name].items() if k not in ("u_min", "u_max")} | {"init": init})
    free_problem = free.build_problem()
    with SerialBackend(free_problem) as backend:
        unbounded = solve(free_problem, free.solver, backend)
    assert unbounded.final_cost < bounded_optimum[name] * (1 - REL)
    assert not limits.contains(unbounded.controls)


def saved_controls(directory):
    """Every control sequence a results directory holds, by file."""
    out = {}
    table = pq.read_table(directory / "trajectory.parquet")
    n_u = json.loads(table.schema.metadata[b"n_u"])
    u = np.array(table.column("u").combine_chunks().flatten().to_numpy(zero_copy_only=False)).reshape(-1, n_u)
    out["trajectory.parquet"] = u[:-1]  # the last row is the padding at t = T
    with np.load(directory / "policy.npz", allow_pickle=False) as data:
        out["policy.npz u_bar"] = data["u_bar"]
        limits = (data["u_min"], data["u_max"])
    out["checkpoint.json"] = np.array(json.loads((directory / "checkpoint.json").read_text())["controls"])
    return out, limits


@pytest.mark.slow
def test_every_saved_and_replayed_control_is_inside_the_limits(tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "run",
        "burgers",
        "--set",
        "u_min=[-1.5, -1.0]",
        "--set",
        "u_max=1.5",
        "--set",
        "init_std=3",
        "--backend",
        "serial",
        "--output",
        str(out),
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "initial guess projected into the actuator limits" in printed  # N(0, 3^2) leaves the box
    lower, upper = np.array([-1.5, -1.0]), np.array([1.5, 1.5])
    files, (saved_min, saved_max) = saved_controls(out)
    np.testing.assert_array_equal(saved_min, lower)
    np.testing.assert_array_equal(saved_max, upper)
    for name, u in files.items():
        assert np.all((u >= lower) & (u <= upper)), name
        assert np.any((u == lower) | (u == upper)), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["limits"]["u_min"] == [-1.5, -1.0] and summary["limits"]["u_max"] == [1.5, 1.5]
    assert summary["limits"]["clamped"] == summary["records"][-1]["clamped"] > 0
    assert pq.read_table(out / "iterations.parquet").column("clamped").to_pylist() == [
        r["clamped"] for r in summary["records"]
    ]
    # replay of policy.npz under process noise: closed loop and open loop stay in the box
    policy = f.read_policy(out / "policy.npz")
    problem = resolve("burgers", {}).build_problem()
    for loop in ("closed", "open"):
        replay = policy.rollout(problem, 0.05, 8, seed=1, loop=loop)
        assert np.all((replay.controls >= lower) & (replay.controls <= upper))
    noiseless = policy.rollout(problem, 0.0, 1, loop="closed")
    np.testing.assert_array_equal(noiseless.controls[0], files["policy.npz u_bar"])  # the nominal, exactly
    assert (out / "controls.png").stat().st_size > 0  # drawn with the limits
    # `roilqr evaluate` on it works (serial)
    assert main(["evaluate", str(out), "--episodes", "4", "--noise", "0.02", "--backend", "serial"]) == 0


@pytest.mark.slow
def test_resume_with_limits_is_bit_identical(tmp_path):
    """Stop a bounded run after 3 iterations (checkpoint as the CLI writes it), resume through the CLI: same run."""
    overrides = [
        "allen_cahn",
        "--set",
        "N=20",
        "--set",
        "u_min=-4",
        "--set",
        "u_max=4",
        "--set",
        "tol=0",
        "--set",
        "max_iter=7",
    ]
    full = tmp_path / "full"
    assert main(["run", *overrides, "--backend", "serial", "--quiet", "--output", str(full)]) == 0
    run = resolve("allen_cahn", {"N": 20, "u_min": -4, "u_max": 4, "tol": 0, "max_iter": 7})
    problem = run.build_problem()
    stopped = tmp_path / "stopped"
    stopped.mkdir()

    class Stop(Exception):
        pass

    def on_iteration(record, state):
        checkpoint.save(stopped, run, state)
        if state.iteration == 3:
            raise Stop

    with pytest.raises(Stop), SerialBackend(problem) as backend:
        solve(problem, run.solver, backend, on_iteration=on_iteration)
    assert json.loads((stopped / "checkpoint.json").read_text())["feed_forward"] is not None
    assert main(["run", "--resume", str(stopped), "--backend", "serial", "--quiet"]) == 0
    a = json.loads((full / "summary.json").read_text())
    b = json.loads((stopped / "summary.json").read_text())
    assert [r["cost"] for r in a["records"]] == [r["cost"] for r in b["records"]]
    assert [r["clamped"] for r in a["records"]] == [r["clamped"] for r in b["records"]]
    assert a["final_cost"] == b["final_cost"] and b["run"]["resumed"] is True


@pytest.mark.ray
@pytest.mark.usefixtures("ray_cluster")
@pytest.mark.parametrize("workers", [1, 2])
def test_ray_pool_with_limits_is_bit_identical_to_serial(workers):
    from workers.pool import WorkerPool

    overrides = {"T": 6, "max_iter": 4, "u_min": [-1.5, -0.5], "u_max": 1.0, "init_std": 1.0}
    run = resolve("burgers", overrides)
    problem = run.build_problem()
    with SerialBackend(problem) as backend:
        reference = solve(problem, run.solver, backend)
    with WorkerPool(run.to_dict(), num_workers=workers) as pool:
        result = solve(problem, run.solver, pool)
    assert [r.cost for r in result.records] == [r.cost for r in reference.records]
    assert [r.clamped for r in result.records] == [r.clamped for r in reference.records]
    assert np.array_equal(result.controls, reference.controls) and np.array_equal(
        result.gains.feedback, reference.gains.feedback
    )
    assert reference.records[-1].clamped > 0
    # the law of the run evaluated on Ray tasks (public API, in memory): the same costs as in this process
    ran = api.run("burgers", set=overrides, backend="serial", progress=False)
    on_ray = api.evaluate(ran, noise=0.05, episodes=4, backend="ray", workers=workers)
    here = api.evaluate(ran, noise=0.05, episodes=4, backend="serial")
    assert np.array_equal(on_ray.closed_loop, here.closed_loop) and np.array_equal(on_ray.open_loop, here.open_loop)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--set", "u_max=abc"], "u_max must be a number"),
        (["--set", "u_min=nan"], "u_min is NaN"),
        (["--set", "u_min=[0, nan]"], "u_min[1] is NaN"),
        (["--set", "u_min=[0, 0, 0]"], "u_min has 3 entries; the problem has n_u = 2"),
        (["--set", "u_min=[-1, 2]", "--set", "u_max=1"], "u_min[1] = 2 must be below u_max[1] = 1 (control 1)"),
        (["--set", "u_min=1", "--set", "u_max=1"], "u_min[0] = 1 must be below u_max[0] = 1"),
    ],
)
def test_bad_limits_on_the_cli_are_one_line_and_exit_2(argv, needle, capsys, tmp_path):
    code = main(["run", "burgers", *argv, "--backend", "serial", "--quiet", "--output", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("roilqr: error:") and needle in err, err
    assert not (tmp_path / "out").exists()


def test_unbounded_fields_give_the_unbounded_run():
    """u_min = -inf, u_max = inf (explicit) is the run without limits, bit for bit."""
    name = "burgers"
    base = resolve(name, {"T": 6, "max_iter": 3})
    explicit = resolve(name, {"T": 6, "max_iter": 3, "u_min": -math.inf, "u_max": math.inf})
    results = []
    for run in (base, explicit):
        problem = run.build_problem()
        with SerialBackend(problem) as backend:
            results.append(solve(problem, run.solver, backend))
    assert [r.cost for r in results[0].records] == [r.cost for r in results[1].records]
    assert np.array_equal(results[0].controls, results[1].controls)


@pytest.mark.slow
def test_python_api_with_limits(tmp_path):
    """driver.api.run(..., set={"u_max": ...}), then load and evaluate: the limits hold throughout."""
    out = tmp_path / "api"
    res = api.run(
        "burgers",
        set={"u_max": 1.5, "u_min": -1.5, "T": 8, "max_iter": 5},
        backend="serial",
        output=out,
        progress=False,
    )
    assert res.result.limits.upper == (1.5, 1.5)
    assert np.all(np.abs(res.controls) <= 1.5) and res.records[-1].clamped == res.result.limits.at_limit(res.controls)
    loaded = api.load(out)
    assert loaded.result.limits == res.result.limits and np.array_equal(loaded.controls, res.controls)
    evaluation = api.evaluate(loaded, noise=0.05, episodes=4, backend="serial")
    assert np.all(np.isfinite(evaluation.closed_loop)) and np.all(np.isfinite(evaluation.open_loop))
