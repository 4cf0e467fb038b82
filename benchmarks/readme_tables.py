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
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import _common as c

#: The page that carries the measured tables.
PERFORMANCE = c.ROOT / "docs" / "performance.md"


def pages() -> list[Path]:
    """The pages whose ``<!-- table: NAME -->`` blocks are rendered: the README and every page under docs/."""
    return [c.ROOT / "README.md", *sorted((c.ROOT / "docs").glob("*.md"))]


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
                f"{_ratio(r['time_ratio_fo_over_ro'])} ({paper['ilqr_s']:.0f} s vs {paper['roilqr_s']:.0f} s: "
                f"{_ratio(paper['ilqr_s'] / paper['roilqr_s'])})",
                f"{fo['identification_dim_last']} vs {ro['identification_dim_last']} ({paper['dim_fo']} vs "
                f"{paper['dim_ro']})",
                f"{r['cost_ratio_ro_over_fo']:.6f}",
                _seconds(fo["seconds_per_iteration"]),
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
                f"{_seconds(ro['seconds'])}, {ro['one_step_simulations']:,}, {ro['final_cost']:.8g}",
                f"{_seconds(peer['seconds'])}, {peer['one_step_simulations']:,}, {peer['final_cost']:.8g}",
                f"{_seconds(reach['seconds'])}, {reach['one_step_simulations']:,} sims" if reach else "never",
                (
                    f"{_ratio(reach['seconds'] / ro['seconds'])}, "
                    f"{_ratio(reach['one_step_simulations'] / ro['one_step_simulations'])}, "
                    if reach
                    else "–, –, "
                )
                + _ratio(peer["seconds"] / ro["seconds"]),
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


def _sig(x: float, digits: int = 3) -> str:
    """``digits`` significant figures, never in exponent form (129.7 -> 130, 42.89 -> 42.9)."""
    if x == 0:
        return "0"
    places = digits - 1 - math.floor(math.log10(abs(x)))
    return f"{round(x, places):.{max(places, 0)}f}"


def _int(x: float) -> str:
    """An integer with a space between thousands, as the tables write them (667 017)."""
    return f"{round(x):,}".replace(",", " ")


def _mcell(x: float) -> str:
    """Cell updates per second in millions: three significant figures, whole numbers (1 680, 27)."""
    m = x / 1e6
    return _int(float(_sig(m)) if m >= 100 else m)


def _span(values: list[float], fmt: Callable[[float], str]) -> str:
    lo, hi = fmt(min(values)), fmt(max(values))
    return lo if lo == hi else f"{lo}–{hi}"


def _size(problem: str, overrides: dict[str, Any], n_x: int | None = None) -> str:
    """``allen_cahn 20×20``, ``allen_cahn 16×16×16``, ``burgers, 100 nodes`` or just the name."""
    if "N" in overrides:
        return f"{problem} " + "×".join([str(overrides["N"])] * int(overrides.get("dim", 2)))
    return f"{problem}, {n_x} nodes" if n_x else problem


def _load(info: dict[str, Any]) -> str:
    start, end = info.get("load_average_at_start"), info.get("load_average_at_end")
    return (
        f"1-minute load average {start[0]:.1f} at the start, {end[0]:.1f} at the end"
        if start and end
        else "load average not recorded"
    )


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
                f"{_size(r['case'], sizes)}, {box}",
                r["init"],
                f"{ro['cost']:.7g}",
                f"{peer['cost']:.7g}",
                f"{r['gap']:.1e}",
                f"{100 * ro['clamped'] / ro['controls']:.0f}%",
                f"{ro['iterations']} / {peer['iterations']}",
                f"{_sig(ro['seconds'], 2)} s / {_sig(peer['seconds'], 2 if peer['seconds'] < 10 else 3)} s",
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
    return c.table(header, rows) + f"\n\n{_load(data['machine'])}."


def _simulator_row_label(r: dict[str, Any]) -> str:
    name, _, opts = r["problem"].partition(":")
    overrides = dict(kv.split("=") for kv in opts.split(",")) if opts else {}
    return _size(name, overrides, None if overrides else r["n_x"])


