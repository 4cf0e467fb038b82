"""The RO-ILQR loop (the paper's Algorithm 1) against an abstract rollout backend.

Full-order ILQR is the same loop with ``basis = "identity"``.  Each iteration:
POD basis of the nominal trajectory -> reduced LTV model from perturbation
rollouts -> Riccati backward pass -> batched closed-loop line search -> the
accepted controls become the next nominal.  The cost never increases.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .backend import RolloutBackend
from .config import SolverConfig
from .cost import state_weights, trajectory_cost
from .errors import ConfigError
from .pod import pod_basis
from .problems.base import Problem
from .riccati import BackwardResult, NotPositiveDefinite, backward_pass
from .rollouts import INIT_STREAM, Gains, Nominal, PerturbSpec, stream
from .sysid import identify

PHASES = ("forward", "pod", "rollouts", "identification", "backward", "line_search")
# Backward passes (with mu raised between them) tried before an iteration gives up.
MAX_ATTEMPTS = 6


@dataclass(frozen=True)
class IterationRecord:
    iteration: int
    cost: float  # cost of the new nominal after this iteration's update
    relative_decrease: float  # 1 - cost_m / cost_{m-1}
    modes: int  # p of this iteration's basis
    energy_captured: float
    pairs: int
    step: float  # accepted step size eps (0 when none was admissible)
    mu: float  # regularisation used by the accepted backward pass
    workers: int
    seconds: dict[str, float]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class LoopState:
    """Everything needed to continue a run exactly: checkpoints hold this."""

    iteration: int  # iterations completed
    controls: np.ndarray
    mu: float
    initial_cost: float
    records: list[IterationRecord] = field(default_factory=list)
    seconds: float = 0.0  # solver wall time spent so far


@dataclass(frozen=True)
class SolveResult:
    states: np.ndarray  # [T+1, n_x] final nominal trajectory
    controls: np.ndarray  # [T, n_u] final nominal controls
    gains: Gains | None  # k_t, K_t of the last accepted backward pass
    modes: np.ndarray | None  # [n_x, p] basis of the last iteration (None: identity)
    initial_cost: float
    final_cost: float
    records: list[IterationRecord]
    stop_reason: str
    seconds: float
    gain_modes: np.ndarray | None = None  # the basis K_t acts in (that of the last accepted iteration)

    @property
    def iterations(self) -> int:
        return len(self.records)


def initial_controls(problem: Problem, cfg: SolverConfig) -> np.ndarray:
    """U_0: N(0, init_std^2) from the run's seed, zeros, or a saved sequence."""
    shape = (problem.horizon, problem.n_u)
    if cfg.init == "random":
        return stream(cfg.seed, INIT_STREAM).standard_normal(shape) * cfg.init_std
    if cfg.init == "zeros":
        return np.zeros(shape)
    path = Path(cfg.init)
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                key = "controls" if "controls" in data else "u_bar" if "u_bar" in data else None
                if key is None:
                    raise ConfigError(f"init: {path} has no 'controls' or 'u_bar' array")
                controls = data[key]
        else:
            controls = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"init: cannot read control sequence {str(path)!r} ({exc})") from None
    if controls.shape != shape or not np.all(np.isfinite(controls)):
        raise ConfigError(f"init: {path} holds shape {controls.shape}, expected finite {shape} (T, n_u)")
    return np.array(controls, dtype=float)


def _basis(problem: Problem, cfg: SolverConfig, states: np.ndarray) -> tuple[np.ndarray | None, int, float]:
    if cfg.basis == "identity":
        return None, problem.n_x, 1.0
    snapshots = states.T
    if cfg.snapshots_include_goal:
        snapshots = np.column_stack([snapshots, problem.goal])
    basis = pod_basis(snapshots, cfg.energy, cfg.max_modes or None)
    return basis.modes, basis.p, basis.captured


def _cost_derivatives(problem: Problem, nominal: Nominal) -> tuple[np.ndarray, ...]:
    """Gradients and Hessians of J in reduced coordinates along the nominal."""
    c = problem.cost
    weights = state_weights(c, problem.horizon)
    l_x = 2.0 * weights[:, None] * (nominal.states - problem.goal)
    l_a = nominal.project(l_x)
    l_aa = 2.0 * weights
    l_u = 2.0 * c.r * nominal.controls
    l_uu = 2.0 * c.r * np.eye(problem.n_u)
    return l_a, l_aa, l_u, l_uu


