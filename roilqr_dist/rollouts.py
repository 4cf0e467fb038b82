"""The loop's open-loop rollouts (forward pass, perturbation rollouts), as pure functions of a problem.

The closed-loop rollout (line search, policies) is :mod:`.closed_loop`, on the
same step and row-wise kernels.  Every backend (in-process, Ray pool) calls
exactly these functions, on all of the work or on a chunk of it.  They are written so that a row's result does
not depend on which chunk or batch it travels in: the simulators are
elementwise over the batch, random draws are keyed by (seed, iteration, t),
and every projection onto the basis, lift and squared norm is computed row by
row in a fixed order (:mod:`.rowwise`).  That is what makes a run bit-identical for any number
of workers.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from .blas import single_threaded
from .errors import SimulationError
from .limits import Limits
from .problems.base import Problem

# Domain tags of the seed tree, so that the initial guess and the
# perturbations never share a random stream.
INIT_STREAM = 0
PERTURB_STREAM = 1
NOISE_STREAM = 2


class SimulatorClock:
    """Seconds this process has spent inside models' ``step``: every rollout steps through :func:`_step`.

    Process-wide, like the model it times: the solver's phase clock reads it to
    split each phase into the simulator's own time and the rest (in-process
    backends), and a pool worker reports its reading for the pool's statistics.
    """

    def __init__(self) -> None:
        self.seconds = 0.0
        self.calls = 0


SIMULATOR = SimulatorClock()

# The perturbation rollouts' simulator calls hold at most this many state entries a side (16 MB), or
# one row a thread.  Measured at 512²: 8 rows a call ran the perturbation phase in 0.56 s, 128 rows
# (256 MB a side, fresh pages every call, out of every cache) in 1.26 s (medians of 9).
MAX_BATCH_ENTRIES = 1 << 21


def pairs_per_call(n_x: int, threads: int | None = None) -> int:
    """Antithetic pairs per simulator call of the perturbation rollouts: 2 rows each (see MAX_BATCH_ENTRIES).

    ``threads``: the simulator's thread count (None: this process's, which imports numba).
    """
    if threads is None:
        from .problems.kernels import get_num_threads  # numba: imported where rollouts run

        threads = get_num_threads()
    return max(1, MAX_BATCH_ENTRIES // (2 * n_x), -(-threads // 2))


@dataclass(frozen=True)
class Nominal:
    """The current iterate: what every rollout of an iteration is taken around."""

    states: np.ndarray  # [T+1, n_x]
    controls: np.ndarray  # [T, n_u]
    Phi: np.ndarray | None  # [n_x, p] orthonormal basis (its columns the modes), None for the identity basis
    limits: Limits | None = None  # actuator limits every closed-loop control is clamped to (None: unbounded)

    @property
    def p(self) -> int:
        return self.states.shape[1] if self.Phi is None else self.Phi.shape[1]

    @single_threaded  # a product over n_x: its rounding depends on the BLAS thread count
    def project(self, x: np.ndarray) -> np.ndarray:
        """alpha = Phi^T x for rows x [B, n_x]."""
        return x.copy() if self.Phi is None else x @ self.Phi


@dataclass(frozen=True)
class PerturbSpec:
    seed: int
    iteration: int
    n_pairs: int
    sigma: float


@dataclass(frozen=True)
class Gains:
    """The control update du_t = eps k_t + K_t Phi^T (x_t - xbar_t) of one backward pass.

    Named in words (``feedforward`` = k, ``feedback`` = K) because ``K`` is also
    the problems' substep count; ``policy.npz`` keeps the paper's ``k``/``K`` keys.
    """

    feedforward: np.ndarray  # [T, n_u] k_t
    feedback: np.ndarray  # [T, n_u, p] K_t, acting on the projected deviation Phi^T (x - xbar)


def snapshot_schema(p: int, n_u: int) -> pa.Schema:
    """Reduced snapshots of one iteration: one row per (t, antithetic pair).

    d_alpha and d_u are the perturbation applied at step t (the rollouts start
    at xbar_t +/- Phi d_alpha under ubar_t +/- d_u); d_alpha_next is the central
    difference Phi^T (x+_{t+1} - x-_{t+1}) / 2, so that second-order terms cancel.
    """
    return pa.schema(
        [
            pa.field("t", pa.int32(), nullable=False),
            pa.field("pair", pa.int32(), nullable=False),
            pa.field("d_alpha", pa.list_(pa.float64(), p), nullable=False),
            pa.field("d_u", pa.list_(pa.float64(), n_u), nullable=False),
            pa.field("d_alpha_next", pa.list_(pa.float64(), p), nullable=False),
        ],
        metadata={"p": str(p), "n_u": str(n_u), "format": "roilqr-snapshots/1"},
    )


def stream(seed: int, *key: int) -> np.random.Generator:
    """A random stream keyed by (seed, *key): independent of who draws it, and when."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))


