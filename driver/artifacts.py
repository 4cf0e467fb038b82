"""The open-format files of a results directory, and the plots drawn from them.

After a run, :func:`write_all` writes (schemas in docs/results.md):

* ``iterations.parquet``  one row per iteration (format ``roilqr-iterations/1``)
* ``trajectory.parquet``  one row per time step t = 0..T of the final nominal (``roilqr-trajectory/1``)
* ``policy.npz``          the feedback law u_bar + K Phi^T (x - x_bar) (``roilqr-policy/1``)
* ``*.png``               plots, when matplotlib is installed

:func:`replot` (``roilqr plot DIR``) redraws the plots from those files alone.
Every file is written to a temporary name and renamed, so a reader never sees
half a file.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from roilqr_dist.cost import state_weights
from roilqr_dist.errors import ConfigError, RoilqrError
from roilqr_dist.policy import POLICY_FORMAT, FeedbackPolicy
from roilqr_dist.solver import PHASES

log = logging.getLogger(__name__)

ITERATIONS_FORMAT = "roilqr-iterations/1"
TRAJECTORY_FORMAT = "roilqr-trajectory/1"
ITERATIONS_FILE, TRAJECTORY_FILE, POLICY_FILE = "iterations.parquet", "trajectory.parquet", "policy.npz"
EVALUATION_FILE = "evaluation.parquet"

# Names of the built-in problems' controls (a custom model may set `control_names`).
CONTROL_NAMES = {
    "burgers": ("U1", "U2"),
    "allen_cahn": ("T_A", "h_A", "T_B", "h_B"),
    "cahn_hilliard": ("T_A", "h_A", "T_B", "h_B"),
}


# ---- layout of a problem's state, for plots and readers ---------------------


def control_names(problem: Any) -> list[str]:
    names = getattr(problem, "control_names", None) or CONTROL_NAMES.get(getattr(problem, "name", ""))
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


def _metadata(fmt: str, **items: Any) -> dict[bytes, bytes]:
    meta = {"format": fmt}
    for key, value in items.items():
        meta[key] = value if isinstance(value, str) else json.dumps(value)
    return {k.encode(): v.encode() for k, v in meta.items()}


def iterations_schema() -> pa.Schema:
    fields = [
        pa.field("iteration", pa.int32(), nullable=False),
        pa.field("cost", pa.float64(), nullable=False),
        pa.field("relative_decrease", pa.float64(), nullable=False),
        pa.field("modes", pa.int32(), nullable=False),
        pa.field("energy_captured", pa.float64(), nullable=False),
        pa.field("pairs", pa.int32(), nullable=False),
        pa.field("step", pa.float64(), nullable=False),
        pa.field("mu", pa.float64(), nullable=False),
        pa.field("workers", pa.int32(), nullable=False),
    ]
    fields += [pa.field(f"seconds_{phase}", pa.float64(), nullable=False) for phase in PHASES]
    return pa.schema(fields)


def iterations_table(run_config, result) -> pa.Table:
    records = result.records
    columns: dict[str, list] = {name: [] for name in iterations_schema().names}
    for r in records:
        for name in ("iteration", "cost", "relative_decrease", "modes", "energy_captured", "pairs", "step", "mu", "workers"):
            columns[name].append(getattr(r, name))
        for phase in PHASES:
            columns[f"seconds_{phase}"].append(float(r.seconds.get(phase, 0.0)))
    schema = iterations_schema().with_metadata(
        _metadata(
            ITERATIONS_FORMAT,
            problem=run_config.problem,
            basis=run_config.solver.basis,
            initial_cost=float(result.initial_cost),
            final_cost=float(result.final_cost),
            stop_reason=result.stop_reason,
            phases=list(PHASES),
        )
    )
    return pa.Table.from_pydict(columns, schema=schema)


def stage_costs(problem: Any, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """Cost of each step [T+1]: q w |x_t - g|^2 + r |u_t|^2 for t < T, qT w |x_T - g|^2 at T (they sum to J)."""
    err = states - problem.goal
    out = state_weights(problem.cost, problem.horizon) * np.einsum("ti,ti->t", err, err)
    out[:-1] += problem.cost.r * np.einsum("ti,ti->t", controls, controls)
    return out


def trajectory_schema(n_x: int, n_u: int) -> pa.Schema:
    return pa.schema(
        [
            pa.field("t", pa.int32(), nullable=False),
            pa.field("x", pa.list_(pa.float64(), n_x), nullable=False),
            pa.field("u", pa.list_(pa.float64(), n_u), nullable=True),
            pa.field("cost_t", pa.float64(), nullable=False),
        ]
    )


def trajectory_table(run_config, problem, result) -> pa.Table:
    states, controls = np.asarray(result.states, dtype=float), np.asarray(result.controls, dtype=float)
    horizon, n_u = controls.shape
    n_x = states.shape[1]
    x = pa.FixedSizeListArray.from_arrays(pa.array(states.reshape(-1), pa.float64()), n_x)
    u_values = np.concatenate([controls.reshape(-1), np.zeros(n_u)])
    mask = pa.array([False] * horizon + [True])
    u = pa.FixedSizeListArray.from_arrays(pa.array(u_values, pa.float64()), n_u, mask=mask)
    cost = problem.cost
    schema = trajectory_schema(n_x, n_u).with_metadata(
        _metadata(
            TRAJECTORY_FORMAT,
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
        why = "no iteration was accepted" if not any(r.step > 0 for r in result.records) else "this session accepted no iteration (a resume with nothing left to do?)"
        note = f"{why}, so the policy has no feedback gains (K = 0)"
        if not identity:
            basis = np.zeros((n_x, 0))
    p = n_x if basis is None else basis.shape[1]
    K = np.zeros((horizon, n_u, p)) if gains is None else np.asarray(gains.K, dtype=float)
    k = np.zeros((horizon, n_u)) if gains is None else np.asarray(gains.k, dtype=float)
    policy = FeedbackPolicy(
        K=K,
        k=k,
        u_bar=np.asarray(result.controls, dtype=float),
        x_bar=np.asarray(result.states, dtype=float),
        Phi=None if basis is None else np.asarray(basis, dtype=float),
        problem=run_config.problem,
        goal=np.asarray(problem.goal, dtype=float),
    )
    return policy, note


def policy_arrays(policy: FeedbackPolicy, feedback: bool) -> dict[str, np.ndarray]:
    arrays = policy.to_arrays()
    arrays["feedback"] = np.array(feedback)
    return arrays


# ---- writing -----------------------------------------------------------------


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_parquet(table: pa.Table, path: Path) -> Path:
    tmp = _tmp(path)
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


def write_npz(arrays: dict[str, np.ndarray], path: Path) -> Path:
    tmp = _tmp(path)
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)
    return path


def write_all(out_dir, run_config, problem, result) -> dict[str, Path]:
    """Write iterations.parquet, trajectory.parquet, policy.npz and the plots into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {
        "iterations": write_parquet(iterations_table(run_config, result), out_dir / ITERATIONS_FILE),
        "trajectory": write_parquet(trajectory_table(run_config, problem, result), out_dir / TRAJECTORY_FILE),
    }
    policy, note = policy_from_result(run_config, problem, result)
    if note:
        log.warning("policy.npz: %s", note)
    written["policy"] = write_npz(policy_arrays(policy, note is None), out_dir / POLICY_FILE)
    try:
        from . import plots
    except ImportError:
        log.warning("matplotlib is not installed: no plots (pip install 'roilqr-dist[plot]', then `roilqr plot %s`)", out_dir)
        return written
    try:
        for path in plots.draw_all(load(out_dir), out_dir):
            written[path.stem] = path
    except Exception as exc:  # a plot must never cost the run its results
        log.warning("plots failed (%s: %s); the data files are written, retry with `roilqr plot %s`", type(exc).__name__, exc, out_dir)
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
    modes: np.ndarray | None = None  # [n_x, p]; None for the identity basis
    evaluation: dict[str, Any] | None = None


