"""The solver's bits do not depend on the BLAS thread count of the process it runs in.

A Ray task or actor runs with ``OMP_NUM_THREADS=1`` and a shell with every
core, so a sweep's solve (inside a Ray task) and the same ``roilqr run`` must
agree to the bit (roilqr_dist/blas.py).  Each case runs in a fresh interpreter
with the thread count fixed by the environment, as Ray fixes it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

EIGH = """
import hashlib, numpy as np
s = np.random.default_rng(0).standard_normal((20, 73))
print(hashlib.md5(np.linalg.eigh(s.T @ s)[1].tobytes()).hexdigest())
"""

SOLVE = """
import json
from roilqr_dist import SerialBackend, resolve, solve
rc = resolve("burgers", {"n_nodes": 20, "T": 8, "tol": 0.0, "max_iter": 26, "seed": 0})
res = solve(rc.build_problem(), rc.solver, SerialBackend(rc.build_problem()))
print(json.dumps([float.hex(float(r.cost)) for r in res.records]))
"""


def _run(code: str, threads: int) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "OPENBLAS_NUM_THREADS": str(threads)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip().splitlines()[-1]


def test_the_premise_lapack_rounds_by_thread_count():
    # Without the limit numpy's eigh returns other eigenvectors on 2 threads than on 1 (this is what the
    # solver must not see); if this ever holds equal, the test below shows nothing on this machine.
    assert os.cpu_count() and os.cpu_count() >= 2, "needs 2 cores to run BLAS on 2 threads"
    assert _run(EIGH, 1) != _run(EIGH, 2)


def test_a_solve_has_the_same_bits_on_one_and_on_two_blas_threads():
    # Burgers with tol = 0 runs 26 iterations; without roilqr_dist.blas the two runs part at iteration 24.
    one, two = json.loads(_run(SOLVE, 1)), json.loads(_run(SOLVE, 2))
    assert len(one) == 26 and one == two
