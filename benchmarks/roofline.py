"""The phase-field kernels against this machine's roofline, both limits measured in the same run.

``simulator.py`` compares each kernel with a copy of the same size, which at small
batches runs in cache and is no bound.  Here the two limits of a roofline are
probed beside the kernels, with the kernels' own thread count:

* **streaming bandwidth**: a threaded numba copy (``dst[i] = src[i]``, ``prange``)
  of two arrays of ``--stream-mib`` MiB each, far above the last-level cache, so
  every byte comes from and goes to memory (bytes moved = 2 * size per copy);
* **floating-point peak**: a threaded numba loop that applies ``y = y * a + b``
  to a 64-double local array, many times over: 16 independent vector chains that
  the compiler keeps in registers (a 512-double block in L1 ran at 60 % of this,
  bound by its loads and stores).  Compiled as the kernels are (``fastmath`` off: a
  multiply and an add, never fused), so it is the peak of the operations the
  kernels may use.  Two operations per element per pass.

Each kernel's cost per cell and substep is counted from its formulas
(:mod:`roilqr_dist.problems.kernels`):

* Allen-Cahn, one pass: Laplacian 1 multiply + 4 adds; -mu 4 multiplies + 3 adds
  (the region's -2T and -h are selected, not computed); phi + (-mu) rate 1 + 1:
  **14 flops**; reads phi (8 B) and the region mask (1 B), writes phi' (8 B): **17 B**.
* Cahn-Hilliard, two passes: -mu as above without the update (12 flops; 17 B),
  then phi += lap(-mu) rate (1 multiply + 4 adds, 1 + 1: 7 flops; reads -mu and
  phi, writes phi: 24 B): **19 flops, 41 B**.

The bandwidth bound is ``bandwidth / bytes per cell`` (as if every pass went to
memory), the peak bound ``peak / flops per cell``; the roofline is the smaller,
and each kernel is reported against both.  A kernel that keeps a row's scratch
grids in cache (a 512^2 row is 2 MiB) can pass the bandwidth bound; the peak
bound it cannot.  Rates in cell updates per second = B * n_x * K / t_step, best
of ``--repeats`` interleaved samples.

    python benchmarks/roofline.py                 # N = 512 (2-D) and 64 (3-D), batch 16; writes results/roofline.*
    python benchmarks/roofline.py --smoke --out /tmp/x
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from typing import Any

import _table_format as fmt
import numpy as np
from numba import njit, prange

import _common as c  # noqa: E402  (puts the project root on sys.path)
from roilqr_dist.config import resolve
from roilqr_dist.problems import kernels

#: (flops, bytes) per cell and substep, counted from the kernels' formulas (see the module docstring).
COSTS = {"allen_cahn": (14, 17), "cahn_hilliard": (19, 41)}
PROBLEMS = [
    ("allen_cahn", {"N": 512}),
    ("allen_cahn", {"dim": 3, "N": 64}),
    ("cahn_hilliard", {"N": 512}),
    ("cahn_hilliard", {"dim": 3, "N": 64}),
]
SMOKE_PROBLEMS = [("allen_cahn", {"N": 16}), ("cahn_hilliard", {"dim": 3, "N": 8})]
PEAK_TILE = 64  # doubles per thread of the peak probe: 16 AVX2 registers, no memory traffic in the loop
PEAK_PASSES = 200_000


@njit(cache=True, parallel=True)
def _stream_copy(src, dst, chunks):
    n = src.shape[0]
    step = -(-n // chunks)
    for t in prange(chunks):
        for i in range(t * step, min(n, (t + 1) * step)):
            dst[i] = src[i]


@njit(cache=True, inline="always")
def _peak_tile(a, b, passes):
    y = np.full(PEAK_TILE, 0.5)  # small enough to live in vector registers for the whole loop
    for _ in range(passes):
        for j in range(PEAK_TILE):
            y[j] = y[j] * a + b
    return y.sum()


@njit(cache=True, parallel=True)
def _peak(a, b, passes, threads):
    out = np.empty(threads)
    for t in prange(threads):
        out[t] = _peak_tile(a, b, passes)
    return out


class Probes:
    """The two limit probes, compiled once; their calls are timed beside each kernel's."""

    def __init__(self, stream_mib: int) -> None:
        self.threads = kernels.threads()
        n = stream_mib * (1 << 20) // 8
        self.src, self.dst = np.ones(n), np.empty(n)
        self.stream_bytes = 2 * 8 * n
        _stream_copy(self.src[:16], self.dst[:16], self.threads), _peak(0.999, 0.0005, 1, self.threads)

    def calls(self) -> dict[str, Any]:
        return {
            "stream": partial(_stream_copy, self.src, self.dst, self.threads),
            "peak": partial(_peak, 0.999, 0.0005, PEAK_PASSES, self.threads),
        }

    def rates(self, best: dict[str, float]) -> dict[str, float]:
        return {
            "stream_bytes_per_s": self.stream_bytes / best["stream"],
            "peak_flops_per_s": 2 * self.threads * PEAK_TILE * PEAK_PASSES / best["peak"],
        }


