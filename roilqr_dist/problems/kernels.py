"""Compiled (numba) substep kernels of the built-in simulators: one fused pass over a row's data per substep.

Why compiled: numpy makes one memory pass per arithmetic operation (13-19 per
substep), so the numpy kernels run at a few per cent of a streaming copy.  Here
each row of a batch is advanced through all K substeps while its grid stays in
cache (where it fits: two grids of a 50 x 50 field are 40 KB), and each substep is one loop over the cells
(Cahn-Hilliard: two, since
its update is a Laplacian of the chemical potential).

Reproducibility: ``fastmath`` is off and every cell sees exactly the
floating-point operations, in the same order, of the numpy formulas the
problems keep as ``step_numpy`` (the oracle), so the results are bit-identical
to them (the tests require 1e-12 relative).  A row is computed by one thread
from its own data only, so its bits do not depend on the batch it travels in
or on the number of threads.

Threads: a batch of two or more rows with at least PARALLEL_MIN_WORK
cell-updates runs over rows with ``prange`` (numba's ``parallel=True``);
smaller ones stay on the calling thread, since waking the pool costs more
than they take (microseconds on an idle machine, milliseconds on a loaded
one).  The count: ``NUMBA_NUM_THREADS`` if set; else ``OMP_NUM_THREADS`` if
set, which Ray sets in every actor to the CPUs it reserved (its
``num_cpus``), so a worker uses one thread per reserved CPU; else
``os.cpu_count()`` (a serial run uses the whole machine).  A worker may also
call :func:`set_threads` with its ``num_cpus`` explicitly.

Compile cache: ``cache=True`` writes the machine code next to this file
(``__pycache__``) or, where that is not writable or ``NUMBA_CACHE_DIR`` is set,
under ``NUMBA_CACHE_DIR``; a process then loads instead of compiling.  The
deploy files pre-warm it (see deploy/Dockerfile).  Kernels compile lazily, on
a problem's first ``step``.
"""

from __future__ import annotations

import os

import numpy as np
from numba import config as _numba_config
from numba import get_num_threads, njit, prange
from numba import set_num_threads as _set_num_threads

__all__ = ["burgers", "phase_field", "set_threads", "threads"]

# Cell-updates (rows x cells x substeps) below which a batch runs on one thread (~1-2 ms of work).
PARALLEL_MIN_WORK = 1 << 22
# 2-D grids from this size run a substep as one flat loop over the grid (smaller ones line by line, which
# the flat loop's redone wrapped ends cost more than it saves: 10 % slower at N = 20-50).
FLAT_MIN_2D = 100


def _initial_threads() -> None:
    """OMP_NUM_THREADS (Ray's per-actor CPU count) caps the threads unless NUMBA_NUM_THREADS is given."""
    text = os.environ.get("OMP_NUM_THREADS", "")
    if "NUMBA_NUM_THREADS" not in os.environ and text.isdigit() and int(text) >= 1:
        set_threads(int(text))


def set_threads(n: int) -> int:
    """Use ``n`` threads (clipped to 1 .. NUMBA_NUM_THREADS) for batched steps in this process; returns the count
    set."""
    n = max(1, min(int(n), _numba_config.NUMBA_NUM_THREADS))
    _set_num_threads(n)
    return n


def threads() -> int:
    """Threads a batched step uses now."""
    return get_num_threads()


_initial_threads()


def _parallel(states: np.ndarray, substeps: int) -> bool:
    rows, cells = states.shape
    return rows > 1 and rows * cells * substeps >= PARALLEL_MIN_WORK and get_num_threads() > 1


# ---------------------------------------------------------------------------- Burgers


@njit(cache=True)
def _burgers_row(u0, c0, c1, substeps, adv, dif, a, b, out):
    """K substeps of one row in the padded [n + 2] scratch grids ``a``, ``b`` (U1, U2 at the ends)."""
    n = u0.shape[0]
    a[0] = c0
    b[0] = c0
    a[n + 1] = c1
    b[n + 1] = c1
    for i in range(n):
        a[i + 1] = u0[i]
    for _ in range(substeps):
        for i in range(1, n + 1):
            up, uh, un = a[i - 1], a[i], a[i + 1]
            # numpy: ((u_{i-1}^2 - u_{i+1}^2) adv) + ((((u_{i+1} + u_{i-1}) - u_i) - u_i) dif), then u_i + that
            b[i] = uh + ((up * up - un * un) * adv + (((un + up) - uh) - uh) * dif)
        a, b = b, a
    for i in range(n):
        out[i] = a[i + 1]


