"""Opening a results location: a local directory or a prefix in an object store, from a path or URI.

Every artifact of a run goes through a :class:`~driver.runstore.RunStore` (the
files and their safe writes, re-exported here), built on ``pyarrow.fs`` (the
convention of Ray Train/Tune's ``storage_path``), so ``--output`` can be a
local path, ``file://...``, ``s3://bucket/prefix`` (AWS, or an S3-compatible
store such as MinIO or Ceph through the standard ``AWS_ENDPOINT_URL``),
``gs://bucket/prefix``, or anything ``pyarrow.fs.FileSystem.from_uri`` knows.

Credentials come only from the store's standard chain (for S3: the
``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY``/``AWS_SESSION_TOKEN`` variables,
``AWS_PROFILE`` and config files, instance roles).  A URI carrying credentials
is refused, and every message names the URI with any user info and query
stripped and known secret values masked.

Failures are one line and fast (short timeouts, one attempt): an unknown
scheme, a malformed URI or a missing bucket is a :class:`ConfigError` (a bad
argument, exit 2); refused credentials or an unreachable endpoint is a
:class:`RoilqrError` (the run cannot proceed, exit 1).
"""

from __future__ import annotations

import os
import re
from datetime import timedelta
from pathlib import Path
from urllib.parse import parse_qsl, urlsplit

import pyarrow.fs as pafs

from roilqr_dist.errors import ConfigError, RoilqrError

from .runstore import SUMMARY_FILE as SUMMARY_FILE
from .runstore import RunStore as RunStore
from .runstore import StoreFile as StoreFile
from .runstore import first_line as _first_line
from .runstore import redact as redact

# (connect timeout s, seconds without a byte before a request fails, attempts).  The check before a run is
# short and single-attempt, so a wrong endpoint fails in seconds, not after minutes of SDK retries; the
# writes of a running job retry a little, so a transient hiccup does not cost it its results.
PROBE_LIMITS, WORK_LIMITS = (2.0, 3.0, 1), (3.0, 10.0, 3)
# Query options accepted in an s3:// URI (anything else, credentials above all, is refused).
S3_QUERY = ("region", "endpoint_override", "scheme")


def display_uri(uri: str) -> str:
    """The URI as it may be shown: no user info, no query (where secrets could hide)."""
    if "://" not in uri:
        return uri
    parts = urlsplit(uri)
    return redact(f"{parts.scheme}://{_bucket(parts)}{parts.path}")


def _bucket(parts) -> str:
    """The URI's authority without user info: the bucket, case kept (``hostname`` would lower-case it)."""
    return parts.netloc.rsplit("@", 1)[-1]


def as_file(path) -> StoreFile:
    """A StoreFile for a local path or a StoreFile (the writers and readers of driver.formats take either)."""
    if isinstance(path, StoreFile):
        return path
    path = Path(path)
    return StoreFile(open_dir(path.parent), path.name)


# Schemes pyarrow.fs.FileSystem.from_uri knows (checked without touching the network by check_uri).
KNOWN_SCHEMES = ("file", "s3", "s3a", "gs", "gcs", "hdfs", "viewfs", "abfs", "abfss", "az")


def check_uri(uri: str) -> str:
    """Reject, without any network call, a URI that can never be a results location (for `submit`)."""
    if "://" not in uri:
        return uri
    parts = urlsplit(uri)
    shown = display_uri(uri)
    if parts.scheme.lower() not in KNOWN_SCHEMES:
        raise ConfigError(
            f"{shown}: unknown storage scheme {parts.scheme!r} (use a path, file://, s3://BUCKET/PREFIX, "
            f"gs://BUCKET/PREFIX, or {', '.join(KNOWN_SCHEMES[4:])})"
        )
    if parts.username or parts.password:
        raise ConfigError(
            f"{shown}: credentials in the URI are not accepted; use the store's standard credential chain"
        )
    if parts.scheme.lower() in ("s3", "s3a", "gs", "gcs") and not _bucket(parts):
        raise ConfigError(f"{shown}: a store URI needs a bucket, {parts.scheme}://BUCKET/PREFIX")
    return uri


