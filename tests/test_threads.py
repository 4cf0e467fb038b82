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

# The LAPACK calls of the POD (eigh of the Gram matrix, QR of the tall basis) at sizes the solver meets.
# Which of them round by thread count depends on the BLAS kernel the CPU gets: on one VM here only eigh at
# n = 73 differed, on another (AMD EPYC) eigh at n = 150 and 300 and the QR did, and n = 73 did not.
LAPACK = """
import hashlib, numpy as np
rng = np.random.default_rng(0)
out = []
for n in (73, 150, 300):
    s = rng.standard_normal((n // 3 + 1, n))
    out.append(hashlib.md5(np.linalg.eigh(s.T @ s)[1].tobytes()).hexdigest())
out.append(hashlib.md5(np.linalg.qr(rng.standard_normal((65536, 24)))[0].tobytes()).hexdigest())
print(" ".join(out))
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
    # Without the limit numpy's eigh or QR returns other bits on 2 threads than on 1 (this is what the
    # solver must not see); if all of them ever hold equal, the test below shows nothing on this machine.
    assert os.cpu_count() and os.cpu_count() >= 2, "needs 2 cores to run BLAS on 2 threads"
    one, two = _run(LAPACK, 1).split(), _run(LAPACK, 2).split()
    assert len(one) == len(two) == 4 and one != two, (one, two)


def test_a_solve_has_the_same_bits_on_one_and_on_two_blas_threads():
    # Burgers with tol = 0 runs 26 iterations; without roilqr_dist.blas the two runs part at iteration 24.
    one, two = json.loads(_run(SOLVE, 1)), json.loads(_run(SOLVE, 2))
    assert len(one) == 26 and one == two
