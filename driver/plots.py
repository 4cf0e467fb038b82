"""Plots of a results directory, drawn from its files (see driver.artifacts.load).

No pyplot and no global backend: every figure is a ``matplotlib.figure.Figure``
rendered by Agg, so drawing is safe in any process (workers, notebooks, CI).

* ``convergence.png``  cost vs iteration (log scale) and POD modes vs iteration
* ``state.png``        1-D: profiles at several t against the goal;
                       2-D: the field at t = 0, two intermediate steps and T beside the goal
* ``modes.png``        the first four POD modes of the final basis (skipped for the identity basis)
* ``controls.png``     each control against t
* ``evaluation.png``   closed- vs open-loop costs under noise (``roilqr evaluate``)
"""

from __future__ import annotations

import io
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.image
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from .formats import write_bytes
from .storage import open_dir

log = logging.getLogger(__name__)

DPI = 130
STYLE = {
    "font.size": 11,
    "axes.titlesize": 12,
    "axes.labelsize": 11,
    "legend.fontsize": 9.5,
    "xtick.labelsize": 10,
    "ytick.labelsize": 10,
    "figure.titlesize": 13,
    "axes.grid": False,
    "savefig.facecolor": "white",
}
CLOSED, OPEN = "#1f77b4", "#d62728"
LINESTYLES = ("-", "--", "-.", ":")


@contextmanager
def _style() -> Iterator[None]:
    with matplotlib.rc_context(STYLE):
        yield


# zlib level of the PNGs: 1 instead of Pillow's 6 drew the four plots of a burgers run 6-8 % faster here (best
# 0.78 s against 0.84 s, median 0.98 s against 1.04 s, 15 alternating rounds in one process), for files 13 %
# larger (306 KB against 270 KB for the four); the pixels are the same.
PNG_COMPRESS_LEVEL = 1


def _save(fig: Figure, path: Path) -> Path:
    """Render to PNG bytes in one Agg draw and hand them to the one atomic writer.

    ``savefig`` on a figure with a layout engine draws it twice: once with rendering
    disabled, only to run the constrained layout, then for real with the layout off.
    ``Figure.draw`` runs the layout itself before drawing its artists, so one draw at
    the same dpi and face colour writes the same bytes (tests/test_artifacts.py
    compares them with savefig's) in about a tenth less time: a median 0.93 s against
    1.03 s for a burgers run's four plots here, which the CLI waits for at its end.
    A user's rc that crops (``savefig.bbox: tight``) or makes the background
    transparent gets savefig itself, as before.
    """
    buffer = io.BytesIO()
    pil_kwargs = {"compress_level": PNG_COMPRESS_LEVEL}
    if matplotlib.rcParams["savefig.bbox"] is not None or matplotlib.rcParams["savefig.transparent"]:
        fig.savefig(buffer, format="png", dpi=DPI, pil_kwargs=pil_kwargs)
        return write_bytes(path, buffer.getvalue())
    fig.set_dpi(DPI)
    for prop in ("facecolor", "edgecolor"):  # what savefig takes from the rc while it saves
        color = matplotlib.rcParams[f"savefig.{prop}"]
        if not (isinstance(color, str) and color == "auto"):
            getattr(fig, f"set_{prop}")(color)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    matplotlib.image.imsave(buffer, canvas.buffer_rgba(), format="png", origin="upper", dpi=DPI, pil_kwargs=pil_kwargs)
    return write_bytes(path, buffer.getvalue())


def _title(files) -> str:
    shape = getattr(files, "grid_shape", None)
    plane = (
        f" (3-D; images: the plane i = {shape[0] // 2}, rows j, columns k)"
        if shape is not None and len(shape) == 3
        else ""
    )
    return (files.problem or "run") + plane


# ---- convergence ---------------------------------------------------------------


