"""Basis adaptation: when the reduced model stops predicting the true cost, enlarge the snapshot set.

Why: the POD basis of one trajectory spans at most T + 2 directions (T + 1
states and the goal).  On chaotic dynamics (Kuramoto-Sivashinsky) the true
dynamics leave that subspace, the reduced Riccati pass then predicts decreases
the simulator does not deliver, and the loop stops well above the optimum
while reporting convergence.  These pure functions measure that
(:func:`trust_ratio`, :func:`holdout_residual`) and respond within the
reduced-order method (:func:`adapt`), in the order the measurements in
docs/method.md ("Basis adaptation") chose:

1. remember the trajectory the untrusted model was linearised around, so the
   next basis is the POD of the current and the remembered trajectories (the
   directions the iterates moved along, like a quasi-Newton memory);
2. when no step is admissible with nothing new to remember, keep every POD
   mode of that snapshot set (grow p to its rank);
3. as a last resort, the identity basis (full order) for one iteration.

A trusted iteration (or one whose model predicted almost nothing) shrinks
back to the energy cut-off and the reduced basis; the remembered trajectories
stay (forgetting them when trusted ended above the 0.1 % bound on KS).
Whatever the model says, only the full-order certificate of
:mod:`roilqr_dist.certificate` lets the loop stop as ``converged``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .ram import full_order_fits, remembered_that_fit
from .riccati import BackwardResult

# Levels of the escalation ladder.
POD, ALL_MODES, FULL_ORDER = 0, 1, 2
LEVEL_NAMES = ("pod", "all modes", "full order")
# A model that predicts less than this many tol of relative decrease at eps = 1
# is "small": not contradicted (at an optimum both are noise), nor trusted.
PREDICTED_FLOOR = 10.0


@dataclass(frozen=True)
class BasisState:
    """What the next iteration's basis is built from (carried between iterations)."""

    memory: tuple[np.ndarray, ...] = ()  # remembered trajectories [T+1, n_x], oldest first
    level: int = POD

    def snapshots(
        self, states: np.ndarray, goal: np.ndarray | None, buffer: SnapshotBuffer | None = None
    ) -> np.ndarray:
        """Snapshot matrix [n_x, m]: the nominal trajectory, the goal (if given) and the memory.

        Its columns are contiguous (the transpose of the rows stacked), the layout ``np.hstack``
        of the transposes gives, so BLAS sees the same operands: ``buffer`` keeps its memory.
        """
        fixed = ([goal] if goal is not None else []) + list(self.memory)
        return (buffer or SnapshotBuffer()).fill(states, fixed).T

    def within(self, memory: int) -> BasisState:
        """This state with at most ``memory`` remembered trajectories, the newest, as :func:`remember` keeps them."""
        return self if len(self.memory) <= memory else BasisState(self.memory[len(self.memory) - memory :], self.level)


class SnapshotBuffer:
    """The snapshot matrix's memory, kept from one iteration to the next of a solve.

    Why: with two remembered trajectories the matrix is 71 MB at 512², above what
    the allocator reuses, and memory a process touches for the first time is slow
    (docs/performance.md, *Fresh pages*): np.hstack took about 40 ms a call in a 512² solve (cProfile).
    The goal and the remembered trajectories rarely change, so their rows are written
    again only when another array takes their place (by identity: a remembered
    trajectory is a copy no one writes to, see :func:`roilqr_dist.closed_loop.reuse_candidate`):
    an iteration copies its own trajectory, a third of the matrix with two remembered.
    """

    def __init__(self) -> None:
        self._rows = np.empty((0, 0))
        self._held: list[tuple[int, np.ndarray]] = []  # (first row, array) of the fixed blocks written

    def rows(self, m: int, n: int, spare: int = 0) -> np.ndarray:
        """A C-ordered [m, n] array to write over (grown, never shrunk, as the memory grows).

        A new one holds ``spare`` rows more: pages no one writes are never faulted in, and a growth
        copies every block again into fresh pages (73 and 42 ms of a 512² solve with two remembered).
        """
        if self._rows.shape[1] != n or self._rows.shape[0] < m:
            self._rows, self._held = np.empty((0, 0)), []  # let the old one go before the new one is touched
            self._rows = np.empty((m + spare, n))
        return self._rows[:m]

    def fill(self, first: np.ndarray, fixed: list[np.ndarray]) -> np.ndarray:
        """[m, n]: the rows of ``first`` [k, n], then each of ``fixed`` ([n] or [k_i, n]) in order."""
        blocks = [np.atleast_2d(b) for b in fixed]
        # room for two trajectories more: one allocation in a solve that remembers at most two (the 512² profile's)
        out = self.rows(first.shape[0] + sum(b.shape[0] for b in blocks), first.shape[1], 2 * first.shape[0])
        out[: first.shape[0]] = first
        held, at = dict((offset, id(a)) for offset, a in self._held), first.shape[0]
        kept = []
        for array, block in zip(fixed, blocks, strict=True):
            if held.get(at) != id(array):
                out[at : at + block.shape[0]] = block
            kept.append((at, array))
            at += block.shape[0]
        self._held = kept  # holding the arrays keeps their ids from being reused by others
        return out


