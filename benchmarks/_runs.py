"""Solver runs for the benchmarks, through the public API (``driver.api.run``), and their summaries.

The solver itself counts its one-step simulations (``SolveResult.simulations``),
so nothing here patches a simulator to count.
"""

from __future__ import annotations

import resource
import tempfile
from collections.abc import Callable, Mapping
from typing import Any

import _common  # noqa: F401  (puts the project root on sys.path)
from driver import api
from roilqr_dist.solver import PHASES, SolveResult

# The problems of the paper's table at its sizes, and the small sizes of --quick / --smoke.
PAPER_SIZES = {"burgers": {}, "allen_cahn": {"N": 50}, "cahn_hilliard": {"N": 20}}
QUICK_SIZES = {"burgers": {}, "allen_cahn": {"N": 20}, "cahn_hilliard": {"N": 20}}
SMOKE_SIZES = {
    "burgers": {"n_nodes": 20, "T": 5},
    "allen_cahn": {"N": 10, "T": 3},
    "cahn_hilliard": {"N": 8, "T": 3, "K": 20},
}


def size_label(problem) -> str:
    if problem.name == "burgers":
        return f"{problem.n_x} nodes"
    if not hasattr(problem.config, "N"):
        return f"{problem.n_x} states"
    n = problem.config.N
    return f"{n}x{n}"


def describe(name: str, overrides: Mapping[str, Any], problem) -> dict[str, Any]:
    return {
        "name": name,
        "overrides": dict(overrides),
        "n_x": problem.n_x,
        "n_u": problem.n_u,
        "T": problem.horizon,
        "size": size_label(problem),
    }


def summarise(result: SolveResult, problem) -> dict[str, Any]:
    """The numbers the benchmark tables report about one solve."""
    records = result.records
    phases = {p: float(sum(r.seconds.get(p, 0.0) for r in records)) for p in PHASES}
    modes = [r.modes for r in records]
    out = {
        "iterations": result.iterations,
        "seconds": result.seconds,
        "seconds_per_iteration": result.seconds / result.iterations if result.iterations else float("nan"),
        "initial_cost": result.initial_cost,
        "final_cost": result.final_cost,
        "stop_reason": result.stop_reason,
        "modes": modes,
        "pairs": [r.pairs for r in records],
        "identification_dim_max": (max(modes) + problem.n_u) if modes else None,
        "identification_dim_last": (modes[-1] + problem.n_u) if modes else None,
        "phase_seconds": phases,
        "costs": [r.cost for r in records],
        "workers": [r.workers for r in records],
        "simulations": dict(result.simulations),
        "one_step_simulations": result.total_simulations,
        "rollout_calls": result.rollout_calls,
        "pool": [r.pool for r in records],  # per iteration: units, utilisation, ... of each phase (Ray pool only)
    }
    return out


def run_solver(
    name: str,
    overrides: Mapping[str, Any],
    backend: str = "serial",
    workers: int | None = None,
    on_iteration: Callable | None = None,
) -> tuple[dict[str, Any], SolveResult, Any]:
    """Solve ``name`` with flat ``overrides`` (problem and solver keys) through ``driver.api.run``.

    ``backend="ray"`` uses the Ray connection of this process when there is
    one (the benchmark connects once), else an embedded cluster for the call,
    and waits for all ``workers`` before the first iteration so that every
    timed iteration runs on the full pool.
    The run writes what ``roilqr run`` writes (a checkpoint per iteration, inside
    the solver's time; results and plots after it) into a temporary directory.
    Returns (summary, result, run_config); the summary's ``startup_seconds`` is
    the call's wall time beyond the solver's own (pool start, cluster start,
    results and plots).
    """
    with tempfile.TemporaryDirectory(prefix="roilqr-bench-") as output:  # what `roilqr run` writes, timed too
        run = api.run(
            name,
            set=dict(overrides),
            backend=backend,
            workers=workers,
            max_workers=workers,
            output=output,
            progress=False,
            on_iteration=on_iteration,
            wait_for_workers=backend == "ray",
        )
    problem = run.config.build_problem()
    summary = summarise(run.result, problem)
    summary["problem"] = describe(name, overrides, problem)
    summary["startup_seconds"] = max(run.wall_seconds - run.result.seconds, 0.0)
    return summary, run.result, run.config


def run_capped(
    name: str,
    overrides: Mapping[str, Any],
    expected_iterations: int,
    max_iter: int | None,
    budget_s: float,
) -> dict[str, Any]:
    """A solve that may be too slow to finish: one iteration first, then continue only if it fits.

    After the first iteration the total is projected as its time times
    ``expected_iterations``.  With ``max_iter`` given the run continues up to
    that many iterations; otherwise it continues to the end when the
    projection fits ``budget_s``, else up to the iterations that fit (at least
    the one done).  The continuation resumes the checkpoint exactly (as the
    CLI's --resume does), so a capped run is the first iterations of the full
    one.  A run stopped by the cap is marked ``truncated`` and carries an
    extrapolated total: its measured seconds plus its mean seconds per
    iteration times the iterations still expected.
    """
    full_max = api.resolve_run(name, set=dict(overrides), backend="serial").solver.max_iter
    with tempfile.TemporaryDirectory(prefix="roilqr-bench-") as tmp:
        first = api.run(
            name, set={**overrides, "max_iter": min(1, full_max)}, backend="serial", output=tmp, progress=False
        ).result
        first_seconds = first.seconds
        projected = first_seconds * max(expected_iterations, 1)
        if max_iter is not None:
            cap = min(full_max, max_iter)
        elif projected <= budget_s:
            cap = full_max
        else:
            cap = max(1, int(budget_s // max(first_seconds, 1e-9)))
        result, run_config = first, None
        if first.stop_reason == "max_iter" and cap > first.iterations:
            resumed = api.run(resume=tmp, set={"max_iter": cap}, backend="serial", progress=False)
            result, run_config = resumed.result, resumed.config
    problem = (run_config or api.resolve_run(name, set=dict(overrides), backend="serial")).build_problem()
    summary = summarise(result, problem)
    summary["problem"] = describe(name, overrides, problem)
    truncated = result.stop_reason == "max_iter" and cap < full_max
    summary["first_iteration_seconds"] = first_seconds
    summary["projected_seconds_after_first_iteration"] = projected
    summary["iteration_cap"] = cap
    summary["truncated"] = truncated
    if truncated:
        remaining = max(expected_iterations - result.iterations, 0)
        summary["extrapolated_seconds"] = result.seconds + summary["seconds_per_iteration"] * remaining
        summary["extrapolated_iterations"] = max(expected_iterations, result.iterations)
    return summary


def warm_up() -> None:
    """One tiny solve, so that the first timed run does not pay for imports and first calls."""
    run_solver("burgers", {"n_nodes": 10, "T": 3, "max_iter": 1})
    run_solver("allen_cahn", {"N": 10, "T": 2, "max_iter": 1})


def peak_rss_gb() -> float:
    """Peak resident memory of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
