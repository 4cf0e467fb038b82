"""A results directory as files by plain name: a local directory or a prefix in an object store.

:class:`RunStore` is built on ``pyarrow.fs`` (the convention of Ray Train/Tune's
``storage_path``); :mod:`driver.storage` opens one from a path or URI.  Why each
write is safe for a concurrent reader:

* local: temporary name in the same directory, fsync, ``os.replace`` (atomic);
* object store: one object written whole by one ``open_output_stream``; the
  store publishes it only when the upload completes, so a reader sees the old
  object or the new one, never a torn one;
* any other filesystem: temporary name, then ``move`` (a rename there).

Every message names the location with known secret values masked (:func:`redact`).
"""

from __future__ import annotations

import fnmatch
import hashlib
import os
import re
import signal
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pyarrow.fs as pafs

from roilqr_dist.errors import ConfigError, RoilqrError

SUMMARY_FILE = "summary.json"  # written last: its presence means the run is complete (re-exported by formats)
_SECRET_ENV = ("AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_ACCESS_KEY_ID", "GOOGLE_APPLICATION_CREDENTIALS")
_TMP = re.compile(r"^\..+\.tmp-\d+")
# Test hooks for the resume windows: "PATTERN[@N]" SIGKILLs (or SIGSTOPs) this process just before its N-th (default
# first) write of a file whose name or location matches PATTERN (fnmatch), so a test stops a run at an exact point,
# not after a sleep.  A stopped process holds a solve unfinished in a worker while the test kills its driver.
KILL_BEFORE_ENV = "ROILQR_TEST_KILL_BEFORE"
STOP_BEFORE_ENV = "ROILQR_TEST_STOP_BEFORE"
_writes: dict[str, int] = {}


def redact(text: str) -> str:
    """``text`` with the values of the credential variables masked (a message must never carry one)."""
    for name in _SECRET_ENV:
        value = os.environ.get(name)
        if value and len(value) >= 4:
            text = text.replace(value, "***")
    return text


def first_line(exc: BaseException) -> str:
    """The exception's first line, secrets masked."""
    text = str(exc).strip()
    return redact(text.splitlines()[0] if text else type(exc).__name__)


def _md5_etag(metadata) -> str | None:
    """The object's ETag when it is the MD5 of its bytes (32 hex digits), else None."""
    fields = dict(metadata or {})
    raw = fields.get("ETag") or fields.get(b"ETag")
    etag = (raw.decode() if isinstance(raw, bytes) else str(raw or "")).strip('"').lower()
    return etag if re.fullmatch(r"[0-9a-f]{32}", etag) else None


