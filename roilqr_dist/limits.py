"""Actuator limits as problem data: u_min <= u_t <= u_max, per control.

Why a layer of its own: every actuator saturates, whichever model it drives,
so the limits must be settable for every problem (built-in or a user's) with
no change to the model's code.  They are the solver fields ``u_min`` and
``u_max`` (a number for all controls or a list of n_u numbers; unset = the
model's own default); a model may declare defaults as optional attributes
``u_min`` / ``u_max`` of the built problem, which the fields override.
Unbounded is -inf / inf, and with no finite bound at all the solver runs its
unconstrained code path, bit for bit.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError

FIELDS = ("u_min", "u_max")
INFINITIES = {"inf": math.inf, "+inf": math.inf, "-inf": -math.inf}  # the spelling of TOML and of our JSON files
Bound = float | tuple[float, ...]


def coerce(name: str, value: Any) -> Bound | None:
    """A TOML/CLI value as a number or a tuple of numbers; strings, booleans and NaN are refused by index."""
    if value is None:
        return None
    if isinstance(value, (list, tuple, np.ndarray)):
        if len(value) == 0:
            raise ConfigError(f"{name} must be a number or a list of n_u numbers, got an empty list")
        return tuple(_number(f"{name}[{i}]", item) for i, item in enumerate(value))
    return _number(name, value)


def json_safe(solver_fields: dict[str, Any]) -> dict[str, Any]:
    """The u_min / u_max fields with infinities as the strings "inf" / "-inf" (JSON has no infinity; :func:`coerce`
    reads them back)."""
    out = dict(solver_fields)
    for name in FIELDS:
        value = out.get(name)
        if isinstance(value, tuple):
            out[name] = [_json_number(x) for x in value]
        elif value is not None:
            out[name] = _json_number(value)
    return out


def _json_number(x: float) -> float | str:
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _number(label: str, value: Any) -> float:
    if isinstance(value, str) and value.strip().lower() in INFINITIES:
        return INFINITIES[value.strip().lower()]
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{label} must be a number (or -inf / inf), got {value!r}")
    if math.isnan(value):
        raise ConfigError(f"{label} is NaN; give a number, or -inf / inf for no limit")
    return float(value)


@dataclass(frozen=True)
class Limits:
    """Per-control bounds [n_u]; -inf / inf where a side is unbounded."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    @property
    def n_u(self) -> int:
        return len(self.lower)

    @property
    def bounded(self) -> bool:
        """Any finite bound at all (otherwise the unconstrained code path runs)."""
        return any(math.isfinite(x) for x in self.lower + self.upper)

    @property
    def lower_array(self) -> np.ndarray:
        return np.array(self.lower, dtype=float)

    @property
    def upper_array(self) -> np.ndarray:
        return np.array(self.upper, dtype=float)

    def clip(self, controls: np.ndarray) -> np.ndarray:
        """Controls [..., n_u] clamped into the box (the same array values when unbounded)."""
        if not self.bounded:
            return controls
        return np.minimum(np.maximum(controls, self.lower_array), self.upper_array)

    def step_box(self, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds [T, n_u] on the update du_t around nominal controls: [u_min - ubar_t, u_max - ubar_t]."""
        return self.lower_array - controls, self.upper_array - controls

    def at_limit(self, controls: np.ndarray) -> int:
        """How many entries of ``controls`` sit exactly on a bound."""
        if not self.bounded:
            return 0
        return int(np.count_nonzero((controls == self.lower_array) | (controls == self.upper_array)))

    def contains(self, controls: np.ndarray) -> bool:
        return bool(np.all((controls >= self.lower_array) & (controls <= self.upper_array)))

    def describe(self) -> str:
        """``u_min = 0, u_max = inf`` (one number when a side is the same for every control, else the list)."""

        def side(values):
            return f"{values[0]:g}" if len(set(values)) == 1 else "[" + ", ".join(f"{x:g}" for x in values) + "]"

        return f"u_min = {side(self.lower)}, u_max = {side(self.upper)}"

    def to_json(self) -> dict[str, list[float | None]]:
        """JSON-safe form: null for an unbounded side (JSON has no infinity)."""

        def side(values):
            return [x if math.isfinite(x) else None for x in values]

        return {"u_min": side(self.lower), "u_max": side(self.upper)}

    @classmethod
    def unbounded(cls, n_u: int) -> Limits:
        return cls((-math.inf,) * n_u, (math.inf,) * n_u)


def _per_control(name: str, value: Bound | None, n_u: int, default: float, where: str) -> tuple[float, ...]:
    if value is None:
        return (default,) * n_u
    if isinstance(value, tuple):
        if len(value) != n_u:
            raise ConfigError(
                f"{name}{where} has {len(value)} entries; the problem has n_u = {n_u} controls (give one number or "
                f"{n_u})"
            )
        return value
    return (value,) * n_u


def resolve(problem: Any, u_min: Bound | None = None, u_max: Bound | None = None) -> Limits:
    """The limits of a run: the fields ``u_min`` / ``u_max`` where set, else the model's own attributes, else
    unbounded."""
    n_u = int(problem.n_u)
    sides = []
    for name, field_value, default in (("u_min", u_min, -math.inf), ("u_max", u_max, math.inf)):
        where = ""
        if field_value is None:
            field_value = getattr(problem, name, None)
            if field_value is not None:
                where = " (the model's default)"
                field_value = coerce(f"{name}{where}", field_value)
        sides.append(_per_control(name, field_value, n_u, default, where))
    lower, upper = sides
    origin = {
        name: " (the model's default)" if value is None and getattr(problem, name, None) is not None else ""
        for name, value in (("u_min", u_min), ("u_max", u_max))
    }
    for i, (lo, hi) in enumerate(zip(lower, upper, strict=True)):
        if not lo < hi:
            raise ConfigError(
                f"u_min[{i}] = {lo:g}{origin['u_min']} must be below u_max[{i}] = {hi:g}{origin['u_max']} (control {i})"
            )
    return Limits(lower, upper)
