"""The closed-loop rollout of the line search and of every saved policy: u_t = ubar_t + K_t Phi^T (x_t - xbar_t).

One owner for the feedback law and the loop around it: the line search
(:func:`closed_loop_candidates`, one row per step size), a policy's evaluation episodes
and replays, and the receding-horizon plant steps all run :func:`closed_loop`.
Rows never mix (the projections are row-wise in a fixed order, the
simulators elementwise over the batch), so a row's trajectory is the same in
any batch and on any worker.
"""

from __future__ import annotations

import numpy as np

from .cost import cost_of_distances
from .errors import SimulationError
from .limits import Limits
from .problems.base import Problem
from .rollouts import Gains, Nominal, _rowwise, _step, project_rows

__all__ = [
    "closed_loop",
    "closed_loop_candidates",
    "feedback_law",
    "kept_line_search",
    "kept_rows",
    "reuse_candidate",
    "states_buffer",
]


def feedback_law(
    u_open: np.ndarray,
    gain: np.ndarray | None,
    Phi: np.ndarray | None,
    x: np.ndarray,
    x_bar: np.ndarray,
    limits: Limits | None,
) -> np.ndarray:
    """The one feedback law: u = u_open + K_t Phi^T (x - x_bar_t) for rows x [B, n_x], clamped to ``limits``.

    ``gain`` K_t [n_u, p] (None: the open loop u_open); ``Phi`` [n_x, p]
    (None: the identity basis).  Row by row, so a row's control does not depend
    on the batch it is in.  The line search, a saved policy's :meth:`control`
    and its evaluation episodes all apply it.
    """
    u = u_open
    if gain is not None:
        alpha = project_rows(Phi, x, x_bar)
        u = u + np.stack([gain @ alpha[i] for i in range(x.shape[0])])
    return u if limits is None else limits.clip(u)


