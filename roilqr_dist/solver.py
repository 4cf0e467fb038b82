"""The RO-ILQR loop (the paper's Algorithm 1) against an abstract rollout backend.

Full-order ILQR is the same loop with ``basis = "identity"``.  Each iteration:
POD basis of the nominal trajectory -> reduced LTV model from perturbation
rollouts -> Riccati backward pass -> batched closed-loop line search -> the
accepted controls become the next nominal.  The cost never increases.

The loop stops as ``converged`` only with a full-order certificate: when the
relative decrease falls below ``tol`` (or no step is admissible), the gradient
of J over the whole control sequence is measured from rollouts
(:mod:`roilqr_dist.certificate`).  Below ``gtol`` the answer is optimal; above
it the measured gradient is the descent direction the reduced model missed, so
(with ``refine``) the loop takes the full-order step dU = -H^{-1} g, remembers
the trajectory it left in the snapshot set, and goes on.  Whatever stops the
loop is decided before the iteration's checkpoint, so a resumed run ends where
the uninterrupted one does.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import adaptive, certificate
from .backend import RolloutBackend
from .certificate import Certificate
from .config import SolverConfig
from .cost import state_weights, trajectory_cost
from .errors import ConfigError
from .initial import initial_controls, projected_initial
from .limits import Limits
from .pod import pod_basis
from .problems.base import Problem
from .rollouts import SIMULATOR, Gains, Nominal, PerturbSpec
from .step import MAX_ATTEMPTS, Attempt, ReducedModel, open_loop_step, regularised_step
from .stopping import STOP_MESSAGES, no_progress_since_check, resumed_stop
from .sysid import identify_with_holdout

PHASES = ("forward", "pod", "rollouts", "identification", "backward", "line_search", "certificate")
SIMULATION_PHASES = ("forward", "rollouts", "line_search", "certificate")  # the phases that count one-step simulations
# Re-exported: the update (roilqr_dist.step), the stop rules (.stopping) and the initial guess (.initial).
__all__ = ["MAX_ATTEMPTS", "STOP_MESSAGES", "Attempt", "initial_controls", "projected_initial"]
__all__ += ["regularised_step", "solve"]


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
    trusted: bool = True  # the model's prediction came true (actual / predicted >= trust)
    basis_level: str = "pod"  # pod | all modes | full order (the adaptation ladder)
    memory: int = 0  # remembered trajectories in this iteration's snapshot set
    certificate: float | None = None  # predicted relative gap of the full-order check (None: not checked)
    certified: bool = False  # the check passed (certificate <= gtol)
    gradient_norm: float | None = None  # |g| of the projected full-order gradient (None: not checked)
    refine_step: float = 0.0  # accepted step size along the check's dU = -H^-1 g (0: none taken)
    # Of ``seconds``, per phase: this process's time inside the model's step (see _Clock).
    simulator_seconds: dict[str, float] = field(default_factory=dict)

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
    rollout_calls: int = 0  # calls of the backend's forward, perturb, candidates and gradient
    feed_forward: np.ndarray | None = None  # k of the last accepted pass: warm start of the box QPs (limits only)
    basis_state: adaptive.BasisState = field(default_factory=adaptive.BasisState)  # snapshot memory and ladder level
    gains: Gains | None = None  # k_t, K_t of the last accepted backward pass (the policy)
    gain_modes: np.ndarray | None = None  # the basis K_t acts in
    modes: np.ndarray | None = None  # the basis of the last iteration
    certificate: Certificate | None = None  # the last full-order check
    stop: str | None = None  # the stop decision taken after the last iteration (None: go on)
    stop_rules: tuple[float, float, int] | None = None  # (tol, gtol, max_iter) it was taken under


@dataclass(frozen=True)
class SolveResult:
    """The outcome of :func:`solve`, read like scipy's ``OptimizeResult``.

    ``success`` is True only for ``stop_reason == "converged"``, which needs a
    passed full-order certificate (``certificate``); ``message`` says why the
    loop stopped in words.  ``simulations`` counts one-step simulations (one
    row advanced by one control step) per phase, as the backend reports them
    (both shipped backends answer the accepted candidate's forward pass from
    the line search's own states).  ``rollout_calls`` counts the backend calls.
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
    certificate: Certificate | None = None  # the last full-order check (at the final controls when converged)
    # (wall, in-process simulator) seconds of this call's initial forward pass, which no record holds
    initial_forward: tuple[float, float] = (0.0, 0.0)
    ladder: adaptive.Ladder | None = None  # the basis adaptation's rung and memory caps (None: it did not adapt)

    @property
    def iterations(self) -> int:
        return len(self.records)

    @property
    def success(self) -> bool:
        return self.stop_reason == "converged"

    @property
    def message(self) -> str:
        text = STOP_MESSAGES.get(self.stop_reason, self.stop_reason)
        if self.certificate is not None and self.certificate.cost == self.final_cost:
            text += f" ({self.certificate.describe()})"
        return text

    @property
    def total_simulations(self) -> int:
        return int(sum(self.simulations.values()))


@dataclass(frozen=True)
class _Run:
    """What stays fixed during a solve."""

    problem: Problem
    cfg: SolverConfig
    backend: RolloutBackend
    limits: Limits
    box: Limits | None  # None: the unconstrained code path, bit for bit
    step_sizes: np.ndarray
    adapting: bool
    ladder: adaptive.Ladder  # the adaptation's highest rung and memory within the memory budget
    snapshots: adaptive.SnapshotBuffer = field(default_factory=adaptive.SnapshotBuffer)


class _Clock:
    """Wall seconds per phase of one iteration, and of those the seconds this process spent in the model's step
    (an in-process backend's every step; a pool's driver steps nothing, its workers report their own)."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(PHASES, 0.0)
        self.simulator = dict.fromkeys(PHASES, 0.0)
        self._last, self._last_sim = time.perf_counter(), SIMULATOR.seconds

    def lap(self, phase: str) -> None:
        now, sim = time.perf_counter(), SIMULATOR.seconds
        self.seconds[phase] += now - self._last
        self.simulator[phase] += sim - self._last_sim
        self._last, self._last_sim = now, sim


def pod_step(run: _Run, states: np.ndarray, basis: adaptive.BasisState) -> tuple[np.ndarray | None, int, float]:
    """The basis Phi [n_x, p] (None: identity) of the snapshot set, its p and the energy it captures."""
    cfg, problem = run.cfg, run.problem
    if cfg.basis == "identity" or basis.level == adaptive.FULL_ORDER:
        return None, problem.n_x, 1.0
    snapshots = basis.snapshots(states, problem.goal if cfg.snapshots_include_goal else None, run.snapshots)
    energy = 1.0 if basis.level == adaptive.ALL_MODES else cfg.energy
    pod = pod_basis(snapshots, energy, cfg.max_modes or None)
    return pod.modes, pod.p, pod.captured


def cost_derivatives(problem: Problem, nominal: Nominal) -> tuple[np.ndarray, ...]:
    """Gradients and Hessians of J in reduced coordinates along the nominal."""
    c = problem.cost
    weights = state_weights(c, problem.horizon)
    l_x = np.multiply(2.0 * weights[:, None], dx := nominal.states - problem.goal, out=dx)  # one [T+1, n_x] temporary
    l_a = nominal.project(l_x)
    l_aa = 2.0 * weights
    l_u = 2.0 * c.r * nominal.controls
    l_uu = 2.0 * c.r * np.eye(problem.n_u)
    return l_a, l_aa, l_u, l_uu


def forward_pass(run: _Run, controls: np.ndarray, work: LoopState) -> tuple[np.ndarray, float]:
    """States and cost of the nominal under ``controls`` (T one-step simulations)."""
    states = run.backend.forward(controls)
    work.rollout_calls += 1
    work.simulations["forward"] += controls.shape[0]
    return states, float(trajectory_cost(run.problem.cost, run.problem.goal, states, controls))


def accept(run: _Run, controls: np.ndarray, work: LoopState) -> tuple[np.ndarray, float]:
    """States and cost of an accepted line-search candidate, at the simulations the backend reports."""
    states, simulations = run.backend.accepted_states(controls)
    work.rollout_calls += 1
    work.simulations["forward"] += simulations
    return states, float(trajectory_cost(run.problem.cost, run.problem.goal, states, controls))


def certify(run: _Run, work: LoopState, nominal: Nominal, cost: float, model: ReducedModel, clock: _Clock):
    """The full-order check at the (published) ``nominal``: the certificate and its step dU = -H^-1 g."""
    problem = run.problem
    grad = run.backend.gradient(problem, nominal, certificate.CHECK)
    work.rollout_calls += 1
    work.simulations["certificate"] += grad.simulations
    weights = state_weights(problem.cost, problem.horizon)
    hessian = certificate.model_hessian(model.a, model.b, weights, problem.cost.r)
    cert, step = certificate.check(
        work.iteration, cost, grad, nominal.controls, run.box, hessian, run.cfg.gtol, previous=work.certificate
    )
    clock.lap("certificate")
    return cert, step


def iterate(run: _Run, work: LoopState, states: np.ndarray, cost: float):
    """One iteration of Algorithm 1 (+ the certificate): (states, cost, record, stop reason or None)."""
    problem, cfg, backend = run.problem, run.cfg, run.backend
    m, controls, clock = work.iteration, work.controls, _Clock()
    basis = work.basis_state
    modes, p, captured = pod_step(run, states, basis)
    level = adaptive.LEVEL_NAMES[adaptive.FULL_ORDER if modes is None else basis.level]
    n_pairs = (cfg.pairs or p + problem.n_u) + cfg.holdout
    if n_pairs - cfg.holdout < p + problem.n_u:
        raise ConfigError(
            f"pairs = {cfg.pairs} is below p + n_u = {p + problem.n_u} at iteration {m}; use pairs = 0 (auto) or more"
        )
    nominal = Nominal(states, controls, modes, run.box)
    backend.set_nominal(nominal)
    clock.lap("pod")
    batch = backend.perturb(PerturbSpec(cfg.seed, m, n_pairs, cfg.sigma))
    work.rollout_calls += 1
    work.simulations["rollouts"] += problem.horizon * 2 * n_pairs
    clock.lap("rollouts")
    a, b, residual = identify_with_holdout(batch, problem.horizon, cfg.holdout)
    du_box = (None, None) if run.box is None else run.box.step_box(controls)
    model = ReducedModel(a, b, cost_derivatives(problem, nominal), du_box)
    clock.lap("identification")
    attempt = regularised_step(
        cfg,
        backend,
        model,
        cost=cost,
        mu=work.mu,
        step_sizes=run.step_sizes,
        work=work,
        lap=clock.lap,
        warm_start=work.feed_forward,
    )
    work.iteration, work.mu = m + 1, attempt.mu
    facts = {"iteration": m, "modes": p, "energy_captured": captured, "pairs": n_pairs}
    facts.update(holdout_residual=residual, basis_level=level, memory=len(basis.memory))
    old_cost, trust, predicted, trusted, changed = cost, float("nan"), float("nan"), False, False
    if attempt.accepted:
        work.gains, work.gain_modes = attempt.backward.gains, modes
        if run.box is not None:
            work.feed_forward = attempt.backward.gains.feedforward
        trust, predicted = adaptive.trust_ratio(cost, attempt.candidate_costs, run.step_sizes, attempt.backward)
        trusted = adaptive.is_trusted(trust, cfg.trust)
        if run.adapting:
            shrink = trusted or adaptive.is_small(predicted, cfg.tol)
            work.basis_state, changed = adaptive.adapt(basis, states, True, shrink, run.ladder.memory, run.ladder.top)
        states, cost = accept(run, attempt.controls, work)
        controls = work.controls = attempt.controls
        clock.lap("forward")
        settled = cost / old_cost >= 1.0 - cfg.tol and not (changed and not trusted)
    else:
        if run.adapting:
            work.basis_state, changed = adaptive.adapt(basis, states, False, False, run.ladder.memory, run.ladder.top)
        settled = not changed
    stop, check, pool = None, {}, backend.phase_stats()
    if settled:
        checked = Nominal(states, controls, modes, run.box)  # the rows and the refining step start here
        backend.set_nominal(checked)
        previous = work.certificate
        cert, direction = certify(run, work, checked, cost, model, clock)
        work.certificate = cert
        check = {"certificate": cert.measure, "certified": cert.certified, "gradient_norm": cert.gradient_norm}
        stop = "converged" if cert.certified else (attempt.reason or "stalled")
        if not cert.certified and cfg.refine and not no_progress_since_check(previous, cost):
            refined = open_loop_step(
                cfg, backend, direction, -2.0 * cert.measure * cost, cost=cost, mu=work.mu,
                step_sizes=run.step_sizes, work=work,
            )  # fmt: skip
            clock.lap("line_search")
            if refined.accepted:
                if run.adapting:  # the reduced model missed where the step goes: show it the trajectory left
                    work.basis_state = adaptive.remember(work.basis_state, states, run.ladder.memory)
                states, cost = accept(run, refined.controls, work)
                controls = work.controls = refined.controls
                check["refine_step"] = refined.step_size
                clock.lap("forward")
                stop = None
        pool.update({f"certificate {phase}": stats for phase, stats in backend.phase_stats().items()})
    work.modes = modes
    if stop is None and work.iteration >= cfg.max_iter:
        stop = "max_iter"
    record = IterationRecord(
        **facts,
        cost=cost,
        relative_decrease=1.0 - cost / old_cost,
        step=attempt.step_size,
        mu=attempt.mu_used if attempt.accepted else attempt.mu,
        workers=backend.workers_alive(),
        seconds=clock.seconds,
        simulator_seconds=clock.simulator,
        trust_ratio=trust,
        predicted_decrease=predicted,
        trusted=trusted,
        clamped=run.limits.at_limit(controls),
        pool=pool,
        **check,
    )
    return states, cost, record, stop


def solve(
    problem: Problem,
    cfg: SolverConfig,
    backend: RolloutBackend,
    on_iteration: Callable[[IterationRecord, LoopState], None] | None = None,
    resume: LoopState | None = None,
) -> SolveResult:
    """Run RO-ILQR (or ILQR with the identity basis) until certified, stalled, or max_iter."""
    started = time.perf_counter()
    limits = cfg.limits(problem)
    run = _Run(
        problem=problem,
        cfg=cfg,
        backend=backend,
        limits=limits,
        box=limits if limits.bounded else None,
        step_sizes=np.asarray(cfg.steps, dtype=float),
        adapting=cfg.adapt and cfg.basis == "pod",
        ladder=adaptive.ladder(problem.n_x, problem.n_u, problem.horizon, cfg),
    )
    work = resume or LoopState(0, initial_controls(problem, cfg), cfg.mu_init, float("nan"))
    if run.adapting:  # a resume under a smaller memory budget (a replan's warm start keeps its basis)
        work.basis_state = work.basis_state.within(run.ladder.memory)
    elapsed_before = work.seconds
    clock = _Clock()
    states, cost = forward_pass(run, work.controls, work)
    clock.lap("forward")
    if resume is None:
        work.initial_cost = cost
    stop = resumed_stop(work, cfg) if resume is not None else None
    if stop is None and work.iteration >= cfg.max_iter:
        stop = "max_iter"
    while stop is None:
        states, cost, record, stop = iterate(run, work, states, cost)
        work.records.append(record)
        work.stop, work.stop_rules = stop, (cfg.tol, cfg.gtol, cfg.max_iter)
        work.seconds = elapsed_before + time.perf_counter() - started
        if on_iteration:
            on_iteration(record, work)
    return SolveResult(
        states=states,
        controls=work.controls,
        gains=work.gains,
        modes=work.modes,
        initial_cost=work.initial_cost,
        final_cost=cost,
        records=work.records,
        stop_reason=stop,
        seconds=elapsed_before + time.perf_counter() - started,
        gain_modes=work.gain_modes,
        simulations=dict(work.simulations),
        rollout_calls=work.rollout_calls,
        limits=limits,
        certificate=work.certificate,
        initial_forward=(clock.seconds["forward"], clock.simulator["forward"]),
        ladder=run.ladder if run.adapting else None,
    )
