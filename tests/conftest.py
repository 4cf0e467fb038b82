"""One private Ray cluster for the whole test session, started only if a test asks for it.

``ray.init`` takes seconds here, so tests share this one (2 CPUs) instead of
starting their own.  It is a throwaway in-process cluster, so token
authentication is turned off for it (and only for it: the environment is put
back at the end).  Tests that need a multi-node ``ray.cluster_utils.Cluster``
run it in a subprocess of their own.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "disabled"}


def pytest_collection_modifyitems(config, items):
    """Every test that uses the shared Ray cluster is a `ray` test, whether or not it says so."""
    for item in items:
        if "ray_cluster" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.ray)


@pytest.fixture(scope="session")
def ray_cluster():
    import ray

    from workers.cluster import connect

    if ray.is_initialized():  # someone else's cluster: use it, leave it alone
        yield ray
        return
    saved = {k: os.environ.get(k) for k in (*_ENV, "RAY_TMPDIR")}
    temp_dir = tempfile.mkdtemp(prefix="rq-", dir="/tmp")  # short: unix socket paths < 107 chars
    os.environ.update(_ENV, RAY_TMPDIR=temp_dir)
    _reread_auth_mode()
    shutdown = connect(None, num_cpus=2)
    try:
        yield ray
    finally:
        shutdown()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        _reread_auth_mode()
        shutil.rmtree(temp_dir, ignore_errors=True)


def _reread_auth_mode() -> None:
    """Ray reads RAY_AUTH_MODE once per process; make it see the value just set (as cluster_utils does)."""
    try:
        from ray._private.authentication_test_utils import reset_auth_token_state
    except ImportError:  # a Ray without token authentication
        return
    reset_auth_token_state()
