"""The built-in benchmark problems, by name.

Each follows the same protocol as a user's model (see :mod:`roilqr_dist.custom`):
a class with a frozen ``Config`` dataclass (``build()`` returns the model),
``control_names`` and ``grid`` or ``grid_shape``.  Adding a PDE is one module
plus one line in :data:`PROBLEMS`.
"""

from __future__ import annotations

import numpy as np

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


def prewarm() -> list[str]:
    """Compile (or load from the cache) every numba kernel variant: each built-in problem in 2-D and 3-D, and the
    rollouts' row-wise kernels (:mod:`roilqr_dist.rowwise`), one row and a threaded batch.

    The deploy files run this once at image or node set-up time
    (``python -c "from roilqr_dist.problems import prewarm; prewarm()"``)
    so that no run pays the compile cost.  Returns the problems stepped.
    """
    from . import kernels  # numba (about 0.5 s to import) only where a compiled kernel runs

    saved, kernels.PARALLEL_MIN_WORK = kernels.PARALLEL_MIN_WORK, 0  # tiny batches, through the threaded variants
    done = []
    try:
        for name, overrides in (
            ("burgers", {}),
            ("allen_cahn", {}),
            ("cahn_hilliard", {}),
            ("allen_cahn", {"dim": 3, "N": 4}),
            ("cahn_hilliard", {"dim": 3, "N": 4}),
        ):
            problem = PROBLEM_CONFIGS[name](**overrides).build()
            for rows in (1, 2):
                problem.step(np.repeat(problem.x0[None], rows, axis=0), np.zeros((rows, problem.n_u)))
            done.append(f"{name} dim={overrides.get('dim', 1 if name == 'burgers' else 2)}")
    finally:
        kernels.PARALLEL_MIN_WORK = saved
    from .. import rowwise

    rowwise.warm()  # the rollouts' projection, lift and norms, one row and a threaded batch
    done.append("rowwise")
    return done


__all__ = [
    "PROBLEMS",
    "PROBLEM_CONFIGS",
    "prewarm",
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
