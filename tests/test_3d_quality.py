"""3-D solution quality: RO-ILQR on allen_cahn dim = 3, N = 8 (512 states) against scipy's L-BFGS-B.

The same protocol as tests/test_quality.py: L-BFGS-B (finite-difference
gradients, gtol 1e-10) over the whole control sequence from the zero guess is
the independent optimum; RO-ILQR (defaults) must end within 0.1 % of it, in a
reduced space, from both initial guesses.
"""

from __future__ import annotations

from itertools import pairwise

import pytest

from roilqr_dist import SerialBackend, initial_controls, resolve, solve
from roilqr_dist.lbfgs import lbfgs_reference

OVERRIDES = {"dim": 3, "N": 8}
REL = 1e-3


@pytest.fixture(scope="module")
def optimum():
    run = resolve("allen_cahn", dict(OVERRIDES, init="zeros"))
    prob = run.build_problem()
    ref = lbfgs_reference(prob, initial_controls(prob, run.solver))
    assert "CONVERGENCE" in ref.message, ref.message
    return ref.cost


@pytest.mark.parametrize("init", ["random", "zeros"])
def test_roilqr_3d_allen_cahn_reaches_lbfgs_optimum(optimum, init):
    cfg = resolve("allen_cahn", dict(OVERRIDES, init=init))
    prob = cfg.build_problem()
    with SerialBackend(prob) as backend:
        res = solve(prob, cfg.solver, backend)
    costs = [res.initial_cost] + [r.cost for r in res.records]
    assert all(b <= a for a, b in pairwise(costs)), costs
    gap = (res.final_cost - optimum) / optimum
    assert -REL <= gap <= REL, f"RO-ILQR {res.final_cost!r} vs L-BFGS-B {optimum!r} (gap {gap:.3e})"
    assert res.final_cost < 0.5 * res.initial_cost
    assert all(r.modes < prob.n_x for r in res.records)
