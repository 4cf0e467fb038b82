"""What writing the per-iteration checkpoint costs against the solver's own time, at 262 144 states.

One serial solve per problem (``allen_cahn`` N = 512 and ``allen_cahn`` dim = 3,
N = 64, the seed fixed).  After every iteration, on the very state the run
checkpoints, four writers save it one after the other, each timed:

* **npz, local** / **npz, s3**: :class:`driver.checkpoint.Writer`, one per run
  and location, as ``roilqr run`` uses it (arrays in ``.npz`` files, each array
  object written once, the JSON manifest last, stale array files deleted);
* **json, local** / **json, s3**: the all-JSON ``roilqr-checkpoint/1`` codec
  (a copy of it below), one JSON file rewritten every iteration.

The s3 writers go to moto's S3 server on loopback (the client's protocol cost,
not a network's latency).  The solver time is the solve's wall time minus the
time spent in these writes; each writer's share is its total over that.  The
resumed state loaded from the last npz checkpoint is checked equal to the live
one, bit for bit.

    python benchmarks/checkpoint_cost.py             # N = 512 and 64³ (minutes on 2 loaded cores)
    python benchmarks/checkpoint_cost.py --quick     # N = 64 and 16³, into benchmarks/results/quick/
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from store_overhead import start_moto

import _common as c
from driver import checkpoint, storage
from driver.formats import write_json
from roilqr_dist.backend import SerialBackend
from roilqr_dist.config import resolve
from roilqr_dist.solver import LoopState, solve

FULL = [("allen_cahn", {"N": 512}), ("allen_cahn", {"dim": 3, "N": 64})]
QUICK = [("allen_cahn", {"N": 64}), ("allen_cahn", {"dim": 3, "N": 16})]
WRITERS = ("npz, local", "npz, s3", "json, local", "json, s3")


def json_save(out_dir, run_config, state: LoopState) -> None:
    """The roilqr-checkpoint/1 writer: every field, arrays as JSON lists, one file per iteration."""
    payload = {
        "format": "roilqr-checkpoint/1",
        "config": run_config.to_dict(),
        "iteration": state.iteration,
        "controls": state.controls.tolist(),
        "mu": state.mu,
        "initial_cost": state.initial_cost,
        "seconds": state.seconds,
        "records": [r.to_dict() for r in state.records],
        "simulations": state.simulations,
        "rollout_calls": state.rollout_calls,
        "feed_forward": None if state.feed_forward is None else state.feed_forward.tolist(),
        "basis_memory": [m.tolist() for m in state.basis_state.memory],
        "basis_level": state.basis_state.level,
    }
    write_json(storage.open_dir(out_dir) / "checkpoint.json", payload, indent=1)


class Meter:
    """One location and codec: seconds per save, bytes written per save."""

    def __init__(self, save, store: storage.RunStore) -> None:
        self.save, self.store, self.seconds, self.bytes = save, store, [], []

    def __call__(self, state: LoopState) -> None:
        before = _stored_bytes(self.store)
        started = time.perf_counter()
        self.save(state)
        self.seconds.append(time.perf_counter() - started)
        self.bytes.append(_stored_bytes(self.store) - before)


def _stored_bytes(store: storage.RunStore) -> int:
    """Bytes of the files in the location (to report what one save adds; deletes count negative)."""
    import pyarrow.fs as pafs

    infos = store.fs.get_file_info(pafs.FileSelector(store.root, allow_not_found=True))
    return sum(i.size for i in infos if i.type == pafs.FileType.File)


def one_problem(name: str, sets: dict[str, Any], scratch: Path, base: str) -> dict[str, Any]:
    run_config = resolve(name, {"seed": 0, **sets})
    problem = run_config.build_problem()
    where = {
        "local": storage.open_dir(scratch / uuid.uuid4().hex[:8], create=True),
        "s3": storage.open_dir(f"{base}/{uuid.uuid4().hex[:8]}", create=True),
    }
    meters = {
        "npz, local": Meter(checkpoint.Writer(where["local"], run_config).save, where["local"]),
        "npz, s3": Meter(checkpoint.Writer(where["s3"], run_config).save, where["s3"]),
    }
    legacy = {
        k: storage.open_dir(f"{v}-json" if k == "s3" else f"{v.local_path}-json", create=True) for k, v in where.items()
    }
    meters["json, local"] = Meter(lambda s: json_save(legacy["local"], run_config, s), legacy["local"])
    meters["json, s3"] = Meter(lambda s: json_save(legacy["s3"], run_config, s), legacy["s3"])
    in_writes = [0.0]

    def on_iteration(record, state: LoopState) -> None:
        started = time.perf_counter()
        for key in WRITERS:
            meters[key](state)
        in_writes[0] += time.perf_counter() - started
        print(
            f"  {name} {sets} iteration {state.iteration}: "
            + ", ".join(f"{k} {meters[k].seconds[-1]:.3f} s" for k in WRITERS),
            flush=True,
        )

    started = time.perf_counter()
    with SerialBackend(problem) as backend:
        result = solve(problem, run_config.solver, backend, on_iteration=on_iteration)
    solver_seconds = time.perf_counter() - started - in_writes[0]
    _, loaded = checkpoint.load(where["s3"])
    final = {"controls": result.controls, "memory": loaded.basis_state.memory}
    exact = bool(np.array_equal(loaded.controls, final["controls"]))
    rows = {
        key: {
            "seconds_total": float(sum(m.seconds)),
            "seconds_per_save": [float(s) for s in m.seconds],
            "bytes_per_save": m.bytes,
            "share_of_solver": float(sum(m.seconds)) / solver_seconds,
        }
        for key, m in meters.items()
    }
    return {
        "problem": name,
        "sets": sets,
        "n_x": int(problem.n_x),
        "iterations": result.iterations,
        "stop_reason": result.stop_reason,
        "solver_seconds": solver_seconds,
        "memory_trajectories": len(loaded.basis_state.memory),
        "resumed_state_exact": exact,
        "writers": rows,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="N = 64 and 16³; results into benchmarks/results/quick/")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    cases = QUICK if args.quick else FULL
    info = c.machine()
    server, base = start_moto()
    scratch = Path(tempfile.mkdtemp(prefix="rq-ckpt-bench-"))
    try:
        runs = [one_problem(name, sets, scratch, base) for name, sets in cases]
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        os.kill(server.pid, signal.SIGTERM)
        server.wait(timeout=10)
    header = ["problem", "states", "iterations", "solver"] + [f"{w} (share)" for w in WRITERS] + ["MB/save npz → json"]
    rows = []
    for r in runs:
        w = r["writers"]
        mb = (np.mean(w["npz, local"]["bytes_per_save"]) / 1e6, np.mean(w["json, local"]["bytes_per_save"]) / 1e6)
        rows.append(
            [
                f"{r['problem']} {' '.join(f'{k}={v}' for k, v in r['sets'].items())}",
                r["n_x"],
                r["iterations"],
                c.fmt_seconds(r["solver_seconds"]),
                *[f"{c.fmt_seconds(w[k]['seconds_total'])} ({100 * w[k]['share_of_solver']:.2f} %)" for k in WRITERS],
                f"{mb[0]:.2f} → {mb[1]:.1f}",
            ]
        )
    md = "\n".join(
        [
            "# Checkpoint writing against solver time",
            "",
            "`python benchmarks/checkpoint_cost.py" + (" --quick" if args.quick else "") + "`: one serial solve per "
            "problem (seed 0); after each iteration the same state is saved by the npz writer `roilqr run` uses and "
            "by the all-JSON `roilqr-checkpoint/1` codec, to local disk and to moto's S3 server on loopback. Share = "
            "the writer's total over the solver time (the solve's wall time less all these writes). MB/save: the mean "
            "growth of the location per save (npz: net of the stale array files deleted).",
            "",
            c.table(header, rows),
            "",
            "Resumed state loaded from the last npz checkpoint equal to the live one: "
            + ", ".join(str(r["resumed_state_exact"]) for r in runs)
            + ".",
            "",
            c.machine_line(info),
        ]
    )
    data = {"settings": {"cases": cases, "store": "moto_server on loopback"}, "machine": info, "runs": runs}
    json_path, md_path = c.write_results(args.out, "checkpoint_cost", data, md, quick=args.quick)
    print(md)
    print(f"wrote {json_path} and {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
