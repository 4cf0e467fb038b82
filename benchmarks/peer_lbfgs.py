"""The black-box peer: scipy L-BFGS-B over the T * n_u controls vs RO-ILQR, on the paper's three problems.

L-BFGS-B (``roilqr_dist.lbfgs.lbfgs_reference``) takes the certificate's
central finite-difference gradients (a forward pass, then every difference's
tail t..T in one batched rollout: T + n_u T (T + 1) one-step simulations per
gradient); RO-ILQR runs with its defaults.  Both start from the same initial
guess (init = random, the same seed) on the serial backend.  Reported: wall
time, simulator work (one-step simulations = rows passed to
``problem.step``, counted on the problem instance), final cost, and the time
and simulations L-BFGS-B needed to first reach RO-ILQR's final cost.

RO-ILQR's one-step simulations are counted the same way; they break down into
perturbations (2 * pairs * T per iteration) and forward passes plus line-search
candidates (T per forward pass, len(steps) * T per backward-pass attempt; the
serial backend reuses the accepted candidate's trajectory as the next forward
pass).

    python benchmarks/peer_lbfgs.py                # burgers, allen_cahn 50 x 50, cahn_hilliard 20 x 20
    python benchmarks/peer_lbfgs.py --quick        # allen_cahn 20 x 20
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

import _common as c
import _runs
from roilqr_dist import initial_controls, lbfgs, resolve


def run_lbfgs(name: str, size: dict[str, Any], seed: int, max_iter: int, gtol: float) -> dict[str, Any]:
    """L-BFGS-B with a trace of (seconds, one-step simulations, cost) at every function evaluation."""
    run_config = resolve(name, dict(size, seed=seed))
    problem = run_config.build_problem()
    initial = initial_controls(problem, run_config.solver)
    trace: list[tuple[float, int, float]] = []
    started = time.perf_counter()
    result = lbfgs.lbfgs_reference(problem, initial, max_iter=max_iter, gtol=gtol, trace=trace)
    seconds = time.perf_counter() - started
    return {
        "seconds": seconds,
        "iterations": result.iterations,
        "function_evaluations": len(trace),
        "one_step_simulations": result.simulations,
        "final_cost": result.cost,
        "message": result.message,
        "trace": trace,
    }


def first_reaching(trace: list[tuple[float, int, float]], target: float) -> dict[str, Any] | None:
    """Seconds and one-step simulations at the first evaluation with cost <= target."""
    for seconds, sims, cost in trace:
        if cost <= target:
            return {"seconds": seconds, "one_step_simulations": sims, "cost": cost}
    return None


def run_problem(name: str, size: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    overrides = dict(size, seed=args.seed)
    if args.max_iter is not None:
        overrides["max_iter"] = args.max_iter
    ro, _, _ = _runs.run_solver(name, overrides)
    horizon = ro["problem"]["T"]
    ro["perturbation_simulations"] = sum(2 * pairs * horizon for pairs in ro["pairs"])
    ro["forward_and_line_search_simulations"] = ro["one_step_simulations"] - ro["perturbation_simulations"]
    peer = run_lbfgs(name, size, args.seed, args.lbfgs_max_iter, args.gtol)
    peer["to_roilqr_cost"] = first_reaching(peer["trace"], ro["final_cost"])
    if not args.keep_trace:
        peer.pop("trace")
    gap = (ro["final_cost"] - peer["final_cost"]) / peer["final_cost"]
    print(
        f"{name:14s} RO-ILQR {ro['seconds']:7.2f} s {ro['one_step_simulations']:9d} sims cost {ro['final_cost']:.8g} | "
        f"L-BFGS-B {peer['seconds']:7.2f} s {peer['one_step_simulations']:9d} sims cost {peer['final_cost']:.8g} (RO "
        f"gap {gap:+.2e})",
        flush=True,
    )
    return {
        "problem": name,
        "size": ro["problem"]["size"],
        "n_controls": horizon * ro["problem"]["n_u"],
        "roilqr": ro,
        "lbfgs": peer,
        "roilqr_gap_to_lbfgs": gap,
    }


def verdict(r: dict[str, Any]) -> str:
    ro, reach = r["roilqr"], r["lbfgs"]["to_roilqr_cost"]
    name = f"{r['problem']} ({r['size']})"
    parts = []
    if reach is None:
        parts.append(
            f"L-BFGS-B never reached RO-ILQR's cost (its final cost is {-r['roilqr_gap_to_lbfgs']:+.2e} relative to "
            "RO-ILQR's)"
        )
    else:
        faster = reach["seconds"] < ro["seconds"]
        cheaper = reach["one_step_simulations"] < ro["one_step_simulations"]
        parts.append(
            f"L-BFGS-B reached RO-ILQR's cost after {c.fmt_seconds(reach['seconds'])} and "
            f"{reach['one_step_simulations']} one-step "
            f"simulations vs RO-ILQR's {c.fmt_seconds(ro['seconds'])} and {ro['one_step_simulations']}: "
            + ("**L-BFGS-B wins on time**" if faster else "RO-ILQR wins on time")
            + (", **L-BFGS-B wins on simulations**" if cheaper else ", RO-ILQR wins on simulations")
        )
    if r["roilqr_gap_to_lbfgs"] > 1e-6:
        parts.append(
            f"L-BFGS-B's final cost is lower by {r['roilqr_gap_to_lbfgs']:.2e} relative (it runs to gtol, RO-ILQR "
            "stops at tol)"
        )
    elif r["roilqr_gap_to_lbfgs"] < -1e-6:
        parts.append(f"RO-ILQR's final cost is lower by {-r['roilqr_gap_to_lbfgs']:.2e} relative")
    else:
        parts.append("final costs agree to 1e-6")
    return f"- {name}: " + "; ".join(parts) + "."


def markdown(data: dict[str, Any]) -> str:
    rows = []
    for r in data["results"]:
        ro, peer, reach = r["roilqr"], r["lbfgs"], r["lbfgs"]["to_roilqr_cost"]
        label = f"{r['problem']} ({r['size']}, {r['n_controls']} controls)"
        rows.append(
            [
                label,
                "RO-ILQR",
                c.fmt_seconds(ro["seconds"]),
                ro["iterations"],
                "-",
                ro["one_step_simulations"],
                f"{ro['perturbation_simulations']} + {ro['forward_and_line_search_simulations']}",
                f"{ro['final_cost']:.8g}",
                "-",
                ro["stop_reason"],
            ]
        )
        rows.append(
            [
                label,
                "L-BFGS-B",
                c.fmt_seconds(peer["seconds"]),
                peer["iterations"],
                f"{peer['function_evaluations']} evals",
                peer["one_step_simulations"],
                "-",
                f"{peer['final_cost']:.8g}",
                f"{c.fmt_seconds(reach['seconds'])}, {reach['one_step_simulations']} sims" if reach else "never",
                peer["message"],
            ]
        )
    table = c.table(
        [
            "problem",
            "method",
            "wall time",
            "iterations",
            "function evaluations",
            "one-step sims",
            "perturb + fwd/line search",
            "final cost",
            "to RO-ILQR's cost",
            "stop",
        ],
        rows,
    )
    s = data["settings"]
    return "\n\n".join(
        [
            "# RO-ILQR vs L-BFGS-B (finite-difference gradients)",
            c.machine_line(data["machine"]),
            f"Serial, seed {s['seed']}, init random (same initial guess). L-BFGS-B: "
            f"`lbfgs_reference(max_iter={s['lbfgs_max_iter']}, gtol={s['gtol']:g})`, "
            "central differences (step 1e-6), one batched rollout of 2 T n_u + 1 sequences per gradient. One-step "
            "simulations "
            "= rows passed to `problem.step` (a trajectory is T of them).",
            table,
            "Where each wins:",
            "\n".join(verdict(r) for r in data["results"]),
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="allen_cahn at 20 x 20")
    size.add_argument("--smoke", action="store_true", help="tiny grids and few iterations, for the smoke test")
    parser.add_argument("--problems", nargs="+", choices=list(_runs.PAPER_SIZES), default=list(_runs.PAPER_SIZES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-iter", type=int, help="RO-ILQR iteration cap (default: its preset's)")
    parser.add_argument("--lbfgs-max-iter", type=int, default=2000)
    parser.add_argument(
        "--gtol", type=float, default=1e-10, help="L-BFGS-B projected-gradient tolerance (lbfgs_reference's default)"
    )
    parser.add_argument(
        "--keep-trace", action="store_true", help="keep L-BFGS-B's (seconds, simulations, cost) trace in the JSON"
    )
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes = _runs.SMOKE_SIZES if args.smoke else _runs.QUICK_SIZES if args.quick else _runs.PAPER_SIZES
    if args.smoke:
        args.max_iter = args.max_iter or 2
        args.lbfgs_max_iter = min(args.lbfgs_max_iter, 5)
    data: dict[str, Any] = {
        "benchmark": "peer_lbfgs",
        "machine": c.machine(),
        "settings": {
            "mode": "smoke" if args.smoke else "quick" if args.quick else "paper",
            "sizes": {p: sizes[p] for p in args.problems},
            "seed": args.seed,
            "max_iter": args.max_iter,
            "lbfgs_max_iter": args.lbfgs_max_iter,
            "gtol": args.gtol,
        },
        "results": [],
    }
    _runs.warm_up()
    for name in args.problems:
        data["results"].append(run_problem(name, sizes[name], args))
    paths = c.write_results(args.out, "peer_lbfgs", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0 if all(math.isfinite(r["lbfgs"]["final_cost"]) for r in data["results"]) else 1


if __name__ == "__main__":
    sys.exit(main())
