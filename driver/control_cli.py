"""`roilqr control`: open loop, feedback and receding-horizon replanning on a plant (see :mod:`driver.control`).

    roilqr control MODEL|RUN_DIR --plant-set nu=0.06 --noise 0.02 --episodes 16 --output DIR|URI
    roilqr control --resume DIR|URI

Bad input is one line on stderr and exit 2 with nothing written; a plant that
raises or returns NaN, one line and exit 1 (the CLI's convention, driver.cli).
"""

from __future__ import annotations

import argparse

from roilqr_dist.config import parse_set
from roilqr_dist.errors import ConfigError

from .backends import BACKENDS


def add_parser(sub, problem_help: str, positive_int, non_negative_int) -> argparse.ArgumentParser:
    """The `control` sub-command."""
    p = sub.add_parser("control", help="close the loop on a plant that is not the model: open loop, feedback, MPC")
    p.add_argument("model", nargs="?", metavar="MODEL|RUN_DIR", help=f"{problem_help}, or a finished run's directory")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE", help="model fields")
    p.add_argument("--plant-set", dest="plant_sets", action="append", default=[], metavar="KEY=VALUE",
                   help="plant fields that differ from the model's, e.g. nu=0.06 (repeatable)")  # fmt: skip
    p.add_argument("--plant", metavar="pkg.mod:Class", help="another model as the plant")
    p.add_argument("--noise", type=float, default=0.0, help="std of the process noise added to the plant each step")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--replan-every", type=int, default=1, metavar="K", help="replan at t = K, 2K, ...")
    p.add_argument("--replan-iterations", type=int, default=3, metavar="M", help="most solver iterations a replan")
    p.add_argument("--estimate", action="append", default=[], metavar="FIELD",
                   help="re-fit this model field to the plant's steps before each replan (repeatable)")  # fmt: skip
    p.add_argument("--offset", action=argparse.BooleanOptionalAction, default=None,
                   help="add the model's estimated one-step error to every replan step (default: on, "
                   "off with --estimate); --no-offset replans the model alone")  # fmt: skip
    p.add_argument("--horizon", type=int, metavar="H", help="replan a window of H steps (terminal weight at its end)")
    p.add_argument("--steps", type=int, metavar="S", help="episode length with --horizon (default: the model's T)")
    p.add_argument("--modes", nargs="+", metavar="MODE", help="open_loop feedback mpc (default: all three)")
    p.add_argument("--seed", type=non_negative_int, help="the solver's seed (and the noise's), as for run")
    p.add_argument("--backend", choices=BACKENDS, default="ray")
    p.add_argument("--address")
    p.add_argument("--workers", type=positive_int)
    p.add_argument("--num-cpus", type=positive_int)
    p.add_argument("--output", metavar="DIR|URI", help="where control.json, control.parquet, control.png go")
    p.add_argument("--resume", metavar="DIR|URI", help="continue the control run in DIR from its last replan")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def cmd_control(args: argparse.Namespace) -> int:
    from .control import control

    options = {
        "noise": args.noise, "episodes": args.episodes, "replan_every": args.replan_every,
        "replan_iterations": args.replan_iterations, "estimate": tuple(args.estimate), "offset": args.offset,
        "horizon": args.horizon,
        "steps": args.steps,
        "backend": args.backend, "address": args.address, "workers": args.workers, "num_cpus": args.num_cpus,
    }  # fmt: skip
    if args.modes:
        options["modes"] = args.modes
    if args.resume:
        _refuse_changes_on_resume(args)
        control(resume=args.resume, progress=not args.quiet)
        return 0
    control(
        args.model, set=parse_set(args.sets), plant_set=parse_set(args.plant_sets), plant=args.plant,
        seed=args.seed, output=args.output, progress=not args.quiet, **options,
    )  # fmt: skip
    return 0


def _refuse_changes_on_resume(args: argparse.Namespace) -> None:
    """A resumed control run keeps its own settings (its bits depend on them): a changed option is one line."""
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"), "", int, int)  # this sub-command's own defaults
    defaults = vars(parser.parse_args(["control", "--resume", args.resume]))
    changed = [k for k, v in vars(args).items() if k in defaults and k not in ("resume", "quiet") and v != defaults[k]]
    if args.model is not None or changed:
        flags = {"sets": "--set", "plant_sets": "--plant-set"}  # the two options whose dest is not the flag
        name = "MODEL" if args.model is not None else flags.get(changed[0], "--" + changed[0].replace("_", "-"))
        raise ConfigError(
            f"resume: {args.resume} continues with the settings it was started with; {name} cannot be given "
            "with --resume"
        )
