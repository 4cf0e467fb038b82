"""Where the reduced model's saving ends: Kuramoto-Sivashinsky n = 256 to 1024, adaptive RO-ILQR against full order.

How many times fewer one-step simulations than full-order ILQR does RO-ILQR
need on KS, certificate included?  At n = 256 3.5-5.4x, short of 10x; this
benchmark measures why, and what a finer grid of the same domain gives, by
splitting the ratio into its two factors:

    ratio = (full order's simulations per iteration / RO-ILQR's)
            x (full order's iterations / RO-ILQR's),       both to the common cost

An iteration identifies its model from p + n_u + h antithetic pairs per step
(2 T (p + n_u + h) simulations; h the held-back pairs; p = n at full order),
then pays the same per iteration for the line search (one rollout of T steps
per candidate) and, near the end, the same per check for the certificate (n_u T
one-sided rows, n_u T (T + 1) / 2 one-step simulations) on both sides.  So
even with no line search, no certificate and equal iterations the ratio is at
most (n + n_u + h) / (p + n_u + h): the identification bound.  It
reaches 10 only for p <= (n + n_u + h) / 10 - n_u - h, about 21 at n = 256.
The rows with ``max_modes`` caps (at the first size) measure what a basis that
small costs in iterations.  On a finer grid of the same domain the reduced
model's p stays where the dynamics put it while full order's grows with n.
The closed-form line gives the number of linearly unstable real directions of
KS at its goal 0, 2 #{j >= 1: 2 pi j / L < 1}, for scale beside the mean p (the
controlled trajectory need not stay near 0: a comparison, not a derivation of p).

    python benchmarks/reduction_bound.py          # n = 256 (both guesses, caps), 512, 1024 (~17 min on 2 cores)
    python benchmarks/reduction_bound.py --smoke  # n = 32 and 48, T = 8, one cap, into benchmarks/results/quick/
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

from robustness import first_at_or_below

import _common as c
import _runs


def traced(overrides: dict[str, Any]) -> dict[str, Any]:
    """One serial solve with its per-iteration trace: (one-step simulations so far, cost, p, pairs per step)."""
    trace: list[tuple[int, float, int, int]] = []

    def on_iteration(record, state) -> None:
        trace.append((int(sum(state.simulations.values())), record.cost, record.modes, record.pairs))

    started = time.perf_counter()
    summary, result, _ = _runs.run_solver("kuramoto_sivashinsky", overrides, on_iteration=on_iteration)
    return {
        "overrides": overrides,
        "seconds": time.perf_counter() - started,
        "final_cost": result.final_cost,
        "stop_reason": result.stop_reason,
        "certified": result.success,
        "iterations": result.iterations,
        "simulations": dict(result.simulations),
        "one_step_simulations": int(sum(result.simulations.values())),
        "trace": trace,
    }


def to_cost(run: dict[str, Any], target: float) -> dict[str, Any] | None:
    """Simulations, iterations and mean pairs per step up to the first iteration at or below ``target``."""
    i = first_at_or_below([cost for _, cost, _, _ in run["trace"]], target)
    if i is None:
        return None
    sims = run["trace"][i][0]
    pairs = [row[3] for row in run["trace"][: i + 1]]
    modes = [row[2] for row in run["trace"][: i + 1]]
    return {
        "one_step_simulations": sims,
        "iterations": i + 1,
        "per_iteration": sims / (i + 1),
        "mean_pairs": sum(pairs) / len(pairs),
        "mean_modes": sum(modes) / len(modes),
    }


def unstable_directions(length: float) -> int:
    """Real directions of u_t = -u_xx - u_xxxx that grow on [0, L): wavenumbers k = 2 pi j / L with k^2 > k^4."""
    return 2 * sum(1 for j in range(1, 10_000) if 2 * math.pi * j / length < 1)


def compare(full: dict[str, Any], reduced: dict[str, Any], n: int, n_u: int, holdout: int) -> dict[str, Any]:
    """Both runs at the common cost, the higher of their final costs (so both reach it), and the ratio's factors."""
    target = max(full["final_cost"], reduced["final_cost"])
    fo, ro = to_cost(full, target), to_cost(reduced, target)
    out: dict[str, Any] = {"common_cost": target, "full_order": fo, "reduced": ro}
    if fo and ro:
        out["ratio"] = fo["one_step_simulations"] / ro["one_step_simulations"]
        out["per_iteration_factor"] = fo["per_iteration"] / ro["per_iteration"]
        out["iteration_factor"] = fo["iterations"] / ro["iterations"]
        out["identification_bound"] = (n + n_u + holdout) / (ro["mean_modes"] + n_u + holdout)
    return out


def run_case(n: int, init: str, caps: list[int], extra: dict[str, Any]) -> dict[str, Any]:
    base = {"n": n, "init": init, **extra}
    full = traced({**base, "basis": "identity"})
    print(f"n={n} {init} full order {full['seconds']:6.1f} s {full['one_step_simulations']:7d} sims", flush=True)
    runs = []
    for cap in [0, *caps]:
        reduced = traced({**base, **({"max_modes": cap} if cap else {})})
        row = {"max_modes": cap, "run": reduced, "against_full_order": None}
        runs.append(row)
        print(
            f"n={n} {init} max_modes={cap or '-':>3} {reduced['seconds']:6.1f} s "
            f"{reduced['one_step_simulations']:7d} sims cost {reduced['final_cost']:.6f} {reduced['stop_reason']}",
            flush=True,
        )
    return {"n": n, "init": init, "full_order": full, "reduced": runs}


