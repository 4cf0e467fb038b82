"""The paper's table, measured here: training time of full-order ILQR vs RO-ILQR, and the LTV identification size.

For burgers (100 nodes), allen_cahn (50 x 50) and cahn_hilliard (20 x 20), RO-ILQR
(basis = pod) and full-order ILQR (basis = identity) run from the same initial
guess and seed on the serial backend.  Reported per run: wall time, iterations,
final cost, and the identification dimension (n_x + n_u for ILQR, p + n_u for
RO-ILQR), and per problem the ratios time(ILQR) / time(RO-ILQR) and
cost(RO-ILQR) / cost(ILQR), beside the paper's numbers (2-core 2.9 GHz laptop).

Full-order ILQR on allen_cahn 50 x 50 has p = 2500: each iteration identifies ten
2504-parameter least-squares models from 2504 perturbation pairs per step and
runs a 2500-dimensional Riccati pass.  So every ILQR run does one iteration
first and projects its total (that iteration's time x RO-ILQR's iteration
count); when the projection exceeds --fo-budget (or --fo-max-iter is given) it
stops early, and the table shows the measured iterations, the per-iteration
time and an extrapolated total, labelled as such.

    python benchmarks/paper_table.py                  # paper sizes (allen_cahn ILQR capped by --fo-budget)
    python benchmarks/paper_table.py --quick          # allen_cahn 20 x 20: a few minutes
    python benchmarks/paper_table.py --fo-budget 7200 # let allen_cahn 50 x 50 ILQR run to the end if it fits
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

import _common as c
import _runs

# The paper's Tables (training time in s; identification dimension n_x + n_u vs l + n_u),
# and its statement that RO-ILQR's cost is within 14 % of the full-order optimum.
PAPER = {
    "burgers": {"ilqr_s": 146.99, "roilqr_s": 13.01, "dim_fo": 102, "dim_ro": 9, "size": "100 nodes"},
    "allen_cahn": {"ilqr_s": 2292.38, "roilqr_s": 53.21, "dim_fo": 2504, "dim_ro": 7, "size": "50x50"},
    "cahn_hilliard": {"ilqr_s": 5295.21, "roilqr_s": 209.83, "dim_fo": 404, "dim_ro": 9, "size": "20x20"},
}
PAPER_COST_GAP = 0.14
PAPER_MACHINE = "a laptop with a 2-core CPU @ 2.9 GHz and 12 GB RAM, no multi-threading"


def run_problem(name: str, size: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    common = dict(size, seed=args.seed, preset=args.preset)
    if args.max_iter is not None:
        common["max_iter"] = args.max_iter
    ro, _, _ = _runs.run_solver(name, dict(common, basis="pod"))
    print(
        f"{name:14s} RO-ILQR  {ro['seconds']:8.2f} s  {ro['iterations']:3d} it  cost {ro['final_cost']:.6g}  p+n_u "
        f"{ro['identification_dim_max']}",
        flush=True,
    )
    fo = _runs.run_capped(name, dict(common, basis="identity"), ro["iterations"], args.fo_max_iter, args.fo_budget)
    label = " (TRUNCATED, extrapolated {:.0f} s)".format(fo["extrapolated_seconds"]) if fo["truncated"] else ""
    print(
        f"{name:14s} ILQR     {fo['seconds']:8.2f} s  {fo['iterations']:3d} it  cost {fo['final_cost']:.6g}  n_x+n_u "
        f"{fo['identification_dim_max']}{label}",
        flush=True,
    )
    fo_time = fo.get("extrapolated_seconds", fo["seconds"])
    # RO-ILQR's cost after as many iterations as a capped ILQR run did: the like-for-like comparison there.
    k = min(fo["iterations"], len(ro["costs"]))
    ro_cost_k = ro["costs"][k - 1] if k > 0 else ro["initial_cost"]
    return {
        "problem": name,
        "size": ro["problem"]["size"],
        "roilqr": ro,
        "ilqr": fo,
        "time_ratio_fo_over_ro": fo_time / ro["seconds"],
        "time_ratio_is_extrapolated": fo["truncated"],
        "cost_ratio_ro_over_fo": ro["final_cost"] / fo["final_cost"],
        "cost_ratio_vs_truncated_fo": fo["truncated"],
        "cost_ratio_ro_over_fo_same_iterations": ro_cost_k / fo["final_cost"],
        "paper": PAPER[name],
    }


def markdown(data: dict[str, Any]) -> str:
    rows = []
    for r in data["results"]:
        paper = r["paper"]
        for method, key, paper_s, paper_dim in (
            ("ILQR", "ilqr", paper["ilqr_s"], paper["dim_fo"]),
            ("RO-ILQR", "roilqr", paper["roilqr_s"], paper["dim_ro"]),
        ):
            s = r[key]
            dims = (
                s["identification_dim_max"]
                if s["identification_dim_max"] == s["identification_dim_last"]
                else f"{s['identification_dim_last']} (max {s['identification_dim_max']})"
            )
            wall = c.fmt_seconds(s["seconds"])
            iters = str(s["iterations"])
            if s.get("truncated"):
                wall = (
                    f"{wall} for {s['iterations']} it; **extrapolated "
                    f"{c.fmt_seconds(s['extrapolated_seconds'])}** for {s['extrapolated_iterations']} it"
                )
                iters += " (capped)"
            rows.append(
                [
                    f"{r['problem']} ({r['size']})",
                    method,
                    wall,
                    c.fmt_seconds(s["seconds_per_iteration"]),
                    iters,
                    f"{s['final_cost']:.6g}",
                    s["stop_reason"],
                    dims,
                    c.fmt_seconds(paper_s),
                    paper_dim,
                ]
            )
    table = c.table(
        [
            "problem",
            "method",
            "wall time",
            "s / iteration",
            "iterations",
            "final cost",
            "stop",
            "ID dim (n + n_u)",
            "paper time",
            "paper ID dim",
        ],
        rows,
    )
    ratio_rows = []
    for r in data["results"]:
        paper = r["paper"]
        t = c.fmt(r["time_ratio_fo_over_ro"]) + (" (extrapolated)" if r["time_ratio_is_extrapolated"] else "")
        cost = f"{r['cost_ratio_ro_over_fo']:.6f}" + (" (vs truncated ILQR)" if r["cost_ratio_vs_truncated_fo"] else "")
        same = (
            f"{r['cost_ratio_ro_over_fo_same_iterations']:.6f} after {r['ilqr']['iterations']} it"
            if r["ilqr"]["truncated"]
            else "-"
        )
        ratio_rows.append(
            [
                f"{r['problem']} ({r['size']})",
                t,
                c.fmt(paper["ilqr_s"] / paper["roilqr_s"]),
                cost,
                same,
                f"<= {1 + PAPER_COST_GAP:.2f}",
            ]
        )
    ratios = c.table(
        [
            "problem",
            "time ILQR / RO-ILQR",
            "paper",
            "final cost RO-ILQR / ILQR",
            "after ILQR's iterations (capped runs)",
            "paper",
        ],
        ratio_rows,
    )
    s = data["settings"]
    notes = [
        "# ILQR vs RO-ILQR (the paper's Tables)",
        c.machine_line(data["machine"]),
        f"Serial backend, preset `{s['preset']}`, seed {s['seed']}, init random (the same initial guess for both "
        "methods)"
        + (f", max_iter {s['max_iter']}" if s["max_iter"] is not None else "")
        + f". Paper: {PAPER_MACHINE}. ILQR = the same loop with basis = identity (p = n_x).",
        table,
        ratios,
        "ID dim: the number of unknowns per row of each step's least-squares identification, n_x + n_u (ILQR) or "
        "p + n_u (RO-ILQR, p = POD modes at the last iteration, max over iterations in brackets).",
    ]
    if any(r["ilqr"].get("truncated") for r in data["results"]):
        notes.append(
            "**Extrapolated** (capped ILQR runs): the run did the iterations shown, then stopped because its first "
            f"iteration projected a total above --fo-budget ({s['fo_budget']:.0f} s) or --fo-max-iter was given. The "
            "extrapolated time is the measured time plus the mean time per iteration times the iterations RO-ILQR "
            "needed (ILQR and RO-ILQR took the same number of iterations on every problem run to the end here); its "
            "cost is that of the truncated run, not an optimum."
        )
    return "\n\n".join(notes)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    size = parser.add_mutually_exclusive_group()
    size.add_argument(
        "--quick", action="store_true", help="allen_cahn at 20 x 20 (cahn_hilliard stays 20 x 20): a few minutes"
    )
    size.add_argument("--smoke", action="store_true", help="tiny grids and 2 iterations, for the smoke test")
    parser.add_argument("--problems", nargs="+", choices=list(PAPER), default=list(PAPER))
    parser.add_argument("--preset", choices=("default", "paper"), default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-iter", type=int, help="iteration cap for both methods (default: the preset's)")
    parser.add_argument(
        "--fo-max-iter",
        type=int,
        help="stop full-order ILQR after this many iterations (reported as truncated, with an extrapolation)",
    )
    parser.add_argument(
        "--fo-budget",
        type=float,
        default=900.0,
        help="seconds a full-order ILQR run may be projected to take before it is capped (default 900)",
    )
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes = _runs.SMOKE_SIZES if args.smoke else _runs.QUICK_SIZES if args.quick else _runs.PAPER_SIZES
    if args.smoke and args.max_iter is None:
        args.max_iter = 2
    data: dict[str, Any] = {
        "benchmark": "paper_table",
        "machine": c.machine(),
        "settings": {
            "mode": "smoke" if args.smoke else "quick" if args.quick else "paper",
            "sizes": {p: sizes[p] for p in args.problems},
            "preset": args.preset,
            "seed": args.seed,
            "max_iter": args.max_iter,
            "fo_max_iter": args.fo_max_iter,
            "fo_budget": args.fo_budget,
            "backend": "serial",
        },
        "paper": {"table": PAPER, "cost_gap": PAPER_COST_GAP, "machine": PAPER_MACHINE},
        "results": [],
    }
    _runs.warm_up()
    for name in args.problems:
        data["results"].append(run_problem(name, sizes[name], args))
    data["peak_rss_gb"] = _runs.peak_rss_gb()
    paths = c.write_results(args.out, "paper_table", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0 if all(math.isfinite(r["roilqr"]["final_cost"]) for r in data["results"]) else 1


if __name__ == "__main__":
    sys.exit(main())
