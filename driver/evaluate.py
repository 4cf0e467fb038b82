"""`roilqr evaluate DIR`: the saved feedback policy against open loop, under process noise.

Each episode runs the full-order simulator from x0 with N(0, sigma^2) noise
added to every state entry after every step.  The closed loop applies
u_bar_t + K_t Phi^T (x_t - x_bar_t); the open loop applies u_bar_t; both see the
same draws (keyed by (seed, episode), see roilqr_dist.policy), so the numbers
are the same for any number of workers.  Episodes run as work units on the rollout
pool (workers.pool) or in this process with ``--backend serial``.

Writes DIR/evaluation.parquet (``roilqr-evaluation/1``: episode,
cost_closed_loop, cost_open_loop) and DIR/evaluation.png, and prints mean +/- std
of both and the median per-episode ratio closed / open.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from roilqr_dist.backend import SerialBackend
from roilqr_dist.config import RunConfig
from roilqr_dist.policy import FeedbackPolicy, evaluate_episodes
from roilqr_dist.validation import non_negative, positive_int

from . import formats as f
from .backends import check_backend, check_worker_options, open_backend
from .results import read_summary
from .storage import open_run


def _episodes(run_config: RunConfig, problem, policy: FeedbackPolicy, o: EvaluationOptions):
    """Closed- and open-loop costs of ``o.episodes`` episodes, and where they ran.

    On the Ray backend the episodes are work units of the rollout pool (the same
    faults-as-data, hand-out and sizing as a solve); serially, one call here.
    """
    rollouts, close, _ = open_backend(
        o.backend, run_config, problem, address=o.address, num_cpus=o.num_cpus, workers=o.workers
    )
    try:
        if isinstance(rollouts, SerialBackend):
            closed, opened = evaluate_episodes(problem, policy, o.noise, o.seed, range(o.episodes))
            return closed, opened, "serial"
        closed, opened, units = rollouts.evaluate(policy.to_arrays(), o.noise, o.seed, o.episodes)
        return closed, opened, f"ray, {units} unit{'s' if units != 1 else ''}"
    finally:
        rollouts.close()
        close()


def evaluation_table(
    problem_name: str,
    closed: np.ndarray,
    opened: np.ndarray,
    noise: float,
    seed: int,
    nominal_cost: float,
    has_feedback: bool,
) -> pa.Table:
    schema = f.evaluation_schema().with_metadata(
        f.metadata(
            f.EVALUATION_FORMAT,
            problem=problem_name,
            noise=noise,
            seed=seed,
            episodes=len(closed),
            nominal_cost=nominal_cost,
            has_feedback=has_feedback,
        )
    )
    arrays = [
        pa.array(np.arange(len(closed), dtype=np.int32)),
        pa.array(closed, pa.float64()),
        pa.array(opened, pa.float64()),
    ]
    return pa.Table.from_arrays(arrays, schema=schema)


def _stats(values: np.ndarray) -> str:
    finite = values[np.isfinite(values)]
    blown = len(values) - len(finite)
    text = (
        f"{finite.mean():.6e} \u00b1 {finite.std(ddof=1) if len(finite) > 1 else 0.0:.3e}"
        if len(finite)
        else "no finite episodes"
    )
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


@dataclass(frozen=True)
class Evaluation:
    """What ``evaluate`` measured: per-episode costs, closed and open loop, and where they were written."""

    problem: str
    noise: float
    seed: int
    closed_loop: np.ndarray  # [E] costs under the feedback law
    open_loop: np.ndarray  # [E] costs under u_bar, same noise draws
    nominal_cost: float
    has_feedback: bool  # False: the policy has no gains, so closed loop = open loop
    where: str  # "serial" or "ray, N units"
    path: Path | None = None
    stats: dict[str, float] = field(default_factory=dict)

    def report(self) -> str:
        """The lines `roilqr evaluate` prints."""
        s = self.stats
        lines = [
            f"{self.problem}: {len(self.closed_loop)} episodes, process noise sigma = {self.noise:g}, seed "
            f"{self.seed} ({self.where})",
            f"  nominal cost (no noise): {self.nominal_cost:.6e}",
            f"  closed loop (feedback):  {_stats(self.closed_loop)}",
            f"  open loop (u_bar):       {_stats(self.open_loop)}",
            f"  median ratio closed/open: {s['median_ratio']:.6f}; closed loop cheaper in {s['closed_better']:.0%} of "
            "episodes",
        ]
        excess_closed, excess_open = s["closed_mean"] - self.nominal_cost, s["open_mean"] - self.nominal_cost
        if math.isfinite(excess_open) and excess_open > 0 and math.isfinite(excess_closed):
            lines.append(
                f"  cost added by the noise: closed loop {excess_closed:+.4e}, open loop {excess_open:+.4e} "
                f"(feedback removes {100.0 * (1.0 - excess_closed / excess_open):.3g}% of it)"
            )
        if not self.has_feedback:
            lines.append("  note: this policy has no feedback gains (see the run's log), so closed loop = open loop")
        if self.path is not None:
            lines.append(f"  results in {self.path}")
        return "\n".join(lines)


@dataclass(frozen=True)
class EvaluationOptions:
    """How to evaluate: process-noise sigma, episodes, noise seed, and where the episodes run."""

    noise: float = 0.01
    episodes: int = 32
    seed: int = 0
    backend: str = "ray"
    address: str | None = None
    workers: int | None = None
    num_cpus: int | None = None

    def __post_init__(self) -> None:
        non_negative("noise", self.noise)
        positive_int("episodes", self.episodes)
        positive_int("seed", self.seed, 0)
        check_backend(self.backend)
        check_worker_options(self.workers, None, self.num_cpus)


def evaluate_policy(
    run_config: RunConfig, policy: FeedbackPolicy, nominal_cost: float, options: EvaluationOptions
) -> Evaluation:
    """Closed and open loop of ``policy`` under the same noise draws, in memory (no files)."""
    o = options
    problem = run_config.build_problem()
    policy.check_problem(problem)
    closed, opened, where = _episodes(run_config, problem, policy, o)
    return Evaluation(
        run_config.problem,
        o.noise,
        o.seed,
        closed,
        opened,
        nominal_cost,
        policy.has_feedback,
        where,
        None,
        summarize(closed, opened),
    )


def evaluate_dir(directory: Path, options: EvaluationOptions) -> Evaluation:
    """Evaluate the policy saved in ``directory``; writes evaluation.parquet (and .png with matplotlib) there."""
    directory = open_run(directory)
    run_config, summary = read_summary(directory)
    policy = f.read_policy(directory / f.POLICY_FILE)
    nominal = float(summary.get("final_cost", math.nan))
    result = evaluate_policy(run_config, policy, nominal, options)
    table = evaluation_table(
        run_config.problem,
        result.closed_loop,
        result.open_loop,
        result.noise,
        result.seed,
        nominal,
        policy.has_feedback,
    )
    result = dataclasses.replace(result, path=f.write_parquet(table, directory / f.EVALUATION_FILE))
    try:
        from . import plots
    except ImportError:
        pass  # the CLI says so; the numbers are written
    else:
        meta = {"noise": result.noise, "problem": run_config.problem, "nominal_cost": nominal}
        plots.evaluation(
            {"cost_closed_loop": result.closed_loop, "cost_open_loop": result.open_loop, "meta": meta},
            directory / f.EVALUATION_PLOT,
            run_config.problem,
        )
    return result
