"""The black-box peer: scipy's L-BFGS-B over the whole control sequence.

This is what a practitioner would try first, and it is the independent truth
the tests hold RO-ILQR against.  Gradients are central finite differences,
all 2 T n_u perturbed sequences simulated as one batched rollout.  Actuator
limits go to scipy's native ``bounds`` (the start is projected into the box),
so the peer stays independent truth for constrained problems; the difference
stencil may step outside a bound by ``fd_step``, as the identification
rollouts of RO-ILQR do by sigma.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from .cost import trajectory_cost
from .limits import Limits
from .problems.base import Problem
from .rollouts import open_loop_many


@dataclass(frozen=True)
class LbfgsResult:
    controls: np.ndarray
    cost: float
    iterations: int
    simulations: int  # trajectories simulated (each T control steps)
    message: str


def lbfgs_reference(
    problem: Problem,
    initial: np.ndarray,
    fd_step: float = 1e-6,
    max_iter: int = 2000,
    gtol: float = 1e-10,
    trace: list[tuple[float, int, float]] | None = None,
    limits: Limits | None = None,
) -> LbfgsResult:
    """Minimise J over the whole control sequence; ``trace`` (if given) gets
    (seconds, one-step simulations so far, cost) at every function evaluation."""
    shape = initial.shape
    n = initial.size
    simulations = 0
    started = time.perf_counter()

    def costs(batch: np.ndarray) -> np.ndarray:
        nonlocal simulations
        simulations += batch.shape[0]
        out = trajectory_cost(problem.cost, problem.goal, open_loop_many(problem, batch), batch)
        if trace is not None:  # row 0 is the point itself
            trace.append((time.perf_counter() - started, simulations * shape[0], float(out[0])))
        return out

    def fun_grad(flat: np.ndarray) -> tuple[float, np.ndarray]:
        base = flat.reshape(1, *shape)
        bumps = np.eye(n).reshape(n, *shape) * fd_step
        batch = np.concatenate([base, base + bumps, base - bumps])
        c = costs(batch)
        grad = (c[1 : n + 1] - c[n + 1 :]) / (2.0 * fd_step)
        return float(c[0]), grad

    bounds = None
    if limits is not None and limits.bounded:
        lower = np.broadcast_to(limits.lower_array, shape).ravel()
        upper = np.broadcast_to(limits.upper_array, shape).ravel()
        bounds = list(zip(lower, upper, strict=True))
        initial = limits.clip(initial)
    options = {"maxiter": max_iter, "gtol": gtol, "ftol": 1e-15}
    res = minimize(fun_grad, initial.ravel(), jac=True, method="L-BFGS-B", bounds=bounds, options=options)
    return LbfgsResult(res.x.reshape(shape), float(res.fun), int(res.nit), simulations, str(res.message))
