"""The rollouts' row-wise kernels against the numpy they replaced, and against BLAS, side by side in one run.

For each size (states n, modes p, a batch of B rows, as a perturbation or
line-search call sees them) and each operation -- the projection Phi^T x, the
lift Phi alpha, the squared distance |x - g|^2 -- three implementations are
timed, interleaved (``_common.best_times``): ``roilqr_dist.rowwise`` (the one
the solver runs), ``np.einsum`` (the previous implementation) and BLAS
(``x @ Phi``, multi-threaded; fastest, but its bits follow its thread count
and blocking, so the solver cannot use it).  The table gives the best time of
each and the ratios einsum / rowwise and rowwise / BLAS, and says for each
implementation whether a lone row equals the same row inside the batch bit
for bit (the property "same bits for any number of workers" needs).

    python benchmarks/rowwise.py            # n up to 262 144 (about 2 min here)
    python benchmarks/rowwise.py --quick    # n up to 65 536, into benchmarks/results/quick/
    python benchmarks/rowwise.py --smoke --out /tmp/x
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

import _common as c
from roilqr_dist import rowwise

FULL = [(65536, 1, 64), (65536, 8, 64), (262144, 4, 64), (262144, 12, 64), (262144, 30, 16)]
QUICK = [(16384, 4, 32), (65536, 8, 64)]
SMOKE = [(9000, 2, 6)]


def _implementations(n: int, p: int, rows: int, rng: np.random.Generator) -> dict[str, dict]:
    phi, x, alpha = rng.standard_normal((n, p)), rng.standard_normal((rows, n)), rng.standard_normal((rows, p))
    goal = rng.standard_normal(n)
    return {
        "project": {
            "rowwise": lambda a=x: rowwise.project(phi, a),
            "einsum": lambda a=x: np.einsum("ij,jk->ik", a, phi),
            "blas": lambda a=x: a @ phi,
            "rows": x,
        },
        "lift": {
            "rowwise": lambda a=alpha: rowwise.lift(phi, a),
            "einsum": lambda a=alpha: np.einsum("ij,kj->ik", a, phi),
            "blas": lambda a=alpha: a @ phi.T,
            "rows": alpha,
        },
        "squared distance": {
            "rowwise": lambda a=x: rowwise.squared_distances(a, goal),
            "einsum": lambda a=x: np.einsum("ij,ij->i", a - goal, a - goal),
            "blas": lambda a=x: np.array([np.dot(r - goal, r - goal) for r in a]),
            "rows": x,
        },
    }


def measure(sizes, min_seconds: float, repeats: int) -> list[dict]:
    rng = np.random.default_rng(0)
    out = []
    for n, p, rows in sizes:
        for op, impl in _implementations(n, p, rows, rng).items():
            batch = impl.pop("rows")
            times = c.best_times({k: (lambda f=f: f()) for k, f in impl.items()}, min_seconds, repeats)
            lone = {k: bool(np.array_equal(f(batch[:1])[0], f(batch)[0])) for k, f in impl.items()}
            row = {"n": n, "p": p, "rows": rows, "op": op, "seconds": {k: t["best"] for k, t in times.items()}}
            row["lone_row_equals_batch_row"] = lone
            row["einsum_over_rowwise"] = row["seconds"]["einsum"] / row["seconds"]["rowwise"]
            row["rowwise_over_blas"] = row["seconds"]["rowwise"] / row["seconds"]["blas"]
            print(
                f"n={n:7d} p={p:3d} B={rows:3d} {op:17s} "
                + "  ".join(f"{k} {v:.4f} s" for k, v in row["seconds"].items())
            )
            out.append(row)
    return out


def markdown(data: dict) -> str:
    header = ["n", "p", "B", "operation", "rowwise", "einsum", "BLAS", "einsum / rowwise", "rowwise / BLAS",
              "lone row = batch row (rowwise, einsum, BLAS)"]  # fmt: skip
    rows = []
    for r in data["rows"]:
        s, lone = r["seconds"], r["lone_row_equals_batch_row"]
        rows.append(
            [r["n"], r["p"], r["rows"], r["op"], c.fmt_seconds(s["rowwise"]), c.fmt_seconds(s["einsum"]),
             c.fmt_seconds(s["blas"]), f"{r['einsum_over_rowwise']:.2f}×", f"{r['rowwise_over_blas']:.2f}×",
             ", ".join("yes" if lone[k] else "**no**" for k in ("rowwise", "einsum", "blas"))]
        )  # fmt: skip
    return "\n\n".join(
        [
            "# Row-wise kernels: rowwise vs einsum vs BLAS",
            c.machine_line(data["machine"]),
            "Command: `python benchmarks/rowwise.py`. Best time per call of each implementation, interleaved in one "
            f"run ({data['repeats']} samples each); BLAS runs on all cores, rowwise threads over blocks of rows once "
            "a batch is large enough, einsum runs on one. *lone row = batch row*: the first row computed alone "
            "equals it computed in the batch, bit for bit.",
            c.table(header, rows),
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="n up to 65 536")
    mode.add_argument("--smoke", action="store_true", help="one tiny size (tests)")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes = SMOKE if args.smoke else QUICK if args.quick else FULL
    repeats = 2 if args.smoke else 5
    data = {"benchmark": "rowwise", "machine": c.machine(), "repeats": repeats}
    data["rows"] = measure(sizes, 0.05 if args.smoke else 1.0, repeats)
    paths = c.write_results(args.out, "rowwise", data, markdown(data), quick=args.quick or args.smoke)
    print(markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
