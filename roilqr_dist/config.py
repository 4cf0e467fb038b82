"""Typed, validated solver configuration, presets, and the run-config resolver.

A run is configured in layers, later ones winning: the preset, a TOML file,
``--set key=value`` pairs, then explicit CLI flags.  Keys are flat: every
problem field and every solver field has a unique name, so ``--set N=32`` and
``--set max_iter=50`` need no section prefix.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import custom as _custom
from . import limits as lim
from . import ram
from . import validation as v
from .errors import ConfigError
from .problems import PROBLEM_CONFIGS

BASES = ("pod", "identity")
LINE_SEARCHES = ("best", "first")
EXPANDING_STEPS = tuple(2.0**e for e in range(2, -11, -1))  # 4, 2, 1, ..., 2^-10
PAPER_STEPS = tuple(2.0**e for e in range(0, -11, -1))  # 1, ..., 2^-10


@dataclass(frozen=True)
class SolverConfig:
    """RO-ILQR settings.  Defaults are the measured-best ones (see README); ``preset = paper`` gives the paper's."""

    basis: str = "pod"
    energy: float = 1.0 - 1e-7
    snapshots_include_goal: bool = True
    max_modes: int = 0  # 0: no cap
    pairs: int = 0  # antithetic perturbation pairs per step; 0: p + n_u
    sigma: float = 1e-4
    max_iter: int = 100
    tol: float = 1e-4  # Gamma: stop when cost_m / cost_{m-1} >= 1 - tol
    # The full-order certificate (roilqr_dist.certificate): "converged" only when the relative gap the
    # full gradient predicts, 1/2 g^T H^-1 g / (rho J) with rho the secant's self-scaling, is at most gtol;
    # checked when the decrease test would stop. On the family of benchmarks/family.py, 2e-5 keeps every
    # certified answer within 2.7e-5 of its basin's L-BFGS-B optimum (docs/certificate.md).
    gtol: float = 2e-5
    refine: bool = True  # when the check fails, take its full-order step dU = -H^-1 g and go on
    steps: tuple[float, ...] = EXPANDING_STEPS
    line_search: str = "best"  # best admissible of the batch, or the first (largest) admissible
    armijo: float = 1e-4
    mu_init: float = 1e-6
    mu_min: float = 1e-9
    mu_max: float = 1e10
    mu_factor: float = 10.0
    seed: int = 0
    init: str = "random"  # random | zeros | path to a .npy/.npz control sequence
    init_std: float = 0.1
    adapt: bool = True  # enlarge the snapshot set when the model's predictions fail (roilqr_dist.adaptive)
    trust: float = 0.5  # a model is trusted when actual / predicted decrease at eps = 1 >= trust
    memory: int = 20  # most remembered trajectories in the snapshot set
    holdout: int = 1  # extra perturbation pairs per step held back to measure the identification residual
    preset: str = "default"
    # Actuator limits (see roilqr_dist.limits): a number for every control or a list of n_u; None = the model's
    # default (unbounded).
    u_min: float | tuple[float, ...] | None = None
    u_max: float | tuple[float, ...] | None = None

    def limits(self, problem) -> lim.Limits:
        """The run's actuator limits: the u_min / u_max fields over ``problem``'s own defaults."""
        return lim.resolve(problem, self.u_min, self.u_max)

    def __post_init__(self) -> None:
        for name in lim.FIELDS:
            object.__setattr__(self, name, lim.coerce(name, getattr(self, name)))
        v.one_of("basis", self.basis, BASES)
        v.one_of("line_search", self.line_search, LINE_SEARCHES)
        v.one_of("preset", self.preset, PRESETS)
        if not (0.0 < self.energy <= 1.0):
            raise ConfigError(f"energy must be in (0, 1], got {self.energy!r}")
        if not isinstance(self.snapshots_include_goal, bool):
            raise ConfigError(f"snapshots_include_goal must be true or false, got {self.snapshots_include_goal!r}")
        v.positive_int("max_modes", self.max_modes, 0)
        v.positive_int("pairs", self.pairs, 0)
        v.positive("sigma", self.sigma)
        v.positive_int("max_iter", self.max_iter, 0)
        if not (0.0 <= self.tol < 1.0):
            raise ConfigError(f"tol must be in [0, 1), got {self.tol!r}")
        if not self.steps or not all(isinstance(s, float) and math.isfinite(s) and s > 0 for s in self.steps):
            raise ConfigError(f"steps must be a non-empty list of numbers > 0, got {self.steps!r}")
        if not (isinstance(self.gtol, float) and 0.0 < self.gtol < 1.0):
            raise ConfigError(f"gtol must be a number in (0, 1), got {self.gtol!r}")
        if not isinstance(self.refine, bool):
            raise ConfigError(f"refine must be true or false, got {self.refine!r}")
        if not (0.0 <= self.armijo < 1.0):
            raise ConfigError(f"armijo must be in [0, 1), got {self.armijo!r}")
        for name in ("mu_init", "mu_min", "mu_max"):
            v.non_negative(name, getattr(self, name))
        if self.mu_factor <= 1.0:
            raise ConfigError(f"mu_factor must be > 1, got {self.mu_factor!r}")
        v.positive_int("seed", self.seed, 0)
        v.positive("init_std", self.init_std)
        if not isinstance(self.adapt, bool):
            raise ConfigError(f"adapt must be true or false, got {self.adapt!r}")
        if not (isinstance(self.trust, (int, float)) and 0.0 < self.trust < 1.0):
            raise ConfigError(f"trust must be a number in (0, 1), got {self.trust!r}")
        v.positive_int("memory", self.memory, 0)
        v.positive_int("holdout", self.holdout, 0)
        if self.init not in ("random", "zeros") and Path(self.init).suffix not in (".npy", ".npz"):
            raise ConfigError(
                f"init must be random, zeros or a path to a .npy/.npz control sequence; got {self.init!r}"
            )