def convergence(files, path: Path) -> Path:
    it = files.iterations
    n = len(it.get("cost", []))
    x = np.arange(n + 1)
    costs = np.concatenate([[files.initial_cost], it["cost"]]) if n else np.array([files.initial_cost])
    with _style():
        fig = Figure(figsize=(10, 4), layout="constrained")
        ax_cost, ax_modes = fig.subplots(1, 2)
        ax_cost.semilogy(x, costs, "o-", color=CLOSED, ms=4, lw=1.5)
        if n:
            rejected = np.flatnonzero(it["step"] == 0) + 1
            if rejected.size:
                ax_cost.semilogy(rejected, costs[rejected], "x", color=OPEN, ms=8, mew=2, label="no admissible step")
                ax_cost.legend()
        ax_cost.set_xlabel("iteration (0: initial guess)")
        ax_cost.set_ylabel("cost J")
        ax_cost.set_title("Cost")
        ax_cost.grid(True, which="both", alpha=0.3)
        if n:
            ax_modes.plot(x[1:], it["modes"], "s-", color="#2ca02c", ms=4, lw=1.5, drawstyle="default")
            lo, hi = int(it["modes"].min()), int(it["modes"].max())
            ax_modes.set_ylim(max(lo - 1 - 0.1 * (hi - lo), 0), hi + 1 + 0.1 * (hi - lo))
            ax_modes.yaxis.get_major_locator().set_params(integer=True)
        else:
            ax_modes.text(0.5, 0.5, "no iterations", ha="center", va="center", transform=ax_modes.transAxes)
        ax_modes.set_xlabel("iteration")
        ax_modes.set_ylabel("modes p")
        ax_modes.set_title("Full-order basis (identity)" if files.basis == "identity" else "POD modes")
        ax_modes.grid(True, alpha=0.3)
        for ax in (ax_cost, ax_modes):
            ax.set_xlim(-0.3, max(n, 1) + 0.3)
            ax.xaxis.get_major_locator().set_params(integer=True)
        fig.suptitle(f"{_title(files)}: convergence")
        return _save(fig, path)


# ---- states --------------------------------------------------------------------


def _times(horizon: int, count: int) -> list[int]:
    return sorted({round(v) for v in np.linspace(0, horizon, count)})


def _field_norm(arrays: list[np.ndarray]) -> tuple[Normalize, str]:
    lo = min(float(np.min(a)) for a in arrays)
    hi = max(float(np.max(a)) for a in arrays)
    if lo < 0 < hi:  # signed fields (phase-field phi in [-1, 1]): symmetric diverging scale
        m = max(-lo, hi)
        return Normalize(-m, m), "RdBu_r"
    if hi <= lo:
        hi = lo + 1.0
    return Normalize(lo, hi), "inferno"


def _field(flat: np.ndarray, shape) -> np.ndarray:
    """A flat state as an image: the grid itself in 2-D, its mid-plane slice (first index N // 2) in 3-D."""
    grid = flat.reshape(shape)
    return grid[shape[0] // 2] if len(shape) == 3 else grid


def _axis_names(shape) -> tuple[str, str]:
    """Grid indices along an image's rows and columns: (i, j) in 2-D; (j, k) for the mid-plane i = N // 2 in 3-D."""
    return ("j", "k") if len(shape) == 3 else ("i", "j")


def _image_row(
    fig: Figure,
    panels: list[tuple[str, np.ndarray]],
    norm: Normalize,
    cmap: str,
    label: str,
    axis_names: tuple[str, str] = ("i", "j"),
) -> None:
    """Images side by side; ``axis_names``: the grid indices along rows and columns (j, k for a 3-D mid-plane)."""
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    image = None
    for ax, (title, data) in zip(axes, panels, strict=True):
        image = ax.imshow(data, norm=norm, cmap=cmap, interpolation="nearest", origin="lower")
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0].set_ylabel(f"{axis_names[0]} (row) \u2192")
    for ax in axes:
        ax.set_xlabel(f"{axis_names[1]} (column) \u2192")
    fig.colorbar(image, ax=list(axes), shrink=0.85, label=label)