def simulator(data: dict[str, Any]) -> str:
    """Ranges over the batches of at least 16; a ratio of 0.5 or more (half a streaming copy) in bold."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in data["results"]:
        groups.setdefault(r["problem"], []).append(r)
    rows = []
    for runs in groups.values():
        big = [r for r in runs if r["batch"] >= 16]
        ratio = _span([r["compiled"]["ratio_to_limit"] for r in big], lambda x: f"{x:.2f}")
        originals = [r["original"]["ratio_to_limit"] for r in big if r.get("original")]
        rows.append(
            [
                _simulator_row_label(runs[0]),
                _span([r["compiled"]["cell_updates_per_s"] for r in big], _mcell),
                f"**{ratio}**" if min(r["compiled"]["ratio_to_limit"] for r in big) >= 0.5 else ratio,
                _span([r["numpy"]["cell_updates_per_s"] for r in big], _mcell),
                _span([r["numpy"]["ratio_to_limit"] for r in big], lambda x: f"{x:.2f}"),
                _span(originals, lambda x: f"{x:.2f}") if originals else "–",
                _span([r["copy_gb_per_s"] for r in big], lambda x: f"{x:.0f}"),
                _span([r["speedup_vs_numpy"] for r in runs], lambda x: _sig(x, 2)) + "×",
            ]
        )
    header = [
        "simulator",
        "compiled Mcell/s",
        "ratio to the copy limit",
        "numpy Mcell/s",
        "ratio",
        "first kernels, ratio",
        "copy probe GB/s",
        "compiled / numpy, every batch",
    ]
    return c.table(header, rows) + f"\n\n{_load(data['machine'])}."


def compile_cost(data: dict[str, Any]) -> str:
    rows = []
    for backend, label in (
        ("ray", "`roilqr run burgers` (embedded Ray, 2 workers)"),
        ("serial", "`roilqr run burgers --backend serial`"),
    ):
        s = data["compile_cost"][backend]["summary"]
        rows.append(
            [
                label,
                f"{_sig(s['cold_s'])} s",
                f"{_sig(s['warm_best_s'])} s",
                f"{_sig(s['numpy_best_s'])} s",
                f"{s['warm_minus_numpy_s']:+.2f} s",
            ]
        )
    return c.table(["command", "empty cache", "cache warm", "`--set kernel=numpy`", "warm − numpy"], rows)


def large_problem(data: dict[str, Any]) -> str:
    serial = {r["label"]: r["final_cost"] for r in data["large"] if r["backend"] == "serial"}
    rows = []
    for r in data["large"]:
        ray = r["backend"] == "ray"
        base = serial.get(r["label"])
        if not ray or base is None:
            same = "–"
        else:
            same = "yes" if r["final_cost"] == base else f"no ({abs(r['final_cost'] / base - 1):.0e} apart)"
        modes = _span(r["modes"], str)
        rows.append(
            [
                r["label"].replace("x", "×"),
                f"Ray, {r['workers']} workers" if ray else r["backend"],
                f"{_sig(r['seconds'])} s",
                "(workers)" if ray else f"{_sig(r['driver_cpu_seconds'])} s",
                f"{r['iterations']}, {r['stop_reason']}",
                _int(r["final_cost"]),
                modes,
                f"{r['peak_tree_rss_gb']:.2f} GB",
                f"{r['estimate_gb']:.2f} GB" + (" (driver)" if ray else ""),
                f"{r['load_average'][0]:.1f}",
                same,
            ]
        )
    header = [
        "problem",
        "backend",
        "solver time",
        "driver CPU",
        "iterations",
        "final cost",
        "modes",
        "peak RSS (process tree)",
        "estimate",
        "load average",
        "final cost bit-identical to serial",
    ]
    return c.table(header, rows) + f"\n\nMachine: {data['machine']['cores']} cores, {data['machine']['memory_gb']} GB."


def default_problems(data: dict[str, Any]) -> str:
    rows = []
    for r in data["defaults"] + data["n256"]:
        rows.append(
            [
                r["label"].replace("x", "×"),
                f"{_sig(r['compiled_seconds'])} s vs {_sig(r['numpy_seconds'])} s",
                f"{r['speedup']:.2f}×",
                f"{r['compiled_cpu_seconds']:.2f} s vs {r['numpy_cpu_seconds']:.2f} s",
                f"{r['numpy_cpu_seconds'] / r['compiled_cpu_seconds']:.2f}×",
                f"best of {r['repeats']}" if r["repeats"] > 1 else "one run",
                "yes" if r["same_result"] else "**no**",
            ]
        )
    header = [
        "problem",
        "solver time, compiled vs numpy",
        "speed-up",
        "CPU, compiled vs numpy",
        "CPU ratio",
        "runs",
        "same result, compiled and numpy",
    ]
    return c.table(header, rows)


def store_overhead(data: dict[str, Any]) -> str:
    s, o, reps = data["summary"], data["overhead"], data["settings"]["repeats"]
    rows = []
    for key, label, per in (
        ("local", "local disk", o["write_ms_per_file_local"]),
        ("s3", data["settings"]["store"].replace("moto_server", "S3 (moto server)"), o["write_ms_per_object_s3"]),
    ):
        t = s[key]
        rows.append(
            [
                label,
                f"{_sig(t['wall_seconds']['median'])} s",
                f"{_sig(t['wall_seconds']['best'])} s",
                t["writes"],
                f"{t['bytes'] / 1e6:.2f} MB",
                f"{per:.0f} ms",
            ]
        )
    header = [
        "results written to",
        f"run, median of {reps}",
        f"best of {reps}",
        "writes",
        "written",
        "per write (median)",
    ]
    return (
        c.table(header, rows)
        + f"\n\nS3 / local: {100 * (o['wall_ratio'] - 1):+.1f} % wall time (medians); {_load(data['machine'])}."
    )


def checkpoint_cost(data: dict[str, Any]) -> str:
    """Per problem: solver time, and per writer the seconds the solver waited for it (share of the solver time)."""
    writers = ("npz, local", "npz, s3", "json, local", "json, s3")
    rows = []
    for r in data["runs"]:
        w = r["writers"]
        cells = [_size(r["problem"], r["sets"], r["n_x"]), r["iterations"], _seconds(r["solver_seconds"])]
        cells += [f"{_seconds(w[k]['seconds_blocked'])} ({100 * w[k]['share_of_solver']:.2f} %)" for k in writers]
        cells.append(", ".join(f"{100 * w[k]['writing_share_of_solver']:.2f} %" for k in ("npz, local", "npz, s3")))
        mb = [sum(w[k]["bytes_per_save"]) / len(w[k]["bytes_per_save"]) / 1e6 for k in ("npz, local", "json, local")]
        cells.append(f"{mb[0]:.1f} / {mb[1]:.0f} MB")
        rows.append(cells)
    header = ["problem", "iterations", "solver"]
    header += [f"waited: {k}" for k in writers] + ["npz writing (background): local, s3", "per save: npz / json"]
    return c.table(header, rows) + f"\n\n{_load(data['machine'])}."


Renderer = Callable[[dict[str, Any]], str]


def scaling(data: dict[str, Any]) -> str:
    """Measured s/iteration beside the cost model's prediction, and the model's speed-up for W = 1 .. 64."""
    measured = []
    for case in data["results"]:
        cells = [case["case"]]
        for r in case["rows"]:
            cell = f"{r['seconds_per_iteration']:.3g}"
            if r["backend"] == "ray":
                cell += (
                    f" ({r['predicted_seconds_per_iteration']:.3g}); util. "
                    f"{min(r['utilisation'].values()):.2f}–{max(r['utilisation'].values()):.2f}"
                )
            cells.append(cell)
        cells.append("yes" if all(r.get("bit_identical_to_serial", True) for r in case["rows"]) else "**no**")
        measured.append(cells)
    workers = [r["workers"] for r in data["results"][0]["rows"]]
    head = (
        ["case"]
        + ["serial" if w == 0 else f"{w} worker{'s' if w > 1 else ''} (model)" for w in workers]
        + ["same bits as serial"]
    )
    predicted_w = [p["workers"] for p in data["results"][0]["predicted"]]
    model = [
        [case["case"]] + [f"{p['speedup']:.2g}× / {p['efficiency_vs_1']:.2f}" for p in case["predicted"]]
        for case in data["results"]
    ]
    return "\n\n".join(
        [
            c.table(head, measured),
            c.table(["model: speed-up / efficiency"] + [f"W = {w}" for w in predicted_w], model),
            _load(data["machine"]),
        ]
    )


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
