"""Files of a control run (``roilqr control``): its checkpoint, control.json, control.parquet and control.png.

It also holds the plant's config (:func:`plant_config`, :func:`check_plant`).

A control run's location (a directory or store URI, :mod:`driver.storage`) holds

- ``control-settings.json`` and ``control-first.npz`` (the model, plant and
  options; the first plan), written once the first plan exists;
- ``control-checkpoint.npz``: after each completed replan, the episode and
  time it was taken at, the plan and every mpc trajectory so far, written
  whole (one atomic object), so a killed run resumes from its last completed
  replan and ends with the same bits;
- the results, ``control.json`` last: ``{"settings", "modes": {mode: {"mean",
  "std", "costs"}}, "replans": {...}}`` (plant cost: the model's cost function
  on the plant's trajectory), ``control.parquet`` (``roilqr-control/1``: one
  row per (episode, mode, t)) and ``control.png``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from roilqr_dist.config import RunConfig, resolve
from roilqr_dist.cost import state_weights
from roilqr_dist.errors import ConfigError
from roilqr_dist.policy import FeedbackPolicy

from . import formats as f
from . import storage
from .results import read_summary

SETTINGS_FILE, FIRST_FILE, CHECKPOINT_FILE = "control-settings.json", "control-first.npz", "control-checkpoint.npz"
RESULT_FILE, TABLE_FILE, PLOT_FILE = "control.json", "control.parquet", "control.png"
CONTROL_FORMAT = "roilqr-control/1"
# The resume state's version: /2 since replans run without the basis adaptation and may fit fields.
SETTINGS_FORMAT = "roilqr-control-settings/2"
INFO = ("replanned", "replan_iterations", "replan_seconds", "pod_modes")  # per-step columns of an mpc episode
ESTIMATE_INFO = "estimate_simulations"  # then one column per estimated field, "estimate_<name>"
SIMULATIONS_AT, FIELDS_AT = len(INFO), len(INFO) + 1  # where the estimate's columns start in an mpc info array


def info_columns(estimate) -> tuple[str, ...]:
    """The per-step columns of an mpc episode: INFO, and with estimated fields their simulations and values."""
    return INFO + ((ESTIMATE_INFO, *(f"estimate_{name}" for name in estimate)) if estimate else ())


@dataclass(frozen=True)
class Plan:
    """A plan from time ``t0``: its feedback law (x_bar, u_bar, K, Phi) and how long it took."""

    t0: int
    policy: FeedbackPolicy
    iterations: int = 0
    seconds: float = 0.0
    cost: float = float("nan")  # the model's predicted cost of the plan

    def shifted_controls(self, t: int, length: int) -> np.ndarray:
        """u_bar from time t on, [length, n_u]; past the plan's end the last control is held."""
        u = self.policy.u_bar[t - self.t0 :]
        if u.shape[0] < length:
            u = np.vstack([u, np.repeat(u[-1:], length - u.shape[0], axis=0)])
        return u[:length].copy()


@dataclass
class Episodes:
    """The plant trajectories of one mode: states [E, S+1, n_x], controls [E, S, n_u], per-step info [E, S, k].

    info's columns are :func:`info_columns`: INFO, and with estimated fields 1 + their number more.
    """

    states: np.ndarray
    controls: np.ndarray
    info: np.ndarray
    costs: np.ndarray = field(default_factory=lambda: np.empty(0))


def plant_cost(model, states: np.ndarray, controls: np.ndarray) -> tuple[float, np.ndarray]:
    """The model's cost function on a plant trajectory: (J, stage costs [S+1]), terminal weight at the last step."""
    err = states - model.goal
    stages = state_weights(model.cost, controls.shape[0]) * np.einsum("ti,ti->t", err, err)
    stages[:-1] += model.cost.r * np.einsum("ti,ti->t", controls, controls)
    return float(stages.sum()), stages


