"""What writing the per-iteration checkpoint costs against the solver's own time, at 262 144 states.

One serial solve per problem (``allen_cahn`` N = 512 and ``allen_cahn`` dim = 3,
N = 64, the seed fixed).  After every iteration, on the very state the run
checkpoints, four writers save it one after the other, each timed:

* **npz, local** / **npz, s3**: :class:`driver.checkpoint.Writer`, one per run
  and location, as ``roilqr run`` uses it (arrays in ``.npz`` files, each array
  object written once, the JSON manifest last, stale array files deleted);
* **json, local** / **json, s3**: the all-JSON ``roilqr-checkpoint/1`` codec
  (a copy of it below), one JSON file rewritten every iteration.  Its size is set
  by the remembered trajectories, and at 262 144 states one save takes tens of
  seconds, so it is written at the first iteration of each memory size (0, 1,
  2 trajectories) and each later save of that size is counted at that time.

The s3 writers go to moto's S3 server on loopback (the client's protocol cost,
not a network's latency).  The solver time is the solve's wall time minus the
time spent in these writes; each writer's share is its total over that.  The
resumed state loaded from the last npz checkpoint is checked equal to the live
one, bit for bit.

    python benchmarks/checkpoint_cost.py             # N = 512 and 64³ (minutes on 2 loaded cores)
    python benchmarks/checkpoint_cost.py --quick     # N = 64 and 16³, into benchmarks/results/quick/
    python benchmarks/checkpoint_cost.py --smoke --out /tmp/x
"""

from __future__ import annotations

import argparse
import json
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
import readme_tables
from store_overhead import start_moto

import _common as c
from driver import checkpoint, storage
from roilqr_dist.backend import SerialBackend
from roilqr_dist.config import resolve
from roilqr_dist.solver import LoopState, solve

FULL = [("allen_cahn", {"N": 512}), ("allen_cahn", {"dim": 3, "N": 64})]
QUICK = [("allen_cahn", {"N": 64}), ("allen_cahn", {"dim": 3, "N": 16})]
SMOKE = [("allen_cahn", {"N": 16, "max_iter": 2}), ("allen_cahn", {"dim": 3, "N": 8, "max_iter": 2})]
WRITERS = ("npz, local", "npz, s3", "json, local", "json, s3")


def json_save(store: storage.RunStore, run_config, state: LoopState) -> int:
    """The roilqr-checkpoint/1 writer: every field, arrays as JSON lists, one file per iteration; returns its bytes."""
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
    text = json.dumps(payload, indent=1)
    store.write_text("checkpoint.json", text)
    return len(text)


