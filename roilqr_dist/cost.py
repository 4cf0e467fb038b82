"""The quadratic tracking cost and its derivatives along a trajectory."""

from __future__ import annotations

import numpy as np

from .problems.base import QuadraticCost


def trajectory_cost(cost: QuadraticCost, goal: np.ndarray, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """J for trajectories ``states`` [..., T+1, n_x] under ``controls`` [..., T, n_u]; shape [...].

    Non-finite trajectories cost +inf, so a blown-up candidate can never be chosen.
    """
    from .rowwise import squared_distances  # compiled: numba only where a rollout is costed

    with np.errstate(over="ignore", invalid="ignore"):
        sq = squared_distances(states, goal)  # [..., T+1], each row's bits the same in any batch
    return cost_of_distances(cost, sq, controls)


def cost_of_distances(cost: QuadraticCost, sq: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """J from the squared distances |x_t - g|^2 [..., T+1] (C-ordered) and ``controls`` [..., T, n_u]: shape [...].

    The closed loop takes the distances step by step and costs them here: the same bits as
    :func:`trajectory_cost` of its states.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        running = cost.q * cost.cell_volume * sq[..., :-1].sum(-1)
        terminal = cost.q_terminal * cost.cell_volume * sq[..., -1]
        effort = cost.r * np.einsum("...ti,...ti->...", controls, controls)
        total = running + terminal + effort
    return np.where(np.isfinite(total), total, np.inf)


def state_weights(cost: QuadraticCost, horizon: int) -> np.ndarray:
    """Per-step weight of |x_t - g|^2: q w for t < T and qT w at t = T, shape [T+1]."""
    weights = np.full(horizon + 1, cost.q * cost.cell_volume)
    weights[-1] = cost.q_terminal * cost.cell_volume
    return weights


def stage_costs(problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """Cost of each step [T+1]: q w |x_t - g|^2 + r |u_t|^2 for t < T, qT w |x_T - g|^2 at T (they sum to J)."""
    err = states - problem.goal
    out = state_weights(problem.cost, problem.horizon) * np.einsum("ti,ti->t", err, err)
    out[:-1] += problem.cost.r * np.einsum("ti,ti->t", controls, controls)
    return out