PRESET_VALUES: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {
        "energy": 0.99999,
        "snapshots_include_goal": False,
        "steps": PAPER_STEPS,
        "line_search": "first",
        "adapt": False,
        "holdout": 0,
        "refine": False,
        "preset": "paper",
    },
}
PRESETS = tuple(PRESET_VALUES)  # "default", "paper"


@dataclass(frozen=True)
class RunConfig:
    """What to solve and how: a problem name, its config, and the solver config."""

    problem: str
    problem_config: Any
    solver: SolverConfig = field(default_factory=SolverConfig)

    def build_problem(self):
        return self.problem_config.build()

    def limits(self, problem=None) -> lim.Limits:
        """The run's actuator limits: the u_min / u_max fields over the model's own defaults."""
        return self.solver.limits(problem if problem is not None else self.build_problem())

    def to_dict(self) -> dict[str, Any]:
        return {
            "problem": self.problem,
            "problem_config": dataclasses.asdict(self.problem_config),
            "solver": lim.json_safe(dataclasses.asdict(self.solver)),
        }


def _coerce(name: str, hint: Any, value: Any) -> Any:
    """Turn a TOML/CLI value into the field's declared type, or explain why not."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union or type(hint).__name__ == "UnionType":
        inner = [a for a in args if a is not type(None)]
        return None if value is None else _coerce(name, inner[0], value)
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{name} must be true or false, got {value!r}")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{name} must be a string, got {value!r}")
    if origin is tuple:
        items = value if isinstance(value, (list, tuple)) else [value]
        return tuple(_coerce(name, args[0], item) for item in items)
    return value  # pragma: no cover


def _field_hints(cls) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def parse_value(text: str) -> Any:
    """Parse a --set value as TOML (numbers, booleans, lists), falling back to a bare string."""
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(pairs: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set takes key=value, got {pair!r}")
        out[key.strip()] = parse_value(text.strip())
    return out


def load_toml(path: str | Path) -> dict[str, Any]:
    """Flat keys, or keys under [problem] and [solver] tables."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config: no such file {str(path)!r}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {path}: not valid TOML ({exc})") from None
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if key in ("problem", "solver") and isinstance(value, dict):
            flat.update(value)
        else:
            flat[key] = value
    return flat


