"""Reduced LTV identification by least squares from perturbation snapshots.

Per step t: [A_t | B_t] = Y X^T (X X^T)^{-1}, with X = [d_alpha; d_u] and
Y = d_alpha_next over the N pairs (the paper's Eq. for the reduced model).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from .blas import single_threaded
from .errors import RoilqrError


def snapshot_arrays(batch: pa.RecordBatch | pa.Table) -> dict[str, np.ndarray]:
    """Columns of a snapshot batch as numpy arrays, rows sorted by (t, pair)."""
    table = pa.Table.from_batches([batch]) if isinstance(batch, pa.RecordBatch) else batch
    p, n_u = int(table.schema.metadata[b"p"]), int(table.schema.metadata[b"n_u"])

    def col(name: str, width: int | None = None) -> np.ndarray:
        column = table.column(name).combine_chunks()
        if width is None:
            return column.to_numpy()
        return column.flatten().to_numpy().reshape(-1, width)

    t, pair = col("t"), col("pair")
    order = np.lexsort((pair, t))
    return {
        "t": t[order],
        "pair": pair[order],
        "d_alpha": col("d_alpha", p)[order],
        "d_u": col("d_u", n_u)[order],
        "d_alpha_next": col("d_alpha_next", p)[order],
    }


@single_threaded
def identify(batch: pa.RecordBatch | pa.Table, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """A [T, p, p] and B [T, p, n_u] of the reduced LTV model from snapshots (every pair fitted)."""
    a, b, _ = identify_with_holdout(batch, horizon, 0)
    return a, b


@single_threaded
def identify_with_holdout(
    batch: pa.RecordBatch | pa.Table, horizon: int, holdout: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """[A | B] from the first N - holdout pairs at each t, and the relative residual on the held-back ones.

    The residual |Y_h - [A | B] X_h|_F / |Y_h|_F over all held-back rows says
    whether the reduced model generalises beyond the rows it was fitted to (a
    nonlinear or noisy response shows here; a response that leaves the basis
    does not, which is why the trust ratio is the signal that drives the basis
    adaptation of :mod:`roilqr_dist.adaptive`).
    """
    data = snapshot_arrays(batch)
    p, n_u = data["d_alpha"].shape[1], data["d_u"].shape[1]
    counts = np.bincount(data["t"], minlength=horizon)
    if counts.shape[0] != horizon or np.any(counts - holdout < p + n_u):
        raise RoilqrError(
            f"identification needs at least p + n_u = {p + n_u} perturbation pairs at every t in 0..{horizon - 1}"
            f"{f' besides the {holdout} held back' if holdout else ''}; got counts {counts.tolist()}"
        )
    from scipy.linalg import lstsq  # here: scipy.linalg costs 0.5 s to import (see driver.api's preload)

    starts = np.concatenate([[0], np.cumsum(counts)])
    a, b = np.empty((horizon, p, p)), np.empty((horizon, p, n_u))
    err = norm = 0.0
    x = np.hstack([data["d_alpha"], data["d_u"]])  # [rows, p + n_u]
    for t in range(horizon):
        fit = slice(starts[t], starts[t + 1] - holdout)
        held = slice(starts[t + 1] - holdout, starts[t + 1])
        # lstsq solves min |x W - y| with W = [A | B]^T; it equals Y X^T (X X^T)^{-1}
        # without forming the normal equations (their conditioning is squared).
        # gelsy (pivoted QR) is ~10x faster than the SVD driver at full order
        # (2504 x 2504 for Allen-Cahn 50 x 50) and as accurate for full-rank X.
        w = lstsq(x[fit], data["d_alpha_next"][fit], lapack_driver="gelsy", check_finite=False)[0]
        a[t], b[t] = w[:p].T, w[p:].T
        if holdout:
            y = data["d_alpha_next"][held]
            err += float(np.sum((x[held] @ w - y) ** 2))
            norm += float(np.sum(y**2))
    residual = float(np.sqrt(err / norm)) if holdout and norm > 0 else float("nan")
    return a, b, residual