def open_dir(uri, create: bool = False) -> RunStore:
    """The results directory at ``uri`` (path or URI); ``create`` makes it (locally) and checks the bucket.

    Raises ConfigError for a URI that cannot be a results directory and
    RoilqrError when the store cannot be reached or refuses the credentials.
    """
    if isinstance(uri, RunStore):
        return uri
    text = os.fspath(uri) if isinstance(uri, os.PathLike) else str(uri)
    if not text:
        raise ConfigError("the results location is empty")
    if "://" not in text:
        return _local(Path(text), text, create)
    scheme = text.split("://", 1)[0].lower()
    parts = urlsplit(text)
    shown = display_uri(text)
    if parts.username or parts.password:
        raise ConfigError(
            f"{shown}: credentials in the URI are not accepted; use the store's standard credential chain (e.g. "
            "AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY)"
        )
    if scheme == "file":
        return _local(Path(parts.path), shown, create)
    probe = None
    if scheme in ("s3", "s3a"):
        fs, probe, root = _s3(parts, shown)
        store = RunStore(fs, root, shown, None, object_store=True)
    elif scheme in ("gs", "gcs") and not parts.query:
        if not _bucket(parts):
            raise ConfigError(f"{shown}: a GCS URI needs a bucket, gs://BUCKET/PREFIX")
        # from_uri would give the GCS client its default retry budget of 15 minutes.
        fs = pafs.GcsFileSystem(retry_time_limit=timedelta(seconds=WORK_LIMITS[1]))
        store = RunStore(fs, f"{_bucket(parts)}{parts.path}".rstrip("/"), shown, None, object_store=True)
    else:
        try:
            fs, root = pafs.FileSystem.from_uri(text)
        except ValueError as exc:  # pyarrow's ArrowInvalid: unknown scheme, malformed URI
            raise ConfigError(
                f"{shown}: not a results location ({_first_line(exc)}); use a path, file://, s3://bucket/prefix, "
                "gs://bucket/prefix"
            ) from None
        except OSError as exc:
            raise RoilqrError(f"cannot open {shown}: {_first_line(exc)}") from None
        if isinstance(fs, pafs.LocalFileSystem):
            return _local(Path(root), shown, create)
        store = RunStore(
            fs, root.rstrip("/"), shown, None, object_store=type(fs).__name__ in ("S3FileSystem", "GcsFileSystem")
        )
    _check_remote(store, create, probe)
    return store


def open_run(uri) -> RunStore:
    """An existing results directory to read (plot, evaluate, load, resume): a missing local one is a ConfigError."""
    store = open_dir(uri)
    if store.local_path is not None and not store.local_path.is_dir():
        raise ConfigError(f"no results directory {store.display!r}")
    return store


def _local(path: Path, shown: str, create: bool) -> RunStore:
    if create:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"{shown!r} cannot be used as a results directory ({exc.strerror or exc})") from None
    elif path.exists() and not path.is_dir():
        raise ConfigError(f"{shown!r} is not a directory")
    return RunStore(pafs.LocalFileSystem(), str(path.absolute()), shown, path, object_store=False)


