"""Viscous Burgers equation with Dirichlet boundary controls.

u_t + u u_x = nu u_xx on [-1, 1]; the two controls are the boundary values
u(-1) = U1 and u(1) = U2.  Conservative central advection
(u_{i+1}^2 - u_{i-1}^2) / (4 dx), 3-point diffusion, explicit Euler.

``kernel = "numba"`` (default) steps with the compiled kernel of
:mod:`.kernels`; ``kernel = "numpy"`` with :meth:`Burgers.step_numpy`, the
numpy formulas kept as its oracle (bit-identical results, slower).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import validation as v
from .base import Problem, QuadraticCost

KERNELS = ("numba", "numpy")

# Entries of one block of rows (see Burgers.step): 16 Ki doubles, ~0.5 MB of buffers.
BLOCK_ENTRIES = 1 << 14


@dataclass(frozen=True)
class BurgersConfig:
    n_nodes: int = 100  # interior grid nodes on [-1, 1]
    nu: float = 0.05  # viscosity
    dt: float = 0.002  # explicit-Euler substep
    K: int = 100  # substeps per control step
    T: int = 20  # control steps
    # the cost J = sum q dx |x - g|^2 + r |u|^2, terminal qT dx |x_T - g|^2, toward the flat goal_value
    q: float = 1.0
    qT: float = 20.0
    r: float = 0.02
    goal_value: float = -0.5
    kernel: str = "numba"  # numba: compiled (default); numpy: the oracle formulas

    def __post_init__(self) -> None:
        v.positive_int("n_nodes", self.n_nodes, 3)
        v.one_of("kernel", self.kernel, KERNELS)
        v.positive("nu", self.nu)
        v.positive("dt", self.dt)
        v.step_and_cost(self)
        v.stable_dt(self.dt, *self.dt_limit())

    def dt_limit(self) -> tuple[float, str]:
        """Linear stability of explicit Euler for the 3-point diffusion: dt <= dx^2 / (2 nu)."""
        dx = 2.0 / (self.n_nodes + 1)
        return dx * dx / (2.0 * self.nu), f"diffusion: dx^2 / (2 nu) with dx = {dx:.6g}, nu = {self.nu:g}"

    def state_size(self) -> int:
        """n_x, known before building (the memory check uses it)."""
        return self.n_nodes

    def build(self) -> Burgers:
        return Burgers(self)


class Burgers(Problem):
    Config = BurgersConfig
    name = "burgers"
    control_names = ("U1", "U2")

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
        return self.config.dt_limit()[0]

    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        if self.config.kernel == "numpy":
            return self.step_numpy(states, controls)
        from . import kernels  # numba is imported only when a compiled kernel runs

        states = np.ascontiguousarray(states, dtype=float)
        controls = np.ascontiguousarray(controls, dtype=float)
        return kernels.burgers(states, controls, self.config.K, self._adv, self._dif)

    def step_numpy(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """K explicit-Euler substeps of each row, in blocks of rows that stay in cache.

        Layout: a block of m rows is one contiguous [m, n + 2] array with the
        boundary values in columns 0 and n + 1.  Flattened, the stencil terms
        of entry k are k - 1 and k + 1 for every k in 1 .. m (n + 2) - 2, so each
        operation is one contiguous numpy call over the whole block (numpy pays
        ~0.3-0.5 us per row of a 2-D strided view).  The entries computed at
        boundary columns mix neighbouring rows and are junk; the boundary
        values are written back after every substep, before anything reads
        them.  Per interior cell the arithmetic is the original, in its order.
        """
        states = np.asarray(states, dtype=float)
        controls = np.asarray(controls, dtype=float)
        rows, n = states.shape
        width = n + 2
        out = np.empty((rows, n))
        block = max(1, min(rows, BLOCK_ENTRIES // width))
        buffers = [np.empty(block * width) for _ in range(2)] + [np.empty(block * width - 2) for _ in range(2)]
        for start in range(0, rows, block):
            stop = min(start + block, rows)
            m = stop - start
            padded, square, update, scratch = (buf[: buf.shape[0] - (block - m) * width] for buf in buffers)
            grid = padded.reshape(m, width)
            grid[:, 1:-1] = states[start:stop]
            self._substeps(padded, grid[:, :: n + 1], controls[start:stop], square, update, scratch)
            out[start:stop] = grid[:, 1:-1]
        return out

    def _substeps(self, padded, boundary, controls, square, update, scratch) -> None:
        """K substeps on the flat block ``padded``; ``boundary`` is its view of columns 0 and n + 1.

        Numpy calls take their output positionally and constants as 0-d
        arrays: with ~100 cells per row the call overhead is most of the cost.
        """
        add, sub, mul = np.add, np.subtract, np.multiply
        prev, here, nxt = padded[:-2], padded[1:-1], padded[2:]
        sq_prev, sq_next = square[:-2], square[2:]
        adv, dif = np.array(self._adv), np.array(self._dif)
        boundary[...] = controls  # U1, U2
        joins = boundary.shape[0] > 1  # a single row has no row joins, so no junk lands on its boundary
        for _ in range(self.config.K):
            mul(padded, padded, square)
            # -dt (u_{i+1}^2 - u_{i-1}^2) / (4 dx)
            sub(sq_prev, sq_next, update)
            mul(update, adv, update)
            # + dt nu (u_{i+1} - 2 u_i + u_{i-1}) / dx^2
            add(nxt, prev, scratch)
            sub(scratch, here, scratch)
            sub(scratch, here, scratch)
            mul(scratch, dif, scratch)
            add(update, scratch, update)
            add(here, update, here)
            if joins:
                boundary[...] = controls  # the junk of the row joins landed on U1, U2: write them back
