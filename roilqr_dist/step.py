"""One update of the nominal controls: a regularised backward pass and a batched line search.

Two updates share this code: the reduced Riccati step of every iteration
(:func:`regularised_step`, Levenberg-Marquardt on Q_uu) and the full-order
step the certificate proposes when it fails (:func:`open_loop_step`, dU =
-H^{-1} g).  Both evaluate every step size of ``cfg.steps`` as one batch on the
backend and accept the best (or the largest) admissible one by the same Armijo
test, so the cost never increases.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .backend import RolloutBackend
from .config import SolverConfig
from .riccati import BackwardResult, NotPositiveDefinite, backward_pass
from .rollouts import Gains

# Backward passes (with mu raised between them) tried before an iteration gives up.
MAX_ATTEMPTS = 6


@dataclass(frozen=True)
class ReducedModel:
    """What the backward pass needs: the identified LTV model, the cost's derivatives and the step's box."""

    a: np.ndarray  # [T, p, p]
    b: np.ndarray  # [T, p, n_u]
    derivatives: tuple[np.ndarray, ...]  # l_a, l_aa, l_u, l_uu along the nominal
    du_box: tuple[np.ndarray | None, np.ndarray | None] = (None, None)  # bounds on the control update (limits)


@dataclass(frozen=True)
class Attempt:
    """The outcome of one update: accepted or not, and with what."""

    accepted: bool
    mu: float  # the regularisation to start the next iteration with
    reason: str = ""  # why nothing was accepted
    backward: BackwardResult | None = None
    mu_used: float = float("nan")  # the regularisation of the accepted backward pass
    step_size: float = 0.0
    controls: np.ndarray | None = None  # the accepted candidate's applied controls [T, n_u]
    candidate_costs: np.ndarray | None = None  # costs of every step size of the accepted line search


def admissible(cfg: SolverConfig, cost: float, costs: np.ndarray, steps: np.ndarray, linear: float) -> np.ndarray:
    """Armijo-type test on the actual decrease: J(eps) <= J - c eps |linear| (linear: the model's slope)."""
    required = cfg.armijo * steps * max(-linear, 0.0)
    return np.isfinite(costs) & (costs < cost) & (cost - costs >= required)


def pick(cfg: SolverConfig, costs: np.ndarray, step_sizes: np.ndarray, ok: np.ndarray) -> int:
    idx = np.flatnonzero(ok)
    return int(idx[np.argmin(costs[idx])] if cfg.line_search == "best" else idx[np.argmax(step_sizes[idx])])


def raise_mu(cfg: SolverConfig, mu: float) -> float:
    return min(max(mu * cfg.mu_factor, cfg.mu_min), cfg.mu_max)


def line_search(
    cfg: SolverConfig, backend: RolloutBackend, gains: Gains, step_sizes: np.ndarray, work
) -> tuple[np.ndarray, np.ndarray]:
    """Costs [E] and applied controls [E, T, n_u] of every step size, counted in ``work``'s simulations."""
    costs, controls = backend.candidates(gains, step_sizes)
    work.rollout_calls += 1
    work.simulations["line_search"] += step_sizes.shape[0] * controls.shape[1]
    return costs, controls


def regularised_step(
    cfg: SolverConfig,
    backend: RolloutBackend,
    model: ReducedModel,
    *,
    cost: float,
    mu: float,
    step_sizes: np.ndarray,
    work,
    lap: Callable[[str], None],
    warm_start: np.ndarray | None = None,
) -> Attempt:
    """Backward pass then line search, raising mu (Levenberg-Marquardt) until a step is admissible.

    Gives up after MAX_ATTEMPTS passes, or as soon as mu is pinned at mu_max,
    since a further attempt would only repeat the same computation.  Under
    actuator limits the box QPs start from ``warm_start`` (the last k).
    """
    searched = False
    for _ in range(MAX_ATTEMPTS):
        try:
            bp = backward_pass(model.a, model.b, *model.derivatives, mu, *model.du_box, warm_start=warm_start)
        except NotPositiveDefinite:
            lap("backward")
            if mu >= cfg.mu_max:
                break
            mu = raise_mu(cfg, mu)
            continue
        lap("backward")
        costs, cand_controls = line_search(cfg, backend, bp.gains, step_sizes, work)
        searched = True
        lap("line_search")
        ok = admissible(cfg, cost, costs, step_sizes, bp.expected_linear)
        if ok.any():
            i = pick(cfg, costs, step_sizes, ok)
            return Attempt(
                accepted=True,
                mu=max(mu / cfg.mu_factor, cfg.mu_min),
                backward=bp,
                mu_used=mu,
                step_size=float(step_sizes[i]),
                controls=cand_controls[i],
                candidate_costs=costs,
            )
        if mu >= cfg.mu_max:
            break
        mu = raise_mu(cfg, mu)
    return Attempt(accepted=False, mu=mu, reason="no admissible step" if searched else "regularisation exhausted")


def open_loop_step(
    cfg: SolverConfig,
    backend: RolloutBackend,
    direction: np.ndarray,
    slope: float,
    *,
    cost: float,
    mu: float,
    step_sizes: np.ndarray,
    work,
) -> Attempt:
    """Line search along an open-loop control change ``direction`` [T, n_u] whose predicted slope is ``slope``."""
    gains = Gains(feedforward=direction, feedback=None)
    costs, cand_controls = line_search(cfg, backend, gains, step_sizes, work)
    ok = admissible(cfg, cost, costs, step_sizes, slope)
    if not ok.any():
        return Attempt(accepted=False, mu=mu, reason="no admissible step")
    i = pick(cfg, costs, step_sizes, ok)
    return Attempt(
        accepted=True,
        mu=mu,
        step_size=float(step_sizes[i]),
        controls=cand_controls[i],
        candidate_costs=costs,
    )
