"""Renderers of the speed tables (simulator kernels, large problems, stores, checkpoints, scaling) for readme_tables.py.

Each takes a result file of benchmarks/results/ as loaded JSON and returns the
Markdown rows the docs show; readme_tables.RENDERERS maps the pages' table names
to them.
"""

from __future__ import annotations

from typing import Any

import _table_format as fmt

import _common as c


def _simulator_row_label(r: dict[str, Any]) -> str:
    name, _, opts = r["problem"].partition(":")
    overrides = dict(kv.split("=") for kv in opts.split(",")) if opts else {}
    return fmt.size(name, overrides, None if overrides else r["n_x"])


def simulator(data: dict[str, Any]) -> str:
    """Ranges over the batches of at least 16; a ratio of 0.5 or more (half a streaming copy) in bold."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in data["results"]:
        groups.setdefault(r["problem"], []).append(r)
    rows = []
    for runs in groups.values():
        big = [r for r in runs if r["batch"] >= 16]
        ratio = fmt.span([r["compiled"]["ratio_to_limit"] for r in big], lambda x: f"{x:.2f}")
        originals = [r["original"]["ratio_to_limit"] for r in big if r.get("original")]
        rows.append(
            [
                _simulator_row_label(runs[0]),
                fmt.span([r["compiled"]["cell_updates_per_s"] for r in big], fmt.mcell),
                f"**{ratio}**" if min(r["compiled"]["ratio_to_limit"] for r in big) >= 0.5 else ratio,
                fmt.span([r["numpy"]["cell_updates_per_s"] for r in big], fmt.mcell),
                fmt.span([r["numpy"]["ratio_to_limit"] for r in big], lambda x: f"{x:.2f}"),
                fmt.span(originals, lambda x: f"{x:.2f}") if originals else "–",
                fmt.span([r["copy_gb_per_s"] for r in big], lambda x: f"{x:.0f}"),
                fmt.span([r["speedup_vs_numpy"] for r in runs], lambda x: fmt.sig(x, 2)) + "×",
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
    return c.table(header, rows) + f"\n\n{fmt.load_line(data['machine'])}."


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
                f"{fmt.sig(s['cold_s'])} s",
                f"{fmt.sig(s['warm_best_s'])} s",
                f"{fmt.sig(s['numpy_best_s'])} s",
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
        modes = fmt.span(r["modes"], str)
        rows.append(
            [
                r["label"].replace("x", "×"),
                f"Ray, {r['workers']} workers" if ray else r["backend"],
                f"{fmt.sig(r['seconds'])} s",
                "(workers)" if ray else f"{fmt.sig(r['driver_cpu_seconds'])} s",
                f"{r['iterations']}, {r['stop_reason']}",
                fmt.integer(r["final_cost"]),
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
                f"{fmt.sig(r['compiled_seconds'])} s vs {fmt.sig(r['numpy_seconds'])} s",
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
                f"{fmt.sig(t['wall_seconds']['median'])} s",
                f"{fmt.sig(t['wall_seconds']['best'])} s",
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
        + f"\n\nS3 / local: {100 * (o['wall_ratio'] - 1):+.1f} % wall time (medians); {fmt.load_line(data['machine'])}."
    )


def checkpoint_cost(data: dict[str, Any]) -> str:
    """Per problem: solver time, and per writer the seconds the solver waited for it (share of the solver time)."""
    writers = ("npz, local", "npz, s3", "json, local", "json, s3")
    rows = []
    for r in data["runs"]:
        w = r["writers"]
        cells = [fmt.size(r["problem"], r["sets"], r["n_x"]), r["iterations"], fmt.seconds(r["solver_seconds"])]
        cells += [f"{fmt.seconds(w[k]['seconds_blocked'])} ({100 * w[k]['share_of_solver']:.2f} %)" for k in writers]
        cells.append(", ".join(f"{100 * w[k]['writing_share_of_solver']:.2f} %" for k in ("npz, local", "npz, s3")))
        mb = [sum(w[k]["bytes_per_save"]) / len(w[k]["bytes_per_save"]) / 1e6 for k in ("npz, local", "json, local")]
        cells.append(f"{mb[0]:.1f} / {mb[1]:.0f} MB")
        rows.append(cells)
    header = ["problem", "iterations", "solver"]
    header += [f"waited: {k}" for k in writers] + ["npz writing (background): local, s3", "per save: npz / json"]
    return c.table(header, rows) + f"\n\n{fmt.load_line(data['machine'])}."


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
            fmt.load_line(data["machine"]),
        ]
    )


def roofline(data: dict[str, Any]) -> str:
    """benchmarks/roofline.py: each phase-field kernel against both measured limits, and the table's key."""
    rows = [
        [
            fmt.size(r["problem"], r["overrides"]),
            r["batch"],
            r["K"],
            f"{r['working_set_bytes'] / 2**20:.0f} MiB",
            r["flops_per_cell"],
            f"{r['cell_updates_per_s'] / 1e6:.0f}",
            f"{r['gflops_per_s']:.1f}",
            f"{r['stream_bytes_per_s'] / 1e9:.1f} GB/s: {r['bandwidth_bound'] / 1e6:.0f}",
            f"{r['peak_flops_per_s'] / 1e9:.1f} GFlop/s: {r['peak_bound'] / 1e6:.0f}",
            f"{r['ratio_to_bandwidth_bound']:.2f}",
            f"{r['ratio_to_peak_bound']:.2f}",
            f"**{r['ratio_to_roofline']:.2f}** ({r['bound_by']})",
        ]
        + (
            [
                f"{r['formula_cell_updates_per_s'] / 1e6:.0f} ({r['formula_ratio_to_peak_bound']:.2f})",
                f"{r['ratio_to_formula']:.2f}",
            ]
            if "formula_cell_updates_per_s" in r
            else []
        )
        for r in data["results"]
    ]
    formula = all("formula_cell_updates_per_s" in r for r in data["results"])
    header = [
        "problem",
        "B",
        "K",
        "batch in + out",
        "flops / cell",
        "Mcell/s",
        "GFlop/s",
        "bandwidth: bound Mcell/s",
        "peak: bound Mcell/s",
        "/ bandwidth bound",
        "/ peak bound",
        "/ roofline",
    ] + (["formula in L1: Mcell/s (/ peak bound)", "/ formula in L1"] if formula else [])
    llc = data.get("llc_bytes")
    scratch = max(r["scratch_bytes_per_thread"] for r in data["results"])
    key = (
        f"Both limits probed in the same run, interleaved with each kernel, with the kernels' {data['threads']} "
        f"threads: streaming bandwidth = a threaded copy of 2 × {data['stream_bytes'] / 2**21:.0f} MiB; peak = "
        "unfused multiply-adds on register-resident vectors, as the kernels compile. Bandwidth bound = bandwidth / "
        "(16 B / K) per cell and substep: the batch's state in and out, a row's K substeps running in two scratch "
        f"grids ({scratch / 2**20:.0f} MiB a thread"
        + (f", against a {llc / 2**20:.1f} MiB last-level cache" if llc else "")
        + "); peak bound = peak / flops per cell and substep; roofline = the smaller. "
        + (
            "Formula in L1 = the kernel's own per-cell functions over 1024 cells a thread held in the L1 cache "
            "(the same loads, selects and operations; neighbours at ±1, ±64, ±128), timed in the same rounds: "
            "the most its instruction mix reaches with no memory traffic at all. "
            if formula
            else ""
        )
        + f"Best of {data['settings']['repeats']} samples; the counts are in benchmarks/roofline.py."
    )
    return c.table(header, rows) + "\n\n" + key
