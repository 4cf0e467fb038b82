"""From ``run``'s arguments to a validated RunConfig: a model instance, a config file or dict, fields, shortcuts."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from roilqr_dist.config import RunConfig, load_toml, resolve
from roilqr_dist.custom import SEPARATOR
from roilqr_dist.errors import ConfigError


def _problem_name(problem: Any, backend: str) -> tuple[str, dict[str, Any]]:
    """A built-in name, an import path, or a model instance -> (name or import path, its config fields)."""
    if isinstance(problem, str):
        return problem, {}
    cls = type(problem)
    config = getattr(problem, "config", None)
    if getattr(cls, "Config", None) is None or not isinstance(config, cls.Config):
        raise ConfigError(
            f"problem: a model instance needs a `Config` dataclass on its class and its own settings as `.config` "
            f"(got {cls.__name__}); or pass a built-in name or 'pkg.module:Class'"
        )
    if cls.__module__ == "__main__" and backend == "ray":
        raise ConfigError(
            f"problem: {cls.__name__} is defined in __main__, which Ray workers cannot import; "
            "move it to a module (pkg.module:Class) or use backend='serial'"
        )
    return f"{cls.__module__}{SEPARATOR}{cls.__qualname__}", dataclasses.asdict(config)


def resolve_run(problem: Any, *, backend: str = "ray", **layers: Any) -> RunConfig:
    """The validated RunConfig of a run, from ``run``'s keyword layers (later wins):
    a model instance, ``config`` (TOML file or dict), ``set``, then ``preset``, ``basis``, ``seed``."""
    unknown = sorted(set(layers) - {"set", "config", "preset", "basis", "seed"})
    if unknown:
        raise TypeError(f"resolve_run() got unexpected keyword(s) {', '.join(unknown)}")
    config, preset, basis, seed = (layers.get(k) for k in ("config", "preset", "basis", "seed"))
    name, overrides = _problem_name(problem, backend)
    if config is not None:
        overrides.update(load_toml(config) if isinstance(config, (str, Path)) else dict(config))
    overrides.update(layers.get("set") or {})
    for key, value in (("preset", preset), ("basis", basis), ("seed", seed)):
        if value is not None:
            overrides[key] = value
    return resolve(name, overrides)


__all__ = ["resolve_run"]
