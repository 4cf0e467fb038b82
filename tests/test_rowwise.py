"""The rollouts' row-wise kernels (roilqr_dist.rowwise): right, and a row's bits independent of its batch.

Truth: exact sums (``math.fsum``) of the products, with the float64 error
bound of a sum of n terms; batch invariance is bit equality across every
split of a batch, the serial and threaded variants, and a lone row.  The
sizes cross 8192 entries per row, where ``np.einsum`` (the previous
implementation) summed a lone row in another order than a row in a batch.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from roilqr_dist import rowwise
from roilqr_dist.closed_loop import closed_loop_candidates
from roilqr_dist.cost import trajectory_cost
from roilqr_dist.rollouts import Gains, Nominal, forward, project_rows

EPS = np.finfo(float).eps


def _splits(rows: int):
    for size in (1, 2, 3, 4, 5, rows):
        yield [slice(i, min(i + size, rows)) for i in range(0, rows, size)]


def _threaded(fn, *args):
    saved, rowwise.PARALLEL_MIN_WORK = rowwise.PARALLEL_MIN_WORK, 0
    try:
        return fn(*args)
    finally:
        rowwise.PARALLEL_MIN_WORK = saved


@pytest.mark.parametrize("n,p", [(7, 1), (300, 3), (300, 4), (8193, 1), (20000, 2), (20000, 9)])
def test_project_lift_and_norms_match_exact_sums_and_any_batch(n, p):
    rng = np.random.default_rng(n + p)
    phi = rng.standard_normal((n, p))
    x = rng.standard_normal((11, n))
    alpha = rng.standard_normal((11, p))
    goal = rng.standard_normal(n)
    proj, up, norms = rowwise.project(phi, x), rowwise.lift(phi, alpha), rowwise.squared_distances(x, goal)
    # Exact sums and the error bound of a float64 sum of m products (m eps sum |terms|).
    for i in (0, 5, 10):
        for k in range(p):
            terms = x[i] * phi[:, k]
            assert abs(proj[i, k] - math.fsum(terms)) <= n * EPS * np.sum(np.abs(terms))
        for j in (0, n // 2, n - 1):
            terms = alpha[i] * phi[j]
            assert abs(up[i, j] - math.fsum(terms)) <= p * EPS * np.sum(np.abs(terms))
        e = x[i] - goal
        assert abs(norms[i] - math.fsum(e * e)) <= n * EPS * np.sum(e * e)
    for parts in _splits(11):
        assert np.array_equal(np.concatenate([rowwise.project(phi, x[s]) for s in parts]), proj)
        assert np.array_equal(np.concatenate([rowwise.lift(phi, alpha[s]) for s in parts]), up)
        assert np.array_equal(np.concatenate([rowwise.squared_distances(x[s], goal) for s in parts]), norms)
    assert np.array_equal(_threaded(rowwise.project, phi, x), proj)
    assert np.array_equal(_threaded(rowwise.lift, phi, alpha), up)
    assert np.array_equal(_threaded(rowwise.squared_distances, x, goal), norms)  # a row per thread: the same sums
    # Shapes: leading axes of the norms, strided inputs, empty batches.
    assert np.array_equal(rowwise.squared_distances(x.reshape(1, 11, n), goal)[0], norms)
    assert np.array_equal(rowwise.squared_distances(x - goal), norms)  # the goal taken off on the fly: same bits
    # Copied into a [K, T, n] array on the way (the line search's kept states): the same sums, the rows exact.
    for slots in (None, np.array([-1, 2, -1, -1, 0, -1, -1, -1, -1, -1, 1])):
        for fn in (rowwise.squared_distances, lambda *a: _threaded(rowwise.squared_distances, *a)):
            into = np.zeros((11 if slots is None else 3, 3, n))
            assert np.array_equal(fn(x, goal, into, slots, 1), norms)
            kept = np.arange(11) if slots is None else np.array([4, 10, 1])
            assert np.array_equal(into[:, 1], x[kept]) and not into[:, 0].any() and not into[:, 2].any()
    bad = [(np.zeros((2, 3, n)), None, 1), (np.zeros((11, 3, n)), None, 3), (np.zeros((11, 3, n + 1)), None, 0)]
    bad += [(np.zeros((11, 3, n), np.float32), None, 0), (np.zeros((3, 3, n)), np.full(11, 3), 0)]
    for into, slots, at in bad:
        with pytest.raises(ValueError):  # numba checks no bounds: a write out of ``into`` is refused first
            rowwise.squared_distances(x, goal, into, slots, at)
    assert np.array_equal(rowwise.project(phi, x[::2]), proj[::2])
    assert rowwise.project(phi, x[:0]).shape == (0, p) and rowwise.lift(phi, alpha[:0]).shape == (0, n)


def test_a_closed_loop_row_has_the_same_bits_alone_or_in_a_batch():
    """The line search's candidates on 13 824 states and one mode: one per call equals all in one call."""
    from roilqr_dist import resolve

    problem = resolve("allen_cahn", {"dim": 3, "N": 24, "T": 6}).build_problem()
    rng = np.random.default_rng(3)
    controls = 0.1 * rng.standard_normal((problem.horizon, problem.n_u))
    states = forward(problem, controls)
    for p in (1, 3):
        phi = np.linalg.qr(rng.standard_normal((problem.n_x, p)))[0]
        nominal = Nominal(states, controls, phi)
        gains = Gains(
            rng.standard_normal((problem.horizon, problem.n_u)), rng.standard_normal((problem.horizon, problem.n_u, p))
        )
        steps = np.array([1.0, 0.5, 0.25, 0.125, 0.0625])
        costs, applied, traj = closed_loop_candidates(problem, nominal, gains, steps, return_states=True)
        # Costed step by step as the rollout goes: the bits of costing its states afterwards.
        assert np.array_equal(costs, trajectory_cost(problem.cost, problem.goal, traj, applied))
        for e in range(steps.size):
            c, a, s = closed_loop_candidates(problem, nominal, gains, steps[e : e + 1], return_states=True)
            assert c[0] == costs[e] and np.array_equal(a[0], applied[e]) and np.array_equal(s[0], traj[e])
        for keep in ([1, 3], [3, 3], []):  # some candidates' states kept (written as they are costed): the same bits
            c, a, s = closed_loop_candidates(problem, nominal, gains, steps, True, keep=np.array(keep, dtype=int))
            assert np.array_equal(c, costs) and np.array_equal(a, applied) and np.array_equal(s, traj[keep])
        assert np.array_equal(project_rows(phi, states[:1]), project_rows(phi, states)[:1])
        assert np.array_equal(rowwise.lift(phi, np.ones((1, p))), rowwise.lift(phi, np.ones((4, p)))[:1])


