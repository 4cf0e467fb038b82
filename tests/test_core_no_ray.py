"""The numerical core must import without Ray (workers import it, not the other way round)."""

from __future__ import annotations

import json
import subprocess
import sys

SCRIPT = r"""
import importlib, json, pkgutil, sys
import roilqr_dist
names = ["roilqr_dist"]
for info in pkgutil.walk_packages(roilqr_dist.__path__, prefix="roilqr_dist."):
    importlib.import_module(info.name)
    names.append(info.name)
print(json.dumps({"modules": names, "ray": sorted(m for m in sys.modules if m == "ray" or m.startswith("ray."))}))
"""


def test_importing_every_core_module_does_not_import_ray():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120, check=True)
    data = json.loads(out.stdout.strip().splitlines()[-1])
    # the walk really covered the core (a silent empty walk would pass trivially)
    for name in (
        "roilqr_dist.solver",
        "roilqr_dist.backend",
        "roilqr_dist.rollouts",
        "roilqr_dist.lbfgs",
        "roilqr_dist.problems.phase_field",
    ):
        assert name in data["modules"]
    assert data["ray"] == []


def test_the_probe_would_see_ray():
    """The same probe flags ray when it is imported, so the check above can fail."""
    script = "import ray, sys, json; print(json.dumps('ray' in sys.modules))"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and json.loads(out.stdout.strip().splitlines()[-1]) is True