def _meta(schema: pa.Schema) -> dict[str, str]:
    return {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}


def decode_metadata(value: str) -> Any:
    """A metadata value: JSON for numbers, lists, objects, booleans and null; anything else is a plain string."""
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def _read_table(path: Path, fmt: str) -> tuple[pa.Table, dict[str, str]]:
    if not path.exists():
        raise ConfigError(f"{path.parent} has no {path.name} (is it a results directory of `roilqr run`?)")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise ConfigError(f"cannot read {path} ({exc})") from None
    meta = _meta(table.schema)
    if meta.get("format") != fmt:
        raise ConfigError(f"{path} has format {meta.get('format')!r}, expected {fmt}")
    return table, meta


def fixed_list_to_numpy(column: pa.ChunkedArray | pa.Array, width: int) -> np.ndarray:
    """A fixed_size_list<double>[width] column as a [rows, width] array (null rows become NaN)."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    out = np.full((len(arr), width), np.nan)
    valid = ~np.asarray(arr.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    values = arr.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
    out[valid] = values if len(values) == valid.sum() else values[valid]
    return out


def load(directory) -> RunFiles:
    directory = Path(directory)
    it_table, it_meta = _read_table(directory / ITERATIONS_FILE, ITERATIONS_FORMAT)
    tr_table, tr_meta = _read_table(directory / TRAJECTORY_FILE, TRAJECTORY_FORMAT)
    n_x, n_u = int(tr_meta["n_x"]), int(tr_meta["n_u"])
    states = fixed_list_to_numpy(tr_table.column("x"), n_x)
    controls = fixed_list_to_numpy(tr_table.column("u"), n_u)[:-1]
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
    policy_path = directory / POLICY_FILE
    if policy_path.exists():
        with np.load(policy_path, allow_pickle=False) as data:
            if str(data["format"]) != POLICY_FORMAT:
                raise ConfigError(f"{policy_path} has format {str(data['format'])!r}, expected {POLICY_FORMAT}")
            files.goal = data["goal"] if "goal" in data.files else None
            files.modes = None if bool(data["identity"]) else data["Phi"]
    eval_path = directory / EVALUATION_FILE
    if eval_path.exists():
        files.evaluation = read_evaluation(eval_path)
    return files


def read_evaluation(path: Path) -> dict[str, Any]:
    from .evaluate import EVALUATION_FORMAT

    table, meta = _read_table(path, EVALUATION_FORMAT)
    out: dict[str, Any] = {name: table.column(name).to_numpy() for name in table.column_names}
    out["meta"] = {k: decode_metadata(v) for k, v in meta.items()}
    return out


def replot(directory) -> list[Path]:
    """`roilqr plot DIR`: redraw every plot from the files in DIR."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ConfigError(f"no results directory {str(directory)!r}")
    files = load(directory)
    try:
        from . import plots
    except ImportError:
        raise RoilqrError("matplotlib is not installed; pip install 'roilqr-dist[plot]'") from None
    paths = plots.draw_all(files, directory)
    if files.evaluation is not None:
        paths.append(plots.evaluation(files.evaluation, directory / "evaluation.png", files.problem))
    print(f"{len(paths)} plots in {directory}: {', '.join(p.name for p in paths)}")
    return paths