@dataclass(frozen=True)
class RunStore:
    """One results directory: files by plain name under ``root`` of ``fs``."""

    fs: pafs.FileSystem
    root: str  # the directory's path inside fs
    display: str  # the URI for messages (no secrets)
    local_path: Path | None  # the directory on this machine, None on an object store
    object_store: bool = False

    # ---- naming ----
    def uri(self, name: str = "") -> str:
        """Where ``name`` lives, for messages."""
        if not name:
            return self.display
        return str(self.local_path / name) if self.local_path is not None else f"{self.display.rstrip('/')}/{name}"

    def _path(self, name: str) -> str:
        if not name or "/" in name or name in (".", ".."):
            raise ValueError(f"a results file name is a plain name, got {name!r}")
        return f"{self.root.rstrip('/')}/{name}" if self.root else name

    def __str__(self) -> str:
        return self.display

    def __truediv__(self, name: str) -> StoreFile:
        """``store / "summary.json"``: a file of this directory, usable where a Path was."""
        return StoreFile(self, name)

    # ---- writing ----
    def write_bytes(self, name: str, data: bytes) -> str:
        """Write ``name`` whole so that no reader ever sees part of it; returns its URI."""
        _kill_hook(name, self.uri(name))
        try:
            if self.local_path is not None:
                self._write_local(self.local_path / name, data)
            elif self.object_store:
                with self.fs.open_output_stream(self._path(name)) as out:
                    out.write(data)
            else:
                tmp = self._path(f".{name}.tmp-{os.getpid()}")
                with self.fs.open_output_stream(tmp) as out:
                    out.write(data)
                self.fs.move(tmp, self._path(name))
        except OSError as exc:
            raise RoilqrError(f"cannot write {self.uri(name)}: {first_line(exc)}") from None
        return self.uri(name)

    def write_text(self, name: str, text: str) -> str:
        return self.write_bytes(name, text.encode())

    @staticmethod
    def _write_local(path: Path, data: bytes) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-{os.getpid()}", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.chmod(tmp, 0o644)  # mkstemp makes it 0600; results are meant to be shared
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    # ---- reading ----
    def delete(self, name: str) -> None:
        """Remove ``name`` (gone already is fine); OSError when the location refuses."""
        if self.local_path is not None:
            (self.local_path / name).unlink(missing_ok=True)
            return
        try:
            self.fs.delete_file(self._path(name))
        except FileNotFoundError:
            pass

    def read_bytes(self, name: str) -> bytes:
        """The whole of ``name``; a missing file is a one-line ConfigError naming it."""
        try:
            if self.local_path is not None:
                return (self.local_path / name).read_bytes()
            return self._read_whole(self._path(name))
        except FileNotFoundError:
            raise ConfigError(f"{self.display} has no {name}") from None
        except OSError as exc:
            if not self.exists(name):
                raise ConfigError(f"{self.display} has no {name}") from None
            raise RoilqrError(f"cannot read {self.uri(name)}: {first_line(exc)}") from None

    def _read_whole(self, path: str, attempts: int = 8) -> bytes:
        """One object, all from one version of it.

        A streamed read is several ranged GETs, and an object replaced between
        them reads as the head of one version and the tail of another; even one
        GET sized by the open's HEAD returns the head of a longer version that
        replaced it, and the size may agree again afterwards (A, B, A).  So the
        bytes are checked against the version the HEAD saw: a single-request
        upload's ETag is the MD5 of its content (pyarrow uploads a small object
        in one request).  A store whose ETags are not MD5s (multipart uploads,
        SSE-KMS) gets the weaker test, the size before and after.  A mismatch
        means the object was replaced meanwhile: read again (8 tries over about
        1.8 s; a run rewrites its manifest once per iteration).
        """
        for attempt in range(attempts):
            try:
                with self.fs.open_input_file(path) as src:
                    size = src.size()
                    etag = _md5_etag(src.metadata())
                    data = src.read()
                if len(data) == size:
                    if etag is not None:
                        if hashlib.md5(data, usedforsecurity=False).hexdigest() == etag:
                            return data
                    elif self.fs.get_file_info(path).size == size:
                        return data
            except OSError:
                if attempt == attempts - 1 or self.fs.get_file_info(path).type != pafs.FileType.File:
                    raise
            time.sleep(0.05 * (attempt + 1))
        raise OSError(f"{path} kept changing while it was read")

    def read_text(self, name: str) -> str:
        return self.read_bytes(name).decode()

    def exists(self, name: str) -> bool:
        if self.local_path is not None:
            return (self.local_path / name).is_file()
        try:
            return self.fs.get_file_info(self._path(name)).type == pafs.FileType.File
        except OSError as exc:
            raise RoilqrError(f"cannot reach {self.uri(name)}: {first_line(exc)}") from None

    def list(self) -> list[str]:
        """Names of the files in the directory (not temporaries, not subdirectories), sorted."""
        try:
            infos = self.fs.get_file_info(pafs.FileSelector(self.root, allow_not_found=True, recursive=False))
        except OSError as exc:
            raise RoilqrError(f"cannot list {self.display}: {first_line(exc)}") from None
        names = (info.base_name for info in infos if info.type == pafs.FileType.File)
        return sorted(n for n in names if not _TMP.match(n))

    # ---- fetching ----
    def copy_to(self, dest_dir, partial: bool = False) -> list[Path]:
        """Copy every file down to the local ``dest_dir``; summary.json last, so the copy is complete when it is
        there."""
        if not partial and not self.exists(SUMMARY_FILE):  # written last: its presence means the run is complete
            raise ConfigError(
                f"{self.display} has no {SUMMARY_FILE} yet (the run is not finished); "
                "use --partial to copy what is there"
            )
        names = self.list()
        if not names:
            raise ConfigError(f"{self.display} holds no files")
        dest = Path(dest_dir)
        try:
            dest.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create {str(dest)!r} ({exc.strerror or exc})") from None
        names.sort(key=lambda n: n == SUMMARY_FILE)
        out = []
        for name in names:
            path = dest / name
            self._write_local(path, self.read_bytes(name))
            out.append(path)
        return out


def _kill_hook(name: str, location: str) -> None:
    for env, sig in ((KILL_BEFORE_ENV, signal.SIGKILL), (STOP_BEFORE_ENV, signal.SIGSTOP)):
        spec = os.environ.get(env)
        if not spec:
            continue
        pattern, _, count = spec.partition("@")
        if fnmatch.fnmatchcase(name, pattern) or fnmatch.fnmatchcase(location, pattern):
            _writes[env] = _writes.get(env, 0) + 1
            if _writes[env] == int(count or 1):
                os.kill(os.getpid(), sig)


@dataclass(frozen=True)
class StoreFile:
    """One file of a :class:`RunStore`, with the few Path-like members the readers and writers use."""

    store: RunStore
    name: str

    @property
    def parent(self) -> RunStore:
        return self.store

    @property
    def stem(self) -> str:
        return self.name.rsplit(".", 1)[0]

    def exists(self) -> bool:
        return self.store.exists(self.name)

    def read_bytes(self) -> bytes:
        return self.store.read_bytes(self.name)

    def read_text(self) -> str:
        return self.store.read_text(self.name)

    def write_bytes(self, data: bytes) -> StoreFile:
        self.store.write_bytes(self.name, data)
        return self

    def write_text(self, text: str) -> StoreFile:
        return self.write_bytes(text.encode())

    def __str__(self) -> str:
        return self.store.uri(self.name)

    def __fspath__(self) -> str:
        """Only a local file has a path here (so numpy, open() and friends work on it)."""
        if self.store.local_path is None:
            raise TypeError(f"{self} is in an object store, not a local file")
        return str(self.store.local_path / self.name)


__all__ = ["SUMMARY_FILE", "RunStore", "StoreFile", "redact"]
