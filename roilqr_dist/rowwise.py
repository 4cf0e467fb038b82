"""The rollouts' row-wise linear algebra, compiled: alpha = Phi^T x, x = Phi alpha and |x|^2 for batches of rows.

Why not numpy: ``np.einsum`` (the previous implementation) picks its loop
order and buffering from the operands' shapes, so a row's bits changed with
the batch it travelled in (one mode and more than 8192 states: a lone row
summed differently from a row in a batch), which broke "the same bits for
any number of workers" on 3-D problems; and its reduction loops ran at a few
per cent of the machine (13 s to lift 64 rows of 262 144 states on 12 modes
here).  BLAS is fast but its summation order follows its thread count and
blocking, and the driver and a Ray worker run different thread counts.

Here the order is the definition: alpha[i, k] accumulates x[i, j] Phi[j, k]
over j = 0, 1, ..., n-1, and x[i, j] accumulates alpha[i, k] Phi[j, k] over
k = 0, ..., p-1, each from 0.0, with ``fastmath`` off (no reassociation, no
contraction into FMA).  Projections take rows in blocks of at most ``_ROWS``
(on at most four modes, two rows share each load of Phi; on more, the whole
block); a block's rows never mix, so a row's result is the same in any batch,
any block size or position and on any thread.  Threads split the blocks (``prange``,
blocks made small enough that every thread gets one) once a batch holds
PARALLEL_MIN_WORK multiply-adds, as the simulator kernels do
(:mod:`roilqr_dist.problems.kernels`, whose thread count this shares).  A lift's
sums run over modes, not states, so threads split its states instead: each
tile of Phi is read once a call for all the rows (a perturbation call at 512²
holds 4 rows, and per-block passes read the basis twice as often as the rows).

The perturbation rollouts' passes are fused (:func:`antithetic_states`,
:func:`project_half_difference`), and the costs' norms take the goal off on
the fly (:func:`squared_distances`): the same operations in the same order as
the unfused functions, so the same bits, in one pass over each row instead of
two or three.

Squared distances (the cost's |x_t - g|^2, the certificate's tail sums): the
2-D ``einsum("ij,ij->i")`` also summed a lone row of more than 8192 entries in
another order than the same row in a batch.  Here each row is summed on its
own into 8 lanes (entry j into lane j mod 8, each lane in order of j), then
the lanes pairwise in a fixed tree: a fixed order that still runs at vector
speed, and close to numpy's pairwise error.  A batch worth waking the threads
splits its rows between them (a row on one thread, summed as anywhere else): the
line search's 8-row batches at 512² were single-threaded memory passes.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .problems.kernels import get_num_threads

__all__ = [
    "antithetic_states",
    "finite_rows",
    "lift",
    "project",
    "project_deviation",
    "project_half_difference",
    "squared_distances",
    "warm",
]

PARALLEL_MIN_WORK = 1 << 20  # multiply-adds below which a batch stays on the calling thread
_ROWS = 4  # rows a block holds (on 5+ modes they share one pass over the basis; on 1-4, pairs do)
_TILE = 512  # states per tile of the lift (its transposed basis tile and sums stay in L1)


# ---------------------------------------------------------------- one block of rows [first, last)


@njit(cache=True, inline="always")
def _value(x, y, mode, r, j):
    """Entry j of row r as projected: x (mode 0), (x[r] - y[r]) * 0.5 (1), or x[r] - y[0] (2; y one row)."""
    if mode == 0:
        return x[r, j]
    if mode == 1:
        return (x[r, j] - y[r, j]) * 0.5
    return x[r, j] - y[0, j]


@njit(cache=True, inline="always")
def _mac(a, v, p0, p1, p2, p3):
    """The four sums a + v * p, each a multiply, then an add (no FMA): one step of each sum's order."""
    return a[0] + v * p0, a[1] + v * p1, a[2] + v * p2, a[3] + v * p3


