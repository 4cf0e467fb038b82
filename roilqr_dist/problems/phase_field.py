"""Allen-Cahn and Cahn-Hilliard phase-field models on a periodic N x N grid.

Free energy F = phi^4 + T phi^2 + h phi, so dF/dphi = 4 phi^3 + 2 T phi + h.
The four controls (T_A, h_A, T_B, h_B) act on region A (cells whose goal is
+1) and region B (goal -1).  Grid spacing 1, 5-point periodic Laplacian,
states flattened row-major from the [N, N] grid indexed (i, j).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import validation as v
from ..errors import ConfigError
from .base import Problem, QuadraticCost

GOALS = ("bands", "checkerboard")


def goal_pattern(kind: str, n: int, width: int) -> np.ndarray:
    """+1/-1 goal field [N, N]: vertical bands of ``width`` columns or blocks of ``width`` squared."""
    i, j = np.indices((n, n))
    if kind == "bands":
        plus = (j // width) % 2 == 0
    elif kind == "checkerboard":
        plus = ((i // width) + (j // width)) % 2 == 0
    else:  # pragma: no cover - configs validate first
        raise ConfigError(f"goal must be one of {', '.join(GOALS)}; got {kind!r}")
    return np.where(plus, 1.0, -1.0)


def goal_width(kind: str, n: int, bands_divisor: int) -> int:
    """Band width floor(N / bands_divisor) or block width floor(N / 5); refuse a grid too small for it."""
    divisor = bands_divisor if kind == "bands" else 5
    if n // divisor < 1:
        raise ConfigError(f"N must be >= {divisor} for goal = {kind} (width floor(N/{divisor}) >= 1), got {n}")
    return n // divisor


def periodic_laplacian(field_: np.ndarray, out: np.ndarray) -> np.ndarray:
    """5-point Laplacian of ``field_`` [B, N, N] with periodic wrap, written into ``out``.

    The sum order (-4 phi, i-1, i+1, j-1, j+1) is the same for every cell, so a
    batch row gives bit-identical results whatever batch it travels in.
    """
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


class PhaseField(Problem):
    """Shared grid, regions, controls and chemical potential of both models."""

    def __init__(self, config: "AllenCahnConfig | CahnHilliardConfig", goal_width: int, x0_value: float) -> None:
        self.config = config
        n = config.N
        self.grid_shape = (n, n)
        goal = goal_pattern(config.goal, n, goal_width)
        self.goal = goal.reshape(-1)
        self.region_a = (self.goal > 0).astype(float)
        self.region_b = 1.0 - self.region_a
        self.n_x, self.n_u, self.horizon = n * n, 4, config.T
        self.x0 = np.full(n * n, x0_value)
        self.cost = QuadraticCost(config.q, config.qT, config.r, 1.0)

    def _fields(self, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-cell 2T and h [B, N, N], constant over one control step."""
        a, b = self.region_a, self.region_b
        two_t = 2.0 * (controls[:, 0:1] * a + controls[:, 2:3] * b)
        h = controls[:, 1:2] * a + controls[:, 3:4] * b
        return two_t.reshape(-1, *self.grid_shape), h.reshape(-1, *self.grid_shape)

    def _potential(self, phi, two_t, h, lap, out):
        """mu = 4 phi^3 + 2 T phi + h - gamma lap(phi), written into ``out``."""
        np.multiply(phi, phi, out=out)
        out *= 4.0
        out += two_t
        out *= phi
        out += h
        periodic_laplacian(phi, lap)
        lap *= self.config.gamma
        out -= lap
        return out


