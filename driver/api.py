"""The public Python API: ``run``, ``load``, ``evaluate`` and ``control``, the way the CLI uses them.

One call solves a problem, the way ``scipy.optimize.minimize`` does::

    from driver.api import run
    result = run("burgers", set={"max_iter": 20}, backend="serial")
    print(result.success, result.stop_reason, result.final_cost, result.simulations)

``backend="ray"`` with ``address=None`` starts a private single-node Ray
cluster for the call and shuts it down at the end, exactly as ``roilqr run``
does, so repeated calls in a notebook leave no Ray processes behind; when this
process is already connected to Ray (``ray.init`` by the user), the call uses
that connection and leaves it open.  ``output=None`` keeps everything in
memory; a directory or a store URI (``s3://BUCKET/PREFIX``, see
:mod:`driver.storage`) gets the same files as the CLI writes (``summary.json``
last, so its presence means the run completed) and a checkpoint after every
iteration, which ``resume=`` continues from bit-exactly.
"""

from __future__ import annotations

import inspect
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roilqr_dist.config import RunConfig, from_dict
from roilqr_dist.errors import ConfigError
from roilqr_dist.policy import FeedbackPolicy
from roilqr_dist.problems import PROBLEMS
from roilqr_dist.rollouts import Gains
from roilqr_dist.solver import IterationRecord, LoopState, SolveResult, projected_initial, solve

from . import artifacts, checkpoint, storage
from . import formats as f
from .backends import (
    check_backend,
    check_timeout,
    check_worker_options,
    close_in_background,
    open_backend,
    preload_in_background,
)
from .control import ControlResult, control
from .evaluate import Evaluation, EvaluationOptions, evaluate_dir, evaluate_policy
from .progress import Progress
from .resolve import resolve_run
from .results import certificate_from_summary, read_summary, write_results


@dataclass(frozen=True)
class RunResult:
    """A finished run: the solver's :class:`SolveResult` plus where and how it ran.

    The solver's answer is also read as attributes of the run, scipy-style
    (``run.success``, ``run.final_cost``, ...): each is ``run.result``'s.
    """

    result: SolveResult
    config: RunConfig
    policy: FeedbackPolicy
    output: Path | str | None  # results directory, or the store URI it went to (None: nothing was written)
    backend: str  # "serial" or "ray"
    address: str | None  # "embedded", a cluster address, or None for serial
    workers: int  # rollout workers alive at the end (1 for serial)
    wall_seconds: float  # the whole call: cluster start, solve, files

    @property
    def success(self) -> bool:
        return self.result.success

    @property
    def stop_reason(self) -> str:
        return self.result.stop_reason

    @property
    def message(self) -> str:
        return self.result.message

    @property
    def final_cost(self) -> float:
        return self.result.final_cost

    @property
    def initial_cost(self) -> float:
        return self.result.initial_cost

    @property
    def iterations(self) -> int:
        return self.result.iterations

    @property
    def simulations(self) -> dict[str, int]:
        return self.result.simulations

    @property
    def rollout_calls(self) -> int:
        return self.result.rollout_calls

    @property
    def controls(self) -> np.ndarray:
        return self.result.controls

    @property
    def states(self) -> np.ndarray:
        return self.result.states

    @property
    def records(self) -> list[IterationRecord]:
        return self.result.records


# ---- resolving what to run ---------------------------------------------------


# Fields a resumed run may change: they decide when to stop, not what an iteration computes.
RESUME_FIELDS = ("max_iter", "tol", "gtol")


def _extend(run_config: RunConfig, changes: Mapping[str, Any], where: Any) -> RunConfig:
    """The checkpoint's config with new stopping rules (``max_iter``, ``tol``, ``gtol``) and nothing else changed."""
    if not changes:
        return run_config
    other = sorted(set(changes) - set(RESUME_FIELDS))
    if other:
        raise ConfigError(
            f"resume: only {', '.join(RESUME_FIELDS)} may change when resuming {where}, not {', '.join(other)}"
        )
    data = run_config.to_dict()
    data["solver"] = {**data["solver"], **changes}
    return from_dict(data)


def _prepare_output(output: str | Path) -> tuple[storage.RunStore, bool]:
    """The results location, made (locally) or checked (bucket, credentials, endpoint) before any cluster starts."""
    local = "://" not in str(output) or str(output).startswith("file://")
    created = local and not Path(str(output).removeprefix("file://")).exists()
    return storage.open_dir(output, create=True), created


def _remove_if_empty(out_dir: storage.RunStore | None, created: bool) -> None:
    """Leave no empty results directory behind a run that never started."""
    path = out_dir.local_path if out_dir is not None else None
    if created and path is not None and path.is_dir() and not any(path.iterdir()):
        path.rmdir()


IterationCallback = Callable[[IterationRecord, LoopState], None]


