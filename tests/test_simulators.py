"""Simulators vs hand-written references, invariants, batch invariance and config errors.

The references below are written from the PDE definitions (plain loops for
Burgers, np.roll for the periodic 5-point Laplacian), not from the core's code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from roilqr_dist.config import resolve
from roilqr_dist.errors import ConfigError
from roilqr_dist.problems import (
    AllenCahnConfig,
    BurgersConfig,
    CahnHilliardConfig,
)

RTOL = 1e-12


def assert_close(got, want, rtol=RTOL):
    """rtol on each entry, with an absolute floor of rtol * max|want| for entries near zero."""
    want = np.asarray(want)
    np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * float(np.max(np.abs(want))))


# --------------------------------------------------------------------------- references


def burgers_reference(cfg: BurgersConfig, u0: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """K explicit-Euler substeps of u_t + u u_x = nu u_xx with Dirichlet values (U1, U2), plain loops."""
    n = cfg.n_nodes
    dx = 2.0 / (n + 1)
    left, right = float(controls[0]), float(controls[1])
    u = [float(v) for v in u0]
    for _ in range(cfg.K):
        new = []
        for i in range(n):
            um = u[i - 1] if i > 0 else left
            up = u[i + 1] if i < n - 1 else right
            adv = (up * up - um * um) / (4.0 * dx)
            dif = cfg.nu * (up - 2.0 * u[i] + um) / (dx * dx)
            new.append(u[i] + cfg.dt * (dif - adv))
        u = new
    return np.array(u)


def lap_roll(phi: np.ndarray) -> np.ndarray:
    """Periodic 5-point Laplacian, spacing 1, of an [N, N] field."""
    return (
        np.roll(phi, 1, axis=0)
        + np.roll(phi, -1, axis=0)
        + np.roll(phi, 1, axis=1)
        + np.roll(phi, -1, axis=1)
        - 4.0 * phi
    )


def region_fields(goal: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell T and h: (T_A, h_A) where goal = +1 (region A), (T_B, h_B) where goal = -1."""
    t_a, h_a, t_b, h_b = (float(c) for c in controls)
    in_a = goal > 0
    return np.where(in_a, t_a, t_b), np.where(in_a, h_a, h_b)


def allen_cahn_reference(cfg, goal2d, phi0, controls):
    temp, h = region_fields(goal2d, controls)
    phi = phi0.copy()
    for _ in range(cfg.K):
        mu = 4.0 * phi**3 + 2.0 * temp * phi + h - cfg.gamma * lap_roll(phi)
        phi = phi + cfg.dt * (-cfg.M * mu)
    return phi


def cahn_hilliard_reference(cfg, goal2d, phi0, controls):
    temp, h = region_fields(goal2d, controls)
    phi = phi0.copy()
    for _ in range(cfg.K):
        mu = 4.0 * phi**3 + 2.0 * temp * phi + h - cfg.gamma * lap_roll(phi)
        phi = phi + cfg.dt * cfg.M * lap_roll(mu)
    return phi


