"""This tree's serial solve against an earlier commit's, side by side, as a user runs it (``roilqr run``).

Each case runs as ``python -m driver run CASE --backend serial --output DIR``
(checkpoints every iteration, results and plots) from this tree and from a
checkout of ``--baseline`` (a directory holding another commit's tree, e.g.
``git worktree add /tmp/base COMMIT``; its packages come first on PYTHONPATH),
alternating baseline / current ``--repeats`` times.  The table gives the best
solver seconds of each side, the speed-up, the work (one-step simulations,
iterations) and the time per one-step simulation, since other changes (the
optimality certificate) alter the work a solve does, and both final costs.

    python benchmarks/speedup.py --baseline /tmp/base                 # 4 large cases, best of 3
    python benchmarks/speedup.py --baseline /tmp/base --quick         # allen_cahn 64², into results/quick/
    python benchmarks/speedup.py --baseline . --smoke --out /tmp/x    # (tests: this tree against itself)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import _common as c

FULL = [
    ("allen_cahn", {"N": 256}, 3),
    ("allen_cahn", {"N": 512}, 3),
    ("allen_cahn", {"dim": 3, "N": 64}, 3),
    ("cahn_hilliard", {"dim": 3, "N": 64}, 2),  # 1-1.5 min a run here: best of 2
]
QUICK = [("allen_cahn", {"N": 64}, 3)]
SMOKE = [("allen_cahn", {"N": 16, "max_iter": 2}, 1)]


def _commit(tree: Path) -> str:
    proc = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return proc.stdout.strip() or "unknown"


def run_once(tree: Path, problem: str, overrides: dict[str, Any], tmp: str) -> dict[str, Any]:
    out = os.path.join(tmp, f"run-{time.monotonic_ns()}")
    argv = [sys.executable, "-m", "driver", "run", problem, "--quiet", "--backend", "serial", "--output", out]
    for key, value in overrides.items():
        argv += ["--set", f"{key}={value}"]
    env = c.subprocess_env(tmp)
    env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    started = time.perf_counter()
    proc = subprocess.run(argv, cwd=str(tree), env=env, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: {' '.join(argv[2:])} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    summary = json.loads(Path(out, "summary.json").read_text())
    sims = summary["simulations"]
    sims = sum(sims.values()) if isinstance(sims, dict) else int(sims)
    return {
        "wall": wall,
        "solver": summary["seconds"],
        "iterations": summary["iterations"],
        "simulations": sims,
        "final_cost": summary["final_cost"],
        "us_per_simulation": 1e6 * summary["seconds"] / sims,
    }


def measure(cases, baseline: Path) -> list[dict[str, Any]]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="rqs-", dir="/tmp") as tmp:
        for problem, overrides, repeats in cases:
            runs: dict[str, list[dict]] = {"baseline": [], "current": []}
            for _ in range(repeats):
                for side, tree in (("baseline", baseline), ("current", c.ROOT)):
                    runs[side].append(run_once(tree, problem, overrides, tmp))
            best = {side: min(r, key=lambda x: x["solver"]) for side, r in runs.items()}
            row = {"case": f"{problem} " + " ".join(f"{k}={v}" for k, v in overrides.items()), "repeats": repeats}
            row.update({side: {"best": best[side], "runs": runs[side]} for side in runs})
            row["speedup"] = best["baseline"]["solver"] / best["current"]["solver"]
            row["speedup_wall"] = best["baseline"]["wall"] / best["current"]["wall"]
            row["speedup_per_simulation"] = best["baseline"]["us_per_simulation"] / best["current"]["us_per_simulation"]
            b, n = best["baseline"]["solver"], best["current"]["solver"]
            print(f"{row['case']:30s} solver {b:7.1f} s -> {n:7.1f} s ({row['speedup']:.2f}x), "
                  f"per simulation {row['speedup_per_simulation']:.2f}x", flush=True)  # fmt: skip
            rows.append(row)
    return rows


def markdown(data: dict) -> str:
    header = ["case", "runs", "solver, baseline → current", "speed-up", "wall, baseline → current",
              "simulations", "iterations", "µs / simulation", "per-simulation speed-up", "final cost"]  # fmt: skip
    rows = []
    for r in data["rows"]:
        b, n = r["baseline"]["best"], r["current"]["best"]
        rows.append(
            [r["case"], f"best of {r['repeats']}", f"{c.fmt_seconds(b['solver'])} → {c.fmt_seconds(n['solver'])}",
             f"{r['speedup']:.2f}×", f"{c.fmt_seconds(b['wall'])} → {c.fmt_seconds(n['wall'])}",
             f"{b['simulations']} → {n['simulations']}", f"{b['iterations']} → {n['iterations']}",
             f"{b['us_per_simulation']:.0f} → {n['us_per_simulation']:.0f}", f"{r['speedup_per_simulation']:.2f}×",
             f"{b['final_cost']:.7g} → {n['final_cost']:.7g}"]
        )  # fmt: skip
    return "\n\n".join(
        [
            "# Serial solve: this tree against a baseline commit",
            c.machine_line(data["machine"]),
            f"Command: `python benchmarks/speedup.py --baseline DIR`; baseline {data['baseline_commit']}, current "
            f"{data['current_commit']}. Each run is `roilqr run CASE --backend serial --output DIR` (checkpoints, "
            "results and plots), the two sides alternating; solver seconds from each run's summary.json, wall "
            "seconds of the whole process. *µs / simulation*: solver seconds per one-step simulation (the "
            "certificate and the basis adaptation change how many a solve runs).",
            c.table(header, rows),
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", type=Path, required=True, help="a checkout of the commit to compare with")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="allen_cahn 64²")
    mode.add_argument("--smoke", action="store_true", help="one tiny case (tests)")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    baseline = args.baseline.resolve()
    if not (baseline / "driver" / "__main__.py").is_file():
        parser.error(f"--baseline {args.baseline}: no driver/__main__.py there; give a checkout of this repository")
    cases = SMOKE if args.smoke else QUICK if args.quick else FULL
    data = {
        "benchmark": "speedup",
        "machine": c.machine(),
        "baseline_commit": _commit(baseline),
        "current_commit": _commit(c.ROOT),
    }
    data["rows"] = measure(cases, baseline)
    paths = c.write_results(args.out, "speedup", data, markdown(data), quick=args.quick or args.smoke)
    print(markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
