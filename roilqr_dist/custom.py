"""Bring your own simulator: load a problem class by import path ``"pkg.module:ClassName"``.

The convention is the one the built-in problems follow::

    @dataclass(frozen=True)
    class HeatPlateConfig:          # every field has a default; --set KEY=VALUE sets it
        N: int = 24
        ...
        def build(self) -> "HeatPlate":
            return HeatPlate(self)

    class HeatPlate(Problem):
        Config = HeatPlateConfig    # the class names its config dataclass
        name = "heat_plate"         # optional: used in messages (default: the import path)
        def __init__(self, config): ...  # sets n_x, n_u, horizon, x0, goal, cost
        def step(self, states, controls): ...  # [B, n_x], [B, n_u] -> [B, n_x]

``roilqr run pkg.module:ClassName --set N=12`` resolves the ``--set`` keys
against the fields of ``ClassName.Config`` (plus the solver's fields), builds
the model once to check it against the protocol (:func:`check_problem`), and
every worker rebuilds it from the run-config dict by the same import path.

The module is imported with the current directory on ``sys.path`` (as
``python -m`` would), so ``examples.heat_plate:HeatPlate`` works from the
repository root.  On a remote cluster the module must be importable on every
node: ship it with the job's runtime_env (``working_dir`` / ``py_modules``) or
install it there.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import numbers
import os
import sys
from typing import Any

import numpy as np

from .errors import ConfigError, RoilqrError
from .problems.base import Problem

SEPARATOR = ":"


def is_import_path(name: str) -> bool:
    """True for ``"pkg.module:ClassName"`` problem names (the built-in names have no colon)."""
    return SEPARATOR in name


def _split(spec: str) -> tuple[str, str]:
    module_name, _, attr = spec.partition(SEPARATOR)
    parts_ok = all(p.isidentifier() for p in module_name.split(".")) and all(p.isidentifier() for p in attr.split("."))
    if not module_name or not attr or not parts_ok:
        raise ConfigError(f"problem {spec!r} is not an import path of the form pkg.module:ClassName")
    return module_name, attr


def _import(module_name: str, spec: str):
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = exc.name or ""
        if not (module_name == missing or module_name.startswith(missing + ".")):
            raise ConfigError(f"{spec}: importing {module_name} failed: {exc}") from None
        cwd = os.getcwd()
        if cwd in sys.path or "" in sys.path:
            raise ConfigError(_not_found(spec, module_name, cwd)) from None
    except RoilqrError:
        raise
    except Exception as exc:  # the user's module raised while importing
        raise ConfigError(f"{spec}: importing {module_name} raised {type(exc).__name__}: {exc}") from None
    # Like `python -m`: the directory the command runs in is importable.
    sys.path.insert(0, cwd)
    importlib.invalidate_caches()
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
            raise ConfigError(_not_found(spec, module_name, cwd)) from None
        raise ConfigError(f"{spec}: importing {module_name} failed: {exc}") from None
    except RoilqrError:
        raise
    except Exception as exc:
        raise ConfigError(f"{spec}: importing {module_name} raised {type(exc).__name__}: {exc}") from None


def _not_found(spec: str, module_name: str, cwd: str) -> str:
    return (
        f"problem {spec!r}: no module named {module_name!r} (searched the current directory {cwd} and sys.path); "
        "run from the directory that contains it, add it to PYTHONPATH, or pip install it"
    )


def load_class(spec: str) -> type:
    """The problem class named by ``spec``, checked to carry a ``Config`` dataclass with ``build()``."""
    module_name, attr = _split(spec)
    obj: Any = _import(module_name, spec)
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ConfigError(f"problem {spec!r}: module {module_name} has no attribute {attr!r}") from None
    if not isinstance(obj, type):
        raise ConfigError(f"problem {spec!r}: {attr} is a {type(obj).__name__}, not a class")
    config_cls = getattr(obj, "Config", None)
    if not (isinstance(config_cls, type) and dataclasses.is_dataclass(config_cls)):
        raise ConfigError(
            f"problem {spec!r}: {attr} needs a `Config` attribute that is a dataclass of its settings "
            "(fields with defaults, and build() returning the model); see docs/results.md"
        )
    if not callable(getattr(config_cls, "build", None)):
        raise ConfigError(
            f"problem {spec!r}: {attr}.Config has no build() method; add `def build(self): return {attr}(self)`"
        )
    if getattr(obj, "name", Problem.name) == Problem.name:
        obj.name = spec  # messages from the rollouts name the model by its import path
    return obj


def config_class(spec: str) -> type:
    """The ``Config`` dataclass of the problem class at ``spec`` (what ``--set`` keys resolve against)."""
    return load_class(spec).Config


def build(spec: str, config: Any) -> Any:
    """``config.build()``, with whatever the user's code raises turned into one line naming the model."""
    try:
        problem = config.build()
    except RoilqrError:
        raise
    except Exception as exc:
        raise ConfigError(f"{spec}: Config.build() raised {type(exc).__name__}: {exc}") from None
    return check_problem(problem, spec)


