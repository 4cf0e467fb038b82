"""A large problem: allen_cahn on a 256 x 256 grid (65 536 states) solved by RO-ILQR.

Full-order ILQR is out of reach at this size (p = 65 536: each iteration would
need 65 540 perturbation pairs per step and a 65 536-dimensional Riccati
pass); RO-ILQR works with a handful of POD modes.  Reported: wall time,
iterations, modes per iteration, cost per iteration, seconds by phase, the
peak resident memory of the driver, and the largest perturbation batch
(capped at ``rollouts.MAX_BATCH_ENTRIES`` state entries per simulator call).

    python benchmarks/large_problem.py                          # serial
    python benchmarks/large_problem.py --backend ray --workers 2   # writes large_problem_ray.{json,md}
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

import _common as c
import _runs
from roilqr_dist import rollouts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--N", type=int, default=256, help="grid size (default 256)")
    parser.add_argument("--backend", choices=("serial", "ray"), default="serial")
    parser.add_argument("--workers", type=int, help="Ray pool size (default: the machine's cores)")
    parser.add_argument("--max-iter", type=int, help="iteration cap (default: the preset's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="N = 32, 2 iterations, for the smoke test")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    if args.smoke:
        args.N, args.max_iter = 32, args.max_iter or 2
    overrides: dict[str, Any] = {"N": args.N, "seed": args.seed}
    if args.max_iter is not None:
        overrides["max_iter"] = args.max_iter

    progress = []

    def on_iteration(record):
        progress.append(record)
        print(f"  iteration {record.iteration:3d}  cost {record.cost:.8g}  modes {record.modes:3d}  {sum(record.seconds.values()):7.2f} s", flush=True)

    started = time.perf_counter()
    summary, result, run_config = _runs.run_solver("allen_cahn", overrides, backend=args.backend, workers=args.workers, on_iteration=on_iteration)
    wall = time.perf_counter() - started
    n_x = summary["problem"]["n_x"]
    largest_pairs = max(summary["pairs"]) if summary["pairs"] else 0
    per_group = max(1, rollouts.MAX_BATCH_ENTRIES // (2 * max(largest_pairs, 1) * n_x))
    steps_per_call = min(per_group, summary["problem"]["T"])
    summary.update(
        {
            "wall_seconds_including_setup": wall,
            "backend": args.backend,
            "largest_perturbation_batch_rows": 2 * largest_pairs * steps_per_call,
            "largest_perturbation_batch_gb": 2 * largest_pairs * steps_per_call * n_x * 8 / 1e9,
            "max_batch_entries": rollouts.MAX_BATCH_ENTRIES,
            "peak_rss_gb": _runs.peak_rss_gb(),
        }
    )
    settings = {"N": args.N, "backend": args.backend, "workers": args.workers, "max_iter": args.max_iter, "seed": args.seed}
    data = {"benchmark": "large_problem", "machine": c.machine(), "settings": settings, "result": summary}
    phases = ", ".join(f"{p} {c.fmt_seconds(s)}" for p, s in summary["phase_seconds"].items())
    md = "\n\n".join(
        [
            f"# Large problem: allen_cahn {args.N} x {args.N} ({n_x} states), RO-ILQR",
            c.machine_line(data["machine"]),
            c.table(
                ["backend", "wall time", "iterations", "stop", "initial cost", "final cost", "modes per iteration", "peak RSS (driver)"],
                [[
                    args.backend + (f" ({args.workers or 'all'} workers)" if args.backend == "ray" else ""),
                    c.fmt_seconds(summary["seconds"]), summary["iterations"], summary["stop_reason"],
                    f"{summary['initial_cost']:.6g}", f"{summary['final_cost']:.6g}", " ".join(map(str, summary["modes"])),
                    f"{summary['peak_rss_gb']:.2f} GB",
                ]],
            ),
            f"Seconds by phase: {phases}. Largest perturbation call: {summary['largest_perturbation_batch_rows']} rows "
            f"({summary['largest_perturbation_batch_gb']:.2f} GB of states; cap {rollouts.MAX_BATCH_ENTRIES} entries per call). "
            f"One-step simulations: {summary['one_step_simulations']}.",
        ]
    )
    paths = c.write_results(args.out, "large_problem" if args.backend == "serial" else "large_problem_ray", data, md)
    print(f"{summary['seconds']:.1f} s, {summary['iterations']} iterations, cost {summary['initial_cost']:.6g} -> {summary['final_cost']:.6g}, modes {summary['modes']}")
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0 if math.isfinite(summary["final_cost"]) else 1


if __name__ == "__main__":
    sys.exit(main())