@njit(cache=True, parallel=True)
def _burgers_par(states, controls, substeps, adv, dif, out, chunks):
    rows, n = states.shape
    for c in prange(chunks):  # one chunk per thread, each with its own scratch; rows c, c + chunks, ...
        a, b = np.empty(n + 2), np.empty(n + 2)
        for r in range(c, rows, chunks):
            _burgers_row(states[r], controls[r, 0], controls[r, 1], substeps, adv, dif, a, b, out[r])


@njit(cache=True)
def _burgers_ser(states, controls, substeps, adv, dif, out, chunks):
    rows, n = states.shape
    a, b = np.empty(n + 2), np.empty(n + 2)
    for r in range(rows):
        _burgers_row(states[r], controls[r, 0], controls[r, 1], substeps, adv, dif, a, b, out[r])


def burgers(states: np.ndarray, controls: np.ndarray, substeps: int, adv: float, dif: float) -> np.ndarray:
    out = np.empty_like(states)
    kernel = _burgers_par if _parallel(states, substeps) else _burgers_ser
    kernel(states, controls, substeps, adv, dif, out, min(get_num_threads(), states.shape[0]))
    return out


# ---------------------------------------------------------------------------- phase field
#
# -mu = (((-4 phi) phi + (-2T)) phi + (-h)) + gamma lap(phi), the Laplacian summed left to right as
# (-2d phi) + phi_{i-1} + phi_{i+1} + phi_{j-1} + phi_{j+1} [+ phi_{k-1} + phi_{k+1}].  Grids are
# [N, N] or [N, N, N] views.  A loop indexes views of its neighbours with one index, which the compiler
# vectorises (computed offsets into one flat array ran 2-4x slower); a plane's interior lines run as
# one loop over its flat [N^2] view (:func:`_potential_plane`), short grids line by line.  3-D grids step
# in padded [N+2]^3 grids with a periodic ghost shell, a pass one loop over all N planes
# (:func:`_potential_padded`): 1.1-1.2x at 64^3, the same bits (the same neighbours, in order).  -2T, -h are
# picked per cell from the uint8 region mask (1: region A), which costs one byte per cell instead of
# sixteen.  Allen-Cahn: phi' = phi + (-mu) (M dt), one pass between two buffers.  Cahn-Hilliard:
# -mu into a work grid, then phi += lap(-mu) (-M dt), centre term -4 (-mu) (3-D: -6).


@njit(cache=True, inline="always")
def _neg_mu(p, lap, mask, ta, ha, tb, hb, gamma):
    t = ta if mask else tb
    h = ha if mask else hb
    return (((-4.0 * p) * p + t) * p + h) + lap * gamma


@njit(cache=True, inline="always")
def _cell(p, lap, mask, ta, ha, tb, hb, gamma, rate, mode):
    """mode 0: p + (-mu) rate (Allen-Cahn substep); mode 1: -mu."""
    v = _neg_mu(p, lap, mask, ta, ha, tb, hb, gamma)
    return p + v * rate if mode == 0 else v


@njit(cache=True, inline="always")
def _wrap(i, n):
    """The periodic neighbours i - 1 and i + 1 of index ``i`` in 0 .. n-1."""
    return i - 1 if i > 0 else n - 1, i + 1 if i < n - 1 else 0


@njit(cache=True, inline="always")
def _lap(p, xm, xp, ym, yp, km, kp, three):
    """The Laplacian in the oracle's order: 5-point, or 7-point (``three``) with the x-neighbours first."""
    if three:
        return ((((((-6.0 * p) + xm) + xp) + ym) + yp) + km) + kp
    return ((((-4.0 * p) + ym) + yp) + km) + kp


