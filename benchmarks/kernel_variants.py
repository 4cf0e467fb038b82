"""How much faster could the phase-field kernels get by changing their instruction mix?  Variants side by side.

The roofline table puts cahn_hilliard 64^3 at 0.70 of its peak bound, and the
kernel's own formula run from L1 (no memory traffic at all) at 0.78: what is
left is the instruction mix.  Against 77efbba (docs/performance.md) the kernel
is 1.39-1.54x faster per one-step simulation; 2x would need about 1.3-1.45x
more.  This benchmark compiles variants of ``roilqr_dist/problems/kernels.py``
(copied into a temporary directory and rewritten, the package untouched) and
times them alternating with the unchanged copy on the same batch:

- ``contract``: ``fastmath={"contract"}``, so LLVM fuses multiply-adds (FMA).
  This gives up the bit-identity with the numpy oracle that the kernels keep;
  the table gives the largest relative difference it makes.
- ``no select``: the region select dropped (every cell uses region A's
  coefficients), which is wrong physics and only an upper bound on any way of
  hoisting the select out of the loop.
- ``both``.

    python benchmarks/kernel_variants.py          # cahn_hilliard and allen_cahn 64^3, batch 16 (~2 min)
    python benchmarks/kernel_variants.py --smoke  # 16^3, batch 4, into benchmarks/results/quick/
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import _common as c
from roilqr_dist import resolve

SOURCE = c.ROOT / "roilqr_dist" / "problems" / "kernels.py"
SELECT = ("    t = ta if mask else tb\n    h = ha if mask else hb\n", "    t = ta\n    h = ha\n")
VARIANTS = {"reference": (False, False), "contract": (True, False), "no select": (False, True), "both": (True, True)}


def variant_source(contract: bool, no_select: bool) -> str:
    """kernels.py with the edits; cache off, so no variant writes or reads the package's compile cache."""
    text = SOURCE.read_text()
    flags = ', fastmath={"contract"}' if contract else ""
    out = text.replace("@njit(cache=True", "@njit(cache=False" + flags)
    if text.count("@njit(") != text.count("@njit(cache=True"):
        raise SystemExit("kernel_variants: every @njit of kernels.py must start with cache=True for the rewrite")
    if no_select:
        if SELECT[0] not in out:
            raise SystemExit("kernel_variants: the region select of _neg_mu is not where this script expects it")
        out = out.replace(*SELECT)
    return out


def load(name: str, source: str, folder: Path):
    """Import ``source`` as a fresh module from ``folder`` (its own numba dispatchers, compiled on first call)."""
    path = folder / f"kernels_{name.replace(' ', '_')}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def measure(problem_name: str, n: int, batch: int, rounds: int, modules: dict[str, Any]) -> dict[str, Any]:
    """One 3-D batch through every variant, alternating each round; best times and differences from the package."""
    problem = resolve(problem_name, {"dim": 3, "N": n}).build_problem()
    arguments = problem.kernel_arguments()
    rng = np.random.default_rng(0)
    states = problem.x0[None] + 0.01 * rng.standard_normal((batch, problem.n_x))
    controls = 0.1 * rng.standard_normal((batch, problem.n_u))

    def call(module):
        return module.phase_field(states, controls, *arguments)

    package = problem.step(states, controls)
    outputs = {name: call(m) for name, m in modules.items()}  # also compiles each variant
    times: dict[str, list[float]] = {name: [] for name in modules}
    for _ in range(rounds):
        for name, module in modules.items():
            started = time.perf_counter()
            call(module)
            times[name].append(time.perf_counter() - started)
    best = {name: min(t) for name, t in times.items()}
    cells = batch * problem.n_x * problem.config.K
    scale = float(np.max(np.abs(package)))
    return {
        "problem": problem_name,
        "N": n,
        "batch": batch,
        "K": problem.config.K,
        "reference_equals_package": bool(np.array_equal(outputs["reference"], package)),
        "variants": {
            name: {
                "best_seconds": best[name],
                "seconds": times[name],
                "mcell_per_s": cells / best[name] / 1e6,
                "speedup": best["reference"] / best[name],
                "max_relative_difference": float(np.max(np.abs(outputs[name] - package)) / scale),
            }
            for name in modules
        },
    }


def markdown(data: dict[str, Any]) -> str:
    """One row per problem and variant."""
    rows = [
        [f"{r['problem']} {r['N']}³", r["batch"], name, f"{v['mcell_per_s']:.0f}", f"**{v['speedup']:.2f}x**",
         f"{v['max_relative_difference']:.1e}"]
        for r in data["results"]
        for name, v in r["variants"].items()
    ]  # fmt: skip
    return "\n\n".join(
        [
            "# Phase-field kernels: what the instruction mix leaves",
            c.machine_line(data["machine"]),
            f"Variants of `roilqr_dist/problems/kernels.py` compiled in a temporary copy, timed alternating with the "
            f"unchanged copy, best of {data['settings']['rounds']} rounds each; the kernels' own threads. Speed-up "
            "= reference time / variant time. The last column is the largest difference from the package's kernel, "
            "relative to the largest value (0: the same bits; `no select` changes the physics).",
            c.table(["problem", "batch", "variant", "Mcell/s", "speed-up", "max relative difference"], rows),
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="16^3, batch 4, 2 rounds; into results/quick/")
    parser.add_argument("--rounds", type=int, default=7)
    c.add_out_argument(parser)
    args = parser.parse_args(argv)
    n, batch, rounds = (16, 4, 2) if args.smoke else (64, 16, args.rounds)
    data: dict[str, Any] = {
        "benchmark": "kernel_variants",
        "machine": c.machine(),
        "settings": {"N": n, "batch": batch, "rounds": rounds, "smoke": args.smoke},
        "results": [],
    }
    with tempfile.TemporaryDirectory(prefix="roilqr-variants-") as folder:
        modules = {name: load(name, variant_source(*edits), Path(folder)) for name, edits in VARIANTS.items()}
        for problem_name in ("cahn_hilliard", "allen_cahn"):
            row = measure(problem_name, n, batch, rounds, modules)
            data["results"].append(row)
            print(
                f"{problem_name} {n}^3 B={batch}: "
                + ", ".join(f"{k} {v['speedup']:.2f}x" for k, v in row["variants"].items()),
                flush=True,
            )
    paths = c.write_results(args.out, "kernel_variants", data, markdown(data), quick=args.smoke)
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
