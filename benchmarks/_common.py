"""Shared pieces of the benchmark scripts: timing, machine description, result files."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as `python benchmarks/x.py` from anywhere
    sys.path.insert(0, str(ROOT))

DEFAULT_OUT = ROOT / "benchmarks" / "results"


def subprocess_env(ray_tmpdir: str) -> dict[str, str]:
    """The environment of a benchmark's child run: no inherited RAY_* settings, no usage stats, Ray's temp dir
    inside the run, and this checkout first on PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(
        RAY_USAGE_STATS_ENABLED="0",
        RAY_TMPDIR=ray_tmpdir,
        PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
    )
    return env


def machine() -> dict[str, Any]:
    """What the numbers were measured on, and how busy it was when the run started."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        mem_gb = float("nan")
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gb": round(mem_gb, 1),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "load_average_at_start": load_average(),
        "started": _dt.datetime.now().isoformat(timespec="seconds"),
    }


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def noise_note(info: dict[str, Any]) -> str:
    """A warning line when other work was running (1-minute load above half the cores)."""
    loads = [info.get("load_average_at_start"), info.get("load_average_at_end")]
    worst = max((la[0] for la in loads if la), default=0.0)
    cores = info.get("cores") or 1
    if worst > 0.5 * cores:
        return (
            f"**Load:** the 1-minute load average reached {worst:.2f} on {cores} cores during this run. "
            "It counts this benchmark's own threads (multi-threaded BLAS, Ray workers) and lags by a minute, "
            "so it is high after any busy stretch; it also counts other work, if any shared the CPUs."
        )
    return ""


def best_times(fns: dict[str, Callable[[], Any]], min_seconds: float, repeats: int) -> dict[str, dict[str, float]]:
    """Seconds per call of each function: best and median of ``repeats`` samples of >= min_seconds / repeats.

    The samples of the functions are interleaved (a, b, a, b, ...) so that a burst
    of other load hits them alike; the best sample is the least disturbed one,
    so it is the figure we report.
    """
    loops = {}
    for key, fn in fns.items():
        fn()  # warm-up (allocations, caches)
        started = time.perf_counter()
        fn()
        one = max(time.perf_counter() - started, 1e-7)
        loops[key] = max(1, int(math.ceil(min_seconds / repeats / one)))
    samples: dict[str, list[float]] = {key: [] for key in fns}
    for _ in range(repeats):
        for key, fn in fns.items():
            started = time.perf_counter()
            for _ in range(loops[key]):
                fn()
            samples[key].append((time.perf_counter() - started) / loops[key])
    return {
        key: {"best": min(s), "median": statistics.median(s), "loops": loops[key], "repeats": repeats}
        for key, s in samples.items()
    }


def add_out_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_OUT,
        help=f"directory for the JSON and Markdown results (default {DEFAULT_OUT.relative_to(ROOT)})",
    )


def results_dir(out_dir: Path, quick: bool | None = None) -> Path:
    """Where results go: a --quick or --smoke run never replaces the committed full results.

    Those land in ``benchmarks/results/quick/`` when ``--out`` is left at its
    default (``quick`` None: read from the command line's flags).
    """
    if quick is None:
        quick = any(flag in sys.argv[1:] for flag in ("--quick", "--smoke"))
    if quick and Path(out_dir).resolve() == DEFAULT_OUT.resolve():
        return DEFAULT_OUT / "quick"
    return Path(out_dir)


def write_results(
    out_dir: Path, stem: str, data: dict[str, Any], markdown: str, quick: bool | None = None
) -> tuple[Path, Path]:
    out_dir = results_dir(out_dir, quick)
    out_dir.mkdir(parents=True, exist_ok=True)
    data.setdefault("machine", {})["load_average_at_end"] = load_average()
    note = noise_note(data["machine"])
    if note:
        markdown = markdown.rstrip() + "\n\n" + note + "\n"
    json_path, md_path = out_dir / f"{stem}.json", out_dir / f"{stem}.md"
    json_path.write_text(json.dumps(data, indent=2, default=_jsonable) + "\n")
    md_path.write_text(markdown.rstrip() + "\n")
    return json_path, md_path


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def machine_line(info: dict[str, Any]) -> str:
    la = info.get("load_average_at_start")
    return (
        f"Machine: {info['cpu']}, {info['cores']} cores, {info['memory_gb']} GB; "
        f"Python {info['python']}, numpy {info['numpy']}; load average at start {la}."
    )


def fmt(x: float | None, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}g}"


def fmt_seconds(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.3g} s" if x < 100 else f"{x:.0f} s"
