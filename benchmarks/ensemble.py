"""Multi-start ensembles: the paper's convergence figure over random initial guesses, run as sweeps.

For each of the three default problems (burgers, allen_cahn, cahn_hilliard)
this solves --seeds random initial guesses (seed s: init = random, its own
draw) twice in one run, with nothing written per solve (``output=None``):

* serially, one solve after another in this process (``sweep(backend="serial")``);
* as a Ray sweep on an embedded cluster of --cpus CPUs (started, and its task
  processes warmed up by tiny solves, before the timed sweeps), each solve one
  task solving serially
  (``workers_per_run=0``), so --cpus solves run at once;

and reports wall time, utilisation (solve-seconds / (wall x CPUs), over the
span from the first solve's start to the last one's end, and over the whole
``sweep()`` call), that the two give the same bits, and the
figure: cost per iteration, mean +- std and min-max over the seeds, a solve
that stopped early carrying its final cost forward.  Then the pool's cost model
(``workers.costmodel``, via ``benchmarks/scaling.predict``) predicts, from the
measured per-iteration phase times of these solves, 1000 solves on 256 workers
with k workers per solve (k = 1 .. 256; 256 is one solve at a time on the
whole cluster): each solve's time on k workers, solves handed out in order to
256 / k slots, wall and utilisation (serial work / (256 x wall)).

    python benchmarks/ensemble.py                 # 100 seeds x 3 problems; figure in docs/images/
    python benchmarks/ensemble.py --quick         # 4 seeds; results/quick/, no figure in docs/
    python benchmarks/ensemble.py --smoke --out /tmp/e   # 2 seeds of tiny problems, for the smoke test
"""

from __future__ import annotations

import argparse
import datetime as _dt
import heapq
import statistics
import sys
from pathlib import Path
from typing import Any

import _common as c

PROBLEMS = ("burgers", "allen_cahn", "cahn_hilliard")
SMOKE = {"burgers": {"n_nodes": 20, "T": 8, "max_iter": 3}, "allen_cahn": {"N": 12, "max_iter": 3}}
SMOKE["cahn_hilliard"] = {"N": 8, "max_iter": 3}
FIGURE = c.ROOT / "docs" / "images" / "ensemble_convergence.png"
PREDICT = {"solves": 1000, "workers": 256, "per_solve": (1, 2, 4, 8, 16, 32, 256)}
DRIVER_PHASES = ("pod", "identification", "backward")


def span(rows: list[dict[str, Any]]) -> float:
    start = min(_dt.datetime.fromisoformat(r["started_at"]) for r in rows)
    end = max(_dt.datetime.fromisoformat(r["finished_at"]) for r in rows)
    return (end - start).total_seconds()


def measure(problem: str, fields: dict[str, Any], seeds: str, cpus: int) -> dict[str, Any]:
    from driver.sweep import sweep

    serial = sweep(problem, seeds=seeds, set=fields, backend="serial", progress=False)
    ray = sweep(problem, seeds=seeds, set=fields, backend="ray", workers_per_run=0, progress=False)
    same = [float.hex(a["final_cost"]) for a in serial.rows] == [float.hex(b["final_cost"]) for b in ray.rows]
    same = same and all(
        a.controls.tobytes() == b.controls.tobytes() for a, b in zip(serial.runs, ray.runs, strict=True)
    )
    out: dict[str, Any] = {"problem": problem, "fields": fields, "solves": len(serial.rows), "same_bits": same}
    for label, result, n in (("serial", serial, 1), ("ray", ray, cpus)):
        busy = sum(r["wall_s"] for r in result.rows)
        s = span(result.rows)
        out[label] = {
            "cpus": n,
            "wall_s": result.wall_seconds,
            "span_s": s,
            "solve_s_sum": busy,
            "solve_s_mean": busy / len(result.rows),
            "utilisation_span": busy / (s * n),
            "utilisation_call": busy / (result.wall_seconds * n),
        }
    out["speedup_span"] = out["serial"]["span_s"] / out["ray"]["span_s"]
    out["speedup_call"] = out["serial"]["wall_s"] / out["ray"]["wall_s"]
    from driver.sweep_plots import carried

    a = carried([r["costs"] for r in serial.rows])
    out["curve"] = {"mean": a.mean(0).tolist(), "std": a.std(0).tolist(), "min": a.min(0).tolist()}
    out["curve"]["max"] = a.max(0).tolist()
    out["costs"] = [r["costs"] for r in serial.rows]
    out["iterations"] = [r["iterations"] for r in serial.rows]
    out["converged"] = sum(bool(r["success"]) for r in serial.rows)
    out["solve_phases"] = [_phases(run) for run in serial.runs]
    return out


