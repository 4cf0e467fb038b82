"""A bring-your-own-model example: heating a square plate to a target pattern.

    roilqr run examples.heat_plate:HeatPlate --set N=12 --backend serial

The 2-D heat equation  theta_t = kappa lap(theta) + sum_j u_j g_j(x, y)  on the
unit square with theta = 0 on the boundary (Dirichlet), on the N x N interior
nodes of a uniform grid (spacing h = 1 / (N + 1)), 5-point Laplacian, explicit
Euler with substep dt <= h^2 / (4 kappa).  The four controls are the powers of
heaters with Gaussian footprints g_j centred at (x, y) = (0.3, 0.3), (0.7, 0.3),
(0.3, 0.7), (0.7, 0.7).  A heater cannot take heat out: the model declares
the actuator limit u_min = 0 (``--set u_min=-inf`` lifts it, and
``--set u_max=...`` adds a power limit).  The plate starts
cold (theta = 0) and should reach the goal pattern: warm spots over heaters 1
and 4 ("diagonal") or a uniform temperature ("uniform").

The file is the whole protocol: a frozen ``Config`` dataclass whose fields are
the ``--set`` keys and whose ``build()`` returns the model, and a model class
with ``n_x``, ``n_u``, ``horizon``, ``x0``, ``goal``, ``cost`` and a batched
``step``.  ``grid_shape`` and ``control_names`` are optional and only used by
the plots; ``u_min`` / ``u_max`` are optional default actuator limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from roilqr_dist import validation as v
from roilqr_dist.errors import ConfigError
from roilqr_dist.problems import Problem, QuadraticCost

GOALS = ("diagonal", "uniform")
HEATERS = ((0.3, 0.3), (0.7, 0.3), (0.3, 0.7), (0.7, 0.7))  # (x, y) centres


@dataclass(frozen=True)
class HeatPlateConfig:
    N: int = 24  # interior nodes per side: n_x = N^2
    kappa: float = 1.0  # diffusivity
    tau: float = 0.005  # duration of one control step
    dt: float | None = None  # Euler substep; default: the largest stable one that divides tau (with a 10% margin)
    T: int = 20  # control steps in the horizon
    heater_width: float = 0.1  # standard deviation of each heater's Gaussian footprint
    heater_gain: float = 50.0  # peak heating rate per unit of control
    goal: str = "diagonal"  # diagonal | uniform
    goal_temperature: float = 1.0
    q: float = 1.0
    qT: float = 10.0
    r: float = 1e-3

    def __post_init__(self) -> None:
        v.positive_int("N", self.N, 3)
        for name in ("kappa", "tau", "heater_width", "heater_gain", "goal_temperature", "r"):
            v.positive(name, getattr(self, name))
        v.positive_int("T", self.T)
        v.non_negative("q", self.q)
        v.non_negative("qT", self.qT)
        v.one_of("goal", self.goal, GOALS)
        if self.dt is not None:
            v.positive("dt", self.dt)
            v.stable_dt(
                self.dt, self.stability_limit(), f"h^2 / (4 kappa) with h = {self.h:.6g}, kappa = {self.kappa:g}"
            )
            if self.dt > self.tau:
                raise ConfigError(f"dt = {self.dt:g} is longer than the control step tau = {self.tau:g}")

    @property
    def h(self) -> float:
        return 1.0 / (self.N + 1)

    def stability_limit(self) -> float:
        return self.h * self.h / (4.0 * self.kappa)

    def state_size(self) -> int:
        """n_x, declared before building: the memory check refuses a plate too large for this machine up front."""
        return self.N * self.N

    def substeps(self) -> tuple[int, float]:
        """(K, dt): K Euler substeps of length dt = tau / K, with dt <= the requested or stable substep."""
        longest = self.dt if self.dt is not None else 0.9 * self.stability_limit()
        k = max(1, math.ceil(self.tau / longest - 1e-12))
        return k, self.tau / k

    def build(self) -> HeatPlate:
        return HeatPlate(self)


class HeatPlate(Problem):
    """Four heaters on a plate with cold edges; states are the N x N interior temperatures, row-major (i = y, j = x)."""

    Config = HeatPlateConfig
    name = "heat_plate"
    control_names = ("heater 1", "heater 2", "heater 3", "heater 4")
    u_min = 0.0  # heaters, not coolers (the u_min field overrides it)

    def __init__(self, config: HeatPlateConfig) -> None:
        self.config = config
        n, h = config.N, config.h
        self.grid_shape = (n, n)
        self.n_x, self.n_u, self.horizon = n * n, len(HEATERS), config.T
        coords = (np.arange(n) + 1) * h
        y, x = np.meshgrid(coords, coords, indexing="ij")  # field[i, j] sits at (x_j, y_i)
        bumps = np.stack(
            [np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2.0 * config.heater_width**2)) for cx, cy in HEATERS]
        )
        self.footprints = config.heater_gain * bumps  # [n_u, N, N] heating rate per unit control
        if config.goal == "diagonal":
            wide = [
                np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2.0 * (1.5 * config.heater_width) ** 2))
                for cx, cy in (HEATERS[0], HEATERS[3])
            ]
            goal = config.goal_temperature * (wide[0] + wide[1])
        else:
            goal = np.full((n, n), config.goal_temperature)
        self.goal = goal.reshape(-1)
        self.x0 = np.zeros(n * n)
        self.cost = QuadraticCost(config.q, config.qT, config.r, h * h)
        self.substeps, self.dt = config.substeps()

    def stability_limit(self) -> float:
        return self.config.stability_limit()

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        n = self.config.N
        theta = states.reshape(-1, n, n).copy()
        # Heating rate, constant over the control step.  Summed heater by heater
        # (not a matrix product) so that a row's result never depends on the batch.
        source = controls[:, 0, None, None] * self.footprints[0]
        for j in range(1, self.n_u):
            source += controls[:, j, None, None] * self.footprints[j]
        source *= self.dt
        diffusion = self.dt * self.config.kappa / (self.config.h**2)
        lap = np.empty_like(theta)
        for _ in range(self.substeps):
            # 5-point Laplacian with theta = 0 outside the interior nodes
            np.multiply(theta, -4.0, out=lap)
            lap[:, 1:, :] += theta[:, :-1, :]
            lap[:, :-1, :] += theta[:, 1:, :]
            lap[:, :, 1:] += theta[:, :, :-1]
            lap[:, :, :-1] += theta[:, :, 1:]
            lap *= diffusion
            theta += lap
            theta += source
        return theta.reshape(states.shape)
