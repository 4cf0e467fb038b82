"""The Ray actor that runs rollouts of one problem on one CPU.

A worker is built from plain data (``RunConfig.to_dict()``, with a
:class:`~roilqr_dist.horizon.HorizonSpec` under ``"view"`` for a replan's
sub-problem), so the pool can create one on any node of a cluster.  Its surface is narrow and typed; each
call is one work unit of a phase and returns reduced data only (the snapshot
RecordBatch, or costs and controls of the line search), never the full state
trajectories of the perturbation rollouts.

The nominal trajectory is published once per iteration by the pool with
``ray.put`` and passed to every call as a top-level ``ObjectRef`` argument:
Ray resolves it before the call runs (the worker's node fetches it once and
keeps it in its object store), so the methods below receive a plain
:class:`~roilqr_dist.rollouts.Nominal`.  Its arrays are read-only views into
the object store; the rollout functions only read them.

There is no fault handling here: a worker that dies is the pool's business,
and a simulator error (``SimulationError``) propagates to the caller as is.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import ray

from roilqr_dist import allocator, certificate, horizon, ram
from roilqr_dist.closed_loop import kept_line_search, reuse_candidate
from roilqr_dist.policy import evaluate_episodes
from roilqr_dist.rollouts import (
    SIMULATOR,
    Block,
    Gains,
    Nominal,
    PerturbSpec,
    forward,
    perturbation_rollouts,
)


class RolloutWorkerImpl:
    """The plain class behind :data:`RolloutWorker` (usable in-process, e.g. for debugging)."""

    def __init__(self, run_config: Mapping[str, Any]) -> None:
        ram.set_role("worker")  # check this worker's share of the memory estimate, not the whole solve's
        allocator.keep_freed_memory()  # the actor's process is ours: reuse what it frees (roilqr_dist.allocator)
        self._run_config = dict(run_config)
        spec = _spec(run_config.get(horizon.VIEW_KEY))
        self._fields = None if spec is None else spec.fields
        self._base = horizon.base_problem(run_config, self._fields)
        self.problem = horizon.view(self._base, spec)
        self._last_candidates: tuple[np.ndarray, np.ndarray] | None = None  # applied controls, states

    def ping(self) -> dict:
        """Where this worker runs: ``{"pid": int, "node_id": str}`` (node_id is None outside Ray)."""
        node_id = None
        if ray.is_initialized():
            node_id = ray.get_runtime_context().get_node_id()
        return {"pid": os.getpid(), "node_id": node_id}

    def simulator_seconds(self) -> float:
        """Seconds this worker process has spent inside the model's step (roilqr_dist.rollouts.SIMULATOR)."""
        return SIMULATOR.seconds

    def set_view(self, spec: Mapping[str, Any] | None) -> int:
        """Roll out the sub-problem ``spec`` (a :class:`~roilqr_dist.horizon.HorizonSpec` dict) from now on.

        A receding-horizon replan sends its start state and time; the model is
        built once, the view is cheap.  The model is rebuilt only when the
        spec's estimated fields change (an adaptive controller's replans).
        Returns the new horizon.
        """
        view = _spec(spec)
        fields = None if view is None else view.fields
        if fields != self._fields:
            self._base, self._fields = horizon.base_problem(self._run_config, fields), fields
        self.problem = horizon.view(self._base, view)
        self._last_candidates = None
        return self.problem.horizon

    def forward(self, controls: np.ndarray) -> np.ndarray:
        """States [T+1, n_x] under open-loop ``controls`` [T, n_u].

        The pool sends the accepted line-search candidate's controls to the
        worker that simulated it, which answers from its cache.
        """
        controls = np.asarray(controls, dtype=float)
        cached = reuse_candidate(self._last_candidates, controls)
        return forward(self.problem, controls) if cached is None else cached

    def perturb(self, nominal: Nominal, spec: PerturbSpec, blocks: Sequence[int | Block]) -> pa.RecordBatch:
        """Reduced snapshots of the antithetic rollouts at time steps t or blocks (t, first pair, end pair)."""
        return perturbation_rollouts(self.problem, nominal, spec, list(blocks))

    def candidates(
        self, nominal: Nominal, gains: Gains, step_sizes: np.ndarray, keep: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Closed-loop costs [E] and applied controls [E, T, n_u] for the line-search step sizes ``step_sizes``.

        ``keep``: the rows whose states :meth:`forward` may answer from (the pool's share of the whole line
        search's :func:`~roilqr_dist.closed_loop.kept_rows`; None: this share's own).
        """
        costs, controls, self._last_candidates = kept_line_search(
            self.problem, nominal, gains, step_sizes, self._last_candidates, keep
        )
        return costs, controls

    def gradient(self, nominal: Nominal, rows: Sequence[tuple[int, int]], stencil: certificate.Stencil) -> np.ndarray:
        """The tail sums of the certificate's difference rows (roilqr_dist.certificate.tail_sums)."""
        return certificate.tail_sums(self.problem, nominal.states, nominal.controls, rows, stencil)

    def evaluate(
        self, policy_arrays: Mapping[str, Any], noise: float, seed: int, episodes: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Closed- and open-loop costs of the noisy ``episodes`` (see roilqr_dist.policy.evaluate_episodes)."""
        return evaluate_episodes(self.problem, policy_arrays, noise, seed, list(episodes))


def _spec(data: Mapping[str, Any] | None) -> horizon.HorizonSpec | None:
    return None if data is None else horizon.HorizonSpec.from_dict(data)


# One CPU each; Ray neither restarts the actor nor retries its calls: the pool
# decides what to do with a dead worker.  The pool may override num_cpus with
# ``.options(num_cpus=...)``.
RolloutWorker = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(RolloutWorkerImpl)

__all__ = ["RolloutWorker", "RolloutWorkerImpl"]
