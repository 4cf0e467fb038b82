"""The files of a results directory: their names, formats, schemas, and the one atomic writer.

Every artifact a run leaves (``summary.json``, ``checkpoint.json``,
``iterations.parquet``, ``trajectory.parquet``, ``policy.npz``, the plots,
``evaluation.parquet``) is named here, and every byte of them goes through
:func:`write_bytes` into the results location of :mod:`driver.storage`: a local
directory (temporary name, fsync, rename) or an object store (one object
written whole), so a reader never sees half a file and a killed driver never
leaves one.  A ``path`` here is a local Path or a ``store / name``
(:class:`~driver.storage.StoreFile`).  Readers turn a missing or damaged file
into one :class:`ConfigError` line.
The schemas are documented in docs/results.md.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from roilqr_dist.errors import ConfigError
from roilqr_dist.policy import FeedbackPolicy

from .runstore import SUMMARY_FILE as SUMMARY_FILE  # named where the store checks a run is complete
from .storage import StoreFile, as_file

CHECKPOINT_FILE = "checkpoint.json"
ITERATIONS_FILE = "iterations.parquet"
TRAJECTORY_FILE = "trajectory.parquet"
POLICY_FILE = "policy.npz"
EVALUATION_FILE = "evaluation.parquet"
EVALUATION_PLOT = "evaluation.png"

SUMMARY_FORMAT = "roilqr-summary/1"
CHECKPOINT_FORMAT = "roilqr-checkpoint/2"
ITERATIONS_FORMAT = "roilqr-iterations/1"
TRAJECTORY_FORMAT = "roilqr-trajectory/1"
EVALUATION_FORMAT = "roilqr-evaluation/1"


# ---- writing -----------------------------------------------------------------


def write_bytes(path: Path | StoreFile, data: bytes) -> StoreFile:
    """The one writer, through :mod:`driver.storage`: local temp file, fsync, rename; in a store one whole object."""
    return as_file(path).write_bytes(data)


def write_text(path: Path, text: str) -> Path:
    return write_bytes(path, text.encode())


def write_json(path: Path, data: Any, indent: int = 2) -> Path:
    return write_text(path, json.dumps(data, indent=indent, default=json_default))


def parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def write_parquet(table: pa.Table, path: Path) -> Path:
    return write_bytes(path, parquet_bytes(table))


def write_policy(policy: FeedbackPolicy, path: Path) -> Path:
    return write_bytes(path, policy.to_bytes())


def json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# ---- reading -----------------------------------------------------------------


def read_json(path: Path, missing: str, prefix: str = "") -> dict[str, Any]:
    """Parse a JSON file, turning a missing or corrupt file into a one-line ConfigError."""
    file = as_file(path)
    try:
        return json.loads(file.read_text())
    except ConfigError:  # the storage layer's "has no FILE"
        if file.exists():
            raise
        raise ConfigError(f"{prefix}{missing}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{prefix}{path} is not valid JSON ({exc})") from None


def read_table(path: Path, fmt: str) -> tuple[pa.Table, dict[str, str]]:
    """A Parquet file of format ``fmt`` and its schema metadata (decoded to str)."""
    path = as_file(path)
    if not path.exists():
        raise ConfigError(f"{path.parent} has no {path.name} (is it a results directory of `roilqr run`?)")
    try:
        table = pq.read_table(pa.BufferReader(path.read_bytes()))
    except (OSError, pa.ArrowInvalid) as exc:
        raise ConfigError(f"cannot read {path} ({exc})") from None
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    if meta.get("format") != fmt:
        raise ConfigError(f"{path} has format {meta.get('format')!r}, expected {fmt}")
    return table, meta


def read_policy(path: Path) -> FeedbackPolicy:
    path = as_file(path)
    try:
        data = path.read_bytes()
    except ConfigError:
        raise ConfigError(f"no policy file {str(path)!r}") from None
    return FeedbackPolicy.from_bytes(data, str(path))


# ---- schema metadata ---------------------------------------------------------


def metadata(fmt: str, **items: Any) -> dict[bytes, bytes]:
    """Schema metadata: ``format`` plus items, strings as they are and everything else as JSON."""
    meta = {"format": fmt}
    for key, value in items.items():
        meta[key] = value if isinstance(value, str) else json.dumps(value)
    return {k.encode(): v.encode() for k, v in meta.items()}


def decode_metadata(value: str) -> Any:
    """A metadata value: JSON for numbers, lists, objects, booleans and null; anything else is a plain string."""
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def fixed_list_to_numpy(column: pa.ChunkedArray | pa.Array, width: int) -> np.ndarray:
    """A fixed_size_list<double>[width] column as a [rows, width] array (null rows become NaN)."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    out = np.full((len(arr), width), np.nan)
    valid = ~np.asarray(arr.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    values = arr.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
    out[valid] = values if len(values) == valid.sum() else values[valid]
    return out


# ---- schemas -----------------------------------------------------------------


def iterations_schema(phases: tuple[str, ...]) -> pa.Schema:
    fields = [
        pa.field("iteration", pa.int32(), nullable=False),
        pa.field("cost", pa.float64(), nullable=False),
        pa.field("relative_decrease", pa.float64(), nullable=False),
        pa.field("modes", pa.int32(), nullable=False),
        pa.field("energy_captured", pa.float64(), nullable=False),
        pa.field("pairs", pa.int32(), nullable=False),
        pa.field("step", pa.float64(), nullable=False),
        pa.field("mu", pa.float64(), nullable=False),
        pa.field("workers", pa.int32(), nullable=False),
        pa.field("clamped", pa.int32(), nullable=False),
        # the reduced model's check (roilqr_dist.adaptive): NaN where an iteration had no value
        pa.field("trust_ratio", pa.float64(), nullable=False),
        pa.field("predicted_decrease", pa.float64(), nullable=False),
        pa.field("holdout_residual", pa.float64(), nullable=False),
        pa.field("trusted", pa.bool_(), nullable=False),
        pa.field("basis_level", pa.string(), nullable=False),
        pa.field("memory", pa.int32(), nullable=False),
        # the full-order certificate (roilqr_dist.certificate): null where the iteration did not check
        pa.field("certificate", pa.float64(), nullable=True),
        pa.field("certified", pa.bool_(), nullable=False),
        pa.field("gradient_norm", pa.float64(), nullable=True),
        pa.field("refine_step", pa.float64(), nullable=False),
    ]
    fields += [pa.field(f"seconds_{phase}", pa.float64(), nullable=False) for phase in phases]
    # of those, the driver's own seconds in the model's step (all of them with the serial backend, none on a pool)
    fields.append(pa.field("seconds_in_simulator", pa.float64(), nullable=False))
    return pa.schema(fields)


def trajectory_schema(n_x: int, n_u: int) -> pa.Schema:
    return pa.schema(
        [
            pa.field("t", pa.int32(), nullable=False),
            pa.field("x", pa.list_(pa.float64(), n_x), nullable=False),
            pa.field("u", pa.list_(pa.float64(), n_u), nullable=True),
            pa.field("cost_t", pa.float64(), nullable=False),
        ]
    )


def evaluation_schema() -> pa.Schema:
    return pa.schema(
        [
            pa.field("episode", pa.int32(), nullable=False),
            pa.field("cost_closed_loop", pa.float64(), nullable=False),
            pa.field("cost_open_loop", pa.float64(), nullable=False),
        ]
    )


def read_evaluation(path: Path) -> dict[str, Any]:
    """evaluation.parquet as columns plus its decoded metadata under ``meta``."""
    table, meta = read_table(path, EVALUATION_FORMAT)
    out: dict[str, Any] = {name: table.column(name).to_numpy() for name in table.column_names}
    out["meta"] = {k: decode_metadata(v) for k, v in meta.items()}
    return out