def _s3(parts, shown: str) -> tuple[pafs.S3FileSystem, pafs.S3FileSystem, str]:
    """S3FileSystems (for the work, for the check) from the standard environment; pyarrow does not read AWS_ENDPOINT_URL
    itself."""
    bucket = _bucket(parts)
    if not bucket:
        raise ConfigError(f"{shown}: an S3 URI needs a bucket, s3://BUCKET/PREFIX")
    query = dict(parse_qsl(parts.query))
    unknown = sorted(set(query) - set(S3_QUERY))
    if unknown:
        raise ConfigError(
            f"{shown}: unsupported URI option(s) {', '.join(unknown)} (allowed: {', '.join(S3_QUERY)}; credentials "
            "come from the environment)"
        )
    kwargs: dict = {
        # One PutObject per file instead of a three-request multipart upload (the bucket is checked up front,
        # so nothing is lost by the open reporting failures only at close).
        "allow_delayed_open": True,
    }
    endpoint = (
        query.get("endpoint_override") or os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    )
    if endpoint:
        ep = urlsplit(endpoint if "://" in endpoint else f"{query.get('scheme', 'https')}://{endpoint}")
        if ep.scheme not in ("http", "https") or not ep.hostname:
            raise ConfigError(f"AWS_ENDPOINT_URL must be http(s)://HOST[:PORT], got {display_uri(endpoint)!r}")
        kwargs["endpoint_override"] = ep.netloc.rsplit("@", 1)[-1]
        kwargs["scheme"] = ep.scheme
    elif query.get("scheme"):
        kwargs["scheme"] = query["scheme"]
    region = query.get("region") or os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
    if not region and endpoint:
        region = "us-east-1"  # S3-compatible stores ignore it; saves the SDK a metadata-service lookup
    if not region:
        try:
            region = pafs.resolve_s3_region(bucket)
        except OSError as exc:
            raise _remote_error(shown, exc) from None
    kwargs["region"] = region

    def make(limits: tuple[float, float, int]) -> pafs.S3FileSystem:
        connect, request, attempts = limits
        retry = pafs.AwsStandardS3RetryStrategy(max_attempts=attempts)
        return pafs.S3FileSystem(connect_timeout=connect, request_timeout=request, retry_strategy=retry, **kwargs)

    try:
        return make(WORK_LIMITS), make(PROBE_LIMITS), f"{bucket}{parts.path}".rstrip("/")
    except (OSError, ValueError) as exc:
        raise RoilqrError(f"cannot open {shown}: {_first_line(exc)}") from None


# Words of an unreachable endpoint, checked first: its text names the endpoint, whose port may hold "403".
_UNREACHABLE = (
    "NETWORK_CONNECTION",
    "curlCode",
    "CURL error",
    "UNAVAILABLE",
    "resolve",
    "connect",
    "timed out",
    "Timeout",
)
_REFUSED = re.compile(r"ACCESS_DENIED|SIGNATURE_DOES_NOT_MATCH|INVALID_ACCESS_KEY|Forbidden|credentials|\b403\b")


def _remote_error(shown: str, exc: OSError) -> RoilqrError:
    text = _first_line(exc)
    if any(k in text for k in _UNREACHABLE):
        return RoilqrError(f"{shown}: cannot reach the store ({text}); check AWS_ENDPOINT_URL and the network")
    if _REFUSED.search(text):
        return RoilqrError(
            f"{shown}: the store refused the credentials ({text}); check AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY, "
            "AWS_PROFILE or the instance role"
        )
    return RoilqrError(f"{shown}: {text}")


def _check_remote(store: RunStore, create: bool, probe: pafs.FileSystem | None = None) -> None:
    """Fail now, in one line, if the bucket is missing, the credentials are refused or the endpoint is down."""
    bucket = store.root.split("/", 1)[0]
    fs = probe or store.fs
    try:
        bucket_info = fs.get_file_info(bucket) if store.object_store else None
        info = fs.get_file_info(store.root) if store.root else None
    except OSError as exc:
        raise _remote_error(store.display, exc) from None
    if bucket_info is not None and bucket_info.type == pafs.FileType.NotFound:
        raise ConfigError(
            f"{store.display}: bucket {bucket!r} does not exist (create it first; roilqr never creates buckets)"
        )
    if info is not None and info.type == pafs.FileType.File:
        raise ConfigError(f"{store.display} is a file, not a results directory")
    if create and not store.object_store:
        try:
            store.fs.create_dir(store.root, recursive=True)
        except OSError as exc:
            raise _remote_error(store.display, exc) from None
