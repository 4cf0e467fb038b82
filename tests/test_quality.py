"""Solution quality against an independent optimiser: scipy's L-BFGS-B over the whole control sequence.

L-BFGS-B (finite-difference gradients, gtol 1e-10) is run once per problem and
module; every RO-ILQR / ILQR run must end within 0.1 % of its optimum, and not
more than ~0.1 % below it (that would mean the reference did not converge).
"""

from __future__ import annotations

import numpy as np
import pytest

from roilqr_dist import SerialBackend, initial_controls, resolve, solve
from roilqr_dist.lbfgs import lbfgs_reference

PROBLEMS = {"burgers": {}, "allen_cahn": {"N": 20}}
REL = 1e-3


@pytest.fixture(scope="module")
def optimum():
    """L-BFGS-B optimum cost per problem, from the zero initial guess."""
    out = {}
    for name, overrides in PROBLEMS.items():
        run = resolve(name, dict(overrides, init="zeros"))
        prob = run.build_problem()
        ref = lbfgs_reference(prob, initial_controls(prob, run.solver))
        assert "CONVERGENCE" in ref.message, ref.message
        out[name] = ref.cost
    return out


def run(name: str, **overrides):
    cfg = resolve(name, {**PROBLEMS[name], **overrides})
    prob = cfg.build_problem()
    with SerialBackend(prob) as backend:
        return solve(prob, cfg.solver, backend)


def assert_monotone(res):
    costs = [res.initial_cost] + [r.cost for r in res.records]
    assert all(np.isfinite(costs))
    assert all(b <= a for a, b in zip(costs, costs[1:], strict=False)), costs
    assert res.final_cost == costs[-1]


def relative_gap(cost: float, reference: float) -> float:
    return (cost - reference) / reference


@pytest.mark.parametrize("init", ["random", "zeros"])
@pytest.mark.parametrize("name", list(PROBLEMS))
def test_roilqr_default_reaches_lbfgs_optimum(optimum, name, init):
    res = run(name, init=init)
    assert_monotone(res)
    gap = relative_gap(res.final_cost, optimum[name])
    assert -REL <= gap <= REL, (
        f"{name}/{init}: RO-ILQR {res.final_cost!r} vs L-BFGS-B {optimum[name]!r} (gap {gap:.3e})"
    )
    assert res.final_cost < 0.5 * res.initial_cost  # it actually optimised
    assert all(r.modes < res.states.shape[1] for r in res.records)  # and in a reduced space


@pytest.mark.slow
def test_full_order_ilqr_reaches_lbfgs_optimum(optimum):
    res = run("allen_cahn", basis="identity")
    assert_monotone(res)
    assert all(r.modes == 400 for r in res.records)
    gap = relative_gap(res.final_cost, optimum["allen_cahn"])
    assert -REL <= gap <= REL, f"ILQR {res.final_cost!r} vs L-BFGS-B {optimum['allen_cahn']!r} (gap {gap:.3e})"


def test_paper_preset_stalls_above_the_optimum(optimum):
    """The paper's settings (no goal snapshot, energy 0.99999, first admissible step from 1) stop early.

    Measured: burgers ends ~0.36 % above the L-BFGS-B optimum (5.6936 vs 5.6733).
    """
    res = run("burgers", preset="paper")
    assert_monotone(res)
    gap = relative_gap(res.final_cost, optimum["burgers"])
    assert gap > REL, f"paper preset {res.final_cost!r} vs optimum {optimum['burgers']!r} (gap {gap:.3e})"
    assert max(r.step for r in res.records) <= 1.0  # the paper's steps start at 1
