"""Actuator limits: box-constrained RO-ILQR against L-BFGS-B with the same bounds, and its cost in time.

For each case (limits active at the optimum) and each initial guess (random, zeros),
on the serial backend and side by side in this one process:

* RO-ILQR with the limits and L-BFGS-B (``lbfgs_reference(limits=...)``, scipy's
  native bounds) from the same projected initial guess: final costs, their gap,
  iterations, wall time, and the share of the T n_u controls at a limit;
* RO-ILQR on the same problem without limits: the bounded / unbounded time
  ratio (best of ``--repeats`` interleaved runs each; the goal is <= 2x) and the
  ratio per iteration (the iteration counts differ).

``--hex`` only prints the final costs of the unbounded runs as float.hex, for a
bit-identity check against another checkout (run it with that checkout's
PYTHONPATH: it uses no API that limits added).

    python benchmarks/limits.py              # the three cases, both guesses
    python benchmarks/limits.py --quick      # burgers only -> benchmarks/results/quick/
    python benchmarks/limits.py --smoke      # burgers T = 5, 3 iterations: that the script runs
    PYTHONPATH=/path/to/other/checkout python benchmarks/limits.py --hex
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

import _common as c
from roilqr_dist import SerialBackend, resolve, solve

CASES = {
    "burgers": ("burgers", {"u_min": -1.5, "u_max": 1.5}, {}),
    "allen_cahn": ("allen_cahn", {"N": 20, "u_min": -4, "u_max": 4}, {"N": 20}),
    "heat_plate": ("examples.heat_plate:HeatPlate", {"u_min": 0}, {"u_min": -math.inf}),  # the model declares u_min = 0
}
QUICK = ("burgers",)
INITS = ("random", "zeros")


def roilqr(problem_name: str, overrides: dict[str, Any]) -> dict[str, Any]:
    run = resolve(problem_name, overrides)
    problem = run.build_problem()
    started = time.perf_counter()
    with SerialBackend(problem) as backend:
        result = solve(problem, run.solver, backend)
    seconds = time.perf_counter() - started
    out = {
        "cost": result.final_cost,
        "iterations": result.iterations,
        "stop_reason": result.stop_reason,
        "seconds": seconds,
    }
    out["backward_seconds"] = float(
        sum(r.seconds.get("backward", 0.0) for r in result.records)
    )  # the box QPs live here
    limits = getattr(result, "limits", None)
    if limits is not None:
        out["clamped"] = limits.at_limit(result.controls)
        out["controls"] = int(result.controls.size)
        out["inside"] = limits.contains(result.controls)
    return out


def lbfgs_bounded(problem_name: str, overrides: dict[str, Any], max_iter: int = 2000) -> dict[str, Any]:
    from roilqr_dist.lbfgs import lbfgs_reference
    from roilqr_dist.solver import initial_controls

    run = resolve(problem_name, overrides)
    problem = run.build_problem()
    limits = run.solver.limits(problem)
    started = time.perf_counter()
    ref = lbfgs_reference(problem, initial_controls(problem, run.solver), max_iter=max_iter, limits=limits)
    return {
        "cost": ref.cost,
        "iterations": ref.iterations,
        "seconds": time.perf_counter() - started,
        "message": ref.message,
        "clamped": limits.at_limit(ref.controls),
        "inside": limits.contains(ref.controls),
    }


def best_of(fns: dict[str, Any], repeats: int) -> dict[str, dict[str, Any]]:
    """Interleaved repeats (a, b, a, b, ...); keep each one's fastest run (the results are identical)."""
    best: dict[str, dict[str, Any]] = {}
    for _ in range(repeats):
        for key, fn in fns.items():
            out = fn()
            if key not in best or out["seconds"] < best[key]["seconds"]:
                best[key] = out
    return best


def run_case(
    key: str, init: str, repeats: int, extra: dict[str, Any] | None = None, lbfgs_max_iter: int = 2000
) -> dict[str, Any]:
    name, bounded, unbounded = CASES[key]
    bounded, unbounded = {**bounded, **(extra or {})}, {**unbounded, **(extra or {})}
    timed = best_of(
        {
            "bounded": lambda: roilqr(name, dict(bounded, init=init)),
            "unbounded": lambda: roilqr(name, dict(unbounded, init=init)),
        },
        repeats,
    )
    ref = lbfgs_bounded(name, dict(bounded, init=init), lbfgs_max_iter)
    b, u = timed["bounded"], timed["unbounded"]
    row = {"case": key, "problem": name, "limits": bounded, "init": init, "roilqr": b, "unbounded": u, "lbfgs": ref}
    row["gap"] = (b["cost"] - ref["cost"]) / ref["cost"]
    row["time_ratio"] = b["seconds"] / u["seconds"]
    row["time_ratio_per_iteration"] = (b["seconds"] / b["iterations"]) / (u["seconds"] / u["iterations"])
    row["backward_ratio_per_iteration"] = (b["backward_seconds"] / b["iterations"]) / (
        u["backward_seconds"] / u["iterations"]
    )
    print(
        f"{key}/{init}: RO-ILQR {b['cost']:.8g} ({b['iterations']} it, {b['seconds']:.2f} s, "
        f"{b['clamped']}/{b['controls']} clamped) "
        f"L-BFGS-B {ref['cost']:.8g} ({ref['iterations']} it, {ref['seconds']:.1f} s) gap {row['gap']:+.2e}; "
        f"unbounded {u['cost']:.8g} ({u['iterations']} it, {u['seconds']:.2f} s); time ratio {row['time_ratio']:.2f}",
        flush=True,
    )
    return row