def plant_config(model: RunConfig, plant: str | None, plant_set: Mapping[str, Any]) -> RunConfig:
    """The plant's config: the model's problem with ``plant_set`` fields changed, or another model by import path."""
    plant_set = dict(plant_set or {})
    if plant is None:
        fields = dataclasses.asdict(model.problem_config)
        unknown = sorted(set(plant_set) - set(fields))
        if unknown:
            raise ConfigError(
                f"plant_set: unknown plant field {unknown[0]!r} for {model.problem}; allowed: {', '.join(fields)}"
            )
        return resolve(model.problem, {**fields, **plant_set})
    return resolve(plant, plant_set)


def check_plant(model, plant) -> None:
    """A plant must have the model's n_x and n_u (one line otherwise)."""
    if (plant.n_x, plant.n_u) != (model.n_x, model.n_u):
        raise ConfigError(
            f"plant {plant.name} has (n_x, n_u) = {(plant.n_x, plant.n_u)}, the model {model.name} "
            f"{(model.n_x, model.n_u)}; a plant must match the model's state and control sizes"
        )


def mean_std(costs: np.ndarray) -> str:
    return f"{np.mean(costs):.6e} \u00b1 {np.std(costs, ddof=1) if len(costs) > 1 else 0.0:.3e}"


def summary(settings: dict[str, Any], modes: dict, first) -> dict[str, Any]:
    """control.json's content: settings, plant cost per mode, and the replans' count and timings."""
    out: dict[str, Any] = {"settings": settings, "modes": {}}
    for mode, ep in modes.items():
        costs = [float(c) for c in ep.costs]
        std = float(np.std(costs, ddof=1)) if len(costs) > 1 else 0.0
        out["modes"][mode] = {"mean": float(np.mean(costs)), "std": std, "costs": costs}
    replans = {"first_plan_seconds": first.seconds, "first_plan_iterations": first.iterations}
    if "mpc" in modes:
        info = modes["mpc"].info
        done = info[..., 0] > 0
        replans.update(
            count=int(done.sum()),
            mean_seconds=float(info[..., 2][done].mean()) if done.any() else math.nan,
            mean_iterations=float(info[..., 1][done].mean()) if done.any() else math.nan,
        )
        replans["seconds_ratio"] = replans["mean_seconds"] / first.seconds if first.seconds > 0 else math.nan
        # one model simulation per replan estimates the offset (on top of each replan's solve)
        replans["offset_simulations"] = replans["count"] if settings["options"].get("offset", False) else 0
        names = settings["options"].get("estimate") or []
        if names:
            last = [np.flatnonzero(done[e])[-1] if done[e].any() else None for e in range(done.shape[0])]
            replans["estimate"] = {
                "fields": list(names),
                "simulations": int(info[..., SIMULATIONS_AT].sum()),
                "final": [
                    None if j is None else {n: float(info[e, j, FIELDS_AT + i]) for i, n in enumerate(names)}
                    for e, j in enumerate(last)
                ],  # per episode: the last replan's estimate
            }
    out["replans"] = replans
    return out


def _is_run(model: Any) -> storage.RunStore | None:
    text = str(model)
    if "://" not in text and not Path(text).is_dir():
        return None
    store = storage.open_dir(text)
    return store if store.exists(storage.SUMMARY_FILE) else None


def open_model_run(model: Any):
    """(run config, first Plan) of a finished run's directory or URI, or None when ``model`` is not one."""
    if model is None or not isinstance(model, (str, os.PathLike)):
        return None
    directory = _is_run(model)
    if directory is None:
        return None
    run_config, data = read_summary(directory)
    policy = f.read_policy(directory / f.POLICY_FILE)
    iterations = len(data.get("records", []))
    return run_config, Plan(0, policy, iterations, float(data["seconds"]), float(data["final_cost"]))


