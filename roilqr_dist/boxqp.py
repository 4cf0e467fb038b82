"""The box-constrained quadratic subproblem of control-limited DDP.

    minimise  1/2 x^T H x + g^T x   subject to  lower <= x <= upper

by the projected-Newton method of Tassa, Mansard & Todorov, "Control-limited
differential dynamic programming" (ICRA 2014), their ``boxQP``.  Why this and
not a general QP solver: the backward pass needs, besides the minimiser, the
split of the controls into free and clamped ones and the Cholesky factor of H
restricted to the free ones, because the feedback gains act on the free
controls only (a clamped control cannot respond to a state deviation).  The
method produces exactly those: each iteration fixes the controls at a bound
whose gradient pushes outwards, takes the Newton step in the others, and
projects it back into the box with an Armijo backtracking search.  Started
from the previous iteration's solution it usually stops after one or two
factorisations.  H must be positive definite on the free set (the caller adds
the Levenberg-Marquardt mu I); otherwise the result says so and the caller
raises mu.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .blas import single_threaded

# Why a run of the method stopped (the codes of Tassa's boxQP, by name).
NOT_POSITIVE_DEFINITE = "H restricted to the free controls is not positive definite"
ALL_CLAMPED = "all controls clamped"
SMALL_GRADIENT = "gradient on the free controls below tolerance"
SMALL_IMPROVEMENT = "relative improvement below tolerance"
NO_DESCENT = "search direction is not a descent direction"
STEP_TOO_SMALL = "line search step below the minimum"
MAX_ITERATIONS = "maximum number of iterations"
INSIDE = "the unconstrained minimiser lies in the box"


@dataclass(frozen=True)
class BoxQPResult:
    x: np.ndarray  # [n] the minimiser, inside the box
    free: np.ndarray  # [n] bool: controls not held at a bound by the gradient
    chol: (
        np.ndarray | None
    )  # lower-triangular L with L L^T = H[free][:, free] (None when no control is free or H is indefinite there)
    iterations: int
    status: str

    @property
    def ok(self) -> bool:
        return self.status != NOT_POSITIVE_DEFINITE


def project(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The nearest point of the box (componentwise clamp)."""
    return np.minimum(np.maximum(x, lower), upper)


def quadratic(h: np.ndarray, g: np.ndarray, x: np.ndarray) -> float:
    """1/2 x^T H x + g^T x."""
    return float(x @ g + 0.5 * x @ h @ x)


def clamped_set(x: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Controls at a bound whose gradient points out of the box: the Newton step must leave them there."""
    return ((x == lower) & (grad > 0)) | ((x == upper) & (grad < 0))


def cholesky_free(h: np.ndarray, free: np.ndarray) -> np.ndarray | None:
    """Lower Cholesky factor of H[free][:, free], or None if that block is not positive definite."""
    try:
        return np.linalg.cholesky(h[np.ix_(free, free)])
    except np.linalg.LinAlgError:
        return None


def chol_solve(chol: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """(L L^T)^{-1} rhs from the lower factor L."""
    return np.linalg.solve(chol.T, np.linalg.solve(chol, rhs))


@single_threaded
def box_qp(
    h: np.ndarray,
    g: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    x0: np.ndarray | None = None,
    max_iter: int = 100,
    min_grad: float = 1e-11,
    min_rel_improve: float = 1e-13,
    step_dec: float = 0.6,
    min_step: float = 1e-22,
    armijo: float = 0.1,
) -> BoxQPResult:
    """Projected-Newton minimisation of 1/2 x^T H x + g^T x over lower <= x <= upper.

    ``x0`` is the warm start (projected into the box; default: the midpoint of
    finite bounds, 0 where a side is unbounded).  Bounds may be -inf / inf.
    When H is positive definite and its Newton point -H^{-1} g lies in the box,
    that point is the answer (every control free) and no iteration runs: the
    common case at time steps where no limit is active.
    """
    n = g.shape[0]
    lower = np.broadcast_to(np.asarray(lower, dtype=float), (n,))
    upper = np.broadcast_to(np.asarray(upper, dtype=float), (n,))
    all_free = np.ones(n, dtype=bool)
    full = cholesky_free(h, all_free)
    if full is not None:
        newton = -chol_solve(full, g)
        if np.all((newton >= lower) & (newton <= upper)):
            return BoxQPResult(newton, all_free, full, 0, INSIDE)
    if x0 is None:
        x0 = np.zeros(n)
        both = np.isfinite(lower) & np.isfinite(upper)
        x0[both] = 0.5 * (lower[both] + upper[both])
    x = project(np.asarray(x0, dtype=float), lower, upper)
    value = quadratic(h, g, x)
    free = np.ones(n, dtype=bool)
    chol: np.ndarray | None = None
    factored_free: np.ndarray | None = None
    status = MAX_ITERATIONS
    iterations = 0
    old_value = value
    for iterations in range(1, max_iter + 1):
        if iterations > 1 and (old_value - value) < min_rel_improve * abs(old_value):
            status = SMALL_IMPROVEMENT
            break
        old_value = value
        grad = g + h @ x
        free = ~clamped_set(x, grad, lower, upper)
        if not free.any():
            status = ALL_CLAMPED
            break
        if factored_free is None or not np.array_equal(free, factored_free):
            chol = cholesky_free(h, free)
            factored_free = free
            if chol is None:
                status = NOT_POSITIVE_DEFINITE
                break
        if np.linalg.norm(grad[free]) < min_grad:
            status = SMALL_GRADIENT
            break
        # Newton step on the free controls with the clamped ones held where they are.
        grad_clamped = g + h @ np.where(free, 0.0, x)
        search = np.zeros(n)
        search[free] = -chol_solve(chol, grad_clamped[free]) - x[free]
        slope = float(search @ grad)
        if slope >= 0:
            status = NO_DESCENT
            break
        step = 1.0
        candidate = project(x + step * search, lower, upper)
        cand_value = quadratic(h, g, candidate)
        while (cand_value - old_value) / (step * slope) < armijo:
            step *= step_dec
            if step < min_step:
                break
            candidate = project(x + step * search, lower, upper)
            cand_value = quadratic(h, g, candidate)
        if step < min_step:
            status = STEP_TOO_SMALL
            break
        x, value = candidate, cand_value
    return _settle(h, g, x, lower, upper, free, chol, factored_free, iterations, status)


def _settle(h, g, x, lower, upper, free, chol, factored_free, iterations, status) -> BoxQPResult:
    """Report the free set of the returned x and the factor of exactly that set (the gains need both)."""
    if status == NOT_POSITIVE_DEFINITE:
        return BoxQPResult(x, free, None, iterations, status)
    final_free = ~clamped_set(x, g + h @ x, lower, upper)
    if not final_free.any():
        return BoxQPResult(x, final_free, None, iterations, status)
    if factored_free is None or not np.array_equal(final_free, factored_free):
        chol = cholesky_free(h, final_free)
        if chol is None:
            return BoxQPResult(x, final_free, None, iterations, NOT_POSITIVE_DEFINITE)
    return BoxQPResult(x, final_free, chol, iterations, status)
