"""The public Python API: ``run``, ``load`` and ``evaluate``, the way the CLI uses them.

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

import dataclasses
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roilqr_dist.config import RunConfig, from_dict, load_toml, resolve
from roilqr_dist.custom import SEPARATOR
from roilqr_dist.errors import ConfigError
from roilqr_dist.policy import FeedbackPolicy
from roilqr_dist.rollouts import Gains
from roilqr_dist.solver import IterationRecord, LoopState, SolveResult, projected_initial, solve

from . import artifacts, checkpoint, storage
from . import formats as f
from .evaluate import Evaluation, EvaluationOptions, evaluate_dir, evaluate_policy
from .progress import Progress
from .results import certificate_from_summary, write_results

BACKENDS = ("ray", "serial")


@dataclass(frozen=True)
class RunResult:
    """A finished run: the solver's :class:`SolveResult` plus where and how it ran."""

    result: SolveResult
    config: RunConfig
    policy: FeedbackPolicy
    output: Path | str | None  # results directory, or the store URI it went to (None: nothing was written)
    backend: str  # "serial" or "ray"
    address: str | None  # "embedded", a cluster address, or None for serial
    workers: int  # rollout workers alive at the end (1 for serial)
    wall_seconds: float  # the whole call: cluster start, solve, files

    # The solver's answer is also read as attributes of the run (scipy-style): see _DELEGATED.


# RunResult.success, .final_cost, ... are those of its SolveResult.
_DELEGATED = (
    "success",
    "stop_reason",
    "message",
    "final_cost",
    "initial_cost",
    "iterations",
    "simulations",
    "rollout_calls",
    "controls",
    "states",
    "records",
)
for _name in _DELEGATED:
    setattr(
        RunResult,
        _name,
        property(lambda run, _n=_name: getattr(run.result, _n), doc=f"``result.{_name}`` (see SolveResult)"),
    )


# ---- resolving what to run ---------------------------------------------------


def _problem_name(problem: Any, backend: str) -> tuple[str, dict[str, Any]]:
    """A built-in name, an import path, or a model instance -> (name or import path, its config fields)."""
    if isinstance(problem, str):
        return problem, {}
    cls = type(problem)
    config = getattr(problem, "config", None)
    if getattr(cls, "Config", None) is None or not isinstance(config, cls.Config):
        raise ConfigError(
            f"problem: a model instance needs a `Config` dataclass on its class and its own settings as `.config` "
            f"(got {cls.__name__}); or pass a built-in name or 'pkg.module:Class'"
        )
    if cls.__module__ == "__main__" and backend == "ray":
        raise ConfigError(
            f"problem: {cls.__name__} is defined in __main__, which Ray workers cannot import; "
            "move it to a module (pkg.module:Class) or use backend='serial'"
        )
    return f"{cls.__module__}{SEPARATOR}{cls.__qualname__}", dataclasses.asdict(config)


def resolve_run(problem: Any, *, backend: str = "ray", **layers: Any) -> RunConfig:
    """The validated RunConfig of a run, from ``run``'s keyword layers (later wins):
    a model instance, ``config`` (TOML file or dict), ``set``, then ``preset``, ``basis``, ``seed``."""
    unknown = sorted(set(layers) - {"set", "config", "preset", "basis", "seed"})
    if unknown:
        raise TypeError(f"resolve_run() got unexpected keyword(s) {', '.join(unknown)}")
    config, preset, basis, seed = (layers.get(k) for k in ("config", "preset", "basis", "seed"))
    name, overrides = _problem_name(problem, backend)
    if config is not None:
        overrides.update(load_toml(config) if isinstance(config, (str, Path)) else dict(config))
    overrides.update(layers.get("set") or {})
    for key, value in (("preset", preset), ("basis", basis), ("seed", seed)):
        if value is not None:
            overrides[key] = value
    return resolve(name, overrides)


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


# ---- backends ----------------------------------------------------------------


