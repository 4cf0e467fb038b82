"""A pool of Ray rollout workers behind the ``RolloutBackend`` interface.

Each phase (forward pass, perturbation rollouts, line search) is cut into one
chunk per worker, since an actor call costs ~0.5-0.8 ms: the T time steps of
the perturbations as contiguous runs of whole steps, the step sizes of the
line search as contiguous runs.  Whole time steps and whole candidates are
what make the result bit-identical to :class:`~roilqr_dist.backend.SerialBackend`
for any number of workers, and whichever worker (or how many tries) a chunk
took.  Results are gathered with ``ray.wait`` as they finish and put back in
chunk order.

Faults travel as data, in the spirit of RLlib's ``FaultTolerantActorManager``:
every call's outcome is wrapped as ok or error (:class:`CallResult`) and the
pool decides.  A worker that dies mid-phase (its process killed, its node
removed, an object it needed lost) has its chunk re-run on a healthy worker or
on a replacement started in its place when the cluster has room.  A worker
slot that failed more than ``max_failures_per_worker`` times is dropped with a
warning and the pool carries on with fewer; with none left it raises
:class:`NoWorkersLeft`.  An error of the simulator itself (``SimulationError``
inside the actor) is not a worker fault: it is re-raised in the driver as the
same one-line error.

The pool is elastic: at the start of each iteration (``set_nominal``) it
compares what the cluster offers now with what it offered before, grows by the
CPUs that nodes brought (up to ``max_workers``), and drops workers whose node
left.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import ray
from ray.exceptions import (
    ActorUnschedulableError,
    NodeDiedError,
    ObjectLostError,
    OutOfMemoryError,
    RayActorError,
    RayTaskError,
    WorkerCrashedError,
)

from roilqr_dist import config as _config
from roilqr_dist.backend import RolloutBackend
from roilqr_dist.errors import RoilqrError, SimulationError
from roilqr_dist.rollouts import Gains, Nominal, PerturbSpec

from .actor import RolloutWorker

logger = logging.getLogger(__name__)

# What a dead or unreachable worker looks like from the driver.
WORKER_FAULTS: tuple[type[BaseException], ...] = (
    RayActorError,  # ActorDiedError (process killed, node removed), ActorUnavailableError
    WorkerCrashedError,
    NodeDiedError,
    ObjectLostError,  # incl. OwnerDiedError, ObjectFetchTimedOutError, ObjectReconstructionFailedError
    ActorUnschedulableError,
    OutOfMemoryError,  # the worker was killed by Ray's memory monitor
)


class NoWorkersLeft(RoilqrError):
    """Every rollout worker of the pool failed and none could be replaced."""


@dataclass(frozen=True)
class CallResult:
    """The outcome of one remote call: a value, or the fault that stopped it."""

    ok: bool
    value: Any = None
    error: BaseException | None = None


@dataclass(eq=False)
class _Worker:
    wid: int  # slot id: a replacement keeps the id (and the failure count) of the worker it replaces
    actor: Any
    failures: int = 0
    pid: int | None = None
    node_id: str | None = None

    def describe(self) -> str:
        where = f"pid {self.pid}" if self.pid is not None else "not started"
        node = f", node {self.node_id[:12]}" if self.node_id else ""
        return f"worker {self.wid} ({where}{node})"


def _clean_error(cause: BaseException) -> BaseException:
    """The same one-line RoilqrError, without Ray's wrapper and remote traceback."""
    try:
        return type(cause)(*cause.args)
    except Exception:  # pragma: no cover - an exotic constructor
        return SimulationError(str(cause))


def fetch(ref: ray.ObjectRef) -> CallResult:
    """``ray.get`` one ref, with worker faults returned as data and errors of ours re-raised."""
    try:
        return CallResult(True, ray.get(ref))
    except RayTaskError as exc:
        cause = exc.cause
        if isinstance(cause, WORKER_FAULTS):
            return CallResult(False, error=cause)
        if isinstance(cause, RoilqrError):
            raise _clean_error(cause) from None
        raise
    except RayActorError as exc:
        if exc.actor_init_failed:  # the worker cannot even be built: retrying won't help
            raise
        return CallResult(False, error=exc)
    except WORKER_FAULTS as exc:
        return CallResult(False, error=exc)


