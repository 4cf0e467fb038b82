"""Where a large solve's time goes, as a user runs it: ``roilqr run`` with its default output.

Each case is one ``python -m driver run PROBLEM --set ... --output DIR`` process
(checkpoints after every iteration, results and plots), serial and on an
embedded cluster of 2 workers, one after the other in this run.  The split
comes from the run's own ``summary.json``:

* **simulator** -- seconds inside the model's step.  Serially these are the
  driver's own (``seconds_by_phase["simulator"]``); on the pool the workers'
  (``run.simulator_seconds``), given as a share of the workers' capacity
  (2 x solver seconds);
* **rollout work** -- the rollout phases (forward, rollouts, line search,
  certificate) less the simulator: the per-row work around the kernel (lift
  Phi da, batch assembly, projection Phi^T x, costs); on the pool it is the phases'
  wall time, which holds the workers' whole rows and the pool's calls;
* **linear algebra** -- POD, identification and the Riccati sweep (pod,
  identification, backward);
* **overhead** -- the solver's time in no phase: checkpoints and progress lines
  (the first forward pass counts in forward and simulator since 4e3b984: its
  first step also loads the model's compiled kernels, about 0.5 s);
* **outside** -- 1 - simulator / solver (serial): what the driver's own work costs;
* **start + results** -- the process wall time less the solver's: imports,
  the cluster's start and stop, results and plots.

Before the timed runs, one untimed serial iteration of each problem and
dimension's first case fills numba's cache, as a user's second run finds it
(a grid that large, so that the threaded variants compile too): in a fresh clone
the first case otherwise compiles the row-wise kernels inside its rollouts
(allen_cahn 256² read 82 % rollout work so).

    python benchmarks/solve_profile.py            # allen_cahn 256², 512², 64³ and cahn_hilliard 64³ (about 10 min here)
    python benchmarks/solve_profile.py --quick    # allen_cahn 64² and 16³, into benchmarks/results/quick/
    python benchmarks/solve_profile.py --smoke --out /tmp/x
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from typing import Any

import _common as c

FULL = [
    ("allen_cahn", {"N": 256}),
    ("allen_cahn", {"N": 512}),
    ("allen_cahn", {"dim": 3, "N": 64}),
    ("cahn_hilliard", {"dim": 3, "N": 64}),
]
QUICK = [("allen_cahn", {"N": 64}), ("allen_cahn", {"dim": 3, "N": 16})]
SMOKE = [("allen_cahn", {"N": 16, "max_iter": 2})]
BACKENDS = (("serial", ["--backend", "serial"]), ("2 workers", ["--backend", "ray", "--workers", "2"]))
ROLLOUT = ("forward", "rollouts", "line_search", "certificate")
ALGEBRA = ("pod", "identification", "backward")


def label(problem: str, overrides: dict[str, Any]) -> str:
    sets = " ".join(f"{k}={v}" for k, v in overrides.items())
    return f"{problem} {sets}".strip()


def run_case(problem: str, overrides: dict[str, Any], flags: list[str], tmp: str) -> dict[str, Any]:
    """One ``roilqr run`` process; its wall time and the split read back from its summary.json."""
    out = os.path.join(tmp, f"run-{time.monotonic_ns()}")
    argv = [sys.executable, "-m", "driver", "run", problem, "--quiet", "--output", out, *flags]
    for key, value in overrides.items():
        argv += ["--set", f"{key}={value}"]
    env = c.subprocess_env(tmp)
    started = time.perf_counter()
    proc = subprocess.run(argv, cwd=str(c.ROOT), env=env, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv[2:])} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    with open(os.path.join(out, "summary.json")) as fh:
        summary = json.load(fh)
    phases, solver = summary["seconds_by_phase"], summary["seconds"]
    workers = summary["run"].get("workers") or 1
    simulations = sum(summary["simulations"].values())
    serial = "serial" in flags
    simulator = phases["simulator"] if serial else summary["run"].get("simulator_seconds", 0.0)
    return {
        "wall": wall,
        "solver": solver,
        "iterations": summary["iterations"],
        "final_cost_hex": float(summary["final_cost"]).hex(),
        "simulations": simulations,
        "workers": workers,
        "simulator": simulator,
        "simulator_share": simulator / (solver if serial else workers * solver),
        "rollout_work": sum(phases[p] for p in ROLLOUT),
        "linear_algebra": sum(phases[p] for p in ALGEBRA),
        "overhead": phases["overhead"],
        "outside": 1.0 - simulator / solver if serial else None,
        "start_and_results": wall - solver,
        "us_per_simulation": 1e6 * simulator / simulations if simulations else None,
        "seconds_by_phase": phases,
    }


def warm_up(cases: list[tuple[str, dict[str, Any]]], tmp: str) -> None:
    """One untimed serial iteration per (problem, dimension): numba's cache compiled, as for a user."""
    seen = set()
    for problem, overrides in cases:
        if (problem, overrides.get("dim", 2)) not in seen:
            seen.add((problem, overrides.get("dim", 2)))
            run_case(problem, {**overrides, "max_iter": 1}, ["--backend", "serial"], tmp)


