"""Per-iteration progress: a live line on a terminal, plain log lines elsewhere."""

from __future__ import annotations

import sys
import time
from typing import TextIO

from roilqr_dist.solver import IterationRecord


class Progress:
    """Prints one line per iteration; on a TTY it also shows a bar of max_iter."""

    def __init__(self, problem: str, max_iter: int, quiet: bool = False, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stdout
        self.quiet = quiet
        self.tty = self.stream.isatty()
        self.max_iter = max_iter
        self.problem = problem
        self.started = time.perf_counter()

    def _emit(self, text: str) -> None:
        if self.quiet:
            return
        if not self.tty:
            text = f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {text}"
        print(text, file=self.stream, flush=True)

    def note(self, text: str) -> None:
        """One line about the run before it starts (e.g. the initial guess was projected into the limits)."""
        self._emit(f"{self.problem}: {text}")

    def start(self, initial_cost: float | None, backend: str, workers: int) -> None:
        cost = "" if initial_cost is None else f" initial cost {initial_cost:.6e}"
        live = f", workers {workers} live" if backend == "ray" else ""
        self._emit(f"{self.problem}: backend {backend}{live}{cost}")
        self._emit(
            f"{'iter':>4} {'cost':>13} {'rel.decr':>9} {'modes':>5} {'step':>8} {'mu':>8} {'clamped':>7} {'live':>7} "
            f"{'sec':>7} {'check':>9}"
        )

    def iteration(self, record: IterationRecord) -> None:
        seconds = sum(record.seconds.values())
        line = (
            f"{record.iteration:>4d} {record.cost:>13.6e} {record.relative_decrease:>9.2e} {record.modes:>5d} "
            f"{record.step:>8.4g} {record.mu:>8.1e} {record.clamped:>7d} {record.workers:>7d} {seconds:>7.3f} "
            f"{self._check(record):>9}"
        )
        if self.tty:
            done = min(record.iteration + 1, self.max_iter)
            width = 20
            filled = int(width * done / max(self.max_iter, 1))
            line += f"  [{'#' * filled}{'.' * (width - filled)}] {done}/{self.max_iter}"
        self._emit(line)

    @staticmethod
    def _check(record: IterationRecord) -> str:
        """The full-order check of the iteration: its predicted gap, ok / refined, or blank when none ran."""
        if record.certificate is None:
            return ""
        verdict = "ok" if record.certified else "ref" if record.refine_step > 0 else "no"
        return f"{record.certificate:.1e} {verdict}"

    def finish(
        self, final_cost: float, initial_cost: float, iterations: int, reason: str, seconds: float, out_dir,
        certificate=None,
    ) -> None:  # fmt: skip
        """The last line: why the loop stopped, with the certificate's verdict (``roilqr_dist.certificate``)."""
        if reason == "converged" and certificate is not None:
            why = f"converged (certified: {certificate.describe()})"
        elif certificate is not None and certificate.cost == final_cost:
            why = f"{reason} (NOT certified: {certificate.describe()}; the answer is above the optimum)"
        else:
            why = f"{reason} (not certified: no full-order check at the final controls)"
        self._emit(
            f"{self.problem}: {why} after {iterations} iterations, cost {initial_cost:.6e} -> {final_cost:.6e} "
            f"({final_cost / initial_cost:.3%} of initial), solver {seconds:.2f} s"
            + (f"; results in {out_dir}" if out_dir is not None else "")
        )