@dataclass(frozen=True)
class AllenCahnConfig:
    N: int = 50
    M: float = 1.0
    gamma: float = 0.5
    dt: float = 0.01
    K: int = 20
    T: int = 10
    q: float = 1.0
    qT: float = 10.0
    r: float | None = None  # default 10 (N/50)^2, resolved in __post_init__
    goal: str = "bands"

    def __post_init__(self) -> None:
        v.positive_int("N", self.N, 2)
        for name in ("M", "gamma", "dt"):
            v.positive(name, getattr(self, name))
        v.positive_int("K", self.K)
        v.positive_int("T", self.T)
        v.non_negative("q", self.q)
        v.non_negative("qT", self.qT)
        v.one_of("goal", self.goal, GOALS)
        if self.r is None:
            object.__setattr__(self, "r", 10.0 * (self.N / 50) ** 2)
        v.positive("r", self.r)
        v.stable_dt(self.dt, 1.0 / (4.0 * self.M * self.gamma), f"Laplacian: 1 / (4 M gamma) with M = {self.M:g}, gamma = {self.gamma:g}")
        goal_width(self.goal, self.N, 10)

    def build(self) -> "AllenCahn":
        return AllenCahn(self)


class AllenCahn(PhaseField):
    """phi_t = -M (4 phi^3 + 2 T phi + h - gamma lap phi)."""

    name = "allen_cahn"

    def __init__(self, config: AllenCahnConfig) -> None:
        super().__init__(config, goal_width(config.goal, config.N, 10), -1.0)

    def stability_limit(self) -> float:
        return 1.0 / (4.0 * self.config.M * self.config.gamma)

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        two_t, h = self._fields(controls)
        phi = states.reshape(-1, *self.grid_shape).copy()
        mu, lap = np.empty_like(phi), np.empty_like(phi)
        rate = -self.config.M * self.config.dt
        for _ in range(self.config.K):
            self._potential(phi, two_t, h, lap, mu)
            mu *= rate
            phi += mu
        return phi.reshape(states.shape)


@dataclass(frozen=True)
class CahnHilliardConfig:
    N: int = 20
    M: float = 1.0
    gamma: float = 1.0
    dt: float = 0.0025
    K: int = 100
    T: int = 10
    q: float = 1.0
    qT: float = 10.0
    r: float | None = None  # default 3 (N/20)^2, resolved in __post_init__
    goal: str = "bands"

    def __post_init__(self) -> None:
        v.positive_int("N", self.N, 2)
        for name in ("M", "gamma", "dt"):
            v.positive(name, getattr(self, name))
        v.positive_int("K", self.K)
        v.positive_int("T", self.T)
        v.non_negative("q", self.q)
        v.non_negative("qT", self.qT)
        v.one_of("goal", self.goal, GOALS)
        goal_width(self.goal, self.N, 4)
        if self.r is None:
            object.__setattr__(self, "r", 3.0 * (self.N / 20) ** 2)
        v.positive("r", self.r)
        v.stable_dt(self.dt, 1.0 / (32.0 * self.M * self.gamma), f"biharmonic: 1 / (32 M gamma) with M = {self.M:g}, gamma = {self.gamma:g}")

    def build(self) -> "CahnHilliard":
        return CahnHilliard(self)


class CahnHilliard(PhaseField):
    """phi_t = M lap(4 phi^3 + 2 T phi + h - gamma lap phi); conserves the mean of phi."""

    name = "cahn_hilliard"

    def __init__(self, config: CahnHilliardConfig) -> None:
        super().__init__(config, goal_width(config.goal, config.N, 4), 0.0)

    def stability_limit(self) -> float:
        return 1.0 / (32.0 * self.config.M * self.config.gamma)

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        two_t, h = self._fields(controls)
        phi = states.reshape(-1, *self.grid_shape).copy()
        mu, lap, lap_mu = np.empty_like(phi), np.empty_like(phi), np.empty_like(phi)
        rate = self.config.M * self.config.dt
        for _ in range(self.config.K):
            self._potential(phi, two_t, h, lap, mu)
            periodic_laplacian(mu, lap_mu)
            lap_mu *= rate
            phi += lap_mu
        return phi.reshape(states.shape)
