"""Seconds per iteration and parallel efficiency of the Ray rollout pool, against the serial backend.

For allen_cahn at each --sizes N (default 128 and 256) this runs a fixed number
of RO-ILQR iterations (--max-iter, tol = 0 so that every run does the same
iterations) on the serial backend and on a ``workers.pool.WorkerPool`` of
1, 2, ..., --max-workers workers (an embedded Ray cluster with --max-workers
CPUs), all in one run.  From the per-iteration records it reports

* seconds per iteration, split into the rollout phases (forward, perturbation
  rollouts, line search: the work the pool distributes) and the driver's own
  phases (POD, identification, backward pass);
* speed-up over serial and parallel efficiency = speed-up / workers, for the
  whole iteration and for the rollout phases alone;
* pool overhead = pool time per iteration - (serial rollout-phase time /
  workers + serial driver-phase time): everything beyond a perfect split of
  the serial rollout work (Ray calls, publishing the nominal, which the
  solver times under "pod", transfer of results, chunk imbalance, the forward
  pass the serial backend takes from the accepted candidate instead);
* whether every backend gave the bit-identical final cost (determinism).

    python benchmarks/scaling.py                       # N = 128, 256; 1 .. cores workers; 3 iterations
    python benchmarks/scaling.py --sizes 128 --max-workers 2 --max-iter 5
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

import _common as c
import _runs

ROLLOUT_PHASES = ("forward", "rollouts", "line_search")
DRIVER_PHASES = ("pod", "identification", "backward")


def per_iteration(summary: dict[str, Any]) -> dict[str, float]:
    iters = max(summary["iterations"], 1)
    phases = summary["phase_seconds"]
    rollout = sum(phases[p] for p in ROLLOUT_PHASES) / iters
    driver = sum(phases[p] for p in DRIVER_PHASES) / iters
    return {
        "seconds_per_iteration": sum(phases.values()) / iters,
        "rollout_seconds_per_iteration": rollout,
        "driver_seconds_per_iteration": driver,
        **{f"{p}_seconds_per_iteration": phases[p] / iters for p in phases},
    }


def run_size(n: int, args: argparse.Namespace) -> list[dict[str, Any]]:
    overrides = {"N": n, "max_iter": args.max_iter, "tol": 0.0, "seed": args.seed}
    rows = []
    serial, _, _ = _runs.run_solver("allen_cahn", overrides)
    base = per_iteration(serial)
    rows.append({"N": n, "backend": "serial", "workers": 0, "startup_seconds": 0.0, "iterations": serial["iterations"], "final_cost": serial["final_cost"], **base})
    print(f"N={n:4d} serial     {base['seconds_per_iteration']:8.3f} s/it  (rollouts {base['rollout_seconds_per_iteration']:.3f})", flush=True)
    for k in range(1, args.max_workers + 1):
        summary, _, _ = _runs.run_solver("allen_cahn", overrides, backend="ray", workers=k)
        it = per_iteration(summary)
        speedup = base["seconds_per_iteration"] / it["seconds_per_iteration"]
        rollout_speedup = base["rollout_seconds_per_iteration"] / it["rollout_seconds_per_iteration"]
        row = {
            "N": n,
            "backend": "ray",
            "workers": k,
            "workers_alive": summary["workers"],
            "startup_seconds": summary["startup_seconds"],
            "iterations": summary["iterations"],
            "final_cost": summary["final_cost"],
            **it,
            "speedup": speedup,
            "efficiency": speedup / k,
            "rollout_speedup": rollout_speedup,
            "rollout_efficiency": rollout_speedup / k,
            "pool_overhead_seconds_per_iteration": it["seconds_per_iteration"] - base["rollout_seconds_per_iteration"] / k - base["driver_seconds_per_iteration"],
            "bit_identical_to_serial": summary["final_cost"] == serial["final_cost"] and summary["iterations"] == serial["iterations"],
        }
        rows.append(row)
        print(
            f"N={n:4d} ray x{k:<3d}   {it['seconds_per_iteration']:8.3f} s/it  (rollouts {it['rollout_seconds_per_iteration']:.3f}, "
            f"overhead {row['pool_overhead_seconds_per_iteration']:+.3f})  speed-up {speedup:.2f}  efficiency {row['efficiency']:.2f}"
            + ("" if row["bit_identical_to_serial"] else "  NOT IDENTICAL TO SERIAL"),
            flush=True,
        )
    return rows


def markdown(data: dict[str, Any]) -> str:
    header = ["N", "backend", "s / iteration", "rollout phases", "driver phases", "speed-up", "efficiency", "rollout speed-up", "rollout efficiency", "pool overhead / it", "pool start", "same result"]
    body = []
    for r in data["results"]:
        ray = r["backend"] == "ray"
        body.append(
            [
                f"{r['N']}x{r['N']}", f"ray, {r['workers']} worker(s)" if ray else "serial",
                c.fmt(r["seconds_per_iteration"]), c.fmt(r["rollout_seconds_per_iteration"]), c.fmt(r["driver_seconds_per_iteration"]),
                c.fmt(r.get("speedup", 1.0)), c.fmt(r.get("efficiency")), c.fmt(r.get("rollout_speedup", 1.0)), c.fmt(r.get("rollout_efficiency")),
                c.fmt(r.get("pool_overhead_seconds_per_iteration")), c.fmt_seconds(r["startup_seconds"]) if ray else "-",
                ("yes" if r["bit_identical_to_serial"] else "**no**") if ray else "-",
            ]
        )
    s = data["settings"]
    return "\n\n".join(
        [
            "# Ray pool scaling (allen_cahn, RO-ILQR)",
            c.machine_line(data["machine"]),
            f"{s['max_iter']} iterations per run (tol = 0), seed {s['seed']}; embedded Ray cluster with {s['max_workers']} CPUs, one CPU per worker. "
            "Times in seconds per iteration (mean over the iterations). Rollout phases = forward + perturbation rollouts + line "
            "search; driver phases = POD (for the pool: including publishing the nominal) + identification + backward pass. "
            "Efficiency = speed-up / workers. Pool overhead = s / iteration - (serial rollout phases / workers + serial driver "
            "phases): the time beyond a perfect split of the serial rollout work. \"same result\": the final cost is "
            "bit-identical to serial.",
            c.table(header, body),
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256], help="allen_cahn grid sizes N")
    parser.add_argument("--max-workers", type=int, default=os.cpu_count() or 1, help="largest pool (default: this machine's cores)")
    parser.add_argument("--max-iter", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="N = 12, 1 iteration, at most 2 workers, for the smoke test")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    if args.smoke:
        args.sizes, args.max_iter, args.max_workers = [12], 1, min(args.max_workers, 2)
    from workers.cluster import connect

    data: dict[str, Any] = {
        "benchmark": "scaling",
        "machine": c.machine(),
        "settings": {"problem": "allen_cahn", "sizes": args.sizes, "max_workers": args.max_workers, "max_iter": args.max_iter, "seed": args.seed, "smoke": args.smoke},
        "results": [],
    }
    shutdown = connect(None, args.max_workers)
    try:
        _runs.warm_up()
        for n in args.sizes:
            data["results"] += run_size(n, args)
    finally:
        shutdown()
    data["all_bit_identical"] = all(r["bit_identical_to_serial"] for r in data["results"] if r["backend"] == "ray")
    paths = c.write_results(args.out, "scaling", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0 if data["all_bit_identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