def _phases(run) -> dict[str, Any]:
    """What the cost model needs of one solve: per iteration its phase seconds and perturbation pairs."""
    return {
        "problem": run.config.problem,
        "horizon": int(run.controls.shape[0]),
        "candidates": len(run.config.solver.steps),
        "iterations": [
            {
                "rollouts": r.seconds.get("rollouts", 0.0),
                "line_search": r.seconds.get("line_search", 0.0),
                "driver": sum(r.seconds.get(p, 0.0) for p in DRIVER_PHASES),
                "pairs": r.pairs,
            }
            for r in run.records
        ],
        "serial_s": run.result.seconds,
    }


def solve_seconds(solve: dict[str, Any], workers: int, overhead_s: float) -> float:
    """The cost model's seconds for one solve on a pool of ``workers`` (``scaling.predict`` per iteration)."""
    from scaling import predict

    total = 0.0
    for it in solve["iterations"]:
        base = {
            "rollouts_seconds_per_iteration": it["rollouts"],
            "line_search_seconds_per_iteration": it["line_search"],
            "driver_seconds_per_iteration": it["driver"],
        }
        shape = {"horizon": solve["horizon"], "pairs": max(it["pairs"], 1), "candidates": solve["candidates"]}
        total += predict(base, shape, overhead_s, workers)
    return total


def schedule(durations: list[float], slots: int) -> float:
    """Wall time of solves handed out in order to the first free of ``slots`` (what the sweep does)."""
    free = [0.0] * slots
    for d in durations:
        heapq.heappush(free, heapq.heappop(free) + d)
    return max(free)


