"""Receding-horizon RO-ILQR on a mismatched plant: open loop, feedback and MPC every 1, 2, 5 steps.

For each model a first plan is solved once (serially, into a run directory),
then ``driver.api.control`` closes the loop on plants whose parameters differ
from the model's: Burgers with plant nu = 0.04 and 0.06 (model 0.05),
Allen-Cahn with plant gamma -20 % and +20 %, each with process noise 0 and a
small noise, 16 episodes (the same noise draws in every mode).  The table is
the plant cost (the model's cost function on the plant's trajectory), mean and
standard deviation over the episodes.  The MPC columns are the adaptive
controller (``estimate=[field]``: before each replan the mismatched field is
re-fitted to the plant's observed transitions); beside them MPC every step
with the constant offset instead (the default without ``estimate``) and
replanning the model alone (``offset=False``).  The "plant optimum" is a full
solve of the plant's own problem from x0: the best open-loop cost on the
plant, what a controller that knew the plant would get without noise.  The
timing part runs one episode of adaptive MPC every step, serially and on an
embedded Ray pool of 2 workers, and reports the mean seconds per replan (its
fit included) against a cold solve of the first plan on the same backend
(the median of 3 solves after a warm-up solve, so that neither pays for the
pool's start or the workers' first kernel calls).

    nice -n 10 python benchmarks/control.py            # ~15 min on 2 cores
    python benchmarks/control.py --quick               # small sizes, 2 episodes, serial: results/quick/
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import _common as c
from driver.api import control, run
from driver.control import ControlOptions, Planner, first_plan, mpc_episodes, plant_config
from driver.progress import Progress
from roilqr_dist.config import resolve

FULL = {
    "burgers": {"set": {}, "field": "nu", "plants": (0.04, 0.06), "noise": 0.02},
    "allen_cahn": {"set": {"N": 20}, "field": "gamma", "plants": (0.4, 0.6), "noise": 0.02},
}
QUICK = {
    "burgers": {"set": {"n_nodes": 12, "T": 6}, "field": "nu", "plants": (0.06,), "noise": 0.02},
    "allen_cahn": {"set": {"N": 10, "T": 4}, "field": "gamma", "plants": (0.6,), "noise": 0.02},
}
EVERY = (1, 2, 5)


def _stats(result, mode: str) -> dict[str, Any]:
    costs = result.modes[mode].costs
    return {"mean": float(costs.mean()), "std": float(costs.std(ddof=1)) if len(costs) > 1 else 0.0}


def cases(name: str, spec: dict[str, Any], episodes: int, work: Path) -> tuple[dict, list[dict]]:
    """The first plan of ``name`` and the plant cost of every (plant, noise) case."""
    run_dir = work / name
    started = time.perf_counter()
    first = run(name, set=spec["set"], backend="serial", progress=False, output=run_dir)
    plan = {"seconds": first.result.seconds, "wall_seconds": time.perf_counter() - started}
    plan.update(iterations=first.iterations, cost=first.final_cost, certified=first.success)
    out = []
    for value in spec["plants"]:
        optimum = run(name, set={**spec["set"], spec["field"]: value}, backend="serial", progress=False)
        for noise in (0.0, spec["noise"]):
            common = {"plant_set": {spec["field"]: value}, "noise": noise, "episodes": episodes, "progress": False}
            row: dict[str, Any] = {"plant": {spec["field"]: value}, "noise": noise}
            row["plant_optimum"] = {"cost": optimum.final_cost, "certified": optimum.success}
            adaptive = {"estimate": [spec["field"]]}
            base = control(run_dir, backend="serial", replan_every=1, **adaptive, **common)
            row["open_loop"], row["feedback"], row["mpc_1"] = (
                _stats(base, m) for m in ("open_loop", "feedback", "mpc")
            )
            replans = base.summary()["replans"]
            row["replan_seconds_1"] = replans["mean_seconds"]
            row["estimate_final"] = [e[spec["field"]] for e in replans["estimate"]["final"]]
            offset = control(run_dir, backend="serial", replan_every=1, modes=["mpc"], **common)
            row["mpc_1_offset"] = _stats(offset, "mpc")
            plain = control(run_dir, backend="serial", replan_every=1, modes=["mpc"], offset=False, **common)
            row["mpc_1_no_offset"] = _stats(plain, "mpc")
            for k in EVERY[1:]:
                mpc = control(run_dir, backend="serial", replan_every=k, modes=["mpc"], **adaptive, **common)
                row[f"mpc_{k}"] = _stats(mpc, "mpc")
            m = {key: row[key]["mean"] for key in ("open_loop", "feedback", "mpc_1")}
            row["mpc_below_feedback_below_open_loop"] = m["mpc_1"] < m["feedback"] < m["open_loop"]
            out.append(row)
            print(
                f"{name} {row['plant']} noise {noise}: " + ", ".join(f"{k} {v:.6e}" for k, v in m.items()), flush=True
            )
    return plan, out


def timing(name: str, spec: dict[str, Any], backend: str) -> dict[str, Any]:
    """One episode of MPC every step: a replan's seconds against a cold solve of the first plan on the same backend.

    The cold solve is timed 3 more times on the open backend (the median counts), so neither side pays for
    starting the pool or the workers' first kernel calls; the replans' mean is over the episode's T - 1.
    """
    model = resolve(name, spec["set"])
    base = model.build_problem()
    options = ControlOptions(
        modes=("mpc",), backend=backend, estimate=(spec["field"],),
        **({"workers": 2, "num_cpus": 2} if backend == "ray" else {}),
    )  # fmt: skip
    plant = plant_config(model, None, {spec["field"]: spec["plants"][-1]}).build_problem()
    planner = Planner(model, base, options)
    try:
        first_plan(planner, None)  # warm-up: pool start, compiled kernels
        colds = [first_plan(planner, None) for _ in range(3)]
        first = sorted(colds, key=lambda plan: plan.seconds)[1]  # the median of 3 cold solves
        mpc = mpc_episodes(planner, plant, first, model.solver.seed, base.horizon, None, Progress(name, 0, quiet=True))
        workers = planner.workers()
    finally:
        planner.close()
    done = mpc.info[0, :, 0] > 0
    replan_s = float(mpc.info[0, done, 2].mean())
    return {
        "backend": backend,
        "workers": workers,
        "cold_solve_seconds": first.seconds,
        "replan_seconds": replan_s,
        "replan_iterations": float(mpc.info[0, done, 1].mean()),
        "ratio": replan_s / first.seconds,
    }


def tables(data: dict[str, Any]) -> str:
    """The plant-cost table and the replan-timing table (docs/performance.md renders them through readme_tables)."""

    def ms(s: dict[str, float]) -> str:
        return f"{s['mean']:.5g} ± {s['std']:.2g}"

    modes = ["open_loop", "feedback", "mpc_1", "mpc_2", "mpc_5", "mpc_1_offset", "mpc_1_no_offset"]
    rows = []
    for name, problem in data["problems"].items():
        for r in problem["cases"]:
            plant = ", ".join(f"{k} = {v:g}" for k, v in r["plant"].items())
            optimum = f"{r['plant_optimum']['cost']:.5g}"
            below = "yes" if r["mpc_below_feedback_below_open_loop"] else "no"
            rows.append([name, plant, f"{r['noise']:g}", *[ms(r[m]) for m in modes], optimum, below])
    header = ["model", "plant", "noise", "open loop", "feedback", "MPC k=1", "MPC k=2", "MPC k=5"]
    header += ["MPC k=1 offset", "MPC k=1 model alone", "plant optimum", "MPC<fb<open"]
    times = []
    for name, problem in data["problems"].items():
        for t in problem["timing"]:
            times.append(
                [name, t["backend"], t["workers"], c.fmt_seconds(t["cold_solve_seconds"]),
                 c.fmt_seconds(t["replan_seconds"]), c.fmt(t["replan_iterations"]), f"{t['ratio']:.1%}"]
            )  # fmt: skip
    theader = ["model", "backend", "workers", "cold solve", "mean replan", "replan iterations", "replan / cold"]
    return c.table(header, rows) + "\n\n" + c.table(theader, times)


def markdown(data: dict[str, Any]) -> str:
    return "\n\n".join(
        [
            "# Receding-horizon control on a mismatched plant",
            f"Plant cost, mean ± std over {data['episodes']} episodes, and seconds per replan (one episode, MPC "
            f"every step) against the cold solve of the first plan (command: `{data['command']}`). MPC k: adaptive "
            "replans every k steps (the mismatched field re-fitted to the plant's transitions, `--estimate`); "
            '"offset": the constant model-error offset instead, "model alone": neither; the plant optimum is a full '
            "solve of the plant's own problem from x0.",
            tables(data),
            c.machine_line(data["machine"]),
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, 2 episodes, serial only")
    parser.add_argument("--smoke", action="store_true", help="the same as --quick (the smoke tests' flag)")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--problems", nargs="+", choices=sorted(FULL), help="only these models (default: both)")
    c.add_out_argument(parser)
    args = parser.parse_args()
    quick = args.quick or args.smoke
    specs, episodes = (QUICK, 2) if quick else (FULL, args.episodes)
    data: dict[str, Any] = {"machine": c.machine(), "episodes": episodes, "problems": {}}
    data["command"] = "python benchmarks/control.py" + (" --quick" if quick else "")
    work = Path(tempfile.mkdtemp(prefix="roilqr-control-"))
    try:
        for name, spec in specs.items():
            if args.problems and name not in args.problems:
                continue
            plan, rows = cases(name, spec, episodes, work)
            backends = ("serial",) if quick else ("serial", "ray")
            data["problems"][name] = {
                "model": spec["set"], "first_plan": plan, "cases": rows,
                "timing": [timing(name, spec, b) for b in backends],
            }  # fmt: skip
            json_path, _ = c.write_results(args.out, "control", data, markdown(data), quick=quick)  # after each model
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"results in {json_path}")


if __name__ == "__main__":
    main()
