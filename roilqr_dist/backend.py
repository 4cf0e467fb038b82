"""Where rollouts run: the interface the loop talks to, and the in-process backend.

The solver never simulates anything itself.  It hands each iteration's nominal
trajectory and basis to a backend once (:meth:`RolloutBackend.set_nominal`),
then asks for the perturbation snapshots and the line-search candidates.  The
Ray pool in ``workers/`` implements the same interface, so the loop does not
know where rollouts ran.

Two methods have defaults built on :meth:`RolloutBackend.forward`, so a
third-party backend gets them, and the shipped backends override them with
something cheaper: :meth:`~RolloutBackend.accepted_states` (the accepted
line-search candidate's trajectory; a backend that kept the candidates' states
answers for 0 simulations) and :meth:`~RolloutBackend.gradient` (the
certificate's full-order gradient; the shipped backends roll only the tails
t..T of each central difference).  Each reports the simulations it spent, so
the solver's count is right for any backend.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import pyarrow as pa

from . import certificate
from .certificate import Gradient
from .closed_loop import kept_line_search, reuse_candidate
from .problems.base import Problem
from .rollouts import (
    SIMULATOR,
    Gains,
    Nominal,
    PerturbSpec,
    forward,
    perturbation_rollouts,
)


class RolloutBackend(ABC):
    """Forward pass, perturbation rollouts and line-search candidates of one problem."""

    @abstractmethod
    def forward(self, controls: np.ndarray) -> np.ndarray:
        """States [T+1, n_x] under open-loop ``controls`` [T, n_u] from x0."""

    @abstractmethod
    def set_nominal(self, nominal: Nominal) -> None:
        """Publish this iteration's nominal trajectory and basis (once per iteration)."""

    @abstractmethod
    def perturb(self, spec: PerturbSpec) -> pa.RecordBatch:
        """Antithetic one-step rollouts at every t, as reduced snapshots (see ``snapshot_schema``)."""

    @abstractmethod
    def candidates(self, gains: Gains, step_sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closed-loop costs [E] and applied controls [E, T, n_u] for each line-search step size."""

    def accepted_states(self, controls: np.ndarray) -> tuple[np.ndarray, int]:
        """States [T+1, n_x] of the line-search candidate applied as ``controls``, and the simulations spent.

        Default: a forward pass (T one-step simulations).
        """
        return self.forward(controls), int(controls.shape[0])

    def gradient(self, problem: Problem, nominal: Nominal, stencil: certificate.Stencil) -> Gradient:
        """dJ/dU at the nominal by finite differences (:mod:`roilqr_dist.certificate`).

        Default: T n_u whole forward passes (one-sided stencil).  ``nominal`` is
        the one last published with :meth:`set_nominal`.
        """
        return certificate.gradient_by_forward(problem, self.forward, nominal.states, nominal.controls, stencil)

    def workers_alive(self) -> int:
        return 1

    def phase_stats(self) -> dict[str, dict]:
        """Per phase of the current iteration, what a distributed backend measured (units, utilisation); {} here."""
        return {}

    def simulator_seconds(self) -> float | None:
        """Seconds this backend's processes have spent inside the model's step so far (None: not measured).

        A profile's denominator for the workers: the solver's own phase clock
        sees only the steps taken in its process (an in-process backend's).
        """
        return None

    def close(self) -> None:  # noqa: B027 - optional: most backends hold nothing
        """Release whatever the backend holds."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SerialBackend(RolloutBackend):
    """Runs every rollout in this process, all T * N * 2 perturbations as one batched call."""

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self._nominal: Nominal | None = None
        self._last_candidates: tuple[np.ndarray, np.ndarray] | None = None
        self._simulator_start = SIMULATOR.seconds

    def forward(self, controls: np.ndarray) -> np.ndarray:
        return forward(self.problem, controls)

    def simulator_seconds(self) -> float:
        return SIMULATOR.seconds - self._simulator_start

    def accepted_states(self, controls: np.ndarray) -> tuple[np.ndarray, int]:
        cached = reuse_candidate(self._last_candidates, controls)
        return (forward(self.problem, controls), int(controls.shape[0])) if cached is None else (cached, 0)

    def gradient(self, problem: Problem, nominal: Nominal, stencil: certificate.Stencil) -> Gradient:
        return certificate.gradient(self.problem, nominal.states, nominal.controls, stencil)

    def set_nominal(self, nominal: Nominal) -> None:
        self._nominal = nominal

    def perturb(self, spec: PerturbSpec) -> pa.RecordBatch:
        return perturbation_rollouts(self.problem, self._require(), spec, range(self.problem.horizon))

    def candidates(self, gains: Gains, step_sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        costs, controls, self._last_candidates = kept_line_search(
            self.problem, self._require(), gains, step_sizes, self._last_candidates
        )
        return costs, controls

    def _require(self) -> Nominal:
        if self._nominal is None:
            raise RuntimeError("set_nominal must be called before perturb or candidates")
        return self._nominal