def _admissible(cfg: SolverConfig, cost: float, costs: np.ndarray, steps: np.ndarray, bp: BackwardResult) -> np.ndarray:
    """Armijo-type test on the actual decrease: J(eps) <= J - c eps |sum k^T Q_u|."""
    required = cfg.armijo * steps * max(-bp.expected_linear, 0.0)
    return np.isfinite(costs) & (costs < cost) & (cost - costs >= required)


def solve(
    problem: Problem,
    cfg: SolverConfig,
    backend: RolloutBackend,
    on_iteration: Callable[[IterationRecord, LoopState], None] | None = None,
    resume: LoopState | None = None,
) -> SolveResult:
    """Run RO-ILQR (or ILQR with the identity basis) until the cost ratio stalls or max_iter."""
    started = time.perf_counter()
    state = resume or LoopState(0, initial_controls(problem, cfg), cfg.mu_init, float("nan"))
    elapsed_before = state.seconds
    controls, mu = state.controls, state.mu
    states = backend.forward(controls)
    cost = float(trajectory_cost(problem.cost, problem.goal, states, controls))
    if resume is None:
        state.initial_cost = cost
    steps = np.asarray(cfg.steps, dtype=float)
    gains: Gains | None = None
    modes: np.ndarray | None = None
    gain_modes: np.ndarray | None = None
    stop_reason = "max_iter"
    for m in range(state.iteration, cfg.max_iter):
        sec = dict.fromkeys(PHASES, 0.0)
        clock = time.perf_counter()

        def lap(phase: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            sec[phase] += now - clock
            clock = now

        modes, p, captured = _basis(problem, cfg, states)
        n_pairs = cfg.pairs or p + problem.n_u
        if n_pairs < p + problem.n_u:
            raise ConfigError(f"pairs = {cfg.pairs} is below p + n_u = {p + problem.n_u} at iteration {m}; use pairs = 0 (auto) or more")
        nominal = Nominal(states, controls, modes)
        backend.set_nominal(nominal)
        lap("pod")
        batch = backend.perturb(PerturbSpec(cfg.seed, m, n_pairs, cfg.sigma))
        lap("rollouts")
        a, b = identify(batch, problem.horizon)
        derivatives = _cost_derivatives(problem, nominal)
        lap("identification")
        accepted = None
        for _ in range(MAX_ATTEMPTS):
            try:
                bp = backward_pass(a, b, *derivatives, mu)
            except NotPositiveDefinite:
                mu = min(max(mu * cfg.mu_factor, cfg.mu_min), cfg.mu_max)
                lap("backward")
                continue
            lap("backward")
            costs, cand_controls = backend.candidates(bp.gains, steps)
            lap("line_search")
            ok = _admissible(cfg, cost, costs, steps, bp)
            if ok.any():
                idx = np.flatnonzero(ok)
                pick = idx[np.argmin(costs[idx])] if cfg.line_search == "best" else idx[np.argmax(steps[idx])]
                accepted = (pick, bp, mu, cand_controls[pick])
                mu = max(mu / cfg.mu_factor, cfg.mu_min)
                break
            mu = min(max(mu * cfg.mu_factor, cfg.mu_min), cfg.mu_max)
        if accepted is None:
            record = IterationRecord(m, cost, 0.0, p, captured, n_pairs, 0.0, mu, backend.workers_alive(), sec)
            state.records.append(record)
            state.iteration, state.mu = m + 1, mu
            state.seconds = elapsed_before + time.perf_counter() - started
            if on_iteration:
                on_iteration(record, state)
            stop_reason = "no admissible step"
            break
        pick, bp, used_mu, new_controls = accepted
        gains, gain_modes = bp.gains, modes
        new_states = backend.forward(new_controls)
        new_cost = float(trajectory_cost(problem.cost, problem.goal, new_states, new_controls))
        lap("forward")
        ratio = new_cost / cost
        controls, states, cost = new_controls, new_states, new_cost
        record = IterationRecord(m, cost, 1.0 - ratio, p, captured, n_pairs, float(steps[pick]), used_mu, backend.workers_alive(), sec)
        state.records.append(record)
        state.iteration, state.controls, state.mu = m + 1, controls, mu
        state.seconds = elapsed_before + time.perf_counter() - started
        if on_iteration:
            on_iteration(record, state)
        if ratio >= 1.0 - cfg.tol:
            stop_reason = "converged"
            break
    return SolveResult(
        states=states,
        controls=controls,
        gains=gains,
        modes=modes,
        initial_cost=state.initial_cost,
        final_cost=cost,
        records=state.records,
        stop_reason=stop_reason,
        seconds=elapsed_before + time.perf_counter() - started,
        gain_modes=gain_modes,
    )
