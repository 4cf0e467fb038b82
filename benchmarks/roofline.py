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

A third probe bounds what the limits cannot see, the instruction mix: **the formula
in L1** runs a kernel's own per-cell functions (``kernels._lap``, ``kernels._cell``:
the same loads, selects and operations in the same order) over 1024 cells whose
operands all sit in the L1 cache, neighbours at +-1 (unaligned), +-64 and +-128
(3-D; the padded 3-D kernels' are at +-(N+2) and +-(N+2)^2), on every thread.
No kernel that streams its grids can beat it; against the peak bound it tells how
much of the peak that mix of loads, selects and dependent operations can reach at all.

Each kernel's floating-point cost per cell and substep is counted from its formulas
(:mod:`roilqr_dist.problems.kernels`; the region's -2T and -h are selected, not computed):

* Allen-Cahn, one pass: the Laplacian 1 multiply + 4 adds (3-D: + 6); -mu 4 multiplies
  + 3 adds; phi + (-mu) rate 1 + 1: **14 flops** (3-D 16);
* Cahn-Hilliard, two passes: -mu with its Laplacian (12; 3-D 14), then
  phi += lap(-mu) rate (7; 3-D 9): **19 flops** (3-D 23).

Memory traffic is what the batch moves: each row is copied into two scratch grids,
stepped K substeps there, and copied out, so a cell costs 16 B from memory per
control step (8 in, 8 out), 16 / K per substep.  That holds while a thread's two
scratch grids (2 * 8 * n_x bytes, 4 MiB at 512^2; padded in 3-D, 4.4 MiB at 64^3) and the shared region
mask stay in the last-level cache, which the results record beside its size.

The bandwidth bound is ``bandwidth / (16 / K)`` cell updates per second, the peak
bound ``peak / flops per cell``; the roofline is the smaller (here always the peak),
and each kernel is reported against both.  Rates in cell updates per second =
B * n_x * K / t_step, best of ``--repeats`` samples interleaved with the probes.

    python benchmarks/roofline.py                 # N = 512 (2-D) and 64 (3-D), batch 16; writes results/roofline.*
    python benchmarks/roofline.py --smoke --out /tmp/x
"""

from __future__ import annotations

import argparse
import os
import sys
from functools import partial
from typing import Any

import numpy as np
from numba import njit, prange

import _common as c  # noqa: E402  (puts the project root on sys.path)
from roilqr_dist.config import resolve
from roilqr_dist.problems import kernels
from roilqr_dist.problems.kernels import _cell, _lap

#: Flops per cell and substep by (problem, dimension), counted from the kernels' formulas (module docstring).
FLOPS = {("allen_cahn", 2): 14, ("allen_cahn", 3): 16, ("cahn_hilliard", 2): 19, ("cahn_hilliard", 3): 23}
STATE_BYTES = 16  # per cell and control step from memory: the state in and out of the scratch grids
PROBLEMS = [
    ("allen_cahn", {"N": 512}),
    ("allen_cahn", {"dim": 3, "N": 64}),
    ("cahn_hilliard", {"N": 512}),
    ("cahn_hilliard", {"dim": 3, "N": 64}),
]
SMOKE_PROBLEMS = [("allen_cahn", {"N": 16}), ("cahn_hilliard", {"dim": 3, "N": 8})]
PEAK_TILE = 64  # doubles per thread of the peak probe: 16 AVX2 registers, no memory traffic in the loop
PEAK_PASSES = 200_000
FORMULA_CELLS = 1024  # cells per thread of the in-L1 probe: its two grids and mask take 20 KiB
FORMULA_PASSES = 20_000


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


@njit(cache=True)
def _formula_tile(three, cahn_hilliard, cells, passes):
    """``passes`` substeps of a kernel's per-cell formula over ``cells`` cells held in L1 (a fixed halo around them)."""
    s1, s2 = 64, (128 if three else 0)
    h = 2 * s1 + s2
    f, g = np.full(cells + 2 * h, 0.25), np.full(cells + 2 * h, 0.25)
    m = np.empty(cells, dtype=np.uint8)
    for q in range(cells):
        m[q] = 1 if q % 3 == 0 else 0
    ta, ha, tb, hb, gamma = -1.0, 0.2, -0.8, -0.1, 0.1  # the state stays near 0.1: no overflow, no subnormals
    for _ in range(passes):
        c_, o_, xm_, xp_ = f[h : h + cells], g[h : h + cells], f[h - s2 : h - s2 + cells], f[h + s2 : h + s2 + cells]
        ym_, yp_, km_, kp_ = f[h - s1 : h - s1 + cells], f[h + s1 : h + s1 + cells], f[h - 1 :], f[h + 1 :]
        mode, rate = (1, 0.0) if cahn_hilliard else (0, 1e-3)
        for q in range(cells):
            lap = _lap(c_[q], xm_[q], xp_[q], ym_[q], yp_[q], km_[q], kp_[q], three)
            o_[q] = _cell(c_[q], lap, m[q], ta, ha, tb, hb, gamma, rate, mode)
        if cahn_hilliard:  # the second sweep: phi += lap(-mu) rate
            gc, gxm, gxp = g[h : h + cells], g[h - s2 : h - s2 + cells], g[h + s2 : h + s2 + cells]
            gym, gyp, gkm, gkp = g[h - s1 : h - s1 + cells], g[h + s1 : h + s1 + cells], g[h - 1 :], g[h + 1 :]
            for q in range(cells):
                c_[q] = c_[q] + _lap(gc[q], gxm[q], gxp[q], gym[q], gyp[q], gkm[q], gkp[q], three) * -1e-4
        else:
            f, g = g, f
    return f[h]


@njit(cache=True, parallel=True)
def _formula(three, cahn_hilliard, cells, passes, threads):
    out = np.empty(threads)
    for t in prange(threads):
        out[t] = _formula_tile(three, cahn_hilliard, cells, passes)
    return out


def _llc_bytes() -> int | None:
    """The last-level cache's size (Linux: the L3's, from sysconf), None where it is not known."""
    try:
        size = os.sysconf("SC_LEVEL3_CACHE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None
    return size if size > 0 else None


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
    name: str,
    overrides: dict[str, Any],
    batch: int,
    probes: Probes,
    min_seconds: float,
    repeats: int,
    formula_passes: int = FORMULA_PASSES,
) -> dict:
    """One kernel's rate, timed interleaved with the probes (so a burst of other load hits them all)."""
    problem = resolve(name, overrides).build_problem()
    rng = np.random.default_rng(0)
    states = problem.x0[None, :] + 0.05 * rng.standard_normal((batch, problem.n_x))
    controls = 0.1 * rng.standard_normal((batch, problem.n_u))
    problem.step(states[:1], controls[:1])  # compile (or load) first
    dim = int(getattr(problem.config, "dim", 2))
    formula = partial(_formula, dim == 3, name == "cahn_hilliard", FORMULA_CELLS, formula_passes, probes.threads)
    if not np.all(np.isfinite(formula())):
        raise RuntimeError("the in-L1 formula probe left the finite range: its rate would mean nothing")
    calls = {"step": partial(problem.step, states, controls), "formula": formula, **probes.calls()}
    times = c.best_times(calls, min_seconds, repeats)
    best = {key: t["best"] for key, t in times.items()}
    limits = probes.rates(best)
    flops = FLOPS[(name, dim)]
    formula_rate = probes.threads * FORMULA_CELLS * formula_passes / best["formula"]
    nbytes = STATE_BYTES / problem.config.K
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
        "scratch_bytes_per_thread": 2 * 8 * problem.n_x,
        "seconds_per_step": best["step"],
        "cell_updates_per_s": rate,
        "flops_per_cell": flops,
        "bytes_per_cell": nbytes,  # per substep
        "gflops_per_s": rate * flops / 1e9,
        **limits,
        "bandwidth_bound": bandwidth_bound,
        "peak_bound": peak_bound,
        "roofline": roof,
        "bound_by": "bandwidth" if bandwidth_bound <= peak_bound else "peak",
        "ratio_to_bandwidth_bound": rate / bandwidth_bound,
        "ratio_to_peak_bound": rate / peak_bound,
        "ratio_to_roofline": rate / roof,
        "formula_cell_updates_per_s": formula_rate,  # the kernel's per-cell formula with its operands in L1
        "formula_ratio_to_peak_bound": formula_rate / peak_bound,
        "ratio_to_formula": rate / formula_rate,
    }
    print(
        f"{batch} x {name} {overrides}: {rate / 1e6:.0f} Mcell/s, {row['gflops_per_s']:.1f} GFlop/s; "
        f"{row['ratio_to_peak_bound']:.2f} of the peak bound ({limits['peak_flops_per_s'] / 1e9:.1f} GFlop/s), "
        f"{row['ratio_to_bandwidth_bound']:.2f} of the bandwidth bound "
        f"({limits['stream_bytes_per_s'] / 1e9:.1f} GB/s); its formula in L1 {formula_rate / 1e6:.0f} Mcell/s, "
        f"{row['formula_ratio_to_peak_bound']:.2f} of the peak bound",
        flush=True,
    )
    return row


def markdown(data: dict[str, Any]) -> str:
    from _speed_tables import roofline  # the docs' renderer of the table, so that both read the same

    return "\n\n".join(["# Phase-field kernels against the roofline", c.machine_line(data["machine"]), roofline(data)])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--stream-mib", type=int, default=256, help="MiB per array of the bandwidth probe")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--smoke", action="store_true", help="tiny grids and probes, for the smoke test")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    problems, batch, mib, min_seconds, passes = (
        (SMOKE_PROBLEMS, 2, 4, 0.01, 50) if args.smoke else (PROBLEMS, args.batch, args.stream_mib, 3.0, FORMULA_PASSES)
    )
    data: dict[str, Any] = {
        "benchmark": "roofline",
        "machine": c.machine(),
        "settings": {"batch": batch, "stream_mib": mib, "repeats": args.repeats, "smoke": args.smoke},
    }
    probes = Probes(mib)
    data["threads"], data["stream_bytes"], data["llc_bytes"] = probes.threads, probes.stream_bytes, _llc_bytes()
    data["results"] = [kernel_row(name, ov, batch, probes, min_seconds, args.repeats, passes) for name, ov in problems]
    paths = c.write_results(args.out, "roofline", data, markdown(data), quick=args.smoke)
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
