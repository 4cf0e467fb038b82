"""The simulator kernels as they were before the performance work (commit 89f1544), kept verbatim.

``benchmarks/simulator.py`` checks the current kernels against these (1e-12
relative, in practice bit-identical) and times both side by side.  They take
the problem instance only for its constants (config, masks, grid spacing).
"""

from __future__ import annotations

import numpy as np


def burgers_step(problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    b, n = states.shape
    padded = np.empty((b, n + 2))
    padded[:, 0] = controls[:, 0]
    padded[:, -1] = controls[:, 1]
    u = padded[:, 1:-1]
    u[:] = states
    square = np.empty_like(padded)
    update = np.empty((b, n))
    scratch = np.empty((b, n))
    adv = problem.config.dt / (4.0 * problem.dx)
    dif = problem.config.dt * problem.config.nu / (problem.dx * problem.dx)
    for _ in range(problem.config.K):
        np.multiply(padded, padded, out=square)
        np.subtract(square[:, :-2], square[:, 2:], out=update)
        update *= adv
        np.add(padded[:, 2:], padded[:, :-2], out=scratch)
        scratch -= u
        scratch -= u
        scratch *= dif
        update += scratch
        u += update
    return u.copy()


def periodic_laplacian(field_: np.ndarray, out: np.ndarray) -> np.ndarray:
    np.multiply(field_, -4.0, out=out)
    out[:, 1:, :] += field_[:, :-1, :]
    out[:, :1, :] += field_[:, -1:, :]
    out[:, :-1, :] += field_[:, 1:, :]
    out[:, -1:, :] += field_[:, :1, :]
    out[:, :, 1:] += field_[:, :, :-1]
    out[:, :, :1] += field_[:, :, -1:]
    out[:, :, :-1] += field_[:, :, 1:]
    out[:, :, -1:] += field_[:, :, :1]
    return out


def _fields(problem, controls):
    a, b = problem.region_a, problem.region_b
    two_t = 2.0 * (controls[:, 0:1] * a + controls[:, 2:3] * b)
    h = controls[:, 1:2] * a + controls[:, 3:4] * b
    return two_t.reshape(-1, *problem.grid_shape), h.reshape(-1, *problem.grid_shape)


def _potential(problem, phi, two_t, h, lap, out):
    np.multiply(phi, phi, out=out)
    out *= 4.0
    out += two_t
    out *= phi
    out += h
    periodic_laplacian(phi, lap)
    lap *= problem.config.gamma
    out -= lap
    return out


def allen_cahn_step(problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    two_t, h = _fields(problem, controls)
    phi = states.reshape(-1, *problem.grid_shape).copy()
    mu, lap = np.empty_like(phi), np.empty_like(phi)
    rate = -problem.config.M * problem.config.dt
    for _ in range(problem.config.K):
        _potential(problem, phi, two_t, h, lap, mu)
        mu *= rate
        phi += mu
    return phi.reshape(states.shape)


def cahn_hilliard_step(problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    two_t, h = _fields(problem, controls)
    phi = states.reshape(-1, *problem.grid_shape).copy()
    mu, lap, lap_mu = np.empty_like(phi), np.empty_like(phi), np.empty_like(phi)
    rate = problem.config.M * problem.config.dt
    for _ in range(problem.config.K):
        _potential(problem, phi, two_t, h, lap, mu)
        periodic_laplacian(mu, lap_mu)
        lap_mu *= rate
        phi += lap_mu
    return phi.reshape(states.shape)


REFERENCE = {"burgers": burgers_step, "allen_cahn": allen_cahn_step, "cahn_hilliard": cahn_hilliard_step}
