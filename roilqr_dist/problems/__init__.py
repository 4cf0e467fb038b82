"""The built-in benchmark problems, by name.

Each follows the same protocol as a user's model (see :mod:`roilqr_dist.custom`):
a class with a frozen ``Config`` dataclass (``build()`` returns the model),
``control_names`` and ``grid`` or ``grid_shape``.  Adding a PDE is one module
plus one line in :data:`PROBLEMS`.
"""

from __future__ import annotations

from .base import Problem, QuadraticCost
from .burgers import Burgers, BurgersConfig
from .kuramoto_sivashinsky import KuramotoSivashinsky, KuramotoSivashinskyConfig
from .phase_field import AllenCahn, AllenCahnConfig, CahnHilliard, CahnHilliardConfig

PROBLEMS: dict[str, type[Problem]] = {
    "burgers": Burgers,
    "allen_cahn": AllenCahn,
    "cahn_hilliard": CahnHilliard,
    "kuramoto_sivashinsky": KuramotoSivashinsky,
}
PROBLEM_CONFIGS = {name: cls.Config for name, cls in PROBLEMS.items()}

__all__ = [
    "PROBLEMS",
    "PROBLEM_CONFIGS",
    "Problem",
    "QuadraticCost",
    "Burgers",
    "BurgersConfig",
    "AllenCahn",
    "AllenCahnConfig",
    "CahnHilliard",
    "CahnHilliardConfig",
    "KuramotoSivashinsky",
    "KuramotoSivashinskyConfig",
]
