"""Viscous Burgers equation with Dirichlet boundary controls.

u_t + u u_x = nu u_xx on [-1, 1]; the two controls are the boundary values
u(-1) = U1 and u(1) = U2.  Conservative central advection
(u_{i+1}^2 - u_{i-1}^2) / (4 dx), 3-point diffusion, explicit Euler.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import validation as v
from .base import Problem, QuadraticCost


@dataclass(frozen=True)
class BurgersConfig:
    n_nodes: int = 100
    nu: float = 0.05
    dt: float = 0.002
    K: int = 100
    T: int = 20
    q: float = 1.0
    qT: float = 20.0
    r: float = 0.02
    goal_value: float = -0.5

    def __post_init__(self) -> None:
        v.positive_int("n_nodes", self.n_nodes, 3)
        v.positive("nu", self.nu)
        v.positive("dt", self.dt)
        v.positive_int("K", self.K)
        v.positive_int("T", self.T)
        v.non_negative("q", self.q)
        v.non_negative("qT", self.qT)
        v.positive("r", self.r)
        dx = 2.0 / (self.n_nodes + 1)
        v.stable_dt(self.dt, dx * dx / (2.0 * self.nu), f"diffusion: dx^2 / (2 nu) with dx = {dx:.6g}, nu = {self.nu:g}")

    def build(self) -> "Burgers":
        return Burgers(self)


class Burgers(Problem):
    name = "burgers"

    def __init__(self, config: BurgersConfig) -> None:
        self.config = config
        n = config.n_nodes
        self.dx = 2.0 / (n + 1)
        self.grid = -1.0 + (np.arange(n) + 1) * self.dx
        self.n_x, self.n_u, self.horizon = n, 2, config.T
        self.x0 = np.sin(np.pi * self.grid)
        self.goal = np.full(n, config.goal_value)
        self.cost = QuadraticCost(config.q, config.qT, config.r, self.dx)
        self._adv = config.dt / (4.0 * self.dx)
        self._dif = config.dt * config.nu / (self.dx * self.dx)

    def stability_limit(self) -> float:
        return self.dx * self.dx / (2.0 * self.config.nu)

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        b, n = states.shape
        padded = np.empty((b, n + 2))
        padded[:, 0] = controls[:, 0]
        padded[:, -1] = controls[:, 1]
        u = padded[:, 1:-1]
        u[:] = states
        square = np.empty_like(padded)
        update = np.empty((b, n))
        scratch = np.empty((b, n))
        for _ in range(self.config.K):
            np.multiply(padded, padded, out=square)
            # -dt (u_{i+1}^2 - u_{i-1}^2) / (4 dx)
            np.subtract(square[:, :-2], square[:, 2:], out=update)
            update *= self._adv
            # + dt nu (u_{i+1} - 2 u_i + u_{i-1}) / dx^2
            np.add(padded[:, 2:], padded[:, :-2], out=scratch)
            scratch -= u
            scratch -= u
            scratch *= self._dif
            update += scratch
            u += update
        return u.copy()
