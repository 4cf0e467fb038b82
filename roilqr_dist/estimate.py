"""Online estimates of a model's fields from the plant's observed transitions (adaptive receding-horizon control).

What a receding-horizon controller learns from the plant's transitions, in two forms:

- :func:`offset_estimate`, the model's last one-step error d, which an
  offset-free replan adds to every model step (right for an error that
  persists along the path);
- :func:`fit_fields`, new values of named model fields.

A plant "known to ±20 %" is the model with other values of some fields (a
viscosity, a reaction rate).  A replan of the model alone has nothing the
first plan's feedback law lacks but second-order terms, and the constant
offset is wrong for an error the dynamics damp (a viscosity mismatch).  What
fits both is to re-estimate the named fields: before each replan, nonlinear
least squares over every transition observed so far,

    theta_hat = argmin_theta  sum_s | x_{s+1} - f_theta(x_s, u_s) |^2,

one batched model step of the s = 0..t-1 rows per residual evaluation, from
the model's own values (not the previous estimate, so a resumed run refits
the same numbers).  Each field stays within a factor of 10 of the model's
value, on its side of zero; a field that is 0, an integer or not a number
cannot be estimated (one line).  Pure numpy/scipy on the driver: the
estimate is the same bits serially and on any number of workers.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import numpy as np

from .config import RunConfig
from .errors import ConfigError, SimulationError

Fields = tuple[tuple[str, float], ...]  # (name, value) pairs: plain data, hashable, JSON- and Ray-safe
BOUND_FACTOR = 10.0  # an estimate stays within [value / 10, value * 10] of the model's value


def offset_estimate(model, states: np.ndarray, controls: np.ndarray, t: int) -> np.ndarray:
    """The model's last one-step error on the plant, d = x_t - f(x_{t-1}, u_{t-1}) (one model simulation).

    A replan adds d to every model step, held constant over its horizon: the standard constant-disturbance
    model of offset-free MPC, right for an error that persists (a reaction-rate mismatch); one the
    dynamics damp (a viscosity mismatch) it overpredicts (docs/control.md).  d holds the last noise draw
    too: an exponential average of the estimates (weights 0.5, 0.2) was measured and did no better.
    Exactly 0 when plant = model without noise (f is deterministic).
    """
    return states[t] - model.step(states[t - 1][None, :], controls[t - 1][None, :])[0]


def check_fields(run_config: RunConfig, names: Sequence[str]) -> None:
    """Refuse, in one line, a name that is not a real-valued, non-zero problem field of the model."""
    fields = dataclasses.asdict(run_config.problem_config)
    for name in names:
        if name not in fields:
            raise ConfigError(
                f"estimate: unknown field {name!r} for {run_config.problem}; allowed: {', '.join(fields)}"
            )
        value = fields[name]
        if isinstance(value, bool) or not isinstance(value, float) or value == 0.0 or not math.isfinite(value):
            raise ConfigError(
                f"estimate: field {name!r} = {value!r}; only a real-valued, finite, non-zero field can be estimated"
            )
    if len(set(names)) != len(names):
        raise ConfigError(f"estimate: a field is named twice in {list(names)}")


def with_fields(run_config: RunConfig, fields: Mapping[str, float] | Fields | None) -> RunConfig:
    """The model's run config with ``fields`` changed (the model itself when there are none)."""
    if not fields:
        return run_config
    problem_config = dataclasses.replace(run_config.problem_config, **dict(fields))
    return dataclasses.replace(run_config, problem_config=problem_config)


def fit_fields(
    run_config: RunConfig, names: Sequence[str], states: np.ndarray, controls: np.ndarray
) -> tuple[Fields, int]:
    """(theta_hat, one-step simulations): the fields that best explain the transitions ``states[s] -> states[s+1]``.

    ``states`` [t+1, n_x], ``controls`` [t, n_u] (t >= 1) are what the plant did.
    Without a mismatch the residual is 0 at the model's values and the fit returns them exactly.
    """
    from scipy.optimize import least_squares  # here: the CLI's start does not pay for scipy.optimize

    base = dataclasses.asdict(run_config.problem_config)
    theta0 = np.array([float(base[n]) for n in names])
    lo = np.minimum(theta0 / BOUND_FACTOR, theta0 * BOUND_FACTOR)
    hi = np.maximum(theta0 / BOUND_FACTOR, theta0 * BOUND_FACTOR)
    x, u, target = states[:-1], controls, states[1:]
    simulations = 0

    def residual(theta: np.ndarray) -> np.ndarray:
        nonlocal simulations
        fields = _pairs(names, theta)
        try:
            model = with_fields(run_config, fields).build_problem()
        except ConfigError as exc:
            raise ConfigError(f"estimate: the model refused {dict(fields)}: {exc}") from None
        with np.errstate(all="ignore"):
            predicted = np.asarray(model.step(x, u), dtype=float)
        simulations += x.shape[0]
        r = (target - predicted).ravel()
        if not np.all(np.isfinite(r)):
            raise SimulationError(f"estimate: the model with {dict(fields)} gave a non-finite state")
        return r

    r0 = residual(theta0)
    if not r0.any():  # the model explains every transition: nothing to fit (plant = model, no noise)
        return _pairs(names, theta0), simulations
    fit = least_squares(
        residual, theta0, bounds=(lo, hi), x_scale=np.abs(theta0), diff_step=1e-6,
        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=100,
    )  # fmt: skip
    theta = fit.x if fit.cost < 0.5 * float(r0 @ r0) else theta0
    return _pairs(names, theta), simulations


def _pairs(names: Sequence[str], values: np.ndarray) -> Fields:
    return tuple((name, float(value)) for name, value in zip(names, values, strict=True))


__all__ = ["BOUND_FACTOR", "Fields", "check_fields", "fit_fields", "offset_estimate", "with_fields"]
