"""The Ray rollout pool behind the ``RolloutBackend`` interface: phases cut into work units.

The slots (starting, faults, sharing and following the cluster) are
:class:`workers.slots.ActorSlots`' job, running a phase's units on them
(hand-out, stragglers, hung calls) :func:`workers.dispatch.run_phase`'s; this
adapter only says what a unit is:

- perturbations: a contiguous run of the T x n (t, pair) rows, i.e. blocks
  (t, first pair, end pair), so a phase can use more workers than T;
- line search: a contiguous run of candidates (step sizes);
- forward pass: one unit; for the accepted candidate it goes to the worker
  that simulated it (it answers from its cache);
- certificate gradient: runs of its central-difference rows (t, j), cut to
  nearly equal work (a row at t rolls T - t steps);
- evaluation: a contiguous run of episodes.

A receding-horizon replan re-views the workers' problem (:meth:`WorkerPool.set_view`:
another start state, start time and horizon, as plain data) instead of starting new ones.

How many units a phase gets comes from :class:`workers.costmodel.CostModel`
(measured per-row time and per-call overhead: overhead < 5 % of the phase,
every worker busy).  The draws are keyed by (seed, iteration, t), a block takes
its slice of them, and every projection is per row, so the result is
bit-identical to :class:`~roilqr_dist.backend.SerialBackend` for any number of
workers, any split, and whichever worker (or how many tries) a unit took.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pyarrow as pa
import ray
from ray.exceptions import ObjectLostError

from roilqr_dist import certificate, horizon
from roilqr_dist.backend import RolloutBackend
from roilqr_dist.closed_loop import kept_rows
from roilqr_dist.rollouts import Gains, Nominal, PerturbSpec
from roilqr_dist.validation import is_int

from .actor import RolloutWorker
from .calls import DEFAULT_WORKER_TIMEOUT_S, WORKER_FAULTS, CallResult, NoWorkersLeft, PhaseStats, Unit, fetch
from .costmodel import CostModel, split
from .dispatch import run_phase
from .slots import ActorSlots

logger = logging.getLogger(__name__)

_NOMINAL = object()  # placeholder in a unit's args for the current nominal's ObjectRef


def _concat_batches(batches: list[pa.RecordBatch]) -> pa.RecordBatch:
    if len(batches) == 1:
        return batches[0]
    if hasattr(pa, "concat_batches"):
        return pa.concat_batches(batches)
    table = pa.Table.from_batches(batches).combine_chunks()  # pragma: no cover - pyarrow < 19
    return table.to_batches()[0]  # pragma: no cover


def pair_blocks(rows: range, n_pairs: int) -> list[tuple[int, int, int]]:
    """Rows ``rows`` of the flattened (t, pair) index as blocks (t, first pair, end pair)."""
    blocks = []
    r = rows.start
    while r < rows.stop:
        t, first = divmod(r, n_pairs)
        end = min(n_pairs, first + rows.stop - r)
        blocks.append((t, first, end))
        r += end - first
    return blocks


def _share(keep: np.ndarray, rows: range) -> np.ndarray:
    """The rows of ``keep`` (indices into the whole line search) that fall in a unit's ``rows``, as its own indices."""
    return np.array([i - rows.start for i in keep if rows.start <= i < rows.stop], dtype=int)


