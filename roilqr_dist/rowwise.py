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
contraction into FMA).  Rows go through in blocks of ``_ROWS`` that share each
load of Phi (one pass over the basis per block, not per row), the last block
shorter; a block's rows never mix, so a row's result is the same in any batch,
any block position and on any thread.  Threads split the blocks (``prange``)
once a batch holds PARALLEL_MIN_WORK multiply-adds, as the simulator kernels
do (:mod:`roilqr_dist.problems.kernels`, whose thread count this shares).

Squared norms (the cost's |x_t - g|^2, the certificate's tail sums): the
2-D ``einsum("ij,ij->i")`` also summed a lone row of more than 8192 entries in
another order than the same row in a batch.  Here each row is summed on its
own into 8 lanes (entry j into lane j mod 8, each lane in order of j), then
the lanes pairwise in a fixed tree: a fixed order that still runs at vector
speed, and close to numpy's pairwise error.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .problems.kernels import get_num_threads

__all__ = ["lift", "project", "squared_norms"]

PARALLEL_MIN_WORK = 1 << 22  # multiply-adds below which a batch stays on the calling thread
_ROWS = 4  # rows that share one pass over the basis


@njit(cache=True)
def _project_block(x, phi, out, first, last):
    n, p = phi.shape
    rows = last - first
    acc = np.zeros((rows, p))
    for j in range(n):
        for r in range(rows):
            v = x[first + r, j]
            for k in range(p):
                acc[r, k] = acc[r, k] + v * phi[j, k]
    out[first:last, :] = acc


@njit(cache=True)
def _lift_block(alpha, phi, out, first, last):
    n, p = phi.shape
    for j in range(n):
        for r in range(first, last):
            s = 0.0
            for k in range(p):
                s = s + alpha[r, k] * phi[j, k]
            out[r, j] = s


@njit(cache=True)
def _project_ser(x, phi, out):
    for first in range(0, x.shape[0], _ROWS):
        _project_block(x, phi, out, first, min(first + _ROWS, x.shape[0]))


@njit(cache=True, parallel=True)
def _project_par(x, phi, out):
    blocks = (x.shape[0] + _ROWS - 1) // _ROWS
    for b in prange(blocks):
        first = b * _ROWS
        _project_block(x, phi, out, first, min(first + _ROWS, x.shape[0]))


@njit(cache=True)
def _lift_ser(alpha, phi, out):
    for first in range(0, alpha.shape[0], _ROWS):
        _lift_block(alpha, phi, out, first, min(first + _ROWS, alpha.shape[0]))


@njit(cache=True, parallel=True)
def _lift_par(alpha, phi, out):
    blocks = (alpha.shape[0] + _ROWS - 1) // _ROWS
    for b in prange(blocks):
        first = b * _ROWS
        _lift_block(alpha, phi, out, first, min(first + _ROWS, alpha.shape[0]))


def _threaded(rows: int, n: int, p: int) -> bool:
    return rows > _ROWS and rows * n * p >= PARALLEL_MIN_WORK and get_num_threads() > 1


def project(phi: np.ndarray, x: np.ndarray) -> np.ndarray:
    """alpha = Phi^T x for rows x [B, n] and a basis Phi [n, p]: [B, p]."""
    x, phi = np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(phi, dtype=np.float64)
    out = np.empty((x.shape[0], phi.shape[1]))
    if x.shape[0]:
        (_project_par if _threaded(x.shape[0], *phi.shape) else _project_ser)(x, phi, out)
    return out


def lift(phi: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """x = Phi alpha for rows alpha [B, p] and a basis Phi [n, p]: [B, n]."""
    alpha, phi = np.ascontiguousarray(alpha, dtype=np.float64), np.ascontiguousarray(phi, dtype=np.float64)
    out = np.empty((alpha.shape[0], phi.shape[0]))
    if alpha.shape[0]:
        (_lift_par if _threaded(alpha.shape[0], *phi.shape) else _lift_ser)(alpha, phi, out)
    return out


@njit(cache=True)
def _squared_norms(x, out):
    n = x.shape[1]
    whole = n - n % 8
    for i in range(x.shape[0]):
        row = x[i]
        a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = 0.0
        for j in range(0, whole, 8):
            a0 = a0 + row[j] * row[j]
            a1 = a1 + row[j + 1] * row[j + 1]
            a2 = a2 + row[j + 2] * row[j + 2]
            a3 = a3 + row[j + 3] * row[j + 3]
            a4 = a4 + row[j + 4] * row[j + 4]
            a5 = a5 + row[j + 5] * row[j + 5]
            a6 = a6 + row[j + 6] * row[j + 6]
            a7 = a7 + row[j + 7] * row[j + 7]
        for j in range(whole, n):
            a0 = a0 + row[j] * row[j]
        out[i] = ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7))


def squared_norms(x: np.ndarray) -> np.ndarray:
    """|x_i|^2 over the last axis of ``x`` [..., n]: shape [...]; each row's bits the same in any batch."""
    x = np.asarray(x, dtype=np.float64)
    flat = np.ascontiguousarray(x.reshape(-1, x.shape[-1]))
    out = np.empty(flat.shape[0])
    if flat.shape[0]:
        _squared_norms(flat, out)
    return out.reshape(x.shape[:-1])
