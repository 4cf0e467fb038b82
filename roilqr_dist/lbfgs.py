"""The black-box peer: scipy's L-BFGS-B over the whole control sequence.

This is what a practitioner would try first, and it is the independent truth
the tests hold RO-ILQR against.  Gradients come from the certificate's
:func:`roilqr_dist.certificate.gradient` with the central stencil (each
difference rolls only the steps it changes, all of them as one batched
rollout, n_u T (T + 1) one-step simulations).  Actuator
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

from . import certificate
from .cost import trajectory_cost
from .limits import Limits
from .problems.base import Problem
from .rollouts import open_loop_many


@dataclass(frozen=True)
class LbfgsResult:
    controls: np.ndarray
    cost: float
    iterations: int
    simulations: int  # one-step simulations
    message: str


def lbfgs_reference(
    problem: Problem,
    initial: np.ndarray,
    fd_step: float = certificate.FD_STEP,
    max_iter: int = 2000,
    gtol: float = 1e-10,
    trace: list[tuple[float, int, float]] | None = None,
    limits: Limits | None = None,
) -> LbfgsResult:
    """Minimise J over the whole control sequence; ``trace`` (if given) gets
    (seconds, one-step simulations so far, cost) at every function evaluation."""
    shape = initial.shape
    simulations = 0
    started = time.perf_counter()

    def fun_grad(flat: np.ndarray) -> tuple[float, np.ndarray]:
        nonlocal simulations
        controls = flat.reshape(shape)
        states = open_loop_many(problem, controls[None])[0]  # a blown-up trial point costs +inf, never raises
        cost = float(trajectory_cost(problem.cost, problem.goal, states, controls))
        simulations += shape[0]
        gradient = np.zeros(flat.size)
        if np.isfinite(cost):  # L-BFGS-B backtracks from an infinite cost; its gradient is never used
            grad = certificate.gradient(problem, states, controls, certificate.Stencil(fd_step, central=True))
            simulations += grad.simulations
            gradient = grad.gradient.ravel()
        if trace is not None:
            trace.append((time.perf_counter() - started, simulations, cost))
        return cost, gradient

    bounds = None
    if limits is not None and limits.bounded:
        lower = np.broadcast_to(limits.lower_array, shape).ravel()
        upper = np.broadcast_to(limits.upper_array, shape).ravel()
        bounds = list(zip(lower, upper))
        initial = limits.clip(initial)
    options = {"maxiter": max_iter, "gtol": gtol, "ftol": 1e-15}
    res = minimize(fun_grad, initial.ravel(), jac=True, method="L-BFGS-B", bounds=bounds, options=options)
    return LbfgsResult(res.x.reshape(shape), float(res.fun), int(res.nit), simulations, str(res.message))
