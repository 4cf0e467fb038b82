"""driver.storage against a local directory and a real S3-compatible server (moto on loopback).

Truth is independent of the layer: local files are read with plain ``open``,
objects with a fresh ``pyarrow.fs.S3FileSystem`` built here.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from pathlib import Path

import pyarrow.fs as pafs
import pytest

from driver import runstore, storage
from roilqr_dist.errors import ConfigError, RoilqrError

FAST_S = 10.0  # "within a few seconds": generous for a loaded 2-core machine, far below SDK retry minutes


def _raw_s3(server) -> pafs.S3FileSystem:
    host = server.endpoint.split("://", 1)[1]
    return pafs.S3FileSystem(
        access_key=server.access_key,
        secret_key=server.secret_key,
        endpoint_override=host,
        scheme="http",
        region="us-east-1",
    )


# ---- round trips -------------------------------------------------------------


@pytest.mark.parametrize("as_uri", [False, True], ids=["path", "file-uri"])
def test_local_round_trip(tmp_path, as_uri):
    target = tmp_path / "run" / "nested"
    store = storage.open_dir(target.as_uri() if as_uri else str(target), create=True)
    assert store.local_path == target and target.is_dir()
    payload = bytes(range(256)) * 100
    store.write_bytes("policy.npz", payload)
    store.write_text("summary.json", '{"a": 1}')
    assert (target / "policy.npz").read_bytes() == payload  # read back without the layer
    assert store.read_bytes("policy.npz") == payload
    assert store.exists("summary.json") and not store.exists("missing.json")
    assert store.list() == ["policy.npz", "summary.json"]
    assert store.uri("policy.npz") == str(target / "policy.npz")
    assert oct((target / "policy.npz").stat().st_mode & 0o777) == oct(0o644)


def test_s3_round_trip_readable_by_pyarrow_alone(s3_env):
    store = storage.open_dir(s3_env.uri, create=True)
    assert store.local_path is None and store.object_store
    payload = os.urandom(3 * 1024 * 1024 + 17)  # several MiB: pyarrow's multipart threshold territory
    store.write_bytes("trajectory.parquet", payload)
    store.write_text("checkpoint.json", '{"iteration": 3}')
    raw = _raw_s3(s3_env.server)
    key = s3_env.uri.removeprefix("s3://")
    with raw.open_input_stream(f"{key}/trajectory.parquet") as src:
        assert src.read() == payload
    assert store.read_bytes("trajectory.parquet") == payload
    assert store.read_text("checkpoint.json") == '{"iteration": 3}'
    assert store.exists("checkpoint.json") and not store.exists("summary.json")
    assert store.list() == ["checkpoint.json", "trajectory.parquet"]
    assert store.uri("checkpoint.json") == f"{s3_env.uri}/checkpoint.json"
    assert s3_env.server.secret_key not in repr(store.display)


def test_s3_missing_file_is_one_line_config_error(s3_env):
    store = storage.open_dir(s3_env.uri, create=True)
    with pytest.raises(ConfigError) as info:
        store.read_bytes("summary.json")
    assert str(info.value) == f"{s3_env.uri} has no summary.json"


def test_copy_to_refuses_unfinished_run_unless_partial(s3_env, tmp_path):
    store = storage.open_dir(s3_env.uri, create=True)
    store.write_text("checkpoint.json", "{}")
    with pytest.raises(ConfigError, match="no summary.json yet"):
        store.copy_to(tmp_path / "a")
    assert not (tmp_path / "a").exists()  # nothing copied that could look like a run
    assert [p.name for p in store.copy_to(tmp_path / "b", partial=True)] == ["checkpoint.json"]
    store.write_text("summary.json", '{"final_cost": 1.5}')
    store.write_bytes("policy.npz", b"\x00npz")
    copied = store.copy_to(tmp_path / "c")
    assert [p.name for p in copied][-1] == "summary.json"  # the completeness marker arrives last
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["checkpoint.json", "policy.npz", "summary.json"]
    assert (tmp_path / "c" / "policy.npz").read_bytes() == b"\x00npz"


# ---- atomicity ---------------------------------------------------------------


def _reader_sees_only_whole_versions(
    store, name: str, versions: list[bytes], writes: int, pause: float = 0.0
) -> set[bytes]:
    """Rewrite ``name`` alternately with each version while a thread reads it; return what the reader saw."""
    store.write_bytes(name, versions[0])
    seen: set[bytes] = set()
    errors: list[BaseException] = []
    stop = threading.Event()

    def read() -> None:
        while not stop.is_set():
            try:
                seen.add(store.read_bytes(name))
            except Exception as exc:  # noqa: BLE001 - surfaced below: a failed read is a failed test
                errors.append(exc)
                return

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for i in range(writes):
            store.write_bytes(name, versions[i % len(versions)])
            time.sleep(pause)
    finally:
        stop.set()
        reader.join()
    assert not errors, errors[0]
    return seen


def test_local_writes_are_atomic_for_a_concurrent_reader(tmp_path):
    store = storage.open_dir(tmp_path, create=True)
    versions = [b"A" * 2_000_000, b"B" * 3_000_000]
    seen = _reader_sees_only_whole_versions(store, "checkpoint.json", versions, writes=40)
    assert seen and seen <= set(versions)  # never an empty, short or mixed file
    assert store.list() == ["checkpoint.json"] and os.listdir(tmp_path) == ["checkpoint.json"]  # no temporaries left


def test_local_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    store = storage.open_dir(tmp_path, create=True)
    store.write_text("checkpoint.json", "old")

    def broken_fsync(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", broken_fsync)
    with pytest.raises(RoilqrError, match="No space left"):
        store.write_text("checkpoint.json", "new and longer")
    assert (tmp_path / "checkpoint.json").read_text() == "old"
    assert os.listdir(tmp_path) == ["checkpoint.json"]


def test_s3_objects_are_whole_for_a_concurrent_reader(s3_env):
    # A checkpoint is rewritten once per iteration (here every ~20 ms, far more often); a streamed
    # read of pyarrow's would mix two versions here, the layer's one-GET read must not.
    store = storage.open_dir(s3_env.uri, create=True)
    versions = [b"A" * 600_000, b"B" * 900_000]
    seen = _reader_sees_only_whole_versions(store, "checkpoint.json", versions, writes=20, pause=0.02)
    assert seen and seen <= set(versions)


class _ReplacedBetweenRequests:
    """The store's filesystem, replacing the object at the race's exact moments (real writes, real server).

    The order that tore a read: the reader learns the size of version A, the
    object becomes B (longer) before the reader's GET, and A again before any
    later size check, so sizes agree while the bytes are B's head.
    """

    def __init__(self, fs, write) -> None:
        self._fs, self._write, self.opened, self.restored = fs, write, 0, False

    def open_input_file(self, source):
        src = self._fs.open_input_file(source)
        self.opened += 1
        if self.opened == 1:
            self._write(b"B" * 900_000)  # replaced after the open, before the GET
        return src

    def get_file_info(self, path):
        if self.opened == 1 and not self.restored:
            self.restored = True
            self._write(b"A" * 600_000)  # and back, before a size check after the read
        return self._fs.get_file_info(path)

    def __getattr__(self, name):
        return getattr(self._fs, name)


def test_s3_read_is_one_version_whole_when_the_object_is_replaced_mid_read(s3_env):
    store = storage.open_dir(s3_env.uri, create=True)
    store.write_bytes("manifest.json", b"A" * 600_000)
    raced = dataclasses.replace(
        store, fs=_ReplacedBetweenRequests(store.fs, lambda data: store.write_bytes("manifest.json", data))
    )
    data = raced.read_bytes("manifest.json")
    assert data in (b"A" * 600_000, b"B" * 900_000), (len(data), data[:1], data[-1:])
    assert raced.fs.opened >= 2  # the torn first read was refused and read again


def test_only_an_md5_shaped_etag_vouches_for_the_bytes():
    md5 = "5d41402abc4b2a76b9719d911017c592"  # of b"hello"
    assert runstore._md5_etag({"ETag": f'"{md5}"'.encode()}) == md5
    assert runstore._md5_etag({"ETag": f'"{md5}-3"'.encode()}) is None  # multipart: not the content's MD5
    assert runstore._md5_etag({}) is None


# ---- bad inputs: one line, the right error type, fast, no secret -------------


def _fails(uri: str, error: type, create: bool = True, secrets: tuple[str, ...] = ()) -> str:
    start = time.monotonic()
    with pytest.raises(error) as info:
        store = storage.open_dir(uri, create=create)
        store.write_text("summary.json", "{}")  # only reached if open_dir wrongly accepted the URI
    elapsed = time.monotonic() - start
    message = str(info.value)
    assert type(info.value) is error, f"{type(info.value).__name__}: {message}"
    assert "\n" not in message and message
    assert elapsed < FAST_S, f"took {elapsed:.1f} s: {message}"
    for secret in secrets:
        assert secret not in message
    return message


def test_unknown_scheme_is_a_config_error(tmp_path):
    message = _fails("nosuch://bucket/run", ConfigError)
    assert "nosuch://bucket/run" in message and "s3://" in message


def test_missing_bucket_is_a_config_error(s3_env):
    message = _fails(f"s3://no-such-bucket-{os.getpid()}/run", ConfigError, secrets=(s3_env.server.secret_key,))
    assert "no-such-bucket" in message and "does not exist" in message


def test_refused_credentials_fail_the_run(s3_env, monkeypatch):
    wrong = "WrongSecretValue0123456789abcdefghijklmn"
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", wrong)
    message = _fails(s3_env.uri, RoilqrError, secrets=(wrong, s3_env.server.secret_key))
    assert s3_env.uri in message and "refused the credentials" in message


def test_unknown_access_key_fails_the_run(s3_env, monkeypatch):
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIANOSUCHKEY0000000")
    message = _fails(s3_env.uri, RoilqrError, secrets=("AKIANOSUCHKEY0000000", s3_env.server.secret_key))
    assert "refused the credentials" in message


def test_unreachable_endpoint_fails_fast(s3_env, monkeypatch):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{port}")
    message = _fails(s3_env.uri, RoilqrError, secrets=(s3_env.server.secret_key,))
    assert "cannot reach the store" in message and s3_env.uri in message


def test_credentials_in_the_uri_are_refused_and_not_echoed(s3_env):
    secret = "PlainTextSecretInUri42"
    message = _fails(f"s3://AKIAEXAMPLE:{secret}@{s3_env.server.bucket}/run", ConfigError, secrets=(secret,))
    assert "standard credential chain" in message
    message = _fails(f"s3://{s3_env.server.bucket}/run?secret_key={secret}", ConfigError, secrets=(secret,))
    assert "secret_key" in message  # the option's name is fine to show, its value is not


def test_bad_endpoint_variable_is_a_config_error(s3_env, monkeypatch):
    monkeypatch.setenv("AWS_ENDPOINT_URL", "ftp://127.0.0.1:21")
    assert "AWS_ENDPOINT_URL" in _fails(s3_env.uri, ConfigError)


def test_a_file_is_not_a_results_directory(tmp_path, s3_env):
    (tmp_path / "f").write_text("x")
    _fails(str(tmp_path / "f"), ConfigError)
    storage.open_dir(s3_env.uri, create=True).write_text("x", "1")
    _fails(f"{s3_env.uri}/x", ConfigError)


def test_display_uri_strips_user_info_and_query():
    assert storage.display_uri("s3://key:secret@bucket/p?x=1") == "s3://bucket/p"
    assert storage.display_uri("/plain/path") == "/plain/path"


def test_redact_masks_credential_values(monkeypatch):
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "abcdSECRETefgh")
    assert storage.redact("signature for abcdSECRETefgh failed") == "signature for *** failed"


def test_plain_names_only(tmp_path):
    store = storage.open_dir(tmp_path, create=True)
    with pytest.raises(ValueError):
        store._path("../escape")
    assert Path(store.root) == tmp_path.absolute()


def test_store_file_stands_in_for_a_path(tmp_path, s3_env):
    local = storage.open_dir(tmp_path, create=True) / "policy.npz"
    local.write_bytes(b"abc")
    assert os.fspath(local) == str(tmp_path / "policy.npz") and Path(local).read_bytes() == b"abc"
    assert storage.as_file(tmp_path / "policy.npz").read_bytes() == b"abc"
    remote = storage.open_dir(s3_env.uri, create=True) / "state.png"
    assert not remote.exists()
    remote.write_bytes(b"\x89PNG")
    assert remote.exists() and remote.read_bytes() == b"\x89PNG" and remote.stem == "state"
    assert str(remote) == f"{s3_env.uri}/state.png"
    with pytest.raises(TypeError, match="object store"):
        os.fspath(remote)


def test_bucket_names_keep_their_case():
    assert storage.display_uri("s3://Legacy-Bucket/Run") == "s3://Legacy-Bucket/Run"


@pytest.mark.slow
def test_an_endpoint_that_never_answers_fails_in_seconds(s3_env, monkeypatch):
    """A server that accepts connections and sends nothing: the check's 3 s without a byte, one attempt."""
    import socket

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(server.accept()[0])  # never answered
            except OSError:
                continue

    thread = threading.Thread(target=accept)
    thread.start()
    try:
        monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{server.getsockname()[1]}")
        message = _fails(s3_env.uri, RoilqrError, secrets=(s3_env.server.secret_key,))
        assert "cannot reach the store" in message
    finally:
        stop.set()
        thread.join()
        for conn in held:
            conn.close()
        server.close()


def test_an_unreachable_endpoint_whose_port_holds_403_is_not_called_refused_credentials():
    import socket

    with socket.socket() as s:  # a free port; the text names it
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    fs = pafs.S3FileSystem(
        endpoint_override=f"http://127.0.0.1:{port}",
        access_key="a",
        secret_key="b",
        connect_timeout=1,
        request_timeout=1,
        retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=1),
    )
    with pytest.raises(OSError) as caught:
        fs.get_file_info("bucket")
    text = str(caught.value)  # pyarrow's own words, with the port put as 40399 wherever it appears
    exc = OSError(text.replace(str(port), "40399"))
    assert "40399" in str(exc)
    assert "cannot reach the store" in str(storage._remote_error("s3://b/p", exc))
    assert "refused the credentials" in str(storage._remote_error("s3://b/p", OSError("HTTP 403 Forbidden")))
