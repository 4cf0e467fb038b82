"""Where a run's rollouts go: the serial backend, or a Ray pool on an embedded or existing cluster.

The one place that names the backends and opens them, for a solve (:func:`open_backend`)
and for an evaluation (which runs its episodes on the same pool).
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable, Sequence
from typing import Any

from roilqr_dist.backend import RolloutBackend
from roilqr_dist.config import RunConfig
from roilqr_dist.errors import ConfigError
from roilqr_dist.validation import one_of, optional_int

BACKENDS = ("ray", "serial")  # ray: the worker pool (workers.pool); serial: this process


def check_backend(backend: Any) -> None:
    """One line naming the allowed backends, for an unknown one."""
    one_of("backend", backend, BACKENDS)


def check_worker_options(workers: Any = None, max_workers: Any = None, num_cpus: Any = None) -> None:
    """Pool sizes are integers >= 1 or None (the default)."""
    for name, value in (("workers", workers), ("max_workers", max_workers), ("num_cpus", num_cpus)):
        optional_int(name, value, 1)


def check_timeout(worker_timeout: Any) -> None:
    """None (the pool's default) or a finite number of seconds > 0."""
    bad = (
        isinstance(worker_timeout, bool)
        or not isinstance(worker_timeout, (int, float))
        or not 0 < worker_timeout < float("inf")
    )
    if worker_timeout is not None and bad:
        raise ConfigError(f"worker_timeout must be a number of seconds > 0, got {worker_timeout!r}")


def _request_cpus(address: str | None, max_workers: int | None, disconnect):
    """On an existing cluster, ask the autoscaler for the CPUs the pool may grow into; the matching shutdown.

    The pool picks up new nodes at the start of each iteration; the request is
    withdrawn when the run ends, so the cluster can scale back down.
    """
    if not (address and max_workers):
        return disconnect
    from ray.autoscaler.sdk import request_resources

    request_resources(num_cpus=max_workers)

    def shutdown() -> None:
        try:
            request_resources(num_cpus=0)
        finally:
            disconnect()

    return shutdown


def open_backend(
    backend: str,
    run_config: RunConfig,
    problem: Any,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    workers: int | None = None,
    max_workers: int | None = None,
    worker_timeout: float | None = None,
    wait: bool = False,
) -> tuple[RolloutBackend, Any, str | None]:
    """The serial backend, or a Ray pool; returns (backend, close, address: None, "embedded" or the cluster's)."""
    check_backend(backend)
    if backend == "serial":
        from roilqr_dist.backend import SerialBackend

        return SerialBackend(problem), (lambda: None), None
    from workers.cluster import connect
    from workers.pool import WorkerPool

    shutdown = _request_cpus(address, max_workers, connect(address, num_cpus))
    try:
        timeout = {} if worker_timeout is None else {"worker_timeout_s": worker_timeout}
        pool = WorkerPool(run_config.to_dict(), num_workers=workers, max_workers=max_workers, **timeout)
        if wait:
            pool.wait_for_workers(60.0)
    except BaseException:
        shutdown()
        raise
    return pool, shutdown, address or "embedded"


def preload_in_background(modules: Sequence[str]) -> threading.Thread:
    """Import ``modules`` in a daemon thread (a missing one is skipped); the thread, started.

    An embedded cluster's start mostly waits for Ray's own processes, so what
    the run needs later (scipy.linalg for the identification, about 0.5 s;
    matplotlib for the plots, about 1 s) is imported meanwhile.  Whoever needs
    a module imports it as usual: the import system waits for this thread if
    it is mid-way, and a module missing here is reported there as before.
    """

    def target() -> None:
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001 - missing or broken: the importer that needs it says so
                pass

    thread = threading.Thread(target=target, name="roilqr-preload", daemon=True)
    thread.start()
    return thread


def close_in_background(close: Callable[[], None]) -> Callable[[], None]:
    """Start ``close`` (an embedded cluster's shutdown: 0.3-0.6 s here) in a thread; return the join.

    A run's results and plots need no Ray, so they are written while the cluster
    stops; the join re-raises what ``close`` raised.  A serial run's close does
    nothing and is called in place.
    """
    errors: list[BaseException] = []

    def target() -> None:
        try:
            close()
        except BaseException as exc:  # handed to the joining thread
            errors.append(exc)

    thread = threading.Thread(target=target, name="roilqr-backend-close", daemon=True)
    thread.start()

    def join() -> None:
        thread.join()
        if errors:
            raise errors[0]

    return join


__all__ = [
    "BACKENDS",
    "check_backend",
    "check_timeout",
    "check_worker_options",
    "close_in_background",
    "open_backend",
    "preload_in_background",
]
