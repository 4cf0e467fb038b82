"""Seconds per iteration of the Ray pool, measured and predicted by the pool's cost model.

For each case (default: allen_cahn N = 256, allen_cahn N = 512, burgers) this
runs a fixed number of RO-ILQR iterations (tol = 0, so every run does the same
ones) on the serial backend and on pools of 1 .. --max-workers workers (an
embedded cluster with --max-workers CPUs), all in one run, and reports

* measured seconds per iteration, and the pool overhead per iteration =
  pool s/it - (serial rollout phases / W + serial driver phases): everything
  beyond a perfect split of the serial rollout work;
* the prediction of ``workers.costmodel.CostModel`` for the same runs and for
  W = 1, 2, 4, ..., 64: driver phases (POD, identification, backward; measured
  on the serial run) + per phase ceil(U / W) x (c + rows/U x s), with s the
  per-row time of the serial run (rollouts / (T x pairs), line search / E),
  c the pool's measured per-call overhead, U the model's unit count
  (perturbations: up to T x pairs units; line search: up to E candidates);
* the pool's per-phase utilisation and units (``WorkerPool.phase_stats``).

    python benchmarks/scaling.py                            # the three cases, 1 .. cores workers, 3 iterations
    python benchmarks/scaling.py --smoke --out /tmp/s       # tiny, for the smoke test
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
CASES = {
    "allen_cahn-256": ("allen_cahn", {"N": 256}),
    "allen_cahn-512": ("allen_cahn", {"N": 512}),
    "burgers": ("burgers", {}),
}
PREDICT_W = (1, 2, 4, 8, 16, 32, 64)


def per_iteration(summary: dict[str, Any]) -> dict[str, float]:
    iters = max(summary["iterations"], 1)
    phases = summary["phase_seconds"]
    return {
        "seconds_per_iteration": sum(phases.values()) / iters,
        "rollout_seconds_per_iteration": sum(phases[p] for p in ROLLOUT_PHASES) / iters,
        "driver_seconds_per_iteration": sum(phases[p] for p in DRIVER_PHASES) / iters,
        **{f"{p}_seconds_per_iteration": phases[p] / iters for p in phases},
    }


def predict(base: dict[str, float], shape: dict[str, int], overhead_s: float, workers: int) -> float:
    """The cost model's seconds per iteration on ``workers`` workers, from the serial run's phases."""
    from workers.costmodel import CostModel

    model = CostModel(overhead_s=overhead_s)
    rows, cands = shape["horizon"] * shape["pairs"], shape["candidates"]
    perturb = model.predict("perturb", rows, workers, rows, row_s=base["rollouts_seconds_per_iteration"] / rows)
    line = model.predict("candidates", cands, workers, cands, row_s=base["line_search_seconds_per_iteration"] / cands)
    forward = overhead_s  # answered from the cache of the worker that simulated the accepted candidate
    return base["driver_seconds_per_iteration"] + perturb + line + forward


def run_case(label: str, args: argparse.Namespace) -> dict[str, Any]:
    name, extra = CASES[label]
    overrides = {**extra, **args.overrides.get(label, {}), "max_iter": args.max_iter, "tol": 0.0, "seed": args.seed}
    serial, result, rc = _runs.run_solver(name, overrides)
    base = per_iteration(serial)
    shape = {"horizon": rc.build_problem().horizon, "pairs": max(serial["pairs"]), "candidates": len(rc.solver.steps)}
    rows = [{"backend": "serial", "workers": 0, "final_cost": serial["final_cost"], **base}]
    print(f"{label:15s} serial   {base['seconds_per_iteration']:8.3f} s/it", flush=True)
    overhead = []
    for k in range(1, args.max_workers + 1):
        summary, _, _ = _runs.run_solver(name, overrides, backend="ray", workers=k)
        stats = summary["pool"]  # per iteration, per phase: units, utilisation, the measured call overhead
        it = per_iteration(summary)
        call_overhead = next((s[ph]["call_overhead_s"] for s in stats for ph in s), 7e-4)
        overhead.append(call_overhead)
        row = {
            "backend": "ray",
            "workers": k,
            "workers_alive": summary["workers"],
            "final_cost": summary["final_cost"],
            **it,
            "pool_overhead_seconds_per_iteration": it["seconds_per_iteration"]
            - base["rollout_seconds_per_iteration"] / k
            - base["driver_seconds_per_iteration"],
            "call_overhead_s": call_overhead,
            "utilisation": {
                ph: sum(s[ph]["utilisation"] for s in stats if ph in s) / max(1, sum(ph in s for s in stats))
                for ph in ("perturb", "candidates")
            },
            "units": {ph: [s.get(ph, {}).get("units") for s in stats] for ph in ("perturb", "candidates")},
            "bit_identical_to_serial": summary["final_cost"] == serial["final_cost"]
            and summary["costs"] == serial["costs"],
        }
        rows.append(row)
        print(
            f"{label:15s} ray x{k:<3d} {it['seconds_per_iteration']:8.3f} s/it  overhead "
            f"{row['pool_overhead_seconds_per_iteration']:+.3f}  "
            f"utilisation {row['utilisation']}  units {row['units']}"
            + ("" if row["bit_identical_to_serial"] else "  NOT IDENTICAL"),
            flush=True,
        )
    c_s = sorted(overhead)[len(overhead) // 2] if overhead else 7e-4
    for r in rows:
        r["predicted_seconds_per_iteration"] = (
            base["seconds_per_iteration"] if r["workers"] == 0 else predict(base, shape, c_s, r["workers"])
        )
    pred = {w: predict(base, shape, c_s, w) for w in PREDICT_W}
    t1 = pred[1]
    return {
        "case": label,
        "problem": serial["problem"],
        "shape": shape,
        "call_overhead_s": c_s,
        "rows": rows,
        "predicted": [
            {
                "workers": w,
                "seconds_per_iteration": s,
                "speedup": base["seconds_per_iteration"] / s,
                "efficiency_vs_1": t1 / (w * s),
            }
            for w, s in pred.items()
        ],
    }


def markdown(data: dict[str, Any]) -> str:
    parts = [
        "# Ray pool scaling: measured and the cost model",
        c.machine_line(data["machine"]),
        f"{data['settings']['max_iter']} iterations per run (tol = 0), seed {data['settings']['seed']}; embedded "
        "cluster with "
        f"{data['settings']['max_workers']} CPUs, one CPU per worker. s/it = seconds per iteration (mean). Pool "
        "overhead = "
        "s/it - (serial rollout phases / W + serial driver phases). Model: driver phases + per phase ceil(U/W) (c + "
        "rows/U s), "
        "s from the serial run, c the measured call overhead. Efficiency = t(1) / (W t(W)).",
    ]
    for case in data["results"]:
        sh = case["shape"]
        parts.append(
            f"## {case['case']} (T = {sh['horizon']}, {sh['pairs']} pairs per step, {sh['candidates']} candidates; c "
            f"= {case['call_overhead_s'] * 1e3:.2f} ms)"
        )
        body = []
        for r in case["rows"]:
            ray = r["backend"] == "ray"
            util = r.get("utilisation", {})
            body.append(
                [
                    f"ray, {r['workers']}" if ray else "serial",
                    c.fmt(r["seconds_per_iteration"]),
                    c.fmt(r["predicted_seconds_per_iteration"]),
                    c.fmt(r.get("pool_overhead_seconds_per_iteration")) if ray else "-",
                    f"{c.fmt(util.get('perturb'), 2)} / {c.fmt(util.get('candidates'), 2)}" if ray else "-",
                    ("yes" if r["bit_identical_to_serial"] else "**no**") if ray else "-",
                ]
            )
        parts.append(
            c.table(
                [
                    "backend, W",
                    "measured s/it",
                    "model s/it",
                    "pool overhead / it",
                    "utilisation perturb / line search",
                    "same bits",
                ],
                body,
            )
        )
        parts.append(
            c.table(
                ["W", *[str(p["workers"]) for p in case["predicted"]]],
                [
                    ["model s/it", *[c.fmt(p["seconds_per_iteration"]) for p in case["predicted"]]],
                    ["model speed-up vs serial", *[c.fmt(p["speedup"]) for p in case["predicted"]]],
                    ["model efficiency t(1)/(W t(W))", *[c.fmt(p["efficiency_vs_1"], 2) for p in case["predicted"]]],
                ],
            )
        )
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    parser.add_argument(
        "--max-workers",
        type=int,
        default=min(os.cpu_count() or 1, 2),
        help="largest measured pool (default: min(cores, 2))",
    )
    parser.add_argument("--max-iter", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="tiny problems, 1 iteration, at most 2 workers; never writes the committed results",
    )
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    args.overrides = {}
    if args.smoke:
        args.max_iter, args.max_workers = 1, min(args.max_workers, 2)
        args.overrides = {"allen_cahn-256": {"N": 12}, "allen_cahn-512": {"N": 16}, "burgers": {"n_nodes": 20, "T": 5}}
        if args.out == c.DEFAULT_OUT:
            args.out = c.DEFAULT_OUT / "quick"
    from workers.cluster import connect

    data: dict[str, Any] = {
        "benchmark": "scaling",
        "machine": c.machine(),
        "results": [],
        "settings": {
            "cases": args.cases,
            "max_workers": args.max_workers,
            "max_iter": args.max_iter,
            "seed": args.seed,
            "smoke": args.smoke,
        },
    }
    shutdown = connect(None, args.max_workers)
    try:
        _runs.warm_up()
        for label in args.cases:
            data["results"].append(run_case(label, args))
    finally:
        shutdown()
    data["all_bit_identical"] = all(
        r["bit_identical_to_serial"] for case in data["results"] for r in case["rows"] if r["backend"] == "ray"
    )
    paths = c.write_results(args.out, "scaling", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0 if data["all_bit_identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
