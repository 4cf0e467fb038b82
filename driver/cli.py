"""The `roilqr` command line: run, resume, submit, status, logs, plot, evaluate.

Every failure the user can fix (bad config, bad argument, a simulator that
blows up, no workers left) ends as one line on stderr and a non-zero exit:
2 for bad input, 1 for a run that failed.  Checkpoints already written stay.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from roilqr_dist.config import RunConfig, load_toml, parse_set, resolve
from roilqr_dist.errors import ConfigError, RoilqrError
from roilqr_dist.solver import initial_controls, solve

from . import artifacts, checkpoint
from .progress import Progress
from .results import write_results

EXIT_FAILED, EXIT_USAGE = 1, 2


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line with exit 2 (its default), without the usage dump."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(EXIT_USAGE, f"roilqr: error: {message} (see 'roilqr {self.prog.split()[-1]} --help')\n")


def _int_at_least(minimum: int):
    """An argparse type: an integer >= minimum, else a one-line usage error."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
        return value

    return parse


_positive_int, _non_negative_int = _int_at_least(1), _int_at_least(0)


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Options shared by `run` and `submit` (a submitted job runs `roilqr run` with them)."""
    p.add_argument("problem", nargs="?", help="burgers, allen_cahn, cahn_hilliard, or module:Class of your own model")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE", help="any problem or solver field, e.g. N=32, goal=checkerboard, max_iter=50")
    p.add_argument("--config", metavar="FILE.toml", help="TOML file of fields (flat, or under [problem] and [solver])")
    p.add_argument("--preset", choices=("default", "paper"), help="'paper' reproduces the paper's settings exactly")
    p.add_argument("--basis", choices=("pod", "identity"), help="pod: RO-ILQR; identity: full-order ILQR")
    p.add_argument("--seed", type=_non_negative_int, help="seed of the initial guess and all perturbations")
    p.add_argument("--backend", choices=("ray", "serial"), default="ray", help="ray: worker pool (default); serial: in-process")
    p.add_argument("--address", help="join an existing Ray cluster (auto or HOST:PORT); default: start an embedded local one")
    p.add_argument("--num-cpus", type=_positive_int, help="CPUs of the embedded local cluster (default: this machine's)")
    p.add_argument("--workers", type=_positive_int, help="rollout workers (default: the cluster's CPUs)")
    p.add_argument("--max-workers", type=_positive_int, help="upper bound when the pool grows with the cluster")
    p.add_argument("--output", metavar="DIR", help="results directory (default: runs/<time>-<problem>)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="roilqr", description="Reduced-Order ILQR for nonlinear PDEs, on a Ray worker pool.")
    parser.add_argument("--verbose", action="store_true", help="show library logs")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="solve a problem (locally, or on a cluster with --address)")
    add_run_options(run)
    run.add_argument("--resume", metavar="DIR", help="continue the run whose checkpoint is in DIR")

    submit = sub.add_parser("submit", help="submit a run to a remote cluster through the Ray Jobs API")
    add_run_options(submit)
    submit.add_argument("--wait", action="store_true", help="follow the job's logs and exit with its status")
    submit.add_argument("--working-dir", help="runtime_env working_dir to upload (default: none; the package must be installed there)")
    submit.add_argument("--pip", action="append", default=[], help="runtime_env pip requirement (repeatable)")

    status = sub.add_parser("status", help="status of a submitted job")
    status.add_argument("job_id")
    status.add_argument("--address", help="dashboard address, http://HEAD:8265 (default: $RAY_API_SERVER_ADDRESS, or $RAY_ADDRESS if it is an http URL)")

    logs = sub.add_parser("logs", help="logs of a submitted job")
    logs.add_argument("job_id")
    logs.add_argument("--address", help="dashboard address, http://HEAD:8265 (default: $RAY_API_SERVER_ADDRESS, or $RAY_ADDRESS if it is an http URL)")
    logs.add_argument("--follow", action="store_true", help="stream until the job ends")

    plot = sub.add_parser("plot", help="(re)draw the plots of a results directory")
    plot.add_argument("dir")

    evaluate = sub.add_parser("evaluate", help="closed-loop evaluation of a saved policy under process noise")
    evaluate.add_argument("dir")
    evaluate.add_argument("--noise", type=float, default=0.01, help="std of the state noise added each step")
    evaluate.add_argument("--episodes", type=_positive_int, default=32)
    evaluate.add_argument("--workers", type=_positive_int)
    evaluate.add_argument("--backend", choices=("ray", "serial"), default="ray")
    evaluate.add_argument("--address")
    evaluate.add_argument("--num-cpus", type=_positive_int)
    evaluate.add_argument("--seed", type=_non_negative_int, default=0)
    return parser


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Layer the TOML file, --set pairs and explicit flags (later wins)."""
    overrides: dict[str, Any] = {}
    if args.config:
        overrides.update(load_toml(args.config))
    overrides.update(parse_set(args.sets))
    for flag in ("preset", "basis", "seed"):
        value = getattr(args, flag)
        if value is not None:
            overrides[flag] = value
    return overrides


