"""Sweeps on a 4-node ``ray.cluster_utils.Cluster``: concurrency, bits, a killed solve driver, an S3 output.

The cluster needs a Ray of its own, so the scenario runs in a subprocess (this
file run as a script, as in test_pool_cluster.py): 4 nodes of 2 CPUs (8 CPUs
on this 2-core machine), 8 burgers solves of 2 workers each, so 4 pools fit at
once.  When solve VICTIM's first checkpoint appears, the process running its
driver task (found by its title, ``ray::sweep:NAME``) gets a real SIGKILL; Ray
starts the task again and it resumes from that checkpoint.  Then a 2-solve
sweep writes to the moto S3 server.  The tests compare every solve with the
same solve run alone (serial backend, in this process) bit for bit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.ray, pytest.mark.slow]

FIELDS = {"n_nodes": 20, "T": 8, "max_iter": 4}
GRID = {"nu": [0.01, 0.02]}
SEEDS = "0-3"
VICTIM = 5  # a solve of the second wave: it starts when one of the first four finishes
S3_GRID = {"nu": [0.03]}
S3_SEEDS = "0-1"


@pytest.fixture(scope="module")
def scenario(tmp_path_factory, s3_server):
    out = tmp_path_factory.mktemp("sweep-cluster")
    env = dict(
        os.environ,
        RAY_USAGE_STATS_ENABLED="0",
        PYTHONPATH=os.pathsep.join(filter(None, [os.getcwd(), os.environ.get("PYTHONPATH")])),
        AWS_ENDPOINT_URL=s3_server.endpoint,
        AWS_ACCESS_KEY_ID=s3_server.access_key,
        AWS_SECRET_ACCESS_KEY=s3_server.secret_key,
        AWS_REGION="us-east-1",
        AWS_EC2_METADATA_DISABLED="true",
        AWS_CONFIG_FILE=os.devnull,
        AWS_SHARED_CREDENTIALS_FILE=os.devnull,
    )
    env.pop("RAY_ADDRESS", None)
    s3_uri = f"s3://{s3_server.bucket}/sweep-{os.getpid()}"
    with tempfile.TemporaryDirectory(prefix="rqs-", dir="/tmp") as temp_dir:  # short: unix socket paths
        env["RAY_TMPDIR"] = temp_dir
        proc = subprocess.run(
            [sys.executable, __file__, str(out), s3_uri], env=env, capture_output=True, text=True, timeout=540
        )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert proc.returncode == 0 and lines, (
        f"cluster script failed (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    )
    return {**json.loads(lines[-1]), "dir": out, "s3_uri": s3_uri, "stdout": proc.stdout}


def solo(nu: float, seed: int):
    from driver.api import run

    return run("burgers", set={**FIELDS, "nu": nu}, seed=seed, backend="serial", progress=False)


def test_every_solve_equals_its_solo_run_bit_for_bit(scenario):
    from driver.api import load

    rows = scenario["rows"]
    assert len(rows) == 8 and not scenario["failed"]
    for i, row in enumerate(rows):
        ref, got = solo(row["nu"], row["seed"]), load(row["output"])
        assert row["final_cost_hex"] == float.hex(ref.final_cost), row
        assert np.array_equal(got.controls, ref.controls) and np.array_equal(got.states, ref.states)
        assert [r.cost for r in got.records] == [r.cost for r in ref.records]
        assert (row["iterations"], row["stop_reason"], row["success"]) == (
            ref.iterations,
            ref.stop_reason,
            ref.success,
        )
        # A resumed run simulates its checkpointed nominal once more (one forward pass of T steps) and counts it.
        again = FIELDS["T"] if i == VICTIM else 0
        assert row["simulations"] == sum(ref.simulations.values()) + again


def test_at_least_four_solves_ran_at_once(scenario):
    spans = [(r["started_at"], r["finished_at"]) for r in scenario["rows"]]
    events = sorted([(s, 1) for s, _ in spans] + [(f, -1) for _, f in spans])
    running = peak = 0
    for _, step in events:  # a finish at the same instant as a start counts first (-1 < 1)
        running += step
        peak = max(peak, running)
    assert peak >= 4, spans
    assert scenario["cluster_cpus"] == 8 and scenario["nodes_alive"] == 4


def test_a_killed_solve_driver_resumes_from_its_checkpoint(scenario):
    kill = scenario["kill"]
    assert kill["killed_pid"] is not None, kill  # a real process, found by its title, got SIGKILL
    assert kill["checkpoint_iteration"] >= 0 and kill["summary_at_kill"] is False
    victim = scenario["rows"][VICTIM]
    assert victim["resumed_in_summary"] is True  # run() continued the checkpoint, not a fresh start
    others = [r for i, r in enumerate(scenario["rows"]) if i != VICTIM]
    assert not any(r["resumed_in_summary"] for r in others)
    # One progress line per finished solve, with the count and an ETA.
    lines = [line for line in scenario["stdout"].splitlines() if " sweep " in line and "ETA" in line]
    assert len(lines) >= 8 and any(" sweep 8/8 " in line for line in lines)


def test_the_sweep_table_and_plots_are_written(scenario):
    import pyarrow.parquet as pq

    table = pq.read_table(scenario["dir"] / "sweep.parquet")
    assert table.column_names == [
        "nu",
        "seed",
        "final_cost",
        "success",
        "stop_reason",
        "iterations",
        "simulations",
        "started_at",
        "finished_at",
        "wall_s",
        "output",
    ]
    assert table.column("seed").to_pylist() == [0, 1, 2, 3, 0, 1, 2, 3]
    assert [float.hex(c) for c in table.column("final_cost").to_pylist()] == [
        r["final_cost_hex"] for r in scenario["rows"]
    ]
    info = json.loads((scenario["dir"] / "sweep.json").read_text())
    assert info["solves"] == 8 and info["complete"] and info["workers_per_run"] == 2
    for name in ("sweep_convergence.png", "sweep_costs.png"):
        assert (scenario["dir"] / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_sweep_to_s3_writes_every_solve_and_the_table_there(scenario, s3_env):
    from driver.api import load
    from driver.storage import open_dir

    store = open_dir(scenario["s3_uri"])
    assert {"sweep.json", "sweep.parquet", "sweep_convergence.png", "sweep_costs.png"} <= set(store.list())
    for row in scenario["s3_rows"]:
        assert row["output"].startswith(scenario["s3_uri"] + "/")
        got, ref = load(row["output"]), solo(S3_GRID["nu"][0], row["seed"])
        assert float.hex(got.final_cost) == float.hex(ref.final_cost)
        assert np.array_equal(got.controls, ref.controls)


# ---------------------------------------------------------------------- the subprocess


def _title_pid(title: str) -> int | None:
    """The process whose title (what Ray sets while a task runs) is ``title``."""
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
            except OSError:
                continue
            if cmdline.split(b"\0")[0].decode(errors="replace").strip() == title:
                return int(entry)
    return None


def _killer(victim_dir: Path, title: str, out: dict) -> None:
    """SIGKILL the victim's driver once its first checkpoint is there (not after a sleep: after that event)."""
    from driver.formats import CHECKPOINT_FILE, SUMMARY_FILE

    deadline = time.monotonic() + 400
    try:
        while time.monotonic() < deadline:
            if (victim_dir / CHECKPOINT_FILE).exists():
                pid = _title_pid(title)
                if pid is not None:
                    manifest = json.loads((victim_dir / CHECKPOINT_FILE).read_text())  # written whole (renamed in)
                    out["checkpoint_iteration"] = manifest["state"]["iteration"]
                    out["summary_at_kill"] = (victim_dir / SUMMARY_FILE).exists()
                    os.kill(pid, signal.SIGKILL)
                    out["killed_pid"] = pid
                    return
            time.sleep(0.02)
    except Exception as exc:  # a watcher that dies says why in the test's failure, not silently
        out["watcher_error"] = repr(exc)


