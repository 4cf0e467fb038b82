"""Many solves at once: a grid of fields times a list of seeds, each solve a ``driver.api.run`` of its own.

::

    from driver.sweep import sweep
    result = sweep("burgers", grid={"nu": [0.01, 0.02]}, seeds="0-9", set={"max_iter": 20},
                   workers_per_run=2, output="runs/nu-study")
    print(result.table())  # sweep.parquet as a pyarrow Table

On Ray (``backend="ray"``) every solve is one Ray task that calls ``run()``
with its own pool of ``workers_per_run`` workers (0: the serial backend inside
the task).  The task reserves no CPU when it has a pool (its workers one CPU
each) and one CPU when it solves serially, and as many solves run at once as
the cluster's CPUs hold pools (``max_concurrent`` caps it); when one finishes,
the next starts, so the cluster stays busy and a cluster that grows gets more
solves at once.  ``backend="serial"`` runs the solves one after another in this
process.

Each solve writes its own directory under ``output`` (its name: index, swept
values, seed), exactly as ``run`` writes it, checkpoint included, so a solve
whose task dies (SIGKILL, node lost) is retried by Ray and resumes from its
checkpoint, and ``resume=DIR`` skips finished solves and resumes partial ones.
A finished solve also leaves ``rows/NAME.json`` (its row and cost history);
at the end the sweep writes ``sweep.parquet``, ``sweep.json`` and the two
plots (:mod:`driver.sweep_plots`).  Every solve is the solve ``run`` does alone
with the same fields and seed, so its bits are the same for any
``workers_per_run``, serial or Ray.
"""

from __future__ import annotations

import datetime as _dt
import json
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from roilqr_dist.config import load_toml
from roilqr_dist.errors import ConfigError

from . import storage
from .backends import check_backend
from .formats import parquet_bytes
from .sweep_grid import Solve, SweepSpec
from .sweep_solve import ROWS, child

SWEEP_JSON, SWEEP_TABLE = "sweep.json", "sweep.parquet"
_TIMESTAMP = pa.timestamp("us", tz="UTC")


# ---- the result -----------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepResult:
    """A finished sweep: one row per solve (in index order), its settings, and where it went."""

    output: Path | str | None  # the sweep directory or store URI (None: nothing was written)
    spec: SweepSpec
    rows: tuple[dict[str, Any], ...]  # swept fields, seed, final_cost, ..., costs (initial + per iteration)
    wall_seconds: float
    cluster_cpus: float
    runs: tuple[Any, ...] | None = None  # the RunResults, only when nothing was written (output None)

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("error")]

    @property
    def utilisation(self) -> float:
        """CPU-seconds the solves held / (wall x the cluster's CPUs)."""
        per = max(self.spec.workers_per_run, 1)
        busy = sum(r["wall_s"] * per for r in self.rows if r.get("wall_s") == r.get("wall_s"))
        return busy / (self.wall_seconds * self.cluster_cpus) if self.wall_seconds > 0 else 0.0

    def table(self) -> pa.Table:
        """sweep.parquet: one column per swept field, then seed, final_cost, ..., output."""
        keys = [k for k, _ in self.spec.grid]
        columns: dict[str, Any] = {k: _column([r["point"][k] for r in self.rows]) for k in keys}
        columns["seed"] = pa.array([r["seed"] for r in self.rows], pa.int64())
        for name, kind in (("final_cost", pa.float64()), ("success", pa.bool_()), ("stop_reason", pa.string())):
            columns[name] = pa.array([r[name] for r in self.rows], kind)
        for name in ("iterations", "simulations"):
            columns[name] = pa.array([r[name] for r in self.rows], pa.int64())
        for name in ("started_at", "finished_at"):
            columns[name] = pa.array([_dt.datetime.fromisoformat(r[name]) for r in self.rows], _TIMESTAMP)
        columns["wall_s"] = pa.array([r["wall_s"] for r in self.rows], pa.float64())
        columns["output"] = pa.array([r["output"] for r in self.rows], pa.string())
        return pa.table(columns)


def _column(values: list[Any]) -> pa.Array:
    """A swept field's column: its own type, or text where the values mix types (e.g. 1 and "auto")."""
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return pa.array([json.dumps(v) if not isinstance(v, str) else v for v in values], pa.string())


# ---- the call -------------------------------------------------------------------------------


