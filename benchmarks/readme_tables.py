"""The performance tables of the docs, generated from the committed results in benchmarks/results/.

A table in docs/performance.md (or any other page in ``PAGES``) sits between ``<!-- table: NAME -->``
and ``<!-- end table -->``; its rows are rendered here from a result file in ``benchmarks/results/``
(``RENDERERS`` maps NAME to the file's stem and a renderer; one file may feed several tables), so
the pages cannot drift from the measurements (``tests/test_readme_tables.py`` checks it). Figures
are rounded here as the tables show them; the prose around a table cites its columns, not numbers.

    python benchmarks/readme_tables.py           # rewrite the tables in every page
    python benchmarks/readme_tables.py --check   # exit 1 if a page differs from the results
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import _table_format as fmt
from _speed_tables import (
    checkpoint_cost,
    compile_cost,
    default_problems,
    large_problem,
    roofline,
    scaling,
    simulator,
    store_overhead,
)

import _common as c

#: The page that carries the measured tables.
PERFORMANCE = c.ROOT / "docs" / "performance.md"


def pages() -> list[Path]:
    """The pages whose ``<!-- table: NAME -->`` blocks are rendered: the README and every page under docs/."""
    return [c.ROOT / "README.md", *sorted((c.ROOT / "docs").glob("*.md"))]


BLOCK = re.compile(r"(<!-- table: (?P<name>[a-z_]+) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def paper_table(data: dict[str, Any]) -> str:
    rows = []
    for r in data["results"]:
        ro, fo, paper = r["roilqr"], r["ilqr"], r["paper"]
        rows.append(
            [
                f"{r['problem']} ({r['size']})",
                fmt.seconds(fo["seconds"]) + (" (extrapolated)" if r.get("time_ratio_is_extrapolated") else ""),
                fmt.seconds(ro["seconds"]),
                f"{fmt.ratio(r['time_ratio_fo_over_ro'])} ({paper['ilqr_s']:.0f} s vs {paper['roilqr_s']:.0f} s: "
                f"{fmt.ratio(paper['ilqr_s'] / paper['roilqr_s'])})",
                f"{fo['identification_dim_last']} vs {ro['identification_dim_last']} ({paper['dim_fo']} vs "
                f"{paper['dim_ro']})",
                f"{r['cost_ratio_ro_over_fo']:.6f}",
                fmt.seconds(fo["seconds_per_iteration"]),
            ]
        )
    header = [
        "problem",
        "ILQR time",
        "RO-ILQR time",
        "ratio (paper)",
        "ID dim n_x+n_u vs p+n_u (paper)",
        "cost RO / ILQR",
        "ILQR time per iteration",
    ]
    return c.table(header, rows)


def peer_lbfgs(data: dict[str, Any]) -> str:
    rows = []
    for r in data["results"]:
        ro, peer, reach = r["roilqr"], r["lbfgs"], r["lbfgs"]["to_roilqr_cost"]
        rows.append(
            [
                f"{r['problem']} ({r['size']})",
                f"{fmt.seconds(ro['seconds'])}, {ro['one_step_simulations']:,}, {ro['final_cost']:.8g}",
                f"{fmt.seconds(peer['seconds'])}, {peer['one_step_simulations']:,}, {peer['final_cost']:.8g}",
                f"{fmt.seconds(reach['seconds'])}, {reach['one_step_simulations']:,} sims" if reach else "never",
                (
                    f"{fmt.ratio(reach['seconds'] / ro['seconds'])}, "
                    f"{fmt.ratio(reach['one_step_simulations'] / ro['one_step_simulations'])}, "
                    if reach
                    else "–, –, "
                )
                + fmt.ratio(peer["seconds"] / ro["seconds"]),
                f"{r['roilqr_gap_to_lbfgs']:.1e}",
            ]
        )
    header = [
        "problem",
        "RO-ILQR: time, one-step sims, cost",
        "L-BFGS-B: time, sims, cost",
        "L-BFGS-B to reach RO-ILQR's cost",
        "L-BFGS-B / RO-ILQR: time and sims to reach, whole run",
        "RO-ILQR above (relative)",
    ]
    return c.table(header, rows)


def limits(data: dict[str, Any]) -> str:
    rows = []
    for r in data["results"]:
        lim, ro, free, peer = r["limits"], r["roilqr"], r["unbounded"], r["lbfgs"]
        sizes = {k: v for k, v in data["settings"]["cases"][r["case"]][1].items() if k not in ("u_min", "u_max")}
        if lim.get("u_min") is not None and lim.get("u_max") is not None and lim["u_min"] == -lim["u_max"]:
            box = f"±{lim['u_max']:g}"
        else:
            box = ", ".join(f"{k} = {lim[k]:g}" for k in ("u_min", "u_max") if lim.get(k) is not None)
        extra_ms = 1e3 * (ro["backward_seconds"] / ro["iterations"] - free["backward_seconds"] / free["iterations"])
        rows.append(
            [
                f"{fmt.size(r['case'], sizes)}, {box}",
                r["init"],
                f"{ro['cost']:.7g}",
                f"{peer['cost']:.7g}",
                f"{r['gap']:.1e}",
                f"{100 * ro['clamped'] / ro['controls']:.0f}%",
                f"{ro['iterations']} / {peer['iterations']}",
                f"{fmt.sig(ro['seconds'], 2)} s / {fmt.sig(peer['seconds'], 2 if peer['seconds'] < 10 else 3)} s",
                f"{r['time_ratio']:.2f} ({r['time_ratio_per_iteration']:.2f})",
                str(free["iterations"]),
                f"{extra_ms:+.1f} ms",
            ]
        )
    header = [
        "problem, limits",
        "guess",
        "RO-ILQR cost",
        "L-BFGS-B cost",
        "RO-ILQR above",
        "clamped",
        "iterations (RO-ILQR / L-BFGS-B)",
        "time RO-ILQR / L-BFGS-B",
        "time bounded / unbounded RO-ILQR (per iteration)",
        "unbounded RO-ILQR iterations",
        "backward pass, bounded − unbounded (per iteration)",
    ]
    return c.table(header, rows) + f"\n\n{fmt.load_line(data['machine'])}."


Renderer = Callable[[dict[str, Any]], str]


def _control_tables(data: dict[str, Any]) -> str:
    """benchmarks/control.py renders its own two tables (plant cost per mode, seconds per replan)."""
    import control as control_benchmark  # benchmarks/control.py, on the path beside this script

    return control_benchmark.tables(data)


#: Block name -> (result file stem in benchmarks/results/, renderer); one JSON may feed several tables.
RENDERERS: dict[str, tuple[str, Renderer]] = {
    "paper_table": ("paper_table", paper_table),
    "peer_lbfgs": ("peer_lbfgs", peer_lbfgs),
    "limits": ("limits", limits),
    "simulator": ("simulator", simulator),
    "compile_cost": ("simulator", compile_cost),
    "large_problem": ("large_problem", large_problem),
    "default_problems": ("large_problem", default_problems),
    "store_overhead": ("store_overhead", store_overhead),
    "checkpoint_cost": ("checkpoint_cost", checkpoint_cost),
    "scaling": ("scaling", scaling),
    "roofline": ("roofline", roofline),
    "control": ("control", _control_tables),
}


def render(name: str, results: Path = c.DEFAULT_OUT) -> str:
    if name not in RENDERERS:
        raise KeyError(f"a page names table {name!r}; known: {', '.join(RENDERERS)}")
    stem, renderer = RENDERERS[name]
    return renderer(json.loads((results / f"{stem}.json").read_text())).rstrip() + "\n"


def synced(text: str, results: Path = c.DEFAULT_OUT) -> str:
    """A page's text with every marked table rendered afresh from the results."""
    return BLOCK.sub(lambda m: m.group(1) + render(m.group("name"), results) + m.group(4), text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if a page differs from the results")
    args = parser.parse_args(argv)
    stale = []
    for page in pages():
        text = page.read_text()
        new = synced(text)
        name, count = page.relative_to(c.ROOT), len(BLOCK.findall(text))
        if new == text:
            print(f"{name}: {count} tables match benchmarks/results/")
        elif args.check:
            stale.append(str(name))
        else:
            page.write_text(new)
            print(f"{name}: {count} tables rendered from benchmarks/results/")
    if stale:
        print(
            f"{', '.join(stale)}: performance tables differ from benchmarks/results/; run python "
            "benchmarks/readme_tables.py",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