def _iteration_callback(on_iteration: Callable | None) -> IterationCallback | None:
    """``on_iteration(record, state)``, as :func:`roilqr_dist.solver.solve` calls it.

    A callable of one parameter, ``on_iteration(record)``, is the older form:
    it keeps working and gets a DeprecationWarning.
    """
    if on_iteration is None:
        return None
    try:
        inspect.signature(on_iteration).bind(None, None)
    except TypeError:
        warnings.warn(
            "on_iteration(record) is deprecated: take (record, state), as roilqr_dist.solver.solve passes",
            DeprecationWarning,
            stacklevel=3,
        )
        return lambda record, state: on_iteration(record)
    except ValueError:  # no signature to read (some builtins): the documented form
        pass
    return on_iteration


def _what_to_run(problem: Any, resume: Any, layers: dict[str, Any]) -> tuple[RunConfig, LoopState | None]:
    """The run's config, and the checkpointed loop state when it resumes one."""
    if resume is not None:
        run_config, resume_state = checkpoint.load(resume)
        if isinstance(problem, str) and problem != run_config.problem:
            raise ConfigError(f"resume: {resume} holds a {run_config.problem} run, not {problem}")
        return _extend(run_config, layers.get("set") or {}, resume), resume_state
    if problem is None:
        raise ConfigError(
            f"run needs a problem ({', '.join(PROBLEMS)}, module:Class or a model instance) or resume=DIR"
        )
    return resolve_run(problem, **layers), None


def _note_projection(model: Any, run_config: RunConfig, reporter: Progress) -> None:
    """Project the initial guess into the actuator limits (a bad init file fails here, before any cluster starts)."""
    _, projected = projected_initial(model, run_config.solver)
    if projected:
        box = run_config.solver.limits(model).describe()
        reporter.note(f"initial guess projected into the actuator limits ({box}): {projected} control value(s) clamped")


# ---- the calls -----------------------------------------------------------------


def run(
    problem: Any = None,
    *,
    set: Mapping[str, Any] | None = None,
    config: str | Path | Mapping[str, Any] | None = None,
    preset: str | None = None,
    basis: str | None = None,
    seed: int | None = None,
    backend: str = "ray",
    address: str | None = None,
    workers: int | None = None,
    max_workers: int | None = None,
    num_cpus: int | None = None,
    output: str | Path | None = None,
    resume: str | Path | None = None,
    progress: bool = True,
    on_iteration: IterationCallback | None = None,
    worker_timeout: float | None = None,
    wait_for_workers: bool = False,
) -> RunResult:
    """Solve ``problem`` with RO-ILQR (``basis="identity"``: full-order ILQR).

    Args:
        problem: a built-in name (see :data:`roilqr_dist.problems.PROBLEMS`),
            an import path ``"pkg.module:Class"``, or a model instance (its class
            has a ``Config`` dataclass, the instance its ``.config``).
        set: problem and solver fields, e.g. ``{"N": 32, "max_iter": 50}``.
        config: a TOML file (flat, or ``[problem]``/``[solver]`` tables) or a dict.
        preset, basis, seed: shortcuts for those fields (``preset="paper"``).
        backend: ``"ray"`` (worker pool) or ``"serial"`` (this process); see :data:`driver.backends.BACKENDS`.
        address: None for an embedded local cluster, or ``"auto"`` / ``"HOST:PORT"``.
        workers, max_workers, num_cpus: pool size, its growth bound, the embedded cluster's CPUs.
        output: results directory or store URI (``s3://BUCKET/PREFIX``, ``gs://...``; None: write nothing).
        resume: a results directory or URI whose checkpoint to continue (``problem`` may be omitted).
        progress: print one line per iteration.
        on_iteration: called as ``on_iteration(record, state)`` after each iteration, with its
            :class:`IterationRecord` and the :class:`LoopState` (as ``solve`` calls it); the older
            one-parameter form ``on_iteration(record)`` still works, with a DeprecationWarning.
        worker_timeout: seconds a rollout call may run before its worker is declared
            hung, killed and replaced (default: ``workers.calls.DEFAULT_WORKER_TIMEOUT_S``, 120).
        wait_for_workers: block until the pool has all its workers before the first
            iteration (benchmarks); by default a pool starts with what fits at once
            and grows between iterations, so jobs sharing a cluster all progress.
    """
    wall = time.perf_counter()
    check_backend(backend)
    check_worker_options(workers, max_workers, num_cpus)
    check_timeout(worker_timeout)
    callback = _iteration_callback(on_iteration)
    layers = {"set": set, "config": config, "preset": preset, "basis": basis, "seed": seed, "backend": backend}
    run_config, resume_state = _what_to_run(problem, resume, layers)
    output = resume if resume is not None and output is None else output
    instance = problem if not isinstance(problem, str) and problem is not None and not set and config is None else None
    model = instance if instance is not None else run_config.build_problem()
    reporter = Progress(run_config.problem, run_config.solver.max_iter, quiet=not progress)
    if resume_state is None:
        _note_projection(model, run_config, reporter)
    out_dir, created = _prepare_output(output) if output is not None else (None, False)
    if backend == "ray":  # overlaps the cluster's start
        preload_in_background(["scipy.linalg", *([f"{__package__}.plots"] if out_dir is not None else [])])
    try:
        rollouts, close, where = open_backend(
            backend,
            run_config,
            model,
            address=address,
            num_cpus=num_cpus,
            workers=workers,
            max_workers=max_workers,
            worker_timeout=worker_timeout,
            wait=wait_for_workers,
        )
    except BaseException:
        _remove_if_empty(out_dir, created)
        raise
    try:
        reporter.start(None if resume_state is None else resume_state.initial_cost, backend, rollouts.workers_alive())

        def step_done(record: IterationRecord, state: LoopState) -> None:
            if out_dir is not None:
                checkpoint.save(out_dir, run_config, state)
            reporter.iteration(record)
            if callback is not None:
                callback(record, state)

        result = solve(model, run_config.solver, rollouts, on_iteration=step_done, resume=resume_state)
        workers_final, simulated = rollouts.workers_alive(), rollouts.simulator_seconds()
    except BaseException:
        rollouts.close()
        close()
        raise
    rollouts.close()
    closed = close_in_background(close)  # the cluster stops while the results and plots are written
    try:
        policy, note = artifacts.policy_from_result(run_config, model, result)
        info = {"backend": backend, "address": where, "workers": workers_final, "resumed": resume is not None}
        if simulated is not None:
            info["simulator_seconds"] = simulated  # every process's steps (a pool's: its workers')
        if hasattr(rollouts, "first_worker_seconds"):
            info["first_worker_seconds"] = rollouts.first_worker_seconds  # the pool's wait for its first worker
        if out_dir is not None:
            artifacts.write_all(out_dir, run_config, model, result, policy, note)  # Parquet, npz, plots
            info["wall_seconds"] = time.perf_counter() - wall
            write_results(out_dir, run_config, result, info)  # summary.json last: the run is complete
    finally:
        closed()  # nothing of the cluster is left when run() returns
    reporter.finish(
        result.final_cost,
        result.initial_cost,
        result.iterations,
        result.stop_reason,
        result.seconds,
        out_dir,
        result.certificate,
    )
    output_location = None if out_dir is None else (out_dir.local_path or out_dir.display)
    return RunResult(
        result, run_config, policy, output_location, backend, where, workers_final, time.perf_counter() - wall
    )


