"""Results files: iterations.parquet, trajectory.parquet, policy.npz and the plots, against the solver's result."""

from __future__ import annotations

import json
import logging
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from driver import artifacts
from driver.cli import main
from driver.formats import read_policy
from driver.results import phase_seconds
from roilqr_dist.backend import SerialBackend
from roilqr_dist.config import resolve
from roilqr_dist.rollouts import SIMULATOR
from roilqr_dist.solver import PHASES, solve


def _solve(problem_name: str, **overrides):
    run_config = resolve(problem_name, overrides)
    problem = run_config.build_problem()
    result = solve(problem, run_config.solver, SerialBackend(problem))
    return run_config, problem, result


@pytest.fixture(scope="module")
def burgers_run(tmp_path_factory):
    run_config, problem, result = _solve("burgers", max_iter=3)
    out = tmp_path_factory.mktemp("burgers")
    written = artifacts.write_all(out, run_config, problem, result)
    return out, run_config, problem, result, written


def test_iterations_parquet_matches_records(burgers_run):
    out, run_config, _, result, _ = burgers_run
    table = pq.read_table(out / "iterations.parquet")
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    assert meta["format"] == "roilqr-iterations/1"
    assert meta["problem"] == "burgers"
    assert json.loads(meta["initial_cost"]) == result.initial_cost
    fields = [
        "iteration",
        "cost",
        "relative_decrease",
        "modes",
        "energy_captured",
        "pairs",
        "step",
        "mu",
        "workers",
        "clamped",
    ]
    fields += ["trust_ratio", "predicted_decrease", "holdout_residual", "trusted", "basis_level", "memory"]
    fields += ["certificate", "certified", "gradient_norm", "refine_step"]
    expected = fields + [f"seconds_{p}" for p in PHASES] + ["seconds_in_simulator"]
    assert table.column_names == expected
    assert table.schema.field("iteration").type == pa.int32()
    assert table.schema.field("cost").type == pa.float64()
    assert table.num_rows == len(result.records) == 3
    for name in fields:  # NaN != NaN: compare as float.hex / repr
        assert [repr(v) for v in table.column(name).to_pylist()] == [repr(getattr(r, name)) for r in result.records], (
            name
        )
    for phase in PHASES:
        assert table.column(f"seconds_{phase}").to_pylist() == [r.seconds[phase] for r in result.records]
    in_simulator = table.column("seconds_in_simulator").to_pylist()
    assert in_simulator == [sum(r.simulator_seconds.values()) for r in result.records]


def test_trajectory_parquet_matches_states(burgers_run):
    out, _, problem, result, _ = burgers_run
    table = pq.read_table(out / "trajectory.parquet")
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    assert meta["format"] == "roilqr-trajectory/1"
    assert json.loads(meta["control_names"]) == ["U1", "U2"]
    assert json.loads(meta["grid"]) == pytest.approx(problem.grid.tolist())
    horizon, n_x = problem.horizon, problem.n_x
    assert table.schema.field("x").type == pa.list_(pa.float64(), n_x)
    assert table.schema.field("u").type == pa.list_(pa.float64(), 2)
    assert table.column("t").to_pylist() == list(range(horizon + 1))
    x = np.array(table.column("x").to_pylist())
    np.testing.assert_array_equal(x, result.states)
    u = table.column("u").to_pylist()
    assert u[-1] is None
    np.testing.assert_array_equal(np.array(u[:-1]), result.controls)
    assert table.column("cost_t").to_numpy().sum() == pytest.approx(result.final_cost, rel=1e-12)