def unit_step_index(step_sizes: np.ndarray) -> int:
    """The candidate closest to the Newton step eps = 1 (in log scale)."""
    return int(np.argmin(np.abs(np.log(np.asarray(step_sizes, dtype=float)))))


def trust_ratio(
    cost: float, candidate_costs: np.ndarray, step_sizes: np.ndarray, backward: BackwardResult
) -> tuple[float, float]:
    """(actual / predicted decrease, predicted relative decrease) at the step closest to eps = 1.

    The line search simulated every step size already, so this costs nothing.
    eps = 1 because the quadratic model's prediction eps |lin| - eps^2 quad
    vanishes at eps = 2 and is meaningless for the expanding steps.
    """
    i = unit_step_index(step_sizes)
    predicted = -float(backward.expected_decrease(step_sizes[i]))
    if not (predicted > 0.0 and np.isfinite(candidate_costs[i])):
        return float("nan"), max(predicted, 0.0) / cost if cost > 0 else 0.0
    return (cost - float(candidate_costs[i])) / predicted, predicted / cost


def is_trusted(ratio: float, threshold: float) -> bool:
    """Trusted: the model's predicted decrease came true (actual / predicted >= threshold)."""
    return bool(np.isfinite(ratio) and ratio >= threshold)


def is_small(predicted: float, tol: float) -> bool:
    """The model predicted almost nothing (below PREDICTED_FLOOR tol): neither trusted nor contradicted.

    Near an optimum prediction and outcome are both noise; such an iteration
    shrinks the basis back like a trusted one, and only the full-order
    certificate (:mod:`roilqr_dist.certificate`) may call the point optimal.
    """
    return bool(predicted <= PREDICTED_FLOOR * tol)


def remember(state: BasisState, trajectory: np.ndarray, max_memory: int) -> BasisState:
    """``state`` with ``trajectory`` [T+1, n_x] added to the memory (the oldest dropped beyond ``max_memory``)."""
    if max_memory <= 0 or any(m is trajectory or np.array_equal(m, trajectory) for m in state.memory):
        return state
    return BasisState((*state.memory, trajectory)[-max_memory:], state.level)


def adapt(
    state: BasisState, linearised_at: np.ndarray, accepted: bool, trusted: bool, max_memory: int, top: int = FULL_ORDER
) -> tuple[BasisState, bool]:
    """The next BasisState, and whether anything changed (False: the ladder is exhausted).

    ``linearised_at`` is the nominal trajectory this iteration's model was built around.  ``top`` is
    the highest rung allowed: ALL_MODES where a full-order iteration would not fit the memory budget
    (:func:`roilqr_dist.ram.full_order_fits`; at 512² its least squares alone want terabytes), so
    the ladder ends there, the loop settles and the certificate decides, instead of failing to allocate.
    """
    if trusted and accepted:
        return BasisState(state.memory, POD), state.level != POD
    if accepted:
        remembered = remember(state, linearised_at, max_memory)
        if remembered is not state:
            return remembered, True
    if state.level < top:
        return BasisState(state.memory, state.level + 1), True
    return state, False


@dataclass(frozen=True)
class Ladder:
    """What the adaptation may use in one solve, from the memory budget (:func:`ladder`)."""

    top: int  # the highest rung: FULL_ORDER, or ALL_MODES where a full-order iteration does not fit
    memory: int  # the most trajectories it may remember: the config's ``memory``, or fewer where they do not fit


def ladder(n_x: int, n_u: int, horizon: int, solver: Any) -> Ladder:
    """The rungs and the memory that fit the budget (:mod:`roilqr_dist.ram`); see :func:`adapt`."""
    top = FULL_ORDER if full_order_fits(n_x, n_u, horizon, solver) else ALL_MODES
    return Ladder(top, remembered_that_fit(n_x, n_u, horizon, solver))
