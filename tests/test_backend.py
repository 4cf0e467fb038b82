"""SerialBackend: the accepted candidate's trajectory is reused, and it is exactly a fresh forward pass."""

import numpy as np

from roilqr_dist import SerialBackend, resolve
from roilqr_dist.closed_loop import reuse_candidate
from roilqr_dist.rollouts import Gains, Nominal, forward
from roilqr_dist.solver import initial_controls


def test_forward_after_candidates_equals_a_fresh_forward_pass():
    rc = resolve("burgers", {"n_nodes": 30, "T": 6})
    problem = rc.build_problem()
    backend = SerialBackend(problem)
    controls = initial_controls(problem, rc.solver)
    states = backend.forward(controls)
    modes = np.linalg.qr(states.T)[0][:, :3]
    backend.set_nominal(Nominal(states, controls, modes))
    rng = np.random.default_rng(0)
    gains = Gains(rng.standard_normal((6, 2)) * 0.05, rng.standard_normal((6, 2, 3)) * 0.05)
    costs, applied = backend.candidates(gains, np.array([1.0, 0.5, 0.25]))
    for i in range(3):
        np.testing.assert_array_equal(backend.forward(applied[i]), forward(problem, applied[i]))
    other = applied[0] + 1e-3  # not a candidate: simulated afresh
    assert reuse_candidate(backend._last_candidates, other) is None
    np.testing.assert_array_equal(backend.forward(other), forward(problem, other))


def test_preload_imports_in_a_thread_and_skips_a_missing_module():
    import subprocess
    import sys

    # A fresh interpreter: the command's own imports leave scipy.linalg (0.5 s) to the thread.
    code = (
        "import sys; import driver.cli; from driver.backends import preload_in_background; "
        "assert 'scipy.linalg' not in sys.modules, 'the command imports scipy.linalg itself'; "
        "t = preload_in_background(['no_such_module_here', 'scipy.linalg']); t.join(60); "
        "assert not t.is_alive() and 'scipy.linalg' in sys.modules; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_the_line_search_writes_over_its_last_states_and_reuse_returns_a_copy():
    """The backend's next line search writes into the last one's states array (no fresh pages), and a reused
    candidate is a copy that the next line search does not change.  Truth: fresh forward passes."""
    rc = resolve("burgers", {"n_nodes": 30, "T": 6})
    problem = rc.build_problem()
    backend = SerialBackend(problem)
    controls = initial_controls(problem, rc.solver)
    states = backend.forward(controls)
    backend.set_nominal(Nominal(states, controls, np.linalg.qr(states.T)[0][:, :3]))
    rng = np.random.default_rng(2)
    gains = [Gains(rng.standard_normal((6, 2)) * 0.05, rng.standard_normal((6, 2, 3)) * 0.05) for _ in range(3)]
    _, applied = backend.candidates(gains[0], np.array([1.0, 0.5]))
    first_states, kept = backend._last_candidates[1], backend.forward(applied[1])
    _, again = backend.candidates(gains[1], np.array([1.0, 0.25]))
    assert backend._last_candidates[1] is first_states  # written over, not allocated afresh
    np.testing.assert_array_equal(kept, forward(problem, applied[1]))  # the copy handed out is untouched
    for i in range(2):
        np.testing.assert_array_equal(backend.forward(again[i]), forward(problem, again[i]))
    _, other = backend.candidates(gains[2], np.array([1.0, 0.5, 0.25]))  # another count: a new array
    assert backend._last_candidates[1] is not first_states
    np.testing.assert_array_equal(backend.forward(other[2]), forward(problem, other[2]))
