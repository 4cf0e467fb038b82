"""The open-format files of a results directory, and the plots drawn from them.

After a run, :func:`write_all` writes (schemas in docs/results.md):

* ``iterations.parquet``  one row per iteration (format ``roilqr-iterations/1``)
* ``trajectory.parquet``  one row per time step t = 0..T of the final nominal (``roilqr-trajectory/1``)
* ``policy.npz``          the feedback law u_bar + K Phi^T (x - x_bar) (``roilqr-policy/1``)
* ``*.png``               plots, when matplotlib is installed

:func:`replot` (``roilqr plot DIR``) redraws the plots from those files alone.
File names, schemas and the atomic writer live in :mod:`driver.formats`.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from roilqr_dist.cost import stage_costs
from roilqr_dist.errors import RoilqrError
from roilqr_dist.policy import FeedbackPolicy
from roilqr_dist.solver import PHASES

from . import formats as f
from . import storage

log = logging.getLogger(__name__)


# ---- layout of a problem's state, for plots and readers ---------------------


def control_names(problem: Any) -> list[str]:
    """The problem's own ``control_names`` (every built-in problem has them), else u1, u2, ..."""
    names = getattr(problem, "control_names", None)
    if names is None or len(names) != problem.n_u:
        names = [f"u{j + 1}" for j in range(problem.n_u)]
    return [str(n) for n in names]


def layout(problem: Any) -> dict[str, Any]:
    """How the flat state maps to space: ``grid_shape`` [N, N] (row-major), ``grid`` (1-D coordinates), or neither."""
    out: dict[str, Any] = {"grid_shape": None, "grid": None}
    shape = getattr(problem, "grid_shape", None)
    if shape is not None and int(np.prod(shape)) == problem.n_x:
        out["grid_shape"] = [int(s) for s in shape]
    grid = getattr(problem, "grid", None)
    if out["grid_shape"] is None and grid is not None and np.shape(grid) == (problem.n_x,):
        out["grid"] = [float(g) for g in np.asarray(grid, dtype=float)]
    return out


# ---- tables ------------------------------------------------------------------


def iterations_table(run_config, result) -> pa.Table:
    records = result.records
    schema = f.iterations_schema(PHASES)
    columns: dict[str, list] = {name: [] for name in schema.names}
    for r in records:
        for name in (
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
            "trust_ratio",
            "predicted_decrease",
            "holdout_residual",
            "trusted",
            "basis_level",
            "memory",
            "certificate",
            "certified",
            "gradient_norm",
            "refine_step",
        ):
            columns[name].append(getattr(r, name))
        for phase in PHASES:
            columns[f"seconds_{phase}"].append(float(r.seconds.get(phase, 0.0)))
        columns["seconds_in_simulator"].append(float(sum(r.simulator_seconds.values())))
    schema = schema.with_metadata(
        f.metadata(
            f.ITERATIONS_FORMAT,
            problem=run_config.problem,
            basis=run_config.solver.basis,
            initial_cost=float(result.initial_cost),
            final_cost=float(result.final_cost),
            stop_reason=result.stop_reason,
            phases=list(PHASES),
        )
    )
    return pa.Table.from_pydict(columns, schema=schema)


def trajectory_table(run_config, problem, result) -> pa.Table:
    states, controls = np.asarray(result.states, dtype=float), np.asarray(result.controls, dtype=float)
    horizon, n_u = controls.shape
    n_x = states.shape[1]
    x = pa.FixedSizeListArray.from_arrays(pa.array(states.reshape(-1), pa.float64()), n_x)
    u_values = np.concatenate([controls.reshape(-1), np.zeros(n_u)])
    mask = pa.array([False] * horizon + [True])
    u = pa.FixedSizeListArray.from_arrays(pa.array(u_values, pa.float64()), n_u, mask=mask)
    cost = problem.cost
    schema = f.trajectory_schema(n_x, n_u).with_metadata(
        f.metadata(
            f.TRAJECTORY_FORMAT,
            problem=run_config.problem,
            n_x=n_x,
            n_u=n_u,
            horizon=horizon,
            control_names=control_names(problem),
            cost={"q": cost.q, "q_terminal": cost.q_terminal, "r": cost.r, "cell_volume": cost.cell_volume},
            final_cost=float(result.final_cost),
            **layout(problem),
        )
    )
    arrays = [
        pa.array(np.arange(horizon + 1, dtype=np.int32)),
        x,
        u,
        pa.array(stage_costs(problem, states, controls), pa.float64()),
    ]
    return pa.Table.from_arrays(arrays, schema=schema)


# ---- the policy --------------------------------------------------------------


def policy_from_result(run_config, problem, result) -> tuple[FeedbackPolicy, str | None]:
    """The feedback law around the final nominal, and a note when it carries no feedback.

    The gains are those of the last accepted backward pass and act on
    coordinates in the basis that pass was taken in (``result.gain_modes``),
    which differs from ``result.modes`` when the last iteration found no
    admissible step.
    """
    horizon, n_u = result.controls.shape
    n_x = result.states.shape[1]
    identity = run_config.solver.basis == "identity"
    basis = None if identity else result.gain_modes
    note = None
    gains = result.gains
    if gains is None:
        why = (
            "no iteration was accepted"
            if not any(r.step > 0 for r in result.records)
            else "this session accepted no iteration (a resume with nothing left to do?)"
        )
        note = f"{why}, so the policy has no feedback gains (K = 0)"
        if not identity:
            basis = np.zeros((n_x, 0))
    p = n_x if basis is None else basis.shape[1]
    K = np.zeros((horizon, n_u, p)) if gains is None else np.asarray(gains.feedback, dtype=float)
    k = np.zeros((horizon, n_u)) if gains is None else np.asarray(gains.feedforward, dtype=float)
    policy = FeedbackPolicy(
        feedback=K,
        feedforward=k,
        u_bar=np.asarray(result.controls, dtype=float),
        x_bar=np.asarray(result.states, dtype=float),
        Phi=None if basis is None else np.asarray(basis, dtype=float),
        problem=run_config.problem,
        goal=np.asarray(problem.goal, dtype=float),
        has_feedback=gains is not None,
        limits=result.limits if result.limits is not None and result.limits.bounded else None,
    )
    return policy, note