class WorkerPool(RolloutBackend):
    """Rollouts of one problem on :class:`~workers.actor.RolloutWorker` actors.

    Args:
        run_config_dict: ``RunConfig.to_dict()`` of the run; every worker builds
            its problem from it (and so does the pool, to validate it and know T).
        num_workers: the target pool size (default: the cluster's CPUs); the pool
            starts with what fits now (at least one) and grows between iterations.
        max_workers: the most workers growth may reach.
        max_failures_per_worker: a worker slot that failed more often than this is
            dropped (0: drop at the first failure).
        worker_cpus: CPUs each actor reserves (fractions let tests oversubscribe).
        spawn_timeout_s: how long a new worker may take to start before it is given up.
        worker_timeout_s: a call running longer than this means a hung worker: it
            is killed and replaced and its unit re-run.  Default 120 s; units are
            sized to a small share of a phase, so only the forward pass or a
            line-search candidate of a very large problem comes near it.
        placement_wait_s: how long the start waits for CPUs held by other jobs.
        grow_wait_s: how long an iteration's start waits, once, for workers started
            since the last one (growth, replacements); slower ones join mid-phase.
        on_dispatch: ``on_dispatch(phase, [{"unit", "wid", "pid", "node_id", "duplicate"}])``
            after each round of dispatches (phase: forward, perturb, candidates, evaluate).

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
        worker_timeout_s: float = DEFAULT_WORKER_TIMEOUT_S,
        placement_wait_s: float = 3.0,
        grow_wait_s: float = 10.0,
        on_dispatch: Callable[[str, list[dict]], None] | None = None,
    ) -> None:
        if not ray.is_initialized():
            raise RuntimeError("WorkerPool needs a connected Ray: call workers.cluster.connect() or ray.init() first")
        for name, value in (("num_workers", num_workers), ("max_workers", max_workers)):
            if value is not None and not is_int(value, 1):
                raise ValueError(f"{name} must be an integer >= 1 or None, got {value!r}")
        if not is_int(max_failures_per_worker, 0):
            raise ValueError(f"max_failures_per_worker must be an integer >= 0, got {max_failures_per_worker!r}")
        for name, value in (
            ("worker_cpus", worker_cpus),
            ("worker_timeout_s", worker_timeout_s),
            ("spawn_timeout_s", spawn_timeout_s),
            ("grow_wait_s", grow_wait_s),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"{name} must be a number > 0, got {value!r}")
        self._run_config = dict(run_config_dict)
        self.problem = horizon.build_problem(self._run_config)  # ConfigError here, in the driver
        run_config = self._run_config

        def factory(cpus: float):
            return RolloutWorker.options(num_cpus=cpus).remote(run_config)

        self.slots = ActorSlots(
            factory,
            num_workers,
            max_workers=max_workers,
            max_failures=max_failures_per_worker,
            worker_cpus=worker_cpus,
            spawn_timeout_s=spawn_timeout_s,
            placement_wait_s=placement_wait_s,
            grow_wait_s=grow_wait_s,
            worker_timeout_s=worker_timeout_s,
            on_dispatch=on_dispatch,
        )
        self.model = CostModel()
        self._nominal: Nominal | None = None
        self._nominal_ref: ray.ObjectRef | None = None
        self._candidate_owners: list[
            tuple[np.ndarray, int]
        ] = []  # (applied controls, worker id) of the last line search
        self._kept_controls: np.ndarray | None = None  # of its candidates whose states the workers kept
        self._stats: dict[str, list[PhaseStats]] = {}
        try:
            self.slots.start()
        except BaseException:
            self.slots.close()
            raise
        self.model.overhead_s = self.slots.overhead_s

    # counters of the slots, kept as attributes of the pool for callers and tests
    failures = property(lambda self: self.slots.failures)
    dropped = property(lambda self: self.slots.dropped)
    reruns = property(lambda self: self.slots.reruns)
    hung = property(lambda self: self.slots.hung)
    duplicates = property(lambda self: self.slots.duplicates)
    node_losses = property(lambda self: self.slots.node_losses)  # idle workers dropped because their node left
    first_worker_seconds = property(
        lambda self: self.slots.first_worker_s
    )  # how long the start waited for its first worker

    def set_view(self, spec: horizon.HorizonSpec | None) -> None:
        """Solve the sub-problem ``spec`` from now on (a receding-horizon replan; None: the run's own problem).

        Every live worker rebuilds its view from the plain spec, and a worker
        started later (growth, a replacement) gets it in its run config.
        """
        data = None if spec is None else spec.to_dict()
        self._run_config[horizon.VIEW_KEY] = data  # the factory's dict: replacements start on the view
        self.problem = horizon.build_problem(self._run_config)
        self._nominal, self._nominal_ref, self._candidate_owners = None, None, []
        self._kept_controls = None
        calls = [(slot, slot.actor.set_view.remote(data)) for slot in list(self.slots.live)]
        for slot, ref in calls:
            if not fetch(ref).ok:
                self.slots.fault(slot)  # its replacement starts on the view

    def wait_for_workers(self, timeout_s: float = 60.0) -> int:
        """Block until the pool has its target number of workers (or ``timeout_s``); the number live.

        A pool starts with what fits at once and grows between iterations; benchmarks
        and tests that need a full pool from the first iteration call this.
        """
        return self.slots.wait_full(timeout_s)

    # ------------------------------------------------------------------ RolloutBackend

    def forward(self, controls: np.ndarray) -> np.ndarray:
        return self._forward(np.asarray(controls, dtype=float), None)

    def accepted_states(self, controls: np.ndarray) -> tuple[np.ndarray, int]:
        """Sent to the worker that simulated the candidate, which answers from its cache (0 simulations) where
        the line search kept its states (:func:`~roilqr_dist.closed_loop.kept_rows`), else by a forward pass (T)."""
        controls = np.asarray(controls, dtype=float)
        owner = next((wid for applied, wid in self._candidate_owners if np.array_equal(applied, controls)), None)
        kept = self._kept_controls is not None and any(np.array_equal(u, controls) for u in self._kept_controls)
        return self._forward(controls, owner), 0 if kept else int(controls.shape[0])

    def _forward(self, controls: np.ndarray, owner: int | None) -> np.ndarray:
        (states,), _ = self._run("forward", [Unit("forward", (controls,), rows=controls.shape[0], prefer=owner)])
        return np.array(states)  # ray.get hands back read-only views: give the caller its own array

    def gradient(self, problem, nominal: Nominal, stencil: certificate.Stencil) -> certificate.Gradient:
        """The certificate's difference rows, cut into units of nearly equal work (a row at t rolls T - t steps)."""
        self._require()
        if nominal is not self._nominal:
            self.set_nominal(nominal)
        horizon, n_u = nominal.controls.shape
        rows = certificate.gradient_rows(horizon, n_u)
        work = certificate.row_simulations(rows, horizon, stencil)
        parts = self.model.units("gradient", work, len(self.slots.live), len(rows), self._row_s("gradient", 1.0))
        chunks = certificate.balanced_chunks(rows, horizon, parts)
        units = [
            Unit("gradient", (_NOMINAL, chunk, stencil), rows=certificate.row_simulations(chunk, horizon, stencil))
            for chunk in chunks
        ]
        sums, _ = self._run("gradient", units)
        ordered = [row for chunk in chunks for row in chunk]
        table = np.concatenate([np.asarray(x) for x in sums])
        grad = certificate.assemble(problem, nominal.states, nominal.controls, ordered, table, stencil)
        return certificate.Gradient(grad, work)

    def set_nominal(self, nominal: Nominal) -> None:
        self.slots.reconcile()
        self._stats = {}
        self._nominal = nominal
        self._nominal_ref = None  # the previous one can go
        self._nominal_ref = ray.put(nominal)

    def perturb(self, spec: PerturbSpec) -> pa.RecordBatch:
        self._require()
        rows = self.problem.horizon * spec.n_pairs
        parts = self.model.units("perturb", rows, len(self.slots.live), rows, self._row_s("perturb", 2.0))
        units = [
            Unit("perturb", (_NOMINAL, spec, pair_blocks(r, spec.n_pairs)), rows=len(r)) for r in split(rows, parts)
        ]
        batches, _ = self._run("perturb", units)
        return _concat_batches(batches)

    def candidates(self, gains: Gains, step_sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._require()
        step_sizes = np.asarray(step_sizes, dtype=float)
        e = step_sizes.shape[0]
        parts = self.model.units(
            "candidates", e, len(self.slots.live), e, self._row_s("candidates", float(self.problem.horizon))
        )
        keep = kept_rows(step_sizes, self.problem.horizon, self.problem.n_x)  # of the whole line search
        units = [
            Unit("candidates", (_NOMINAL, gains, step_sizes[r.start : r.stop], _share(keep, r)), rows=len(r))
            for r in split(e, parts)
        ]
        parts_out, owners = self._run("candidates", units)
        costs = np.concatenate([np.asarray(c) for c, _ in parts_out])
        controls = np.concatenate([np.asarray(u) for _, u in parts_out])
        self._kept_controls = controls[keep]
        self._candidate_owners = [
            (u, wid) for (_, chunk), wid in zip(parts_out, owners, strict=True) for u in np.asarray(chunk)
        ]
        return costs, controls

    def evaluate(
        self, policy_arrays: Mapping[str, Any], noise: float, seed: int, episodes: int
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """Closed- and open-loop costs of ``episodes`` noisy episodes (see roilqr_dist.policy), and the units used."""
        arrays = ray.put(dict(policy_arrays))
        parts = self.model.units("evaluate", episodes, len(self.slots.live), episodes)
        units = [Unit("evaluate", (arrays, noise, seed, list(r)), rows=len(r)) for r in split(episodes, parts)]
        out, _ = self._run("evaluate", units)
        return (
            np.concatenate([np.asarray(c) for c, _ in out]),
            np.concatenate([np.asarray(o) for _, o in out]),
            len(units),
        )

    def workers_alive(self) -> int:
        return len(self.slots.live)

    def phase_stats(self) -> dict[str, dict]:
        """Per phase of the current iteration: units, workers, wall_s, busy_s, utilisation, duplicates, hung."""
        return {
            phase: {**PhaseStats.merge(runs).to_dict(), "call_overhead_s": self.model.overhead_s}
            for phase, runs in self._stats.items()
        }

    def simulator_seconds(self) -> float:
        """The live workers' seconds inside the model's step since they started (a replaced worker's are lost)."""
        refs = [slot.actor.simulator_seconds.remote() for slot in list(self.slots.live)]
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=5.0) if refs else ([], [])
        total = 0.0
        for ref in ready:  # a worker lost or stopped since the last phase is not counted
            try:
                total += float(ray.get(ref))
            except ray.exceptions.RayError:
                pass
        return total

    def close(self) -> None:
        self.slots.close()
        self._nominal_ref = None

    # ------------------------------------------------------------------ introspection

    def workers(self) -> list[dict]:
        """``{"wid", "pid", "node_id", "failures"}`` of each live worker."""
        return [s.info() for s in self.slots.live]

    # ------------------------------------------------------------------ internals

    def _require(self) -> None:
        if self.slots.closed:
            raise RuntimeError("the worker pool is closed")
        if self._nominal_ref is None:
            raise RuntimeError("set_nominal must be called before perturb or candidates")

    def _row_s(self, phase: str, steps_per_row: float) -> float | None:
        """The phase's measured per-row time; before its first run, guessed from the forward pass (one simulated step
        per row)."""
        s = self.model.row_s.get(phase)
        if s is None and "forward" in self.model.row_s:
            s = self.model.row_s["forward"] * steps_per_row
        return s

    def _bind(self, args: tuple) -> tuple:
        return tuple(self._nominal_ref if a is _NOMINAL else a for a in args)

    def _lost(self, error: ObjectLostError) -> bool:
        """The nominal (our object, not the worker) was lost: publish it again."""
        ref = self._nominal_ref
        if ref is None or self._nominal is None or getattr(error, "object_ref_hex", None) != ref.hex():
            return False
        self._nominal_ref = ray.put(self._nominal)
        return True

    def _run(self, phase: str, units: list[Unit]) -> tuple[list[Any], list[int]]:
        results, owners, stats = run_phase(self.slots, phase, units, bind=self._bind, on_lost=self._lost)
        self._stats.setdefault(phase, []).append(stats)
        self.model.observe(phase, stats.durations)
        return results, owners


__all__ = ["WorkerPool", "NoWorkersLeft", "CallResult", "WORKER_FAULTS", "fetch", "pair_blocks"]