def _main(out_dir: Path, s3_uri: str) -> None:
    import ray
    from ray.cluster_utils import Cluster

    from driver.sweep import sweep
    from driver.sweep_grid import SweepSpec

    node_args = {"num_cpus": 2, "object_store_memory": 80 * 1024 * 1024}
    cluster = Cluster(
        initialize_head=True,
        connect=True,
        head_node_args={**node_args, "include_dashboard": False},
        enable_token_auth=False,  # a private throwaway cluster in this process
    )
    try:
        for _ in range(3):
            cluster.add_node(**node_args)
        cluster.wait_for_nodes()
        names = [s.name for s in SweepSpec.build("burgers", GRID, SEEDS, FIELDS, 2).solves()]
        kill = {"killed_pid": None}
        watcher = threading.Thread(
            target=_killer, args=(out_dir / names[VICTIM], f"ray::sweep:{names[VICTIM]}", kill), daemon=True
        )
        watcher.start()
        result = sweep("burgers", grid=GRID, seeds=SEEDS, set=FIELDS, workers_per_run=2, output=out_dir)
        watcher.join(timeout=1)
        rows = []
        for r in result.rows:
            summary = json.loads((Path(r["output"]) / "summary.json").read_text())
            rows.append(
                {
                    "nu": r["point"]["nu"],
                    "seed": r["seed"],
                    "output": r["output"],
                    "final_cost_hex": float.hex(r["final_cost"]),
                    "iterations": r["iterations"],
                    "stop_reason": r["stop_reason"],
                    "success": r["success"],
                    "simulations": r["simulations"],
                    "started_at": r["started_at"],
                    "finished_at": r["finished_at"],
                    "resumed_in_summary": summary["run"]["resumed"],
                }
            )
        nodes_alive = sum(n["Alive"] for n in ray.nodes())
        s3 = sweep("burgers", grid=S3_GRID, seeds=S3_SEEDS, set=FIELDS, workers_per_run=1, output=s3_uri)
        out = {
            "rows": rows,
            "failed": result.failed,
            "cluster_cpus": result.cluster_cpus,
            "kill": kill,
            "nodes_alive": nodes_alive,
            "s3_rows": [{"seed": r["seed"], "output": r["output"]} for r in s3.rows],
            "s3_failed": s3.failed,
        }
    finally:
        ray.shutdown()
        cluster.shutdown()
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    _main(Path(sys.argv[1]), sys.argv[2])
