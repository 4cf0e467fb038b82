"""Peak-memory (RAM) estimate of a solve, and the budget it must fit, checked before anything large is allocated.

(Named ``ram``: the solver's ``memory`` is the basis adaptation's remembered trajectories.)

Why: without the check a too-large grid dies deep in the first forward pass
with a ``MemoryError`` traceback (``allen_cahn --set N=20000`` wants 32.8 GiB
for one array).  :func:`check` runs where the run config is resolved, from the
config alone (n_x is known before the model is built), in microseconds, and
refuses such a problem in one line with the estimated peak and the budget.

Budget: ``ROILQR_MEMORY_BUDGET_GB`` if set (a number of GB, 1e9 bytes), else
BUDGET_FRACTION of this machine's available memory (``MemAvailable`` in
/proc/meminfo; the physical memory where that file does not exist).

Estimate (8-byte doubles; T horizon, n_x states, n_u controls, p the largest
basis: min(n_x, T + 2) modes for POD (the T + 1 states and the goal are the
snapshots), n_x for the identity basis; n = pairs or p + n_u; E line-search
steps), the arrays of the loop alive at the same time, each counted once:

* trajectories: nominal and new nominal states, 2 (T + 1) n_x;
* POD (not for the identity basis): the snapshot matrix (T + 2) n_x and three
  n_x x p arrays (modes, QR factor, QR workspace); the basis and that of the
  gains, 2 n_x p;
* perturbation rollouts: one simulator call of P = min(T n, max(1, C // (2 n_x),
  threads / 2)) pairs (C = ``rollouts.MAX_BATCH_ENTRIES``), rows 2 P: its inputs and
  outputs 2 rows n_x, the lifted and difference perturbations 2 n n_x;
* line search: the kept candidates' states K (T + 1) n_x (K = E up to
  ``closed_loop.KEEP_ALL_BYTES``, else ``KEPT_NEAREST``: :func:`~roilqr_dist.closed_loop.kept_count`),
  twice (a line search writes over the previous one's states, but a worker given
  a unit of another size keeps them while it fills a new array), plus 4 E n_x of step work;
* identification and gains: T (p + n_u)^2 for the least squares and the
  Riccati matrices, times 4;
* the compiled kernels: two grids per row on each thread, 2 threads g, g the padded
  grid (N + 2)^3 of a 3-D model, taken as (round(n_x^(1/3)) + 2)^3 for any n_x;
* the basis adaptation's M remembered trajectories, 2 M (T + 1) n_x (each, and
  its rows in the snapshot matrix), with p up to min(n_x, T + 2 + M (T + 1)).

The check before a run takes M = 0.  During the solve the adaptation remembers
at most :func:`remembered_that_fit` trajectories (the config's ``memory`` where
the budget holds them), and climbs to a full-order iteration only where
:func:`full_order_fits`.  Both take the stable budget (of the physical memory,
:func:`budget_bytes`), not the check's of what is available, so that they never
move a run's path: whatever the ladder does stays within that budget
(:mod:`roilqr_dist.adaptive`).

It is an upper bound by design: p is taken at its largest and the
perturbation call and the line search are counted as if alive together.
Measured with tracemalloc over whole solves it is 1.0-3.4x the real peak
(tests/test_memory.py holds it between 1x and 4x).

A Ray worker needs its share only (the nominal, the basis, one perturbation
call, the line search); :func:`set_role` ("worker") switches the check to
that share in the worker's process.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from typing import Any

from .errors import ConfigError

BUDGET_FRACTION = 0.8
ENV = "ROILQR_MEMORY_BUDGET_GB"
DOUBLE = 8
GB = 1e9

_role = "driver"


def set_role(role: str) -> None:
    """ "driver" (default: the whole solve in this process) or "worker" (a Ray worker's share)."""
    global _role
    if role not in ("driver", "worker"):
        raise ValueError(f"role must be driver or worker, got {role!r}")
    _role = role


@dataclass(frozen=True)
class Estimate:
    parts: dict[str, float]  # bytes by component

    @property
    def total(self) -> float:
        return sum(self.parts.values())


def available_bytes() -> tuple[float, str]:
    """Memory this process may still use, and where the figure came from."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024, "MemAvailable"
    except OSError:
        pass
    return physical_bytes()


def physical_bytes() -> tuple[float, str]:
    """This machine's physical memory, and where the figure came from."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")), "physical memory"
    except (ValueError, OSError, AttributeError):  # pragma: no cover - exotic platforms
        return math.inf, "unknown"


def budget_bytes(stable: bool = False) -> tuple[float, str]:
    """The budget in bytes and a few words saying where it came from.

    ``stable``: of the physical memory, not of what is available now, unless ``ENV`` is set.  The
    adaptation's limits use it: they decide the iterates, so they must not move with the load or with
    a Ray pool's own pages, or a resumed or pooled run would leave the serial one's bits.
    """
    text = os.environ.get(ENV)
    if text is not None:
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{ENV} must be a number of GB > 0, got {text!r}")
        return value * GB, f"{ENV} = {text}"
    avail, source = physical_bytes() if stable else available_bytes()
    return BUDGET_FRACTION * avail, f"{BUDGET_FRACTION:.0%} of {source} {avail / GB:.3g} GB"


def estimate(
    n_x: int,
    n_u: int,
    horizon: int,
    solver: Any,
    role: str = "driver",
    threads: int | None = None,
    remembered: int = 0,
) -> Estimate:
    """Peak bytes of a solve with these sizes and solver settings (see the module docstring).

    ``remembered``: trajectories the basis adaptation holds, each (T + 1) n_x twice (itself and its
    rows in the snapshot matrix), and p up to the rank of the larger snapshot set.
    """
    # imported here: rollouts imports pyarrow, and this module is imported early by config
    from .closed_loop import kept_count
    from .rollouts import pairs_per_call

    t, e = horizon, len(solver.steps)
    pod = solver.basis != "identity"
    p = min(n_x, t + 2 + remembered * (t + 1)) if pod else n_x
    if solver.max_modes:
        p = min(p, solver.max_modes)
    n = max(solver.pairs, p + n_u)
    threads = threads or os.cpu_count() or 1
    rows = 2 * min(t * n, pairs_per_call(n_x, threads))
    parts = {
        "trajectories": 2 * (t + 1) * n_x,
        "pod": (t + 2) * n_x + 3 * n_x * p if pod and role == "driver" else 0,
        "basis": 2 * n_x * p if pod else 0,
        "perturbation call": 2 * rows * n_x + 2 * n * n_x,
        "line search": 2 * kept_count(e, t, n_x) * (t + 1) * n_x + 4 * e * n_x,
        "identification and gains": 4 * t * (p + n_u) ** 2 if role == "driver" else 0,
        "kernels": 2 * threads * max(n_x, (round(n_x ** (1 / 3)) + 2) ** 3),
        "remembered trajectories": 2 * remembered * (t + 1) * n_x if pod and role == "driver" else 0,
    }
    return Estimate({k: float(v) * DOUBLE for k, v in parts.items() if v})


def remembered_that_fit(n_x: int, n_u: int, horizon: int, solver: Any) -> int:
    """The most trajectories (at most ``solver.memory``) the basis adaptation may remember within the budget.

    Why: the check before a run counts none, and an adaptive solve on a large grid that remembered its
    default 20 would hold 2 * 20 (T + 1) n_x more doubles and a basis of up to 20 (T + 1) more modes.
    """
    budget = budget_bytes(stable=True)[0]
    fits = [m for m in range(solver.memory + 1) if estimate(n_x, n_u, horizon, solver, remembered=m).total <= budget]
    return max(fits, default=0)


def full_order_fits(n_x: int, n_u: int, horizon: int, solver: Any) -> bool:
    """Whether one full-order iteration (the basis adaptation's last rung) fits the (stable) memory budget."""
    identity = replace(solver, basis="identity", max_modes=0)
    return estimate(n_x, n_u, horizon, identity, "driver").total <= budget_bytes(stable=True)[0]


def declared_sizes(problem_config: Any) -> tuple[int, int, int] | None:
    """(n_x, 0, T) from a config that declares ``state_size()``; None if it does not.

    T is the config's ``T`` field, 1 where it has none; n_u is taken as 0 (it
    only enters through p + n_u, a few entries against n_x).
    """
    size = getattr(problem_config, "state_size", None)
    if not callable(size):
        return None
    try:
        n_x = int(size())
    except Exception as exc:  # noqa: BLE001 - a user's state_size() may raise anything; report it in one line
        raise ConfigError(f"{type(problem_config).__name__}.state_size() raised {type(exc).__name__}: {exc}") from None
    horizon = getattr(problem_config, "T", None)
    return n_x, 0, horizon if isinstance(horizon, int) and horizon > 0 else 1


def check(name: str, problem_config: Any, solver: Any, sizes: tuple[int, int, int] | None = None) -> Estimate | None:
    """Refuse a run whose estimated peak exceeds the budget (ConfigError, one line); return the estimate.

    ``sizes`` = (n_x, n_u, T) of a built model; else taken from the config's
    ``state_size()``; without either there is nothing to check (None).
    """
    sizes = sizes or declared_sizes(problem_config)
    if sizes is None:
        return None
    n_x, n_u, horizon = sizes
    est = estimate(n_x, n_u, horizon, solver, _role)
    budget, source = budget_bytes()
    if est.total > budget:
        top = max(est.parts, key=est.parts.get)
        share = " (this worker's share)" if _role == "worker" else ""
        raise ConfigError(
            f"{name} with n_x = {n_x} states needs an estimated {est.total / GB:.3g} GB peak{share} "
            f"(largest part: {top} {est.parts[top] / GB:.3g} GB), more than the memory budget {budget / GB:.3g} GB "
            f"({source}); use a smaller grid or set {ENV}"
        )
    return est


__all__ = [
    "BUDGET_FRACTION",
    "ENV",
    "Estimate",
    "available_bytes",
    "budget_bytes",
    "check",
    "declared_sizes",
    "estimate",
    "set_role",
]