@pytest.mark.parametrize("p", [0, 1, 2, 3, 4, 5])
def test_every_projection_path_sums_in_the_defined_order(p):
    """alpha[i, k] is 0.0 + v[i, 0] Phi[0, k] + v[i, 1] Phi[1, k] + ... left to right: numpy's sequential
    ``cumsum`` of the same products gives those bits, for each of the register kernel's row and mode counts
    (1-4 modes, 1-2 rows a call, repeated rows and columns never stored) and the in-memory loop (5 modes)."""
    rng = np.random.default_rng(p)
    n = 1001
    phi, x, y, x_bar = (rng.standard_normal(s) for s in ((n, p), (5, n), (5, n), (n,)))

    def ordered(v):
        out = np.zeros((v.shape[0], p))
        for i, k in np.ndindex(out.shape):
            out[i, k] = np.cumsum(v[i] * phi[:, k])[-1]
        return out

    for rows in range(1, 6):
        for fn in (rowwise.project, lambda phi, x: _threaded(rowwise.project, phi, x)):
            assert np.array_equal(fn(phi, x[:rows]), ordered(x[:rows]))
        assert np.array_equal(rowwise.project_half_difference(phi, x[:rows], y[:rows]), ordered((x - y)[:rows] * 0.5))
        assert np.array_equal(rowwise.project_deviation(phi, x[:rows], x_bar), ordered(x[:rows] - x_bar))
        got = _threaded(rowwise.project_deviation, phi, x[:rows], x_bar)
        assert np.array_equal(got, ordered(x[:rows] - x_bar))