def state(files, path: Path) -> Path:
    states, horizon = files.states, files.states.shape[0] - 1
    with _style():
        if files.grid_shape is not None and len(files.grid_shape) in (2, 3):
            times = _times(horizon, 4)
            panels = [(f"t = {t}", _field(states[t], files.grid_shape)) for t in times]
            if files.goal is not None:
                panels.append(("goal", _field(files.goal, files.grid_shape)))
            norm, cmap = _field_norm([p[1] for p in panels])
            fig = Figure(figsize=(2.6 * len(panels) + 1.2, 3.2), layout="constrained")
            _image_row(fig, panels, norm, cmap, "state", _axis_names(files.grid_shape))
        else:
            fig = Figure(figsize=(8, 4.5), layout="constrained")
            ax = fig.subplots()
            coords = files.grid if files.grid is not None else np.arange(states.shape[1])
            times = _times(horizon, 5)
            colours = matplotlib.colormaps["viridis"](np.linspace(0.0, 0.9, len(times)))
            for t, colour in zip(times, colours, strict=True):
                ax.plot(coords, states[t], color=colour, lw=1.8, label=f"t = {t}")
            if files.goal is not None:
                ax.plot(coords, files.goal, "k--", lw=1.8, label="goal")
            ax.set_xlabel("x" if files.grid is not None else "state index")
            ax.set_ylabel("state")
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best", ncols=2)
        fig.suptitle(f"{_title(files)}: final nominal trajectory (cost {files.stage_cost.sum():.4g})")
        return _save(fig, path)


def modes(files, path: Path) -> Path | None:
    if files.Phi is None:
        log.info("modes.png: identity basis (full-order ILQR), no POD modes to plot")
        return None
    if files.Phi.shape[1] == 0:
        log.info("modes.png: the run built no basis (no iterations), no POD modes to plot")
        return None
    shown = files.Phi[:, : min(4, files.Phi.shape[1])]
    with _style():
        if files.grid_shape is not None and len(files.grid_shape) in (2, 3):
            panels = [(f"mode {j + 1}", _field(shown[:, j], files.grid_shape)) for j in range(shown.shape[1])]
            m = float(np.max(np.abs(shown))) or 1.0
            fig = Figure(figsize=(2.6 * len(panels) + 1.2, 3.2), layout="constrained")
            _image_row(fig, panels, Normalize(-m, m), "RdBu_r", "mode value", _axis_names(files.grid_shape))
        else:
            fig = Figure(figsize=(8, 4.5), layout="constrained")
            ax = fig.subplots()
            coords = files.grid if files.grid is not None else np.arange(shown.shape[0])
            for j in range(shown.shape[1]):
                ax.plot(coords, shown[:, j], lw=1.8, label=f"mode {j + 1}")
            ax.axhline(0.0, color="0.5", lw=0.8)
            ax.set_xlabel("x" if files.grid is not None else "state index")
            ax.set_ylabel("mode value")
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best")
        fig.suptitle(f"{_title(files)}: first {shown.shape[1]} of {files.Phi.shape[1]} POD modes of the policy's basis")
        return _save(fig, path)


def controls(files, path: Path) -> Path:
    u = files.controls
    horizon = u.shape[0]
    t = np.arange(horizon + 1)
    with _style():
        fig = Figure(figsize=(8, 4.2), layout="constrained")
        ax = fig.subplots()
        for j, name in enumerate(files.control_names):
            # Dashes cycle too, so controls that coincide (e.g. symmetric T_A = T_B) stay visible.
            style = LINESTYLES[j % len(LINESTYLES)]
            ax.step(t, np.append(u[:, j], u[-1, j]), where="post", lw=2.0, ls=style, label=name)
        ax.axhline(0.0, color="0.5", lw=0.8)
        _draw_limits(ax, files)
        ax.set_xlim(0, horizon)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_xlabel("t (control step; u_t is held on [t, t+1))")
        ax.set_ylabel("control")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", ncols=min(4, len(files.control_names)))
        fig.suptitle(f"{_title(files)}: nominal controls")
        return _save(fig, path)


def _draw_limits(ax, files) -> None:
    """Finite actuator limits as dotted lines (one per distinct value), labelled once per side."""
    for name, bound in (("u_min", getattr(files, "u_min", None)), ("u_max", getattr(files, "u_max", None))):
        if bound is None:
            continue
        values = sorted({float(b) for b in np.asarray(bound) if np.isfinite(b)})
        for i, value in enumerate(values):
            ax.axhline(value, color="black", lw=1.2, ls=":", label=name if i == 0 else None)