def _open_backend(
    backend: str,
    run_config: RunConfig,
    problem,
    address,
    num_cpus,
    workers,
    max_workers,
    worker_timeout=None,
    wait=False,
):
    """The serial backend, or a Ray pool on an embedded or existing cluster; returns (backend, close, address)."""
    if backend == "serial":
        from roilqr_dist.backend import SerialBackend

        return SerialBackend(problem), (lambda: None), None
    from workers.cluster import connect
    from workers.pool import WorkerPool

    disconnect = connect(address, num_cpus)
    if address and max_workers:
        # Ask the cluster autoscaler for the CPUs the pool may grow into (the
        # pool picks up new nodes at the start of each iteration), and withdraw
        # the request when the run ends so the cluster can scale back down.
        from ray.autoscaler.sdk import request_resources

        request_resources(num_cpus=max_workers)

        def shutdown() -> None:
            try:
                request_resources(num_cpus=0)
            finally:
                disconnect()
    else:
        shutdown = disconnect
    try:
        timeout = {} if worker_timeout is None else {"worker_timeout_s": worker_timeout}
        pool = WorkerPool(run_config.to_dict(), num_workers=workers, max_workers=max_workers, **timeout)
        if wait:
            pool.wait_for_workers(60.0)
    except BaseException:
        shutdown()
        raise
    return pool, shutdown, address or "embedded"


def _check_count(name: str, value: Any) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ConfigError(f"{name} must be an integer >= 1 or None, got {value!r}")


