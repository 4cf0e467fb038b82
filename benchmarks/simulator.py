"""Batched simulator throughput, compiled kernels beside the numpy ones and a memory-bandwidth probe, and the compile
cost.

For each problem and batch size B this times one control step (K substeps) on a
[B, n_x] batch, in one run, interleaved:

* ``compiled``: ``problem.step`` (the numba kernels, the default);
* ``numpy``: ``problem.step_numpy`` (the numpy formulas, the compiled kernels' oracle);
* ``original`` (2-D problems): the kernels before any performance work (``reference_kernels.py``);
* a bandwidth probe of the same size: ``np.copyto`` between two arrays of
  B * n_x doubles (bytes moved = 2 * 8 * B * n_x per copy).  An explicit
  stencil sweep that streams the state once per substep (read it, write it)
  moves the same bytes per substep as that copy, so its limit is
  B * n_x / t_copy cell-updates per second; the ratio is K * t_copy / t_step.
  For small batches the probe runs in cache, so the "limit" is the cache's
  bandwidth.  Above 1 the kernel beats one pass through memory per substep.

Throughput = B * n_x * K / (seconds per control step).  Checked on every
measured batch: compiled vs numpy to 1e-12 relative (in fact bit-identical),
and each row of the compiled batch equals the same row stepped alone
(``np.array_equal``), the batch invariance that makes distributed runs
deterministic.  Exit status 1 if a check fails.

The compile cost: wall time of ``roilqr run burgers`` (the README's main job,
embedded Ray, and ``--backend serial``) as a fresh process with an empty
``NUMBA_CACHE_DIR`` (cold: every kernel compiles), then with the cache warm,
then with ``--set kernel=numpy`` (no numba at all), side by side.

    python benchmarks/simulator.py                 # the default problems, B = 1 .. 256, and the compile cost
    python benchmarks/simulator.py --problem allen_cahn:N=256 --batches 1 4 16 --no-compile-cost
    python benchmarks/simulator.py --smoke --out /tmp/x
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from functools import partial
from typing import Any

import numba
import numpy as np
from reference_kernels import REFERENCE

import _common as c  # noqa: E402  (puts the project root on sys.path)
from roilqr_dist.config import parse_value, resolve
from roilqr_dist.problems import kernels

DEFAULT_PROBLEMS = [
    "burgers",
    "allen_cahn:N=50",
    "cahn_hilliard:N=20",
    "allen_cahn:dim=3,N=16",
    "cahn_hilliard:dim=3,N=16,K=20",
]
SMOKE_PROBLEMS = [
    "burgers:n_nodes=20,K=5",
    "allen_cahn:N=10,K=2",
    "cahn_hilliard:N=8,K=2",
    "cahn_hilliard:dim=3,N=4,K=2",
]
DEFAULT_BATCHES = [1, 4, 16, 64, 256]
RTOL = 1e-12


def parse_problem(spec: str) -> tuple[str, dict[str, Any]]:
    """``name`` or ``name:key=value,key=value`` (problem fields, as for ``roilqr run --set``)."""
    name, _, rest = spec.partition(":")
    overrides = {}
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"simulator.py: bad problem spec {spec!r} (want name:key=value,...)")
        overrides[key.strip()] = parse_value(value.strip())
    return name, overrides


def inputs(problem, batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A batch near x0 (so phase fields and Burgers stay in their usual range) and small controls."""
    rng = np.random.default_rng(seed)
    states = problem.x0[None, :] + 0.05 * rng.standard_normal((batch, problem.n_x))
    controls = 0.1 * rng.standard_normal((batch, problem.n_u))
    return states, controls


