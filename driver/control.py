"""`roilqr control`: a controller that plans with a model, closing the loop on a plant that is not the model.

Three modes are compared under the same process-noise draws (keyed by
(seed, episode) as in ``roilqr evaluate``):

- ``open_loop``: the first plan's u_bar;
- ``feedback``: the first plan's law u_bar_t + K_t Phi^T (x_t - x_bar_t);
- ``mpc``: at t = k, 2k, ... the controller observes the plant state and
  re-solves the model's problem from it (a :class:`roilqr_dist.horizon.SubProblem`:
  the remaining steps with the terminal weight at T, or a window of H steps),
  warm-started from the previous plan shifted by k steps (the controls its
  law applies to the model from the observed state), its trajectory
  remembered in the snapshot set, for at most ``replan_iterations``
  iterations; the new plan's law runs until the next replan.  With
  ``estimate`` (field names) the controller is adaptive: before each replan
  it re-fits those fields of the model to every plant transition observed so
  far (:mod:`roilqr_dist.estimate`) and replans the model so corrected.
  Without it the replan is offset-free by default (``offset``): it adds the
  estimate d of the model's one-step error on the plant to every model step
  (see :func:`roilqr_dist.estimate.offset_estimate`); with estimated fields the offset is off
  unless asked for, since what the fields leave is mostly the last noise draw.

Every mode's plant steps go through :func:`roilqr_dist.closed_loop.closed_loop`
(the line search's and ``evaluate``'s rollout).  A replan is an ordinary
:func:`roilqr_dist.solver.solve` on the run's backend; its random streams are
keyed by (seed, episode, replan, iteration, t) through the replan's seed, so
the numbers are the same serially and on any number of workers.  Replans run
with ``refine = False``: the decrease test may still stop one early, with the
full-order check of its (short) sub-problem, but no refining step is taken; and
``adapt = False``: no climb of the basis ladder (docs/control.md).  Files: :mod:`driver.control_io`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from roilqr_dist import estimate as est
from roilqr_dist import horizon as hz
from roilqr_dist.adaptive import BasisState
from roilqr_dist.backend import SerialBackend
from roilqr_dist.closed_loop import closed_loop
from roilqr_dist.config import RunConfig, from_dict
from roilqr_dist.errors import ConfigError, SimulationError
from roilqr_dist.policy import noise_draws
from roilqr_dist.solver import LoopState, solve
from roilqr_dist.validation import non_negative, one_of, optional_int, positive_int

from . import artifacts, control_io
from .backends import check_backend, check_worker_options, open_backend
from .control_io import INFO, Episodes, Plan, check_plant, info_columns, plant_config, plant_cost
from .progress import Progress

MODES = ("open_loop", "feedback", "mpc")
REPLAN_STREAM = 3  # seed-tree tag of the replans (rollouts.py uses 0..2)


@dataclass(frozen=True)
class ControlOptions:
    """How to close the loop: noise, episodes, replanning, horizon, modes, and where the replans run."""

    noise: float = 0.0
    episodes: int = 1
    replan_every: int = 1
    replan_iterations: int = 3
    estimate: tuple[str, ...] = ()  # model fields re-fitted to the plant's transitions before each replan
    offset: bool | None = None  # add the estimated model error d to every model step (None: on without estimate)
    horizon: int | None = None  # window length H (None: shrinking horizon to the model's T)
    steps: int | None = None  # episode length S (None: T)
    modes: tuple[str, ...] = MODES
    backend: str = "ray"
    address: str | None = None
    workers: int | None = None
    num_cpus: int | None = None

    def __post_init__(self) -> None:
        estimate = (self.estimate,) if isinstance(self.estimate, str) else tuple(self.estimate)
        object.__setattr__(self, "estimate", tuple(str(name) for name in estimate))
        if self.offset is None:
            object.__setattr__(self, "offset", not self.estimate)
        non_negative("noise", self.noise)
        positive_int("episodes", self.episodes)
        positive_int("replan_every", self.replan_every)
        positive_int("replan_iterations", self.replan_iterations)
        optional_int("horizon", self.horizon, 1)
        optional_int("steps", self.steps, 1)
        if not self.modes:
            raise ConfigError(f"modes must name at least one of {', '.join(MODES)}")
        for mode in self.modes:
            one_of("modes", mode, MODES)
        check_backend(self.backend)
        check_worker_options(self.workers, None, self.num_cpus)
        if self.estimate and "mpc" not in self.modes:
            raise ConfigError("estimate: only the mpc mode replans (and fits); add mpc to modes")
        if self.steps is not None and self.horizon is None:
            raise ConfigError("steps needs horizon (a window of H steps); without it an episode has the model's T")
        if self.horizon is not None and self.replan_every > self.horizon:
            raise ConfigError(f"replan_every = {self.replan_every} exceeds the window horizon = {self.horizon}")

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "modes": list(self.modes), "estimate": list(self.estimate)}


def replan_seed(seed: int, episode: int, replan: int) -> int:
    """The solver seed of a replan: its perturbation streams are keyed by (seed, episode, replan, iteration, t)."""
    return int(np.random.SeedSequence(seed, spawn_key=(REPLAN_STREAM, episode, replan)).generate_state(1)[0])


def apply_plan(plant, plan: Plan, x, t: int, n: int, noise, loop: str, what: str, offset: np.ndarray | None = None):
    """``n`` plant steps from state ``x`` at time ``t`` under ``plan`` (closed or open loop): (controls, states).

    ``offset`` is added to every step (a model corrected by its estimated error, for a replan's warm start).
    """
    j = t - plan.t0
    policy = plan.policy
    nominal = dataclasses.replace(policy.nominal, states=policy.x_bar[j : j + n + 1], controls=policy.u_bar[j : j + n])
    view = hz.SubProblem(plant, hz.HorizonSpec.of(x, t, n, window=True, offset=offset))
    gains = policy.feedback[j : j + n] if loop == "closed" else None
    rows = None if noise is None else noise[None, t : t + n]
    costs, controls, states = closed_loop(view, nominal, gains, np.zeros((1, n, plant.n_u)), rows, what=what)
    if not np.isfinite(costs[0]) or not np.all(np.isfinite(states)):
        raise SimulationError(f"plant {plant.name}: non-finite state (NaN or inf) during {what}")
    return controls[0], states[0]


class Planner:
    """Solves the model's sub-problems on the run's backend (serial, or the Ray pool's workers re-viewed)."""

    def __init__(self, run_config: RunConfig, model, options: ControlOptions) -> None:
        self.run_config, self.model, self.options = run_config, model, options
        self.pool, self.close_pool, self.where = None, (lambda: None), None
        self._estimated: tuple[est.Fields, Any] | None = None  # the last model built with estimated fields
        if options.backend == "ray":
            self.pool, self.close_pool, self.where = open_backend(
                "ray", run_config, model, address=options.address, num_cpus=options.num_cpus, workers=options.workers
            )

    def base(self, fields: est.Fields | None):
        """The model, or the model with estimated ``fields`` (the last one built is kept)."""
        if not fields:
            return self.model
        if self._estimated is None or self._estimated[0] != fields:
            self._estimated = (fields, est.model_with(self.run_config, fields))
        return self._estimated[1]

    def solve(self, spec: hz.HorizonSpec | None, cfg, resume: LoopState | None):
        problem = hz.view(self.base(None if spec is None else spec.fields), spec)
        if self.pool is None:
            return problem, solve(problem, cfg, SerialBackend(problem), resume=resume)
        self.pool.set_view(spec)
        return problem, solve(problem, cfg, self.pool, resume=resume)

    def workers(self) -> int:
        return 1 if self.pool is None else self.pool.workers_alive()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
        self.close_pool()


def _plan_of(run_config: RunConfig, problem, result, t0: int, seconds: float, previous: Plan | None) -> Plan:
    policy, _ = artifacts.policy_from_result(run_config, problem, result)
    if not policy.has_feedback and previous is not None:  # no accepted iteration: keep the previous law's gains
        j = t0 - previous.t0
        old = previous.policy
        gains = old.feedback[j : j + policy.horizon]
        if gains.shape[0] == policy.horizon:
            policy = dataclasses.replace(policy, feedback=gains.copy(), Phi=old.Phi, has_feedback=old.has_feedback)
    return Plan(t0, policy, result.iterations, seconds, float(result.final_cost))


def first_plan(planner: Planner, window: int | None) -> Plan:
    """A cold solve of the model (over the window from x0 when one is set)."""
    model = planner.model
    spec = None if window is None else hz.HorizonSpec.of(model.x0, 0, window, window=True)
    started = time.perf_counter()
    problem, result = planner.solve(spec, planner.run_config.solver, None)
    return _plan_of(planner.run_config, problem, result, 0, time.perf_counter() - started, None)


def warm_start(model, previous: Plan, x: np.ndarray, t: int, steps: int, offset: np.ndarray | None) -> np.ndarray:
    """The previous plan's law run on the model from the observed ``x`` (then its last control held), [steps, n_u].

    What the law would apply is a better start than the shifted u_bar: the
    replan's cost starts at the law's and the solver never increases it.
    """
    covered = min(steps, previous.policy.horizon - (t - previous.t0))
    try:
        controls, _ = apply_plan(model, previous, x, t, covered, None, "closed", "a replan's warm start", offset)
    except SimulationError:  # the model blows up under the law from x: start from the shifted u_bar
        return previous.shifted_controls(t, steps)
    if covered < steps:
        controls = np.vstack([controls, np.repeat(controls[-1:], steps - covered, axis=0)])
    return controls


def replan(
    planner: Planner, previous: Plan, x, t: int, seed: int, episode: int, index: int, offset=None, fields=None
) -> Plan:
    """The model's problem (with estimated ``fields``, its steps plus ``offset``) from the observed ``x`` at ``t``.

    Warm-started from t (:func:`warm_start`).
    """
    o, model = planner.options, planner.base(fields)
    steps = hz.steps_left(model.horizon, t, o.horizon)
    spec = hz.HorizonSpec.of(x, t, steps, window=o.horizon is not None, offset=offset, fields=fields)
    cfg = dataclasses.replace(
        planner.run_config.solver, max_iter=o.replan_iterations, refine=False, adapt=False,
        seed=replan_seed(seed, episode, index),
    )  # fmt: skip
    memory = (previous.policy.x_bar[t - previous.t0 :],)  # the previous plan's path: its basis directions
    warm = LoopState(0, warm_start(model, previous, x, t, steps, offset), cfg.mu_init, float("nan"))
    warm.basis_state = BasisState(memory)
    started = time.perf_counter()
    problem, result = planner.solve(spec, cfg, warm)
    return _plan_of(planner.run_config, problem, result, t, time.perf_counter() - started, previous)


def fixed_modes(plant, model, plan: Plan, options: ControlOptions, seed: int, steps: int) -> dict[str, Episodes]:
    """open_loop and feedback: the first plan applied to the plant in every episode."""
    out = {}
    for mode, loop in (("open_loop", "open"), ("feedback", "closed")):
        if mode not in options.modes:
            continue
        states = np.empty((options.episodes, steps + 1, plant.n_x))
        controls = np.empty((options.episodes, steps, plant.n_u))
        for e in range(options.episodes):
            noise = noise_draws(options.noise, seed, e, steps, plant.n_x)
            what = f"the {mode} mode of episode {e}"
            controls[e], states[e] = apply_plan(plant, plan, plant.x0, 0, steps, noise, loop, what)
        costs = np.array([plant_cost(model, states[e], controls[e])[0] for e in range(options.episodes)])
        out[mode] = Episodes(states, controls, np.zeros((options.episodes, steps, len(info_columns(())))), costs)
    return out


def mpc_episodes(planner: Planner, plant, first: Plan, seed: int, steps: int, store, reporter: Progress) -> Episodes:
    """Every mpc episode, resumed from the checkpoint's last completed replan when there is one."""
    o, model = planner.options, planner.model
    run = store.load_mpc() if store is not None else None
    if run is None:
        e0 = t = replans = 0
        plan = first
        mpc = Episodes(
            np.zeros((o.episodes, steps + 1, plant.n_x)),
            np.zeros((o.episodes, steps, plant.n_u)),
            np.zeros((o.episodes, steps, len(info_columns(o.estimate)))),
        )
        mpc.states[0, 0] = plant.x0
    else:
        e0, t, replans, plan, mpc = run
    for e in range(e0, o.episodes):
        noise = noise_draws(o.noise, seed, e, steps, plant.n_x)
        if t == 0:
            plan, replans = first, 0
            mpc.states[e, 0] = plant.x0
        while t < steps:
            if t > 0 and t % o.replan_every == 0 and (t > plan.t0):
                replans += 1
                started = time.perf_counter()  # a replan's seconds include its fit and offset
                fields, fitted = None, ""
                if o.estimate:
                    fields, sims = est.fit_fields(planner.run_config, o.estimate, mpc.states[e, : t + 1],
                                                  mpc.controls[e, :t])  # fmt: skip
                    mpc.info[e, t, control_io.SIMULATIONS_AT :] = (sims, *(value for _, value in fields))
                    fitted = ", " + ", ".join(f"{name} = {value:.6g}" for name, value in fields)
                estimated = planner.base(fields)
                offset = est.offset_estimate(estimated, mpc.states[e], mpc.controls[e], t) if o.offset else None
                plan = replan(planner, plan, mpc.states[e, t], t, seed, e, replans, offset, fields)
                seconds = time.perf_counter() - started
                mpc.info[e, t, :3] = (1, plan.iterations, seconds)
                reporter.note(
                    f"episode {e} t = {t}: replan {replans}{fitted}, {plan.iterations} iterations, model cost "
                    f"{plan.cost:.6e}, {seconds:.3f} s"
                )
                if store is not None:
                    store.save_mpc(e, t, replans, plan, mpc)
            n = min(o.replan_every - t % o.replan_every, steps - t)
            mpc.info[e, t : t + n, 3] = plan.policy.p
            what = f"the mpc mode of episode {e} at t = {t}"
            mpc.controls[e, t : t + n], seg = apply_plan(plant, plan, mpc.states[e, t], t, n, noise, "closed", what)
            mpc.states[e, t : t + n + 1] = seg
            t += n
        t = 0
    mpc.costs = np.array([plant_cost(model, mpc.states[e], mpc.controls[e])[0] for e in range(o.episodes)])
    return mpc


@dataclass(frozen=True)
class ControlResult:
    """What ``control`` measured: per mode the plant trajectories and costs; the plans' timings."""

    settings: dict[str, Any]
    modes: dict[str, Episodes]
    first_plan: Plan
    output: Any = None

    def summary(self) -> dict[str, Any]:
        return control_io.summary(self.settings, self.modes, self.first_plan)


def _model_config(model: Any, sets: Mapping[str, Any] | None, seed: int | None, backend: str):
    """(run config, first plan or None, where it came from): a run directory's result, or a problem to solve."""
    run = control_io.open_model_run(model)
    if run is not None:
        if sets:
            raise ConfigError("set: a run directory's model is its config; fields cannot be changed")
        return run
    from .resolve import resolve_run

    return resolve_run(model, set=sets, seed=seed, backend=backend), None


def control(
    model: Any = None,
    *,
    set: Mapping[str, Any] | None = None,
    plant_set: Mapping[str, Any] | None = None,
    plant: str | None = None,
    seed: int | None = None,
    output: Any = None,
    resume: Any = None,
    progress: bool = True,
    **options: Any,
) -> ControlResult:
    """Episodes of a closed loop between a controller planning with ``model`` and a plant (see ``roilqr control``).

    ``options`` are :class:`ControlOptions`' fields (``noise``, ``episodes``,
    ``replan_every``, ``replan_iterations``, ``estimate``, ``offset``, ``horizon``, ``steps``, ``modes``,
    ``backend``, ``address``, ``workers``, ``num_cpus``).  ``model`` is a
    problem name or import path (with ``set``), or a finished run's directory
    or URI (its result is the first plan).  ``output`` gets control.json,
    control.parquet, control.png and a checkpoint after each replan;
    ``resume=DIR`` continues a killed run from its last completed replan.
    """
    if resume is not None:
        settings = control_io.read_settings(resume)
        run_config, first = from_dict(settings["model"]), None
        plant_rc, opts, seed_ = from_dict(settings["plant"]), ControlOptions(**settings["options"]), settings["seed"]
        output, source = resume, settings["source"]
    else:
        try:
            opts = ControlOptions(**{k: tuple(v) if k == "modes" else v for k, v in options.items()})
        except TypeError as exc:
            raise ConfigError(f"control: {exc}") from None
        if model is None:
            raise ConfigError("control needs a MODEL (a problem name, module:Class or a run directory) or resume=DIR")
        run_config, first = _model_config(model, set, seed, opts.backend)
        plant_rc = plant_config(run_config, plant, plant_set or {})
        seed_, source = run_config.solver.seed, str(model)
    est.check_fields(run_config, opts.estimate)
    base, plant_model = run_config.build_problem(), plant_rc.build_problem()
    check_plant(base, plant_model)
    if opts.horizon is None and first is not None and first.policy.horizon != base.horizon:
        raise ConfigError(f"the run's plan has {first.policy.horizon} steps, the model T = {base.horizon}")
    steps = opts.steps or base.horizon
    if {"open_loop", "feedback"} & frozenset(opts.modes) and steps > (opts.horizon or base.horizon):
        raise ConfigError(f"steps = {steps} exceeds the first plan's horizon: only modes = mpc can run past it")
    settings = {
        "format": control_io.SETTINGS_FORMAT, "source": source, "model": run_config.to_dict(),
        "plant": plant_rc.to_dict(), "options": opts.to_dict(), "seed": seed_, "steps": steps,
    }  # fmt: skip
    store = control_io.ControlStore.open(output, settings) if output is not None else None
    reporter = Progress(run_config.problem, 0, quiet=not progress)
    planner = None
    try:
        planner = Planner(run_config, base, opts)
        reporter.note(f"controller backend {opts.backend}, {planner.workers()} worker(s); plant {plant_model.name}")
        if first is None and store is not None:
            first = store.load_first()
        if first is None or (opts.horizon is not None and first.policy.horizon != opts.horizon):
            first = first_plan(planner, opts.horizon)
            reporter.note(f"first plan: {first.iterations} iterations, cost {first.cost:.6e}, {first.seconds:.3f} s")
        modes = fixed_modes(plant_model, base, first, opts, seed_, steps)
        if store is not None:
            store.save_first(first)
        if "mpc" in opts.modes:
            modes["mpc"] = mpc_episodes(planner, plant_model, first, seed_, steps, store, reporter)
        settings["workers"] = planner.workers()
    except BaseException:
        if store is not None:
            store.remove_if_empty()  # a run that failed before its first file leaves no empty directory
        raise
    finally:
        if planner is not None:
            planner.close()
    result = ControlResult(settings, {m: modes[m] for m in opts.modes}, first)
    if store is not None:
        result = dataclasses.replace(result, output=store.write_results(result, base))
    for mode, ep in result.modes.items():
        reporter.note(f"{mode:>9}: plant cost {control_io.mean_std(ep.costs)}")
    return result


__all__ = ["INFO", "MODES", "ControlOptions", "ControlResult", "Plan", "control", "plant_config"]