def closed_loop(
    problem: Problem,
    nominal: Nominal,
    feedback: np.ndarray | None,
    offsets: np.ndarray,
    noise: np.ndarray | None = None,
    what: str = "a closed-loop rollout",
    out: np.ndarray | None = None,
    keep: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The one closed-loop rollout: u_t = ubar_t + offsets[:, t] + K_t Phi^T (x_t - xbar_t), for a batch of E rows.

    The line search passes offsets eps_e k_t (one row per step size); a saved
    policy passes zero offsets, and ``feedback = None`` replays the open-loop
    ubar.  ``noise`` [E, T, n_x] is added to the state after each step (process
    noise of an evaluation).  Under actuator limits (``nominal.limits``) every
    u_t is clamped to the box before it is applied, so no rollout of this
    function, line search or replay, leaves it.  A row whose simulation blows up stops (its cost
    is +inf) while the others go on.  Projections are row by row, so a row's
    trajectory is the same in any batch and on any worker.

    Returns costs [E], applied controls [E, T, n_u] and states [E, T+1, n_x] (only of the rows ``keep``,
    in that order, when it is given), written into ``out`` when it is given (see :func:`states_buffer`).
    """
    e, horizon = offsets.shape[0], nominal.controls.shape[0]
    x = np.repeat(np.asarray(problem.x0, dtype=float)[None, :], e, axis=0)
    kept = e if keep is None else len(keep)
    states = np.empty((kept, horizon + 1, problem.n_x)) if out is None else out
    controls = np.empty((e, horizon, problem.n_u))
    squared = np.empty((e, horizon + 1))  # |x_t - g|^2 of each row, the states kept copied in the same pass
    slots = _slots(states, keep, e, (kept, horizon + 1, problem.n_x))
    squared[:, 0] = _costed(x, problem.goal, states, keep, slots, 0)
    alive = np.ones(e, dtype=bool)
    with np.errstate(all="ignore"):
        for t in range(horizon):
            gain = None if feedback is None else feedback[t]
            u = feedback_law(
                nominal.controls[t] + offsets[:, t], gain, nominal.Phi, x, nominal.states[t], nominal.limits
            )
            controls[:, t] = u
            x = _step(problem, x, u, f"{what} at t = {t}")
            if x.shape != (e, problem.n_x):
                raise SimulationError(
                    f"{problem.name}: step returned shape {x.shape} during {what} at t = {t}, expected "
                    f"{(e, problem.n_x)}"
                )
            if noise is not None:
                x = x + noise[:, t]
            squared[:, t + 1] = _costed(x, problem.goal, states, keep, slots, t + 1)
            alive &= _finite_rows(x, squared[:, t + 1]) & np.all(np.isfinite(u), axis=1)
            if not alive.all():
                x = np.where(alive[:, None], x, problem.x0)  # a dead row stops; keep the others finite
                squared[:, t + 1] = _costed(x, problem.goal, states, keep, slots, t + 1)
    costs = cost_of_distances(problem.cost, squared, controls)  # the bits of trajectory_cost(states)
    costs[~alive] = np.inf
    return costs, controls, states


def _slots(states: np.ndarray, keep: np.ndarray | None, rows: int, shape: tuple) -> np.ndarray | None:
    """Where each of ``rows`` rows goes among the kept ``states``: its place in ``keep`` (None: all), or -1; None
    where :func:`_costed` must copy apart (a caller's array not C-ordered float64 of ``shape``, a row kept twice)."""
    if not (states.shape == shape and states.dtype == np.float64 and states.flags.c_contiguous):
        return None
    slots = np.full(rows, -1, dtype=np.int64)
    slots[np.arange(rows) if keep is None else np.asarray(keep, dtype=np.int64)] = np.arange(shape[0])
    return slots if np.count_nonzero(slots >= 0) == shape[0] else None


def _costed(x: np.ndarray, goal: np.ndarray, states: np.ndarray, keep, slots, t: int) -> np.ndarray:
    """|x_i - g|^2 of each row, the rows ``keep`` (None: all) written to ``states[:, t]``: in the same pass where
    ``slots`` are given (:func:`_slots`), else copied apart."""
    if slots is None:
        states[:, t] = x if keep is None else x[keep]
        return _rowwise().squared_distances(x, goal)
    return _rowwise().squared_distances(x, goal, states, slots, t)


def _finite_rows(x: np.ndarray, squared: np.ndarray) -> np.ndarray:
    """Whether each row of x is all finite, from its |x - g|^2 where that is finite (then so is every entry:
    a NaN or inf entry makes the sum NaN or inf); only rows whose sum is not finite (overflow) are read again."""
    finite = np.isfinite(squared)
    if not finite.all():
        suspect = np.flatnonzero(~finite)
        finite[suspect] = _rowwise().finite_rows(x[suspect])
    return finite


def closed_loop_candidates(
    problem: Problem,
    nominal: Nominal,
    gains: Gains,
    step_sizes: np.ndarray,
    return_states: bool = False,
    out: np.ndarray | None = None,
    keep: np.ndarray | None = None,
):
    """The line search: :func:`closed_loop` with offsets eps k_t, one row per step size eps.

    Returns costs [E] (+inf where the simulation blew up) and the controls
    actually applied [E, T, n_u] (and the states [E, T+1, n_x] if asked, in ``out`` if given).
    """
    step_sizes = np.asarray(step_sizes, dtype=float)
    offsets = step_sizes[:, None, None] * gains.feedforward[None, :, :]
    costs, controls, states = closed_loop(
        problem, nominal, gains.feedback, offsets, what="the line search", out=out, keep=keep
    )
    return (costs, controls, states) if return_states else (costs, controls)


Candidates = tuple[np.ndarray, np.ndarray]  # applied controls [K, T, n_u] and states [K, T+1, n_x] of the kept rows

#: A line search keeps every candidate's states up to this many bytes (64 MiB), else :data:`KEPT_NEAREST` of them.
KEEP_ALL_BYTES = 1 << 26
KEPT_NEAREST = 4


def kept_rows(step_sizes: np.ndarray, horizon: int, n_x: int) -> np.ndarray:
    """Which candidates of a line search keep their states, so that the accepted one costs no simulation.

    All of them while that is at most :data:`KEEP_ALL_BYTES`; beyond, the :data:`KEPT_NEAREST` step sizes
    nearest eps = 1 (in log scale, the earlier first on a tie), where the accepted step nearly always is.
    An accepted candidate that was not kept is simulated again, T one-step simulations of one row, with
    the same bits.  At 512² all 13 candidates' states were 286 MB a line search, whose first touch took
    0.75 s on this project's test VM.  The rule depends on the step sizes and shapes only, so a pool
    passes it to its workers and the counts do not depend on the split.
    """
    step_sizes = np.asarray(step_sizes, dtype=float)
    count = kept_count(step_sizes.size, horizon, n_x)
    if count == step_sizes.size:
        return np.arange(count)
    return np.sort(np.argsort(np.abs(np.log(step_sizes)), kind="stable")[:count])


def kept_count(rows: int, horizon: int, n_x: int) -> int:
    """How many of a line search's ``rows`` candidates keep their states (:func:`kept_rows`)."""
    return rows if rows * (horizon + 1) * n_x * 8 <= KEEP_ALL_BYTES else min(rows, KEPT_NEAREST)


def states_buffer(last: Candidates | None, rows: int, horizon: int, n_x: int) -> np.ndarray | None:
    """The last line search's states array, to be written over by the next one if its shape fits, else None.

    A backend keeps its kept candidates' states until the next line search (for
    :func:`reuse_candidate`); writing the next ones into the same array spares
    fresh pages: with all 13 step sizes kept, 286 MB a line search at 512² (T = 10),
    whose first touch cost as much again as the copy (median 0.9 against 0.45 s a
    line search, measured here).  Only the backend that owns ``last`` may pass it.
    """
    if last is None or last[1].shape != (rows, horizon + 1, n_x):
        return None
    return last[1]


def kept_line_search(
    problem: Problem,
    nominal: Nominal,
    gains: Gains,
    step_sizes: np.ndarray,
    last: Candidates | None,
    keep: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, Candidates]:
    """A backend's line search: costs [E], applied controls [E, T, n_u], and the candidates to keep for
    :func:`reuse_candidate`, their states written over ``last``'s where the shape fits (:func:`states_buffer`).

    ``keep``: the rows whose states to keep (None: :func:`kept_rows` of these step sizes; a pool passes
    each worker its share of the whole line search's).
    """
    step_sizes = np.asarray(step_sizes, dtype=float)
    if keep is None:
        keep = kept_rows(step_sizes, problem.horizon, problem.n_x)
    keep = np.asarray(keep, dtype=int)
    out = states_buffer(last, keep.size, problem.horizon, problem.n_x)
    every = keep.size == step_sizes.size  # keep is sorted and unique: all rows, in order (no copy of x[keep])
    costs, controls, states = closed_loop_candidates(
        problem, nominal, gains, step_sizes, return_states=True, out=out, keep=None if every else keep
    )
    return costs, controls, (controls[keep], states)


def reuse_candidate(last: Candidates | None, controls: np.ndarray) -> np.ndarray | None:
    """States [T+1, n_x] of a line-search candidate simulated under exactly ``controls``, else None.

    ``last`` is (applied controls [E, T, n_u], states [E, T+1, n_x]) of the
    last closed_loop_candidates call.  The simulators are batch-invariant, so those
    states are bit-identical to a fresh forward pass: the accepted candidate
    need not be simulated twice.  A copy: the states array is written over by the next line search.
    """
    if last is None:
        return None
    applied, states = last
    for i in range(applied.shape[0]):
        if np.array_equal(applied[i], controls) and np.all(np.isfinite(states[i])):
            return states[i].copy()
    return None