def check(problem, states: np.ndarray, controls: np.ndarray, got: np.ndarray) -> dict[str, Any]:
    """Compiled vs the numpy oracle, and batch invariance (rows alone and a permuted sub-batch)."""
    out: dict[str, Any] = {}
    want = problem.step_numpy(states, controls)
    scale = float(np.max(np.abs(want)))
    out["max_rel_diff"] = float(np.max(np.abs(got - want)) / scale) if scale > 0 else float(np.max(np.abs(got)))
    out["bit_identical_to_numpy"] = bool(np.array_equal(got, want))
    out["within_rtol"] = out["max_rel_diff"] <= RTOL
    rows = range(min(states.shape[0], 8))
    alone = all(np.array_equal(problem.step(states[i : i + 1], controls[i : i + 1])[0], got[i]) for i in rows)
    perm = np.random.default_rng(1).permutation(states.shape[0])[: max(1, states.shape[0] // 2)]
    sub = np.array_equal(problem.step(states[perm], controls[perm]), got[perm])
    out["batch_invariant"] = bool(alone and sub)
    out["ok"] = out["batch_invariant"] and out["within_rtol"]
    return out


def measure(
    spec: str, batches: list[int], min_seconds: float, repeats: int, with_original: bool
) -> list[dict[str, Any]]:
    name, overrides = parse_problem(spec)
    problem = resolve(name, overrides).build_problem()
    substeps = problem.config.K
    original = REFERENCE.get(name) if with_original and getattr(problem.config, "dim", 2) == 2 else None
    rows = []
    for batch in batches:
        states, controls = inputs(problem, batch)
        got = problem.step(states, controls)  # compiles (or loads) the kernel before timing
        result: dict[str, Any] = {"problem": spec, "name": name, "n_x": problem.n_x, "K": substeps, "batch": batch}
        result["check"] = check(problem, states, controls, got)
        src, dst = np.ones_like(states), np.empty_like(states)
        timings = {
            "compiled": partial(problem.step, states, controls),
            "numpy": partial(problem.step_numpy, states, controls),
            "copy": partial(np.copyto, dst, src),
        }
        if original is not None:
            timings["original"] = partial(original, problem, states, controls)
        times = c.best_times(timings, min_seconds, repeats)
        best = {key: t["best"] for key, t in times.items()}
        result["median_seconds"] = {key: t["median"] for key, t in times.items()}
        cells = batch * problem.n_x
        result["copy_seconds"] = best["copy"]
        result["copy_gb_per_s"] = 2 * 8 * cells / best["copy"] / 1e9
        result["limit_cell_updates_per_s"] = cells / best["copy"]
        for kernel in ("compiled", "numpy", "original"):
            if kernel in best:
                rate = cells * substeps / best[kernel]
                result[kernel] = {
                    "seconds_per_step": best[kernel],
                    "cell_updates_per_s": rate,
                    "ratio_to_limit": rate / result["limit_cell_updates_per_s"],
                }
        result["speedup_vs_numpy"] = best["numpy"] / best["compiled"]
        rows.append(result)
        print(
            f"{spec:32s} B={batch:4d}  compiled {result['compiled']['cell_updates_per_s'] / 1e6:8.1f} Mcell/s"
            f" (ratio {result['compiled']['ratio_to_limit']:.3f})  numpy "
            f"{result['numpy']['cell_updates_per_s'] / 1e6:7.1f}"
            f" (ratio {result['numpy']['ratio_to_limit']:.3f})  x{result['speedup_vs_numpy']:.2f}  copy "
            f"{result['copy_gb_per_s']:6.1f} GB/s" + ("" if result["check"]["ok"] else "  CHECK FAILED"),
            flush=True,
        )
    return rows


def _wall(args: list[str], env: dict[str, str]) -> dict[str, Any]:
    started = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "driver", *args], cwd=c.ROOT, env=env, capture_output=True, text=True, check=False
    )
    return {
        "seconds": time.perf_counter() - started,
        "returncode": proc.returncode,
        "stderr_tail": proc.stderr[-300:] if proc.returncode else "",
    }


def compile_cost(repeats: int = 2) -> dict[str, Any]:
    """Cold-cache, warm-cache and numpy-kernel wall times of `roilqr run burgers`, each a fresh process."""
    out: dict[str, Any] = {}
    with (
        tempfile.TemporaryDirectory(prefix="roilqr-numba-") as cache,
        tempfile.TemporaryDirectory(prefix="roilqr-runs-") as runs,
    ):
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(c.ROOT), RAY_USAGE_STATS_ENABLED="0")
        for backend in ("ray", "serial"):
            base = ["run", "burgers", "--quiet", "--backend", backend]
            shutil.rmtree(cache, ignore_errors=True)
            os.makedirs(cache)
            row = {"cold": _wall(base + ["--output", f"{runs}/{backend}-cold"], env)}
            row["warm"] = [_wall(base + ["--output", f"{runs}/{backend}-warm{i}"], env) for i in range(repeats)]
            row["numpy"] = [
                _wall(base + ["--set", "kernel=numpy", "--output", f"{runs}/{backend}-numpy{i}"], env)
                for i in range(repeats)
            ]
            best_warm = min(r["seconds"] for r in row["warm"])
            best_numpy = min(r["seconds"] for r in row["numpy"])
            row["summary"] = {
                "cold_s": row["cold"]["seconds"],
                "warm_best_s": best_warm,
                "numpy_best_s": best_numpy,
                "warm_minus_numpy_s": best_warm - best_numpy,
            }
            out[backend] = row
            print(
                f"compile cost, roilqr run burgers --backend {backend}: cold {row['cold']['seconds']:.2f} s, warm "
                f"{best_warm:.2f} s, numpy kernels {best_numpy:.2f} s",
                flush=True,
            )
    return out


