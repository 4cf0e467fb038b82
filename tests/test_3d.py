"""3-D Allen-Cahn and Cahn-Hilliard: geometry, an independent reference, the stability limits, conservation, a smoke
run."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from roilqr_dist import SerialBackend, resolve, solve
from roilqr_dist.errors import ConfigError
from roilqr_dist.problems import AllenCahnConfig, CahnHilliardConfig, kernels

STENCIL = np.zeros((3, 3, 3))
STENCIL[1, 1, 1] = -6.0
for axis in range(3):
    for side in (0, 2):
        index = [1, 1, 1]
        index[axis] = side
        STENCIL[tuple(index)] = 1.0


def laplacian(f):
    """Periodic 7-point Laplacian by scipy's convolution (independent of the kernels' hand-written loops)."""
    return ndimage.convolve(f, STENCIL, mode="wrap")


def reference_step(problem, phi, u):
    """K explicit-Euler substeps of the textbook formulas: mu = 4 phi^3 + 2 T phi + h - gamma lap(phi)."""
    cfg = problem.config
    a = problem.goal.reshape(problem.grid_shape) > 0
    temp = np.where(a, u[0], u[2])
    field = np.where(a, u[1], u[3])
    phi = phi.reshape(problem.grid_shape).copy()
    for _ in range(cfg.K):
        mu = 4.0 * phi**3 + 2.0 * temp * phi + field - cfg.gamma * laplacian(phi)
        phi = phi + cfg.dt * cfg.M * (laplacian(mu) if problem.name == "cahn_hilliard" else -mu)
    return phi.reshape(-1)


@pytest.mark.parametrize("n", [5, 10, 12])
def test_3d_goals_are_slabs_and_cubes(n):
    prob = AllenCahnConfig(dim=3, N=n).build()
    i, j, k = np.indices((n, n, n))
    w = max(1, n // 10)
    np.testing.assert_array_equal(prob.goal, np.where((k // w) % 2 == 0, 1.0, -1.0).reshape(-1))
    cube = AllenCahnConfig(dim=3, N=n, goal="checkerboard").build()
    w = max(1, n // 5)
    np.testing.assert_array_equal(cube.goal, np.where((i // w + j // w + k // w) % 2 == 0, 1.0, -1.0).reshape(-1))
    assert prob.grid_shape == (n, n, n) and prob.n_x == n**3 and prob.n_u == 4
    np.testing.assert_array_equal(prob.x0, np.full(n**3, -1.0))
    ch = CahnHilliardConfig(dim=3, N=n).build()
    np.testing.assert_array_equal(ch.goal, np.where((k // max(1, n // 4)) % 2 == 0, 1.0, -1.0).reshape(-1))
    np.testing.assert_array_equal(ch.x0, np.zeros(n**3))


def test_3d_r_default_weighs_cells_as_2d():
    assert AllenCahnConfig(dim=3, N=64).r == pytest.approx(AllenCahnConfig(N=512).r)  # both 262 144 cells
    assert CahnHilliardConfig(dim=3, N=8).r == pytest.approx(3.0 * 512 / 400)


@pytest.mark.parametrize(
    "make",
    [
        lambda: AllenCahnConfig(dim=3, N=9, K=4, goal="checkerboard").build(),
        lambda: CahnHilliardConfig(dim=3, N=7, K=4).build(),
    ],
)
def test_3d_step_matches_independent_reference(make):
    prob = make()
    rng = np.random.default_rng(5)
    for _ in range(3):
        phi = prob.x0 + 0.3 * rng.standard_normal(prob.n_x)
        u = 0.5 * rng.standard_normal(4)
        want = reference_step(prob, phi, u)
        for got in (prob.step(phi[None], u[None])[0], prob.step_numpy(phi[None], u[None])[0]):
            assert np.max(np.abs(got - want)) <= 1e-12 * np.max(np.abs(want))


def test_3d_cahn_hilliard_conserves_the_mean():
    prob = CahnHilliardConfig(dim=3, N=8, goal="checkerboard").build()
    rng = np.random.default_rng(2)
    phi = 0.2 * rng.standard_normal((4, prob.n_x))
    out = prob.step(phi, rng.standard_normal((4, 4)))
    np.testing.assert_allclose(out.mean(axis=1), phi.mean(axis=1), atol=1e-13)
    assert not np.allclose(out, phi)


@pytest.mark.parametrize(
    "make, limit",
    [
        (lambda dt: AllenCahnConfig(dim=3, M=1.0, gamma=0.5, dt=dt), 1.0 / (6 * 0.5)),
        (lambda dt: AllenCahnConfig(dim=3, M=2.0, gamma=0.25, dt=dt), 1.0 / (6 * 0.5)),
        (lambda dt: CahnHilliardConfig(dim=3, M=1.0, gamma=1.0, dt=dt), 1.0 / 72.0),
        (lambda dt: CahnHilliardConfig(dim=3, M=0.5, gamma=3.0, dt=dt), 1.0 / (72 * 1.5)),
    ],
)
def test_3d_dt_above_the_limit_is_refused(make, limit):
    make(limit)  # at the limit: accepted
    with pytest.raises(ConfigError) as info:
        make(limit * (1 + 1e-9))
    assert "dt" in str(info.value) and f"{limit:.6g}" in str(info.value) and "3-D" in str(info.value)


@pytest.mark.parametrize("model", ["allen_cahn", "cahn_hilliard"])
def test_highest_mode_decays_below_and_grows_above_the_limit(model):
    """Linearised about phi = 0 (T = h = 0, amplitude 1e-9): the checkerboard mode (-1)^(i+j+k) has s = -12.

    One substep multiplies it by 1 + dt M gamma s (Allen-Cahn) or 1 - dt M gamma s^2
    (Cahn-Hilliard); the factor crosses -1 exactly at the derived limit.
    """
    n, m, gamma, substeps = 6, 1.0, 0.5, 200
    cfg = (AllenCahnConfig if model == "allen_cahn" else CahnHilliardConfig)(dim=3, N=n, M=m, gamma=gamma, K=substeps)
    limit = cfg.dt_limit()[0]
    assert limit == pytest.approx(1 / (6 * m * gamma) if model == "allen_cahn" else 1 / (72 * m * gamma))
    prob = cfg.build()
    i, j, k = np.indices((n, n, n))
    mode = 1e-9 * (-1.0) ** (i + j + k).reshape(1, -1)
    ch = model == "cahn_hilliard"
    for factor, grows in ((0.99, False), (1.01, True)):
        dt = factor * limit
        out = kernels.phase_field(
            mode.copy(), np.zeros((1, 4)), prob._mask, ch, substeps, gamma, -(m * dt) if ch else m * dt
        )
        ratio = out[0] / mode[0]
        per_step = 1 - dt * m * gamma * 144 if ch else 1 - dt * m * gamma * 12
        np.testing.assert_allclose(ratio, per_step**substeps, rtol=1e-6)  # linear: the mode keeps its shape
        assert (abs(ratio[0]) > 1.0) == grows


@pytest.mark.slow
def test_3d_cahn_hilliard_n32_short_run():
    cfg = resolve("cahn_hilliard", {"dim": 3, "N": 32, "T": 4, "max_iter": 2})
    prob = cfg.build_problem()
    assert prob.n_x == 32**3
    with SerialBackend(prob) as backend:
        res = solve(prob, cfg.solver, backend)
    assert res.iterations == 2 and np.isfinite(res.final_cost)
    assert res.final_cost < res.initial_cost
    assert all(r.modes < 10 for r in res.records)
    np.testing.assert_allclose(res.states.mean(axis=1), 0.0, atol=1e-12)  # Cahn-Hilliard keeps the mean of x0 = 0
