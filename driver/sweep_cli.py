"""`roilqr sweep`: many solves at once (see :mod:`driver.sweep`).

    roilqr sweep burgers --grid nu=0.01,0.02 --seeds 0-99 --set max_iter=20 --workers-per-run 2 --output DIR|URI
    roilqr sweep --resume DIR|URI

Bad grids and seeds are one line on stderr and exit 2, before anything is
written; a sweep whose solves all ran exits 0, one with failed solves 1.
"""

from __future__ import annotations

import argparse
import sys

from roilqr_dist.config import load_toml, parse_set


def add_parser(sub, problem_help: str, positive_int, non_negative_int, default_output) -> argparse.ArgumentParser:
    """The `sweep` sub-command; ``default_output(name)`` names the sweep directory when --output is not given."""
    p = sub.add_parser("sweep", help="many solves at once: a grid of fields times a list of seeds, on Ray")
    p.add_argument("problem", nargs="?", help=problem_help)
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="a swept field and its values (TOML, like --set); repeat for a product grid, e.g. --grid N=32,64",
    )
    p.add_argument("--seeds", metavar="LIST", help="seeds: inclusive ranges and lists, e.g. 0-99 or 0,3,7 (default 0)")
    p.add_argument(
        "--set", dest="sets", action="append", default=[], metavar="KEY=VALUE", help="a field every solve shares"
    )
    p.add_argument("--config", metavar="FILE.toml", help="TOML file of fields every solve shares")
    p.add_argument("--preset", choices=("default", "paper"))
    p.add_argument("--basis", choices=("pod", "identity"))
    p.add_argument(
        "--workers-per-run",
        type=non_negative_int,
        metavar="K",
        help="rollout workers of each solve's pool, one CPU each (default 1; 0: serial inside each solve's task)",
    )
    p.add_argument(
        "--max-concurrent",
        type=positive_int,
        metavar="N",
        help="at most this many solves at once (default: what the CPUs hold)",
    )
    p.add_argument(
        "--backend", choices=("ray", "serial"), default="ray", help="ray: one task per solve; serial: one by one here"
    )
    p.add_argument("--address", help="join an existing Ray cluster (auto or HOST:PORT); default: an embedded one")
    p.add_argument("--num-cpus", type=positive_int, help="CPUs of the embedded local cluster")
    p.add_argument(
        "--output", metavar="DIR|URI", help="sweep directory or store URI (default: runs/<time>-sweep-<problem>)"
    )
    p.add_argument("--resume", metavar="DIR|URI", help="finish the sweep in DIR: skip finished solves, resume others")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(default_output=default_output)
    return p


def cmd_sweep(args: argparse.Namespace) -> int:
    from roilqr_dist.errors import ConfigError

    from .sweep import sweep
    from .sweep_grid import parse_grid

    common = dict(
        workers_per_run=args.workers_per_run,
        max_concurrent=args.max_concurrent,
        backend=args.backend,
        address=args.address,
        num_cpus=args.num_cpus,
        progress=not args.quiet,
    )
    if args.resume:
        given = [f"--{n}" for n in ("grid", "seeds", "set", "config", "preset", "basis", "output") if _given(args, n)]
        if given:
            raise ConfigError(f"--resume: the sweep's solves are fixed by its sweep.json; drop {', '.join(given)}")
        result = sweep(args.problem, resume=args.resume, **common)
    else:
        if not args.problem:
            from roilqr_dist.problems import PROBLEMS

            raise ConfigError(f"sweep needs a PROBLEM ({', '.join(PROBLEMS)} or module:Class) or --resume DIR")
        base = load_toml(args.config) if args.config else {}
        base.update(parse_set(args.sets))
        grid = parse_grid(args.grid)
        result = sweep(
            args.problem,
            grid=grid,
            seeds=args.seeds,
            set=base,
            preset=args.preset,
            basis=args.basis,
            output=args.output or args.default_output(f"sweep-{args.problem}"),
            **common,
        )
    if result.failed:
        print(f"roilqr: {len(result.failed)} of {len(result.rows)} solves failed (see sweep.json)", file=sys.stderr)
        return 1
    return 0


def _given(args: argparse.Namespace, name: str) -> bool:
    value = getattr(args, {"set": "sets"}.get(name, name))
    return bool(value) if isinstance(value, list) else value is not None


__all__ = ["add_parser", "cmd_sweep"]