def robust(solves: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The solves with each phase re-timed at its problem's median rate (per row, per candidate, per iteration).

    On a shared machine a few solves are paused by other work for seconds; the cost
    model takes medians (as the pool does per phase), so one such pause does not
    stand for a solve's length.  Each solve keeps its own iterations and pairs.
    """
    rates: dict[str, dict[str, float]] = {}
    for problem in dict.fromkeys(s["problem"] for s in solves):
        its = [(s, it) for s in solves if s["problem"] == problem for it in s["iterations"]]
        rates[problem] = {
            "row": statistics.median(it["rollouts"] / (s["horizon"] * max(it["pairs"], 1)) for s, it in its),
            "candidate": statistics.median(it["line_search"] / s["candidates"] for s, it in its),
            "driver": statistics.median(it["driver"] for _, it in its),
        }
    out = []
    for s in solves:
        r = rates[s["problem"]]
        its = [
            {
                **it,
                "rollouts": r["row"] * s["horizon"] * max(it["pairs"], 1),
                "line_search": r["candidate"] * s["candidates"],
                "driver": r["driver"],
            }
            for it in s["iterations"]
        ]
        out.append({**s, "iterations": its})
    return out


def prediction(solves: list[dict[str, Any]]) -> dict[str, Any]:
    from workers.costmodel import CostModel

    overhead = CostModel().overhead_s
    n, w = PREDICT["solves"], PREDICT["workers"]
    solves = robust(solves)
    picked = [solves[i % len(solves)] for i in range(n)]  # the measured solves in order, cycled
    serial_work = sum(solve_seconds(s, 1, overhead) for s in picked)
    rows = []
    for k in PREDICT["per_solve"]:
        wall = schedule([solve_seconds(s, k, overhead) for s in picked], max(1, w // k))
        rows.append(
            {"workers_per_solve": k, "at_once": w // k, "wall_s": wall, "utilisation": serial_work / (w * wall)}
        )
    return {**PREDICT, "call_overhead_s": overhead, "serial_work_s": serial_work, "rows": rows}


def figure(results: list[dict[str, Any]], path: Path) -> Path:
    from matplotlib.figure import Figure

    from driver.plots import _style
    from driver.sweep_plots import COLOURS, band

    with _style():
        fig = Figure(figsize=(13, 3.9), layout="constrained")
        for ax, res, colour in zip(fig.subplots(1, len(results)), results, COLOURS[: len(results)], strict=True):
            band(ax, res["problem"], res["costs"], colour)
            ax.set_title(f"{res['problem']}: {res['solves']} random initial guesses")
            ax.set_xlabel("iteration (0: initial guess)")
            ax.set_ylabel("cost J")
            ax.grid(True, which="both", alpha=0.3)
            ax.xaxis.get_major_locator().set_params(integer=True)
            ax.legend(title="mean; band +- std; light: min-max", fontsize=8.5, title_fontsize=8.5)
        fig.suptitle("RO-ILQR convergence over random initial guesses (default problems, serial backend)")
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return path


def markdown(data: dict[str, Any]) -> str:
    s = data["settings"]
    parts = [
        "# Ensembles: many solves at once (driver.sweep)",
        c.machine_line(data["machine"]),
        f"`python benchmarks/ensemble.py{' ' + ' '.join(s['argv']) if s['argv'] else ''}`: {s['seeds']} seeds "
        f"(random initial guesses) per problem, default settings otherwise; nothing written per solve. Serial: one "
        f"solve after another in one process. Ray: an embedded cluster of {s['cpus']} CPUs, one task per solve, each "
        "solving serially (workers_per_run = 0); the cluster is started, and its task processes warmed up by tiny "
        "solves, before the timed sweeps. Span: first "
        "solve's start to last solve's end; call: the whole sweep() call. Utilisation = solve-seconds / (time x CPUs).",
        c.table(
            [
                "problem",
                "solves",
                "converged",
                "serial span",
                "Ray span",
                "speed-up (span)",
                "Ray util. (span)",
                "serial call",
                "Ray call",
                "speed-up (call)",
                "same bits",
            ],
            [
                [
                    r["problem"],
                    r["solves"],
                    r["converged"],
                    c.fmt_seconds(r["serial"]["span_s"]),
                    c.fmt_seconds(r["ray"]["span_s"]),
                    c.fmt(r["speedup_span"]),
                    c.fmt(r["ray"]["utilisation_span"], 2),
                    c.fmt_seconds(r["serial"]["wall_s"]),
                    c.fmt_seconds(r["ray"]["wall_s"]),
                    c.fmt(r["speedup_call"]),
                    "yes" if r["same_bits"] else "NO",
                ]
                for r in data["results"]
            ],
        ),
    ]
    p = data["prediction"]
    parts += [
        f"Cost model: {p['solves']} of these solves (cycled) on {p['workers']} workers, k workers per solve "
        f"({p['workers']} // k solves at once, handed out in order); per solve and iteration the driver phases plus "
        "`CostModel.predict` of the perturbation and line-search phases on k workers, each phase at its problem's "
        "median measured rate (per row, per candidate), with the solve's own iterations and pairs (call overhead "
        f"{p['call_overhead_s'] * 1e3:.2g} ms, the model's default; pool start not modelled). Utilisation = serial "
        f"work ({c.fmt_seconds(p['serial_work_s'])}) / ({p['workers']} x wall).",
        c.table(
            ["k per solve", "solves at once", "predicted wall", "utilisation"],
            [
                [r["workers_per_solve"], r["at_once"], c.fmt_seconds(r["wall_s"]), c.fmt(r["utilisation"], 2)]
                for r in p["rows"]
            ],
        ),
    ]
    if data.get("figure"):
        parts.append(f"![ensemble convergence]({data['figure']})")
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=100, help="random initial guesses per problem (default 100)")
    parser.add_argument("--cpus", type=int, default=2, help="CPUs of the Ray sweep's embedded cluster (default 2)")
    parser.add_argument("--quick", action="store_true", help="4 seeds; results/quick/, no figure in docs/")
    parser.add_argument("--smoke", action="store_true", help="2 seeds of tiny problems; results/quick/")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    small = args.quick or args.smoke
    seeds = 2 if args.smoke else 4 if args.quick else args.seeds
    out = c.results_dir(args.out, small)
    data: dict[str, Any] = {
        "benchmark": "ensemble",
        "machine": c.machine(),
        "settings": {
            "seeds": seeds,
            "cpus": args.cpus,
            "quick": args.quick,
            "smoke": args.smoke,
            "argv": list(argv if argv is not None else sys.argv[1:]),
        },
        "results": [],
    }
    import _runs
    from driver.sweep import sweep
    from workers.cluster import connect

    shutdown = connect(None, args.cpus)  # one cluster for all the Ray sweeps; its start is not timed
    try:
        _runs.warm_up()
        for p in PROBLEMS:  # start the task processes and their first calls (imports, compiled kernels)
            sweep(p, seeds=f"0-{args.cpus - 1}", set=SMOKE[p], workers_per_run=0, progress=False)
        results = [measure(p, SMOKE[p] if args.smoke else {}, f"0-{seeds - 1}", args.cpus) for p in PROBLEMS]
    finally:
        shutdown()
    for problem, res in zip(PROBLEMS, results, strict=True):
        data["results"].append(res)
        print(
            f"{problem:14s} {res['solves']} solves: serial {res['serial']['span_s']:.1f} s, Ray x{args.cpus} "
            f"{res['ray']['span_s']:.1f} s (util {res['ray']['utilisation_span']:.2f}), same bits {res['same_bits']}",
            flush=True,
        )
    data["prediction"] = prediction([s for r in data["results"] for s in r["solve_phases"]])
    target = out / "ensemble_convergence.png" if small else FIGURE
    figure(data["results"], target)
    data["figure"] = str(target.relative_to(c.ROOT)) if target.is_relative_to(c.ROOT) else str(target)
    if not small:
        data["figure"] = "../../docs/images/ensemble_convergence.png"  # as linked from benchmarks/results/
    data["all_same_bits"] = all(r["same_bits"] for r in data["results"])
    paths = c.write_results(out, "ensemble", data, markdown(data), quick=small)
    print(f"wrote {paths[0]}, {paths[1]} and {target}")
    return 0 if data["all_same_bits"] else 1


if __name__ == "__main__":
    sys.exit(main())
