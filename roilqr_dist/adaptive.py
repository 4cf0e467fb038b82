"""Basis adaptation: when the reduced model stops predicting the true cost, enlarge the snapshot set.

Why: the POD basis of one trajectory spans at most T + 2 directions (T + 1
states and the goal).  On chaotic dynamics (Kuramoto-Sivashinsky) the true
dynamics leave that subspace, the reduced Riccati pass then predicts decreases
the simulator does not deliver, and the loop stops well above the optimum
while reporting convergence.  These pure functions measure that
(:func:`trust_ratio`, :func:`holdout_residual`) and respond within the
reduced-order method (:func:`adapt`), in the order the measurements in
README "Basis adaptation" chose:

1. remember the trajectory the untrusted model was linearised around, so the
   next basis is the POD of the current and the remembered trajectories (the
   directions the iterates moved along, like a quasi-Newton memory);
2. when no step is admissible with nothing new to remember, keep every POD
   mode of that snapshot set (grow p to its rank);
3. as a last resort, the identity basis (full order) for one iteration.

A trusted iteration shrinks back: it forgets the oldest remembered trajectory
and returns to the energy cut-off and the reduced basis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lstsq

from .riccati import BackwardResult
from .sysid import snapshot_arrays

# Levels of the escalation ladder.
POD, ALL_MODES, FULL_ORDER = 0, 1, 2
LEVEL_NAMES = ("pod", "all modes", "full order")
# A model that predicts less than this many tol of relative decrease at eps = 1
# and sees too little of it is not contradicted: at an optimum both are noise.
PREDICTED_FLOOR = 10.0


@dataclass(frozen=True)
class BasisState:
    """What the next iteration's basis is built from (carried between iterations)."""

    memory: tuple[np.ndarray, ...] = ()  # remembered trajectories [T+1, n_x], oldest first
    level: int = POD

    def snapshots(self, states: np.ndarray, goal: np.ndarray | None) -> np.ndarray:
        """Snapshot matrix [n_x, m]: the nominal trajectory, the goal (if given) and the memory."""
        cols = [states.T] + ([goal[:, None]] if goal is not None else []) + [m.T for m in self.memory]
        return np.hstack(cols)


@dataclass(frozen=True)
class ModelCheck:
    """How well this iteration's reduced model predicted the simulator."""

    ratio: float  # actual / predicted decrease of the full step eps = 1 (nan: no prediction)
    predicted: float  # predicted relative decrease (J(0) - J_model(1)) / J(0)
    residual: float  # identification residual on held-back perturbation rows (nan: none held back)
    trusted: bool


def unit_step_index(step_sizes: np.ndarray) -> int:
    """The candidate closest to the Newton step eps = 1 (in log scale)."""
    return int(np.argmin(np.abs(np.log(np.asarray(step_sizes, dtype=float)))))


def trust_ratio(
    cost: float, candidate_costs: np.ndarray, step_sizes: np.ndarray, backward: BackwardResult
) -> tuple[float, float]:
    """(actual / predicted decrease, predicted relative decrease) at the step closest to eps = 1.

    The line search simulated every step size already, so this costs nothing.
    eps = 1 because the quadratic model's prediction eps |lin| - eps^2 quad
    vanishes at eps = 2 and is meaningless for the expanding steps.
    """
    i = unit_step_index(step_sizes)
    predicted = -float(backward.expected_decrease(step_sizes[i]))
    if not (predicted > 0.0 and np.isfinite(candidate_costs[i])):
        return float("nan"), max(predicted, 0.0) / cost if cost > 0 else 0.0
    return (cost - float(candidate_costs[i])) / predicted, predicted / cost


def is_trusted(ratio: float, predicted: float, tol: float, threshold: float) -> bool:
    """Trusted: the model's predicted decrease came true (ratio >= threshold) or it predicted almost nothing."""
    return bool((np.isfinite(ratio) and ratio >= threshold) or predicted <= PREDICTED_FLOOR * tol)


def identify_with_holdout(batch, horizon: int, holdout: int) -> tuple[np.ndarray, np.ndarray, float]:
    """[A | B] from the first N - holdout pairs at each t, and the relative residual on the held-back ones.

    The residual |Y_h - [A | B] X_h|_F / |Y_h|_F over all held-back rows says
    whether the reduced model generalises beyond the rows it was fitted to (a
    nonlinear or noisy response shows here; a response that leaves the basis
    does not, which is why the trust ratio is the signal that drives adaptation).
    """
    data = snapshot_arrays(batch)
    p, n_u = data["d_alpha"].shape[1], data["d_u"].shape[1]
    counts = np.bincount(data["t"], minlength=horizon)
    starts = np.concatenate([[0], np.cumsum(counts)])
    a, b = np.empty((horizon, p, p)), np.empty((horizon, p, n_u))
    err = norm = 0.0
    x = np.hstack([data["d_alpha"], data["d_u"]])  # [rows, p + n_u]
    for t in range(horizon):
        fit = slice(starts[t], starts[t + 1] - holdout)
        held = slice(starts[t + 1] - holdout, starts[t + 1])
        w = lstsq(x[fit], data["d_alpha_next"][fit], lapack_driver="gelsy", check_finite=False)[0]
        a[t], b[t] = w[:p].T, w[p:].T
        if holdout:
            y = data["d_alpha_next"][held]
            err += float(np.sum((x[held] @ w - y) ** 2))
            norm += float(np.sum(y**2))
    residual = float(np.sqrt(err / norm)) if holdout and norm > 0 else float("nan")
    return a, b, residual


def adapt(
    state: BasisState, linearised_at: np.ndarray, accepted: bool, trusted: bool, max_memory: int
) -> tuple[BasisState, bool]:
    """The next BasisState, and whether anything changed (False: the ladder is exhausted).

    ``linearised_at`` is the nominal trajectory this iteration's model was built around.
    """
    if trusted and accepted:
        return BasisState(state.memory, POD), state.level != POD
    if (
        accepted
        and max_memory > 0
        and not any(m is linearised_at or np.array_equal(m, linearised_at) for m in state.memory)
    ):
        memory = (*state.memory, linearised_at)[-max_memory:]
        return BasisState(memory, state.level), True
    if state.level < FULL_ORDER:
        return BasisState(state.memory, state.level + 1), True
    return state, False
