"""What writing the results to an object store costs against local disk, for one allen_cahn run.

Runs ``roilqr run allen_cahn --backend serial`` (the same seed, so the same
iterations and the same files) alternately with ``--output`` a local directory
and ``--output s3://BUCKET/PREFIX``, in this one process, and reports for each

* the wall time of the whole command (best and median of --repeats);
* the seconds spent inside the storage layer's writes (every checkpoint,
  summary.json, the Parquet files, policy.npz and the plots), their count and
  bytes: the part the store can change;

and the overhead = S3 - local of both.  Without --uri it starts moto's S3
server on loopback (``moto[server]``, the test extra), so the figure is the
client's protocol cost (HTTP, signing, one object per file), not a network's
latency; with ``--uri s3://...`` it measures your store (credentials from the
standard chain).

    python benchmarks/store_overhead.py                    # allen_cahn N = 50 (default size), 3 repeats
    python benchmarks/store_overhead.py --quick            # N = 20, into benchmarks/results/quick/
    python benchmarks/store_overhead.py --uri s3://my-bucket/bench --repeats 5
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import _common as c
from driver import storage
from driver.cli import main as roilqr


class WriteMeter:
    """Seconds, calls and bytes of RunStore.write_bytes, by whether the store is local."""

    def __init__(self) -> None:
        self.totals: dict[bool, list[float]] = {}
        original = storage.RunStore.write_bytes

        def timed(store, name, data):
            started = time.perf_counter()
            try:
                return original(store, name, data)
            finally:
                t = self.totals.setdefault(store.local_path is not None, [0.0, 0, 0])
                t[0] += time.perf_counter() - started
                t[1] += 1
                t[2] += len(data)

        storage.RunStore.write_bytes = timed

    def take(self, local: bool) -> dict[str, float]:
        seconds, calls, size = self.totals.pop(local, [0.0, 0, 0])
        return {"write_seconds": seconds, "writes": calls, "bytes": size}


def start_moto() -> tuple[subprocess.Popen, str]:
    exe = Path(sys.executable).with_name("moto_server")
    if not exe.exists():
        sys.exit(f"store_overhead: no {exe}; pip install 'moto[server]' or pass --uri s3://BUCKET/PREFIX")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [str(exe), "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 30
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                sys.exit("store_overhead: moto_server did not start")
            time.sleep(0.1)
    endpoint = f"http://127.0.0.1:{port}"
    os.environ.update(
        AWS_ENDPOINT_URL=endpoint,
        AWS_ACCESS_KEY_ID="bench",
        AWS_SECRET_ACCESS_KEY="bench",
        AWS_REGION="us-east-1",
        AWS_EC2_METADATA_DISABLED="true",
    )
    import pyarrow.fs as pafs

    pafs.S3FileSystem(
        endpoint_override=f"127.0.0.1:{port}", scheme="http", region="us-east-1", allow_bucket_creation=True
    ).create_dir("roilqr-bench")
    return proc, "s3://roilqr-bench/runs"


def one_run(target: str, sets: list[str], meter: WriteMeter, local: bool) -> dict[str, Any]:
    argv = ["run", "allen_cahn", "--backend", "serial", "--quiet", "--output", target]
    for pair in sets:
        argv += ["--set", pair]
    started = time.perf_counter()
    code = roilqr(argv)
    wall = time.perf_counter() - started
    if code != 0:
        sys.exit(f"store_overhead: roilqr run --output {storage.display_uri(target)} exited {code}")
    files = storage.open_dir(target).list()
    return {"wall_seconds": wall, "files": len(files), **meter.take(local)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--uri", help="s3://BUCKET/PREFIX of a real store (default: moto's server on loopback)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--quick", action="store_true", help="N = 20, 2 repeats; results into benchmarks/results/quick/"
    )
    parser.add_argument("--smoke", action="store_true", help="N = 10, T = 3, 1 repeat (for the smoke test)")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    sets = ["seed=0"]
    if args.smoke:
        sets += ["N=10", "T=3", "max_iter=2"]
        args.repeats = 1
    elif args.quick:
        sets += ["N=20"]
        args.repeats = min(args.repeats, 2)
    if (args.quick or args.smoke) and args.out == c.DEFAULT_OUT:
        args.out = c.DEFAULT_OUT / "quick"  # never overwrite the committed full results
    info = c.machine()
    server, base = (None, args.uri.rstrip("/")) if args.uri else start_moto()
    meter = WriteMeter()
    scratch = Path(tempfile.mkdtemp(prefix="rq-store-bench-"))
    rows: dict[str, list[dict[str, Any]]] = {"local": [], "s3": []}
    try:
        roilqr(
            [
                "run",
                "allen_cahn",
                "--backend",
                "serial",
                "--quiet",
                "--output",
                str(scratch / "warm"),
                "--set",
                "max_iter=1",
                *[x for s in sets for x in ("--set", s)],
            ]
        )
        meter.totals.clear()  # the warm-up imports and compiles; it is not measured
        for i in range(args.repeats):
            rows["local"].append(one_run(str(scratch / f"local-{i}"), sets, meter, local=True))
            rows["s3"].append(one_run(f"{base}/{uuid.uuid4().hex[:8]}-{i}", sets, meter, local=False))
            print(
                f"repeat {i + 1}: local {rows['local'][-1]['wall_seconds']:.2f} s, s3 "
                f"{rows['s3'][-1]['wall_seconds']:.2f} s",
                flush=True,
            )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        if server is not None:
            os.kill(server.pid, signal.SIGTERM)
            server.wait(timeout=10)

    def stats(key: str, where: str) -> dict[str, float]:
        values = [r[key] for r in rows[where]]
        return {"best": min(values), "median": statistics.median(values)}

    summary = {
        w: {k: stats(k, w) for k in ("wall_seconds", "write_seconds")}
        | {"writes": rows[w][0]["writes"], "bytes": rows[w][0]["bytes"], "files": rows[w][0]["files"]}
        for w in rows
    }
    overhead = {
        "wall_seconds": summary["s3"]["wall_seconds"]["median"] - summary["local"]["wall_seconds"]["median"],
        "wall_ratio": summary["s3"]["wall_seconds"]["median"] / summary["local"]["wall_seconds"]["median"],
        "write_seconds": summary["s3"]["write_seconds"]["median"] - summary["local"]["write_seconds"]["median"],
        "write_ms_per_object_s3": 1e3 * summary["s3"]["write_seconds"]["median"] / max(summary["s3"]["writes"], 1),
        "write_ms_per_file_local": 1e3
        * summary["local"]["write_seconds"]["median"]
        / max(summary["local"]["writes"], 1),
    }
    store_kind = "moto_server on loopback" if server is not None else storage.display_uri(base)
    settings = {
        "problem": "allen_cahn",
        "sets": sets,
        "repeats": args.repeats,
        "store": store_kind,
        "backend": "serial",
    }
    data = {"settings": settings, "machine": info, "runs": rows, "summary": summary, "overhead": overhead}
    s, o = summary, overhead
    md = "\n".join(
        [
            "# Results to an object store vs local disk (allen_cahn)",
            "",
            f"`roilqr run allen_cahn --backend serial --set {' --set '.join(sets)}`, {args.repeats} alternating "
            f"repeats, store: {store_kind}.",
            "",
            c.table(
                [
                    "output",
                    "run wall (median)",
                    "run wall (best)",
                    "time in writes (median)",
                    "writes",
                    "MB written",
                    "files",
                ],
                [
                    [
                        w,
                        c.fmt_seconds(s[w]["wall_seconds"]["median"]),
                        c.fmt_seconds(s[w]["wall_seconds"]["best"]),
                        c.fmt_seconds(s[w]["write_seconds"]["median"]),
                        s[w]["writes"],
                        f"{s[w]['bytes'] / 1e6:.2f}",
                        s[w]["files"],
                    ]
                    for w in ("local", "s3")
                ],
            ),
            "",
            (
                f"Overhead of the store: {o['wall_seconds']:+.2f} s on the run ({100 * (o['wall_ratio'] - 1):+.1f} %), "
                f"{o['write_seconds']:+.3f} s inside the writes ({o['write_ms_per_object_s3']:.1f} ms per object vs "
                f"{o['write_ms_per_file_local']:.1f} ms per local file)."
            ),
            "",
            c.machine_line(info),
        ]
    )
    json_path, md_path = c.write_results(args.out, "store_overhead", data, md)
    print(md)
    print(f"wrote {json_path} and {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
