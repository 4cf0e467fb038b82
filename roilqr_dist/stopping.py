"""Why a solve stops, and whether a stored stop decision still stands when a run is resumed.

The loop decides after each iteration, before its checkpoint, and the
checkpoint keeps the decision with the rules it was taken under (tol, gtol,
max_iter): a run killed after its last iteration resumes to the same end
instead of iterating again, while a resume that changes the rules reopens it.
"""

from __future__ import annotations

from .config import SolverConfig

# A round of refining (failed check, full-order step, reduced iterations) must gain this share of the gap the
# check predicted, or the loop stops as stalled.
REFINE_PROGRESS = 0.1

# Why a solve stopped; only "converged" is a success.
STOP_MESSAGES = {
    "converged": "certified: the full-order gradient predicts a relative gap below gtol",
    "max_iter": "max_iter iterations were reached before the answer was certified",
    "no admissible step": "no step size of the line search decreased the cost enough (Armijo), even with more "
    "regularisation, and the full-order gradient check failed",
    "regularisation exhausted": "Q_uu + mu I stayed indefinite up to the largest regularisation tried (mu_max, or "
    "MAX_ATTEMPTS raises)",
    "stalled": "the cost stopped decreasing but the full-order gradient check failed: the answer is above the optimum",
}


def resumed_stop(work, cfg: SolverConfig) -> str | None:
    """The stored stop decision, if it still stands under ``cfg``'s stopping rules.

    A ``max_iter`` stop gives way to a larger max_iter; any other stop to a
    changed tol or gtol (``converged`` stands where the stored certificate and
    decrease also pass the new rules).
    """
    if work.stop is None or work.stop_rules is None:
        return None
    tol, gtol, max_iter = work.stop_rules
    if work.stop == "max_iter":
        return "max_iter" if cfg.max_iter <= work.iteration else None
    if (tol, gtol) == (cfg.tol, cfg.gtol):
        return work.stop
    last, cert = work.records[-1], work.certificate
    if work.stop == "converged" and cert is not None and cert.measure <= cfg.gtol:
        return "converged" if last.relative_decrease <= cfg.tol else None
    return None


def no_progress_since_check(previous, cost: float) -> bool:
    """Refining got nowhere: since the last failed check (a Certificate) the cost fell by under a tenth of the gap
    that check predicted, so another round cannot plausibly reach gtol."""
    if previous is None or previous.certified:
        return False
    return 1.0 - cost / previous.cost <= REFINE_PROGRESS * previous.measure