def draw_perturbations(
    spec: PerturbSpec, t: int, p: int, n_u: int, pairs: range | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(d_alpha [n, p], d_u [n, n_u]) of step t; ``pairs`` takes a slice of the step's draws.

    The whole step's block is drawn and sliced, so pair j gets the same numbers
    whichever block it travels in.
    """
    rng = stream(spec.seed, PERTURB_STREAM, spec.iteration, t)
    draws = rng.standard_normal((spec.n_pairs, p + n_u)) * spec.sigma
    if pairs is not None:
        draws = draws[pairs.start : pairs.stop]
    return draws[:, :p], draws[:, p:]


def _checked(problem: Problem, states: np.ndarray, what: str, expected_rows: int, finite: bool = True) -> np.ndarray:
    """``states`` if their shape is right and (``finite``) all entries are finite, else a SimulationError naming it.

    ``finite = False`` leaves the entries to a caller that checks a reduction of them (a NaN or inf entry
    makes every sum over it NaN or inf) and calls again with ``finite = True`` where that is not finite.
    """
    if states.shape != (expected_rows, problem.n_x):
        raise SimulationError(
            f"{problem.name}: step returned shape {states.shape} during {what}, expected {(expected_rows, problem.n_x)}"
        )
    if finite and not _rowwise().finite_rows(states).all():
        raise SimulationError(f"{problem.name}: non-finite state (NaN or inf) during {what}")
    return states


def _step(problem: Problem, states: np.ndarray, controls: np.ndarray, what: str) -> np.ndarray:
    started = time.perf_counter()
    try:
        with np.errstate(all="ignore"):  # non-finite results are reported by _checked, by name
            out = np.asarray(problem.step(states, controls), dtype=float)
    except SimulationError:
        raise
    except Exception as exc:  # a user's model raised: name it and the step
        raise SimulationError(f"{problem.name}: step raised {type(exc).__name__}: {exc} during {what}") from exc
    finally:
        SIMULATOR.seconds += time.perf_counter() - started
        SIMULATOR.calls += 1
    return out


def forward(problem: Problem, controls: np.ndarray) -> np.ndarray:
    """Open-loop trajectory [T+1, n_x] from x0 under ``controls`` [T, n_u]."""
    states = np.empty((controls.shape[0] + 1, problem.n_x))
    states[0] = problem.x0
    for t in range(controls.shape[0]):
        nxt = _step(problem, states[t : t + 1], controls[t : t + 1], f"the forward pass at t = {t}")
        states[t + 1] = _checked(problem, nxt, f"the forward pass at t = {t}", 1)[0]
    return states


Block = tuple[int, int, int]  # (t, first pair, end pair): a slice of the antithetic pairs of step t


def _blocks(time_steps: Sequence[int | Block], n_pairs: int) -> list[Block]:
    return [(int(s), 0, n_pairs) if np.ndim(s) == 0 else (int(s[0]), int(s[1]), int(s[2])) for s in time_steps]


def perturbation_rollouts(
    problem: Problem, nominal: Nominal, spec: PerturbSpec, time_steps: Sequence[int | Block]
) -> pa.RecordBatch:
    """One-step antithetic rollouts, returned as reduced snapshots.

    ``time_steps`` lists time steps t (all pairs of t) or blocks (t, first, end) (pairs
    first..end-1 of t), so a phase can be cut below a time step.  Lift and
    projection are batch-invariant (:func:`project_rows`), so a row's snapshot
    is the same in any block, on any worker.

    These are the one place controls are not clamped to actuator limits:
    ubar_t +/- d_u (d_u ~ N(0, sigma^2)) steps outside the box by a few sigma
    when ubar_t sits on a limit, because the central difference needs both
    sides.  A model used with limits must accept such controls.
    """
    p, n_u = nominal.p, problem.n_u
    per_call = pairs_per_call(problem.n_x)
    t_col, pair_col, da_col, du_col, dy_col = [], [], [], [], []
    blocks = [  # each at most per_call pairs
        (t, s, min(s + per_call, e)) for t, f, e in _blocks(time_steps, spec.n_pairs) for s in range(f, e, per_call)
    ]
    start = 0
    while start < len(blocks):
        group, rows = [], 0
        while start < len(blocks) and (not group or rows + blocks[start][2] - blocks[start][1] <= per_call):
            group.append(blocks[start])
            rows += blocks[start][2] - blocks[start][1]
            start += 1
        x_in = np.empty((2, rows, problem.n_x))
        u_in = np.empty((2, rows, n_u))
        row = 0
        for t, first, end in group:
            d_alpha, d_u = draw_perturbations(spec, t, p, n_u, range(first, end))
            sl = slice(row, row + end - first)
            if nominal.Phi is None:
                np.add(nominal.states[t], d_alpha, out=x_in[0, sl])
                np.subtract(nominal.states[t], d_alpha, out=x_in[1, sl])
            np.add(nominal.controls[t], d_u, out=u_in[0, sl])
            np.subtract(nominal.controls[t], d_u, out=u_in[1, sl])
            t_col.append(np.full(end - first, t, dtype=np.int32))
            pair_col.append(np.arange(first, end, dtype=np.int32))
            da_col.append(d_alpha)
            du_col.append(d_u)
            row += end - first
        if nominal.Phi is not None:  # xbar_t +/- Phi d_alpha, the group in one pass (the bits of lift, then add)
            rows_t = np.concatenate(t_col[-len(group) :])
            d_alpha = np.concatenate(da_col[-len(group) :])
            _rowwise().antithetic_states(nominal.Phi, nominal.states, rows_t, d_alpha, x_in[0], x_in[1])
        what = f"perturbation rollouts at t = {group[0][0]}..{group[-1][0]}"
        out = _step(problem, x_in.reshape(2 * rows, -1), u_in.reshape(2 * rows, n_u), what)
        out = _checked(problem, out, what, 2 * rows, finite=False).reshape(2, rows, problem.n_x)
        if nominal.Phi is None:
            dy = (out[0] - out[1]) * 0.5
        else:  # Phi^T (x+ - x-) / 2 in one pass (the bits of project_rows of the half difference)
            dy = _rowwise().project_half_difference(nominal.Phi, out[0], out[1])
        if not np.isfinite(dy).all():  # a NaN or inf state makes its projection one; else an overflow: read it all
            _checked(problem, out.reshape(2 * rows, -1), what, 2 * rows)
        dy_col.append(dy)
    return snapshots_to_arrow(p, n_u, t_col, pair_col, da_col, du_col, dy_col)


def snapshots_to_arrow(p, n_u, t_col, pair_col, da_col, du_col, dy_col) -> pa.RecordBatch:
    def fixed(blocks, width):
        flat = np.concatenate([b.reshape(-1) for b in blocks]) if blocks else np.empty(0)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float64()), width)

    def ints(blocks):
        return pa.array(np.concatenate(blocks) if blocks else np.empty(0, np.int32), pa.int32())

    schema = snapshot_schema(p, n_u)
    arrays = [ints(t_col), ints(pair_col), fixed(da_col, p), fixed(du_col, n_u), fixed(dy_col, p)]
    return pa.RecordBatch.from_arrays(arrays, schema=schema)


def _rowwise():
    from . import rowwise  # compiled (numba): imported where rollouts run, not by a driver on a pool

    return rowwise


def project_rows(Phi: np.ndarray | None, x: np.ndarray, x_bar: np.ndarray | None = None) -> np.ndarray:
    """alpha = Phi^T x, or Phi^T (x - x_bar) for one row x_bar [n_x], for rows x [B, n_x]: the same bits for
    a row whatever B and wherever it runs (with ``x_bar``, those of projecting x - x_bar, without forming it).

    Neither BLAS (its order follows its thread count: the driver runs it
    multi-threaded, a Ray worker with one thread) nor ``np.einsum`` (its order
    followed the batch's shape): :func:`roilqr_dist.rowwise.project` fixes the order.
    """
    if Phi is None:
        return x.copy() if x_bar is None else x - x_bar
    return _rowwise().project(Phi, x) if x_bar is None else _rowwise().project_deviation(Phi, x, x_bar)


def open_loop_many(problem: Problem, controls: np.ndarray) -> np.ndarray:
    """Open-loop trajectories [B, T+1, n_x] for control sequences [B, T, n_u], as one batched rollout."""
    b, horizon, _ = controls.shape
    states = np.empty((b, horizon + 1, problem.n_x))
    states[:, 0] = problem.x0
    with np.errstate(all="ignore"):
        for t in range(horizon):
            states[:, t + 1] = _step(problem, states[:, t], controls[:, t], f"an open-loop rollout at t = {t}")
    return states
