"""The 3-D phase-field step in plain numpy: the oracle of the compiled 3-D kernels (``kernel = "numpy"``).

Same arithmetic, in the same order, as :mod:`.kernels`: -mu = (((-4 phi) phi
+ (-2T)) phi + (-h)) + gamma lap(phi), the 7-point Laplacian summed as
(-6 f) + f_{i-1} + f_{i+1} + f_{j-1} + f_{j+1} + f_{k-1} + f_{k+1}.  It is
written for clarity, not speed (np.roll makes a copy per term); rows go in
blocks of at most BLOCK_ENTRIES cells so that its temporaries stay small.
Every operation is elementwise, so a row's result does not depend on its batch.
"""

from __future__ import annotations

import numpy as np

BLOCK_ENTRIES = 1 << 18


def laplacian_3d(f: np.ndarray) -> np.ndarray:
    """Periodic 7-point Laplacian of fields [B, N, N, N] (grid spacing 1)."""
    out = f * -6.0
    for axis in (1, 2, 3):
        out += np.roll(f, 1, axis=axis)  # f at index - 1
        out += np.roll(f, -1, axis=axis)  # f at index + 1
    return out


def phase_field_3d(problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """One control step (K substeps) of Allen-Cahn or Cahn-Hilliard on [B, N^3] states."""
    cfg = problem.config
    n = cfg.N
    states = np.asarray(states, dtype=float)
    controls = np.asarray(controls, dtype=float)
    rows = states.shape[0]
    out = np.empty((rows, n**3))
    mask = problem.goal.reshape(1, n, n, n) > 0
    cahn_hilliard = problem.name == "cahn_hilliard"
    rate = -(cfg.M * cfg.dt) if cahn_hilliard else cfg.M * cfg.dt
    block = max(1, BLOCK_ENTRIES // n**3)
    for start in range(0, rows, block):
        stop = min(start + block, rows)
        c = controls[start:stop, :, None, None, None]
        neg_two_t = np.where(mask, -2.0 * c[:, 0], -2.0 * c[:, 2])
        neg_h = np.where(mask, -1.0 * c[:, 1], -1.0 * c[:, 3])
        phi = states[start:stop].reshape(-1, n, n, n).copy()
        for _ in range(cfg.K):
            neg_mu = (((-4.0 * phi) * phi + neg_two_t) * phi + neg_h) + laplacian_3d(phi) * cfg.gamma
            update = laplacian_3d(neg_mu) if cahn_hilliard else neg_mu
            phi = phi + update * rate
        out[start:stop] = phi.reshape(stop - start, -1)
    return out
