"""Batched simulator throughput against a memory-bandwidth probe, and the kernels against their originals.

For each problem and batch size B this times one control step (K substeps) of
``problem.step`` on a [B, n_x] batch and reports

* cell-updates per second, B * n_x * K / (seconds per control step);
* the same for the original kernels (``reference_kernels.py``), measured in the
  same run, interleaved, and the speed-up;
* a bandwidth probe of the same size: ``np.copyto`` between two arrays of
  B * n_x doubles (bytes moved = 2 * 8 * B * n_x per copy).  An explicit
  stencil sweep that streams the state once per substep (read it, write it)
  moves the same bytes per substep as that copy, so its limit is
  B * n_x / t_copy cell-updates per second and we report the ratio
  K * t_copy / t_step.  For small batches the probe runs in cache, so the
  "limit" is the cache's bandwidth; numpy's per-call overhead (~1 us per
  operation, ~15-25 operations per substep) dominates there.  Above 1 means the
  kernel beats one pass through memory per substep (cache blocking).

and checks, on every measured batch, that the kernels match the originals to
1e-12 relative (they are in fact bit-identical) and that each row of the batch
equals the same row stepped alone (``np.array_equal``), the batch invariance
that makes distributed runs deterministic.  Exit status 1 if a check fails.

    python benchmarks/simulator.py                 # the three default problems, B = 1 .. 256
    python benchmarks/simulator.py --problem allen_cahn:N=256 --batches 1 4 16
    python benchmarks/simulator.py --smoke --out /tmp/x
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np
from reference_kernels import REFERENCE

import _common as c  # noqa: E402  (puts the project root on sys.path)
from roilqr_dist.config import parse_value, resolve

DEFAULT_PROBLEMS = ["burgers", "allen_cahn:N=50", "cahn_hilliard:N=20"]
SMOKE_PROBLEMS = ["burgers:n_nodes=20,K=5", "allen_cahn:N=10,K=2", "cahn_hilliard:N=8,K=2"]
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


def check(problem, name: str, states: np.ndarray, controls: np.ndarray, got: np.ndarray) -> dict[str, Any]:
    """Kernels vs the original formulas, and batch invariance (rows alone and a permuted sub-batch)."""
    out: dict[str, Any] = {}
    if name in REFERENCE:
        want = REFERENCE[name](problem, states, controls)
        scale = float(np.max(np.abs(want)))
        out["max_rel_diff"] = float(np.max(np.abs(got - want)) / scale) if scale > 0 else float(np.max(np.abs(got)))
        out["bit_identical_to_reference"] = bool(np.array_equal(got, want))
        out["within_rtol"] = out["max_rel_diff"] <= RTOL
    rows = range(min(states.shape[0], 8))
    alone = all(np.array_equal(problem.step(states[i : i + 1], controls[i : i + 1])[0], got[i]) for i in rows)
    perm = np.random.default_rng(1).permutation(states.shape[0])[: max(1, states.shape[0] // 2)]
    sub = np.array_equal(problem.step(states[perm], controls[perm]), got[perm])
    out["batch_invariant"] = bool(alone and sub)
    out["ok"] = out["batch_invariant"] and out.get("within_rtol", True)
    return out


def measure(spec: str, batches: list[int], min_seconds: float, repeats: int, with_reference: bool) -> list[dict[str, Any]]:
    name, overrides = parse_problem(spec)
    problem = resolve(name, overrides).build_problem()
    substeps = problem.config.K
    rows = []
    for batch in batches:
        states, controls = inputs(problem, batch)
        got = problem.step(states, controls)
        result: dict[str, Any] = {"problem": spec, "name": name, "n_x": problem.n_x, "K": substeps, "batch": batch}
        result["check"] = check(problem, name, states, controls, got)
        src, dst = np.ones_like(states), np.empty_like(states)
        timings = {"step": lambda: problem.step(states, controls), "copy": lambda: np.copyto(dst, src)}
        if with_reference and name in REFERENCE:
            ref = REFERENCE[name]
            timings["reference"] = lambda: ref(problem, states, controls)
        times = c.best_times(timings, min_seconds, repeats)
        best = {key: t["best"] for key, t in times.items()}
        result["median_seconds"] = {key: t["median"] for key, t in times.items()}
        cells = batch * problem.n_x
        result["seconds_per_step"] = best["step"]
        result["cell_updates_per_s"] = cells * substeps / best["step"]
        result["copy_seconds"] = best["copy"]
        result["copy_gb_per_s"] = 2 * 8 * cells / best["copy"] / 1e9
        result["limit_cell_updates_per_s"] = cells / best["copy"]
        result["ratio_to_limit"] = result["cell_updates_per_s"] / result["limit_cell_updates_per_s"]
        if "reference" in best:
            result["reference_seconds_per_step"] = best["reference"]
            result["reference_cell_updates_per_s"] = cells * substeps / best["reference"]
            result["reference_ratio_to_limit"] = result["reference_cell_updates_per_s"] / result["limit_cell_updates_per_s"]
            result["speedup"] = best["reference"] / best["step"]
        rows.append(result)
        print(
            f"{spec:28s} B={batch:4d}  {result['cell_updates_per_s'] / 1e6:8.1f} Mcell/s"
            + (f"  (original {result['reference_cell_updates_per_s'] / 1e6:7.1f}, x{result['speedup']:.2f})" if "speedup" in result else "")
            + f"  copy {result['copy_gb_per_s']:6.1f} GB/s  ratio {result['ratio_to_limit']:.3f}"
            + ("" if result["check"]["ok"] else "  CHECK FAILED"),
            flush=True,
        )
    return rows


def markdown(data: dict[str, Any]) -> str:
    header = ["problem", "n_x", "K", "B", "ms / step", "Mcell/s", "original Mcell/s", "speed-up", "copy GB/s", "limit Mcell/s", "ratio", "original ratio", "check"]
    body = []
    for r in data["results"]:
        chk = r["check"]
        verdict = ("bit-identical" if chk.get("bit_identical_to_reference") else f"rel {chk.get('max_rel_diff', 0):.1e}") if "max_rel_diff" in chk else "-"
        verdict += ", batch-invariant" if chk["batch_invariant"] else ", NOT batch-invariant"
        body.append(
            [
                r["problem"], r["n_x"], r["K"], r["batch"], c.fmt(r["seconds_per_step"] * 1e3),
                c.fmt(r["cell_updates_per_s"] / 1e6), c.fmt(r.get("reference_cell_updates_per_s", float("nan")) / 1e6),
                c.fmt(r.get("speedup")), c.fmt(r["copy_gb_per_s"]), c.fmt(r["limit_cell_updates_per_s"] / 1e6),
                c.fmt(r["ratio_to_limit"]), c.fmt(r.get("reference_ratio_to_limit")), verdict,
            ]
        )
    return "\n\n".join(
        [
            "# Batched simulator throughput",
            c.machine_line(data["machine"]),
            "Cell-updates per second = B * n_x * K / (seconds per control step), best of "
            f"{data['settings']['repeats']} interleaved samples. Limit = B * n_x / t_copy, with t_copy a "
            "`np.copyto` of B * n_x doubles (2 * 8 * B * n_x bytes moved) measured in the same run: one read and "
            "one write of the state per substep. Ratio = throughput / limit (> 1: the kernel keeps a block of rows "
            "in cache across substeps). \"original\" = the kernels before the performance work "
            "(`benchmarks/reference_kernels.py`), timed side by side.",
            c.table(header, body),
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problem", action="append", dest="problems", metavar="NAME[:KEY=VALUE,...]", help=f"repeatable; default {' '.join(DEFAULT_PROBLEMS)}")
    parser.add_argument("--batches", type=int, nargs="+", default=DEFAULT_BATCHES)
    parser.add_argument("--min-time", type=float, default=1.0, help="seconds of timing per (problem, batch, kernel)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-reference", action="store_true", help="do not time the original kernels (they are still checked)")
    parser.add_argument("--smoke", action="store_true", help="tiny problems and batches, for the smoke test")
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    if args.smoke:
        problems, batches, min_time, repeats = args.problems or SMOKE_PROBLEMS, [1, 4], 0.02, 2
    else:
        problems, batches, min_time, repeats = args.problems or DEFAULT_PROBLEMS, args.batches, args.min_time, args.repeats
    data: dict[str, Any] = {
        "benchmark": "simulator",
        "machine": c.machine(),
        "settings": {"problems": problems, "batches": batches, "min_time": min_time, "repeats": repeats, "smoke": args.smoke},
        "results": [],
    }
    for spec in problems:
        data["results"] += measure(spec, batches, min_time, repeats, not args.no_reference)
    data["all_checks_ok"] = all(r["check"]["ok"] for r in data["results"])
    paths = c.write_results(args.out, "simulator", data, markdown(data))
    print(f"wrote {paths[0]} and {paths[1]}")
    if not data["all_checks_ok"]:
        print("simulator.py: a kernel check failed (see 'check' in the JSON)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