def _int_attr(problem: Any, spec: str, name: str) -> int:
    value = getattr(problem, name, None)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ConfigError(f"{spec}: the model's {name} must be an integer >= 1, got {value!r}")
    return int(value)


def _vector(problem: Any, spec: str, name: str, n_x: int) -> None:
    value = getattr(problem, name, None)
    if value is None:
        raise ConfigError(f"{spec}: the model has no {name} (an array of shape (n_x,) = ({n_x},))")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{spec}: the model's {name} is not a numeric array") from None
    if arr.shape != (n_x,):
        raise ConfigError(f"{spec}: the model's {name} has shape {arr.shape}, expected (n_x,) = ({n_x},)")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{spec}: the model's {name} holds NaN or inf")


def check_problem(problem: Any, spec: str) -> Any:
    """Check a built model against the protocol the solver relies on; return it unchanged.

    Required: integer ``n_x``, ``n_u``, ``horizon`` >= 1; ``x0`` and ``goal`` of
    shape (n_x,); ``cost`` with finite ``q``, ``q_terminal``, ``r`` (> 0) and
    ``cell_volume`` (> 0); a callable ``step``.  Optional: ``grid_shape`` (2-D fields, row-major) or ``grid`` (1-D
    coordinates) and ``control_names`` for the plots, and ``u_min`` / ``u_max``:
    default actuator limits, a number or n_u numbers (-inf / inf: none), which
    the solver fields of the same names override (checked by
    :func:`roilqr_dist.limits.resolve`).  Under limits the model is still
    stepped slightly outside them: the identification rollouts perturb the
    nominal controls by about ``sigma`` in every direction, so ``step`` must
    accept controls a little beyond the box.  A model's own ``stability_limit()``
    (the built-in problems have one) is its business: the solver never calls it,
    so it is not checked here; a model validates its ``dt`` in its ``Config``.
    """
    if problem is None:
        raise ConfigError(f"{spec}: Config.build() returned None, expected the model")
    n_x = _int_attr(problem, spec, "n_x")
    n_u = _int_attr(problem, spec, "n_u")
    _int_attr(problem, spec, "horizon")
    _vector(problem, spec, "x0", n_x)
    _vector(problem, spec, "goal", n_x)
    cost = getattr(problem, "cost", None)
    for field_name, minimum in (("q", 0.0), ("q_terminal", 0.0), ("r", None), ("cell_volume", None)):
        value = getattr(cost, field_name, None)
        ok = (
            isinstance(value, numbers.Real)
            and math.isfinite(value)
            and (value >= minimum if minimum is not None else value > 0)
        )
        if not ok:
            bound = ">= 0" if minimum is not None else "> 0"
            raise ConfigError(
                f"{spec}: the model's cost.{field_name} must be a finite number {bound}, got {value!r} "
                "(cost is a roilqr_dist.problems.QuadraticCost(q, q_terminal, r, cell_volume))"
            )
    if not callable(getattr(problem, "step", None)):
        raise ConfigError(f"{spec}: the model has no step(states, controls) method")
    names = getattr(problem, "control_names", None)
    if names is not None and (len(names) != n_u or not all(isinstance(s, str) for s in names)):
        raise ConfigError(f"{spec}: the model's control_names must be {n_u} strings, got {names!r}")
    shape = getattr(problem, "grid_shape", None)
    if shape is not None and int(np.prod(shape)) != n_x:
        raise ConfigError(f"{spec}: the model's grid_shape {tuple(shape)} does not hold n_x = {n_x} cells")
    return problem
