"""The built-in benchmark problems, by name."""

from __future__ import annotations

from .base import Problem, QuadraticCost
from .burgers import Burgers, BurgersConfig
from .phase_field import AllenCahn, AllenCahnConfig, CahnHilliard, CahnHilliardConfig

PROBLEM_CONFIGS = {
    "burgers": BurgersConfig,
    "allen_cahn": AllenCahnConfig,
    "cahn_hilliard": CahnHilliardConfig,
}

__all__ = [
    "PROBLEM_CONFIGS",
    "Problem",
    "QuadraticCost",
    "Burgers",
    "BurgersConfig",
    "AllenCahn",
    "AllenCahnConfig",
    "CahnHilliard",
    "CahnHilliardConfig",
]