def sweep(
    problem: str | None = None,
    *,
    grid: Mapping[str, Any] | None = None,
    seeds: Any = None,
    set: Mapping[str, Any] | None = None,
    config: str | Path | Mapping[str, Any] | None = None,
    preset: str | None = None,
    basis: str | None = None,
    workers_per_run: int | None = None,
    max_concurrent: int | None = None,
    backend: str = "ray",
    address: str | None = None,
    num_cpus: int | None = None,
    output: str | Path | None = None,
    resume: str | Path | None = None,
    progress: bool = True,
) -> SweepResult:
    """Solve ``problem`` for every grid point and seed (see the module docstring).

    Args:
        problem: a built-in name or ``"pkg.module:Class"`` (omit with ``resume``).
        grid: ``{field: [values]}``, e.g. ``{"N": [32, 64], "goal": ["bands", "checkerboard"]}``.
        seeds: ``"0-99"``, ``"0,3,7"``, an int or integers (default: the ``seed`` field, else 0).
        set, config, preset, basis: the fields every solve shares, as for ``run``.
        workers_per_run: each solve's pool size (default 1; 0: serial inside the solve's task).
        max_concurrent: at most this many solves at once (default: as many pools as the cluster's CPUs hold).
        backend: ``"ray"`` (one task per solve) or ``"serial"`` (one after another in this process, each on
            the serial backend; ``workers_per_run`` is then not used).
        address, num_cpus: the Ray cluster (None: an embedded one with num_cpus CPUs), as for ``run``.
        output: the sweep directory or store URI (None: nothing is written; no checkpoints to restart from).
        resume: a sweep directory or URI to finish: finished solves are skipped, partial ones resumed.
        progress: one line per finished solve, with the count and an ETA.
    """
    wall = time.perf_counter()
    check_backend(backend)
    if max_concurrent is not None and (
        isinstance(max_concurrent, bool) or not isinstance(max_concurrent, int) or max_concurrent < 1
    ):
        raise ConfigError(f"max_concurrent must be an integer >= 1 or None, got {max_concurrent!r}")
    if resume is not None:
        given = [n for n, v in (("grid", grid), ("seeds", seeds), ("set", set), ("config", config)) if v]
        given += [n for n, v in (("preset", preset), ("basis", basis)) if v is not None]
        if given:
            raise ConfigError(f"resume: a sweep's solves are fixed by its sweep.json; drop {', '.join(given)}")
        store = storage.open_run(resume)
        spec = _read_spec(store, problem)
        if workers_per_run is not None and workers_per_run != spec.workers_per_run:
            spec = SweepSpec.build(spec.problem, dict(spec.grid), spec.seeds, dict(spec.base), workers_per_run)
        output = resume
    else:
        base = dict(load_toml(config) if isinstance(config, (str, Path)) else (config or {}))
        base.update(set or {})
        base.update({k: v for k, v in (("preset", preset), ("basis", basis)) if v is not None})
        spec = SweepSpec.build(problem, grid, seeds, base, 1 if workers_per_run is None else workers_per_run)
        spec.check(backend)  # every grid point resolves, before anything is written
        store = None
        if output is not None:
            store = storage.open_dir(output, create=True)
            if store.exists(SWEEP_JSON):
                raise ConfigError(f"{store.display} already holds a sweep; finish it with resume (--resume DIR)")
    solves = spec.solves()
    done = _finished_rows(output, solves) if resume is not None else {}
    if store is not None and resume is None:
        store.write_text(SWEEP_JSON, json.dumps({**spec.to_json(), "solves": len(solves), "complete": False}, indent=2))
    from .sweep_run import run_solves

    todo = [s for s in solves if s.name not in done]
    new_rows, cpus = run_solves(spec, todo, output, backend, address, num_cpus, max_concurrent, progress, len(done))
    rows_by_name = {**done, **new_rows}
    rows = tuple(_with_point(rows_by_name[s.name], s) for s in solves)
    runs = tuple(r.pop("run", None) for r in rows)
    runs = runs if output is None else None
    shown = None if output is None else (store.local_path or store.display)
    result = SweepResult(shown, spec, rows, time.perf_counter() - wall, cpus, runs)  # wall: cluster start included
    if store is not None:
        _write_outputs(store, result, backend, len(done))
    if progress:
        ok = sum(bool(r["success"]) for r in rows)
        where = f"; results in {result.output}" if result.output else ""
        print(
            f"sweep: {len(rows)} solves ({len(done)} already done), {ok} converged, {len(result.failed)} failed, "
            f"{result.wall_seconds:.1f} s, utilisation {result.utilisation:.0%}{where}",
            flush=True,
        )
    return result


def _with_point(row: dict[str, Any], solve: Solve) -> dict[str, Any]:
    return {**row, "name": solve.name, "index": solve.index, "point": dict(solve.point), "seed": solve.seed}


def _read_spec(store: storage.RunStore, problem: str | None) -> SweepSpec:
    from .formats import read_json

    data = read_json(store / SWEEP_JSON, f"{store.display} has no {SWEEP_JSON} (not a sweep directory?)", "resume: ")
    spec = SweepSpec.from_json(data, store.uri(SWEEP_JSON))
    if problem is not None and problem != spec.problem:
        raise ConfigError(f"resume: {store.display} holds a sweep of {spec.problem}, not {problem}")
    return spec


def _finished_rows(output: str | Path, solves: list[Solve]) -> dict[str, dict[str, Any]]:
    """The rows of the solves a resumed sweep skips: those that left ``rows/NAME.json``."""
    rows = storage.open_dir(child(output, ROWS))
    names = {s.name for s in solves}
    out = {}
    for file in rows.list():
        name = file.removesuffix(".json")
        if name in names:
            row = json.loads(rows.read_text(file))
            if not row.get("error"):  # a failed solve is tried again
                out[name] = row
    return out


def _write_outputs(store: storage.RunStore, result: SweepResult, backend: str, skipped: int) -> None:
    store.write_bytes(SWEEP_TABLE, parquet_bytes(result.table()))
    rows = result.rows
    info = {
        **result.spec.to_json(),
        "solves": len(rows),
        "complete": not result.failed,
        "converged": sum(bool(r["success"]) for r in rows),
        "failed": [{"name": r["name"], "error": r["error"]} for r in result.failed],
        "skipped_as_finished": skipped,
        "backend": backend,
        "cluster_cpus": result.cluster_cpus,
        "wall_s": result.wall_seconds,
        "utilisation": result.utilisation,
        "started_at": min((r["started_at"] for r in rows), default=None),
        "finished_at": max((r["finished_at"] for r in rows), default=None),
        "solve_wall_s": {"sum": sum(r["wall_s"] for r in rows), "max": max((r["wall_s"] for r in rows), default=0)},
    }
    store.write_text(SWEEP_JSON, json.dumps(info, indent=2))
    try:
        from . import sweep_plots
    except ImportError:  # matplotlib is optional
        print("  (matplotlib is not installed: no sweep plots)", file=sys.stderr)
        return
    sweep_plots.draw(store, result)


__all__ = ["SweepResult", "sweep"]