def bands_reference(n: int, width: int) -> np.ndarray:
    g = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            g[i, j] = 1.0 if (j // width) % 2 == 0 else -1.0
    return g


def checkerboard_reference(n: int, width: int) -> np.ndarray:
    g = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            g[i, j] = 1.0 if ((i // width) + (j // width)) % 2 == 0 else -1.0
    return g


# --------------------------------------------------------------------------- single step vs reference


def test_burgers_step_matches_loop_reference():
    rng = np.random.default_rng(1)
    cfg = BurgersConfig(n_nodes=23, K=40)
    prob = cfg.build()
    dx = 2.0 / 24
    np.testing.assert_allclose(prob.grid, -1.0 + (np.arange(23) + 1) * dx, rtol=0, atol=1e-15)
    for _ in range(3):
        u0 = rng.uniform(-1.0, 1.0, 23)
        c = rng.uniform(-1.0, 1.0, 2)
        got = prob.step(u0[None, :], c[None, :])
        assert got.shape == (1, 23)
        assert_close(got[0], burgers_reference(cfg, u0, c))


def test_burgers_boundary_controls_are_left_and_right():
    """U1 only moves the left end after one substep, U2 only the right end."""
    cfg = BurgersConfig(n_nodes=15, K=1)
    prob = cfg.build()
    u0 = np.zeros(15)
    left = prob.step(u0[None], np.array([[1.0, 0.0]]))[0]
    right = prob.step(u0[None], np.array([[0.0, 1.0]]))[0]
    assert left[0] != 0.0 and np.all(left[1:] == 0.0)
    assert right[-1] != 0.0 and np.all(right[:-1] == 0.0)


@pytest.mark.parametrize("goal", ["bands", "checkerboard"])
def test_allen_cahn_step_matches_roll_reference(goal):
    rng = np.random.default_rng(2)
    cfg = AllenCahnConfig(N=12, K=10, goal=goal)
    prob = cfg.build()
    goal2d = prob.goal.reshape(12, 12)
    for _ in range(2):
        phi0 = rng.uniform(-1.0, 1.0, (12, 12))
        c = rng.normal(0.0, 1.0, 4)
        got = prob.step(phi0.reshape(1, -1), c[None, :])
        assert got.shape == (1, 144)
        assert_close(got[0], allen_cahn_reference(cfg, goal2d, phi0, c).reshape(-1))


@pytest.mark.parametrize("goal", ["bands", "checkerboard"])
def test_cahn_hilliard_step_matches_roll_reference(goal):
    rng = np.random.default_rng(3)
    cfg = CahnHilliardConfig(N=10, K=30, goal=goal)
    prob = cfg.build()
    goal2d = prob.goal.reshape(10, 10)
    for _ in range(2):
        phi0 = rng.uniform(-0.8, 0.8, (10, 10))
        c = rng.normal(0.0, 1.0, 4)
        got = prob.step(phi0.reshape(1, -1), c[None, :])
        assert got.shape == (1, 100)
        assert_close(got[0], cahn_hilliard_reference(cfg, goal2d, phi0, c).reshape(-1))


def test_phase_field_row_major_flattening():
    """A state that is non-zero in cell (i, j) only sits at flat index i * N + j."""
    cfg = AllenCahnConfig(N=10, K=1, gamma=0.5, dt=0.01)
    prob = cfg.build()
    phi0 = np.zeros((10, 10))
    phi0[2, 7] = 1.0
    out = prob.step(phi0.reshape(1, -1), np.zeros((1, 4)))[0].reshape(10, 10)
    want = allen_cahn_reference(cfg, prob.goal.reshape(10, 10), phi0, np.zeros(4))
    assert_close(out, want)
    # the neighbours of (2, 7) moved, (7, 2) did not
    assert out[2, 6] != 0.0 and out[1, 7] != 0.0 and out[7, 2] == 0.0


# --------------------------------------------------------------------------- goals and x0


@pytest.mark.parametrize("n", [10, 20, 23, 50])
def test_allen_cahn_goals_and_x0(n):
    bands = AllenCahnConfig(N=n, goal="bands").build()
    np.testing.assert_array_equal(bands.goal, bands_reference(n, n // 10).reshape(-1))
    assert bands.goal.reshape(n, n)[0, 0] == 1.0
    check = AllenCahnConfig(N=n, goal="checkerboard").build()
    np.testing.assert_array_equal(check.goal, checkerboard_reference(n, n // 5).reshape(-1))
    np.testing.assert_array_equal(bands.x0, np.full(n * n, -1.0))
    assert (bands.n_x, bands.n_u) == (n * n, 4)


@pytest.mark.parametrize("n", [8, 20, 21])
def test_cahn_hilliard_goal_and_x0(n):
    prob = CahnHilliardConfig(N=n).build()
    np.testing.assert_array_equal(prob.goal, bands_reference(n, n // 4).reshape(-1))
    np.testing.assert_array_equal(prob.x0, np.zeros(n * n))


def test_burgers_x0_and_goal():
    cfg = BurgersConfig(n_nodes=31, goal_value=-0.25)
    prob = cfg.build()
    x = -1.0 + (np.arange(31) + 1) * (2.0 / 32)
    np.testing.assert_allclose(prob.x0, np.sin(np.pi * x), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(prob.goal, np.full(31, -0.25))
    assert (prob.n_x, prob.n_u, prob.horizon) == (31, 2, cfg.T)


# --------------------------------------------------------------------------- invariants


@pytest.mark.parametrize("goal", ["bands", "checkerboard"])
def test_cahn_hilliard_conserves_mean(goal):
    rng = np.random.default_rng(4)
    prob = CahnHilliardConfig(N=20, goal=goal).build()  # default K = 100 substeps
    phi0 = rng.uniform(-0.9, 0.9, (3, 400))
    c = rng.normal(0.0, 2.0, (3, 4))
    out = prob.step(phi0, c)
    assert not np.allclose(out, phi0)  # the state did move
    np.testing.assert_allclose(out.mean(axis=1), phi0.mean(axis=1), rtol=0, atol=1e-13)


def dirichlet_laplacian(n: int, dx: float) -> np.ndarray:
    return (np.diag(np.full(n, -2.0)) + np.diag(np.ones(n - 1), 1) + np.diag(np.ones(n - 1), -1)) / dx**2


@pytest.mark.parametrize("k", [1, 2, 3])
def test_burgers_small_sine_mode_decays_by_discrete_factor(k):
    """u_i = eps sin(k pi (x_i + 1) / 2) is an eigenvector of the 3-point Dirichlet Laplacian.

    Eigenvalue lambda_k = -(4 / dx^2) sin^2(k pi dx / 4) (checked against
    eigvalsh and against L v = lambda v), so with the advection negligible each
    substep multiplies the mode by (1 + dt nu lambda_k).  Note: sin(pi (x + 1))
    is the k = 2 mode, with factor sin^2(pi dx / 2), not sin^2(pi dx / 4).
    """
    cfg = BurgersConfig(n_nodes=40, K=100)
    prob = cfg.build()
    n, dx = cfg.n_nodes, prob.dx
    lap = dirichlet_laplacian(n, dx)
    lam_k = -(4.0 / dx**2) * math.sin(k * math.pi * dx / 4.0) ** 2
    eig = np.sort(np.linalg.eigvalsh(lap))[::-1]  # least negative first: mode 1, 2, ...
    assert eig[k - 1] == pytest.approx(lam_k, rel=1e-12)
    mode = np.sin(k * np.pi * (prob.grid + 1.0) / 2.0)
    np.testing.assert_allclose(lap @ mode, lam_k * mode, rtol=0, atol=1e-9 * abs(lam_k))

    factor = 1.0 + cfg.dt * cfg.nu * lam_k
    assert factor**cfg.K < 0.999  # the decay is far above the tolerances below
    # eps = 1e-8: advection contributes ~ K dt eps pi ~ 6e-9 relative (measured 3e-9 .. 6e-9)
    eps = 1e-8
    got = prob.step(eps * mode[None], np.zeros((1, 2)))[0]
    np.testing.assert_allclose(got, eps * factor**cfg.K * mode, rtol=0, atol=2e-8 * eps)
    # eps = 1e-100: u u_x ~ 1e-200 is truly negligible, so the linear factor holds to round-off
    eps = 1e-100
    got = prob.step(eps * mode[None], np.zeros((1, 2)))[0]
    np.testing.assert_allclose(got, eps * factor**cfg.K * mode, rtol=0, atol=1e-12 * eps)


def test_stability_limits_match_linear_operator_spectrum():
    """Explicit Euler on u' = L u is stable iff dt |lambda_max(L)| <= 2; the configured limits respect it."""
    # Burgers diffusion: dx^2 / (2 nu) is the (slightly conservative) bound from |lambda| < 4 nu / dx^2.
    cfg = BurgersConfig(n_nodes=30)
    prob = cfg.build()
    lam_max = np.max(np.abs(np.linalg.eigvalsh(cfg.nu * dirichlet_laplacian(30, prob.dx))))
    assert prob.stability_limit() <= 2.0 / lam_max <= prob.stability_limit() * 1.01
    # periodic 5-point Laplacian on an even grid: spectrum down to -8 exactly
    n = 10
    eye = np.eye(n * n)
    lap = np.stack([lap_roll(e.reshape(n, n)).reshape(-1) for e in eye], axis=1)
    lmax = np.max(np.abs(np.linalg.eigvalsh(lap)))
    assert lmax == pytest.approx(8.0, rel=1e-12)
    ac = AllenCahnConfig(N=n, M=1.5, gamma=0.4, dt=0.01).build()  # linear part M gamma lap
    assert ac.stability_limit() == pytest.approx(2.0 / (1.5 * 0.4 * lmax), rel=1e-12)
    ch = CahnHilliardConfig(N=n, M=0.7, gamma=1.2, dt=0.001).build()  # linear part -M gamma lap^2
    assert ch.stability_limit() == pytest.approx(2.0 / (0.7 * 1.2 * lmax**2), rel=1e-12)


# --------------------------------------------------------------------------- batch invariance


def _problems():
    return [
        BurgersConfig(n_nodes=25, K=30).build(),
        AllenCahnConfig(N=12, K=8).build(),
        AllenCahnConfig(N=12, K=8, goal="checkerboard").build(),
        CahnHilliardConfig(N=12, K=20).build(),
    ]


@pytest.mark.parametrize("prob", _problems(), ids=lambda p: p.name)
def test_batch_rows_bit_identical_to_single_rows(prob):
    rng = np.random.default_rng(5)
    b = 7
    states = rng.uniform(-0.8, 0.8, (b, prob.n_x))
    controls = rng.normal(0.0, 0.5, (b, prob.n_u))
    states_copy, controls_copy = states.copy(), controls.copy()
    batch = prob.step(states, controls)
    assert batch.shape == (b, prob.n_x)
    np.testing.assert_array_equal(states, states_copy)  # inputs not modified
    np.testing.assert_array_equal(controls, controls_copy)
    for i in range(b):
        alone = prob.step(states[i : i + 1], controls[i : i + 1])
        assert np.array_equal(batch[i], alone[0]), f"row {i} differs"
    # and any sub-batch, in any order
    perm = rng.permutation(b)[:4]
    sub = prob.step(states[perm], controls[perm])
    assert np.array_equal(sub, batch[perm])


# --------------------------------------------------------------------------- bad configs


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: AllenCahnConfig(N=-5), "N"),
        (lambda: CahnHilliardConfig(N=-1), "N"),
        (lambda: BurgersConfig(n_nodes=-3), "n_nodes"),
        (lambda: AllenCahnConfig(goal="stripes"), "goal"),
        (lambda: CahnHilliardConfig(goal="spots"), "goal"),
        (lambda: resolve("allen_cahn", {"N": -4}), "N"),
        (lambda: resolve("allen_cahn", {"goal": "nope"}), "goal"),
    ],
)
def test_bad_config_raises_config_error_naming_field(make, field):
    with pytest.raises(ConfigError) as info:
        make()
    assert field in str(info.value)


@pytest.mark.parametrize(
    "make, limit",
    [
        (lambda: BurgersConfig(n_nodes=50, nu=0.05, dt=0.02), (2.0 / 51) ** 2 / (2 * 0.05)),
        (lambda: AllenCahnConfig(M=1.0, gamma=0.5, dt=0.6), 1.0 / (4 * 1.0 * 0.5)),
        (lambda: CahnHilliardConfig(M=1.0, gamma=1.0, dt=0.04), 1.0 / 32.0),
        (lambda: resolve("cahn_hilliard", {"dt": 0.05, "gamma": 2.0}), 1.0 / 64.0),
    ],
)
def test_unstable_dt_raises_with_dt_and_limit(make, limit):
    with pytest.raises(ConfigError) as info:
        make()
    msg = str(info.value)
    assert "dt" in msg
    assert f"{limit:.6g}" in msg


def test_dt_at_the_limit_is_accepted():
    AllenCahnConfig(M=1.0, gamma=0.5, dt=0.5).build()
    CahnHilliardConfig(M=1.0, gamma=1.0, dt=1.0 / 32.0).build()