def resolve(problem: str, overrides: Mapping[str, Any] = ()) -> RunConfig:
    """Build a validated RunConfig from a problem name and flat key/value overrides.

    ``problem`` is a built-in name or the import path ``pkg.module:ClassName``
    of a user's model (see :mod:`roilqr_dist.custom`), whose ``Config``
    dataclass fields are then the problem keys.
    """
    custom = None
    if _custom.is_import_path(problem):
        custom = _custom
        problem_cls = custom.config_class(problem)
    elif problem not in PROBLEM_CONFIGS:
        raise ConfigError(
            f"unknown problem {problem!r}; choose one of {', '.join(PROBLEM_CONFIGS)}, or give pkg.module:ClassName "
            "of your own model"
        )
    else:
        problem_cls = PROBLEM_CONFIGS[problem]
    overrides = dict(overrides)
    try:
        problem_hints = _field_hints(problem_cls)
    except Exception as exc:  # a user's Config with unresolvable annotations
        raise ConfigError(
            f"{problem}: cannot read the field types of {problem_cls.__name__} ({type(exc).__name__}: {exc})"
        ) from None
    solver_hints = _field_hints(SolverConfig)
    if custom is not None and set(problem_hints) & set(solver_hints):
        clash = ", ".join(sorted(set(problem_hints) & set(solver_hints)))
        raise ConfigError(f"{problem}: Config field(s) {clash} clash with solver fields of the same name; rename them")
    preset = overrides.get("preset", "default")
    if preset not in PRESET_VALUES:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)}; got {preset!r}")
    problem_kw: dict[str, Any] = {}
    solver_kw: dict[str, Any] = dict(PRESET_VALUES[preset])
    for key, value in overrides.items():
        if key in problem_hints:
            problem_kw[key] = _coerce(key, problem_hints[key], value)
        elif key in lim.FIELDS:
            solver_kw[key] = lim.coerce(key, value)
        elif key in solver_hints:
            solver_kw[key] = _coerce(key, solver_hints[key], value)
        else:
            allowed = ", ".join(list(problem_hints) + list(solver_hints))
            raise ConfigError(f"unknown key {key!r} for problem {problem}; allowed keys: {allowed}")
    if custom is None:
        try:
            problem_config, solver = problem_cls(**problem_kw), SolverConfig(**solver_kw)
        except TypeError as exc:  # pragma: no cover - guarded by the key check above
            raise ConfigError(str(exc)) from None
    else:
        solver = SolverConfig(**solver_kw)
        try:
            problem_config = problem_cls(**problem_kw)
        except ConfigError:
            raise
        except Exception as exc:  # the user's Config rejected a value (or lacks a default)
            raise ConfigError(
                f"{problem}: {problem_cls.__name__}({', '.join(f'{k}={v!r}' for k, v in problem_kw.items())}) raised "
                f"{type(exc).__name__}: {exc}"
            ) from None
    ram.check(problem, problem_config, solver)  # from the declared size, before anything large exists
    run = RunConfig(problem, problem_config, solver)
    if custom is not None:
        run.limits(custom.build(problem, problem_config))  # build once, check it against the protocol, and its limits
    elif solver.u_min is not None or solver.u_max is not None:
        run.limits()  # lengths and u_min < u_max need n_u: refuse bad limits before any run starts
    return run


def from_dict(data: Mapping[str, Any]) -> RunConfig:
    """Rebuild a RunConfig from :meth:`RunConfig.to_dict` output (checkpoints, remote workers)."""
    flat = dict(data["problem_config"])
    flat.update(data["solver"])
    return resolve(data["problem"], flat)