@njit(cache=True)
def _project_2(x, y, mode, phi, out, first, rows, w):
    """out[first .. first+rows-1, :w] for 1-2 rows on w = 1-4 modes, its 8 sums in registers, each over j in order.

    The same operations in the same order as :func:`_project_block`'s loop, so the same bits.  Two
    rows, not four: 16 sums and their four basis entries outnumber AVX2's 16 registers, and the
    spilled loop, with :func:`_value`'s mode test in its body, ran at a third of memory speed (a
    4-pair half difference at 512² took 2.9 ms in a solve; this kernel, the mode tested once a call, 1.7 ms).
    A second row past ``rows`` and columns past w repeat the last one (read, never stored).
    """
    n = phi.shape[0]
    c1, c2, c3 = min(1, w - 1), min(2, w - 1), min(3, w - 1)
    r0, r1 = first, first + min(1, rows - 1)
    a = b = (0.0, 0.0, 0.0, 0.0)
    if mode == 0:
        for j in range(n):
            p0, p1, p2, p3 = phi[j, 0], phi[j, c1], phi[j, c2], phi[j, c3]
            a = _mac(a, x[r0, j], p0, p1, p2, p3)
            b = _mac(b, x[r1, j], p0, p1, p2, p3)
    elif mode == 1:
        for j in range(n):
            p0, p1, p2, p3 = phi[j, 0], phi[j, c1], phi[j, c2], phi[j, c3]
            a = _mac(a, (x[r0, j] - y[r0, j]) * 0.5, p0, p1, p2, p3)
            b = _mac(b, (x[r1, j] - y[r1, j]) * 0.5, p0, p1, p2, p3)
    else:
        for j in range(n):
            p0, p1, p2, p3 = phi[j, 0], phi[j, c1], phi[j, c2], phi[j, c3]
            g = y[0, j]
            a = _mac(a, x[r0, j] - g, p0, p1, p2, p3)
            b = _mac(b, x[r1, j] - g, p0, p1, p2, p3)
    for c in range(w):
        out[r0, c] = a[c]
    if rows == 2:
        for c in range(w):
            out[r1, c] = b[c]


@njit(cache=True)
def _project_block(x, y, mode, phi, out, first, last):
    """out[r] = Phi^T v[r] (v: :func:`_value`), each sum from 0.0 over j = 0, 1, ... in order.

    On 1-4 modes the block's rows go two at a time through :func:`_project_2`, its sums in registers
    (1.2-2.8x faster here at 262 144 states); more modes would need more passes over the rows, which
    cost more than the loop below saves (measured at 5-24 modes: ahead at 5 only), so other blocks keep their sums in
    memory, here.
    """
    n, p = phi.shape
    rows = last - first
    if 1 <= p <= 4:
        for f in range(first, last, 2):
            _project_2(x, y, mode, phi, out, f, min(2, last - f), p)
        return
    acc = np.zeros((rows, p))
    for j in range(n):
        for r in range(rows):
            v = _value(x, y, mode, first + r, j)
            for k in range(p):
                acc[r, k] = acc[r, k] + v * phi[j, k]
    out[first:last, :] = acc


@njit(cache=True)
def _lift_tiles(rows_t, base, alpha, phi, plus, minus, antithetic, first, last):
    """plus[r] = Phi alpha[r], or base[t_r] + Phi alpha[r] and minus[r] = base[t_r] - Phi alpha[r], every row r,
    on the states of tiles [first, last) of _TILE states.

    Each tile of Phi is transposed once for all the rows, so that a row's sums run over the tile's
    states as vectors (entry j still sums its modes k = 0, 1, ...) and the basis is read from memory
    once a call, however many rows: a split by states, not rows, so threads share no tile.
    """
    n, p = phi.shape
    pt, s = np.empty((p, _TILE)), np.empty(_TILE)
    for tile in range(first, last):
        j0 = tile * _TILE
        w = min(_TILE, n - j0)
        for k in range(p):
            for j in range(w):
                pt[k, j] = phi[j0 + j, k]
        for r in range(alpha.shape[0]):
            for j in range(w):
                s[j] = 0.0
            for k in range(p):
                a, row = alpha[r, k], pt[k]
                for j in range(w):
                    s[j] = s[j] + a * row[j]
            if antithetic:
                b, up, down = base[rows_t[r], j0 : j0 + w], plus[r, j0 : j0 + w], minus[r, j0 : j0 + w]
                for j in range(w):
                    up[j] = b[j] + s[j]
                    down[j] = b[j] - s[j]
            else:
                up = plus[r, j0 : j0 + w]
                for j in range(w):
                    up[j] = s[j]


