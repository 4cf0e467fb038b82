"""The RO-ILQR loop (the paper's Algorithm 1) against an abstract rollout backend.

Full-order ILQR is the same loop with ``basis = "identity"``.  Each iteration:
POD basis of the nominal trajectory -> reduced LTV model from perturbation
rollouts -> Riccati backward pass -> batched closed-loop line search -> the
accepted controls become the next nominal.  The cost never increases.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import adaptive
from .backend import RolloutBackend
from .config import SolverConfig
from .cost import state_weights, trajectory_cost
from .errors import ConfigError
from .limits import Limits
from .limits import resolve as resolve_limits
from .pod import pod_basis
from .problems.base import Problem
from .riccati import BackwardResult, NotPositiveDefinite, backward_pass
from .rollouts import INIT_STREAM, Gains, Nominal, PerturbSpec, stream

PHASES = ("forward", "pod", "rollouts", "identification", "backward", "line_search")
# Backward passes (with mu raised between them) tried before an iteration gives up.
MAX_ATTEMPTS = 6
# Why a solve stopped; only "converged" is a success.
STOP_MESSAGES = {
    "converged": "the relative cost decrease fell below tol",
    "max_iter": "max_iter iterations were reached before the cost stalled",
    "no admissible step": "no step size of the line search decreased the cost enough (Armijo), even with more "
    "regularisation",
    "regularisation exhausted": "Q_uu + mu I stayed indefinite up to the largest regularisation tried (mu_max, or "
    "MAX_ATTEMPTS raises)",
    "stalled": "the cost stopped decreasing but the reduced model's predicted decrease did not come true: no "
    "trustworthy model, the answer may be above the optimum",
}
# One-step simulations are counted per phase of the loop.
SIMULATION_PHASES = ("forward", "rollouts", "line_search")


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
    clamped: int = 0  # entries of the new nominal controls [T, n_u] at an actuator limit
    # Per rollout phase, what a distributed backend measured: units, utilisation (busy
    # worker-seconds / (workers x wall)), ... (RolloutBackend.phase_stats; {} for serial).
    pool: dict[str, dict] = field(default_factory=dict)
    trust_ratio: float = float("nan")  # actual / predicted decrease at eps = 1 (see roilqr_dist.adaptive)
    predicted_decrease: float = float("nan")  # predicted relative decrease at eps = 1
    holdout_residual: float = float("nan")  # identification residual on held-back perturbation rows
    trusted: bool = True  # the model's prediction came true (or it predicted ~nothing)
    basis_level: str = "pod"  # pod | all modes | full order (the adaptation ladder)
    memory: int = 0  # remembered trajectories in this iteration's snapshot set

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
    simulations: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SIMULATION_PHASES, 0))
    rollout_calls: int = 0  # calls of the backend's forward, perturb and candidates
    feed_forward: np.ndarray | None = None  # k of the last accepted pass: warm start of the box QPs (limits only)
    basis_state: adaptive.BasisState = field(default_factory=adaptive.BasisState)  # snapshot memory and ladder level


@dataclass(frozen=True)
class SolveResult:
    """The outcome of :func:`solve`, read like scipy's ``OptimizeResult``.

    ``success`` is True only for ``stop_reason == "converged"``; ``message``
    says why the loop stopped in words.  ``simulations`` counts one-step
    simulations (one row advanced by one control step) per phase; the forward
    pass of an accepted candidate is answered from the line search's own
    states by both shipped backends, so it costs none.  ``rollout_calls`` counts
    the backend calls (forward, perturb, candidates).
    """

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
    simulations: dict[str, int] = field(default_factory=dict)
    rollout_calls: int = 0
    limits: Limits | None = None  # the actuator limits every control above respects

    @property
    def iterations(self) -> int:
        return len(self.records)

    @property
    def success(self) -> bool:
        return self.stop_reason == "converged"

    @property
    def message(self) -> str:
        return STOP_MESSAGES.get(self.stop_reason, self.stop_reason)

    @property
    def total_simulations(self) -> int:
        return int(sum(self.simulations.values()))


def initial_controls(problem: Problem, cfg: SolverConfig) -> np.ndarray:
    """U_0 projected into the actuator limits (see :func:`projected_initial`)."""
    return projected_initial(problem, cfg)[0]


def projected_initial(problem: Problem, cfg: SolverConfig) -> tuple[np.ndarray, int]:
    """U_0 clamped into the actuator limits, and how many of its entries the clamp changed."""
    raw = _raw_initial(problem, cfg)
    clipped = run_limits(problem, cfg).clip(raw)
    return clipped, int(np.count_nonzero(clipped != raw))


def run_limits(problem: Problem, cfg: SolverConfig) -> Limits:
    """The run's actuator limits: the u_min / u_max fields over the model's defaults."""
    return resolve_limits(problem, cfg.u_min, cfg.u_max)


def _raw_initial(problem: Problem, cfg: SolverConfig) -> np.ndarray:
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


def _basis(
    problem: Problem, cfg: SolverConfig, states: np.ndarray, adapted: adaptive.BasisState
) -> tuple[np.ndarray | None, int, float]:
    if cfg.basis == "identity" or adapted.level == adaptive.FULL_ORDER:
        return None, problem.n_x, 1.0
    snapshots = adapted.snapshots(states, problem.goal if cfg.snapshots_include_goal else None)
    energy = 1.0 if adapted.level == adaptive.ALL_MODES else cfg.energy
    basis = pod_basis(snapshots, energy, cfg.max_modes or None)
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


@dataclass(frozen=True)
class Attempt:
    """The outcome of the regularised backward pass + line search of one iteration."""

    accepted: bool
    mu: float  # the regularisation to start the next iteration with
    reason: str = ""  # why nothing was accepted
    backward: BackwardResult | None = None
    mu_used: float = float("nan")  # the regularisation of the accepted backward pass
    step_size: float = 0.0
    controls: np.ndarray | None = None  # the accepted candidate's applied controls [T, n_u]
    candidate_costs: np.ndarray | None = None  # costs of every step size of the accepted line search


def _raise_mu(cfg: SolverConfig, mu: float) -> float:
    return min(max(mu * cfg.mu_factor, cfg.mu_min), cfg.mu_max)


def _pick(cfg: SolverConfig, costs: np.ndarray, step_sizes: np.ndarray, ok: np.ndarray) -> int:
    idx = np.flatnonzero(ok)
    return int(idx[np.argmin(costs[idx])] if cfg.line_search == "best" else idx[np.argmax(step_sizes[idx])])


def regularised_step(cfg, backend, a, b, derivatives, cost, mu, step_sizes, work, lap, du_box=(None, None)) -> Attempt:
    """Backward pass then line search, raising mu (Levenberg-Marquardt) until a step is admissible.

    Gives up after MAX_ATTEMPTS passes, or as soon as mu is pinned at mu_max,
    since a further attempt would only repeat the same computation.  ``du_box``
    bounds the control update under actuator limits (the box QPs start from
    ``work.feed_forward``).
    """
    searched = False
    for _ in range(MAX_ATTEMPTS):
        try:
            bp = backward_pass(a, b, *derivatives, mu, *du_box, warm_start=work.feed_forward)
        except NotPositiveDefinite:
            lap("backward")
            if mu >= cfg.mu_max:
                break
            mu = _raise_mu(cfg, mu)
            continue
        lap("backward")
        costs, cand_controls = backend.candidates(bp.gains, step_sizes)
        work.rollout_calls += 1
        work.simulations["line_search"] += step_sizes.shape[0] * cand_controls.shape[1]
        searched = True
        lap("line_search")
        ok = _admissible(cfg, cost, costs, step_sizes, bp)
        if ok.any():
            pick = _pick(cfg, costs, step_sizes, ok)
            return Attempt(
                True,
                max(mu / cfg.mu_factor, cfg.mu_min),
                "",
                bp,
                mu,
                float(step_sizes[pick]),
                cand_controls[pick],
                costs,
            )
        if mu >= cfg.mu_max:
            break
        mu = _raise_mu(cfg, mu)
    return Attempt(False, mu, "no admissible step" if searched else "regularisation exhausted")


def _forward(
    problem: Problem, backend: RolloutBackend, controls: np.ndarray, work: LoopState, simulated: bool
) -> tuple[np.ndarray, float]:
    """States and cost of the nominal under ``controls``; ``simulated``: whether this costs simulations."""
    states = backend.forward(controls)
    work.rollout_calls += 1
    if simulated:
        work.simulations["forward"] += controls.shape[0]
    return states, float(trajectory_cost(problem.cost, problem.goal, states, controls))


def _finish_iteration(
    state: LoopState, record: IterationRecord, on_iteration, elapsed_before: float, started: float
) -> None:
    state.records.append(record)
    state.seconds = elapsed_before + time.perf_counter() - started
    if on_iteration:
        on_iteration(record, state)


def solve(
    problem: Problem,
    cfg: SolverConfig,
    backend: RolloutBackend,
    on_iteration: Callable[[IterationRecord, LoopState], None] | None = None,
    resume: LoopState | None = None,
) -> SolveResult:
    """Run RO-ILQR (or ILQR with the identity basis) until the cost ratio stalls or max_iter."""
    started = time.perf_counter()
    limits = run_limits(problem, cfg)
    box = limits if limits.bounded else None  # None: the unconstrained code path, bit for bit
    state = resume or LoopState(0, initial_controls(problem, cfg), cfg.mu_init, float("nan"))
    elapsed_before = state.seconds
    controls, mu = state.controls, state.mu
    states, cost = _forward(problem, backend, controls, state, simulated=True)
    if resume is None:
        state.initial_cost = cost
    step_sizes = np.asarray(cfg.steps, dtype=float)
    gains: Gains | None = None
    modes: np.ndarray | None = None
    gain_modes: np.ndarray | None = None
    stop_reason = "max_iter"
    adapting = cfg.adapt and cfg.basis == "pod"
    for m in range(state.iteration, cfg.max_iter):
        sec = dict.fromkeys(PHASES, 0.0)
        clock = time.perf_counter()

        def lap(phase: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            sec[phase] += now - clock  # noqa: B023 - lap is called only within the iteration that made it
            clock = now

        adapted = state.basis_state
        modes, p, captured = _basis(problem, cfg, states, adapted)
        level = adaptive.LEVEL_NAMES[adaptive.FULL_ORDER if modes is None else adapted.level]
        n_pairs = (cfg.pairs or p + problem.n_u) + cfg.holdout
        if n_pairs - cfg.holdout < p + problem.n_u:
            raise ConfigError(
                f"pairs = {cfg.pairs} is below p + n_u = {p + problem.n_u} at iteration {m}; use pairs = 0 (auto) or "
                "more"
            )
        nominal = Nominal(states, controls, modes, box)
        backend.set_nominal(nominal)
        lap("pod")
        batch = backend.perturb(PerturbSpec(cfg.seed, m, n_pairs, cfg.sigma))
        state.rollout_calls += 1
        state.simulations["rollouts"] += problem.horizon * 2 * n_pairs
        lap("rollouts")
        a, b, residual = adaptive.identify_with_holdout(batch, problem.horizon, cfg.holdout)
        derivatives = _cost_derivatives(problem, nominal)
        lap("identification")
        du_box = (None, None) if box is None else box.step_box(controls)
        attempt = regularised_step(cfg, backend, a, b, derivatives, cost, mu, step_sizes, state, lap, du_box)
        mu = attempt.mu
        state.iteration, state.mu = m + 1, mu
        diagnostics = {"holdout_residual": residual, "basis_level": level, "memory": len(adapted.memory)}
        if not attempt.accepted:
            changed = False
            if adapting:
                state.basis_state, changed = adaptive.adapt(adapted, states, False, False, cfg.memory)
            record = IterationRecord(
                m,
                cost,
                0.0,
                p,
                captured,
                n_pairs,
                0.0,
                mu,
                backend.workers_alive(),
                sec,
                trusted=False,
                **diagnostics,
                clamped=limits.at_limit(controls),
                pool=backend.phase_stats(),
            )
            _finish_iteration(state, record, on_iteration, elapsed_before, started)
            if changed:
                continue
            stop_reason = attempt.reason
            break
        gains, gain_modes = attempt.backward.gains, modes
        if box is not None:
            state.feed_forward = gains.feedforward
        trust, predicted = adaptive.trust_ratio(cost, attempt.candidate_costs, step_sizes, attempt.backward)
        trusted = adaptive.is_trusted(trust, predicted, cfg.tol, cfg.trust)
        linearised_at = states
        new_states, new_cost = _forward(problem, backend, attempt.controls, state, simulated=False)
        lap("forward")
        ratio = new_cost / cost
        controls, states, cost = attempt.controls, new_states, new_cost
        state.controls = controls
        changed = False
        if adapting:
            state.basis_state, changed = adaptive.adapt(adapted, linearised_at, True, trusted, cfg.memory)
        record = IterationRecord(
            m,
            cost,
            1.0 - ratio,
            p,
            captured,
            n_pairs,
            attempt.step_size,
            attempt.mu_used,
            backend.workers_alive(),
            sec,
            trust_ratio=trust,
            predicted_decrease=predicted,
            trusted=trusted,
            **diagnostics,
            clamped=limits.at_limit(controls),
            pool=backend.phase_stats(),
        )
        _finish_iteration(state, record, on_iteration, elapsed_before, started)
        if ratio >= 1.0 - cfg.tol:
            if trusted:
                stop_reason = "converged"
                break
            if not changed:
                stop_reason = "stalled"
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
        simulations=dict(state.simulations),
        rollout_calls=state.rollout_calls,
        limits=limits,
    )
