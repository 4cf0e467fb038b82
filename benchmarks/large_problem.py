"""Large problems (262 144 states, 2-D and 3-D) serially and on Ray workers, and the compiled kernels against numpy in
whole solves.

Three parts, in one run, each solve through the public API (``driver.api.run``):

* **large**: ``allen_cahn`` N = 512 (2-D), ``allen_cahn`` dim = 3, N = 64 and
  ``cahn_hilliard`` dim = 3, N = 64 (each 262 144 states), serial and on an
  embedded Ray cluster with 2 workers: solver time, wall time, iterations,
  modes, costs, and peak memory: the largest resident set (RSS) of the whole
  process tree (this process and every Ray process it started, summed),
  sampled every 0.1 s, and the driver's own ``ru_maxrss``; beside the
  memory estimate of ``roilqr_dist.memory`` and the budget;
* **defaults**: the three default problems, serial, solver time best of 3,
  ``kernel = "numba"`` (compiled) and ``kernel = "numpy"`` side by side;
* **n256**: ``allen_cahn`` N = 256, serial, compiled and numpy side by side.

    python benchmarks/large_problem.py                     # everything (tens of minutes on 2 loaded cores)
    python benchmarks/large_problem.py --parts defaults n256   # the other parts kept from the results in --out
    python benchmarks/large_problem.py --smoke --out /tmp/x
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import _common as c
from driver.api import run
from roilqr_dist import ram
from roilqr_dist.config import resolve

LARGE = [("allen_cahn", {"N": 512}), ("allen_cahn", {"dim": 3, "N": 64}), ("cahn_hilliard", {"dim": 3, "N": 64})]
SMOKE_LARGE = [("allen_cahn", {"N": 32, "max_iter": 2}), ("cahn_hilliard", {"dim": 3, "N": 8, "max_iter": 2})]
DEFAULTS = ["burgers", "allen_cahn", "cahn_hilliard"]
PARTS = ("large", "defaults", "n256")


class TreeRss:
    """Peak summed RSS of this process and all its descendants, sampled on a thread (Linux /proc)."""

    def __init__(self, interval: float = 0.1) -> None:
        self.interval, self.peak, self._stop = interval, 0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, tree_rss(os.getpid()))
            self._stop.wait(self.interval)


def tree_rss(root: int) -> int:
    """Bytes resident in ``root`` and its descendants now."""
    parents: dict[int, int] = {}
    rss: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        pid = int(entry.name)
        parents[pid] = int(fields.get("PPid", "0").strip() or 0)
        rss[pid] = int(fields.get("VmRSS", "0 kB").split()[0]) * 1024 if "VmRSS" in fields else 0
    total = 0
    for pid, resident in rss.items():
        p = pid
        while p and p != root:
            p = parents.get(p, 0)
        if p == root:
            total += resident
    return total


def label(name: str, overrides: dict[str, Any]) -> str:
    if name == "burgers":
        return "burgers"
    n, dim = overrides.get("N", 50 if name == "allen_cahn" else 20), overrides.get("dim", 2)
    return f"{name} {'x'.join([str(n)] * dim)}"


def solve_once(
    name: str, overrides: dict[str, Any], backend: str = "serial", workers: int | None = None
) -> dict[str, Any]:
    cfg = resolve(name, overrides)
    est = ram.estimate(cfg.problem_config.state_size(), 4 if name != "burgers" else 2, cfg.problem_config.T, cfg.solver)
    budget, source = ram.budget_bytes()
    with TreeRss() as sampler:
        started, cpu = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
        with tempfile.TemporaryDirectory(prefix="roilqr-bench-") as output:  # checkpoints, results, plots
            res = run(name, set=overrides, backend=backend, workers=workers, output=output, progress=False)
        wall, cpu_end = time.perf_counter() - started, resource.getrusage(resource.RUSAGE_SELF)
    r = res.result
    return {
        "problem": name,
        "overrides": overrides,
        "label": label(name, overrides),
        "backend": backend,
        "workers": res.workers,
        "n_x": cfg.problem_config.state_size(),
        "seconds": r.seconds,
        "wall_seconds": wall,
        "iterations": r.iterations,
        # CPU seconds of this process (all its threads): the work itself, independent of how loaded the machine was
        # (for Ray runs the workers' CPU is not included).
        "driver_cpu_seconds": (cpu_end.ru_utime - cpu.ru_utime) + (cpu_end.ru_stime - cpu.ru_stime),
        "load_average": c.load_average(),
        "stop_reason": r.stop_reason,
        "initial_cost": r.initial_cost,
        "final_cost": r.final_cost,
        "modes": [x.modes for x in r.records],
        "peak_tree_rss_gb": sampler.peak / 1e9,
        "driver_maxrss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9,
        "estimate_gb": est.total / 1e9,
        "budget_gb": budget / 1e9,
        "budget_source": source,
    }


def part_large(cases, backends, workers: int) -> list[dict[str, Any]]:
    rows = []
    for name, overrides in cases:
        for backend in backends:
            row = solve_once(name, overrides, backend, workers if backend == "ray" else None)
            rows.append(row)
            print(
                f"{row['label']:28s} {backend:6s} {row['seconds']:7.1f} s solver, {row['wall_seconds']:7.1f} s wall, "
                f"{row['driver_cpu_seconds']:7.1f} s driver CPU, {row['iterations']} it, "
                f"{row['stop_reason']}, peak RSS {row['peak_tree_rss_gb']:.2f} GB (estimate {row['estimate_gb']:.2f})",
                flush=True,
            )
    return rows


def part_kernels(cases, repeats: int) -> list[dict[str, Any]]:
    """Serial solver times, compiled and numpy kernels interleaved, best of ``repeats``."""
    rows = []
    for name, overrides in cases:
        runs: dict[str, list[dict[str, Any]]] = {"numba": [], "numpy": []}
        for _ in range(repeats):
            for kernel, results in runs.items():
                results.append(solve_once(name, dict(overrides, kernel=kernel)))
        best = {k: min(v, key=lambda r: r["seconds"]) for k, v in runs.items()}
        same = (
            best["numba"]["final_cost"] == best["numpy"]["final_cost"]
            and best["numba"]["iterations"] == best["numpy"]["iterations"]
        )
        row = {
            "label": label(name, overrides),
            "problem": name,
            "overrides": overrides,
            "repeats": repeats,
            "compiled_seconds": best["numba"]["seconds"],
            "numpy_seconds": best["numpy"]["seconds"],
            "compiled_cpu_seconds": min(r["driver_cpu_seconds"] for r in runs["numba"]),
            "numpy_cpu_seconds": min(r["driver_cpu_seconds"] for r in runs["numpy"]),
            "speedup": best["numpy"]["seconds"] / best["numba"]["seconds"],
            "same_result": same,
            "iterations": best["numba"]["iterations"],
            "final_cost": best["numba"]["final_cost"],
            "all_seconds": {k: [r["seconds"] for r in v] for k, v in runs.items()},
        }
        rows.append(row)
        print(
            f"{row['label']:28s} compiled {row['compiled_seconds']:.3f} s, numpy {row['numpy_seconds']:.3f} s, "
            f"x{row['speedup']:.2f}, same result {same}",
            flush=True,
        )
    return rows


def earlier_parts(out: Path, ran: list[str]) -> dict[str, Any]:
    """The committed parts this run leaves out, read from the results in ``out`` before anything runs (a bad
    file stops the run in one line, not after tens of minutes).  A smoke run's results are never carried."""
    path = Path(out) / "large_problem.json"
    if set(ran) == set(PARTS) or not path.exists():
        return {}
    try:
        old = json.loads(path.read_text())
        machine, smoke = old["machine"], old.get("settings", {}).get("smoke", False)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise SystemExit(
            f"{path}: not a large_problem results file ({type(exc).__name__}: {exc}); the parts this run leaves out "
            "would be lost: run every part, or restore the file"
        ) from None
    if smoke:
        print(f"{path} holds a smoke run: only the parts run now are written", flush=True)
        return {}
    kept = {}
    for part in PARTS:
        if part not in ran and old.get(part):
            earlier = old.get("measured", {}).get(part) or {"at": machine.get("started", "an earlier run")}
            kept[part] = (old[part], {"machine": machine, **earlier, "carried": True})
    return kept


