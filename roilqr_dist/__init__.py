"""roilqr_dist: the numerical core of RO-ILQR (pure numpy/scipy/pyarrow, no Ray)."""

from .backend import RolloutBackend, SerialBackend
from .config import RunConfig, SolverConfig, resolve
from .errors import ConfigError, EmptyBasisError, RoilqrError, SimulationError
from .solver import IterationRecord, LoopState, SolveResult, initial_controls, solve

__version__ = "0.1.0"

__all__ = [
    "RolloutBackend",
    "SerialBackend",
    "RunConfig",
    "SolverConfig",
    "resolve",
    "ConfigError",
    "EmptyBasisError",
    "RoilqrError",
    "SimulationError",
    "IterationRecord",
    "LoopState",
    "SolveResult",
    "initial_controls",
    "solve",
]