def markdown(data: dict[str, Any]) -> str:
    rows = []
    for r in data["results"]:
        b, u, ref = r["roilqr"], r["unbounded"], r["lbfgs"]
        rows.append(
            [
                r["case"],
                ", ".join(f"{k}={v}" for k, v in r["limits"].items()),
                r["init"],
                f"{b['cost']:.8g}",
                f"{ref['cost']:.8g}",
                f"{r['gap']:+.1e}",
                f"{b['clamped']}/{b['controls']} ({b['clamped'] / b['controls']:.0%})",
                f"{b['iterations']} / {ref['iterations']}",
                f"{c.fmt_seconds(b['seconds'])} / {c.fmt_seconds(ref['seconds'])}",
                f"{u['cost']:.8g}",
                f"{c.fmt_seconds(u['seconds'])} ({u['iterations']} it)",
                f"{r['time_ratio']:.2f} ({r['time_ratio_per_iteration']:.2f})",
                f"{1e3 * b['backward_seconds'] / b['iterations']:.3g} / "
                f"{1e3 * u['backward_seconds'] / u['iterations']:.3g}",
            ]
        )
    header = [
        "case",
        "limits",
        "init",
        "RO-ILQR cost",
        "L-BFGS-B cost",
        "gap",
        "clamped (RO-ILQR)",
        "iterations RO-ILQR / L-BFGS-B",
        "time RO-ILQR / L-BFGS-B",
        "unbounded RO-ILQR cost",
        "unbounded time",
        "time bounded / unbounded (per iteration)",
        "backward pass ms per iteration, bounded / unbounded",
    ]
    return "\n\n".join(
        [
            "# Actuator limits: box-constrained RO-ILQR vs L-BFGS-B with the same bounds",
            c.machine_line(data["machine"]),
            (
                "Serial backend, seed 0, RO-ILQR defaults; L-BFGS-B: `lbfgs_reference(limits=...)` (finite-difference "
                "gradients, gtol 1e-10) "
                "from the same projected initial guess. gap = (RO-ILQR - L-BFGS-B) / L-BFGS-B. RO-ILQR times are the "
                "best of "
                f"{data['settings']['repeats']} interleaved runs, bounded and unbounded side by side in one process. "
                "heat_plate's unbounded run lifts the model's own u_min = 0 with u_min = -inf. "
                "The backward-pass column is the solver's own phase timer (it holds the box QPs)."
            ),
            c.table(header, rows),
        ]
    )


def _json_case(case: tuple) -> list:
    """A case for the JSON file: infinite limits as "inf" / "-inf" (JSON has no infinity)."""
    from roilqr_dist.limits import json_safe

    name, bounded, unbounded = case
    return [name, json_safe(bounded), json_safe(unbounded)]


def print_hex(keys) -> None:
    for key in keys:
        name, _, unbounded = CASES[key]
        unbounded = {k: v for k, v in unbounded.items() if k not in ("u_min", "u_max")}
        if key == "heat_plate":  # before limits existed heat_plate had none; after, lift its default
            from roilqr_dist.errors import ConfigError

            try:
                resolve(name, {"u_min": -math.inf})
                unbounded["u_min"] = -math.inf
            except ConfigError:  # a checkout without limits refuses the key
                unbounded.pop("u_min", None)
        for init in INITS:
            out = roilqr(name, dict(unbounded, init=init))
            print(f"{key} {init} {float(out['cost']).hex()} iterations {out['iterations']}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="burgers only; results go to benchmarks/results/quick/")
    mode.add_argument(
        "--smoke",
        action="store_true",
        help="burgers at T = 5 with 3 iterations, 1 repeat (checks that the script runs)",
    )
    parser.add_argument("--hex", action="store_true", help="only print the unbounded final costs as float.hex")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cases", nargs="+", choices=list(CASES), default=None)
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    keys = args.cases or (QUICK if args.quick or args.smoke else tuple(CASES))
    extra, lbfgs_max_iter = ({"T": 5, "max_iter": 3}, 5) if args.smoke else ({}, 2000)
    if args.smoke:
        args.repeats = 1
    if args.hex:
        print_hex(keys)
        return 0
    if (args.quick or args.smoke) and args.out == c.DEFAULT_OUT:
        args.out = c.DEFAULT_OUT / "quick"
    data: dict[str, Any] = {
        "benchmark": "limits",
        "machine": c.machine(),
        "settings": {
            "mode": "smoke" if args.smoke else "quick" if args.quick else "full",
            "repeats": args.repeats,
            "cases": {k: _json_case(CASES[k]) for k in keys},
        },
        "results": [run_case(key, init, args.repeats, extra, lbfgs_max_iter) for key in keys for init in INITS],
    }
    paths = c.write_results(args.out, "limits", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    inside = all(r["roilqr"]["inside"] and r["lbfgs"]["inside"] for r in data["results"])
    ok = inside and (args.smoke or all(abs(r["gap"]) <= 1e-3 for r in data["results"]))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
