"""Proper orthogonal decomposition by the method of snapshots.

The snapshot matrix S [n_x, m] is tall (n_x >> m), so we eigen-decompose the
small Gram matrix S^T S (uncentred) instead of S itself, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .blas import single_threaded
from .errors import EmptyBasisError

# Eigenvalues below this fraction of the largest are round-off, not energy.
_RANK_TOL = 1e-13


@dataclass(frozen=True)
class PodBasis:
    modes: np.ndarray  # [n_x, p], orthonormal columns
    eigenvalues: np.ndarray  # [m] all snapshot energies, descending
    captured: float  # fraction of the energy held by the p kept modes

    @property
    def p(self) -> int:
        return self.modes.shape[1]


def pod_basis(snapshots: np.ndarray, energy: float, max_modes: int | None = None) -> PodBasis:
    """Fewest modes of ``snapshots`` [n_x, m] that hold ``energy`` of sum(lambda).

    Raises EmptyBasisError when the snapshots carry no energy (e.g. phi == 0),
    since an empty basis would silently freeze the iteration.
    """
    gram = snapshots.T @ snapshots  # the long product: thread-invariant (blas.py), so on every thread
    return _basis_of_gram(snapshots, gram, energy, max_modes)


@single_threaded  # eigh's eigenvectors and QR's columns depend on the BLAS thread count
def _basis_of_gram(snapshots: np.ndarray, gram: np.ndarray, energy: float, max_modes: int | None) -> PodBasis:
    lam, vec = np.linalg.eigh(gram)
    order = np.argsort(lam)[::-1]
    lam, vec = np.clip(lam[order], 0.0, None), vec[:, order]
    total = lam.sum()
    if not np.isfinite(total) or total <= 0.0 or lam[0] <= 0.0:
        raise EmptyBasisError(
            "POD snapshots carry no energy (the trajectory is identically zero): no basis can be built; "
            "use a non-zero initial guess (init = random) or snapshots_include_goal = true"
        )
    rank = int(np.sum(lam > _RANK_TOL * lam[0]))
    cumulative = np.cumsum(lam[:rank]) / total
    p = min(int(np.searchsorted(cumulative, energy * (1 - 1e-15)) + 1), rank)
    if max_modes is not None:
        p = min(p, max_modes)
    modes = snapshots @ (vec[:, :p] / np.sqrt(lam[:p]))
    # The Gram route squares the condition number: re-orthonormalise so that
    # Phi^T Phi = I to round-off even for the weak modes an energy of 1 - 1e-7 keeps.
    q, r = np.linalg.qr(modes)
    q *= np.sign(np.diag(r))
    return PodBasis(modes=q, eigenvalues=lam, captured=float(cumulative[p - 1]))