def markdown(data: dict[str, Any]) -> str:
    """One row per run, the full-order run of each size and guess first, then the bound and the closed form."""
    s = data["settings"]
    rows = []
    for r in data["results"]:
        full = r["full_order"]
        rows.append(
            [r["n"], r["init"], "full-order ILQR", f"{full['final_cost']:.6f}", full["iterations"], r["n"]]
            + [full["one_step_simulations"], _phases(full), full["stop_reason"] + _certified(full)]
            + ["-"] * 5
        )
        for row in r["reduced"]:
            run, cmp_ = row["run"], row["against_full_order"]
            ro = cmp_["reduced"] if cmp_ else None
            measured = bool(cmp_) and "ratio" in cmp_
            rows.append(
                [
                    r["n"],
                    r["init"],
                    f"RO-ILQR, max_modes = {row['max_modes']}" if row["max_modes"] else "adaptive RO-ILQR (default)",
                    f"{run['final_cost']:.6f}",
                    run["iterations"],
                    f"{ro['mean_modes']:.1f}" if ro else "-",
                    run["one_step_simulations"],
                    _phases(run),
                    run["stop_reason"] + _certified(run),
                    f"{cmp_['common_cost']:.6f}" if cmp_ else "-",
                    f"**{cmp_['ratio']:.1f}x**" if measured else "-",
                    f"{cmp_['per_iteration_factor']:.2f}" if measured else "-",
                    f"{cmp_['iteration_factor']:.2f}" if measured else "-",
                    f"{cmp_['identification_bound']:.1f}" if measured else "-",
                ]
            )
    header = [
        "n", "guess", "method", "final cost", "iterations", "mean p", "one-step sims",
        "rollouts / line search / certificate", "stop", "common cost", "FO / RO sims to it",
        "per-iteration factor", "iteration factor", "identification bound",
    ]  # fmt: skip
    return "\n\n".join(
        [
            "# Where the reduced model's saving ends (Kuramoto-Sivashinsky)",
            c.machine_line(data["machine"]),
            f"Serial backend, seed 0; defaults of `kuramoto_sivashinsky` except n (L = {s['L']:.4f}, "
            f"n_u = {s['n_u']}, T = {s['T']}, held-back pairs h = {s['holdout']}). Each RO-ILQR row is compared "
            "with the full-order run of its guess at the higher of the two final costs.",
            c.table(header, rows),
            "FO / RO sims to the common cost = per-iteration factor x iteration factor. Identification bound = "
            "(n + n_u + h) / (mean p + n_u + h): the ratio with no line search, no certificate and equal iterations. "
            "10x at equal iterations needs p <= "
            + ", ".join(f"{p:.1f} at n = {n}" for n, p in s["p_for_10x"].items())
            + f". Max_modes caps run at n = {s['sizes'][0]} only.",
            f"Linearly unstable real directions of KS at the goal 0 on this L (closed form, "
            f"2 #{{j >= 1: 2 pi j / L < 1}}): **{s['unstable_directions']}**.",
        ]
    )


def _certified(run: dict[str, Any]) -> str:
    return " (certified)" if run["certified"] else ""


def _phases(run: dict[str, Any]) -> str:
    sims = run["simulations"]
    return " / ".join(str(sims.get(k, 0)) for k in ("rollouts", "line_search", "certificate"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="n = 32, 48, T = 8, one guess, one cap; into quick/")
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024], help="grid sizes n")
    parser.add_argument("--inits", nargs="+", default=["random", "zeros"], choices=["random", "zeros"])
    parser.add_argument("--caps", type=int, nargs="*", default=[20, 16, 12], help="max_modes caps (first size)")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes, inits, caps = ([32, 48], ["random"], [6]) if args.smoke else (args.sizes, args.inits, args.caps)
    extra = {"T": 8} if args.smoke else {}
    run_config = _runs.api.resolve_run("kuramoto_sivashinsky", set={"n": sizes[0], **extra}, backend="serial")
    problem, solver = run_config.build_problem(), run_config.solver
    n_u, horizon, holdout, length = problem.n_u, problem.horizon, solver.holdout, problem.config.L
    data: dict[str, Any] = {
        "benchmark": "reduction_bound",
        "machine": c.machine(),
        "settings": {
            "sizes": sizes, "inits": inits, "caps": caps, "smoke": args.smoke, "n_u": n_u, "T": horizon,
            "extra": extra, "holdout": holdout, "L": length, "unstable_directions": unstable_directions(length),
            "p_for_10x": {n: (n + n_u + holdout) / 10 - n_u - holdout for n in sizes},
        },
        "results": [],
    }  # fmt: skip
    _runs.warm_up()
    for n in sizes:
        for init in inits:
            result = run_case(n, init, caps if n == sizes[0] else [], extra)
            for row in result["reduced"]:
                row["against_full_order"] = compare(result["full_order"], row["run"], n, n_u, holdout)
            data["results"].append(result)
    paths = c.write_results(args.out, "reduction_bound", data, markdown(data), quick=args.smoke)
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
