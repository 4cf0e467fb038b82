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
value, on its side of zero, and within what the model's Config accepts (a
stability limit such as Burgers' nu < dx^2 / (2 dt) moves the bound in); a
field that is 0, not a real number, or not part of the step cannot be
estimated (one line).  Pure numpy/scipy on the driver, single-threaded
linear algebra: the estimate is the same bits serially, on any number of
workers and in a Ray task.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence

import numpy as np

from . import horizon as hz
from .blas import single_threaded
from .config import RunConfig
from .errors import ConfigError, SimulationError
from .problems.base import Problem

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


def _real_fields(run_config: RunConfig) -> dict[str, float]:
    """The problem fields that are real numbers (declared float, or holding one), finite and non-zero."""
    config = run_config.problem_config
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        declared = "float" in str(f.type)
        real = isinstance(value, float) or (declared and isinstance(value, int) and not isinstance(value, bool))
        if f.init and real and value != 0 and math.isfinite(value):
            out[f.name] = float(value)
    return out


def model_with(run_config: RunConfig, fields: Fields | None) -> Problem:
    """The model with ``fields`` changed, validated as a run config is (what a worker builds from the same data)."""
    return hz.base_problem(run_config.to_dict(), fields)


def _accepts(run_config: RunConfig, fields: Fields) -> bool:
    try:
        model_with(run_config, fields)
    except ConfigError:
        return False
    return True


def check_fields(run_config: RunConfig, names: Sequence[str]) -> None:
    """Refuse, in one line, a name that is not a real, non-zero problem field that changes the model's step.

    The step is probed once, from x0 and from x0 + 0.1 z (z standard normal, seed 0) with every control
    0.1, at the field's value and 0.1 % above it:
    a field that only sets the cost or the initial state (q, r, a warm-up) has nothing to fit.
    """
    real = _real_fields(run_config)
    every = [f.name for f in dataclasses.fields(run_config.problem_config)]
    for name in names:
        if name not in every:
            raise ConfigError(
                f"estimate: unknown field {name!r} for {run_config.problem}; real-valued fields: {', '.join(real)}"
            )
        if name not in real:
            value = getattr(run_config.problem_config, name)
            raise ConfigError(
                f"estimate: field {name!r} = {value!r}; only a real-valued, finite, non-zero field can be estimated"
                f" ({', '.join(real)})"
            )
    if len(set(names)) != len(names):
        raise ConfigError(f"estimate: a field is named twice in {list(names)}")
    model = model_with(run_config, None)
    z = np.random.default_rng(0).standard_normal(model.n_x)  # x0 may be uniform (a Laplacian's field sees 0)
    x, u = np.stack([model.x0, model.x0 + 0.1 * z]), np.full((2, model.n_u), 0.1)
    stepped = model.step(x, u)
    for name in names:
        try:
            nudged = model_with(run_config, ((name, real[name] * (1.0 + 1e-3)),))
        except ConfigError:
            continue  # at a limit of what the model accepts: the fit's bounds take care of it
        if np.array_equal(stepped, nudged.step(x, u)):
            raise ConfigError(
                f"estimate: field {name!r} does not change the model's step (probed near x0 with controls 0.1); "
                "only a field of the dynamics can be fitted to the plant's transitions"
            )


_BOUNDS: dict[tuple[str, tuple[str, ...]], tuple[np.ndarray, np.ndarray]] = {}  # per (model, names): a pure cache


def _bounds(run_config: RunConfig, names: Sequence[str], theta0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[value / 10, value * 10] per field, an end the model refuses moved in to the last value it accepts.

    Bisection between the model's value (accepted) and the refused end, 30 halvings (to 1e-9 of the
    range); computed once per model and fields, since each probe validates a run config (1-2 ms).
    """
    key = (json.dumps(run_config.to_dict(), sort_keys=True, default=str), tuple(names))
    if key not in _BOUNDS:
        lo = np.minimum(theta0 / BOUND_FACTOR, theta0 * BOUND_FACTOR)
        hi = np.maximum(theta0 / BOUND_FACTOR, theta0 * BOUND_FACTOR)
        for i, name in enumerate(names):
            for end in (lo, hi):
                if _accepts(run_config, ((name, float(end[i])),)):
                    continue
                inner, outer = float(theta0[i]), float(end[i])
                for _ in range(30):
                    middle = 0.5 * (inner + outer)
                    inner, outer = (middle, outer) if _accepts(run_config, ((name, middle),)) else (inner, middle)
                end[i] = inner
        _BOUNDS[key] = (lo, hi)
    lo, hi = _BOUNDS[key]
    return lo.copy(), hi.copy()


def _replaced(run_config: RunConfig, fields: Fields) -> Problem:
    """The model with ``fields`` built directly (inside the fit: a resolve per evaluation would cost 1-2 ms)."""
    problem_config = dataclasses.replace(run_config.problem_config, **dict(fields))
    return dataclasses.replace(run_config, problem_config=problem_config).build_problem()


@single_threaded  # least squares' SVD and products round by thread count (roilqr_dist.blas)
def fit_fields(
    run_config: RunConfig, names: Sequence[str], states: np.ndarray, controls: np.ndarray
) -> tuple[Fields, int]:
    """(theta_hat, one-step simulations): the fields that best explain the transitions ``states[s] -> states[s+1]``.

    ``states`` [t+1, n_x], ``controls`` [t, n_u] (t >= 1) are what the plant did.
    Without a mismatch the residual is 0 at the model's values and the fit returns them exactly.
    A trial value the model refuses, or one whose step is not finite, gets a large residual, so the
    trust region steps back from it.
    """
    from scipy.optimize import least_squares  # here: the CLI's start does not pay for scipy.optimize

    real = _real_fields(run_config)
    theta0 = np.array([real[n] for n in names])
    x, u, target = states[:-1], controls, states[1:]
    simulations, penalty = 0, None

    def residual(theta: np.ndarray) -> np.ndarray:
        nonlocal simulations
        try:
            model = _replaced(run_config, _pairs(names, theta))
            with np.errstate(all="ignore"):
                predicted = np.asarray(model.step(x, u), dtype=float)
        except Exception:  # noqa: BLE001 - a value the model (a user's too) refuses is a bad trial, not an error
            if penalty is None:
                raise
            return penalty
        simulations += x.shape[0]
        r = (target - predicted).ravel()
        if not np.all(np.isfinite(r)):
            if penalty is None:
                raise SimulationError("estimate: the model gives a non-finite state on the plant's transitions")
            return penalty
        return r

    r0 = residual(theta0)
    if not r0.any():  # the model explains every transition: nothing to fit (plant = model, no noise)
        return _pairs(names, theta0), simulations
    penalty = np.full_like(r0, 1e3 * (1.0 + np.abs(r0).max()))

    def residual_known_at_theta0(theta: np.ndarray) -> np.ndarray:
        """least_squares starts by evaluating theta0, whose residual r0 is known: not simulated twice."""
        return r0.copy() if np.array_equal(theta, theta0) else residual(theta)

    fit = least_squares(
        residual_known_at_theta0, theta0, bounds=_bounds(run_config, names, theta0), x_scale=np.abs(theta0),
        diff_step=1e-6, xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=100,
    )  # fmt: skip
    theta = fit.x if fit.cost < 0.5 * float(r0 @ r0) else theta0
    return _pairs(names, theta), simulations


def _pairs(names: Sequence[str], values: np.ndarray) -> Fields:
    return tuple((name, float(value)) for name, value in zip(names, values, strict=True))


__all__ = ["BOUND_FACTOR", "Fields", "check_fields", "fit_fields", "model_with", "offset_estimate"]
