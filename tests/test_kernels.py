"""The compiled kernels against the numpy formulas (their oracle), batch invariance, and thread-count invariance.

Batch sizes: a representative set of 1..256 (1, 2, 3, 16, 255, 256: a single
row, the smallest batches, a typical one, and the largest on both sides of a
power of two), to keep the test time down.  Random states: x0 plus N(0, 0.3^2)
noise (Burgers 0.05), controls N(0, 0.5^2) (Burgers 0.1), i.e. well away from
the smooth initial states, inside the stable range of each scheme.
"""

from __future__ import annotations

import numpy as np
import pytest

from roilqr_dist.config import resolve
from roilqr_dist.errors import ConfigError
from roilqr_dist.problems import kernels, prewarm

RTOL = 1e-12
BATCHES = [1, 2, 3, 16, 255, 256]
PROBLEMS = [
    ("burgers", {}),
    ("allen_cahn", {"N": 50}),
    ("allen_cahn", {"N": 23, "goal": "checkerboard"}),
    ("cahn_hilliard", {"N": 20}),
    ("cahn_hilliard", {"N": 13, "goal": "checkerboard", "K": 30}),
    ("allen_cahn", {"dim": 3, "N": 10, "K": 10}),
    ("cahn_hilliard", {"dim": 3, "N": 6, "K": 10, "goal": "checkerboard"}),
    ("cahn_hilliard", {"dim": 3, "N": 5, "K": 10}),  # 3-D steps padded grids: an odd N, every cell near a wrap
    # 2-D grids from kernels.FLAT_MIN_2D run as one flat loop (their wrapped ends redone): both sides of it.
    ("allen_cahn", {"N": kernels.FLAT_MIN_2D, "K": 4, "goal": "checkerboard"}),
    ("cahn_hilliard", {"N": kernels.FLAT_MIN_2D + 1, "K": 4}),
]


def build(name, overrides):
    return resolve(name, overrides).build_problem()


def random_inputs(problem, batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    scale, cscale = (0.05, 0.1) if problem.name == "burgers" else (0.3, 0.5)
    states = problem.x0[None, :] + scale * rng.standard_normal((batch, problem.n_x))
    return states, cscale * rng.standard_normal((batch, problem.n_u))


@pytest.mark.parametrize("name, overrides", PROBLEMS, ids=[f"{n}-{o}" for n, o in PROBLEMS])
def test_compiled_kernels_match_numpy_oracle(name, overrides):
    problem = build(name, overrides)
    for batch in BATCHES:
        states, controls = random_inputs(problem, batch, seed=batch)
        got = problem.step(states, controls)
        want = problem.step_numpy(states, controls)
        assert got.shape == want.shape == (batch, problem.n_x)
        assert np.all(np.isfinite(want))
        rel = np.max(np.abs(got - want)) / np.max(np.abs(want))
        assert rel <= RTOL, f"{name} {overrides} B={batch}: max relative difference {rel:.3e}"


@pytest.mark.parametrize("name, overrides", PROBLEMS[:1] + PROBLEMS[3:4] + PROBLEMS[5:6])
def test_row_alone_is_bit_identical_to_row_in_batch(name, overrides):
    problem = build(name, overrides)
    states, controls = random_inputs(problem, 64, seed=7)
    batch = problem.step(states, controls)
    for i in (0, 1, 31, 63):
        assert np.array_equal(problem.step(states[i : i + 1], controls[i : i + 1])[0], batch[i])
    perm = np.random.default_rng(3).permutation(64)[:17]
    assert np.array_equal(problem.step(states[perm], controls[perm]), batch[perm])


@pytest.mark.parametrize(
    "name, overrides", [("burgers", {}), ("allen_cahn", {"N": 50}), ("cahn_hilliard", {"dim": 3, "N": 8, "K": 40})]
)
def test_bits_do_not_depend_on_thread_count(name, overrides):
    problem = build(name, overrides)
    rows = 512
    states, controls = random_inputs(problem, rows, seed=11)
    assert rows * problem.n_x * problem.config.K >= kernels.PARALLEL_MIN_WORK  # the batch takes the threaded path
    before = kernels.threads()
    try:
        kernels.set_threads(1)
        one = problem.step(states, controls)
        if kernels.set_threads(2) < 2:
            pytest.skip("numba was started with NUMBA_NUM_THREADS = 1")
        two = problem.step(states, controls)
    finally:
        kernels.set_threads(before)
    assert np.array_equal(one, two)


def test_set_threads_clips_to_the_pool():
    before = kernels.threads()
    try:
        assert kernels.set_threads(0) == 1
        assert kernels.set_threads(10_000) == kernels._numba_config.NUMBA_NUM_THREADS
    finally:
        kernels.set_threads(before)


def test_kernel_field_selects_numpy_and_is_validated():
    fast = build("allen_cahn", {"N": 20})
    slow = build("allen_cahn", {"N": 20, "kernel": "numpy"})
    states, controls = random_inputs(fast, 5)
    assert np.array_equal(fast.step(states, controls), slow.step(states, controls))
    with pytest.raises(ConfigError, match="kernel"):
        resolve("burgers", {"kernel": "fortran"})


def test_non_contiguous_inputs_are_accepted():
    problem = build("cahn_hilliard", {"N": 12})
    states, controls = random_inputs(problem, 8)
    strided, cstrided = states[::2], controls[::2]
    assert np.array_equal(problem.step(strided, cstrided), problem.step_numpy(strided, cstrided))


def test_thread_count_follows_omp_num_threads_unless_numba_num_threads_is_set():
    """Ray sets OMP_NUM_THREADS in each actor to the CPUs it reserved; NUMBA_NUM_THREADS wins where given."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    code = "from roilqr_dist.problems import kernels; print(kernels.threads())"

    def threads(**env):
        base = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}
        out = subprocess.run(
            [sys.executable, "-c", code],
            env=dict(base, PYTHONPATH=str(root), **env),
            capture_output=True,
            text=True,
            check=True,
        )
        return int(out.stdout.strip())

    assert threads(OMP_NUM_THREADS="1") == 1
    assert threads(OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="2") == 2


def test_prewarm_steps_every_problem_and_restores_the_threshold():
    from roilqr_dist import rowwise

    before, rowwise_before = kernels.PARALLEL_MIN_WORK, rowwise.PARALLEL_MIN_WORK
    done = prewarm()
    assert done == [
        "burgers dim=1",
        "allen_cahn dim=2",
        "cahn_hilliard dim=2",
        "allen_cahn dim=3",
        "cahn_hilliard dim=3",
        "rowwise",
    ]
    assert kernels.PARALLEL_MIN_WORK == before and rowwise.PARALLEL_MIN_WORK == rowwise_before
