"""One remote call's outcome as data, and the vocabulary of work units.

Faults travel as data (in the spirit of RLlib's ``FaultTolerantActorManager``):
:func:`fetch` turns a ref into a :class:`CallResult`, ok or error, for the
caller to decide; an error of ours raised inside an actor (``RoilqrError``,
e.g. ``SimulationError``) is not a worker fault and is re-raised as the same
one-line error, without Ray's wrapper and remote traceback.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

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

from roilqr_dist.errors import RoilqrError, SimulationError

# What a dead or unreachable worker looks like from the driver.
WORKER_FAULTS: tuple[type[BaseException], ...] = (
    RayActorError,  # ActorDiedError (process killed, node removed), ActorUnavailableError
    WorkerCrashedError,
    NodeDiedError,
    ObjectLostError,  # incl. OwnerDiedError, ObjectFetchTimedOutError, ObjectReconstructionFailedError
    ActorUnschedulableError,
    OutOfMemoryError,  # the worker was killed by Ray's memory monitor
)

# A call longer than this means a hung worker (see WorkerPool's worker_timeout_s).
DEFAULT_WORKER_TIMEOUT_S = 120.0


class NoWorkersLeft(RoilqrError):
    """Every worker failed and none could be replaced."""


@dataclass(frozen=True)
class CallResult:
    """The outcome of one remote call: a value, or the fault that stopped it."""

    ok: bool
    value: Any = None
    error: BaseException | None = None


@dataclass(frozen=True)
class Unit:
    """One call: ``method(*args)`` on some worker; ``rows`` is its size for timing, ``prefer`` a worker id hint."""

    method: str
    args: tuple
    rows: int = 1
    prefer: int | None = None


@dataclass(frozen=True)
class PhaseStats:
    """What one phase's run cost (:func:`workers.dispatch.run_phase`): ``utilisation`` = busy worker-seconds /
    (workers x wall)."""

    units: int
    workers: int
    wall_s: float
    busy_s: float
    duplicates: int
    hung: int
    durations: tuple[tuple[int, float], ...] = field(repr=False, default=())  # (rows, seconds) per finished unit

    @property
    def utilisation(self) -> float:
        return self.busy_s / (self.workers * self.wall_s) if self.workers and self.wall_s > 0 else 0.0

    @classmethod
    def merge(cls, runs: list[PhaseStats]) -> PhaseStats:
        """Several runs of one phase (within an iteration) as one: sums, and the most workers any run had."""
        return cls(
            units=sum(s.units for s in runs),
            workers=max(s.workers for s in runs),
            wall_s=sum(s.wall_s for s in runs),
            busy_s=sum(s.busy_s for s in runs),
            duplicates=sum(s.duplicates for s in runs),
            hung=sum(s.hung for s in runs),
            durations=tuple(d for s in runs for d in s.durations),
        )

    def to_dict(self) -> dict:
        """The JSON of an iteration record's ``pool`` entry (without the per-unit durations)."""
        return {
            "units": self.units,
            "workers": self.workers,
            "wall_s": self.wall_s,
            "busy_s": self.busy_s,
            "utilisation": self.utilisation,
            "duplicates": self.duplicates,
            "hung": self.hung,
            "longest_call_s": max((d for _, d in self.durations), default=0.0),
        }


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


__all__ = ["DEFAULT_WORKER_TIMEOUT_S", "WORKER_FAULTS", "CallResult", "NoWorkersLeft", "PhaseStats", "Unit", "fetch"]
