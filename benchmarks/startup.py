"""Where the wall time of a cold ``roilqr run burgers`` goes, beside a bare ``ray.init`` + 2 trivial actors.

Each measurement is a fresh Python process (cold: nothing imported, no Ray
running), all in one run of this script, alternating, so that the machine's
load hits both alike:

* **bare** -- ``import ray; ray.init(num_cpus=2)``, two actors answering a ping,
  ``ray.shutdown()``: the floor any embedded-Ray run pays;
* **cli** -- ``python -m driver run burgers`` (the real command, process wall);
* **steps** -- the CLI's own steps timed one by one in one process (imports,
  ``workers.cluster.connect``, ``WorkerPool`` start, solve, close + shutdown,
  results and plots), so the difference to *bare* can be attributed.

Warm cache, as a user's second run has it: the children run with Python's
bytecode cache on (``PYTHONDONTWRITEBYTECODE`` is dropped from their
environment: this sandbox sets it, and then every process, Ray's workers
included, compiled the package from source, which a bare ``import ray`` of
pip-compiled files never pays), and one untimed run of each tree fills its
bytecode and numba caches first.  ``--bytecode off`` measures the other case:
the package's ``*.pyc`` are removed before each run and none are written (its
results go to ``benchmarks/results/quick/`` unless ``--out`` names another folder).

    python benchmarks/startup.py              # 3 rounds; writes benchmarks/results/startup.{json,md}
    python benchmarks/startup.py --rounds 1 --out /tmp/x
    python benchmarks/startup.py --bytecode off --out /tmp/y   # the package compiled in every process
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import _common as c

BARE = r"""
import json, os, time
t0 = time.perf_counter()
import ray
t1 = time.perf_counter()
ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=os.environ["RAY_TMPDIR"])
t2 = time.perf_counter()
@ray.remote(num_cpus=1)
class A:
    def ping(self):
        return os.getpid()