def _split(n: int, parts: int) -> list[range]:
    """``range(n)`` as ``parts`` (at most n) contiguous, non-empty, nearly equal runs."""
    parts = max(1, min(parts, n))
    bounds = np.linspace(0, n, parts + 1).round().astype(int)
    return [range(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def _concat_batches(batches: list[pa.RecordBatch]) -> pa.RecordBatch:
    if len(batches) == 1:
        return batches[0]
    if hasattr(pa, "concat_batches"):
        return pa.concat_batches(batches)
    table = pa.Table.from_batches(batches).combine_chunks()  # pragma: no cover - pyarrow < 19
    return table.to_batches()[0]  # pragma: no cover


class WorkerPool(RolloutBackend):
    """Rollouts of one problem on a pool of :class:`~workers.actor.RolloutWorker` actors.

    Args:
        run_config_dict: ``RunConfig.to_dict()`` of the run; every worker builds
            its problem from it (and so does the pool, to validate it and know T).
        num_workers: initial pool size; default: as many as the cluster's CPUs hold.
        max_workers: the most workers elastic growth may reach; default: no cap
            beyond the cluster's CPUs.
        max_failures_per_worker: a worker slot that failed more often than this is
            dropped (0: drop at the first failure).
        worker_cpus: CPUs each actor reserves (fractions let tests oversubscribe).
        spawn_timeout_s: how long a new worker may take to start before it is given up.

    Requires a connected Ray (``ray.init`` or :func:`workers.cluster.connect`).
    """

    def __init__(
        self,
        run_config_dict: Mapping[str, Any],
        num_workers: int | None = None,
        max_workers: int | None = None,
        max_failures_per_worker: int = 3,
        *,
        worker_cpus: float = 1.0,
        spawn_timeout_s: float = 60.0,
    ) -> None:
        if not ray.is_initialized():
            raise RuntimeError("WorkerPool needs a connected Ray: call workers.cluster.connect() or ray.init() first")
        for name, value, low in (("num_workers", num_workers, 1), ("max_workers", max_workers, 1)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
                raise ValueError(f"{name} must be an integer >= {low} or None, got {value!r}")
        if isinstance(max_failures_per_worker, bool) or not isinstance(max_failures_per_worker, int) or max_failures_per_worker < 0:
            raise ValueError(f"max_failures_per_worker must be an integer >= 0, got {max_failures_per_worker!r}")
        if not worker_cpus > 0:
            raise ValueError(f"worker_cpus must be > 0, got {worker_cpus!r}")
        self._run_config = dict(run_config_dict)
        self.problem = _config.from_dict(self._run_config).build_problem()  # ConfigError here, in the driver
        self.max_workers = max_workers
        self.max_failures_per_worker = max_failures_per_worker
        self.worker_cpus = float(worker_cpus)
        self.spawn_timeout_s = float(spawn_timeout_s)
        # Test-only hook: called as hook(phase, [{"chunk", "wid", "pid", "node_id"}, ...])
        # right after a phase's chunks were dispatched (before any result is awaited).
        self._after_dispatch: Callable[[str, list[dict]], None] | None = None

        self._workers: list[_Worker] = []  # started, answered ping, idle between phases
        self._vacant: list[_Worker] = []  # slots whose worker died and could not be replaced yet
        self._pending: dict[ray.ObjectRef, tuple[_Worker, float]] = {}  # replacements starting: ping ref -> (worker, deadline)
        self._next_wid = 0
        self._nominal: Nominal | None = None
        self._nominal_ref: ray.ObjectRef | None = None
        self._candidate_owners: list[tuple[np.ndarray, int]] = []  # (applied controls, worker id) of the last line search
        self._closed = False
        self.failures = 0  # worker faults seen (chunks re-run or replacements that failed)
        self.dropped = 0  # slots dropped after too many failures
        self.reruns = 0  # chunks dispatched again after a fault

        self._capacity = self._cluster_capacity()
        wanted = num_workers if num_workers is not None else self._capacity
        if max_workers is not None:
            wanted = min(wanted, max_workers)
        if wanted > self._capacity:
            logger.warning(
                "num_workers = %d but the cluster has room for %d workers of %g CPU; starting %d",
                wanted, self._capacity, self.worker_cpus, self._capacity,
            )
            wanted = self._capacity
        if wanted < 1:
            raise NoWorkersLeft(f"the Ray cluster offers no CPU for a rollout worker ({self.worker_cpus:g} CPU each)")
        self._target = wanted
        try:
            self._start(wanted)
            if not self._workers:
                raise NoWorkersLeft(f"none of the {wanted} rollout workers started within {self.spawn_timeout_s:g} s")
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ RolloutBackend

    def forward(self, controls: np.ndarray) -> np.ndarray:
        controls = np.asarray(controls, dtype=float)
        # Send it to the worker that simulated these controls as a line-search
        # candidate: it answers from its cache instead of simulating again.
        owner = next((wid for applied, wid in self._candidate_owners if np.array_equal(applied, controls)), None)
        # ray.get hands back read-only views: give the caller its own array.
        return np.array(self._run("forward", [(controls,)], prefer=[owner])[0])

    def set_nominal(self, nominal: Nominal) -> None:
        self._reconcile()
        self._nominal = nominal
        self._republish()

    def _republish(self) -> ray.ObjectRef:
        """``ray.put`` the nominal (once per iteration, again only if it was lost)."""
        self._nominal_ref = None  # the previous one can go
        self._nominal_ref = ray.put(self._nominal)
        return self._nominal_ref

    def perturb(self, spec: PerturbSpec) -> pa.RecordBatch:
        ref = self._require()
        chunks = _split(self.problem.horizon, len(self._workers))
        batches = self._run("perturb", [(ref, spec, list(c)) for c in chunks])
        return _concat_batches(batches)

    def candidates(self, gains: Gains, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ref = self._require()
        steps = np.asarray(steps, dtype=float)
        chunks = _split(steps.shape[0], len(self._workers))
        ran_on: list[int] = []
        parts = self._run("candidates", [(ref, gains, steps[c.start : c.stop]) for c in chunks], ran_on=ran_on)
        costs = np.concatenate([np.asarray(c) for c, _ in parts])
        controls = np.concatenate([np.asarray(u) for _, u in parts])
        self._candidate_owners = [(u, wid) for (_, chunk), wid in zip(parts, ran_on) for u in np.asarray(chunk)]
        return costs, controls

    def workers_alive(self) -> int:
        return len(self._workers)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for w in [*self._workers, *(w for w, _ in self._pending.values())]:
            self._kill(w)
        self._workers, self._vacant, self._pending = [], [], {}
        self._nominal_ref = None

    # ------------------------------------------------------------------ introspection

    def workers(self) -> list[dict]:
        """``{"wid", "pid", "node_id", "failures"}`` of each live worker."""
        return [{"wid": w.wid, "pid": w.pid, "node_id": w.node_id, "failures": w.failures} for w in self._workers]

    # ------------------------------------------------------------------ phases

    def _require(self) -> ray.ObjectRef:
        if self._closed:
            raise RuntimeError("the worker pool is closed")
        if self._nominal_ref is None:
            raise RuntimeError("set_nominal must be called before perturb or candidates")
        return self._nominal_ref

    def _run(self, method: str, args: list[tuple], prefer: list[int | None] | None = None, ran_on: list[int] | None = None) -> list[Any]:
        """Run chunk c as ``method(*args[c])`` on some worker; the results in chunk order.

        ``prefer[c]`` names the worker id to try first for chunk c (a hint only);
        ``ran_on``, if given, is filled with the worker id that produced each result.
        """
        if self._closed:
            raise RuntimeError("the worker pool is closed")
        results: list[Any] = [None] * len(args)
        owners: list[int] = [-1] * len(args)
        queue = deque(range(len(args)))
        idle = list(self._workers)
        tasks: dict[ray.ObjectRef, tuple[int, _Worker]] = {}

        def dispatch() -> None:
            while queue and idle:
                c = queue.popleft()
                wanted = prefer[c] if prefer and c < len(prefer) else None
                w = next((x for x in idle if x.wid == wanted), idle[0])
                idle.remove(w)
                tasks[getattr(w.actor, method).remote(*args[c])] = (c, w)

        dispatch()
        if self._after_dispatch is not None:
            info = [{"chunk": c, "wid": w.wid, "pid": w.pid, "node_id": w.node_id} for c, w in tasks.values()]
            self._after_dispatch(method, info)
        last_resort, republish = True, 2
        while queue or tasks:
            if not tasks and not self._pending:
                if not (last_resort and self._vacant):
                    raise self._no_workers_left(method)
                # Nobody left to run the chunks: try one replacement even if the
                # cluster does not show a free CPU yet (it may lag behind a death).
                last_resort = False
                self._respawn(self._vacant.pop(0))
            refs = [*tasks, *self._pending]
            timeout = None if tasks else max(0.0, min(d for _, d in self._pending.values()) - time.monotonic())
            ready, _ = ray.wait(refs, num_returns=1, timeout=timeout)
            if not ready:
                self._expire_pending()
                continue
            ref = ready[0]
            if ref in tasks:
                c, w = tasks.pop(ref)
                out = fetch(ref)
                if out.ok:
                    results[c], owners[c] = out.value, w.wid
                    idle.append(w)
                elif isinstance(out.error, ObjectLostError) and not isinstance(out.error, RayActorError) and republish > 0:
                    # The nominal (our object) was lost, not the worker: publish it again and re-run.
                    republish -= 1
                    logger.info("the nominal was lost during %s (%s); publishing it again", method, type(out.error).__name__)
                    old, new = self._nominal_ref, self._republish()
                    args = [tuple(new if a is old else a for a in chunk) for chunk in args]
                    queue.appendleft(c)
                    self.reruns += 1
                    idle.append(w)
                else:
                    logger.info("%s failed during %s (%s); its chunk will run again", w.describe(), method, type(out.error).__name__)
                    queue.appendleft(c)
                    self.reruns += 1
                    self._fault(w)
            else:
                w = self._settle_pending(ref)
                if w is not None:
                    idle.append(w)
            dispatch()
        if ran_on is not None:
            ran_on[:] = owners
        return results

    # ------------------------------------------------------------------ workers

    def _cluster_capacity(self) -> int:
        """How many workers the cluster's CPUs (alive nodes) hold."""
        cpus = float(ray.cluster_resources().get("CPU", 0.0))
        return int(math.floor(cpus / self.worker_cpus + 1e-9))

    def _free_slots(self) -> int:
        """How many more workers fit in the CPUs free right now."""
        cpus = float(ray.available_resources().get("CPU", 0.0))
        return int(math.floor(cpus / self.worker_cpus + 1e-9))

    def _new_actor(self):
        return RolloutWorker.options(num_cpus=self.worker_cpus).remote(self._run_config)

    def _start(self, n: int) -> None:
        """Start n workers (refilling vacant slots first) and wait until they answer, or time out."""
        started: dict[ray.ObjectRef, _Worker] = {}
        for _ in range(n):
            if self._vacant:
                w = self._vacant.pop(0)
                w.actor, w.pid, w.node_id = self._new_actor(), None, None
            else:
                w = _Worker(self._next_wid, self._new_actor())
                self._next_wid += 1
            started[w.actor.ping.remote()] = w
        deadline = time.monotonic() + self.spawn_timeout_s
        waiting = list(started)
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=len(waiting), timeout=max(0.0, deadline - time.monotonic()))
            for ref in ready:
                w = started[ref]
                out = fetch(ref)
                if out.ok:
                    w.pid, w.node_id = out.value["pid"], out.value["node_id"]
                    self._workers.append(w)
                else:
                    self._fault(w, replace=False)
            if time.monotonic() >= deadline:
                break
        for ref in waiting:
            w = started[ref]
            logger.warning("%s did not start within %g s; giving it up", w.describe(), self.spawn_timeout_s)
            self._kill(w)
        self._workers.sort(key=lambda w: w.wid)

    def _kill(self, w: _Worker) -> None:
        try:
            ray.kill(w.actor, no_restart=True)
        except Exception:  # already gone
            pass

    def _fault(self, w: _Worker, replace: bool = True) -> None:
        """Worker w failed: count it, and replace it, keep its slot vacant, or drop it."""
        if w in self._workers:
            self._workers.remove(w)
        self._kill(w)
        self.failures += 1
        w.failures += 1
        if w.failures > self.max_failures_per_worker:
            self.dropped += 1
            self._target = max(0, self._target - 1)
            logger.warning(
                "rollout %s failed %d times (more than max_failures_per_worker = %d); dropping it, %d worker(s) left",
                w.describe(), w.failures, self.max_failures_per_worker, len(self._workers) + len(self._pending),
            )
            return
        # Replace it now only where a CPU is free: right after a node died the cluster's
        # totals may still count that node, its used CPUs are not free.
        if replace and len(self._workers) + len(self._pending) < self._target and self._free_slots() >= 1:
            self._respawn(w)
        else:
            self._vacant.append(w)

    def _respawn(self, w: _Worker) -> None:
        """A new actor in slot w, joining the pool when it answers its ping."""
        w.actor, w.pid, w.node_id = self._new_actor(), None, None
        self._pending[w.actor.ping.remote()] = (w, time.monotonic() + self.spawn_timeout_s)

    def _settle_pending(self, ref: ray.ObjectRef) -> _Worker | None:
        """A replacement answered its ping (or failed to start): the worker, ready, or None."""
        w, _ = self._pending.pop(ref)
        out = fetch(ref)
        if out.ok:
            w.pid, w.node_id = out.value["pid"], out.value["node_id"]
            self._workers.append(w)
            logger.info("replacement %s started", w.describe())
            return w
        self._fault(w)
        return None

    def _expire_pending(self) -> None:
        now = time.monotonic()
        for ref, (w, deadline) in list(self._pending.items()):
            if deadline <= now:
                del self._pending[ref]
                logger.warning("replacement %s did not start within %g s; giving it up", w.describe(), self.spawn_timeout_s)
                self._kill(w)
                self._vacant.append(w)

    def _reconcile(self) -> None:
        """Start of an iteration: follow the cluster's size and refill the pool."""
        if self._closed:
            raise RuntimeError("the worker pool is closed")
        capacity = self._cluster_capacity()
        if capacity != self._capacity:
            logger.info("the cluster now holds %d rollout workers (was %d)", capacity, self._capacity)
            if capacity > self._capacity:  # nodes joined: grow by what they brought
                self._target += capacity - self._capacity
            self._capacity = capacity
        self._target = max(0, min(self._target, capacity, self.max_workers or capacity))
        # Workers whose node left are gone: drop them (not a failure of theirs).
        alive = {n["NodeID"] for n in ray.nodes() if n.get("Alive")}
        for w in list(self._workers):
            if w.node_id is not None and w.node_id not in alive:
                logger.info("%s: its node left the cluster; dropping it", w.describe())
                self._workers.remove(w)
                self._kill(w)
                self._vacant.append(w)
        # Replacements still starting: keep what fits, wait for those.
        for ref, (w, _) in list(self._pending.items())[max(0, self._target - len(self._workers)) :]:
            del self._pending[ref]
            self._kill(w)
            self._vacant.append(w)
        while self._pending:
            timeout = max(0.0, min(d for _, d in self._pending.values()) - time.monotonic())
            ready, _ = ray.wait(list(self._pending), num_returns=1, timeout=timeout)
            if ready:
                self._settle_pending(ready[0])
            else:
                self._expire_pending()
        # Too many (the cluster shrank under live workers, or max_workers): retire the newest.
        while len(self._workers) > self._target:
            w = self._workers.pop()
            self._kill(w)
        missing = min(self._target - len(self._workers), self._free_slots())
        if missing <= 0 and not self._workers and self._vacant and self._target > 0:
            missing = 1  # none left: try one even if no CPU shows free yet (the view may lag)
        if missing > 0:
            before = len(self._workers)
            self._start(missing)
            if len(self._workers) > before:
                logger.info("rollout pool grew from %d to %d workers", before, len(self._workers))
        # Slots beyond the target stay forgotten.
        del self._vacant[max(0, self._target - len(self._workers)) :]
        if not self._workers:
            raise self._no_workers_left("the start of an iteration")

    def _no_workers_left(self, when: str) -> NoWorkersLeft:
        return NoWorkersLeft(
            f"no rollout workers left during {when}: {self.failures} worker failure(s), "
            f"{self.dropped} worker(s) dropped after more than max_failures_per_worker = {self.max_failures_per_worker} "
            f"failures, and the cluster has room for {self._cluster_capacity()} worker(s) of {self.worker_cpus:g} CPU"
        )


__all__ = ["WorkerPool", "NoWorkersLeft", "CallResult", "WORKER_FAULTS", "fetch"]