def test_policy_npz_loads_without_pickle_and_reproduces_the_nominal(burgers_run):
    out, _, problem, result, _ = burgers_run
    with np.load(out / "policy.npz", allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    assert all(a.dtype != object for a in arrays.values())
    assert str(arrays["format"]) == "roilqr-policy/1" and str(arrays["problem"]) == "burgers"
    assert not bool(arrays["identity"]) and bool(arrays["has_feedback"])
    np.testing.assert_array_equal(arrays["K"], result.gains.feedback)
    np.testing.assert_array_equal(arrays["k"], result.gains.feedforward)
    np.testing.assert_array_equal(arrays["Phi"], result.modes)
    np.testing.assert_array_equal(arrays["u_bar"], result.controls)
    np.testing.assert_array_equal(arrays["x_bar"], result.states)
    assert arrays["K"].shape == (problem.horizon, 2, result.modes.shape[1])

    policy = read_policy(out / "policy.npz")
    for t in (0, 7, problem.horizon - 1):
        np.testing.assert_array_equal(policy.control(t, result.states[t]), result.controls[t])
    run = policy.rollout(problem, 0.0, 3, seed=0)
    for e in range(3):
        np.testing.assert_array_equal(run.states[e], result.states)
        np.testing.assert_array_equal(run.controls[e], result.controls)
    assert run.costs == pytest.approx([result.final_cost] * 3, rel=1e-12)


def test_policy_control_is_ubar_plus_K_Phi_T_dx(burgers_run):
    out, _, _, result, _ = burgers_run
    policy = read_policy(out / "policy.npz")
    rng = np.random.default_rng(1)
    t = 5
    x = result.states[t] + 0.01 * rng.standard_normal((4, result.states.shape[1]))
    expected = result.controls[t] + (x - result.states[t]) @ result.modes @ result.gains.feedback[t].T
    np.testing.assert_allclose(policy.control(t, x), expected, rtol=1e-12, atol=1e-12)
    # a row's control does not depend on the batch it is in
    np.testing.assert_array_equal(policy.control(t, x)[2], policy.control(t, x[2:3])[0])


def test_policy_files_named_feedback_for_the_flag_still_read(burgers_run):
    """Older policy.npz files call the has_feedback flag `feedback`; they read the same, in both states."""
    from roilqr_dist.policy import FeedbackPolicy

    arrays = read_policy(burgers_run[0] / "policy.npz").to_arrays()
    for flag in (True, False):
        older = {k: v for k, v in arrays.items() if k != "has_feedback"} | {"feedback": np.array(flag)}
        assert FeedbackPolicy.from_arrays(older).has_feedback is flag
    assert FeedbackPolicy.from_arrays(arrays).has_feedback is True and "feedback" not in arrays


def test_plots_and_replot_from_files_alone(burgers_run, capsys):
    out, *_, written = burgers_run
    names = {"convergence.png", "state.png", "modes.png", "controls.png"}
    assert names <= {p.name for p in written.values()}
    for name in names:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        (out / name).unlink()
    assert main(["plot", str(out)]) == 0
    assert all((out / name).stat().st_size > 10_000 for name in names)
    assert "4 plots" in capsys.readouterr().out


def test_cli_run_2d_problem_writes_everything(tmp_path):
    out = tmp_path / "ac"
    code = main(
        [
            "run",
            "allen_cahn",
            "--set",
            "N=16",
            "--set",
            "max_iter=3",
            "--backend",
            "serial",
            "--quiet",
            "--output",
            str(out),
        ]
    )
    assert code == 0
    for name in (
        "summary.json",
        "iterations.parquet",
        "trajectory.parquet",
        "policy.npz",
        "convergence.png",
        "state.png",
        "modes.png",
        "controls.png",
    ):
        assert (out / name).exists(), name
    meta = pq.read_schema(out / "trajectory.parquet").metadata
    assert json.loads(meta[b"grid_shape"]) == [16, 16]
    assert json.loads(meta[b"control_names"]) == ["T_A", "h_A", "T_B", "h_B"]
    files = artifacts.load(out)
    summary = json.loads((out / "summary.json").read_text())
    assert files.iterations["cost"].tolist() == [r["cost"] for r in summary["records"]]
    assert summary["n_x"] == 256 and summary["n_u"] == 4 and summary["horizon"] == 10


def test_identity_basis_stores_a_flag_not_an_eye_matrix(tmp_path, caplog):
    run_config, problem, result = _solve("burgers", basis="identity", max_iter=2, n_nodes=20)
    with caplog.at_level(logging.INFO, logger="driver.plots"):
        written = artifacts.write_all(tmp_path, run_config, problem, result)
    with np.load(tmp_path / "policy.npz", allow_pickle=False) as data:
        assert bool(data["identity"]) and "Phi" not in data.files
        assert data["K"].shape == (problem.horizon, 2, problem.n_x)
    assert "modes" not in written and not (tmp_path / "modes.png").exists()
    assert "identity basis" in caplog.text
    policy = read_policy(tmp_path / "policy.npz")
    np.testing.assert_array_equal(policy.rollout(problem, 0.0, 1).states[0], result.states)


def test_gains_are_paired_with_their_own_basis(tmp_path):
    """A run whose last iteration found no admissible step built one more basis after its last accepted gains: the
    policy must use the gains' basis."""
    run_config, problem, result = _solve("burgers", max_iter=60, n_nodes=20, tol=0.0)
    assert result.records[-1].step == 0.0 and result.records[-1].certificate is not None  # stopped at the check
    assert result.gain_modes is not None and result.gains.feedback.shape[2] == result.gain_modes.shape[1]
    artifacts.write_all(tmp_path, run_config, problem, result)
    with np.load(tmp_path / "policy.npz", allow_pickle=False) as data:
        assert bool(data["has_feedback"])
        np.testing.assert_array_equal(data["K"], result.gains.feedback)
        np.testing.assert_array_equal(data["Phi"], result.gain_modes)


def test_no_matplotlib_is_one_note(tmp_path, monkeypatch, caplog):
    run_config, problem, result = _solve("burgers", max_iter=1, n_nodes=20)
    import driver

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` now raises ImportError
    monkeypatch.delitem(sys.modules, "driver.plots", raising=False)
    monkeypatch.delattr(driver, "plots", raising=False)
    with caplog.at_level(logging.WARNING):
        written = artifacts.write_all(tmp_path, run_config, problem, result)
    assert set(written) == {"iterations", "trajectory", "policy"}
    notes = [r for r in caplog.records if "matplotlib" in r.getMessage()]
    assert len(notes) == 1 and "\n" not in notes[0].getMessage()


def test_plot_of_a_non_results_dir_is_one_line(tmp_path, capsys):
    assert main(["plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "iterations.parquet" in err


class _TimedBurgers:
    """Burgers that times its own steps (the independent measure of the simulator's time).

    Each step also waits 5 ms inside its own clock, as a simulator of a real size takes milliseconds: the
    small Burgers steps in 0.5 ms, and beside the floors' CI step preemption between the two clocks once
    cost 230 us per call, over the bound's 10 % + 100 us (the bound itself is unchanged).
    """

    WAIT = 5e-3

    def __init__(self, problem) -> None:
        self._problem, self.own_seconds = problem, 0.0

    def __getattr__(self, name):
        return getattr(self._problem, name)

    def step(self, states, controls):
        started = time.perf_counter()
        try:
            time.sleep(self.WAIT)
            return self._problem.step(states, controls)
        finally:
            self.own_seconds += time.perf_counter() - started


def test_the_simulator_time_is_split_out_of_the_phases_and_matches_the_models_own_clock():
    run_config = resolve("burgers", {"max_iter": 3})
    problem = _TimedBurgers(run_config.build_problem())
    problem.step(problem.x0[None, :], np.zeros((1, problem.n_u)))  # compiled (or loaded) before it is timed
    problem.own_seconds = 0.0
    before, calls = SIMULATOR.seconds, SIMULATOR.calls
    result = solve(problem, run_config.solver, SerialBackend(problem))
    total, calls = SIMULATOR.seconds - before, SIMULATOR.calls - calls
    # The clock around every step holds the model's own and little more: the wrapper's few microseconds per call,
    # and whatever preemption lands between the two clocks on a loaded machine (the floors' CI step runs beside
    # the tests: up to ~70 us per call there).
    assert problem.own_seconds <= total <= problem.own_seconds * 1.1 + calls * 100e-6, (total, calls)
    in_records = sum(sum(r.simulator_seconds.values()) for r in result.records)
    assert 0.5 * total < in_records <= total  # all but the steps before the first iteration (its forward pass)
    for r in result.records:  # the steps of a phase are part of its wall time
        assert all(0.0 <= r.simulator_seconds[p] <= r.seconds[p] + 1e-9 for p in PHASES)
        assert r.simulator_seconds["pod"] == r.simulator_seconds["backward"] == 0.0  # linear algebra only
    split = phase_seconds(result)
    wall, initial = result.initial_forward  # the steps before the first iteration: its forward pass
    assert 0.0 < initial <= wall and in_records + initial == pytest.approx(total, rel=1e-9)
    assert split["simulator"] == pytest.approx(total, rel=1e-9)  # every step of the solve, that one included
    assert sum(split.values()) == pytest.approx(result.seconds, rel=1e-9)  # a partition of the solver's time
    assert min(split.values()) >= 0.0


def test_the_fast_png_level_keeps_every_pixel(burgers_run, tmp_path, monkeypatch):
    from PIL import Image

    from driver import plots

    out, *_ = burgers_run
    files = artifacts.load(out)
    pixels, sizes = {}, {}
    for level in (6, plots.PNG_COMPRESS_LEVEL):
        monkeypatch.setattr(plots, "PNG_COMPRESS_LEVEL", level)
        path = tmp_path / f"state-{level}.png"
        plots.state(files, path)
        with Image.open(path) as image:
            pixels[level] = np.asarray(image).copy()
        sizes[level] = path.stat().st_size
    assert plots.PNG_COMPRESS_LEVEL == 1 and pixels[1].shape == pixels[6].shape
    np.testing.assert_array_equal(pixels[1], pixels[6])  # lossless at either level
    assert sizes[6] < sizes[1]  # the level did reach the encoder: level 6 compresses harder


def _savefig(fig, path):
    """matplotlib's own savefig at the plots' dpi and PNG level: the reference for plots._save's one draw."""
    from driver import plots

    fig.savefig(path, format="png", dpi=plots.DPI, pil_kwargs={"compress_level": plots.PNG_COMPRESS_LEVEL})
    return path


def _assert_savefig_bytes(figures, tmp_path, monkeypatch):
    """Each figure drawn by plots._save and again by savefig (``_save`` swapped where it is used): the same file."""
    from driver import plots, sweep_plots

    for name, draw in figures.items():
        ours = draw(tmp_path / f"{name}-ours.png")
        with monkeypatch.context() as m:
            for module in (plots, sweep_plots):
                m.setattr(module, "_save", _savefig)
            reference = draw(tmp_path / f"{name}-savefig.png")
        assert ours.read_bytes() == reference.read_bytes(), name


@pytest.mark.parametrize("case", ["burgers", "allen_cahn 2-D", "allen_cahn 3-D"])
def test_one_draw_writes_the_bytes_savefig_writes(case, burgers_run, tmp_path, monkeypatch):
    # plots._save skips savefig's layout pre-draw; every figure of a 1-, 2- and 3-D run, the evaluation
    # and the sweep plots (constrained layout, colorbars, log axes, box plots) must come out byte for byte the same
    from driver import plots, sweep_plots

    if case == "burgers":
        out = burgers_run[0]
    else:
        out = tmp_path / "run"
        grid = ["N=12"] if case == "allen_cahn 2-D" else ["dim=3", "N=6"]
        args = ["run", "allen_cahn", *[a for g in grid for a in ("--set", g)], "--set", "max_iter=2"]
        assert main([*args, "--backend", "serial", "--quiet", "--output", str(out)]) == 0
    files = artifacts.load(out)
    rng = np.random.default_rng(0)
    evaluation = {"cost_closed_loop": rng.gamma(4.0, size=40), "cost_open_loop": rng.gamma(6.0, size=40)}
    histories = {(nu, seed): list(20.0 * np.exp(-rng.random(6).cumsum())) for nu in (0.01, 0.02) for seed in range(3)}
    sweep = [
        {"point": {"nu": nu}, "seed": seed, "costs": costs, "final_cost": costs[-1]}
        for (nu, seed), costs in histories.items()
    ]
    figures = {
        "sweep convergence": lambda p: sweep_plots.convergence(sweep, "burgers", p),
        "sweep final costs": lambda p: sweep_plots.final_costs(sweep, ["nu"], "burgers", p),
        "convergence": lambda p: plots.convergence(files, p),
        "state": lambda p: plots.state(files, p),
        "modes": lambda p: plots.modes(files, p),
        "controls": lambda p: plots.controls(files, p),
        "evaluation": lambda p: plots.evaluation(evaluation, p, "burgers"),
    }
    _assert_savefig_bytes(figures, tmp_path, monkeypatch)


@pytest.mark.parametrize(
    "user_rc",
    [{"figure.facecolor": "0.8", "figure.edgecolor": "red"}, {"savefig.bbox": "tight"}, {"savefig.transparent": True}],
    ids=["figure colours", "bbox tight", "transparent"],
)
def test_one_draw_matches_savefig_under_a_users_rc(user_rc, burgers_run, tmp_path, monkeypatch):
    # savefig reads the rc: the face colour it paints over the figure's own, the crop, transparency; _save must follow
    import matplotlib
    from matplotlib.figure import Figure

    from driver import plots

    files = artifacts.load(burgers_run[0])

    def tight(path):  # a tight_layout figure, as control_io.control_plot draws
        with plots._style():
            fig = Figure(figsize=(6, 3))
            left, right = fig.subplots(1, 2)
            left.errorbar([0, 1], [2.0, 3.0], yerr=[0.5, 0.2], fmt="o", capsize=4)
            right.plot([0, 1, 2], [1, 4, 9], label="x")
            right.legend()
            fig.tight_layout()
            return plots._save(fig, path)

    with matplotlib.rc_context(user_rc):
        figures = {"convergence": lambda p: plots.convergence(files, p), "tight": tight}
        _assert_savefig_bytes(figures, tmp_path, monkeypatch)
