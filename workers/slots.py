"""A generic manager of Ray actor slots: start, fault, respawn, follow the cluster.

It knows nothing of RO-ILQR (in the spirit of RLlib's ``FaultTolerantActorManager``):
an actor is made by a factory and must answer ``ping() -> {"pid", "node_id"}``.
Running a phase's units on the live slots (dynamic hand-out, stragglers, hung
calls) is :mod:`workers.dispatch`'s, through the small public surface below
(:meth:`ActorSlots.idle`, :meth:`~ActorSlots.refs`, :meth:`~ActorSlots.answered`,
:meth:`~ActorSlots.fault`, :meth:`~ActorSlots.kill_hung`, ...); this module does not import it.

- **Outcomes as data.** A starting worker's ping is a :class:`~workers.calls.CallResult`;
  a worker fault (:data:`~workers.calls.WORKER_FAULTS`) counts against its slot,
  which is refilled, kept vacant or dropped after ``max_failures``.
- **Hung workers.** :meth:`ActorSlots.kill_hung` kills a worker whose call ran
  longer than ``worker_timeout_s`` (SIGKILL at once where it runs on this host),
  replaces it, and logs one warning naming it.
- **Sharing a cluster.** :meth:`start` starts the workers that fit in the CPUs
  free now (waiting ``placement_wait_s`` at most for CPUs held by others); when
  none fit it starts one worker that reserves no CPU, so a job always makes
  progress.  :meth:`reconcile` (between iterations) grows the pool towards its
  target as CPUs free up and drops workers whose node left.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import ray

from .calls import DEFAULT_WORKER_TIMEOUT_S, NoWorkersLeft, fetch

logger = logging.getLogger(__name__)


@dataclass(eq=False)
class Slot:
    wid: int  # a replacement keeps the id (and the failure count) of the worker it replaces
    actor: Any = None
    failures: int = 0
    pid: int | None = None
    node_id: str | None = None
    spawned_at: float = 0.0  # monotonic time of the current actor's start
    start_s: float | None = None  # seconds from its start until the manager saw it answer (None: not yet)

    def describe(self) -> str:
        where = f"pid {self.pid}" if self.pid is not None else "not started"
        node = f", node {self.node_id[:12]}" if self.node_id else ""
        return f"worker {self.wid} ({where}{node})"

    def info(self) -> dict:
        return {
            "wid": self.wid,
            "pid": self.pid,
            "node_id": self.node_id,
            "failures": self.failures,
            "start_s": self.start_s,
        }


def _on_this_host(node_id: str) -> bool:
    """Whether node ``node_id`` runs on this machine (same address as this driver's node)."""
    here = ray.util.get_node_ip_address()
    return any(n["NodeID"] == node_id and n.get("NodeManagerAddress") == here for n in ray.nodes())


class ActorSlots:
    """Up to ``target`` actors made by ``factory(num_cpus)``, running units with faults handled.

    ``on_dispatch(phase, [{"unit", "wid", "pid", "node_id", "duplicate"}, ...])`` is
    called after each round of dispatches, before any result is awaited (tests use
    it to kill or stop a worker that is running a unit).
    """

    def __init__(
        self,
        factory: Callable[[float], Any],
        target: int | None,
        *,
        max_workers: int | None = None,
        max_failures: int = 3,
        worker_cpus: float = 1.0,
        spawn_timeout_s: float = 60.0,
        placement_wait_s: float = 3.0,
        grow_wait_s: float = 10.0,
        worker_timeout_s: float = DEFAULT_WORKER_TIMEOUT_S,
        straggler_factor: float = 3.0,
        straggler_floor_s: float = 0.5,
        on_dispatch: Callable[[str, list[dict]], None] | None = None,
    ) -> None:
        self.factory, self.requested, self.max_workers = factory, target, max_workers
        self.max_failures, self.worker_cpus = max_failures, float(worker_cpus)
        self.spawn_timeout_s, self.placement_wait_s = float(spawn_timeout_s), float(placement_wait_s)
        self.grow_wait_s = float(grow_wait_s)
        self.worker_timeout_s = float(worker_timeout_s)
        self.straggler_factor, self.straggler_floor_s = float(straggler_factor), float(straggler_floor_s)
        self.on_dispatch = on_dispatch
        self.live: list[Slot] = []  # answered ping, idle between phases
        self._vacant: list[Slot] = []  # slots whose worker died and was not replaced yet
        self._pending: dict[ray.ObjectRef, tuple[Slot, float]] = {}  # starting: ping ref -> (slot, deadline)
        self._orphans: dict[
            ray.ObjectRef, tuple[Slot, float]
        ] = {}  # losing duplicates still running: ref -> (slot, t0)
        self._next_wid = 0
        self.closed = False
        self.failures = self.dropped = self.reruns = self.hung = self.duplicates = self.node_losses = 0
        self.overhead_s = 0.0  # measured round trip of an empty call
        self.first_worker_s = float("nan")  # how long start() waited for its first worker
        self._first_live_at = 0.0
        self._waited: set[ray.ObjectRef] = set()  # pending workers reconcile has waited for once

    # ------------------------------------------------------------------ sizing

    def _cpus(self, key: str) -> float:
        return float(getattr(ray, key)().get("CPU", 0.0))

    def capacity(self) -> int:
        return int(math.floor(self._cpus("cluster_resources") / self.worker_cpus + 1e-9))

    def free_slots(self) -> int:
        return int(math.floor(self._cpus("available_resources") / self.worker_cpus + 1e-9))

    def target(self) -> int:
        base = self.requested if self.requested is not None else max(1, self.capacity())
        return max(0, min(base, self.max_workers or base) - self.dropped)

    # ------------------------------------------------------------------ workers

    def spawn(self, slot: Slot | None = None, cpus: float | None = None) -> None:
        """A new actor in ``slot`` (a vacant one, or a new id); it joins ``live`` when it answers its ping."""
        if slot is None:
            slot = self._vacant.pop(0) if self._vacant else Slot(self._next_wid)
            if slot.wid == self._next_wid:
                self._next_wid += 1
        slot.actor, slot.pid, slot.node_id = self.factory(self.worker_cpus if cpus is None else cpus), None, None
        slot.spawned_at, slot.start_s = time.monotonic(), None
        self._pending[slot.actor.ping.remote()] = (slot, time.monotonic() + self.spawn_timeout_s)

    def settle(self, ref: ray.ObjectRef) -> Slot | None:
        slot, _ = self._pending.pop(ref)
        out = fetch(ref)
        if not out.ok:
            self.fault(slot, replace=False)
            return None
        slot.pid, slot.node_id = out.value["pid"], out.value["node_id"]
        slot.start_s = time.monotonic() - slot.spawned_at
        if len(self.live) >= self.target():
            # A slow start and the anchor started for it both answered: the pool has its
            # target already, and a surplus worker would take a CPU it was never given.
            logger.info("%s answered after the pool had its %d worker(s); retiring it", slot.describe(), len(self.live))
            self._kill(slot)
            return None
        self.live.append(slot)
        self._first_live_at = self._first_live_at or time.monotonic()
        return slot

    def _wait_pending(self, until: float, enough: int) -> None:
        """Settle starting workers until ``enough`` are live or ``until`` (monotonic) passes."""
        while self._pending and len(self.live) < enough:
            self.expire()
            timeout = max(0.0, min([until, *(d for _, d in self._pending.values())]) - time.monotonic())
            ready, _ = ray.wait(list(self._pending), num_returns=1, timeout=timeout)
            if ready:
                self.settle(ready[0])
            elif time.monotonic() >= until:
                break

    def expire(self) -> None:
        now = time.monotonic()
        for ref, (slot, deadline) in list(self._pending.items()):
            if deadline <= now:
                del self._pending[ref]
                logger.warning("%s did not start within %g s; giving it up", slot.describe(), self.spawn_timeout_s)
                self._kill(slot)
                self._vacant.append(slot)

    def _anchor(self) -> None:
        """No CPU free: one worker that reserves none, so that this job makes progress on a shared cluster."""
        logger.info("no CPU free for a rollout worker; starting one that reserves no CPU until CPUs free up")
        self.spawn(cpus=0.0)

    def start(self) -> None:
        """Start what fits now (at least one worker), within seconds rather than the spawn timeout."""
        began = time.monotonic()
        target = self.target()
        if target < 1:
            raise NoWorkersLeft(f"the Ray cluster offers no CPU for a worker ({self.worker_cpus:g} CPU each)")
        until = time.monotonic() + self.placement_wait_s
        while self.free_slots() < 1 and time.monotonic() < until:
            time.sleep(0.1)
        n = min(target, self.free_slots())
        for _ in range(n):
            self.spawn()
        if n == 0:
            self._anchor()
        # The first worker; if none answers in seconds (another job took the CPUs), add an anchor.
        self._wait_pending(time.monotonic() + (self.spawn_timeout_s if n == 0 else self.placement_wait_s + 5.0), 1)
        if not self.live and n:
            self._anchor()
            self._wait_pending(time.monotonic() + self.spawn_timeout_s, 1)
        self._wait_pending(time.monotonic() + 2.0, n)  # the others, briefly; late ones join mid-phase
        if not self.live:
            raise NoWorkersLeft(f"no worker started within {self.spawn_timeout_s:g} s")
        self.first_worker_s = self._first_live_at - began
        self.live.sort(key=lambda s: s.wid)
        rounds = [time.perf_counter()]
        for _ in range(5):
            ray.get(self.live[0].actor.ping.remote())
            rounds.append(time.perf_counter())
        self.overhead_s = float(np.median(np.diff(rounds)))

    def reconcile(self) -> None:
        """Between phases: drop workers whose node left, settle starting ones, grow towards the target."""
        if self.closed:
            raise RuntimeError("the worker pool is closed")
        alive = {n["NodeID"] for n in ray.nodes() if n.get("Alive")}
        for slot in list(self.live):
            if slot.node_id is not None and slot.node_id not in alive:
                logger.info("%s: its node left the cluster; dropping it", slot.describe())
                self.node_losses += 1
                self.live.remove(slot)
                self._kill(slot)
                self._vacant.append(slot)
        self._collect_orphans()
        self.hung += self.kill_hung_orphans()
        self._wait_pending(time.monotonic(), len(self.live) + len(self._pending))  # settle what answered already
        self.expire()
        target = self.target()
        for ref, (slot, _) in list(self._pending.items())[max(0, target - len(self.live)) :]:
            del self._pending[ref]
            self._kill(slot)
            self._vacant.append(slot)
        while len(self.live) > target:
            self._kill(self.live.pop())  # the cluster shrank or max_workers: retire the newest
        missing = min(target - len(self.live) - len(self._pending), self.free_slots())
        before = len(self.live)
        for _ in range(max(0, missing)):
            self.spawn()
        if not self.live and not self._pending and target > 0:
            self._anchor()
        # Workers started since the last iteration (replacements, growth) had a CPU: they
        # start in seconds, so wait for them once; any still starting then join mid-phase.
        fresh = [ref for ref in self._pending if ref not in self._waited]
        deadline = time.monotonic() + self.grow_wait_s
        while fresh and time.monotonic() < deadline:
            ready, fresh = ray.wait(fresh, num_returns=1, timeout=max(0.0, deadline - time.monotonic()))
            for ref in ready:
                if ref in self._pending:
                    self.settle(ref)
        self._waited = set(self._pending)
        self.live.sort(key=lambda s: s.wid)
        if len(self.live) > before:
            logger.info("rollout pool grew from %d to %d workers", before, len(self.live))
        del self._vacant[max(0, target - len(self.live) - len(self._pending)) :]
        if not self.live and not self._pending:
            raise self.no_workers_left("the start of an iteration")

    def wait_full(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for the target's workers (starting any that fit); the number live."""
        deadline = time.monotonic() + timeout_s
        while len(self.live) < self.target() and time.monotonic() < deadline:
            missing = min(self.target() - len(self.live) - len(self._pending), self.free_slots())
            for _ in range(max(0, missing)):
                self.spawn()
            self._wait_pending(min(deadline, time.monotonic() + 0.5), self.target())
        self.live.sort(key=lambda s: s.wid)
        return len(self.live)

    def _collect_orphans(self) -> None:
        if self._orphans:
            ready, _ = ray.wait(list(self._orphans), num_returns=len(self._orphans), timeout=0)
            for ref in ready:
                del self._orphans[ref]

    def _kill(self, slot: Slot) -> None:
        try:
            ray.kill(slot.actor, no_restart=True)
        except Exception:  # already gone
            pass

    def fault(self, slot: Slot, replace: bool = True) -> None:
        """Worker ``slot`` failed: count it, and replace it, keep its slot vacant, or drop it."""
        if slot in self.live:
            self.live.remove(slot)
        self._kill(slot)
        self.failures += 1
        slot.failures += 1
        if slot.failures > self.max_failures:
            self.dropped += 1
            logger.warning(
                "rollout %s failed %d times (more than max_failures_per_worker = %d); dropping it, %d worker(s) left",
                slot.describe(),
                slot.failures,
                self.max_failures,
                len(self.live) + len(self._pending),
            )
            return
        # Replace it at once: its CPU frees as soon as Ray sees the process gone (or, if its
        # node died, the replacement waits for a CPU until spawn_timeout_s, then its slot is vacant).
        if replace and len(self.live) + len(self._pending) < self.target():
            self.spawn(slot)
        else:
            self._vacant.append(slot)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for slot in [*self.live, *(s for s, _ in self._pending.values()), *(s for s, _ in self._orphans.values())]:
            self._kill(slot)
        self.live, self._vacant, self._pending, self._orphans = [], [], {}, {}

    def no_workers_left(self, when: str) -> NoWorkersLeft:
        return NoWorkersLeft(
            f"no rollout workers left during {when}: {self.failures} worker failure(s), "
            f"{self.dropped} worker(s) dropped after more than max_failures_per_worker = {self.max_failures} "
            f"failures, and the cluster has room for {self.capacity()} worker(s) of {self.worker_cpus:g} CPU"
        )

    # ------------------------------------------------------------------ what a phase hand-out needs
    # (workers.dispatch.PhaseRun runs units on the live slots through these, and nothing else)

    def check_open(self) -> None:
        if self.closed:
            raise RuntimeError("the worker pool is closed")

    def idle(self) -> list[Slot]:
        """Live slots free for work now: not still running a losing duplicate of a previous phase."""
        busy = {id(slot) for slot, _ in self._orphans.values()}
        return [slot for slot in self.live if id(slot) not in busy]

    def refs(self) -> list[ray.ObjectRef]:
        """The calls in flight that are the slots' own: pings of starting workers and losing duplicates."""
        return [*self._pending, *self._orphans]

    def owns(self, ref: ray.ObjectRef) -> bool:
        return ref in self._pending or ref in self._orphans

    def deadlines(self) -> list[float]:
        """Monotonic times at which a call of the slots' own needs a look (a start's or a duplicate's timeout)."""
        return [d for _, d in self._pending.values()] + [t0 + self.worker_timeout_s for _, t0 in self._orphans.values()]

    def answered(self, ref: ray.ObjectRef) -> Slot | None:
        """One of :meth:`refs` returned: the slot now free for work (a worker that joined, a duplicate's), or None."""
        if ref in self._pending:
            slot = self.settle(ref)
            if slot is not None:
                logger.info("%s joined the pool", slot.describe())
            return slot
        slot, _ = self._orphans.pop(ref)
        if fetch(ref).ok:
            return slot
        self.fault(slot)
        return None

    def adopt(self, ref: ray.ObjectRef, slot: Slot, started: float) -> None:
        """A losing duplicate still running: its worker stays busy until it returns (or hangs)."""
        self._orphans[ref] = (slot, started)

    def replace_one(self) -> bool:
        """Start one replacement even if no CPU shows free (the view may lag); False when no slot is left to fill."""
        if not (self._vacant or self.target() > len(self.live)):
            return False
        self.spawn(self._vacant.pop(0) if self._vacant else None, cpus=None if self.free_slots() >= 1 else 0.0)
        return True

    def kill_hung_orphans(self, exclude=()) -> int:
        now, found = time.monotonic(), 0
        for ref, (slot, t0) in list(self._orphans.items()):
            if ref not in exclude and now - t0 > self.worker_timeout_s:
                del self._orphans[ref]
                found += 1
                self.kill_hung(slot, "a previous phase", now - t0)
        return found

    def kill_hung(self, slot: Slot, phase: str, seconds: float) -> None:
        logger.warning(
            "%s is hung: a call of %s ran %.1f s > worker_timeout_s = %g; killing and replacing it",
            slot.describe(),
            phase,
            seconds,
            self.worker_timeout_s,
        )
        # ray.kill asks the process to exit first and only SIGKILLs it ~5 s later; a stopped
        # process holds its CPU until then.  Where it runs on this host, SIGKILL it now.
        if slot.pid is not None and slot.node_id is not None and _on_this_host(slot.node_id):
            try:
                os.kill(slot.pid, signal.SIGKILL)
            except OSError:
                pass
        self.fault(slot)


__all__ = ["ActorSlots", "Slot"]