def kernel_row(
    name: str, overrides: dict[str, Any], batch: int, probes: Probes, min_seconds: float, repeats: int
) -> dict:
    """One kernel's rate, timed interleaved with both probes (so a burst of other load hits all three)."""
    problem = resolve(name, overrides).build_problem()
    rng = np.random.default_rng(0)
    states = problem.x0[None, :] + 0.05 * rng.standard_normal((batch, problem.n_x))
    controls = 0.1 * rng.standard_normal((batch, problem.n_u))
    problem.step(states[:1], controls[:1])  # compile (or load) first
    times = c.best_times({"step": partial(problem.step, states, controls), **probes.calls()}, min_seconds, repeats)
    best = {key: t["best"] for key, t in times.items()}
    limits = probes.rates(best)
    flops, nbytes = COSTS[name]
    rate = batch * problem.n_x * problem.config.K / best["step"]
    bandwidth_bound = limits["stream_bytes_per_s"] / nbytes
    peak_bound = limits["peak_flops_per_s"] / flops
    roof = min(bandwidth_bound, peak_bound)
    row = {
        "problem": name,
        "overrides": overrides,
        "n_x": problem.n_x,
        "K": problem.config.K,
        "batch": batch,
        "working_set_bytes": 2 * 8 * batch * problem.n_x,  # the batch in and out
        "seconds_per_step": best["step"],
        "cell_updates_per_s": rate,
        "flops_per_cell": flops,
        "bytes_per_cell": nbytes,
        "gflops_per_s": rate * flops / 1e9,
        **limits,
        "bandwidth_bound": bandwidth_bound,
        "peak_bound": peak_bound,
        "roofline": roof,
        "bound_by": "bandwidth" if bandwidth_bound <= peak_bound else "peak",
        "ratio_to_bandwidth_bound": rate / bandwidth_bound,
        "ratio_to_peak_bound": rate / peak_bound,
        "ratio_to_roofline": rate / roof,
    }
    print(
        f"{batch} x {name} {overrides}: {rate / 1e6:.0f} Mcell/s, {row['gflops_per_s']:.1f} GFlop/s; "
        f"{row['ratio_to_peak_bound']:.2f} of the peak bound ({limits['peak_flops_per_s'] / 1e9:.1f} GFlop/s), "
        f"{row['ratio_to_bandwidth_bound']:.2f} of the bandwidth bound ({limits['stream_bytes_per_s'] / 1e9:.1f} GB/s)",
        flush=True,
    )
    return row


def tables(data: dict[str, Any]) -> str:
    """The table and its key (docs/performance.md renders this from the committed result)."""
    rows = [
        [
            fmt.size(r["problem"], r["overrides"]),
            r["batch"],
            r["K"],
            f"{r['working_set_bytes'] / 2**20:.0f} MiB",
            f"{r['cell_updates_per_s'] / 1e6:.0f}",
            f"{r['gflops_per_s']:.1f}",
            f"{r['stream_bytes_per_s'] / 1e9:.1f} GB/s: {r['bandwidth_bound'] / 1e6:.0f}",
            f"{r['peak_flops_per_s'] / 1e9:.1f} GFlop/s: {r['peak_bound'] / 1e6:.0f}",
            f"{r['ratio_to_bandwidth_bound']:.2f}",
            f"{r['ratio_to_peak_bound']:.2f}",
            f"**{r['ratio_to_roofline']:.2f}** ({r['bound_by']})",
        ]
        for r in data["results"]
    ]
    header = [
        "problem",
        "B",
        "K",
        "batch in + out",
        "Mcell/s",
        "GFlop/s",
        "bandwidth: bound Mcell/s",
        "peak: bound Mcell/s",
        "/ bandwidth bound",
        "/ peak bound",
        "/ roofline",
    ]
    key = (
        f"Both limits probed in the same run, interleaved with each kernel, with the kernels' {data['threads']} "
        f"threads: streaming bandwidth = a threaded copy of 2 x {data['stream_bytes'] / 2**21:.0f} MiB; peak = "
        "unfused multiply-adds on register-resident vectors, as the kernels compile. Bandwidth bound = bandwidth / "
        "bytes per cell and substep (Allen-Cahn 17 B, Cahn-Hilliard 41 B: every pass to memory); peak bound = "
        "peak / flops per cell and substep (14 and 19); roofline = the smaller. Best of "
        f"{data['settings']['repeats']} samples; the counts are in benchmarks/roofline.py."
    )
    return c.table(header, rows) + "\n\n" + key


def markdown(data: dict[str, Any]) -> str:
    return "\n\n".join(["# Phase-field kernels against the roofline", c.machine_line(data["machine"]), tables(data)])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--stream-mib", type=int, default=256, help="MiB per array of the bandwidth probe")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--smoke", action="store_true", help="tiny grids and probes, for the smoke test")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    if args.smoke and args.out == c.DEFAULT_OUT:
        args.out = c.DEFAULT_OUT / "quick"  # a smoke run never overwrites the committed full results
    problems, batch, mib, min_seconds = (
        (SMOKE_PROBLEMS, 2, 4, 0.01) if args.smoke else (PROBLEMS, args.batch, args.stream_mib, 3.0)
    )
    data: dict[str, Any] = {
        "benchmark": "roofline",
        "machine": c.machine(),
        "settings": {"batch": batch, "stream_mib": mib, "repeats": args.repeats, "smoke": args.smoke},
    }
    probes = Probes(mib)
    data["threads"], data["stream_bytes"] = probes.threads, probes.stream_bytes
    data["results"] = [kernel_row(name, ov, batch, probes, min_seconds, args.repeats) for name, ov in problems]
    paths = c.write_results(args.out, "roofline", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