def read_settings(resume: Any) -> dict[str, Any]:
    store = storage.open_run(resume)
    if not store.exists(SETTINGS_FILE):
        raise ConfigError(f"resume: {store.display} holds no control run ({SETTINGS_FILE} is missing)")
    settings = json.loads(store.read_text(SETTINGS_FILE))
    found = settings.get("format", "roilqr-control-settings/1")
    if found != SETTINGS_FORMAT:
        raise ConfigError(
            f"resume: {store.display} holds a control run of another version ({found}, this roilqr writes "
            f"{SETTINGS_FORMAT}); its replans cannot be continued to the same bits: start it again"
        )
    return settings


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _unpack(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
        return {key: arrays[key] for key in arrays.files}


def _plan_arrays(plan, prefix: str) -> dict[str, np.ndarray]:
    out = {f"{prefix}{k}": v for k, v in plan.policy.to_arrays().items()}
    out[f"{prefix}meta"] = np.array([plan.t0, plan.iterations, plan.seconds, plan.cost], dtype=float)
    return out


def _plan_from(arrays: dict[str, np.ndarray], prefix: str) -> Plan:
    policy = FeedbackPolicy.from_arrays({k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)})
    t0, iterations, seconds, cost = arrays[f"{prefix}meta"]
    return Plan(int(t0), policy, int(iterations), float(seconds), float(cost))


class ControlStore:
    """The checkpoint and result files of one control run."""

    def __init__(self, store: storage.RunStore, settings: dict[str, Any], created: bool) -> None:
        self.store, self.settings, self.created = store, settings, created

    @classmethod
    def open(cls, output: Any, settings: dict[str, Any]) -> ControlStore:
        local = "://" not in str(output) or str(output).startswith("file://")
        created = local and not Path(str(output).removeprefix("file://")).exists()
        store = storage.open_dir(output, create=True)
        if store.exists(SETTINGS_FILE) and json.loads(store.read_text(SETTINGS_FILE)) != _plain(settings):
            raise ConfigError(f"output: {store.display} holds another control run; resume it or choose another output")
        return cls(store, settings, created)

    def remove_if_empty(self) -> None:
        path = self.store.local_path
        if self.created and path is not None and path.is_dir() and not any(path.iterdir()):
            path.rmdir()

    def load_first(self):
        if not self.store.exists(FIRST_FILE):
            return None
        return _plan_from(_unpack(self.store.read_bytes(FIRST_FILE)), "first_")

    def save_first(self, plan) -> None:
        if not self.store.exists(FIRST_FILE):
            self.store.write_bytes(FIRST_FILE, _npz(_plan_arrays(plan, "first_")))
            self.store.write_text(SETTINGS_FILE, json.dumps(_plain(self.settings), indent=2))

    def save_mpc(self, episode: int, t: int, replans: int, plan, mpc) -> None:
        arrays = _plan_arrays(plan, "plan_")
        arrays.update(position=np.array([episode, t, replans]), states=mpc.states, controls=mpc.controls, info=mpc.info)
        self.store.write_bytes(CHECKPOINT_FILE, _npz(arrays))

    def load_mpc(self):
        """(episode, t, replans, plan, Episodes) of the last completed replan, or None."""
        if not self.store.exists(CHECKPOINT_FILE):
            return None
        arrays = _unpack(self.store.read_bytes(CHECKPOINT_FILE))
        episode, t, replans = (int(x) for x in arrays["position"])
        mpc = Episodes(arrays["states"].copy(), arrays["controls"].copy(), arrays["info"].copy())
        return episode, t, replans, _plan_from(arrays, "plan_"), mpc

    def write_results(self, result, model) -> str:
        table = control_table(result, model)
        self.store.write_bytes(TABLE_FILE, f.parquet_bytes(table))
        try:
            control_plot(result, model, self.store / PLOT_FILE)
        except ImportError:
            pass  # no matplotlib: the numbers are written
        data = _plain(result.summary())
        self.store.write_text(RESULT_FILE, json.dumps(data, indent=2))  # last: the run is complete
        return self.store.local_path or self.store.display


def _plain(data: Any) -> Any:
    """JSON-safe (tuples as lists, numpy scalars as numbers), as a file read back would be."""
    return json.loads(json.dumps(data, default=f.json_default))