# ---- writing -----------------------------------------------------------------


def write_all(
    out_dir, run_config, problem, result, policy: FeedbackPolicy | None = None, note: str | None = None
) -> dict[str, Path]:
    """Write iterations.parquet, trajectory.parquet, policy.npz and the plots into ``out_dir``."""
    out_dir = storage.open_dir(out_dir, create=True)
    written = {
        "iterations": f.write_parquet(iterations_table(run_config, result), out_dir / f.ITERATIONS_FILE),
        "trajectory": f.write_parquet(trajectory_table(run_config, problem, result), out_dir / f.TRAJECTORY_FILE),
    }
    if policy is None:
        policy, note = policy_from_result(run_config, problem, result)
    if note:
        log.warning("policy.npz: %s", note)
    written["policy"] = f.write_policy(policy, out_dir / f.POLICY_FILE)
    try:
        from . import plots
    except ImportError:
        log.warning(
            "matplotlib is not installed: no plots (pip install 'roilqr-dist[plot]', then `roilqr plot %s`)", out_dir
        )
        return written
    try:
        for path in plots.draw_all(load(out_dir), out_dir):
            written[path.stem] = path
    except Exception as exc:  # noqa: BLE001 - a plot must never cost the run its results
        log.warning(
            "plots failed (%s: %s); the data files are written, retry with `roilqr plot %s`",
            type(exc).__name__,
            exc,
            out_dir,
        )
    return written


# ---- reading -----------------------------------------------------------------


@dataclass
class RunFiles:
    """What the plots need, read back from a results directory (no solver objects)."""

    directory: Path
    problem: str
    iterations: dict[str, np.ndarray]
    initial_cost: float
    basis: str
    states: np.ndarray  # [T+1, n_x]
    controls: np.ndarray  # [T, n_u]
    stage_cost: np.ndarray  # [T+1]
    control_names: list[str]
    grid_shape: tuple[int, int] | None
    grid: np.ndarray | None
    goal: np.ndarray | None = None
    Phi: np.ndarray | None = None  # [n_x, p] the policy's basis; None for the identity basis
    evaluation: dict[str, Any] | None = None
    u_min: np.ndarray | None = None  # [n_u] actuator limits (None: a run without limits)
    u_max: np.ndarray | None = None
    policy: FeedbackPolicy | None = None  # policy.npz (None: the directory has none)


def load(directory) -> RunFiles:
    directory = storage.open_run(directory)
    it_table, it_meta = f.read_table(directory / f.ITERATIONS_FILE, f.ITERATIONS_FORMAT)
    tr_table, tr_meta = f.read_table(directory / f.TRAJECTORY_FILE, f.TRAJECTORY_FORMAT)
    n_x, n_u = int(tr_meta["n_x"]), int(tr_meta["n_u"])
    states = f.fixed_list_to_numpy(tr_table.column("x"), n_x)
    controls = f.fixed_list_to_numpy(tr_table.column("u"), n_u)[:-1]
    grid_shape = json.loads(tr_meta.get("grid_shape", "null"))
    grid = json.loads(tr_meta.get("grid", "null"))
    files = RunFiles(
        directory=directory,
        problem=tr_meta.get("problem", ""),
        iterations={name: it_table.column(name).to_numpy() for name in it_table.column_names},
        initial_cost=float(json.loads(it_meta.get("initial_cost", "NaN"))),
        basis=it_meta.get("basis", "pod"),
        states=states,
        controls=controls,
        stage_cost=tr_table.column("cost_t").to_numpy(),
        control_names=json.loads(tr_meta.get("control_names", "[]")) or [f"u{j + 1}" for j in range(n_u)],
        grid_shape=tuple(grid_shape) if grid_shape else None,
        grid=np.asarray(grid) if grid else None,
    )
    policy_path = directory / f.POLICY_FILE
    if policy_path.exists():
        policy = files.policy = f.read_policy(policy_path)
        files.goal, files.Phi = policy.goal, policy.Phi
        if policy.limits is not None:
            files.u_min, files.u_max = policy.limits.lower_array, policy.limits.upper_array
    eval_path = directory / f.EVALUATION_FILE
    if eval_path.exists():
        files.evaluation = f.read_evaluation(eval_path)
    return files


def replot(directory) -> list[Path]:
    """`roilqr plot DIR`: redraw every plot from the files in DIR."""
    directory = storage.open_run(directory)
    files = load(directory)
    try:
        from . import plots
    except ImportError:
        raise RoilqrError("matplotlib is not installed; pip install 'roilqr-dist[plot]'") from None
    paths = plots.draw_all(files, directory)
    if files.evaluation is not None:
        paths.append(plots.evaluation(files.evaluation, directory / f.EVALUATION_PLOT, files.problem))
    print(f"{len(paths)} plots in {directory}: {', '.join(p.name for p in paths)}")
    return paths
