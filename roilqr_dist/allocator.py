"""Keep the memory a solve frees for its next arrays: glibc's trim and mmap thresholds, set for a process of ours.

Why: a large solve allocates and frees arrays of megabytes every control step
(at 512² a row is 2 MB, a line search's batch 16 MB, a trajectory 23 MB).
glibc hands freed memory back to the kernel once more than its trim threshold
lies free at the top of the heap (by default twice the largest freed mmap'd
block, at most 64 MB), and serves blocks above its mmap threshold (dynamic,
at most 32 MB) with fresh mappings; either way the next array of that size
touches new pages, and a first touch costs as much as a pass over the data
(docs/performance.md, *Fresh pages*).  With the trim threshold at 1 GiB and the
mmap threshold fixed at 32 MiB, freed blocks below 32 MiB are reused.  Measured
on `roilqr run allen_cahn --set N=512 --backend serial` (4 alternating pairs,
the env-var equivalent): solver 7.6-7.9 s against 7.9-9.0 s, the time outside
the kernels 1.9-2.1 s against 2.1-2.6 s, the same bits (the allocator never
changes a value).

The cost: the process keeps up to its peak of such blocks until it exits.
So only processes of ours set it: the ``roilqr`` command (one solve, sweep or
controller, then exit) and the Ray worker actors.  :mod:`driver.api` leaves the
allocator of the process that imports it alone.  Where the user set either
threshold (``MALLOC_TRIM_THRESHOLD_``, ``MALLOC_MMAP_THRESHOLD_``), or the C
library is not glibc, nothing is changed.
"""

from __future__ import annotations

import ctypes
import os
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's <malloc.h> parameter numbers
TRIM_BYTES = 1 << 30
MMAP_BYTES = 32 << 20  # glibc's upper limit for the mmap threshold on 64-bit
USER_SETTINGS = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_")


def keep_freed_memory() -> bool:
    """Set the two thresholds in this process (glibc on Linux); returns whether they were set."""
    if not sys.platform.startswith("linux") or any(name in os.environ for name in USER_SETTINGS):
        return False
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018  (glibc only: musl's mallopt is a no-op, and it has no such symbol)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_BYTES))