# ---------------------------------------------------------------- batch drivers: serial, threaded


@njit(cache=True)
def _project_ser(x, y, mode, phi, out, size):
    for first in range(0, x.shape[0], size):
        _project_block(x, y, mode, phi, out, first, min(first + size, x.shape[0]))


@njit(cache=True, parallel=True)
def _project_par(x, y, mode, phi, out, size):
    for b in prange((x.shape[0] + size - 1) // size):
        _project_block(x, y, mode, phi, out, b * size, min(b * size + size, x.shape[0]))


@njit(cache=True, parallel=True)
def _lift_par(rows_t, base, alpha, phi, plus, minus, antithetic, chunks):
    tiles = (phi.shape[0] + _TILE - 1) // _TILE
    for c in prange(chunks):
        _lift_tiles(rows_t, base, alpha, phi, plus, minus, antithetic, c * tiles // chunks, (c + 1) * tiles // chunks)


def _lifted(rows_t, base, alpha, phi, plus, minus, antithetic) -> None:
    """The lift on the calling thread, or on every thread (a share of the tiles each) once worth waking them."""
    n, p = phi.shape
    threads, tiles = get_num_threads(), (n + _TILE - 1) // _TILE
    if alpha.shape[0] * n * max(p, 1) < PARALLEL_MIN_WORK or threads < 2 or tiles < 2:
        _lift_tiles(rows_t, base, alpha, phi, plus, minus, antithetic, 0, tiles)
    else:
        _lift_par(rows_t, base, alpha, phi, plus, minus, antithetic, min(threads, tiles))


def _plan(rows: int, n: int, p: int) -> tuple[bool, int]:
    """(threaded, rows per block): every thread gets a block once the batch is worth waking them."""
    threads = get_num_threads()
    if rows < 2 or rows * n * max(p, 1) < PARALLEL_MIN_WORK or threads < 2:
        return False, _ROWS
    return True, max(1, min(_ROWS, -(-rows // threads)))


def _c(a: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """A C-ordered read-only view of an input (float64 unless said).

    numba compiles a read-only array (a worker's basis and nominal, views into
    Ray's object store) as another type than a writable one: passing every input
    read-only keeps one machine code per kernel, which halves the compile time
    of an empty cache (about 25 s of CPU for both kinds here).
    """
    view = np.ascontiguousarray(a, dtype=dtype).view()
    view.flags.writeable = False
    return view


def _projected(x: np.ndarray, y: np.ndarray | None, mode: int, phi: np.ndarray) -> np.ndarray:
    x, phi = _c(x), _c(phi)
    out = np.empty((x.shape[0], phi.shape[1]))
    if x.shape[0]:
        threaded, size = _plan(x.shape[0], *phi.shape)
        (_project_par if threaded else _project_ser)(x, x if y is None else _c(y), mode, phi, out, size)
    return out


def project(phi: np.ndarray, x: np.ndarray) -> np.ndarray:
    """alpha = Phi^T x for rows x [B, n] and a basis Phi [n, p]: [B, p]."""
    return _projected(x, None, 0, phi)


def project_half_difference(phi: np.ndarray, plus: np.ndarray, minus: np.ndarray) -> np.ndarray:
    """Phi^T ((plus - minus) * 0.5) for rows [B, n]: the central difference's reduced response, [B, p]."""
    return _projected(plus, minus, 1, phi)


def project_deviation(phi: np.ndarray, x: np.ndarray, x_bar: np.ndarray) -> np.ndarray:
    """Phi^T (x - x_bar) for rows x [B, n] and one row x_bar [n], without forming x - x_bar: [B, p]."""
    return _projected(x, np.reshape(x_bar, (1, -1)), 2, phi)


@njit(cache=True)
def _finite_rows(x, out):
    for i in range(x.shape[0]):
        row, bad = x[i], 0
        for j in range(x.shape[1]):  # no early exit: an OR over the row, which vectorises
            bad = bad | (0 if row[j] - row[j] == 0.0 else 1)  # v - v is NaN for +-inf and NaN
        out[i] = bad == 0


def finite_rows(x: np.ndarray) -> np.ndarray:
    """Whether each row of x [B, n] is all finite: one pass, no temporary (np.isfinite makes one of B n)."""
    x = _c(x)
    out = np.empty(x.shape[0], dtype=np.bool_)
    _finite_rows(x, out)
    return out


def _unused() -> tuple[np.ndarray, np.ndarray]:
    """The unused arguments of a plain lift, typed as an antithetic call's (one machine code for both)."""
    return _c(np.zeros(0), np.int64), _c(np.zeros((1, 1)))


_NO_ROWS, _NO_BASE = _unused()


def lift(phi: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """x = Phi alpha for rows alpha [B, p] and a basis Phi [n, p]: [B, n]."""
    alpha, phi = _c(alpha), _c(phi)
    out = np.empty((alpha.shape[0], phi.shape[0]))
    if alpha.shape[0]:
        _lifted(_NO_ROWS, _NO_BASE, alpha, phi, out, out, False)
    return out


def antithetic_states(
    phi: np.ndarray, states: np.ndarray, rows_t: np.ndarray, alpha: np.ndarray, plus: np.ndarray, minus: np.ndarray
) -> None:
    """plus[r] = states[t_r] + Phi alpha[r] and minus[r] = states[t_r] - Phi alpha[r], into C-ordered [B, n]."""
    alpha, phi = _c(alpha), _c(phi)
    if alpha.shape[0]:
        _lifted(_c(rows_t, np.int64), _c(states), alpha, phi, plus, minus, True)


@njit(cache=True, inline="always")
def _squared_row(row, goal, dest, copy):
    """|row - goal|^2 in 8 lanes (entry j into lane j mod 8, each in order of j), then the lanes in a fixed tree;
    ``copy``: the row is also written into ``dest`` on the way (the same sums)."""
    n = row.shape[0]
    whole = n - n % 8
    a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = 0.0
    for j in range(0, whole, 8):
        if copy:
            dest[j : j + 8] = row[j : j + 8]
        e0, e1, e2, e3 = (
            row[j] - goal[j],
            row[j + 1] - goal[j + 1],
            row[j + 2] - goal[j + 2],
            row[j + 3] - goal[j + 3],
        )
        e4, e5, e6, e7 = (
            row[j + 4] - goal[j + 4],
            row[j + 5] - goal[j + 5],
            row[j + 6] - goal[j + 6],
            row[j + 7] - goal[j + 7],
        )
        a0 = a0 + e0 * e0
        a1 = a1 + e1 * e1
        a2 = a2 + e2 * e2
        a3 = a3 + e3 * e3
        a4 = a4 + e4 * e4
        a5 = a5 + e5 * e5
        a6 = a6 + e6 * e6
        a7 = a7 + e7 * e7
    for j in range(whole, n):
        if copy:
            dest[j] = row[j]
        e = row[j] - goal[j]
        a0 = a0 + e * e
    return ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7))


@njit(cache=True)
def _squared_distances(x, goal, out, into, slot, at):
    for i in range(x.shape[0]):
        out[i] = _squared_row(x[i], goal, into[max(slot[i], 0), at], slot[i] >= 0)


@njit(cache=True, parallel=True)
def _squared_par(x, goal, out, into, slot, at):
    for i in prange(x.shape[0]):  # a row on one thread, summed as on any other: the same bits
        out[i] = _squared_row(x[i], goal, into[max(slot[i], 0), at], slot[i] >= 0)


def squared_distances(
    x: np.ndarray, goal: np.ndarray | float = 0.0, into: np.ndarray | None = None, slots: np.ndarray | None = None,
    at: int = 0,
) -> np.ndarray:  # fmt: skip
    """|x_i - goal|^2 over the last axis of ``x`` [..., n] (``goal`` [n] or a scalar): shape [...].

    ``into`` [K, T, n] (C-ordered), for rows x [B, n]: row i is also copied to ``into[slots[i], at]`` (where
    slots[i] >= 0; ``slots`` None: row i to slot i) in the same pass, which the line search's states need anyway
    (at 512² a separate copy of its 4 kept rows read them again: 1.7 ms a step).
    """
    x = np.asarray(x, dtype=np.float64)
    flat = _c(x.reshape(-1, x.shape[-1]))
    g = _c(np.broadcast_to(np.asarray(goal, dtype=np.float64), (x.shape[-1],)))
    out = np.empty(flat.shape[0])
    if into is not None:  # numba checks no bounds: every write is checked here
        slots = _c(np.arange(flat.shape[0]) if slots is None else slots, np.int64)
        ok = into.ndim == 3 and into.dtype == np.float64 and into.flags.c_contiguous and into.flags.writeable
        if not (ok and into.shape[2] == flat.shape[1] and 0 <= at < into.shape[1] and slots.shape == out.shape):
            raise ValueError(f"into: a writable C-ordered float64 [K, > {at}, {flat.shape[1]}] array, slots [B]")
        if slots.size and not -1 <= slots.min() <= slots.max() < into.shape[0]:
            raise ValueError(f"slots must lie in -1 .. {into.shape[0] - 1}")
    if into is None or not (slots >= 0).any():  # a dummy row, never written
        into, slots, at = np.empty((1, 1, 1)), _c(np.full(flat.shape[0], -1), np.int64), 0
    if flat.shape[0]:
        threaded = flat.shape[0] > 1 and flat.size >= PARALLEL_MIN_WORK and get_num_threads() > 1
        (_squared_par if threaded else _squared_distances)(flat, g, out, into, slots, at)  # slots read-only: one code
    return out.reshape(x.shape[:-1])


def warm() -> None:
    """Compile (or load from numba's disk cache) every kernel here, serial and threaded.

    :func:`roilqr_dist.problems.prewarm` calls this (about 18 s of one core on
    an empty cache here, 0.4 s to load a full one).
    """
    global PARALLEL_MIN_WORK
    saved, PARALLEL_MIN_WORK = PARALLEL_MIN_WORK, 0
    try:
        for n in (3, _TILE + 1):  # one tile: a lift on the calling thread; more: over the threads
            phi, states = np.eye(n, 2), np.ones((2, n))
            for rows in (1, 2 * _ROWS):
                project(phi, np.ones((rows, n))), lift(phi, np.ones((rows, 2)))
                plus, minus = np.empty((rows, n)), np.empty((rows, n))
                antithetic_states(phi, states, np.zeros(rows, np.int64), np.ones((rows, 2)), plus, minus)
                project_half_difference(phi, plus, minus), project_deviation(phi, plus, states[0])
        for rows in (1, 2):  # one row: on the calling thread; two: over the threads
            squared_distances(np.ones((rows, 3)), np.zeros(3))
        finite_rows(np.ones((2, 3)))
    finally:
        PARALLEL_MIN_WORK = saved
