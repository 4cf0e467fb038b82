"""Small checks that turn bad config values into one-line ConfigErrors."""

from __future__ import annotations

import math

from .errors import ConfigError


def _number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def positive(name: str, value: float) -> None:
    if not (_number(value) and value > 0):
        raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")


def non_negative(name: str, value: float) -> None:
    if not (_number(value) and value >= 0):
        raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")


def positive_int(name: str, value: int, minimum: int = 1) -> None:
    if not is_int(value, minimum):
        raise ConfigError(f"{name} must be an integer >= {minimum}, got {value!r}")


def is_int(value: object, minimum: int = 0) -> bool:
    """Whether ``value`` is an integer (not a bool) >= ``minimum``: the test behind :func:`positive_int`."""
    return not isinstance(value, bool) and isinstance(value, int) and value >= minimum


def optional_int(name: str, value: int | None, minimum: int = 1) -> None:
    """None (a default chosen later), or an integer >= ``minimum``."""
    if value is not None and not is_int(value, minimum):
        raise ConfigError(f"{name} must be an integer >= {minimum} or None, got {value!r}")


def one_of(name: str, value: object, allowed: tuple) -> None:
    if value not in allowed:
        raise ConfigError(f"{name} must be one of {', '.join(map(str, allowed))}; got {value!r}")


def stable_dt(dt: float, limit: float, why: str) -> None:
    """Refuse a substep that breaks the explicit scheme's linear stability bound."""
    if dt > limit:
        raise ConfigError(
            f"dt = {dt:g} exceeds the explicit-Euler stability limit {limit:.6g} ({why}); use dt <= {limit:.6g}"
        )


def step_and_cost(cfg) -> None:
    """The fields every built-in problem has: substeps K, horizon T, weights q, qT >= 0 and r > 0."""
    positive_int("K", cfg.K)
    positive_int("T", cfg.T)
    non_negative("q", cfg.q)
    non_negative("qT", cfg.qT)
    positive("r", cfg.r)
