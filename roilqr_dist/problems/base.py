"""The simulator protocol every problem implements.

A problem is a discrete-time system x_{t+1} = f(x_t, u_t) with a quadratic
tracking cost.  The solver only ever calls :meth:`Problem.step` on batches, so
a simulator is a black box that maps states ``[B, n_x]`` and controls
``[B, n_u]`` to next states ``[B, n_x]``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class QuadraticCost:
    """J = sum_{t<T} [q w |x_t - g|^2 + r |u_t|^2] + qT w |x_T - g|^2 (no 1/2 factors)."""

    q: float
    q_terminal: float
    r: float
    cell_volume: float


class Problem(ABC):
    """A batched black-box simulator with its initial state, goal and cost.

    Subclasses name their frozen settings dataclass as ``Config`` (whose
    ``build()`` returns the model), set ``n_x``, ``n_u``, ``horizon``, ``x0``,
    ``goal`` and ``cost`` in ``__init__`` and implement :meth:`step`.  Optional,
    for plots and files: ``control_names`` (n_u strings), ``grid_shape``
    (row-major field shape) or ``grid`` (1-D coordinates).
    """

    Config: type
    name: str = "problem"
    control_names: tuple[str, ...] | None = None
    n_x: int
    n_u: int
    horizon: int
    x0: np.ndarray
    goal: np.ndarray
    cost: QuadraticCost

    @abstractmethod
    def step(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """Advance each row of ``states`` [B, n_x] by one control step under ``controls`` [B, n_u]."""

    def stability_limit(self) -> float | None:
        """Largest stable substep length of the explicit scheme, or None if not applicable."""
        return None
