"""One private Ray cluster for the whole test session, started only if a test asks for it.

``ray.init`` takes seconds here, so tests share this one (2 CPUs) instead of
starting their own.  It is a throwaway in-process cluster, so token
authentication is turned off for it (and only for it: the environment is put
back at the end).  Tests that need a multi-node ``ray.cluster_utils.Cluster``
run it in a subprocess of their own.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest

_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "disabled"}


# Files that start Ray clusters of their own in subprocesses (a local head running jobs, multi-node
# ``cluster_utils.Cluster`` scenarios, CLI runs killed and resumed on embedded clusters).  Under
# ``pytest -n`` (``--dist loadgroup``) they are one unit of work, run one after the other on one
# process, so two of them never load the machine at once; every other file is a unit of its own.
OWN_CLUSTERS = frozenset(
    {
        "test_cluster_start.py",
        "test_local_cluster.py",
        "test_pool_cluster.py",
        "test_resume_windows.py",
        "test_shared_cluster.py",
        "test_sweep_cluster.py",
    }
)


def pytest_collection_modifyitems(config, items):
    """Every test that uses the shared Ray cluster is a `ray` test; each file is an xdist unit (see above)."""
    for item in items:
        if "ray_cluster" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.ray)
        name = item.nodeid.split("::", 1)[0].rsplit("/", 1)[-1]
        item.add_marker(pytest.mark.xdist_group("own-clusters" if name in OWN_CLUSTERS else name))
    if hasattr(config, "workerinput"):  # an xdist worker: the longest unit (about half the suite) goes first
        items.sort(key=lambda item: item.nodeid.split("::", 1)[0].rsplit("/", 1)[-1] not in OWN_CLUSTERS)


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


# ---- a real S3-compatible server for the storage tests -----------------------


@dataclass(frozen=True)
class S3Server:
    """moto's standalone server on loopback, with request signing checked (wrong keys are refused)."""

    endpoint: str  # http://127.0.0.1:PORT
    bucket: str
    access_key: str
    secret_key: str
    pid: int


@pytest.fixture(scope="session")
def s3_server():
    """Start ``moto_server`` (from this interpreter's bin) on a free port; stopped by PID at the end.

    moto checks credentials once ``INITIAL_NO_AUTH_ACTION_COUNT`` requests
    have been served: the first three create an IAM user allowed ``s3:*`` and
    its access key, so every later request must be signed with that key.
    """
    exe = Path(sys.executable).with_name("moto_server")
    if not exe.exists():  # a missing test dependency is a failure, not a silent skip
        pytest.fail(f"no {exe}: pip install 'roilqr-dist[test]' (it brings moto[server])")
    import boto3

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "INITIAL_NO_AUTH_ACTION_COUNT": "3"}
    proc = subprocess.Popen(
        [str(exe), "-H", "127.0.0.1", "-p", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"moto_server did not start on port {port}") from None
                time.sleep(0.1)
        endpoint = f"http://127.0.0.1:{port}"
        iam = boto3.client(
            "iam",
            endpoint_url=endpoint,
            region_name="us-east-1",
            aws_access_key_id="bootstrap",
            aws_secret_access_key="bootstrap",
        )
        iam.create_user(UserName="roilqr-test")
        policy = {"Version": "2012-10-17", "Statement": [{"Effect": "Allow", "Action": "s3:*", "Resource": "*"}]}
        iam.put_user_policy(UserName="roilqr-test", PolicyName="s3", PolicyDocument=json.dumps(policy))
        key = iam.create_access_key(UserName="roilqr-test")["AccessKey"]
        s3 = boto3.client(
            "s3",
            endpoint_url=endpoint,
            region_name="us-east-1",
            aws_access_key_id=key["AccessKeyId"],
            aws_secret_access_key=key["SecretAccessKey"],
        )
        s3.create_bucket(Bucket="roilqr-results")
        yield S3Server(endpoint, "roilqr-results", key["AccessKeyId"], key["SecretAccessKey"], proc.pid)
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.fixture
def s3_env(s3_server, monkeypatch):
    """The standard AWS variables pointing at the test server, and a fresh prefix URI for this test."""
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.endpoint)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", s3_server.access_key)
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", s3_server.secret_key)
    monkeypatch.setenv("AWS_REGION", "us-east-1")
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")  # no instance-metadata lookups on this machine
    monkeypatch.setenv("AWS_CONFIG_FILE", os.devnull)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", os.devnull)
    for name in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_ENDPOINT_URL_S3", "AWS_DEFAULT_REGION"):
        monkeypatch.delenv(name, raising=False)
    return S3Prefix(s3_server, f"s3://{s3_server.bucket}/t-{uuid.uuid4().hex[:12]}")


@dataclass(frozen=True)
class S3Prefix:
    server: S3Server
    uri: str
