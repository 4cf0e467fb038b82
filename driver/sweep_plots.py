"""The two plots of a sweep directory (Agg figures, no pyplot, as in :mod:`driver.plots`).

* ``sweep_convergence.png``  cost per iteration, one curve per grid point: the mean
  over its seeds with a +- std band and the min-max range; a solve that stopped
  early carries its final cost forward (the ensemble figure of the paper)
* ``sweep_costs.png``        final cost against each swept field (each seed a dot,
  the mean a line); with no grid, final cost against seed
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from .plots import _save, _style

COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")


def carried(costs: Sequence[Sequence[float]]) -> np.ndarray:
    """Cost histories as one [solves, iterations + 1] array, each carried forward from its last value."""
    width = max((len(c) for c in costs), default=0)
    out = np.full((len(costs), max(width, 1)), np.nan)
    for i, c in enumerate(costs):
        if len(c):
            out[i, : len(c)] = c
            out[i, len(c) :] = c[-1]
    return out


def band(ax, label: str, costs: Sequence[Sequence[float]], colour: str) -> dict[str, list[float]]:
    """Mean +- std and min-max of ``costs`` per iteration on ``ax`` (log y); returns the curves drawn."""
    a = carried([c for c in costs if len(c)])
    if not a.size or np.all(np.isnan(a)):
        return {}
    x = np.arange(a.shape[1])
    mean, std = np.nanmean(a, axis=0), np.nanstd(a, axis=0)
    lo, hi = np.nanmin(a, axis=0), np.nanmax(a, axis=0)
    ax.fill_between(x, lo, hi, color=colour, alpha=0.12, lw=0)
    ax.fill_between(x, np.maximum(mean - std, lo), mean + std, color=colour, alpha=0.3, lw=0)
    ax.semilogy(x, mean, "-", color=colour, lw=1.8, label=f"{label} (n = {a.shape[0]})")
    return {"mean": mean.tolist(), "std": std.tolist(), "min": lo.tolist(), "max": hi.tolist()}


def groups(rows: Sequence[Mapping[str, Any]]) -> dict[str, list[list[float]]]:
    """Cost histories by grid point (label ``k=v, ...``; ``all seeds`` with no grid), failed solves left out."""
    out: dict[str, list[list[float]]] = {}
    for r in rows:
        label = ", ".join(f"{k}={v}" for k, v in r["point"].items()) or "all seeds"
        out.setdefault(label, [])
        if not r.get("error"):
            out[label].append(list(r["costs"]))
    return out


def convergence(rows: Sequence[Mapping[str, Any]], title: str, path) -> Any:
    with _style():
        fig = Figure(figsize=(8, 4.8), layout="constrained")
        ax = fig.subplots()
        for i, (label, costs) in enumerate(groups(rows).items()):
            band(ax, label, costs, COLOURS[i % len(COLOURS)])
        ax.set_xlabel("iteration (0: initial guess)")
        ax.set_ylabel("cost J")
        ax.grid(True, which="both", alpha=0.3)
        ax.xaxis.get_major_locator().set_params(integer=True)
        if ax.lines:
            ax.legend(title="mean; band +- std, light: min-max over seeds", fontsize=8.5, title_fontsize=8.5)
        fig.suptitle(f"{title}: convergence over the seeds")
        return _save(fig, path)


def final_costs(rows: Sequence[Mapping[str, Any]], keys: Sequence[str], title: str, path) -> Any:
    keys = list(keys) or ["seed"]
    ok = [r for r in rows if not r.get("error")]
    with _style():
        fig = Figure(figsize=(4.2 * len(keys) + 0.8, 4), layout="constrained")
        axes = np.atleast_1d(fig.subplots(1, len(keys)))
        for ax, key in zip(axes, keys, strict=True):
            values = [r["seed"] if key == "seed" else r["point"][key] for r in ok]
            levels = list(dict.fromkeys(map(str, values)))
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
            xs = np.array(values, float) if numeric else np.array([levels.index(str(v)) for v in values], float)
            ys = np.array([r["final_cost"] for r in ok])
            ax.semilogy(xs, ys, "o", color=COLOURS[0], ms=4, alpha=0.6)
            if key != "seed" and len(xs):
                centres = sorted(set(xs.tolist()))
                ax.semilogy(centres, [ys[xs == c].mean() for c in centres], "-", color=COLOURS[1], lw=1.5)
            if not numeric:
                ax.set_xticks(range(len(levels)), levels, rotation=20)
            ax.set_xlabel(key)
            ax.set_ylabel("final cost J")
            ax.grid(True, which="both", alpha=0.3)
        fig.suptitle(f"{title}: final cost" + (" (line: mean over seeds)" if keys != ["seed"] else ""))
        return _save(fig, path)


def draw(store, result) -> None:
    """Both plots of a finished sweep into its directory."""
    title = f"{result.spec.problem}, {len(result.rows)} solves"
    convergence(result.rows, title, store / "sweep_convergence.png")
    final_costs(result.rows, [k for k, _ in result.spec.grid], title, store / "sweep_costs.png")


__all__ = ["band", "carried", "convergence", "draw", "final_costs", "groups"]
