"""The README's performance tables, generated from the committed results in benchmarks/results/.

A table in README.md sits between ``<!-- table: NAME -->`` and ``<!-- end table -->``;
its rows are rendered here from ``benchmarks/results/NAME.json``, so the README
cannot drift from the measurements (``tests/test_readme_tables.py`` checks it).

    python benchmarks/readme_tables.py           # rewrite the tables in README.md
    python benchmarks/readme_tables.py --check   # exit 1 if README.md differs from the results
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import _common as c

README = c.ROOT / "README.md"
BLOCK = re.compile(r"(<!-- table: (?P<name>[a-z_]+) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def _seconds(x: float) -> str:
    return f"{x:.2f} s" if x < 10 else f"{x:.0f} s"


def _ratio(x: float) -> str:
    return f"{x:.2g}×" if x < 10 else f"{x:.0f}×"


def paper_table(data: dict[str, Any]) -> str:
    rows = []
    for r in data["results"]:
        ro, fo, paper = r["roilqr"], r["ilqr"], r["paper"]
        rows.append(
            [
                f"{r['problem']} ({r['size']})",
                _seconds(fo["seconds"]) + (" (extrapolated)" if r.get("time_ratio_is_extrapolated") else ""),
                _seconds(ro["seconds"]),
                f"{_ratio(r['time_ratio_fo_over_ro'])} ({paper['ilqr_s']:.0f} s vs {paper['roilqr_s']:.0f} s: {_ratio(paper['ilqr_s'] / paper['roilqr_s'])})",
                f"{fo['identification_dim_last']} vs {ro['identification_dim_last']} ({paper['dim_fo']} vs {paper['dim_ro']})",
                f"{r['cost_ratio_ro_over_fo']:.6f}",
            ]
        )
    return c.table(["problem", "ILQR time", "RO-ILQR time", "ratio (paper)", "ID dim n_x+n_u vs p+n_u (paper)", "cost RO / ILQR"], rows)


def peer_lbfgs(data: dict[str, Any]) -> str:
    rows = []
    for r in data["results"]:
        ro, peer, reach = r["roilqr"], r["lbfgs"], r["lbfgs"]["to_roilqr_cost"]
        rows.append(
            [
                f"{r['problem']} ({r['size']})",
                f"{_seconds(ro['seconds'])}, {ro['one_step_simulations']:,}, {ro['final_cost']:.8g}",
                f"{_seconds(peer['seconds'])}, {peer['one_step_simulations']:,}, {peer['final_cost']:.8g}",
                f"{_seconds(reach['seconds'])}, {reach['one_step_simulations']:,} sims" if reach else "never",
            ]
        )
    header = ["problem", "RO-ILQR: time, one-step sims, cost", "L-BFGS-B: time, sims, cost", "L-BFGS-B to reach RO-ILQR's cost"]
    return c.table(header, rows)


RENDERERS: dict[str, Callable[[dict[str, Any]], str]] = {"paper_table": paper_table, "peer_lbfgs": peer_lbfgs}


def render(name: str, results: Path = c.DEFAULT_OUT) -> str:
    if name not in RENDERERS:
        raise KeyError(f"README names table {name!r}; known: {', '.join(RENDERERS)}")
    return RENDERERS[name](json.loads((results / f"{name}.json").read_text())).rstrip() + "\n"


def synced(text: str, results: Path = c.DEFAULT_OUT) -> str:
    """README text with every marked table rendered afresh from the results."""
    return BLOCK.sub(lambda m: m.group(1) + render(m.group("name"), results) + m.group(4), text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if README.md differs from the results")
    args = parser.parse_args(argv)
    text = README.read_text()
    new = synced(text)
    if args.check:
        if new != text:
            print("README.md's performance tables differ from benchmarks/results/; run python benchmarks/readme_tables.py", file=sys.stderr)
            return 1
        print(f"README.md: {len(BLOCK.findall(text))} tables match benchmarks/results/")
        return 0
    README.write_text(new)
    print(f"README.md: {len(BLOCK.findall(new))} tables rendered from benchmarks/results/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
