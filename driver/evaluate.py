"""`roilqr evaluate DIR`: the saved feedback policy against open loop, under process noise.

Each episode runs the full-order simulator from x0 with N(0, sigma^2) noise
added to every state entry after every step.  The closed loop applies
u_bar_t + K_t Phi^T (x_t - x_bar_t); the open loop applies u_bar_t; both see the
same draws (keyed by (seed, episode), see roilqr_dist.policy), so the numbers
are the same for any number of workers.  Episodes run in chunks as Ray tasks
(one per worker) or in this process with ``--backend serial``.

Writes DIR/evaluation.parquet (``roilqr-evaluation/1``: episode,
cost_closed_loop, cost_open_loop) and DIR/evaluation.png, and prints mean +/- std
of both and the median per-episode ratio closed / open.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from roilqr_dist.config import RunConfig, from_dict
from roilqr_dist.errors import ConfigError, RoilqrError, first_line
from roilqr_dist.policy import FeedbackPolicy, evaluate_chunk, evaluate_episodes

from .artifacts import POLICY_FILE, _metadata, write_parquet
from .checkpoint import read_json

EVALUATION_FORMAT = "roilqr-evaluation/1"
EVALUATION_FILE = "evaluation.parquet"


def load_run(directory: Path) -> tuple[RunConfig, dict[str, Any], FeedbackPolicy, bool]:
    """The run config (from summary.json), the summary, the policy and whether it has feedback gains."""
    if not directory.is_dir():
        raise ConfigError(f"no results directory {str(directory)!r}")
    summary_path = directory / "summary.json"
    summary = read_json(summary_path, f"{directory} has no summary.json (is it a results directory of `roilqr run`?)")
    if "config" not in summary:
        raise ConfigError(f"{summary_path} has no 'config'")
    run_config = from_dict(summary["config"])
    policy_path = directory / POLICY_FILE
    policy = FeedbackPolicy.load(policy_path)
    with np.load(policy_path, allow_pickle=False) as data:
        feedback = bool(data["feedback"]) if "feedback" in data.files else True
    return run_config, summary, policy, feedback


def _chunks(episodes: int, parts: int) -> list[list[int]]:
    parts = max(1, min(parts, episodes))
    return [chunk.tolist() for chunk in np.array_split(np.arange(episodes), parts)]


def run_serial(problem, policy: FeedbackPolicy, noise: float, seed: int, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    return evaluate_episodes(problem, policy, noise, seed, range(episodes))


def run_ray(args: argparse.Namespace, run_config: RunConfig, policy: FeedbackPolicy, episodes: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Episodes in chunks, one Ray task per worker, each rebuilding the problem from the run-config dict."""
    import ray
    from ray.exceptions import RayError, RayTaskError

    from workers.cluster import connect

    shutdown = connect(args.address, args.num_cpus)
    try:
        workers = args.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        task = ray.remote(num_cpus=1, max_retries=2)(evaluate_chunk)
        arrays = ray.put(policy.to_arrays())
        config = run_config.to_dict()
        chunks = _chunks(episodes, workers)
        refs = [task.remote(config, arrays, args.noise, args.seed, chunk) for chunk in chunks]
        try:
            results = ray.get(refs)
        except RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, RoilqrError):
                raise type(cause)(str(cause)) from None
            raise RoilqrError(f"an evaluation task failed: {type(cause or exc).__name__}: {first_line(cause or exc)}") from None
        except RayError as exc:
            raise RoilqrError(f"evaluation on Ray failed: {first_line(exc)}") from None
    finally:
        shutdown()
    closed = np.concatenate([r[0] for r in results])
    opened = np.concatenate([r[1] for r in results])
    return closed, opened, len(chunks)



def evaluation_table(problem_name: str, closed: np.ndarray, opened: np.ndarray, noise: float, seed: int, nominal_cost: float, feedback: bool) -> pa.Table:
    schema = pa.schema(
        [
            pa.field("episode", pa.int32(), nullable=False),
            pa.field("cost_closed_loop", pa.float64(), nullable=False),
            pa.field("cost_open_loop", pa.float64(), nullable=False),
        ],
        metadata=_metadata(
            EVALUATION_FORMAT,
            problem=problem_name,
            noise=noise,
            seed=seed,
            episodes=len(closed),
            nominal_cost=nominal_cost,
            feedback=feedback,
        ),
    )
    arrays = [pa.array(np.arange(len(closed), dtype=np.int32)), pa.array(closed, pa.float64()), pa.array(opened, pa.float64())]
    return pa.Table.from_arrays(arrays, schema=schema)