@njit(cache=True, inline="always")
def _potential_lines_2d(src, dst, mask, ta, ha, tb, hb, gamma, rate, mode, step):
    """Lines 0, step, 2 step, .. of an [N, N] grid (-mu pass), each over views of its neighbour lines."""
    n = src.shape[0]
    for i in range(0, n, step):
        lo, hi = _wrap(i, n)
        here, up, down, out, m = src[i], src[lo], src[hi], dst[i], mask[i]
        for j in range(1, n - 1):
            p = here[j]
            lap = ((((-4.0 * p) + up[j]) + down[j]) + here[j - 1]) + here[j + 1]
            out[j] = _cell(p, lap, m[j], ta, ha, tb, hb, gamma, rate, mode)
        for j in (0, n - 1):
            p = here[j]
            lap = ((((-4.0 * p) + up[j]) + down[j]) + here[j - 1 if j > 0 else n - 1]) + here[j + 1 if j < n - 1 else 0]
            out[j] = _cell(p, lap, m[j], ta, ha, tb, hb, gamma, rate, mode)


@njit(cache=True, inline="always")
def _laplacian_lines_2d(src, dst, rate, step):
    """dst += lap(src) rate on lines 0, step, 2 step, .. of an [N, N] grid."""
    n = src.shape[0]
    for i in range(0, n, step):
        lo, hi = _wrap(i, n)
        here, up, down, out = src[i], src[lo], src[hi], dst[i]
        for j in range(1, n - 1):
            out[j] = out[j] + (((((-4.0 * here[j]) + up[j]) + down[j]) + here[j - 1]) + here[j + 1]) * rate
        for j in (0, n - 1):
            lap = ((((-4.0 * here[j]) + up[j]) + down[j]) + here[j - 1 if j > 0 else n - 1]) + here[
                j + 1 if j < n - 1 else 0
            ]
            out[j] = out[j] + lap * rate


@njit(cache=True, inline="always")
def _plane_views(here, n):
    """Views of a flat [N^2] plane for its lines 1 .. N-2: the cells, and their neighbours at -N, +N, -1, +1."""
    nn = n * n
    return here[n : nn - n], here[: nn - 2 * n], here[2 * n :], here[n - 1 : nn - n - 1], here[n + 1 :]


@njit(cache=True)
def _potential_plane(here, out, m, n, ta, ha, tb, hb, gamma, rate, mode):
    """Lines 1 .. N-2 of a flat [N^2] grid (-mu pass) as one loop over views at +-1 and +-N; then their wrapped ends.

    One loop N^2 - 2N long instead of N - 2 loops N - 2 long: 1.1-1.2x faster at 512^2, the same bits
    (each wrapped end is computed twice, the second time with its wrapped neighbours).
    """
    nn = n * n
    c_, ym_, yp_, km_, kp_ = _plane_views(here, n)
    o_, m_ = out[n : nn - n], m[n : nn - n]
    for q in range(nn - 2 * n):
        lap = _lap(c_[q], c_[q], c_[q], ym_[q], yp_[q], km_[q], kp_[q], False)
        o_[q] = _cell(c_[q], lap, m_[q], ta, ha, tb, hb, gamma, rate, mode)
    for j in range(1, n - 1):
        for q, km, kp in ((j * n, j * n + n - 1, j * n + 1), (j * n + n - 1, j * n + n - 2, j * n)):
            lap = _lap(here[q], here[q], here[q], here[q - n], here[q + n], here[km], here[kp], False)
            out[q] = _cell(here[q], lap, m[q], ta, ha, tb, hb, gamma, rate, mode)


@njit(cache=True)
def _laplacian_plane(here, out, n, rate, saved):
    """out += lap(here) rate as :func:`_potential_plane`; the wrapped ends' values are ``saved`` [2N] first."""
    nn = n * n
    for j in range(1, n - 1):
        saved[2 * j], saved[2 * j + 1] = out[j * n], out[j * n + n - 1]
    c_, ym_, yp_, km_, kp_ = _plane_views(here, n)
    o_ = out[n : nn - n]
    for q in range(nn - 2 * n):
        o_[q] = o_[q] + _lap(c_[q], c_[q], c_[q], ym_[q], yp_[q], km_[q], kp_[q], False) * rate
    for j in range(1, n - 1):
        for s, q, km, kp in ((0, j * n, j * n + n - 1, j * n + 1), (1, j * n + n - 1, j * n + n - 2, j * n)):
            lap = _lap(here[q], here[q], here[q], here[q - n], here[q + n], here[km], here[kp], False)
            out[q] = saved[2 * j + s] + lap * rate