def markdown(data: dict[str, Any]) -> str:
    header = [
        "problem",
        "n_x",
        "K",
        "B",
        "compiled ms / step",
        "compiled Mcell/s",
        "numpy Mcell/s",
        "original Mcell/s",
        "speed-up vs numpy",
        "copy GB/s",
        "limit Mcell/s",
        "compiled ratio",
        "numpy ratio",
        "check",
    ]
    body = []
    for r in data["results"]:
        chk = r["check"]
        verdict = "bit-identical" if chk["bit_identical_to_numpy"] else f"rel {chk['max_rel_diff']:.1e}"
        verdict += ", batch-invariant" if chk["batch_invariant"] else ", NOT batch-invariant"
        orig = r.get("original", {}).get("cell_updates_per_s", float("nan"))
        body.append(
            [
                r["problem"],
                r["n_x"],
                r["K"],
                r["batch"],
                c.fmt(r["compiled"]["seconds_per_step"] * 1e3),
                c.fmt(r["compiled"]["cell_updates_per_s"] / 1e6),
                c.fmt(r["numpy"]["cell_updates_per_s"] / 1e6),
                c.fmt(orig / 1e6),
                c.fmt(r["speedup_vs_numpy"]),
                c.fmt(r["copy_gb_per_s"]),
                c.fmt(r["limit_cell_updates_per_s"] / 1e6),
                c.fmt(r["compiled"]["ratio_to_limit"]),
                c.fmt(r["numpy"]["ratio_to_limit"]),
                verdict,
            ]
        )
    parts = [
        "# Batched simulator throughput",
        c.machine_line(data["machine"])
        + f" numba {data['settings'].get('numba')}, {data['settings'].get('threads')} threads.",
        "Cell-updates per second = B * n_x * K / (seconds per control step), best of "
        f"{data['settings']['repeats']} interleaved samples. Limit = B * n_x / t_copy, with t_copy a "
        "`np.copyto` of B * n_x doubles (2 * 8 * B * n_x bytes moved) measured in the same run: one read and "
        'one write of the state per substep. Ratio = throughput / limit. "compiled" = the numba kernels '
        '(default, `kernel = "numba"`), "numpy" = the numpy formulas (`kernel = "numpy"`, the oracle, '
        'the kernels before this change), "original" = the first kernels (`benchmarks/reference_kernels.py`); '
        "all timed side by side.",
        c.table(header, body),
    ]
    cost = data.get("compile_cost")
    if cost:
        rows = [
            [
                f"`roilqr run burgers --backend {b}`",
                c.fmt_seconds(v["summary"]["cold_s"]),
                c.fmt_seconds(v["summary"]["warm_best_s"]),
                c.fmt_seconds(v["summary"]["numpy_best_s"]),
                f"{v['summary']['warm_minus_numpy_s']:+.2f} s",
            ]
            for b, v in cost.items()
        ]
        parts += [
            "## Compile cost",
            "Wall time of a fresh process (best of the warm and numpy repeats): cold = empty `NUMBA_CACHE_DIR`, every "
            "kernel the run uses compiles (Ray: the driver and each worker process; they share the cache, so workers "
            "started after a compile load it); warm = the cache filled; numpy = `--set kernel=numpy`, numba never "
            "imported.",
            c.table(["command", "cold cache", "warm cache", "numpy kernels", "warm - numpy"], rows),
        ]
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--problem",
        action="append",
        dest="problems",
        metavar="NAME[:KEY=VALUE,...]",
        help=f"repeatable; default {' '.join(DEFAULT_PROBLEMS)}",
    )
    parser.add_argument("--batches", type=int, nargs="+", default=DEFAULT_BATCHES)
    parser.add_argument("--min-time", type=float, default=1.0, help="seconds of timing per (problem, batch, kernel)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-original", action="store_true", help="do not time the original kernels")
    parser.add_argument(
        "--no-compile-cost", action="store_true", help="skip the cold/warm-cache `roilqr run burgers` timings"
    )
    parser.add_argument("--smoke", action="store_true", help="tiny problems and batches, for the smoke test")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    if args.smoke and args.out == c.DEFAULT_OUT:
        args.out = c.DEFAULT_OUT / "quick"  # a smoke run never overwrites the committed full results
    if args.smoke:
        problems, batches, min_time, repeats = args.problems or SMOKE_PROBLEMS, [1, 4], 0.02, 2
    else:
        problems, batches, min_time, repeats = (
            args.problems or DEFAULT_PROBLEMS,
            args.batches,
            args.min_time,
            args.repeats,
        )
    data: dict[str, Any] = {
        "benchmark": "simulator",
        "machine": c.machine(),
        "settings": {
            "problems": problems,
            "batches": batches,
            "min_time": min_time,
            "repeats": repeats,
            "smoke": args.smoke,
            "numba": numba.__version__,
            "threads": kernels.threads(),
        },
        "results": [],
    }
    for spec in problems:
        data["results"] += measure(spec, batches, min_time, repeats, not args.no_original)
    data["all_checks_ok"] = all(r["check"]["ok"] for r in data["results"])
    if not (args.smoke or args.no_compile_cost):
        data["compile_cost"] = compile_cost()
    paths = c.write_results(args.out, "simulator", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    if not data["all_checks_ok"]:
        print("simulator.py: a kernel check failed (see 'check' in the JSON)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