def _stats(values: np.ndarray) -> str:
    finite = values[np.isfinite(values)]
    blown = len(values) - len(finite)
    text = f"{finite.mean():.6e} \u00b1 {finite.std(ddof=1) if len(finite) > 1 else 0.0:.3e}" if len(finite) else "no finite episodes"
    return text + (f"  ({blown} of {len(values)} episodes blew up)" if blown else "")


def summarize(closed: np.ndarray, opened: np.ndarray) -> dict[str, float]:
    both = np.isfinite(closed) & np.isfinite(opened)
    ratio = closed[both] / opened[both]
    return {
        "closed_mean": float(np.mean(closed[np.isfinite(closed)])) if np.isfinite(closed).any() else math.inf,
        "closed_std": float(np.std(closed[np.isfinite(closed)], ddof=1)) if np.isfinite(closed).sum() > 1 else 0.0,
        "open_mean": float(np.mean(opened[np.isfinite(opened)])) if np.isfinite(opened).any() else math.inf,
        "open_std": float(np.std(opened[np.isfinite(opened)], ddof=1)) if np.isfinite(opened).sum() > 1 else 0.0,
        "median_ratio": float(np.median(ratio)) if ratio.size else math.nan,
        "closed_better": float(np.mean(closed < opened)),
    }


def main(args: argparse.Namespace) -> int:
    directory = Path(args.dir)
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise ConfigError(f"--noise must be a finite number >= 0, got {args.noise!r}")
    run_config, summary, policy, feedback = load_run(directory)
    problem = run_config.build_problem()
    policy.check_problem(problem)
    episodes = args.episodes
    if getattr(args, "backend", "ray") == "serial":
        closed, opened = run_serial(problem, policy, args.noise, args.seed, episodes)
        where = "serial"
    else:
        closed, opened, chunks = run_ray(args, run_config, policy, episodes)
        where = f"ray, {chunks} task{'s' if chunks != 1 else ''}"
    nominal = float(summary.get("final_cost", math.nan))
    write_parquet(evaluation_table(run_config.problem, closed, opened, args.noise, args.seed, nominal, feedback), directory / EVALUATION_FILE)
    stats = summarize(closed, opened)
    lines = [
        f"{run_config.problem}: {episodes} episodes, process noise sigma = {args.noise:g}, seed {args.seed} ({where})",
        f"  nominal cost (no noise): {nominal:.6e}",
        f"  closed loop (feedback):  {_stats(closed)}",
        f"  open loop (u_bar):       {_stats(opened)}",
        f"  median ratio closed/open: {stats['median_ratio']:.6f}; closed loop cheaper in {stats['closed_better']:.0%} of episodes",
    ]
    excess_closed, excess_open = stats["closed_mean"] - nominal, stats["open_mean"] - nominal
    if math.isfinite(excess_open) and excess_open > 0 and math.isfinite(excess_closed):
        lines.append(
            f"  cost added by the noise: closed loop {excess_closed:+.4e}, open loop {excess_open:+.4e} "
            f"(feedback removes {100.0 * (1.0 - excess_closed / excess_open):.3g}% of it)"
        )
    if not feedback:
        lines.append("  note: this policy has no feedback gains (see the run's log), so closed loop = open loop")
    try:
        from . import plots
    except ImportError:
        lines.append("  (matplotlib is not installed: no evaluation.png)")
    else:
        data = {"cost_closed_loop": closed, "cost_open_loop": opened, "meta": {"noise": args.noise, "problem": run_config.problem, "nominal_cost": nominal}}
        plots.evaluation(data, directory / "evaluation.png", run_config.problem)
    lines.append(f"  results in {directory / EVALUATION_FILE}")
    print("\n".join(lines))
    return 0