@njit(cache=True)
def _potential_2d(src, dst, mask, ta, ha, tb, hb, gamma, rate, mode):
    """dst = src + (-mu) rate (mode 0) or dst = -mu (mode 1) on an [N, N] grid; flat from N = FLAT_MIN_2D."""
    n = src.shape[0]
    if n < FLAT_MIN_2D:
        _potential_lines_2d(src, dst, mask, ta, ha, tb, hb, gamma, rate, mode, 1)
        return
    here = src.reshape(-1)
    _potential_plane(here, dst.reshape(-1), mask.reshape(-1), n, ta, ha, tb, hb, gamma, rate, mode)
    _potential_lines_2d(src, dst, mask, ta, ha, tb, hb, gamma, rate, mode, n - 1)  # lines 0 and N-1


@njit(cache=True)
def _laplacian_step_2d(src, dst, rate):
    """dst += lap(src) rate on an [N, N] grid (Cahn-Hilliard's update, src = -mu)."""
    n = src.shape[0]
    if n < FLAT_MIN_2D:
        _laplacian_lines_2d(src, dst, rate, 1)
        return
    here = src.reshape(-1)
    _laplacian_plane(here, dst.reshape(-1), n, rate, np.empty(2 * n))
    _laplacian_lines_2d(src, dst, rate, n - 1)


@njit(cache=True)
def _periodic_ghosts(a, n):
    """Fill the ghost shell of a padded [N+2]^3 grid with periodic images: line ends, then lines, then planes.

    So every ghost cell, edges and corners too, copies a real one: the shell cells the flat loops compute
    stay finite and bounded, and are written over here before anyone reads them.
    """
    for i in range(1, n + 1):
        for j in range(1, n + 1):
            a[i, j, 0] = a[i, j, n]
            a[i, j, n + 1] = a[i, j, 1]
        a[i, 0] = a[i, n]
        a[i, n + 1] = a[i, 1]
    a[0] = a[n]
    a[n + 1] = a[1]


@njit(cache=True, inline="always")
def _padded_views(f, p):
    """Views of a flat padded [P^3] grid over planes 1 .. P-2: the cells, and their neighbours at -+P^2, -+P, -+1."""
    pp = p * p
    lo, hi = pp, pp * (p - 1)
    return f[lo:hi], f[: hi - pp], f[lo + pp :], f[lo - p : hi - p], f[lo + p : hi + p], f[lo - 1 : hi - 1], f[lo + 1 :]


@njit(cache=True)
def _potential_padded(a, b, mask, ta, ha, tb, hb, gamma, rate, mode):
    """b = a + (-mu) rate (mode 0) or b = -mu (mode 1) over planes 1 .. N of padded [N+2]^3 grids, ghosts filled.

    One loop over the planes' P^2 cells, the shell's lines among them (6 % more cells at N = 64), all of it
    vectorised: the wrapped ends computed apart (6 % of the cells, scalar) cost more.
    """
    p = a.shape[0]
    c_, xm, xp, ym, yp, km, kp = _padded_views(a.reshape(-1), p)
    lo = p * p
    o_, m_ = b.reshape(-1)[lo:], mask.reshape(-1)[lo:]
    for q in range(lo * (p - 2)):
        lap = _lap(c_[q], xm[q], xp[q], ym[q], yp[q], km[q], kp[q], True)
        o_[q] = _cell(c_[q], lap, m_[q], ta, ha, tb, hb, gamma, rate, mode)


@njit(cache=True)
def _laplacian_padded(src, dst, rate):
    """dst += lap(src) rate over planes 1 .. N of padded [N+2]^3 grids, ``src``'s ghosts filled."""
    p = src.shape[0]
    (c_, xm, xp, ym, yp, km, kp), o_ = _padded_views(src.reshape(-1), p), dst.reshape(-1)[p * p :]
    for q in range(p * p * (p - 2)):
        o_[q] = o_[q] + _lap(c_[q], xm[q], xp[q], ym[q], yp[q], km[q], kp[q], True) * rate


@njit(cache=True)
def _phase_row_2d(phi0, c, mask, cahn_hilliard, substeps, gamma, rate, a, b, out):
    """K substeps of one row [N^2] in the scratch grids ``a``, ``b`` [N, N]; ``mask`` region A (uint8 [N, N]).

    ``c`` = (T_A, h_A, T_B, h_B).
    """
    ta, ha, tb, hb = -2.0 * c[0], -1.0 * c[1], -2.0 * c[2], -1.0 * c[3]
    a[...] = phi0.reshape(mask.shape)
    for _ in range(substeps):
        if cahn_hilliard:  # b = -mu, then a += lap(-mu) (-M dt)
            _potential_2d(a, b, mask, ta, ha, tb, hb, gamma, 0.0, 1)
            _laplacian_step_2d(b, a, rate)
        else:  # b = a + (-mu) (M dt), then swap
            _potential_2d(a, b, mask, ta, ha, tb, hb, gamma, rate, 0)
            a, b = b, a
    out[:] = a.reshape(-1)