def measure(cases: list[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="rqp-", dir="/tmp") as tmp:
        warm_up(cases, tmp)
        for problem, overrides in cases:
            for name, flags in BACKENDS:
                row = {"case": label(problem, overrides), "backend": name}
                row.update(run_case(problem, overrides, flags, tmp))
                print(f"{row['case']:32s} {name:10s} wall {row['wall']:7.1f} s, solver {row['solver']:7.1f} s, "
                      f"simulator {100 * row['simulator_share']:4.0f} %", flush=True)  # fmt: skip
                rows.append(row)
    return rows


def markdown(data: dict[str, Any]) -> str:
    rows = []
    for r in data["rows"]:

        def pct(x: float, r: dict = r) -> str:  # of the solver's time
            return f"{100 * x / r['solver']:.0f}%"

        rows.append(
            [
                r["case"],
                r["backend"],
                c.fmt_seconds(r["wall"]),
                c.fmt_seconds(r["solver"]),
                f"{c.fmt_seconds(r['simulator'])} ({100 * r['simulator_share']:.0f}%)",
                f"{c.fmt_seconds(r['rollout_work'])} ({pct(r['rollout_work'])})",
                f"{c.fmt_seconds(r['linear_algebra'])} ({pct(r['linear_algebra'])})",
                f"{c.fmt_seconds(r['overhead'])} ({pct(r['overhead'])})",
                "-" if r["outside"] is None else f"{100 * r['outside']:.0f}%",
                c.fmt_seconds(r["start_and_results"]),
                c.fmt(r["us_per_simulation"]),
            ]
        )
    same = {}
    for r in data["rows"]:
        same.setdefault(r["case"], set()).add(r["final_cost_hex"])
    differ = [case for case, costs in same.items() if len(costs) > 1]
    bits = "NO: " + ", ".join(differ) if differ else "yes"
    header = ["case", "backend", "wall", "solver", "simulator", "rollout work", "linear algebra", "overhead",
              "outside", "start + results", "µs / simulation"]  # fmt: skip
    return "\n\n".join(
        [
            "# Where a large solve's time goes",
            c.machine_line(data["machine"]),
            "Each row is one `roilqr run CASE --output DIR` process (checkpoints every iteration, results and plots), "
            "serial or on an embedded cluster of 2 workers (command: `python benchmarks/solve_profile.py`). "
            "*simulator*: time inside the model's step (serial: the driver's, as a share of the solver's time; "
            "2 workers: the workers', as a share of 2 x the solver's time). *rollout work*: the rollout phases less "
            "the simulator (serial: the per-row work around the kernel; 2 workers: the phases' wall time). "
            "*linear algebra*: POD, identification, Riccati. "
            "*overhead*: checkpoints, progress (the first forward pass, whose first step loads the compiled kernels, "
            "is in the simulator and the rollout work). "
            "*outside*: 1 - simulator / solver. *start + results*: process wall less the solver's time. "
            "Percentages are of the solver's time unless said.",
            c.table(header, rows),
            f"Final costs bit-identical between serial and 2 workers in every case: {bits}.",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="allen_cahn 64² and 16³")
    mode.add_argument("--smoke", action="store_true", help="one tiny case (tests)")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    cases = SMOKE if args.smoke else QUICK if args.quick else FULL
    data = {"benchmark": "solve_profile", "machine": c.machine(), "cases": [label(p, o) for p, o in cases]}
    data["rows"] = measure(cases)
    paths = c.write_results(args.out, "solve_profile", data, markdown(data), quick=args.quick or args.smoke)
    print(markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