def _prepare_output(output: str | Path) -> tuple[storage.RunStore, bool]:
    """The results location, made (locally) or checked (bucket, credentials, endpoint) before any cluster starts."""
    local = "://" not in str(output) or str(output).startswith("file://")
    created = local and not Path(str(output).removeprefix("file://")).exists()
    return storage.open_dir(output, create=True), created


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
    on_iteration: Callable[[IterationRecord], None] | None = None,
    worker_timeout: float | None = None,
    wait_for_workers: bool = False,
) -> RunResult:
    """Solve ``problem`` with RO-ILQR (``basis="identity"``: full-order ILQR).

    Args:
        problem: a built-in name (``"burgers"``, ``"allen_cahn"``, ``"cahn_hilliard"``),
            an import path ``"pkg.module:Class"``, or a model instance (its class
            has a ``Config`` dataclass, the instance its ``.config``).
        set: problem and solver fields, e.g. ``{"N": 32, "max_iter": 50}``.
        config: a TOML file (flat, or ``[problem]``/``[solver]`` tables) or a dict.
        preset, basis, seed: shortcuts for those fields (``preset="paper"``).
        backend: ``"ray"`` (worker pool) or ``"serial"`` (this process).
        address: None for an embedded local cluster, or ``"auto"`` / ``"HOST:PORT"``.
        workers, max_workers, num_cpus: pool size, its growth bound, the embedded cluster's CPUs.
        output: results directory or store URI (``s3://BUCKET/PREFIX``, ``gs://...``; None: write nothing).
        resume: a results directory or URI whose checkpoint to continue (``problem`` may be omitted).
        progress: print one line per iteration.
        on_iteration: called with each :class:`IterationRecord`.
        worker_timeout: seconds a rollout call may run before its worker is declared
            hung, killed and replaced (default: ``workers.calls.DEFAULT_WORKER_TIMEOUT_S``, 120).
        wait_for_workers: block until the pool has all its workers before the first
            iteration (benchmarks); by default a pool starts with what fits at once
            and grows between iterations, so jobs sharing a cluster all progress.
    """
    wall = time.perf_counter()
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    for name, value in (("workers", workers), ("max_workers", max_workers), ("num_cpus", num_cpus)):
        _check_count(name, value)
    bad_timeout = (
        isinstance(worker_timeout, bool)
        or not isinstance(worker_timeout, (int, float))
        or not 0 < worker_timeout < float("inf")
    )
    if worker_timeout is not None and bad_timeout:
        raise ConfigError(f"worker_timeout must be a number of seconds > 0, got {worker_timeout!r}")
    resume_state: LoopState | None = None
    if resume is not None:
        run_config, resume_state = checkpoint.load(resume)
        if isinstance(problem, str) and problem != run_config.problem:
            raise ConfigError(f"resume: {resume} holds a {run_config.problem} run, not {problem}")
        run_config = _extend(run_config, set or {}, resume)
        output = resume if output is None else output
    else:
        if problem is None:
            raise ConfigError(
                "run needs a problem (burgers, allen_cahn, cahn_hilliard, module:Class or a model instance) or "
                "resume=DIR"
            )
        run_config = resolve_run(
            problem, set=set, config=config, preset=preset, basis=basis, seed=seed, backend=backend
        )
    instance = problem if not isinstance(problem, str) and problem is not None and not set and config is None else None
    model = instance if instance is not None else run_config.build_problem()
    reporter = Progress(run_config.problem, run_config.solver.max_iter, quiet=not progress)
    if resume_state is None:
        _, projected = projected_initial(
            model, run_config.solver
        )  # a bad init file fails here, before any cluster starts
        if projected:
            box = run_config.solver.limits(model).describe()
            reporter.note(
                f"initial guess projected into the actuator limits ({box}): {projected} control value(s) clamped"
            )
    out_dir, created = _prepare_output(output) if output is not None else (None, False)
    try:
        rollouts, close, where = _open_backend(
            backend, run_config, model, address, num_cpus, workers, max_workers, worker_timeout, wait_for_workers
        )
    except BaseException:
        path = out_dir.local_path if out_dir is not None else None
        if created and path is not None and path.is_dir() and not any(path.iterdir()):
            path.rmdir()  # leave no empty results directory behind a run that never started
        raise
    try:
        reporter.start(None if resume_state is None else resume_state.initial_cost, backend, rollouts.workers_alive())

        def step_done(record: IterationRecord, state: LoopState) -> None:
            if out_dir is not None:
                checkpoint.save(out_dir, run_config, state)
            reporter.iteration(record)
            if on_iteration is not None:
                on_iteration(record)

        result = solve(model, run_config.solver, rollouts, on_iteration=step_done, resume=resume_state)
        workers_final = rollouts.workers_alive()
    finally:
        rollouts.close()
        close()
    policy, note = artifacts.policy_from_result(run_config, model, result)
    info = {"backend": backend, "address": where, "workers": workers_final, "resumed": resume is not None}
    if hasattr(rollouts, "first_worker_seconds"):
        info["first_worker_seconds"] = rollouts.first_worker_seconds  # how long the pool waited for its first worker
    if out_dir is not None:
        artifacts.write_all(out_dir, run_config, model, result, policy, note)  # Parquet, npz, plots
        info["wall_seconds"] = time.perf_counter() - wall
        write_results(out_dir, run_config, result, info)  # summary.json last: the run is complete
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
    summary = f.read_json(
        directory / f.SUMMARY_FILE, f"{directory} has no {f.SUMMARY_FILE} (not a finished run of `roilqr run`?)"
    )
    try:
        run_config = from_dict(summary["config"])
        records = [IterationRecord(**r) for r in summary["records"]]
    except (KeyError, TypeError) as exc:
        raise ConfigError(
            f"{directory / f.SUMMARY_FILE} is incomplete or damaged ({type(exc).__name__}: {exc})"
        ) from None
    files = artifacts.load(directory)
    policy = f.read_policy(directory / f.POLICY_FILE)
    gains = Gains(policy.feedforward, policy.feedback) if policy.has_feedback else None
    result = SolveResult(
        states=files.states,
        controls=files.controls,
        gains=gains,
        modes=files.modes,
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


__all__ = ["RunResult", "evaluate", "load", "resolve_run", "run"]
