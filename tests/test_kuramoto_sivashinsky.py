"""Kuramoto-Sivashinsky simulator against independent truth, and RO-ILQR on it against L-BFGS-B and full order.

Truth: the exact solution of the linear part for one small Fourier mode, the
conserved mean of the unforced equation, the exact growth of the mean under a
constant forcing, fourth-order convergence in dt, and bit-identical rows in any
batch.  The solver test is the issue-9 acceptance: the adaptive basis reaches
the full-order optimum, where the paper's fixed-energy basis stalls.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from roilqr_dist import SerialBackend, initial_controls, resolve, solve
from roilqr_dist.errors import ConfigError
from roilqr_dist.lbfgs import lbfgs_reference
from roilqr_dist.problems import KuramotoSivashinskyConfig
from roilqr_dist.problems.kuramoto_sivashinsky import BLOCK_ROWS


def ks(**kw):
    return KuramotoSivashinskyConfig(**kw).build()


def test_single_small_mode_follows_the_exact_linear_solution():
    """u = eps cos(k x) with eps = 1e-9: u u_x is O(eps^2), so u(t) = eps e^{(k^2 - k^4) t} cos(k x) to rtol ~1e-8."""
    prob = ks()
    for m in (3, 10, 20):  # growing (k = 3/16), growing (10/16), decaying (20/16 > 1)
        k = 2 * math.pi * m / prob.config.L
        u0 = 1e-9 * np.cos(k * prob.grid)
        got = prob.step(u0[None, :], np.zeros((1, prob.n_u)))[0]
        t = prob.config.dt * prob.config.K
        want = u0 * math.exp((k**2 - k**4) * t)
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-7 * np.max(np.abs(want)))


def test_mean_is_conserved_without_forcing_and_grows_exactly_under_constant_forcing():
    prob = ks()
    x = prob.x0[None, :] + 0.3
    for _ in range(10):
        x = prob.step(x, np.zeros((1, prob.n_u)))
    assert np.mean(x) == pytest.approx(np.mean(prob.x0) + 0.3, abs=1e-13)
    a = np.array([[0.5, -1.0, 2.0, 0.25]])
    y = prob.step(prob.x0[None, :], a)
    # the k = 0 mode obeys d(mean)/dt = mean(B a): exact growth dt K mean(B a)
    want = np.mean(prob.x0) + prob.config.dt * prob.config.K * np.mean(prob.footprints @ a[0])
    assert np.mean(y) == pytest.approx(want, abs=1e-13)


def test_fourth_order_in_dt():
    """Errors over one control step (0.5 time units) from a chaotic state fall ~16x per halving of dt."""
    base = ks(warmup=50.0)
    x0, a = base.x0[None, :], np.array([[0.3, -0.2, 0.1, 0.4]])
    ref = ks(dt=0.5 / 128, K=128).step(x0, a)
    errors = [np.max(np.abs(ks(dt=0.5 / k, K=k).step(x0, a) - ref)) for k in (2, 4, 8)]
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(3.5 < o < 4.6 for o in orders), (errors, orders)
    assert errors[0] < 3e-4 * np.max(np.abs(ref))  # dt = 0.25 (the default): ~1e-4 of a field of size ~2


def test_a_row_is_bit_identical_alone_and_in_any_batch():
    prob = ks()
    rng = np.random.default_rng(1)
    rows = BLOCK_ROWS + 37  # crosses a block boundary
    x = prob.x0 + 0.1 * rng.standard_normal((rows, prob.n_x))
    u = rng.standard_normal((rows, prob.n_u))
    batch = prob.step(x, u)
    for i in (0, 5, BLOCK_ROWS - 1, BLOCK_ROWS, rows - 1):
        np.testing.assert_array_equal(prob.step(x[i : i + 1], u[i : i + 1])[0], batch[i])
    np.testing.assert_array_equal(prob.step(x[3:40], u[3:40]), batch[3:40])


def test_protocol_and_defaults():
    prob = ks()
    assert (prob.n_x, prob.n_u, prob.horizon) == (64, 4, 20)
    assert prob.control_names == ("a1", "a2", "a3", "a4") and prob.grid.shape == (64,)
    assert prob.stability_limit() is None and prob.cost.cell_volume == pytest.approx(32 * math.pi / 64)
    np.testing.assert_allclose(prob.x0, np.cos(prob.grid / 16) * (1 + np.sin(prob.grid / 16)), rtol=0, atol=1e-14)
    assert np.all(prob.goal == 0)


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("n", 63, "n must be an even"),
        ("dt", 0.0, "dt must be"),
        ("width", -1.0, "width"),
        ("actuators", 0, "actuators"),
    ],
)
def test_bad_config_is_one_line(key, value, words):
    with pytest.raises(ConfigError, match=words) as err:
        resolve("kuramoto_sivashinsky", {key: value})
    assert "\n" not in str(err.value)


# --------------------------------------------------------------------------- the solver on KS

REL = 1e-3


@pytest.fixture(scope="module")
def references():
    """L-BFGS-B (from zeros) and full-order ILQR (from each guess) on the default problem."""
    run = resolve("kuramoto_sivashinsky", {"init": "zeros"})
    prob = run.build_problem()
    lbfgs = lbfgs_reference(prob, initial_controls(prob, run.solver))
    assert "CONVERGENCE" in lbfgs.message, lbfgs.message
    ilqr = {init: _solve(init=init, basis="identity").final_cost for init in ("random", "zeros")}
    return lbfgs.cost, ilqr


def _solve(**overrides):
    cfg = resolve("kuramoto_sivashinsky", overrides)
    prob = cfg.build_problem()
    with SerialBackend(prob) as backend:
        return solve(prob, cfg.solver, backend)


@pytest.mark.slow
@pytest.mark.parametrize("init", ["random", "zeros"])
def test_adaptive_roilqr_reaches_full_order_and_lbfgs_optimum(references, init):
    lbfgs, ilqr = references
    res = _solve(init=init)
    costs = [res.initial_cost] + [r.cost for r in res.records]
    assert all(b <= a for a, b in itertools.pairwise(costs))
    for name, ref, bound in (("L-BFGS-B", lbfgs, 1e-4), ("full-order ILQR", ilqr[init], REL)):
        gap = (res.final_cost - ref) / ref
        assert -REL <= gap <= bound, f"{init}: RO-ILQR {res.final_cost!r} vs {name} {ref!r} (gap {gap:.2e})"
    assert res.stop_reason == "converged" and res.records[-1].certified and res.certificate.cost == res.final_cost
    assert max(r.modes for r in res.records) < 64  # reduced order throughout
    assert all(np.isfinite(r.holdout_residual) for r in res.records)


@pytest.mark.slow
def test_fixed_basis_stalls_and_says_so(references):
    """The paper's loop (fixed POD basis, no refining) stops > 1 % above the optimum; the certificate says so."""
    lbfgs, _ = references
    res = _solve(init="random", adapt=False, refine=False)
    assert res.final_cost > 1.01 * lbfgs
    assert res.stop_reason == "stalled" and not res.success and not res.records[-1].certified
    assert "the answer is above the optimum" in res.message and "> gtol" in res.message
