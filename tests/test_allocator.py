"""The allocator setting of our processes (roilqr_dist.allocator): freed blocks below 32 MiB stay for the next arrays.

Each case runs in a fresh interpreter, since the setting is process-wide.  The
resident size comes from /proc/self/statm: with glibc's defaults, freeing four
20 MB blocks (80 MB at the top of the heap, above its dynamic trim threshold)
hands them back to the kernel; after keep_freed_memory() they stay resident.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys

PROBE = """
import json, os, sys
import numpy as np
from roilqr_dist import allocator
set_ = allocator.keep_freed_memory() if sys.argv[1] == "keep" else None
page = os.sysconf("SC_PAGE_SIZE")
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * page
first = np.ones(20 << 17); del first  # 20 MB: glibc's dynamic thresholds adapt to it
blocks = [np.ones(20 << 17) for _ in range(4)]
held = rss()
del blocks
print(json.dumps({"set": set_, "dropped": held - rss()}))
"""


def _probe(mode: str, env: dict | None = None) -> dict:
    import os

    full = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    full.update(env or {})
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, env=full, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_freed_blocks_stay_resident_after_keep_freed_memory_and_not_before():
    if not (sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"):  # nothing set, nothing to measure
        from roilqr_dist import allocator

        assert allocator.keep_freed_memory() is False
        return
    default, kept = _probe("default"), _probe("keep")
    assert kept["set"] is True
    assert default["dropped"] >= 60e6, default  # most of the 80 MB went back to the kernel
    assert kept["dropped"] <= 5e6, kept  # all of it kept for the next arrays


def test_a_users_own_malloc_setting_wins():
    assert _probe("keep", {"MALLOC_TRIM_THRESHOLD_": "131072"})["set"] is False
