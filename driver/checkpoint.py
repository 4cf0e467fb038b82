"""Atomic per-iteration checkpoints: enough to continue a run bit-exactly.

One JSON file holds the resolved config, the nominal controls, the
regularisation, the iteration count and the records.  The iteration count is
also the position of every keyed random stream (perturbations are drawn from
(seed, iteration, t)), so nothing else about the random state needs saving.
JSON floats round-trip exactly (repr), and the atomic writer of
:mod:`driver.formats` means a killed driver never leaves a half-written file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from roilqr_dist.adaptive import BasisState
from roilqr_dist.config import RunConfig, from_dict
from roilqr_dist.errors import ConfigError
from roilqr_dist.solver import IterationRecord, LoopState

from .formats import CHECKPOINT_FILE, CHECKPOINT_FORMAT, read_json, write_json
from .storage import open_dir


def save(out_dir: Path, run_config: RunConfig, state: LoopState) -> Path:
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": run_config.to_dict(),
        "iteration": state.iteration,
        "controls": state.controls.tolist(),
        "mu": state.mu,
        "initial_cost": state.initial_cost,
        "seconds": state.seconds,
        "records": [r.to_dict() for r in state.records],
        "simulations": state.simulations,
        "rollout_calls": state.rollout_calls,
        "feed_forward": None
        if state.feed_forward is None
        else state.feed_forward.tolist(),  # box-QP warm start (limits only)
        "basis_memory": [m.tolist() for m in state.basis_state.memory],  # the adaptation's remembered trajectories
        "basis_level": state.basis_state.level,
    }
    return write_json(open_dir(out_dir) / CHECKPOINT_FILE, payload, indent=1)


def load(out_dir: Path) -> tuple[RunConfig, LoopState]:
    path = open_dir(out_dir) / CHECKPOINT_FILE
    payload = read_json(path, f"no {CHECKPOINT_FILE} in {str(out_dir)!r}", "--resume: ")
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"--resume: {path} has format {payload.get('format')!r}, expected {CHECKPOINT_FORMAT}")
    try:
        run_config = from_dict(payload["config"])
        state = LoopState(
            iteration=int(payload["iteration"]),
            controls=np.asarray(payload["controls"], dtype=float),
            mu=float(payload["mu"]),
            initial_cost=float(payload["initial_cost"]),
            records=[IterationRecord(**r) for r in payload["records"]],
            seconds=float(payload["seconds"]),
        )
        state.simulations.update({k: int(v) for k, v in payload.get("simulations", {}).items()})
        state.rollout_calls = int(payload.get("rollout_calls", 0))
        if payload.get("feed_forward") is not None:
            state.feed_forward = np.asarray(payload["feed_forward"], dtype=float)
        state.basis_state = BasisState(
            tuple(np.asarray(m, dtype=float) for m in payload.get("basis_memory", [])),
            int(payload.get("basis_level", 0)),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"--resume: {path} is incomplete or damaged ({type(exc).__name__}: {exc})") from None
    return run_config, state
