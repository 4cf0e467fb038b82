"""Kuramoto-Sivashinsky equation with distributed Gaussian actuators.

u_t + u u_x + u_xx + u_xxxx = sum_j b_j(x) a_j(t) on a periodic domain [0, L),
the classic chaotic PDE-control benchmark (chaotic for L >~ 22; L = 32 pi here,
as in Kassam & Trefethen 2005).  Pseudo-spectral in space (n points, real FFT,
no dealiasing, the Nyquist mode's derivative set to zero), ETDRK4 in time
(Cox & Matthews, with the Kassam-Trefethen contour-integral coefficients),
K substeps of length dt per control step; the control a_t is held constant over
a control step and enters the nonlinear part N(u) = -(u^2)_x / 2 + B a.

The state is the field at the grid points x_i = i L / n (cost weight dx = L / n).
ETDRK4 integrates the stiff linear part exactly, so it has no step-size
stability limit like explicit Euler's (``stability_limit()`` is None); its
accuracy is fourth order in dt: at dt = 0.25 one control step of a chaotic
state is off by ~1e-4 (max abs, on a field of size ~2), 16x less per halving
of dt (see tests/test_kuramoto_sivashinsky.py).

Batch invariance: every operation is a row-wise FFT (numpy's pocketfft
transforms each row on its own) or elementwise, so a row's result does not
depend on its batch; a test checks it bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import validation as v
from ..errors import ConfigError
from .base import Problem, QuadraticCost

# Points on the contour of the Kassam-Trefethen coefficient integrals.
CONTOUR_POINTS = 64
# Rows per FFT block, so that the ~10 work arrays of a block stay in cache.
BLOCK_ROWS = 256


@dataclass(frozen=True)
class KuramotoSivashinskyConfig:
    L: float = 32.0 * math.pi  # domain length
    n: int = 64  # grid points (even)
    dt: float = 0.25  # ETDRK4 substep
    K: int = 2  # substeps per control step (control step dt K = 0.5)
    T: int = 20  # control steps
    actuators: int = 4  # Gaussian footprints centred at (j + 1/2) L / actuators
    width: float = 4.0  # footprint standard deviation, in x units
    warmup: float = 0.0  # time run uncontrolled from cos(x/16)(1 + sin(x/16)) to give x0 (0: that smooth state itself)
    q: float = 1.0
    qT: float = 10.0
    r: float = 0.1

    def __post_init__(self) -> None:
        v.positive("L", self.L)
        v.positive_int("n", self.n, 8)
        if self.n % 2:
            raise ConfigError(f"n must be an even integer >= 8 (real FFT grid), got {self.n!r}")
        v.positive("dt", self.dt)
        v.positive_int("actuators", self.actuators)
        v.positive("width", self.width)
        v.non_negative("warmup", self.warmup)
        v.step_and_cost(self)

    def build(self) -> KuramotoSivashinsky:
        return KuramotoSivashinsky(self)


def etdrk4_coefficients(lin: np.ndarray, h: float, points: int = CONTOUR_POINTS) -> tuple[np.ndarray, ...]:
    """E, E2, Q, f1, f2, f3 of ETDRK4 for the diagonal linear part ``lin``, by Kassam-Trefethen contour means.

    The phi-functions (e^z - 1 - z ...)/z^k cancel catastrophically for small z;
    averaging them over a circle of radius 1 around each h lin avoids that.
    """
    e, e2 = np.exp(h * lin), np.exp(h * lin / 2.0)
    roots = np.exp(1j * np.pi * (np.arange(1, points + 1) - 0.5) / points)
    z = h * lin[:, None] + roots[None, :]
    q = h * np.real(np.mean((np.exp(z / 2.0) - 1.0) / z, axis=1))
    f1 = h * np.real(np.mean((-4.0 - z + np.exp(z) * (4.0 - 3.0 * z + z * z)) / z**3, axis=1))
    f2 = h * np.real(np.mean((2.0 + z + np.exp(z) * (z - 2.0)) / z**3, axis=1))
    f3 = h * np.real(np.mean((-4.0 - 3.0 * z - z * z + np.exp(z) * (4.0 - z)) / z**3, axis=1))
    return e, e2, q, f1, f2, f3


class KuramotoSivashinsky(Problem):
    Config = KuramotoSivashinskyConfig
    name = "kuramoto_sivashinsky"

    def __init__(self, config: KuramotoSivashinskyConfig) -> None:
        self.config = config
        n, length = config.n, config.L
        self.dx = length / n
        self.grid = np.arange(n) * self.dx
        self.n_x, self.n_u, self.horizon = n, config.actuators, config.T
        self.control_names = tuple(f"a{j + 1}" for j in range(config.actuators))
        self.wavenumbers = 2.0 * np.pi / length * np.arange(n // 2 + 1)
        k = self.wavenumbers
        self.linear = k**2 - k**4  # u_t = -u_xx - u_xxxx in Fourier space
        deriv = -0.5j * k
        deriv[-1] = 0.0  # Nyquist mode: its derivative is not representable on the grid
        self._deriv = deriv
        self._coef = etdrk4_coefficients(self.linear, config.dt)
        centres = (np.arange(config.actuators) + 0.5) * length / config.actuators
        gap = (self.grid[:, None] - centres[None, :] + length / 2.0) % length - length / 2.0  # periodic distance
        self.footprints = np.exp(-0.5 * (gap / config.width) ** 2)  # [n, n_u]
        self._footprints_hat = np.fft.rfft(self.footprints.T, axis=1)  # [n_u, n/2 + 1]
        self.goal = np.zeros(n)
        self.cost = QuadraticCost(config.q, config.qT, config.r, self.dx)
        start = np.cos(self.grid / 16.0) * (1.0 + np.sin(self.grid / 16.0))
        warm_steps = round(config.warmup / config.dt)
        self.x0 = self.advance(start[None, :], np.zeros((1, self.n_u)), warm_steps)[0]

    def stability_limit(self) -> None:
        """ETDRK4 treats the stiff linear part exactly: no explicit-scheme limit (accuracy wants dt <~ 0.25)."""

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """K ETDRK4 substeps of each row under its control held constant."""
        return self.advance(np.asarray(states, dtype=float), np.asarray(controls, dtype=float), self.config.K)

    def advance(self, states: np.ndarray, controls: np.ndarray, substeps: int) -> np.ndarray:
        """``substeps`` ETDRK4 steps of length dt, in blocks of rows."""
        out = np.empty_like(states)
        for start in range(0, states.shape[0], BLOCK_ROWS):
            rows = slice(start, start + BLOCK_ROWS)
            out[rows] = self._block(states[rows], controls[rows], substeps)
        return out

    def _block(self, u: np.ndarray, a: np.ndarray, substeps: int) -> np.ndarray:
        n = self.config.n
        e, e2, q, f1, f2, f3 = self._coef
        deriv = self._deriv
        # B a in Fourier space, [B, n/2 + 1]; summed elementwise (a BLAS product could depend on the batch).
        forcing = np.zeros((u.shape[0], e.shape[0]), complex)
        for j in range(self.n_u):
            forcing += a[:, j : j + 1] * self._footprints_hat[j]

        def nonlinear(vh: np.ndarray) -> np.ndarray:
            phys = np.fft.irfft(vh, n=n, axis=1)
            return deriv * np.fft.rfft(phys * phys, axis=1) + forcing

        vh = np.fft.rfft(u, axis=1)
        for _ in range(substeps):
            nv = nonlinear(vh)
            av = e2 * vh + q * nv
            na = nonlinear(av)
            bv = e2 * vh + q * na
            nb = nonlinear(bv)
            cv = e2 * av + q * (2.0 * nb - nv)
            nc = nonlinear(cv)
            vh = e * vh + nv * f1 + 2.0 * (na + nb) * f2 + nc * f3
        return np.fft.irfft(vh, n=n, axis=1)
