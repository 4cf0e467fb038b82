"""One BLAS thread for the solver's dense linear algebra: bits that do not depend on the process.

Why: LAPACK's symmetric eigensolver (the POD), its QR and least squares, and
products with a long inner dimension split their work by the BLAS thread
count, and the split changes the rounding.  Measured with numpy's OpenBLAS:
``eigh`` of a 73 x 73 Gram matrix already returns other eigenvectors on 2
threads than on 1, so a Burgers solve with tol = 0 left the 1-thread run at
its 24th iteration.  The thread count is not the user's choice of workers: a
Ray task or actor gets ``OMP_NUM_THREADS=1``, a shell gets every core, so a
sweep's solve (run inside a Ray task) and the same ``roilqr run`` disagreed in
the last bits.  Under :func:`single_threaded` these calls run on one thread
wherever they run.  They are 1-6 % of a solve (benchmarks/solve_profile.py),
and the long products that dominate a large grid (the Gram matrix) are
thread-invariant already and stay outside.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable)


@functools.cache
def _controller():
    """threadpoolctl's view of the loaded BLAS libraries, scipy's own OpenBLAS among them."""
    import scipy.linalg  # noqa: F401 - loads scipy's BLAS before the controller lists the libraries
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def single_threaded(fn: F) -> F:
    """``fn`` with every BLAS library limited to one thread while it runs (about 12 µs a call)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with _controller().limit(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
