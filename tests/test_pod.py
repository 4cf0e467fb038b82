"""POD by the method of snapshots vs numpy's SVD of the snapshot matrix."""

from __future__ import annotations

import numpy as np
import pytest

from roilqr_dist.errors import EmptyBasisError
from roilqr_dist.pod import pod_basis


def snapshot_matrix(n_x: int, m: int, singular: np.ndarray, seed: int) -> np.ndarray:
    """S = U diag(s) V^T with random orthonormal U [n_x, r], V [m, r]."""
    rng = np.random.default_rng(seed)
    r = len(singular)
    u, _ = np.linalg.qr(rng.standard_normal((n_x, r)))
    v, _ = np.linalg.qr(rng.standard_normal((m, r)))
    return (u * singular) @ v.T


def fewest_modes(sq_singular: np.ndarray, energy: float) -> int:
    """Smallest p with sum_{i<p} s_i^2 >= energy * sum s_i^2, by an explicit running sum."""
    total = float(np.sum(sq_singular))
    running = 0.0
    for p, lam in enumerate(sq_singular, start=1):
        running += float(lam)
        if running >= energy * total * (1 - 1e-14):
            return p
    return len(sq_singular)


@pytest.fixture(scope="module")
def tall():
    s = np.geomspace(1.0, 1e-2, 12) * 3.0  # well separated: every ratio s_i / s_{i+1} = 1.52
    return snapshot_matrix(300, 12, s, seed=0)


def test_energies_are_squared_singular_values(tall):
    basis = pod_basis(tall, energy=0.99)
    sv = np.linalg.svd(tall, compute_uv=False)
    assert basis.eigenvalues.shape == (12,)
    assert np.all(np.diff(basis.eigenvalues) <= 0)  # descending
    np.testing.assert_allclose(basis.eigenvalues, sv**2, rtol=1e-10)


@pytest.mark.parametrize("energy", [0.5, 0.9, 0.99, 0.9999, 1.0 - 1e-7, 1.0])
def test_subspace_orthonormality_and_fewest_modes(tall, energy):
    basis = pod_basis(tall, energy=energy)
    u_svd, sv, _ = np.linalg.svd(tall, full_matrices=False)
    p = fewest_modes(sv**2, energy)
    assert basis.p == p
    phi = basis.modes
    assert phi.shape == (300, p)
    # orthonormal columns
    np.testing.assert_allclose(phi.T @ phi, np.eye(p), rtol=0, atol=1e-12)
    # same subspace as the leading p left singular vectors: all principal cosines = 1
    cosines = np.linalg.svd(u_svd[:, :p].T @ phi, compute_uv=False)
    np.testing.assert_allclose(cosines, np.ones(p), rtol=0, atol=1e-8)
    # captured energy
    assert basis.captured == pytest.approx(np.sum(sv[:p] ** 2) / np.sum(sv**2), rel=1e-12)
    assert basis.captured >= energy * (1 - 1e-14)
    if p > 1:  # one mode fewer would not have been enough
        assert np.sum(sv[: p - 1] ** 2) / np.sum(sv**2) < energy


def test_energy_exactly_at_a_cumulative_value_takes_that_many_modes(tall):
    sv = np.linalg.svd(tall, compute_uv=False)
    cumulative = np.cumsum(sv**2) / np.sum(sv**2)
    for k in (0, 2, 5):
        assert pod_basis(tall, energy=float(cumulative[k])).p == k + 1


def test_max_modes_caps_the_basis(tall):
    full = pod_basis(tall, energy=1.0)
    capped = pod_basis(tall, energy=1.0, max_modes=3)
    assert full.p == 12 and capped.p == 3
    np.testing.assert_allclose(np.abs(capped.modes.T @ full.modes[:, :3]), np.eye(3), rtol=0, atol=1e-8)


def test_weak_modes_stay_orthonormal():
    """Singular values over 6 decades: the Gram route squares the condition number, yet Phi^T Phi = I."""
    s = np.geomspace(1.0, 1e-6, 10)
    snaps = snapshot_matrix(200, 10, s, seed=1)
    basis = pod_basis(snaps, energy=1.0)
    assert basis.p == 10
    np.testing.assert_allclose(basis.modes.T @ basis.modes, np.eye(10), rtol=0, atol=1e-12)
    u_svd = np.linalg.svd(snaps, full_matrices=False)[0]
    # the strong modes are the singular vectors to high accuracy
    cosines = np.linalg.svd(u_svd[:, :5].T @ basis.modes[:, :5], compute_uv=False)
    np.testing.assert_allclose(cosines, np.ones(5), rtol=0, atol=1e-8)


def test_rank_deficient_snapshots_never_exceed_rank():
    s = np.array([2.0, 1.0, 0.5])
    snaps = snapshot_matrix(100, 8, s, seed=2)  # 8 snapshots, rank 3
    basis = pod_basis(snaps, energy=1.0)
    assert basis.p == 3
    np.testing.assert_allclose(basis.modes.T @ basis.modes, np.eye(3), rtol=0, atol=1e-12)
    # the basis reproduces every snapshot
    np.testing.assert_allclose(basis.modes @ (basis.modes.T @ snaps), snaps, rtol=0, atol=1e-12)
    np.testing.assert_allclose(basis.eigenvalues[:3], s**2, rtol=1e-10)
    np.testing.assert_allclose(basis.eigenvalues[3:], 0.0, rtol=0, atol=1e-12)


def test_single_snapshot_gives_its_direction():
    rng = np.random.default_rng(3)
    x = rng.standard_normal(50)
    basis = pod_basis(x[:, None], energy=1.0 - 1e-7)
    assert basis.p == 1
    np.testing.assert_allclose(np.abs(basis.modes[:, 0]), np.abs(x) / np.linalg.norm(x), rtol=1e-12)
    assert basis.eigenvalues[0] == pytest.approx(x @ x, rel=1e-12)


def test_all_zero_snapshots_raise_empty_basis():
    with pytest.raises(EmptyBasisError, match="no energy"):
        pod_basis(np.zeros((40, 6)), energy=0.999)
