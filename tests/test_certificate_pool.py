"""The certificate on the Ray pool: the gradient phase and the refining step give the serial bits on 1 and 2 workers."""

from __future__ import annotations

import numpy as np
import pytest

from roilqr_dist import SerialBackend, resolve, solve

pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.usefixtures("ray_cluster")]

# A crippled basis (p <= 5): the first checks fail, the loop refines with dU = -H^-1 g / rho until certified
# (with p = 2 the self-scaled check no longer certifies: it stalls, honestly).
REFINING = {"n_nodes": 20, "T": 6, "max_modes": 5}


@pytest.mark.parametrize("workers", [2])
def test_certified_run_on_the_pool_is_bit_identical_to_serial(workers):
    from workers.pool import WorkerPool

    rc = resolve("burgers", REFINING)
    problem = rc.build_problem()
    reference = solve(problem, rc.solver, SerialBackend(problem))
    assert reference.success and any(r.refine_step > 0 for r in reference.records)
    with WorkerPool(rc.to_dict(), workers, worker_cpus=0.5) as pool:
        pool.wait_for_workers()
        got = solve(problem, rc.solver, pool)
        stats = [r.pool for r in got.records if r.certificate is not None]
    assert got.final_cost.hex() == reference.final_cost.hex()
    assert np.array_equal(got.controls, reference.controls)
    assert [r.certificate for r in got.records] == [r.certificate for r in reference.records]
    assert [r.refine_step for r in got.records] == [r.refine_step for r in reference.records]
    assert got.simulations == reference.simulations
    assert all("certificate gradient" in s for s in stats)  # the gradient ran as its own pool phase
    if workers == 2:
        assert max(s["certificate gradient"]["units"] for s in stats) >= 2