@pytest.mark.parametrize("n,p", [(9, 2), (8193, 1), (300, 4), (20000, 5)])
def test_the_fused_perturbation_passes_equal_the_unfused_ones_bit_for_bit(n, p):
    """xbar +/- Phi alpha and Phi^T (x+ - x-) / 2 in one pass: the bits of lift-then-add and of project."""
    rng = np.random.default_rng(p)
    phi, states, alpha = rng.standard_normal((n, p)), rng.standard_normal((4, n)), rng.standard_normal((9, p))
    rows_t = np.array([0, 0, 1, 3, 3, 3, 2, 0, 1])
    plus, minus = np.empty((9, n)), np.empty((9, n))
    rowwise.antithetic_states(phi, states, rows_t, alpha, plus, minus)
    dx = rowwise.lift(phi, alpha)
    assert np.array_equal(plus, states[rows_t] + dx) and np.array_equal(minus, states[rows_t] - dx)
    a, b = plus + rng.standard_normal((9, n)), minus + rng.standard_normal((9, n))
    got = rowwise.project_half_difference(phi, a, b)
    assert np.array_equal(got, rowwise.project(phi, (a - b) * 0.5))
    assert np.array_equal(_threaded(rowwise.project_half_difference, phi, a, b), got)
    threaded_plus, threaded_minus = np.empty_like(plus), np.empty_like(minus)
    _threaded(rowwise.antithetic_states, phi, states, rows_t, alpha, threaded_plus, threaded_minus)
    assert np.array_equal(threaded_plus, plus) and np.array_equal(threaded_minus, minus)
    for parts in _splits(9):
        assert np.array_equal(np.concatenate([rowwise.project_half_difference(phi, a[s], b[s]) for s in parts]), got)


@pytest.mark.parametrize("n,p", [(9, 2), (8193, 1), (300, 4), (20000, 5)])
def test_the_closed_loops_projection_and_finite_check_equal_their_numpy_forms(n, p):
    """Phi^T (x - x_bar) without forming x - x_bar, and a one-pass finite check of each row."""
    rng = np.random.default_rng(n)
    phi, x, x_bar = rng.standard_normal((n, p)), rng.standard_normal((7, n)), rng.standard_normal(n)
    got = project_rows(phi, x, x_bar)
    assert np.array_equal(got, rowwise.project(phi, x - x_bar))
    assert np.array_equal(_threaded(project_rows, phi, x, x_bar), got)
    for parts in _splits(7):
        assert np.array_equal(np.concatenate([project_rows(phi, x[s], x_bar) for s in parts]), got)
    assert np.array_equal(project_rows(None, x, x_bar), x - x_bar)
    for i, j, bad in ((1, 0, np.nan), (3, n - 1, np.inf), (4, n // 2, -np.inf), (6, 1 % n, np.nan)):
        x[i, j] = bad
    assert np.array_equal(rowwise.finite_rows(x), np.all(np.isfinite(x), axis=1))
    assert list(rowwise.finite_rows(x)) == [True, False, True, False, False, True, False]
    assert rowwise.finite_rows(x[:0]).shape == (0,)


def test_warm_compiles_every_kernel_serial_and_threaded():
    """prewarm (deploy images, workers) runs rowwise.warm(): afterwards no kernel compiles inside a timed rollout.

    In a fresh process, so that the test's own earlier calls cannot have compiled them."""
    import subprocess
    import sys

    names = ["_lift_par", "_lift_tiles", "_project_par", "_project_ser", "_squared_distances", "_squared_par"]
    names.append("_finite_rows")
    code = (
        "import numpy as np; from roilqr_dist import rowwise; rowwise.warm(); "
        f"c = lambda: print(' '.join(str(len(getattr(rowwise, k).signatures)) for k in {names!r})); c(); "
        # the line search's calls (kept rows copied on the way), serial and threaded: no further machine code
        "x = np.ones((2, 3)); rowwise.squared_distances(x, 0.0, np.zeros((2, 2, 3)), None, 1); "
        "rowwise.PARALLEL_MIN_WORK = 0; "
        "rowwise.squared_distances(x, 0.0, np.zeros((1, 2, 3)), np.array([0, -1]), 1); c()"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=600)
    warmed, after = out.stdout.splitlines()
    counts = dict(zip(names, map(int, warmed.split()), strict=True))
    assert all(counts.values()) and after == warmed, (counts, after)
