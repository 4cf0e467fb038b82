"""Reduced LTV identification by least squares from perturbation snapshots.

Per step t: [A_t | B_t] = Y X^T (X X^T)^{-1}, with X = [d_alpha; d_u] and
Y = d_alpha_next over the N pairs (the paper's Eq. for the reduced model).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from scipy.linalg import lstsq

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


def identify(batch: pa.RecordBatch | pa.Table, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """A [T, p, p] and B [T, p, n_u] of the reduced LTV model from snapshots."""
    data = snapshot_arrays(batch)
    p, n_u = data["d_alpha"].shape[1], data["d_u"].shape[1]
    counts = np.bincount(data["t"], minlength=horizon)
    if counts.shape[0] != horizon or np.any(counts < p + n_u):
        raise RoilqrError(
            f"identification needs at least p + n_u = {p + n_u} perturbation pairs at every t in 0..{horizon - 1}; "
            f"got counts {counts.tolist()}"
        )
    a = np.empty((horizon, p, p))
    b = np.empty((horizon, p, n_u))
    starts = np.concatenate([[0], np.cumsum(counts)])
    for t in range(horizon):
        rows = slice(starts[t], starts[t + 1])
        x = np.hstack([data["d_alpha"][rows], data["d_u"][rows]])  # [N, p + n_u]
        y = data["d_alpha_next"][rows]  # [N, p]
        # lstsq solves min |x W - y| with W = [A | B]^T; it equals Y X^T (X X^T)^{-1}
        # without forming the normal equations (their conditioning is squared).
        # gelsy (pivoted QR) is ~10x faster than the SVD driver at full order
        # (2504 x 2504 for Allen-Cahn 50 x 50) and as accurate for full-rank X.
        w = lstsq(x, y, lapack_driver="gelsy", check_finite=False)[0]
        a[t], b[t] = w[:p].T, w[p:].T
    return a, b