def default_output(problem: str) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{stamp}-{problem.replace(':', '_').replace('.', '_')}"
    out, n = base, 1
    while out.exists():
        out, n = Path(f"{base}-{n}"), n + 1
    return out


def make_backend(args: argparse.Namespace, run_config: RunConfig, problem):
    """The serial backend, or a Ray pool on an embedded or existing cluster; returns (backend, shutdown, info)."""
    if args.backend == "serial":
        from roilqr_dist.backend import SerialBackend

        return SerialBackend(problem), (lambda: None), {"backend": "serial", "address": None}
    from workers.cluster import connect
    from workers.pool import WorkerPool

    disconnect = connect(args.address, args.num_cpus)
    if args.address and args.max_workers:
        # Ask the cluster autoscaler for the CPUs the pool may grow into (the
        # pool picks up new nodes at the start of each iteration), and withdraw
        # the request when the run ends so the cluster can scale back down.
        from ray.autoscaler.sdk import request_resources

        request_resources(num_cpus=args.max_workers)

        def shutdown() -> None:
            try:
                request_resources(num_cpus=0)
            finally:
                disconnect()
    else:
        shutdown = disconnect
    try:
        pool = WorkerPool(run_config.to_dict(), num_workers=args.workers, max_workers=args.max_workers)
    except BaseException:
        shutdown()
        raise
    return pool, shutdown, {"backend": "ray", "address": args.address or "embedded"}


def cmd_run(args: argparse.Namespace) -> int:
    resume_state = None
    if args.resume:
        out_dir = Path(args.resume)
        run_config, resume_state, _ = checkpoint.load(out_dir)
        if args.problem and args.problem != run_config.problem:
            raise ConfigError(f"--resume: {out_dir} holds a {run_config.problem} run, not {args.problem}")
    else:
        if not args.problem:
            raise ConfigError("run needs a PROBLEM (burgers, allen_cahn, cahn_hilliard, or module:Class) or --resume DIR")
        run_config = resolve(args.problem, overrides_from_args(args))
        out_dir = Path(args.output) if args.output else default_output(run_config.problem)
    created = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--output {str(out_dir)!r} cannot be used as a results directory ({exc.strerror or exc})") from None
    problem = run_config.build_problem()
    if resume_state is None:
        initial_controls(problem, run_config.solver)  # a bad init file fails here, before any cluster starts
    progress = Progress(run_config.problem, run_config.solver.max_iter, quiet=args.quiet)
    wall = time.perf_counter()
    try:
        backend, shutdown, info = make_backend(args, run_config, problem)
    except BaseException:
        if created and out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()  # leave no empty results directory behind a run that never started
        raise
    try:
        progress.start(None if resume_state is None else resume_state.initial_cost, info["backend"], backend.workers_alive())
        info["workers"] = backend.workers_alive()

        def on_iteration(record, state) -> None:
            checkpoint.save(out_dir, run_config, state, {"backend": info["backend"]})
            progress.iteration(record)

        result = solve(problem, run_config.solver, backend, on_iteration=on_iteration, resume=resume_state)
        info["workers_final"] = backend.workers_alive()
    finally:
        backend.close()
        shutdown()
    info["resumed"] = bool(args.resume)
    info["wall_seconds"] = time.perf_counter() - wall
    write_results(out_dir, run_config, result, info)
    artifacts.write_all(out_dir, run_config, problem, result)  # Parquet, npz, plots (skipped with a note without matplotlib)
    progress.finish(result.final_cost, result.initial_cost, result.iterations, result.stop_reason, result.seconds, out_dir)
    return 0


def cmd_remote(args: argparse.Namespace) -> int:
    from . import remote

    return remote.main(args)


def cmd_plot(args: argparse.Namespace) -> int:
    artifacts.replot(Path(args.dir))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from . import evaluate

    return evaluate.main(args)


COMMANDS = {"run": cmd_run, "submit": cmd_remote, "status": cmd_remote, "logs": cmd_remote, "plot": cmd_plot, "evaluate": cmd_evaluate}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        return COMMANDS[args.command](args)
    except ConfigError as exc:
        print(f"roilqr: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RoilqrError as exc:
        print(f"roilqr: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("roilqr: interrupted; the last checkpoint is kept", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