actors = [A.remote() for _ in range(2)]
ray.get([a.ping.remote() for a in actors])
t3 = time.perf_counter()
ray.shutdown()
t4 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "init": t2 - t1, "actors": t3 - t2, "shutdown": t4 - t3}))
"""

STEPS = r"""
import json, sys, time
t = [time.perf_counter()]
from driver import artifacts
from driver.results import write_results
from roilqr_dist import resolve, solve
from workers.cluster import connect
from workers.pool import WorkerPool
t.append(time.perf_counter())
rc = resolve("burgers", {})
problem = rc.build_problem()
shutdown = connect(None, None)
t.append(time.perf_counter())
pool = WorkerPool(rc.to_dict())
t.append(time.perf_counter())
result = solve(problem, rc.solver, pool)
t.append(time.perf_counter())
pool.close()
shutdown()
t.append(time.perf_counter())
write_results(__import__("pathlib").Path(sys.argv[1]), rc, result, {"backend": "ray"})
artifacts.write_all(__import__("pathlib").Path(sys.argv[1]), rc, problem, result)
t.append(time.perf_counter())
names = ["import", "connect", "pool_start", "solve", "shutdown", "results_and_plots"]
print(json.dumps({n: b - a for n, a, b in zip(names, t[:-1], t[1:])}))
"""


PACKAGES = ("roilqr_dist", "workers", "driver")


def _without_bytecode(tree: str) -> None:
    """Remove the package's compiled bytecode (``*.pyc``; numba's cache beside it stays): compiled again."""
    for package in PACKAGES:
        for compiled in Path(tree, package).rglob("__pycache__/*.pyc"):
            compiled.unlink(missing_ok=True)


def _timed(argv: list[str], tmp: str, cwd: str = str(c.ROOT), cached: bool = True) -> tuple[float, dict[str, float]]:
    env = c.subprocess_env(tmp)
    if cached:  # Python's bytecode cache on, as a user's runs have it
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    else:  # every process compiles the package from source (site-packages keep pip's compiled files)
        env["PYTHONDONTWRITEBYTECODE"] = "1"
        for tree in {cwd, str(c.ROOT)}:
            _without_bytecode(tree)
    started = time.perf_counter()
    proc = subprocess.run(argv, env=env, cwd=cwd, capture_output=True, text=True, timeout=300)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"{argv[:4]} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    return wall, (json.loads(lines[-1]) if lines else {})


def _cli(tmp: str, name: str, bare_wall: float, cwd: str = str(c.ROOT), cached: bool = True) -> dict[str, float]:
    """``python -m driver run burgers`` of the tree at ``cwd``: process wall, its solve, and the rest above bare."""
    out = os.path.join(tmp, name)
    argv = [sys.executable, "-m", "driver", "run", "burgers", "--quiet", "--output", out]
    wall, _ = _timed(argv, tmp, cwd, cached)
    with open(os.path.join(out, "summary.json")) as fh:
        solver = json.load(fh)["seconds"]  # the solve itself (solver wall time)
    return {"wall": wall, "solve": solver, "above_bare_and_solve": wall - solver - bare_wall}


def measure(rounds: int, baseline: str | None = None, cached: bool = True) -> dict[str, Any]:
    runs: dict[str, list[dict[str, float]]] = {"bare": [], "cli": [], "steps": []}
    if baseline:
        runs["baseline_cli"] = []
    with tempfile.TemporaryDirectory(prefix="rqs-", dir="/tmp") as tmp:  # untimed: each tree's caches filled first
        for i, tree in enumerate(filter(None, [str(c.ROOT), baseline])):
            _cli(tmp, f"warm-{i}", 0.0, tree, cached)  # numba's cache and (if cached) the bytecode
    for _ in range(rounds):
        with tempfile.TemporaryDirectory(prefix="rqs-", dir="/tmp") as tmp:
            bare_wall, parts = _timed([sys.executable, "-c", BARE], tmp, cached=cached)
            runs["bare"].append({"wall": bare_wall, **parts})
            runs["cli"].append(_cli(tmp, "cli", bare_wall, cached=cached))
            if baseline:
                runs["baseline_cli"].append(_cli(tmp, "baseline", bare_wall, baseline, cached))
            wall, parts = _timed([sys.executable, "-c", STEPS, os.path.join(tmp, "steps")], tmp, cached=cached)
            runs["steps"].append({"wall": wall, **parts})
    medians = {k: {key: statistics.median(r[key] for r in v) for key in v[0]} for k, v in runs.items()}
    return {"median": medians, "per_round": runs}


def markdown(data: dict[str, Any]) -> str:
    m = data["median"]
    rows = [
        [
            "bare ray.init + 2 actors",
            c.fmt(m["bare"]["wall"]),
            ", ".join(f"{k} {c.fmt(v)}" for k, v in m["bare"].items() if k != "wall"),
        ]
    ]
    rows.append(["`roilqr run burgers` (CLI)", c.fmt(m["cli"]["wall"]), f"solve {c.fmt(m['cli']['solve'])}"])
    if "baseline_cli" in m:
        b = m["baseline_cli"]
        rows.append(
            [
                f"the same CLI at {data['baseline']['commit'] or data['baseline']['tree']} (baseline)",
                c.fmt(b["wall"]),
                f"solve {c.fmt(b['solve'])}",
            ]
        )
    rows.append(
        [
            "CLI steps in one process",
            c.fmt(m["steps"]["wall"]),
            ", ".join(f"{k} {c.fmt(v)}" for k, v in m["steps"].items() if k != "wall"),
        ]
    )
    return "\n\n".join(
        [
            "# Cold start of the embedded cluster",
            c.machine_line(data["machine"]),
            f"Median of {data['rounds']} rounds; each line a fresh process (process wall, incl. interpreter start), "
            "measured alternately in one run, after one untimed run of each tree. CLI minus bare = what roilqr "
            f"adds on top of Ray's own start. Python's bytecode cache: {data.get('bytecode', 'as inherited')}.",
            c.table(["what", "wall s", "breakdown (s)"], rows),
            f"CLI - bare = {m['cli']['wall'] - m['bare']['wall']:.2f} s; CLI - (bare + its own solve) = "
            f"{m['cli']['above_bare_and_solve']:.2f} s (median of the rounds' differences; each round's bare run "
            "and CLI run side by side). The CLI writes its results and plots while the cluster shuts down."
            + (
                f" Baseline: CLI - (bare + its own solve) = {m['baseline_cli']['above_bare_and_solve']:.2f} s; "
                f"wall {m['baseline_cli']['wall'] - m['cli']['wall']:+.2f} s against this tree (medians)."
                if "baseline_cli" in m
                else ""
            ),
            "The steps line times the CLI's parts one by one in one process for attribution; it has neither the "
            "CLI's preloading thread nor its exit without teardown, so its sum exceeds the CLI's wall.",
        ]
    )


def _commit(tree: str) -> str | None:
    git = ["git", "rev-parse", "--short", "HEAD"]
    proc = subprocess.run(git, cwd=tree, capture_output=True, text=True, check=False)
    return proc.stdout.strip() or None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument(
        "--baseline", metavar="DIR", help="also time the CLI of another tree (a git worktree of another commit)"
    )
    parser.add_argument(
        "--bytecode",
        choices=("cached", "off"),
        default="cached",
        help="cached (default): the children write and use __pycache__, as a user's runs do; "
        "off: the package's *.pyc are removed before each run and none are written "
        "(results to benchmarks/results/quick/ unless --out names another folder)",
    )
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    cached = args.bytecode == "cached"
    data = {
        "benchmark": "startup",
        "machine": c.machine(),
        "rounds": args.rounds,
        "tree": {"commit": _commit(str(c.ROOT))},
        "bytecode": "cached" if cached else "off (the package compiled from source in every process)",
    }
    if args.baseline:
        data["baseline"] = {"tree": args.baseline, "commit": _commit(args.baseline)}
    data.update(measure(args.rounds, args.baseline, cached))
    data["machine"]["load_average_at_end"] = c.load_average()
    paths = c.write_results(args.out, "startup", data, markdown(data), quick=None if cached else True)
    print(markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