def draw_all(files, out_dir) -> list[Path]:
    out_dir = open_dir(out_dir, create=True)
    paths = [convergence(files, out_dir / "convergence.png"), state(files, out_dir / "state.png")]
    mode_path = modes(files, out_dir / "modes.png")
    if mode_path is not None:
        paths.append(mode_path)
    paths.append(controls(files, out_dir / "controls.png"))
    return paths


# ---- evaluation ----------------------------------------------------------------


def evaluation(data: dict[str, Any], path: Path, problem: str = "") -> Path:
    """Box plot of closed- vs open-loop episode costs, and the per-episode ratio (same noise draws)."""
    closed = np.asarray(data["cost_closed_loop"], dtype=float)
    opened = np.asarray(data["cost_open_loop"], dtype=float)
    meta = data.get("meta", {})
    finite_c, finite_o = closed[np.isfinite(closed)], opened[np.isfinite(opened)]
    paired = np.isfinite(closed) & np.isfinite(opened)
    ratio = closed[paired] / opened[paired]
    labels = [
        f"closed loop (feedback)\n{len(finite_c)} finite of {len(closed)}",
        f"open loop (u_bar)\n{len(finite_o)} finite of {len(opened)}",
    ]
    with _style():
        fig = Figure(figsize=(10, 4.2), layout="constrained")
        ax_box, ax_ratio = fig.subplots(1, 2)
        groups = [g if g.size else np.array([np.nan]) for g in (finite_c, finite_o)]
        box = ax_box.boxplot(
            groups,
            patch_artist=True,
            showmeans=True,
            widths=0.5,
            meanprops={"marker": "D", "markerfacecolor": "black", "markeredgecolor": "black", "markersize": 5},
        )
        ax_box.set_xticks([1, 2], labels)
        for patch, colour in zip(box["boxes"], (CLOSED, OPEN), strict=True):
            patch.set_facecolor(colour)
            patch.set_alpha(0.5)
        for median in box["medians"]:
            median.set_color("black")
        ax_box.set_ylabel("episode cost J")
        ax_box.set_title("Episode costs (diamond: mean)")
        ax_box.grid(True, axis="y", alpha=0.3)
        if ratio.size:
            ax_ratio.hist(ratio, bins=min(30, max(5, ratio.size // 2)), color=CLOSED, alpha=0.7, edgecolor="white")
            ax_ratio.axvline(1.0, color=OPEN, lw=1.8, label="1 (no benefit)")
            median = float(np.median(ratio))
            digits = max(4, int(np.ceil(-np.log10(abs(1.0 - median)))) + 2) if median != 1.0 else 4
            ax_ratio.axvline(median, color="black", ls="--", lw=1.5, label=f"median {median:.{min(digits, 12)}f}")
            ax_ratio.legend(loc="best")
            ax_ratio.ticklabel_format(axis="x", useOffset=False)
        else:
            ax_ratio.text(0.5, 0.5, "no episode finite in both", ha="center", va="center", transform=ax_ratio.transAxes)
        ax_ratio.set_xlabel("cost ratio closed / open, per episode")
        ax_ratio.set_ylabel("episodes")
        ax_ratio.set_title(
            f"Same noise, paired: closed loop cheaper in {np.mean(ratio < 1):.0%}" if ratio.size else "Paired ratio"
        )
        ax_ratio.grid(True, axis="y", alpha=0.3)
        sigma = meta.get("noise", "?")
        nominal = meta.get("nominal_cost")
        extra = (
            f", nominal cost (no noise) {nominal:.4g}"
            if isinstance(nominal, (int, float)) and np.isfinite(nominal)
            else ""
        )
        fig.suptitle(
            f"{problem or meta.get('problem', '')}: {len(closed)} episodes, process noise sigma = {sigma:g}{extra}"
            if isinstance(sigma, (int, float))
            else f"{problem or meta.get('problem', '')}: {len(closed)} episodes{extra}"
        )
        return _save(fig, path)