def carry_parts(data: dict[str, Any], ran: list[str], kept: dict[str, Any]) -> None:
    """Each part's provenance (when, on what), and the ``kept`` parts (:func:`earlier_parts`) beside the new."""
    data["measured"] = {part: {"at": data["machine"]["started"], "machine": data["machine"]} for part in ran}
    for part, (rows, measured) in kept.items():
        data[part], data["measured"][part] = rows, measured


def provenance(data: dict[str, Any], part: str) -> list[str]:
    """A line under a carried-over part's heading: it was not measured in this run."""
    got = data.get("measured", {}).get(part)
    if not got or not got.get("carried"):
        return []
    return [f"*Kept from the run started {got['at']} (this run left the part out).* " + c.machine_line(got["machine"])]


def markdown(data: dict[str, Any]) -> str:
    parts = ["# Large problems and whole-solve kernel comparison", c.machine_line(data["machine"])]
    if data.get("large"):
        parts += [
            "## 262 144 states, serial and on Ray workers",
            *provenance(data, "large"),
            (
                "Each solve writes what `roilqr run` writes (a checkpoint per iteration, results, plots) to a "
                "temporary directory. Solver = the RO-ILQR loop's wall time (checkpoints included); wall = the whole "
                "`driver.api.run` call (results, plots, and for Ray cluster start and shutdown included). Peak RSS = "
                "the largest summed resident set of this process and every process it started (Ray: raylet, GCS, "
                "workers), sampled every 0.1 s. Driver CPU = user + system seconds of the "
                "driver process, all threads (serial: the whole solve's work, whatever the load; Ray: without the "
                "workers'). Estimate = `roilqr_dist.memory`'s upper "
                f"bound for the driver; budget {data['large'][0]['budget_gb']:.3g} GB "
                f"({data['large'][0]['budget_source']})."
            ),
            c.table(
                [
                    "problem",
                    "backend",
                    "solver time",
                    "wall time",
                    "driver CPU",
                    "load avg (1 min) after",
                    "iterations",
                    "stop",
                    "initial cost",
                    "final cost",
                    "modes",
                    "peak RSS (tree)",
                    "driver ru_maxrss",
                    "estimate",
                ],
                [
                    [
                        r["label"],
                        r["backend"] + (f" ({r['workers']} workers)" if r["backend"] == "ray" else ""),
                        c.fmt_seconds(r["seconds"]),
                        c.fmt_seconds(r["wall_seconds"]),
                        c.fmt_seconds(r["driver_cpu_seconds"]),
                        (r["load_average"] or ["-"])[0],
                        r["iterations"],
                        r["stop_reason"],
                        f"{r['initial_cost']:.6g}",
                        f"{r['final_cost']:.6g}",
                        " ".join(map(str, r["modes"])),
                        f"{r['peak_tree_rss_gb']:.2f} GB",
                        f"{r['driver_maxrss_gb']:.2f} GB",
                        f"{r['estimate_gb']:.2f} GB",
                    ]
                    for r in data["large"]
                ],
            ),
        ]
    for key, title in (
        ("defaults", "Default problems, serial solver time"),
        ("n256", "allen_cahn 256 x 256, serial solver time"),
    ):
        if data.get(key):
            parts += [
                f"## {title}: compiled vs numpy kernels",
                *provenance(data, key),
                f"Best of {data[key][0]['repeats']} (interleaved); same result = identical final cost and iterations "
                "(the kernels are bit-identical).",
                c.table(
                    [
                        "problem",
                        "compiled",
                        "numpy",
                        "speed-up",
                        "compiled CPU",
                        "numpy CPU",
                        "iterations",
                        "final cost",
                        "same result",
                    ],
                    [
                        [
                            r["label"],
                            c.fmt_seconds(r["compiled_seconds"]),
                            c.fmt_seconds(r["numpy_seconds"]),
                            f"{r['speedup']:.2f}x",
                            c.fmt_seconds(r["compiled_cpu_seconds"]),
                            c.fmt_seconds(r["numpy_cpu_seconds"]),
                            r["iterations"],
                            f"{r['final_cost']:.8g}",
                            r["same_result"],
                        ]
                        for r in data[key]
                    ],
                ),
            ]
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    parser.add_argument("--backends", nargs="+", choices=("serial", "ray"), default=["serial", "ray"])
    parser.add_argument("--workers", type=int, default=2, help="Ray workers for the large runs (default 2)")
    parser.add_argument("--repeats", type=int, default=3, help="repeats of the kernel comparisons (best of)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, serial, 2 iterations, for the smoke test")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    if args.smoke and args.out == c.DEFAULT_OUT:
        args.out = c.DEFAULT_OUT / "quick"  # a smoke run never overwrites the committed full results
    data: dict[str, Any] = {
        "benchmark": "large_problem",
        "machine": c.machine(),
        "settings": vars(args) | {"out": str(args.out)},
    }
    kept = {} if args.smoke else earlier_parts(args.out, args.parts)
    if args.smoke:
        data["large"] = part_large(SMOKE_LARGE, ["serial"], args.workers)
        data["defaults"] = part_kernels([("burgers", {"n_nodes": 20, "T": 5, "max_iter": 2})], 1)
    else:
        if "large" in args.parts:
            data["large"] = part_large(LARGE, args.backends, args.workers)
        if "defaults" in args.parts:
            data["defaults"] = part_kernels([(name, {}) for name in DEFAULTS], args.repeats)
        if "n256" in args.parts:
            data["n256"] = part_kernels([("allen_cahn", {"N": 256})], 1)
        carry_parts(data, args.parts, kept)
    paths = c.write_results(args.out, "large_problem", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
