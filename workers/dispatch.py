"""One phase on the slots: dynamic hand-out of units, straggler copies, hung-worker deadlines.

The next unit goes to whichever worker is free (``ray.wait`` on every call in
flight).  When the queue is empty and a worker idles, a unit running longer than
``straggler_factor`` x (median per-row time of the phase's finished units) x its
rows + ``straggler_floor_s`` gets a copy on the idle worker; the first result
wins, the loser keeps its worker busy (an "orphan") until it returns.  A call
running longer than ``worker_timeout_s`` marks its worker hung: killed, replaced,
its unit re-queued.  Every ``ray.wait`` has a deadline (the next timeout, straggler
check or spawn deadline), so a phase never waits forever on one process.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import ray
from ray.exceptions import ObjectLostError

from .calls import PhaseStats, Unit, fetch
from .slots import ActorSlots, Slot

logger = logging.getLogger("workers.slots")  # one logger for the pool's machinery


class PhaseRun:
    """The state of one :func:`run_phase` call, on the public surface of :class:`~workers.slots.ActorSlots`."""

    def __init__(
        self, slots: ActorSlots, phase: str, units: list[Unit], bind: Callable | None, on_lost: Callable | None
    ) -> None:
        self.s, self.phase, self.units, self.bind, self.on_lost = slots, phase, units, bind, on_lost
        n = len(units)
        self.results: list[Any] = [None] * n
        self.owners = [-1] * n
        self.done = [False] * n
        self.queue = deque(range(n))
        self.running: dict[ray.ObjectRef, tuple[int, Slot, float]] = {}
        self.dup: set[int] = set()
        self.idle = slots.idle()
        self.durations: list[tuple[int, float]] = []
        self.busy, self.duplicates, self.hung, self.last_resort, self.republish = 0.0, 0, 0, True, 2

    def _submit(self, u: int, slot: Slot, duplicate: bool) -> dict:
        unit = self.units[u]
        args = self.bind(unit.args) if self.bind else unit.args
        self.running[getattr(slot.actor, unit.method).remote(*args)] = (u, slot, time.monotonic())
        return {"unit": u, "wid": slot.wid, "pid": slot.pid, "node_id": slot.node_id, "duplicate": duplicate}

    def _dispatch(self) -> list[dict]:
        sent = []
        while self.queue and self.idle:
            u = self.queue.popleft()
            if self.done[u]:
                continue
            slot = next((x for x in self.idle if x.wid == self.units[u].prefer), self.idle[0])
            self.idle.remove(slot)
            sent.append(self._submit(u, slot, False))
        return sent

    def _straggle_limit(self, u: int) -> float:
        per_row = float(np.median([d / max(r, 1) for r, d in self.durations])) if self.durations else math.inf
        return self.s.straggler_factor * per_row * self.units[u].rows + self.s.straggler_floor_s

    def _copy_stragglers(self) -> list[dict]:
        sent = []
        if self.queue or not self.idle or not self.durations:
            return sent
        now = time.monotonic()
        for u, slot, t0 in sorted(self.running.values(), key=lambda v: v[2]):
            if self.idle and not self.done[u] and u not in self.dup and now - t0 > self._straggle_limit(u):
                self.dup.add(u)
                self.duplicates += 1
                logger.info(
                    "%s unit %d on %s is straggling (%.2f s); sending a copy to another worker",
                    self.phase,
                    u,
                    slot.describe(),
                    now - t0,
                )
                sent.append(self._submit(u, self.idle.pop(0), True))
        return sent

    def _timeout(self) -> float | None:
        s = self.s
        wake = [t0 + s.worker_timeout_s for _, _, t0 in self.running.values()]
        wake += s.deadlines()
        if self.durations and self.idle and not self.queue:
            wake += [t0 + self._straggle_limit(u) for u, _, t0 in self.running.values() if u not in self.dup]
        return max(0.01, min(wake) - time.monotonic()) if wake else None

    def _requeue(self, u: int) -> None:
        if not self.done[u]:
            self.queue.appendleft(u)
            self.s.reruns += 1

    def _check_hung(self, ready: list) -> None:
        now = time.monotonic()
        for ref, (u, slot, t0) in list(self.running.items()):
            if ref not in ready and now - t0 > self.s.worker_timeout_s:
                del self.running[ref]
                self.hung += 1
                self.s.kill_hung(slot, self.phase, now - t0)
                self._requeue(u)
        self.hung += self.s.kill_hung_orphans(exclude=ready)

    def _ensure_someone(self) -> None:
        """Nobody left to run the units: one replacement (once per phase), else no workers are left."""
        if self.running or self.s.refs():
            return
        if not (self.last_resort and self.s.replace_one()):
            raise self.s.no_workers_left(self.phase)
        self.last_resort = False

    def _handle(self, ref: ray.ObjectRef) -> None:
        s = self.s
        if s.owns(ref):
            slot = s.answered(ref)
            if slot is not None:
                self.idle.append(slot)
            return
        u, slot, t0 = self.running.pop(ref)
        out = fetch(ref)
        if out.ok:
            now = time.monotonic()
            self.busy += now - t0
            if not self.done[u]:
                self.results[u], self.owners[u], self.done[u] = out.value, slot.wid, True
                self.durations.append((self.units[u].rows, now - t0))
            self.idle.append(slot)
        elif (
            isinstance(out.error, ObjectLostError)
            and self.on_lost is not None
            and self.republish > 0
            and self.on_lost(out.error)
        ):
            self.republish -= 1
            logger.info("a shared object was lost during %s; published it again", self.phase)
            self._requeue(u)
            self.idle.append(slot)
        else:
            logger.info(
                "%s failed during %s (%s); its unit will run again",
                slot.describe(),
                self.phase,
                type(out.error).__name__,
            )
            self._requeue(u)
            s.fault(slot)

    def run(self) -> tuple[list[Any], list[int], PhaseStats]:
        started = time.monotonic()
        s = self.s
        while not all(self.done):
            sent = self._dispatch() + self._copy_stragglers()
            if sent and s.on_dispatch is not None:
                s.on_dispatch(self.phase, sent)
            self._ensure_someone()
            ready, _ = ray.wait([*self.running, *s.refs()], num_returns=1, timeout=self._timeout())
            self._check_hung(ready)
            if ready:
                self._handle(ready[0])
            else:
                s.expire()
        for ref, (_, slot, t0) in self.running.items():  # losing copies: their workers stay busy until they return
            self.busy += time.monotonic() - t0
            s.adopt(ref, slot, t0)
        s.hung += self.hung
        s.duplicates += self.duplicates
        wall = time.monotonic() - started
        return (
            self.results,
            self.owners,
            PhaseStats(
                len(self.units), len(s.live) or 1, wall, self.busy, self.duplicates, self.hung, tuple(self.durations)
            ),
        )


def run_phase(
    slots: ActorSlots,
    phase: str,
    units: list[Unit],
    bind: Callable[[tuple], tuple] | None = None,
    on_lost: Callable[[ObjectLostError], bool] | None = None,
) -> tuple[list[Any], list[int], PhaseStats]:
    """Run every unit once on ``slots``; (results in unit order, worker id of each, stats).

    ``bind(args)`` turns a unit's args into the call's args at dispatch time
    (e.g. to pass the current ref of a shared object); ``on_lost(error)`` says
    whether a lost object was a shared one that has been published again (the
    unit re-runs on the same worker without counting a fault).
    """
    slots.check_open()
    return PhaseRun(slots, phase, units, bind, on_lost).run()


__all__ = ["PhaseRun", "run_phase"]
