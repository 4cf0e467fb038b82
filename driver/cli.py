"""The `roilqr` command line: run, resume, submit, status, logs, fetch, plot, evaluate, sweep, control.

Every failure the user can fix (bad config, bad argument, a simulator that
blows up, no workers left) ends as one line on stderr and a non-zero exit:
2 for bad input, 1 for a run that failed.  Checkpoints already written stay.
"""

from __future__ import annotations

import argparse
import atexit
import datetime as _dt
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from roilqr_dist import allocator
from roilqr_dist.config import BASES, PRESETS, load_toml, parse_set
from roilqr_dist.errors import ConfigError, RoilqrError
from roilqr_dist.problems import PROBLEMS
from roilqr_dist.validation import is_int

from . import api, artifacts, control_cli, sweep_cli
from .backends import BACKENDS

PROBLEM_HELP = f"{', '.join(PROBLEMS)}, or module:Class of your own model"

EXIT_FAILED, EXIT_USAGE = 1, 2
DASHBOARD_HELP = (
    "dashboard address, http://HEAD:8265 (default: $RAY_API_SERVER_ADDRESS, or $RAY_ADDRESS if it is an http URL)"
)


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
        if value is None or not is_int(value, minimum):
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
        return value

    return parse


_positive_int, _non_negative_int = _int_at_least(1), _int_at_least(0)


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0, got {text!r}")
    return value


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Options shared by `run` and `submit` (a submitted job runs `roilqr run` with them)."""
    p.add_argument("problem", nargs="?", help=PROBLEM_HELP)
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any problem or solver field, e.g. N=32, goal=checkerboard, max_iter=50",
    )
    p.add_argument("--config", metavar="FILE.toml", help="TOML file of fields (flat, or under [problem] and [solver])")
    p.add_argument("--preset", choices=PRESETS, help="'paper' reproduces the paper's settings exactly")
    p.add_argument("--basis", choices=BASES, help="pod: RO-ILQR; identity: full-order ILQR")
    p.add_argument("--seed", type=_non_negative_int, help="seed of the initial guess and all perturbations")
    p.add_argument("--backend", choices=BACKENDS, default="ray", help="ray: worker pool (default); serial: in-process")
    p.add_argument(
        "--address", help="join an existing Ray cluster (auto or HOST:PORT); default: start an embedded local one"
    )
    p.add_argument(
        "--num-cpus", type=_positive_int, help="CPUs of the embedded local cluster (default: this machine's)"
    )
    p.add_argument("--workers", type=_positive_int, help="rollout workers (default: the cluster's CPUs)")
    p.add_argument("--max-workers", type=_positive_int, help="upper bound when the pool grows with the cluster")
    p.add_argument(
        "--worker-timeout",
        type=_positive_seconds,
        metavar="S",
        help="a rollout call running longer than this means a hung worker: it is killed and replaced (default 120)",
    )
    p.add_argument(
        "--output",
        metavar="DIR|URI",
        help="results directory or store URI: s3://BUCKET/PREFIX, gs://..., file://... (default: "
        "runs/<time>-<problem>)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="roilqr", description="Reduced-Order ILQR for nonlinear PDEs, on a Ray worker pool.")
    parser.add_argument("--verbose", action="store_true", help="show library logs")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="solve a problem (locally, or on a cluster with --address)")
    add_run_options(run)
    run.add_argument("--resume", metavar="DIR|URI", help="continue the run whose checkpoint is in DIR (or a store URI)")

    submit = sub.add_parser("submit", help="submit a run to a remote cluster through the Ray Jobs API")
    add_run_options(submit)
    submit.add_argument("--wait", action="store_true", help="follow the job's logs and exit with its status")
    submit.add_argument(
        "--working-dir", help="runtime_env working_dir to upload (default: none; the package must be installed there)"
    )
    submit.add_argument("--pip", action="append", default=[], help="runtime_env pip requirement (repeatable)")
    submit.add_argument(
        "--send-credentials",
        action="store_true",
        help="put this shell's AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY/AWS_SESSION_TOKEN into the job's runtime_env "
        "env vars "
        "(readable by anyone with access to the cluster's Jobs API; default: the cluster uses its own credentials)",
    )

    for name, what in (("status", "status"), ("logs", "logs")):
        job = sub.add_parser(name, help=f"{what} of a submitted job")
        job.add_argument("job_id")
        job.add_argument("--address", help=DASHBOARD_HELP)
        if name == "logs":
            job.add_argument("--follow", action="store_true", help="stream until the job ends")

    fetch = sub.add_parser(
        "fetch", help="copy a finished run from a store URI (or a submitted job's --output) to a local directory"
    )
    fetch.add_argument(
        "source",
        metavar="URI|JOB",
        help="s3://BUCKET/PREFIX (any results location), or the id of a job submitted with --output URI",
    )
    fetch.add_argument("dest", metavar="DEST", help="local directory to copy into")
    fetch.add_argument(
        "--partial", action="store_true", help="copy a run that has no summary.json yet (unfinished or failed)"
    )
    fetch.add_argument("--address", help="dashboard address, to look up a JOB (default: $RAY_API_SERVER_ADDRESS)")

    plot = sub.add_parser("plot", help="(re)draw the plots of a results directory")
    plot.add_argument("dir", metavar="DIR|URI")

    evaluate = sub.add_parser("evaluate", help="closed-loop evaluation of a saved policy under process noise")
    evaluate.add_argument("dir", metavar="DIR|URI")
    evaluate.add_argument("--noise", type=float, default=0.01, help="std of the state noise added each step")
    evaluate.add_argument("--episodes", type=_positive_int, default=32)
    evaluate.add_argument("--workers", type=_positive_int)
    evaluate.add_argument("--backend", choices=BACKENDS, default="ray")
    evaluate.add_argument("--address")
    evaluate.add_argument("--num-cpus", type=_positive_int)
    evaluate.add_argument("--seed", type=_non_negative_int, default=0)

    sweep_cli.add_parser(sub, PROBLEM_HELP, _positive_int, _non_negative_int, default_output)
    control_cli.add_parser(sub, PROBLEM_HELP, _positive_int, _non_negative_int)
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


def cmd_run(args: argparse.Namespace) -> int:
    if args.resume:
        api.run(
            args.problem,
            resume=args.resume,
            set=parse_set(args.sets),
            backend=args.backend,
            address=args.address,
            workers=args.workers,
            max_workers=args.max_workers,
            num_cpus=args.num_cpus,
            output=args.output,
            progress=not args.quiet,
            worker_timeout=args.worker_timeout,
        )
        return 0
    if not args.problem:
        raise ConfigError(f"run needs a PROBLEM ({PROBLEM_HELP}) or --resume DIR")
    overrides = overrides_from_args(args)
    run_config = api.resolve_run(args.problem, set=overrides, backend=args.backend)
    api.run(
        args.problem,
        set=overrides,
        backend=args.backend,
        address=args.address,
        workers=args.workers,
        max_workers=args.max_workers,
        num_cpus=args.num_cpus,
        output=args.output or default_output(run_config.problem),
        progress=not args.quiet,
        worker_timeout=args.worker_timeout,
    )
    return 0


def cmd_remote(args: argparse.Namespace) -> int:
    from . import remote

    return remote.main(args)


def cmd_fetch(args: argparse.Namespace) -> int:
    from . import storage

    source = args.source
    if "://" not in source and not Path(source).exists():  # not a location: the id of a submitted job
        from . import remote

        source = remote.output_of(args, source)
    copied = storage.open_dir(source).copy_to(args.dest, partial=args.partial)
    print(f"{len(copied)} files from {storage.display_uri(source)} in {args.dest}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    artifacts.replot(args.dir)
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    result = api.evaluate(
        args.dir,
        noise=args.noise,
        episodes=args.episodes,
        seed=args.seed,
        backend=args.backend,
        address=args.address,
        workers=args.workers,
        num_cpus=args.num_cpus,
    )
    print(result.report())
    try:
        from . import plots  # noqa: F401
    except ImportError:
        print("  (matplotlib is not installed: no evaluation.png)")
    return 0


COMMANDS = {
    "run": cmd_run,
    "submit": cmd_remote,
    "status": cmd_remote,
    "logs": cmd_remote,
    "fetch": cmd_fetch,
    "plot": cmd_plot,
    "evaluate": cmd_evaluate,
    "sweep": sweep_cli.cmd_sweep,
    "control": control_cli.cmd_control,
}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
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


def entry() -> None:
    """The ``roilqr`` command (and ``python -m driver``): :func:`main`, then an exit without the teardown.

    Python's finalisation frees every module and object one by one, about 0.4 s
    more after a run that loaded Ray, numba, pyarrow and matplotlib than after a
    bare ``ray.init`` (measured here).  By the time main returns, everything
    the command writes is closed and the cluster is down, so after the exit
    handlers (Ray's, logging's) and a flush the process leaves at once; no
    thread of the command is left to join (the pools it starts are shut down).
    An exception main does not turn into an exit status ends the usual way.
    The process keeps the memory it frees for its next arrays (:mod:`roilqr_dist.allocator`).
    """
    allocator.keep_freed_memory()
    try:
        code = main()
    except SystemExit as exc:  # argparse: --help, a bad argument (it printed its message)
        if not isinstance(exc.code, int | None):
            raise
        code = exc.code or 0
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe, a full disk: the output is lost, so not a success
            code = code or 120  # what CPython's own exit returns when its final flush fails
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
