"""A run's ``summary.json``: what it holds, written last (its presence means the run completed), and read back.

:func:`read_summary` is the one reader of a results directory's summary; the
other files are :mod:`driver.artifacts`' (tables, policy, plots) and
:mod:`driver.checkpoint`'s (the resumable loop state).
"""

from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from roilqr_dist import ram
from roilqr_dist.adaptive import LEVEL_NAMES
from roilqr_dist.certificate import Certificate
from roilqr_dist.config import RunConfig, from_dict
from roilqr_dist.errors import ConfigError
from roilqr_dist.solver import PHASES, SolveResult

from .formats import SUMMARY_FILE, SUMMARY_FORMAT, read_json, write_json
from .storage import RunStore, open_dir, open_run


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("roilqr-dist", "numpy", "scipy", "pyarrow", "ray"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def phase_seconds(result: SolveResult) -> dict[str, float]:
    """Solver wall time split by phase, the driver's own time in the model's step taken out as "simulator"
    (all of the steps with the serial backend, none on a pool); "overhead" is what no phase accounts for
    (checkpoints, progress).  The initial forward pass, before the first record, counts in "forward"."""
    records = result.records
    simulator = {phase: sum(r.simulator_seconds.get(phase, 0.0) for r in records) for phase in PHASES}
    split = {phase: float(sum(r.seconds.get(phase, 0.0) for r in records) - simulator[phase]) for phase in PHASES}
    wall, simulated = result.initial_forward
    split["forward"] += wall - simulated
    simulator["forward"] += simulated
    split["simulator"] = float(sum(simulator.values()))
    split["overhead"] = max(result.seconds - sum(split.values()), 0.0)
    return split


def summary(run_config: RunConfig, result: SolveResult, run_info: dict[str, Any]) -> dict[str, Any]:
    return {
        "format": SUMMARY_FORMAT,
        "problem": run_config.problem,
        "config": run_config.to_dict(),
        "seed": run_config.solver.seed,
        "versions": versions(),
        "run": run_info,
        "initial_cost": result.initial_cost,
        "final_cost": result.final_cost,
        "iterations": result.iterations,
        "stop_reason": result.stop_reason,
        "success": result.success,
        "message": result.message,
        "certificate": certificate_summary(result),
        "simulations": result.simulations,
        "rollout_calls": result.rollout_calls,
        "final_modes": result.records[-1].modes if result.records else None,
        "n_x": int(result.states.shape[1]),
        "n_u": int(result.controls.shape[1]),
        "horizon": int(result.controls.shape[0]),
        "seconds": result.seconds,
        "seconds_by_phase": phase_seconds(result),
        "limits": _limits(result),
        "adaptation": _adaptation(run_config, result),
        "records": [r.to_dict() for r in result.records],
    }


def certificate_summary(result: SolveResult) -> dict[str, Any] | None:
    """The last full-order check (roilqr_dist.certificate): measure, gtol, where, its simulations, its gradient."""
    cert = result.certificate
    if cert is None:
        return None
    return {
        "measure": cert.measure,
        "gtol": cert.gtol,
        "certified": cert.certified,
        "iteration": cert.iteration,
        "at_final_controls": cert.cost == result.final_cost,
        "cost": cert.cost,
        "gradient_norm": cert.gradient_norm,
        "curvature_scale": cert.curvature_scale,
        "simulations": cert.simulations,
        "gradient": np.asarray(cert.gradient).tolist(),
    }


def certificate_from_summary(data: dict[str, Any] | None) -> Certificate | None:
    """summary.json's certificate block back as the solver's (None: no check was made)."""
    if not data:
        return None
    return Certificate(
        iteration=int(data["iteration"]),
        cost=float(data["cost"]),
        measure=float(data["measure"]),
        gtol=float(data["gtol"]),
        gradient_norm=float(data["gradient_norm"]),
        simulations=int(data["simulations"]),
        gradient=np.asarray(data["gradient"], dtype=float),
        curvature_scale=float(data.get("curvature_scale", 1.0)),  # absent in runs from before the secant scaling
    )


def _adaptation(run_config: RunConfig, result: SolveResult) -> dict[str, Any] | None:
    """The basis adaptation's limits (null: not adapting): its highest rung and the trajectories it may
    remember, each capped by the memory budget where the configured ones would not fit (roilqr_dist.ram)."""
    if result.ladder is None:
        return None
    budget, source = ram.budget_bytes(stable=True)
    return {
        "top": LEVEL_NAMES[result.ladder.top],
        "memory": result.ladder.memory,
        "memory_configured": run_config.solver.memory,
        "budget_gb": budget / 1e9,
        "budget_from": source,
    }


def _limits(result: SolveResult) -> dict[str, Any]:
    """u_min / u_max per control (null: unbounded side) and how many final controls sit at a limit."""
    if result.limits is None:
        return {"u_min": None, "u_max": None, "clamped": 0}
    return {**result.limits.to_json(), "clamped": result.limits.at_limit(result.controls)}


def write_results(
    out_dir: Path, run_config: RunConfig, result: SolveResult, run_info: dict[str, Any]
) -> dict[str, Any]:
    """Write summary.json (and the files documented in the README) into ``out_dir``."""
    data = summary(run_config, result, run_info)
    write_json(open_dir(out_dir, create=True) / SUMMARY_FILE, data)
    return data


def read_summary(run_dir: Path | str | RunStore) -> tuple[RunConfig, dict[str, Any]]:
    """The run config and the whole summary of a finished run (a path, a store URI or an open store)."""
    directory = open_run(run_dir)
    path = directory / SUMMARY_FILE
    summary = read_json(path, f"{directory} has no {SUMMARY_FILE} (not a finished run of `roilqr run`?)")
    try:
        return from_dict(summary["config"]), summary
    except (KeyError, TypeError) as exc:
        raise ConfigError(f"{path} is incomplete or damaged ({type(exc).__name__}: {exc})") from None
