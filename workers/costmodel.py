"""How big a work unit should be: a cost model fitted to what the pool measures.

A phase is R rows (one-step simulations of one state, or for the line search one
closed-loop candidate of T steps) that may be cut into at most G units (granules:
T x pairs for the perturbations, E candidates for the line search).  A unit of r
rows costs ``c + r s`` worker-seconds: c the per-call overhead (an empty actor
call's round trip, measured at start), s the per-row time of the phase (the
median over its finished units, refreshed every iteration).  Units are sized so
that the overhead stays under ``overhead_share`` (5 %) of the phase's work,
U <= share R s / c, while every worker gets work (U >= W) and dynamic hand-out
has a few units per worker to even out a slow node (U <= ``per_worker`` W).

Pure Python: ``benchmarks/scaling.py`` uses the same model to predict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class CostModel:
    overhead_s: float = 7e-4  # per call; replaced by the pool's measurement
    overhead_share: float = 0.05
    per_worker: int = 4
    row_s: dict[str, float] = field(default_factory=dict)  # phase -> seconds per row

    def observe(self, phase: str, durations: tuple[tuple[int, float], ...] | list[tuple[int, float]]) -> None:
        """Refit the per-row time of ``phase`` from (rows, seconds) of its finished units."""
        samples = sorted(max(d - self.overhead_s, 0.0) / r for r, d in durations if r > 0)
        if samples:
            self.row_s[phase] = samples[len(samples) // 2]

    def units(self, phase: str, rows: int, workers: int, granules: int, row_s: float | None = None) -> int:
        """How many units to cut a phase of ``rows`` rows into (1..granules)."""
        workers, granules = max(1, workers), max(1, granules)
        if workers == 1:
            return 1  # nothing to balance: one call
        best = self.per_worker * workers
        s = self.row_s.get(phase) if row_s is None else row_s
        if s is not None and self.overhead_s > 0:
            best = min(best, int(self.overhead_share * rows * s / self.overhead_s))
        return max(1, min(granules, max(workers, best)))

    def predict(self, phase: str, rows: int, workers: int, granules: int, row_s: float | None = None) -> float:
        """Predicted wall seconds of a phase on ``workers`` workers (equal units, dynamic hand-out)."""
        s = self.row_s.get(phase, 0.0) if row_s is None else row_s
        u = self.units(phase, rows, workers, granules, s)
        rounds = math.ceil(u / max(1, workers))
        return rounds * (self.overhead_s + math.ceil(rows / u) * s)


def split(n: int, parts: int) -> list[range]:
    """``range(n)`` as ``parts`` (at most n) contiguous, non-empty, nearly equal runs."""
    parts = max(1, min(parts, n))
    bounds = [round(i * n / parts) for i in range(parts + 1)]
    return [range(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


__all__ = ["CostModel", "split"]
