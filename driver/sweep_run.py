"""Running a sweep's solves: Ray tasks that keep the cluster busy, or one after another in this process.

Each solve is one task calling :func:`driver.sweep_solve.solve_one`.  A task with a
pool reserves no CPU (its ``k`` workers one each); a serial one reserves one.
How many run at once is the number of pools the cluster's CPUs hold (read
again every time a solve finishes, so a cluster that grows gets more), or
``max_concurrent``.  Ray starts a task whose process died again
(``max_retries``), and ``solve_one`` then resumes from the solve's checkpoint.
"""

from __future__ import annotations

import math
import time
from collections import deque
from pathlib import Path
from typing import Any

from roilqr_dist.errors import first_line

from .sweep_grid import Solve, SweepSpec
from .sweep_solve import _now, child, error_row, solve_one

TASK_RETRIES = 3  # a solve's task whose process dies (killed, node lost) is started again this often


class Reporter:
    """One line per finished solve: the count, its outcome, and the time the rest should take."""

    def __init__(self, total: int, skipped: int, quiet: bool) -> None:
        self.total, self.skipped, self.quiet = total, skipped, quiet
        self.done = 0
        self.started = time.perf_counter()

    def finished(self, solve: Solve, row: dict[str, Any]) -> None:
        self.done += 1
        if self.quiet:
            return
        elapsed = time.perf_counter() - self.started
        left = self.total - self.done
        eta = elapsed / self.done * left
        if row.get("error"):
            what = f"FAILED: {row['error']}"
        else:
            what = f"{row['stop_reason']} after {row['iterations']} it, cost {row['final_cost']:.6e}"
            what += " (resumed)" if row.get("resumed") else ""
        count = f"{self.done + self.skipped}/{self.total + self.skipped}"
        print(
            f"{time.strftime('%Y-%m-%dT%H:%M:%S')} sweep {count} {solve.name}: {what}, {row['wall_s']:.1f} s; "
            f"ETA {_clock(eta)}",
            flush=True,
        )


def _clock(seconds: float) -> str:
    seconds = int(math.ceil(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def _absolute(output: str | Path | None) -> str | None:
    """Tasks run in other processes (and nodes): a local sweep directory travels as an absolute path."""
    if output is None:
        return None
    text = str(output)
    return text if "://" in text else str(Path(text).absolute())


def run_solves(
    spec: SweepSpec,
    todo: list[Solve],
    output: str | Path | None,
    backend: str,
    address: str | None,
    num_cpus: int | None,
    max_concurrent: int | None,
    progress: bool,
    skipped: int,
) -> tuple[dict[str, dict[str, Any]], float]:
    """Run ``todo``; returns {name: row} and the CPUs the solves had (the cluster's, or 1 for serial)."""
    reporter = Reporter(len(todo), skipped, quiet=not progress)
    sweep_dir, base = _absolute(output), dict(spec.base)
    if backend == "serial":
        rows = {}
        for s in todo:
            rows[s.name] = solve_one(spec.problem, s.fields(base), s.seed, 0, sweep_dir, s.name)
            reporter.finished(s, rows[s.name])
        return rows, 1.0
    from workers.cluster import connect

    disconnect = connect(address, num_cpus)
    try:
        return _on_ray(spec, todo, sweep_dir, max_concurrent, reporter)
    finally:
        disconnect()


def _on_ray(
    spec: SweepSpec, todo: list[Solve], sweep_dir: str | None, max_concurrent: int | None, reporter: Reporter
) -> tuple[dict[str, dict[str, Any]], float]:
    import ray
    from ray.exceptions import RayError

    k, base = spec.workers_per_run, dict(spec.base)
    task = ray.remote(num_cpus=0 if k else 1, max_retries=TASK_RETRIES, retry_exceptions=False)(solve_one)
    pending, running = deque(todo), {}
    rows: dict[str, dict[str, Any]] = {}
    cpus = float(ray.cluster_resources().get("CPU", 1.0))
    while pending or running:
        cpus = max(cpus, float(ray.cluster_resources().get("CPU", 1.0)))
        limit = max_concurrent or max(1, int(cpus // max(k, 1)))
        while pending and len(running) < limit:
            s = pending.popleft()
            # The task's name is its process title (ray::NAME) while it runs: `ps` shows which solve is where.
            ref = task.options(name=f"sweep:{s.name}").remote(
                spec.problem, s.fields(base), s.seed, k, sweep_dir, s.name
            )
            running[ref] = s
        ready, _ = ray.wait(list(running), num_returns=1, timeout=10.0)
        for ref in ready:
            s = running.pop(ref)
            try:
                row = ray.get(ref)
            except RayError as exc:  # the task died more often than it may be retried
                error = f"its task died {TASK_RETRIES + 1} times: {first_line(exc)}"
                row = error_row(None if sweep_dir is None else child(sweep_dir, s.name), _now(), error, 0.0)
            rows[s.name] = row
            reporter.finished(s, row)
    return rows, cpus


__all__ = ["Reporter", "TASK_RETRIES", "run_solves"]
