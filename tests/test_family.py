"""The hard-problem family (benchmarks/family.py): success must mean within 0.1 % of the L-BFGS-B optimum.

The optima are committed in benchmarks/results/family_optima.json, each with
the command that reproduces it.  The certificate is a local one (a gradient
cannot see another basin): on ``ks_suite_coarse_8`` L-BFGS-B from either guess
finds a basin 0.8-3 % lower than the ones RO-ILQR's runs stop in, so that case
is held to the optimum of the basin each run is in (L-BFGS-B from the run's
end, committed beside the optimum) (docs/certificate.md).  Every fast case runs from both guesses; the
slow ones (the 99-substep KS of the benchmark-suite setup) are in the
benchmark's table.  A run passes if it ends within 0.1 % with ``success``
true, or with ``success`` false: ``success`` true above 0.1 % fails.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from roilqr_dist import SerialBackend, resolve, solve

OPTIMA = json.loads((Path(__file__).resolve().parent.parent / "benchmarks/results/family_optima.json").read_text())
FAST = [
    "ks_suite_coarse",
    "ks_builtin_r001",
    "burgers_nu001",
    "allen_cahn_orthogonal",
    "burgers_bounded",
]

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("init", ["random", "zeros"])
@pytest.mark.parametrize("case", FAST)
def test_success_means_within_a_tenth_of_a_percent(case, init):
    fixture = OPTIMA[case]
    assert fixture["command"].startswith("python benchmarks/family.py --fixtures")
    rc = resolve(fixture["problem"], {**fixture["set"], "init": init})
    problem = rc.build_problem()
    res = solve(problem, rc.solver, SerialBackend(problem))
    above = res.final_cost / fixture["optimum"] - 1.0
    assert above > -1e-6, f"below the L-BFGS-B optimum by {-above:.1e}: the fixture is not the optimum"
    if res.success:
        assert above <= 1e-3, f"success reported {above:.2%} above the optimum"
        assert res.certificate.certified and res.certificate.cost == res.final_cost
    # the goal for this family: every run within 0.1 %, certified
    assert res.success and above <= 1e-3, f"{res.stop_reason}, {above:.2e} above: {res.message}"


@pytest.mark.parametrize("init", ["random", "zeros"])
def test_a_local_certificate_means_within_a_tenth_of_a_percent_of_its_basin(init):
    fixture = OPTIMA["ks_suite_coarse_8"]
    assert fixture["basins_command"].startswith("python benchmarks/family.py --basins")
    basin = fixture["basins"][init]
    rc = resolve(fixture["problem"], {**fixture["set"], "init": init})
    problem = rc.build_problem()
    res = solve(problem, rc.solver, SerialBackend(problem))
    above = res.final_cost / basin - 1.0
    assert above > -1e-6, f"{-above:.1e} below the fixture's basin: the run went elsewhere, recompute the fixture"
    if res.success:
        assert above <= 1e-3, f"success reported {above:.2%} above the optimum of its basin"