def load(run_dir: str | Path) -> RunResult:
    """Read a results directory (a path or a store URI such as s3://BUCKET/PREFIX) back: config, records, trajectory,
    policy."""
    directory = storage.open_run(run_dir)
    run_config, summary = read_summary(directory)
    try:
        records = [IterationRecord(**r) for r in summary["records"]]
    except (KeyError, TypeError) as exc:
        raise ConfigError(
            f"{directory / f.SUMMARY_FILE} is incomplete or damaged ({type(exc).__name__}: {exc})"
        ) from None
    files = artifacts.load(directory)
    policy = files.policy if files.policy is not None else f.read_policy(directory / f.POLICY_FILE)
    gains = Gains(policy.feedforward, policy.feedback) if policy.has_feedback else None
    result = SolveResult(
        states=files.states,
        controls=files.controls,
        gains=gains,
        modes=files.Phi,
        initial_cost=float(summary["initial_cost"]),
        final_cost=float(summary["final_cost"]),
        records=records,
        stop_reason=str(summary["stop_reason"]),
        seconds=float(summary["seconds"]),
        gain_modes=policy.Phi,
        simulations=dict(summary.get("simulations", {})),
        rollout_calls=int(summary.get("rollout_calls", 0)),
        limits=policy.limits,
        certificate=certificate_from_summary(summary.get("certificate")),
    )
    run = summary.get("run", {})
    return RunResult(
        result,
        run_config,
        policy,
        directory.local_path or directory.display,
        str(run.get("backend", "")),
        run.get("address"),
        int(run.get("workers", 0) or 0),
        float(run.get("wall_seconds", 0.0)),
    )


def evaluate(run: RunResult | str | Path, **options: Any) -> Evaluation:
    """The saved feedback law against open loop under process noise (see ``roilqr evaluate``).

    ``options`` are the fields of :class:`~driver.evaluate.EvaluationOptions`:
    ``noise`` (sigma, 0.01), ``episodes`` (32), ``seed`` (0), ``backend``
    (``"ray"`` or ``"serial"``), ``address``, ``workers``, ``num_cpus``.  A results
    directory (or a RunResult that has one) gets ``evaluation.parquet`` and
    ``evaluation.png``; an in-memory RunResult is evaluated without files.
    """
    try:
        opts = EvaluationOptions(**options)
    except TypeError as exc:
        raise ConfigError(f"evaluate: {exc}") from None
    if isinstance(run, RunResult):
        if run.output is not None:
            return evaluate_dir(run.output, opts)
        return evaluate_policy(run.config, run.policy, run.final_cost, opts)
    return evaluate_dir(run, opts)


__all__ = ["ControlResult", "RunResult", "control", "evaluate", "load", "resolve_run", "run"]
