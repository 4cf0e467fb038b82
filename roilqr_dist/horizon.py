"""A model seen from another start: the sub-problem a receding-horizon replan solves.

A replan at time t0 re-solves the model's problem from the observed state x
over the steps left.  :class:`SubProblem` is that problem for any model, with
no change to the model: the same simulator, goal and cost, another ``x0`` and
``horizon``.  Two horizons (:class:`HorizonSpec`):

- shrinking (``window = False``): H = T - t0 steps, the terminal weight stays
  at the model's final time T;
- window (``window = True``): H steps ahead of t0, the terminal weight at
  t0 + H and the goal held, so a controller can regulate past T.

An optional additive ``offset`` d (the spec's, [n_x]) makes every model step
x_{s+1} = f(x_s, u_s) + d: an offset-free MPC's estimate of the model's
one-step error on the plant, held constant over the sub-problem's horizon.
Optional ``fields`` (``((name, value), ...)``) are the model's problem fields
with other values: an adaptive controller's estimates of the plant's
parameters (:mod:`roilqr_dist.estimate`); the view's model is built with them.

The protocol's dynamics and costs are time-invariant (``step`` takes no t, the
goal and weights are constants), so a step t of the sub-problem is step t0 + t
of the model and nothing else needs shifting; ``t0`` is kept on the view for
models and records that read it.  This is the one place the time shift lives.

A Ray worker rebuilds a view from plain data (``RunConfig.to_dict()`` plus
``{"view": HorizonSpec.to_dict()}``, see :func:`build_problem`), as it builds a
problem today; no model object is pickled.  Pure numpy: never imports Ray.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import config as _config
from . import validation as v
from .errors import ConfigError
from .problems.base import Problem

VIEW_KEY = "view"  # the key of a run-config dict that carries a HorizonSpec


@dataclass(frozen=True)
class HorizonSpec:
    """Where a sub-problem starts (state ``x0`` at time ``t0``) and how many steps it looks ahead."""

    x0: tuple[float, ...]
    t0: int
    horizon: int
    window: bool = False
    offset: tuple[float, ...] | None = None  # d added to every model step (None: the model's own steps)
    fields: tuple[tuple[str, float], ...] | None = None  # problem fields with other values (None: the model's)

    def __post_init__(self) -> None:
        v.positive_int("t0", self.t0, 0)
        v.positive_int("horizon", self.horizon, 1)

    @classmethod
    def of(
        cls,
        x0: np.ndarray,
        t0: int,
        horizon: int,
        window: bool = False,
        offset: np.ndarray | None = None,
        fields: Sequence[tuple[str, float]] | None = None,
    ) -> HorizonSpec:
        return cls(
            _floats(x0), int(t0), int(horizon), bool(window), None if offset is None else _floats(offset),
            _fields(fields),
        )  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """Plain data (floats round-trip exactly through JSON and Ray's serialiser)."""
        offset = None if self.offset is None else list(self.offset)
        fields = None if self.fields is None else [[k, v] for k, v in self.fields]
        return {
            "x0": list(self.x0), "t0": self.t0, "horizon": self.horizon, "window": self.window, "offset": offset,
            "fields": fields,
        }  # fmt: skip

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> HorizonSpec:
        offset = data.get("offset")
        return cls(
            _floats(data["x0"]), int(data["t0"]), int(data["horizon"]), bool(data["window"]),
            None if offset is None else _floats(offset), _fields(data.get("fields")),
        )  # fmt: skip


def _fields(fields: Any) -> tuple[tuple[str, float], ...] | None:
    return None if not fields else tuple((str(k), float(v)) for k, v in fields)


def _floats(values: Any) -> tuple[float, ...]:
    return tuple(float(a) for a in np.asarray(values, dtype=float).ravel())


def steps_left(model_horizon: int, t0: int, window: int | None) -> int:
    """H of a replan at t0: T - t0 (shrinking), or the window length."""
    return int(window) if window else model_horizon - t0


class SubProblem(Problem):
    """``base`` from state ``spec.x0`` at time ``spec.t0`` over ``spec.horizon`` steps (same simulator and cost)."""

    def __init__(self, base: Problem, spec: HorizonSpec) -> None:
        x0 = np.asarray(spec.x0, dtype=float)
        if x0.shape != (base.n_x,):
            raise ConfigError(
                f"{base.name}: a sub-problem's start state has {x0.size} entries, the model n_x = {base.n_x}"
            )
        if not spec.window and spec.t0 + spec.horizon != base.horizon:
            raise ConfigError(
                f"{base.name}: a shrinking horizon from t0 = {spec.t0} has {base.horizon - spec.t0} steps, "
                f"got {spec.horizon}"
            )
        self.offset = None if spec.offset is None else np.asarray(spec.offset, dtype=float)
        if self.offset is not None and self.offset.shape != (base.n_x,):
            raise ConfigError(
                f"{base.name}: a sub-problem's offset has {self.offset.size} entries, the model n_x = {base.n_x}"
            )
        config = getattr(base, "config", None)
        for name, value in spec.fields or ():
            if config is not None and getattr(config, name, value) != value:
                raise ConfigError(
                    f"{base.name}: a view with {name} = {value!r} needs its model built with it (base_problem)"
                )
        self.base, self.spec, self.t0 = base, spec, spec.t0
        self.config = getattr(base, "config", None)
        self.name = base.name
        self.n_x, self.n_u, self.horizon = base.n_x, base.n_u, spec.horizon
        self.x0, self.goal, self.cost = x0, base.goal, base.cost
        self.control_names = getattr(base, "control_names", None)
        for attr in ("grid", "grid_shape", "u_min", "u_max"):
            if hasattr(base, attr):
                setattr(self, attr, getattr(base, attr))

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        nxt = self.base.step(states, controls)
        return nxt if self.offset is None else nxt + self.offset

    def stability_limit(self) -> float | None:
        return self.base.stability_limit()


def view(base: Problem, spec: HorizonSpec | None) -> Problem:
    """``base`` itself (no spec), or its sub-problem."""
    return base if spec is None else SubProblem(base, spec)


def base_problem(run_config: Mapping[str, Any], fields: Sequence[tuple[str, float]] | None = None) -> Problem:
    """The model of a run-config dict (its view left out), with ``fields`` changed when there are any."""
    data = {k: v for k, v in run_config.items() if k != VIEW_KEY}
    if fields:
        data["problem_config"] = {**data["problem_config"], **dict(fields)}
    return _config.from_dict(data).build_problem()


def build_problem(run_config: Mapping[str, Any]) -> Problem:
    """The problem of a run-config dict, seen through its ``"view"`` entry when it has one (what a worker builds)."""
    data = run_config.get(VIEW_KEY)
    spec = None if data is None else HorizonSpec.from_dict(data)
    return view(base_problem(run_config, None if spec is None else spec.fields), spec)


__all__ = ["VIEW_KEY", "HorizonSpec", "SubProblem", "base_problem", "build_problem", "steps_left", "view"]