class Meter:
    """One location and codec: seconds each save kept the solver waiting, seconds of writing, bytes per save."""

    def __init__(self, store: storage.RunStore, run_config, npz: bool) -> None:
        self.samples: dict[int, tuple[float, int]] = {}  # JSON: memory size -> (seconds, bytes) of its first save
        self.measured: list[bool] = []  # JSON: whether this save was written (else: the sample of its memory size)
        self.blocked: list[float] = []
        self.writing: list[float] = []
        self.bytes: list[int] = []
        self.writer = checkpoint.Writer(store, run_config) if npz else None
        self.store, self.run_config = store, run_config
        if self.writer is not None:  # time the background part too
            write = self.writer._write

            def timed(*args) -> None:
                started = time.perf_counter()
                write(*args)
                self.writing.append(time.perf_counter() - started)

            self.writer._write = timed

    def __call__(self, state: LoopState, memory: int) -> None:
        started = time.perf_counter()
        if self.writer is None:
            if memory not in self.samples:  # the JSON save's size is set by the remembered trajectories
                size = json_save(self.store, self.run_config, state)
                self.samples[memory] = (time.perf_counter() - started, size)
                self.measured.append(True)
            else:
                self.measured.append(False)
            seconds, size = self.samples[memory]
            self.blocked.append(seconds)
            self.writing.append(seconds)
            self.bytes.append(size)
            return
        self.writer.save(state)  # waits for the previous save's background write, if it is still going
        self.blocked.append(time.perf_counter() - started)

    def close(self) -> None:
        """Wait for the last background write (the solver's caller waits for it too) and count the bytes."""
        if self.writer is not None:
            started = time.perf_counter()
            self.writer.close()
            self.blocked.append(time.perf_counter() - started)
            self.bytes = [self.writer.bytes_written // max(len(self.writing), 1)] * len(self.writing)


def one_problem(name: str, sets: dict[str, Any], scratch: Path, base: str) -> dict[str, Any]:
    run_config = resolve(name, {"seed": 0, **sets})
    problem = run_config.build_problem()
    tag = uuid.uuid4().hex[:8]
    uris = {"local": str(scratch / tag), "s3": f"{base}/{tag}"}
    meters = {}
    for where, uri in uris.items():
        meters[f"npz, {where}"] = Meter(storage.open_dir(uri, create=True), run_config, npz=True)
        meters[f"json, {where}"] = Meter(storage.open_dir(f"{uri}-json", create=True), run_config, npz=False)
    in_writes = [0.0]

    def on_iteration(record, state: LoopState) -> None:
        started = time.perf_counter()
        memory = len(state.basis_state.memory)
        for key in WRITERS:
            meters[key](state, memory)
        in_writes[0] += time.perf_counter() - started
        times = ", ".join(f"{k} {meters[k].blocked[-1]:.3f} s" for k in WRITERS)
        print(f"  {name} {sets} iteration {state.iteration}: {times}", flush=True)

    with SerialBackend(problem) as backend:
        result = solve(problem, run_config.solver, backend, on_iteration=on_iteration)
    solver_seconds = result.seconds - in_writes[0]  # the solve's wall time less the writers' (in on_iteration)
    for meter in meters.values():
        meter.close()
    _, loaded = checkpoint.load(uris["s3"])
    exact = bool(np.array_equal(loaded.controls, result.controls)) and loaded.iteration == result.iterations
    rows = {
        key: {
            "seconds_blocked": float(sum(m.blocked)),
            "seconds_writing": float(sum(m.writing)),
            "blocked_per_save": m.blocked,
            "writing_per_save": m.writing,
            "bytes_per_save": m.bytes,
            "measured_per_save": m.measured or [True] * len(m.blocked),
            "share_of_solver": float(sum(m.blocked)) / solver_seconds,
            "writing_share_of_solver": float(sum(m.writing)) / solver_seconds,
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
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, 2 iterations (for the smoke test)")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    cases = SMOKE if args.smoke else QUICK if args.quick else FULL
    info = c.machine()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so that the moto server below is stopped too
    server, base = start_moto()
    scratch = Path(tempfile.mkdtemp(prefix="rq-ckpt-bench-"))
    try:
        runs = [one_problem(name, sets, scratch, base) for name, sets in cases]
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        os.kill(server.pid, signal.SIGTERM)
        server.wait(timeout=10)
    data = {"settings": {"cases": cases, "store": "moto_server on loopback"}, "machine": info, "runs": runs}
    info["load_average_at_end"] = c.load_average()
    command = "python benchmarks/checkpoint_cost.py" + (" --quick" if args.quick else " --smoke" if args.smoke else "")
    md = "\n".join(
        [
            "# Checkpoint writing against solver time",
            "",
            f"`{command}`: one serial solve per problem (seed 0); after each iteration the same state is saved by "
            "the npz writer `roilqr run` uses (`driver.checkpoint.Writer`) and by a copy of the all-JSON "
            "`roilqr-checkpoint/1` codec, to local disk and to moto's S3 server on loopback. Waited = the seconds "
            "the solver was held up by the writer (npz: encoding, plus any wait for the previous background write "
            "and for the last one at the end; JSON: the whole write, measured once per memory size and counted at "
            "that time for its later saves); share = that over the solver time (the "
            "solve's wall time less all four writers). npz writing = the background thread's own seconds. MB per "
            "save: bytes written per iteration (npz: array file and manifest).",
            "",
            readme_tables.checkpoint_cost(data),
            "",
            "Loop state loaded back from the last npz checkpoint equal to the live one (controls, iteration): "
            + ", ".join(str(r["resumed_state_exact"]) for r in runs)
            + ".",
            "",
            c.machine_line(info),
        ]
    )
    json_path, md_path = c.write_results(args.out, "checkpoint_cost", data, md, quick=args.quick or args.smoke)
    print(md)
    print(f"wrote {json_path} and {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
