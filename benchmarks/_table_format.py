"""How the generated tables write numbers (benchmarks/readme_tables.py and its renderers): one owner for rounding."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any


def seconds(x: float) -> str:
    return f"{x:.2f} s" if x < 10 else f"{x:.0f} s"


def ratio(x: float) -> str:
    return f"{x:.2g}×" if x < 10 else f"{x:.0f}×"


def sig(x: float, digits: int = 3) -> str:
    """``digits`` significant figures, never in exponent form (129.7 -> 130, 42.89 -> 42.9)."""
    if x == 0:
        return "0"
    places = digits - 1 - math.floor(math.log10(abs(x)))
    return f"{round(x, places):.{max(places, 0)}f}"


def integer(x: float) -> str:
    """An integer with a space between thousands, as the tables write them (667 017)."""
    return f"{round(x):,}".replace(",", " ")


def mcell(x: float) -> str:
    """Cell updates per second in millions: three significant figures, whole numbers (1 680, 27)."""
    m = x / 1e6
    return integer(float(sig(m)) if m >= 100 else m)


def span(values: list[float], fmt: Callable[[float], str]) -> str:
    lo, hi = fmt(min(values)), fmt(max(values))
    return lo if lo == hi else f"{lo}–{hi}"


def size(problem: str, overrides: dict[str, Any], n_x: int | None = None) -> str:
    """``allen_cahn 20×20``, ``allen_cahn 16×16×16``, ``burgers, 100 nodes`` or just the name."""
    if "N" in overrides:
        return f"{problem} " + "×".join([str(overrides["N"])] * int(overrides.get("dim", 2)))
    return f"{problem}, {n_x} nodes" if n_x else problem


def load_line(info: dict[str, Any]) -> str:
    start, end = info.get("load_average_at_start"), info.get("load_average_at_end")
    return (
        f"1-minute load average {start[0]:.1f} at the start, {end[0]:.1f} at the end"
        if start and end
        else "load average not recorded"
    )