def control_plot(result, model, path) -> None:
    """control.png: the plant cost of every episode per mode, and episode 0's distance to the goal over t."""
    from .plots import LINESTYLES, Figure, _save, _style

    with _style():
        fig = Figure(figsize=(11, 4.2))
        left, right = fig.subplots(1, 2)
        names = list(result.modes)
        for i, mode in enumerate(names):
            costs = result.modes[mode].costs
            left.scatter(np.full(len(costs), i), costs, s=14, alpha=0.7)
            left.errorbar(i + 0.15, np.mean(costs), yerr=np.std(costs), fmt="o", color="k", capsize=4)
            ep = result.modes[mode]
            dist = np.sqrt(model.cost.cell_volume * np.sum((ep.states[0] - model.goal) ** 2, axis=1))
            right.plot(np.arange(len(dist)), dist, LINESTYLES[i % len(LINESTYLES)], label=mode)
        left.set_xticks(range(len(names)), names)
        left.set_ylabel("plant cost J")
        left.set_title(f"plant cost, {len(next(iter(result.modes.values())).costs)} episode(s)")
        right.set_xlabel("t")
        right.set_ylabel("|x_t - goal| (grid norm)")
        right.set_title("episode 0: plant state against the goal")
        right.legend()
        fig.tight_layout()
        _save(fig, path)


def control_schema(n_u: int, estimate: list[str] | tuple[str, ...] = ()) -> pa.Schema:
    """roilqr-control/1; with estimated fields, a nullable float column ``estimate_<name>`` for each."""
    return pa.schema(
        [
            pa.field("episode", pa.int32(), nullable=False),
            pa.field("mode", pa.string(), nullable=False),
            pa.field("t", pa.int32(), nullable=False),
            pa.field("stage_cost", pa.float64(), nullable=False),
            pa.field("u", pa.list_(pa.float64(), n_u)),  # null at t = S (no control after the last state)
            pa.field("replanned", pa.bool_(), nullable=False),
            pa.field("replan_iterations", pa.int32(), nullable=False),
            pa.field("replan_seconds", pa.float64(), nullable=False),
            pa.field("pod_modes", pa.int32(), nullable=False),
        ]
        + [pa.field(column, pa.float64()) for column in info_columns(estimate)[FIELDS_AT:]]
    )


def control_table(result, model) -> pa.Table:
    """One row per (episode, mode, t), t = 0..S: the stage cost q w |x_t - g|^2 + r |u_t|^2 and the replan facts."""
    names = result.settings["options"].get("estimate") or []
    columns: dict[str, list] = {name: [] for name in control_schema(1, names).names}
    for mode, ep in result.modes.items():
        e_count, steps, n_u = ep.controls.shape
        modes_default = 0 if mode == "open_loop" else result.first_plan.policy.p
        for e in range(e_count):
            _, stages = plant_cost(model, ep.states[e], ep.controls[e])
            info = np.vstack([ep.info[e], np.zeros((1, ep.info.shape[2]))])
            columns["episode"] += [e] * (steps + 1)
            columns["mode"] += [mode] * (steps + 1)
            columns["t"] += list(range(steps + 1))
            columns["stage_cost"] += [float(s) for s in stages]
            columns["u"] += [list(map(float, u)) for u in ep.controls[e]] + [None]
            columns["replanned"] += [bool(x) for x in info[:, 0]]
            columns["replan_iterations"] += [int(x) for x in info[:, 1]]
            columns["replan_seconds"] += [float(x) for x in info[:, 2]]
            pods = info[:, 3] if mode == "mpc" else np.full(steps + 1, modes_default)
            columns["pod_modes"] += [int(x) for x in pods]
            for i, column in enumerate(info_columns(names)[FIELDS_AT:]):  # the estimate a replan used, else null
                values = info[:, FIELDS_AT + i] if mode == "mpc" else np.zeros(steps + 1)
                fitted = info[:, 0] > 0 if mode == "mpc" else np.zeros(steps + 1, dtype=bool)
                columns[column] += [float(v) if ok else None for v, ok in zip(values, fitted, strict=True)]
    n_u = next(iter(result.modes.values())).controls.shape[2]
    meta = f.metadata(CONTROL_FORMAT, problem=result.settings["model"]["problem"])
    schema = control_schema(n_u, names).with_metadata(meta)
    return pa.Table.from_pydict(columns, schema=schema)


__all__ = ["ControlStore", "control_plot", "control_table", "open_model_run", "read_settings", "summary"]
