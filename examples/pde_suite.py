"""Kuramoto-Sivashinsky set up the way public PDE-control benchmark suites set it up (a bring-your-own model).

    roilqr run examples.pde_suite:KSSuite --backend serial
    roilqr run examples.pde_suite:KSSuite --set actuators=8 --set T=30

u_t + u u_x + u_xx + u_xxxx = sum_j chi_j(x) a_j(t) on [0, L), L = 32 pi, with
*box-shaped* (indicator) actuator supports chi_j, each ``support`` of the
domain wide and evenly spaced, collocation states at n grid points (cell
weight 1 in the cost, as the suites sum over states), pseudo-spectral ETDRK4
with ``substeps`` steps of ``dt`` per control step (the suites' sample time
~0.5), q = qT = r = 1, goal 0, and a smooth initial state of random amplitude
(three low Fourier modes with N(0, 1) coefficients from ``ic_seed``).

The solver's built-in ``kuramoto_sivashinsky`` uses smooth Gaussian actuators,
a cell weight dx and a fixed initial state; the box supports here excite
every wavenumber, and the many short substeps make each control step a long,
strongly nonlinear map.  This model is the hard member of the family in
``benchmarks/family.py`` (the RO-ILQR answer is checked against L-BFGS-B).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from roilqr_dist import validation as v
from roilqr_dist.errors import ConfigError
from roilqr_dist.problems import Problem, QuadraticCost
from roilqr_dist.problems.kuramoto_sivashinsky import etdrk4_coefficients


@dataclass(frozen=True)
class KSSuiteConfig:
    L: float = 32.0 * math.pi
    n: int = 64  # collocation points (even)
    dt: float = 0.005  # ETDRK4 step
    substeps: int = 99  # ETDRK4 steps per control step
    T: int = 20
    actuators: int = 4
    support: float = 0.1  # width of each box support, as a fraction of L
    ic_seed: int = 0  # the initial state's random amplitudes
    q: float = 1.0
    qT: float = 1.0
    r: float = 1.0

    def __post_init__(self) -> None:
        v.positive("L", self.L)
        v.positive_int("n", self.n, 8)
        if self.n % 2:
            raise ConfigError(f"n must be an even integer >= 8, got {self.n!r}")
        v.positive("dt", self.dt)
        for name in ("substeps", "T", "actuators"):
            v.positive_int(name, getattr(self, name))
        if not 0.0 < self.support <= 1.0 / self.actuators:
            raise ConfigError(f"support must be in (0, 1/actuators], got {self.support!r}")
        v.positive_int("ic_seed", self.ic_seed, 0)
        v.non_negative("q", self.q)
        v.non_negative("qT", self.qT)
        v.positive("r", self.r)

    def state_size(self) -> int:
        return self.n

    def build(self) -> KSSuite:
        return KSSuite(self)


class KSSuite(Problem):
    Config = KSSuiteConfig
    name = "ks_suite"

    def __init__(self, config: KSSuiteConfig) -> None:
        self.config = config
        n, length = config.n, config.L
        self.grid = np.arange(n) * length / n
        self.n_x, self.n_u, self.horizon = n, config.actuators, config.T
        self.control_names = tuple(f"a{j + 1}" for j in range(config.actuators))
        k = 2.0 * np.pi / length * np.arange(n // 2 + 1)
        self._deriv = -0.5j * k
        self._deriv[-1] = 0.0
        self._coef = etdrk4_coefficients(k**2 - k**4, config.dt)
        centres = (np.arange(config.actuators) + 0.5) * length / config.actuators
        gap = (self.grid[:, None] - centres[None, :] + length / 2.0) % length - length / 2.0
        self.supports = (np.abs(gap) <= 0.5 * config.support * length).astype(float)  # [n, n_u] indicators
        self._supports_hat = np.fft.rfft(self.supports.T, axis=1)
        rng = np.random.default_rng(config.ic_seed)
        coef = rng.standard_normal((3, 2))
        phase = 2.0 * np.pi * self.grid / length
        self.x0 = sum(c * np.cos((m + 1) * phase) + s * np.sin((m + 1) * phase) for m, (c, s) in enumerate(coef))
        self.goal = np.zeros(n)
        self.cost = QuadraticCost(config.q, config.qT, config.r, 1.0)

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        u, a = np.asarray(states, dtype=float), np.asarray(controls, dtype=float)
        n = self.config.n
        e, e2, q, f1, f2, f3 = self._coef
        forcing = np.zeros((u.shape[0], e.shape[0]), complex)
        for j in range(self.n_u):  # elementwise, so a row's result does not depend on its batch
            forcing += a[:, j : j + 1] * self._supports_hat[j]

        def nonlinear(vh: np.ndarray) -> np.ndarray:
            phys = np.fft.irfft(vh, n=n, axis=1)
            return self._deriv * np.fft.rfft(phys * phys, axis=1) + forcing

        vh = np.fft.rfft(u, axis=1)
        for _ in range(self.config.substeps):
            nv = nonlinear(vh)
            av = e2 * vh + q * nv
            na = nonlinear(av)
            bv = e2 * vh + q * na
            nb = nonlinear(bv)
            cv = e2 * av + q * (2.0 * nb - nv)
            nc = nonlinear(cv)
            vh = e * vh + nv * f1 + 2.0 * (na + nb) * f2 + nc * f3
        return np.fft.irfft(vh, n=n, axis=1)
