"""The initial guess U_0 of a run: random from its seed, zeros, or a saved sequence, inside the actuator limits."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .config import SolverConfig
from .errors import ConfigError
from .problems.base import Problem
from .rollouts import INIT_STREAM, stream


def initial_controls(problem: Problem, cfg: SolverConfig) -> np.ndarray:
    """U_0 projected into the actuator limits (see :func:`projected_initial`)."""
    return projected_initial(problem, cfg)[0]


def projected_initial(problem: Problem, cfg: SolverConfig) -> tuple[np.ndarray, int]:
    """U_0 clamped into the actuator limits, and how many of its entries the clamp changed."""
    raw = _raw_initial(problem, cfg)
    clipped = cfg.limits(problem).clip(raw)
    return clipped, int(np.count_nonzero(clipped != raw))


def _raw_initial(problem: Problem, cfg: SolverConfig) -> np.ndarray:
    """U_0: N(0, init_std^2) from the run's seed, zeros, or a saved sequence."""
    shape = (problem.horizon, problem.n_u)
    if cfg.init == "random":
        return stream(cfg.seed, INIT_STREAM).standard_normal(shape) * cfg.init_std
    if cfg.init == "zeros":
        return np.zeros(shape)
    path = Path(cfg.init)
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                key = "controls" if "controls" in data else "u_bar" if "u_bar" in data else None
                if key is None:
                    raise ConfigError(f"init: {path} has no 'controls' or 'u_bar' array")
                controls = data[key]
        else:
            controls = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"init: cannot read control sequence {str(path)!r} ({exc})") from None
    if controls.shape != shape or not np.all(np.isfinite(controls)):
        raise ConfigError(f"init: {path} holds shape {controls.shape}, expected finite {shape} (T, n_u)")
    return np.array(controls, dtype=float)
