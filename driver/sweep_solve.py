"""One solve of a sweep, as a Ray task runs it (or the sweep itself, serially): run, resume or read back.

Its directory is ``SWEEP_DIR/NAME``, written by ``driver.api.run`` exactly as a
solo run writes it; its row (the outcome and the cost history) goes to
``SWEEP_DIR/rows/NAME.json`` when it has finished, which is what a resumed
sweep reads instead of running it again.
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from roilqr_dist.errors import RoilqrError, first_line

from . import storage
from .formats import CHECKPOINT_FILE, SUMMARY_FILE

ROWS = "rows"


def child(location: str | Path, name: str) -> str:
    """``location/name`` for a path or a store URI (the URI's query, e.g. ``?region=``, kept at the end)."""
    text = str(location)
    if "://" not in text:
        return str(Path(text) / name)
    parts = urlsplit(text)
    return urlunsplit(parts._replace(path=f"{parts.path.rstrip('/')}/{name}"))


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds")


def error_row(output: str | None, started: str, error: str, wall_s: float) -> dict[str, Any]:
    """The row of a solve that failed: no cost, ``success`` False, the error's line."""
    return {
        "output": output,
        "started_at": started,
        "finished_at": _now(),
        "error": error,
        "resumed": False,
        "final_cost": float("nan"),
        "success": False,
        "stop_reason": "error",
        "iterations": 0,
        "simulations": 0,
        "costs": [],
        "wall_s": wall_s,
        "run": None,
    }


def solve_one(
    problem: str, fields: dict[str, Any], seed: int, workers: int, sweep_dir: str | None, name: str
) -> dict[str, Any]:
    """Run (or resume, or read back) one solve and return its row; with ``sweep_dir`` it goes to
    ``sweep_dir/name`` and its row to ``sweep_dir/rows/name.json``.

    A solve whose directory has ``summary.json`` is read back; one with only a
    checkpoint is resumed from it (a retried task after its process died, or a
    resumed sweep); anything else starts afresh.  Solver failures come back as a
    row with ``success`` False and the error's line, so the other solves go on.
    """
    from . import api

    started, clock = _now(), time.perf_counter()
    output = None if sweep_dir is None else child(sweep_dir, name)
    backend = "ray" if workers else "serial"
    pool = {"backend": backend, "workers": workers or None, "progress": False}
    row: dict[str, Any] = {"output": output, "started_at": started, "error": None, "resumed": False}
    try:
        store = storage.open_dir(output) if output is not None else None
        if store is not None and store.exists(SUMMARY_FILE):
            result, row["resumed"] = api.load(output), True
        elif store is not None and store.exists(CHECKPOINT_FILE):
            result, row["resumed"] = api.run(resume=output, **pool), True
        else:
            result = api.run(problem, set=fields, seed=seed, output=output, **pool)
    except RoilqrError as exc:
        return error_row(output, started, first_line(exc), time.perf_counter() - clock)
    row.update(
        final_cost=float(result.final_cost),
        success=bool(result.success),
        stop_reason=str(result.stop_reason),
        iterations=int(result.iterations),
        simulations=int(sum(result.simulations.values())),
        costs=[float(result.initial_cost), *(float(r.cost) for r in result.records)],
        wall_s=time.perf_counter() - clock,
        finished_at=_now(),
    )
    if sweep_dir is None:
        row["run"] = result  # nothing written: the caller gets the whole run
    else:
        write_row(sweep_dir, name, row)
    return row


def write_row(output: str, name: str, row: dict[str, Any]) -> None:
    """``rows/NAME.json``: a finished solve's row, what a resumed sweep reads instead of running it again."""
    storage.open_dir(child(output, ROWS), create=True).write_text(f"{name}.json", json.dumps(row))


__all__ = ["ROWS", "child", "error_row", "solve_one", "write_row"]
