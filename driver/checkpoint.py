"""Atomic per-iteration checkpoints: enough to continue a run bit-exactly.

One JSON file holds the resolved config, the nominal controls, the
regularisation, the iteration count (which is also the position of the keyed
random streams) and the records.  JSON floats round-trip exactly (repr), and
write-then-rename means a killed driver never leaves a half-written file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from roilqr_dist.config import RunConfig, from_dict
from roilqr_dist.errors import ConfigError
from roilqr_dist.solver import IterationRecord, LoopState

CHECKPOINT = "checkpoint.json"
FORMAT = "roilqr-checkpoint/1"


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def read_json(path: Path, missing: str, prefix: str = "") -> dict[str, Any]:
    """Parse a JSON file, turning a missing or corrupt file into a one-line ConfigError."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{prefix}{missing}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{prefix}{path} is not valid JSON ({exc})") from None


def save(out_dir: Path, run_config: RunConfig, state: LoopState, meta: dict[str, Any] | None = None) -> Path:
    payload = {
        "format": FORMAT,
        "config": run_config.to_dict(),
        "iteration": state.iteration,
        "rng": {"seed": run_config.solver.seed, "next_iteration": state.iteration},
        "controls": state.controls.tolist(),
        "mu": state.mu,
        "initial_cost": state.initial_cost,
        "seconds": state.seconds,
        "records": [r.to_dict() for r in state.records],
        "meta": meta or {},
    }
    path = Path(out_dir) / CHECKPOINT
    atomic_write_text(path, json.dumps(payload, indent=1))
    return path


def load(out_dir: Path) -> tuple[RunConfig, LoopState, dict[str, Any]]:
    path = Path(out_dir) / CHECKPOINT
    payload = read_json(path, f"no {CHECKPOINT} in {str(out_dir)!r}", "--resume: ")
    if payload.get("format") != FORMAT:
        raise ConfigError(f"--resume: {path} has format {payload.get('format')!r}, expected {FORMAT}")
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
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"--resume: {path} is incomplete or damaged ({type(exc).__name__}: {exc})") from None
    return run_config, state, payload.get("meta", {})
