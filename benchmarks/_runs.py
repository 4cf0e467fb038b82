"""Solver runs for the benchmarks: counting simulator calls, and summarising a SolveResult."""

from __future__ import annotations

import dataclasses
import resource
from typing import Any, Callable, Mapping

import numpy as np

import _common  # noqa: F401  (puts the project root on sys.path)

from roilqr_dist import SerialBackend, resolve, solve
from roilqr_dist.backend import RolloutBackend
from roilqr_dist.solver import PHASES, LoopState, SolveResult

# The problems of the paper's table at its sizes, and the small sizes of --quick / --smoke.
PAPER_SIZES = {"burgers": {}, "allen_cahn": {"N": 50}, "cahn_hilliard": {"N": 20}}
QUICK_SIZES = {"burgers": {}, "allen_cahn": {"N": 20}, "cahn_hilliard": {"N": 20}}
SMOKE_SIZES = {"burgers": {"n_nodes": 20, "T": 5}, "allen_cahn": {"N": 10, "T": 3}, "cahn_hilliard": {"N": 8, "T": 3, "K": 20}}


class StepCounter:
    """Counts ``problem.step`` calls and the rows they simulated (one-step simulations) on one instance."""

    def __init__(self, problem) -> None:
        self.calls = 0
        self.rows = 0
        inner = problem.step

        def counted(states: np.ndarray, controls: np.ndarray) -> np.ndarray:
            self.calls += 1
            self.rows += int(np.shape(states)[0])
            return inner(states, controls)

        problem.step = counted  # the instance attribute shadows the method

    def snapshot(self) -> dict[str, int]:
        return {"step_calls": self.calls, "one_step_simulations": self.rows}


def size_label(problem) -> str:
    if problem.name == "burgers":
        return f"{problem.n_x} nodes"
    if not hasattr(problem.config, "N"):
        return f"{problem.n_x} states"
    n = problem.config.N
    return f"{n}x{n}"


def describe(name: str, overrides: Mapping[str, Any], problem) -> dict[str, Any]:
    return {"name": name, "overrides": dict(overrides), "n_x": problem.n_x, "n_u": problem.n_u, "T": problem.horizon, "size": size_label(problem)}


def summarise(result: SolveResult, problem, counter: StepCounter | None = None) -> dict[str, Any]:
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
    }
    if counter is not None:
        out.update(counter.snapshot())
    return out


def run_solver(
    name: str,
    overrides: Mapping[str, Any],
    backend_factory: Callable[[Any, Any], RolloutBackend] | None = None,
    on_iteration: Callable | None = None,
) -> tuple[dict[str, Any], SolveResult, Any]:
    """Solve ``name`` with flat ``overrides`` (problem and solver keys) on a fresh problem instance.

    ``backend_factory(run_config, problem)`` gives the backend (default: serial).
    Returns (summary, result, run_config).
    """
    run_config = resolve(name, dict(overrides))
    problem = run_config.build_problem()
    counter = StepCounter(problem)
    backend = backend_factory(run_config, problem) if backend_factory else SerialBackend(problem)
    try:
        result = solve(problem, run_config.solver, backend, on_iteration=on_iteration)
    finally:
        backend.close()
    summary = summarise(result, problem, counter)
    summary["problem"] = describe(name, overrides, problem)
    return summary, result, run_config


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
    the one done).  The continuation resumes the loop state exactly (as the
    CLI's --resume does), so a capped run is the first iterations of the full
    one.  A run stopped by the cap is marked ``truncated`` and carries an
    extrapolated total: its measured seconds plus its mean seconds per
    iteration times the iterations still expected.
    """
    run_config = resolve(name, dict(overrides))
    problem = run_config.build_problem()
    counter = StepCounter(problem)
    full_max = run_config.solver.max_iter
    states: list[LoopState] = []
    with SerialBackend(problem) as backend:
        first = solve(problem, dataclasses.replace(run_config.solver, max_iter=min(1, full_max)), backend, on_iteration=lambda rec, st: states.append(st))
        first_seconds = first.seconds
        projected = first_seconds * max(expected_iterations, 1)
        if max_iter is not None:
            cap = min(full_max, max_iter)
        elif projected <= budget_s:
            cap = full_max
        else:
            cap = max(1, int(budget_s // max(first_seconds, 1e-9)))
        result = first
        if first.stop_reason == "max_iter" and cap > first.iterations and states:
            result = solve(problem, dataclasses.replace(run_config.solver, max_iter=cap), backend, resume=states[-1])
    summary = summarise(result, problem, counter)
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
