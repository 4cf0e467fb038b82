"""Cost of robustness: adaptive RO-ILQR vs full-order ILQR vs L-BFGS-B on Kuramoto-Sivashinsky.

On ``kuramoto_sivashinsky`` (default: L = 32 pi, 4 actuators, T = 20) at n = 64
and n = 256 states, each method runs from the same initial guess on the serial
backend; every iteration / function evaluation is traced as (seconds, one-step
simulations, cost), one-step simulations being rows passed to ``problem.step``
(counted on the problem instance).  "To the same cost" is the first point of
each trace at or below the highest of the three final costs, so every method
is compared at a cost all of them reach.  The fixed paper-style basis
(``adapt = false``) is run too, to show where it stops.

    python benchmarks/robustness.py            # n = 64 and 256, init random (~10 min on 2 cores)
    python benchmarks/robustness.py --quick    # n = 64 only, into benchmarks/results/quick/
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import _common as c
import _runs
from roilqr_dist import initial_controls, lbfgs, resolve


def traced_solver(overrides: dict[str, Any]) -> dict[str, Any]:
    trace: list[tuple[float, int, float]] = []
    started = time.perf_counter()

    def on_iteration(record, state) -> None:
        trace.append((time.perf_counter() - started, int(sum(state.simulations.values())), record.cost))

    summary, result, _ = _runs.run_solver("kuramoto_sivashinsky", overrides, on_iteration=on_iteration)
    summary["trace"] = trace
    summary["certified"] = result.success
    summary["trust_ratios"] = [r.trust_ratio for r in result.records]
    summary["holdout_residuals"] = [r.holdout_residual for r in result.records]
    summary["basis_levels"] = [r.basis_level for r in result.records]
    return summary


def traced_lbfgs(overrides: dict[str, Any]) -> dict[str, Any]:
    run_config = resolve("kuramoto_sivashinsky", overrides)
    problem = run_config.build_problem()
    trace: list[tuple[float, int, float]] = []
    started = time.perf_counter()
    res = lbfgs.lbfgs_reference(problem, initial_controls(problem, run_config.solver), trace=trace)
    return {
        "seconds": time.perf_counter() - started,
        "iterations": res.iterations,
        "final_cost": res.cost,
        "message": res.message,
        "one_step_simulations": res.simulations,
        "trace": trace,
    }


def first_at_or_below(costs, target: float) -> int | None:
    """Index of the first cost at or below ``target`` (1e-12 relative: the common cost is one run's own), or None."""
    return next((i for i, cost in enumerate(costs) if cost <= target * (1 + 1e-12)), None)


def first_reaching(trace, target: float) -> dict[str, Any] | None:
    i = first_at_or_below([cost for _, _, cost in trace], target)
    if i is None:
        return None
    seconds, sims, cost = trace[i]
    return {"seconds": seconds, "one_step_simulations": sims, "cost": cost}


METHODS = {
    "adaptive RO-ILQR": {},
    "fixed-basis RO-ILQR (adapt = false)": {"adapt": False},
    "full-order ILQR": {"basis": "identity"},
}


def run_size(n: int, init: str) -> dict[str, Any]:
    base = {"n": n, "init": init}
    out: dict[str, Any] = {"n": n, "init": init, "methods": {}}
    for label, extra in METHODS.items():
        out["methods"][label] = traced_solver({**base, **extra})
        m = out["methods"][label]
        print(
            f"n={n} {init} {label:36s} {m['seconds']:7.1f} s {m['one_step_simulations']:8d} sims cost "
            f"{m['final_cost']:.6f} {m['stop_reason']}",
            flush=True,
        )
    out["methods"]["L-BFGS-B"] = peer = traced_lbfgs(base)
    print(
        f"n={n} {init} {'L-BFGS-B':36s} {peer['seconds']:7.1f} s {peer['one_step_simulations']:8d} sims cost "
        f"{peer['final_cost']:.6f}",
        flush=True,
    )
    compared = ["adaptive RO-ILQR", "full-order ILQR", "L-BFGS-B"]
    target = max(out["methods"][k]["final_cost"] for k in compared)
    out["target_cost"] = target
    for k in compared:
        out["methods"][k]["to_target"] = first_reaching(out["methods"][k]["trace"], target)
    ad, fo = out["methods"]["adaptive RO-ILQR"]["to_target"], out["methods"]["full-order ILQR"]["to_target"]
    out["simulation_ratio_full_over_adaptive"] = fo["one_step_simulations"] / ad["one_step_simulations"]
    return out


def markdown(data: dict[str, Any]) -> str:
    rows = []
    for r in data["results"]:
        best = min(m["final_cost"] for m in r["methods"].values())
        for label, m in r["methods"].items():
            reach = m.get("to_target")
            modes = m.get("modes")
            rows.append(
                [
                    f"n = {r['n']}",
                    label,
                    f"{m['final_cost']:.6f}",
                    f"{(m['final_cost'] - best) / best:.1e}",
                    m.get("iterations", "-"),
                    f"{min(modes)}-{max(modes)}" if modes else "-",
                    c.fmt_seconds(m["seconds"]),
                    m["one_step_simulations"],
                    f"{c.fmt_seconds(reach['seconds'])}, {reach['one_step_simulations']}"
                    if reach
                    else ("-" if "to_target" not in m else "never"),
                    m.get("stop_reason", m.get("message", "")),
                ]
            )
    table = c.table(
        [
            "size",
            "method",
            "final cost",
            "above best",
            "iterations",
            "modes p",
            "time",
            "one-step sims",
            "to the common cost: time, sims",
            "stop",
        ],
        rows,
    )
    ratios = "; ".join(
        f"n = {r['n']}: {r['simulation_ratio_full_over_adaptive']:.1f}x (common cost {r['target_cost']:.6f})"
        for r in data["results"]
    )
    return "\n\n".join(
        [
            "# Cost of robustness on Kuramoto-Sivashinsky",
            c.machine_line(data["machine"]),
            f"Serial backend, seed 0, init {data['settings']['init']}; defaults of `kuramoto_sivashinsky` except n. "
            "L-BFGS-B: `lbfgs_reference` (gtol 1e-10).",
            table,
            "Full-order ILQR needs this many times the one-step simulations of adaptive RO-ILQR to reach the common "
            f"cost: {ratios}.",
        ]
    )


REGRESSION = {"burgers": {}, "allen_cahn": {"N": 50}, "cahn_hilliard": {"N": 20}, "kuramoto_sivashinsky": {}}


def regression(repeats: int) -> dict[str, Any]:
    """The paper's three problems and the built-in KS from both guesses: gap to L-BFGS-B and the certificate's cost.

    The certificate's share is measured inside each run (its own phase of
    simulations and of wall time), best total time of ``repeats``.
    """
    import json

    peer = {
        r["problem"]: r["lbfgs"]["final_cost"]
        for r in json.loads((c.DEFAULT_OUT / "peer_lbfgs.json").read_text())["results"]
    }
    out: dict[str, Any] = {}
    for name, size in REGRESSION.items():
        for init in ("random", "zeros"):
            overrides = {**size, "init": init}
            if name not in peer:  # KS: L-BFGS-B from the same guess, once
                run_config = resolve(name, overrides)
                problem = run_config.build_problem()
                peer[name] = lbfgs.lbfgs_reference(problem, initial_controls(problem, run_config.solver)).cost
            runs = [_runs.run_solver(name, overrides)[:2] for _ in range(repeats)]
            summary, result = min(runs, key=lambda r: r[0]["seconds"])
            cert_s = sum(r.seconds.get("certificate", 0.0) for r in result.records)
            cert_sims = result.simulations.get("certificate", 0)
            row = {
                "final_cost": result.final_cost,
                "gap_to_lbfgs": (result.final_cost - peer[name]) / peer[name],
                "stop_reason": result.stop_reason,
                "certified": result.success,
                "measure": None if result.certificate is None else result.certificate.measure,
                "checks": sum(1 for r in result.records if r.certificate is not None),
                "iterations": result.iterations,
                "modes": [r.modes for r in result.records],
                "seconds_best": summary["seconds"],
                "certificate_seconds": cert_s,
                "simulations": result.total_simulations,
                "certificate_simulations": cert_sims,
                "time_overhead": cert_s / max(summary["seconds"] - cert_s, 1e-12),
                "simulation_overhead": cert_sims / max(result.total_simulations - cert_sims, 1),
            }
            out[f"{name}/{init}"] = row
            print(
                f"{name:22s} {init:6s} cost {row['final_cost']:.10g} gap {row['gap_to_lbfgs']:.1e} "
                f"{row['stop_reason']} checks {row['checks']} time +{row['time_overhead']:.1%} "
                f"sims +{row['simulation_overhead']:.1%} ({summary['seconds']:.3f} s)",
                flush=True,
            )
    return {"lbfgs_costs": peer, "runs": out}


def regression_markdown(data: dict[str, Any]) -> str:
    rows = []
    for key, r in data["regression"]["runs"].items():
        rows.append(
            [
                key,
                f"{r['final_cost']:.10g}",
                f"{r['gap_to_lbfgs']:.1e}",
                "yes" if r["certified"] else f"**no** ({r['stop_reason']})",
                f"{r['measure']:.1e}",
                r["checks"],
                r["iterations"],
                f"{min(r['modes'])}-{max(r['modes'])}",
                f"{r['simulations']:,} (+{r['simulation_overhead']:.0%})",
                f"{c.fmt_seconds(r['seconds_best'])} (+{r['time_overhead']:.0%})",
            ]
        )
    header = ["problem/init", "cost", "above L-BFGS-B", "certified", "predicted gap", "checks", "iterations"]
    header += ["modes p", "one-step sims (certificate's share)", "solver time (certificate's share)"]
    return "\n\n".join(
        [
            "# No regression: the paper's problems and the built-in KS, certified, against L-BFGS-B",
            c.machine_line(data["machine"]),
            "Serial, seed 0, defaults (gtol = 2e-5); best wall time of the repeats. The certificate's share is its own "
            "phase of the same run over the rest of it. L-BFGS-B costs: benchmarks/results/peer_lbfgs.json (KS: "
            "L-BFGS-B from the same guess, run here).",
            c.table(header, rows),
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="n = 64 only; writes to benchmarks/results/quick/")
    parser.add_argument("--sizes", type=int, nargs="+", default=None)
    parser.add_argument("--init", default="random", choices=["random", "zeros"])
    parser.add_argument(
        "--regression",
        action="store_true",
        help="instead: the paper's problems and KS from both guesses, certified, with the certificate's overhead",
    )
    parser.add_argument("--repeats", type=int, default=3)
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes = args.sizes or ([64] if args.quick else [64, 256])
    out = args.out if not args.quick or args.out != c.DEFAULT_OUT else c.DEFAULT_OUT / "quick"
    data: dict[str, Any] = {
        "benchmark": "robustness",
        "machine": c.machine(),
        "settings": {"sizes": sizes, "init": args.init},
        "results": [],
    }
    _runs.warm_up()
    if args.regression:
        data["regression"] = regression(args.repeats)
        paths = c.write_results(out, "regression", data, regression_markdown(data))
        print(f"wrote {paths[0]} and {paths[1]}")
        return 0
    for n in sizes:
        data["results"].append(run_size(n, args.init))
    paths = c.write_results(out, "robustness", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