@njit(cache=True)
def _phase_row_3d(phi0, c, mask, cahn_hilliard, substeps, gamma, rate, a, b, out):
    """As :func:`_phase_row_2d` for a row [N^3]; scratch grids and mask padded [N+2]^3 (:func:`_periodic_ghosts`)."""
    n = mask.shape[0] - 2
    ta, ha, tb, hb = -2.0 * c[0], -1.0 * c[1], -2.0 * c[2], -1.0 * c[3]
    a[1 : n + 1, 1 : n + 1, 1 : n + 1] = phi0.reshape((n, n, n))
    for _ in range(substeps):
        _periodic_ghosts(a, n)
        if cahn_hilliard:
            _potential_padded(a, b, mask, ta, ha, tb, hb, gamma, 0.0, 1)
            _periodic_ghosts(b, n)
            _laplacian_padded(b, a, rate)
        else:
            _potential_padded(a, b, mask, ta, ha, tb, hb, gamma, rate, 0)
            a, b = b, a
    out.reshape((n, n, n))[...] = a[1 : n + 1, 1 : n + 1, 1 : n + 1]  # one copy, no temporary row


# Batch drivers: the threaded ones split the rows into one chunk per thread (rows c, c + chunks, ...),
# each chunk with its own two scratch grids, allocated once per call (a fresh allocation per row of
# a 512^2 grid cost more in page faults than the arithmetic).


@njit(cache=True, parallel=True)
def _phase_par_2d(states, controls, mask, cahn_hilliard, substeps, gamma, rate, out, chunks):
    for c in prange(chunks):
        a, b = np.empty(mask.shape), np.empty(mask.shape)
        for r in range(c, states.shape[0], chunks):
            _phase_row_2d(states[r], controls[r], mask, cahn_hilliard, substeps, gamma, rate, a, b, out[r])


@njit(cache=True)
def _phase_ser_2d(states, controls, mask, cahn_hilliard, substeps, gamma, rate, out, chunks):
    a, b = np.empty(mask.shape), np.empty(mask.shape)
    for r in range(states.shape[0]):
        _phase_row_2d(states[r], controls[r], mask, cahn_hilliard, substeps, gamma, rate, a, b, out[r])


@njit(cache=True, parallel=True)
def _phase_par_3d(states, controls, mask, cahn_hilliard, substeps, gamma, rate, out, chunks):
    for c in prange(chunks):
        a, b = np.empty(mask.shape), np.empty(mask.shape)
        for r in range(c, states.shape[0], chunks):
            _phase_row_3d(states[r], controls[r], mask, cahn_hilliard, substeps, gamma, rate, a, b, out[r])


@njit(cache=True)
def _phase_ser_3d(states, controls, mask, cahn_hilliard, substeps, gamma, rate, out, chunks):
    a, b = np.empty(mask.shape), np.empty(mask.shape)
    for r in range(states.shape[0]):
        _phase_row_3d(states[r], controls[r], mask, cahn_hilliard, substeps, gamma, rate, a, b, out[r])


_PHASE = {(2, False): _phase_ser_2d, (2, True): _phase_par_2d, (3, False): _phase_ser_3d, (3, True): _phase_par_3d}


def phase_field(states, controls, mask, cahn_hilliard: bool, substeps: int, gamma: float, rate: float) -> np.ndarray:
    """One control step of a batch [B, N^dim]; ``mask`` uint8 region A, [N, N] or padded [N+2]^3 (the shell's
    entries unused; the problem pads it once, since a pad per call cost 3-9 % of a one-row step at N = 8-16);
    ``rate`` M dt (AC) or -M dt (CH)."""
    out = np.empty_like(states)
    kernel = _PHASE[mask.ndim, _parallel(states, substeps)]
    kernel(states, controls, mask, cahn_hilliard, substeps, gamma, rate, out, min(get_num_threads(), states.shape[0]))
    return out
