"""Per-iteration checkpoints: enough to continue a run bit-exactly, cheap to write at any grid size.

A checkpoint (format ``roilqr-checkpoint/2``) is a unit of files in the results location:

* ``checkpoint-<iteration>-<token>.npz``: the arrays first written at that iteration (``numpy.savez``, no pickle;
  ``token`` is random per writing process, so no two runs ever share a name);
* ``checkpoint.json``: the manifest, written last: the resolved config and every field of
  :class:`~roilqr_dist.solver.LoopState` as JSON, where each array is a reference
  ``{"$npz": FILE, "key": KEY}`` into one of those files.

The manifest replaces the previous one atomically (:mod:`driver.storage`), and an
array file is deleted only after a manifest that no longer names it is in place,
so a kill at any moment leaves a complete, loadable checkpoint, on a local disk
and in an object store alike (where no multi-object write is atomic).  An array
that is the same object as one this writer has already written (the basis
memory's remembered trajectories, ``LoopState.basis_state.memory``) is referenced
again, not rewritten: at 512² a checkpoint writes what the iteration changed
(controls, gains, its basis, records), not the remembered 11 x 262 144
trajectories again.  The writing itself runs on a
background thread while the next iteration computes (:class:`Writer`); the
last iteration's checkpoint is in place before the run writes its results.

The codec follows LoopState's type hints: arrays (``np.ndarray``, tuples of them,
``None``) go to the npz files, scalars, dicts, lists and dataclasses (records, the
basis state, any record holding small arrays) to JSON, so a new LoopState field
needs no code here.  JSON floats round-trip exactly (repr, NaN included).  The
iteration count is also the position of every keyed random stream, so nothing
else about the random state needs saving.  A ``roilqr-checkpoint/1`` file (all
JSON) still loads.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import re
import secrets
import types
import typing
import zipfile
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from roilqr_dist.config import RunConfig, from_dict
from roilqr_dist.errors import ConfigError
from roilqr_dist.solver import LoopState

from .formats import CHECKPOINT_FILE, CHECKPOINT_FORMAT, json_default, read_json, write_text
from .storage import RunStore, open_dir, open_run

log = logging.getLogger(__name__)

LEGACY_FORMAT = "roilqr-checkpoint/1"
ARRAY_FILE = re.compile(r"^checkpoint-\d+-[0-9a-f]+\.npz$")
NO_CHECKPOINT = (
    "{where} has no {name}: a run there stopped before its first iteration's checkpoint (or none ran there), so "
    "there is nothing to resume; start it again with the same `roilqr run PROBLEM [--set ...] --output {where}`"
)


# ---- encoding: values -> JSON with array references ------------------------


def _encode(value: Any, key: str, put) -> Any:
    """``value`` as JSON; each array goes through ``put(key, array)``, which returns its reference."""
    if isinstance(value, np.ndarray):
        return put(key, value)
    if isinstance(value, np.generic):
        return value.item()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _encode(getattr(value, f.name), f"{key}.{f.name}", put) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_encode(v, f"{key}.{i}", put) for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {str(k): _encode(v, f"{key}.{k}", put) for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"checkpoint: {key} is a {type(value).__name__}, which has no stored form")


# ---- decoding: JSON + arrays -> values of the hinted types -------------------


def _decode(hint: Any, value: Any, arrays) -> Any:
    """``value`` rebuilt as ``hint`` (a type hint of LoopState or of a dataclass inside it)."""
    if isinstance(value, dict) and "$npz" in value:
        return arrays(value["$npz"], value["key"])
    if value is None:
        return None
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        return _decode(options[0], value, arrays) if len(options) == 1 else value
    if hint is np.ndarray:
        return np.asarray(value, dtype=float)  # a roilqr-checkpoint/1 list
    if dataclasses.is_dataclass(hint):
        hints = typing.get_type_hints(hint)
        known = {f.name for f in dataclasses.fields(hint)}
        return hint(**{k: _decode(hints[k], v, arrays) for k, v in value.items() if k in known})
    if origin in (tuple, list):
        fixed = origin is tuple and args and args[-1] is not Ellipsis  # tuple[float, float, int]: one hint each
        inner = [args[i] if fixed else (args[0] if args else Any) for i in range(len(value))]
        items = [_decode(h, v, arrays) for h, v in zip(inner, value, strict=True)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        inner = args[1] if len(args) == 2 else Any
        return {k: _decode(inner, v, arrays) for k, v in value.items()}
    if hint in (int, float, str, bool):
        return hint(value)
    return value


# ---- writing -------------------------------------------------------------------


class Writer:
    """Writes the checkpoints of one run into one results location, each array object once.

    ``save`` encodes the state at once (the solver goes on replacing its fields)
    and writes it on a background thread, one checkpoint at a time: the next
    ``save`` and ``close`` (or leaving the ``with`` block) wait for the previous
    write, so the checkpoint of the last iteration is in place before anything
    else is written, and a write error surfaces there.  Arrays are never changed
    in place by the solver (each iteration makes new ones), which is what lets
    an array object that was written once be referenced from then on.
    """

    def __init__(self, out_dir, run_config: RunConfig, background: bool = True):
        self.store: RunStore = open_dir(out_dir)
        self.config = run_config.to_dict()
        self.token = secrets.token_hex(4)
        self.bytes_written = 0
        self._written: dict[int, tuple[np.ndarray, dict[str, str]]] = {}  # id -> (array kept alive, its reference)
        self._files: set[str] | None = None  # array files in the location that the next manifest may orphan
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="checkpoint") if background else None
        self._pending: Future | None = None

    def save(self, state: LoopState) -> None:
        """Queue the checkpoint of ``state``: its new arrays' file first, the manifest last, then the cleanup."""
        self.wait()
        name = f"checkpoint-{state.iteration:04d}-{self.token}.npz"
        new: dict[str, np.ndarray] = {}
        seen: dict[int, tuple[np.ndarray, dict[str, str]]] = {}

        def put(key: str, array: np.ndarray) -> dict[str, str]:
            known = seen.get(id(array)) or self._written.get(id(array))
            if known is None or known[0] is not array:
                new[key] = array
                known = (array, {"$npz": name, "key": key})
            seen[id(array)] = known
            return known[1]

        fields = {f.name: _encode(getattr(state, f.name), f.name, put) for f in dataclasses.fields(state)}
        manifest = {"format": CHECKPOINT_FORMAT, "config": self.config, "state": fields}
        self._written = seen  # only what the manifest about to be in place references may be referenced again
        used = {ref["$npz"] for _, ref in seen.values()}
        if self._pool is None:
            self._write(name, new, manifest, used)
        else:
            self._pending = self._pool.submit(self._write, name, new, manifest, used)

    def _write(self, name: str, new: dict[str, np.ndarray], manifest: dict, used: set[str]) -> None:
        if self._files is None:
            self._files = {n for n in self.store.list() if ARRAY_FILE.match(n)}
        if new:
            buffer = io.BytesIO()
            np.savez(buffer, allow_pickle=False, **new)
            self.bytes_written += buffer.tell()
            self.store.write_bytes(name, buffer.getbuffer())
            self._files.add(name)
        text = json.dumps(manifest, default=json_default)
        self.bytes_written += len(text)
        write_text(self.store / CHECKPOINT_FILE, text)
        for stale in sorted(self._files - used):  # after the manifest that no longer names them is in place
            try:
                self.store.delete(stale)
            except OSError as exc:  # a leftover file costs space, never correctness: the next writer deletes it
                log.warning("could not delete %s: %s", self.store.uri(stale), exc)
        self._files = set(used)

    def wait(self) -> None:
        """Block until the queued checkpoint is written; raise its error if it failed."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.result()

    def close(self) -> None:
        try:
            self.wait()
        finally:
            if self._pool is not None:
                self._pool.shutdown()

    def __enter__(self) -> Writer:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        if kind is None:
            self.close()
            return
        try:  # the run failed: still finish the last checkpoint, but report the run's own error
            self.close()
        except Exception as error:  # noqa: BLE001
            log.warning("the last checkpoint was not written: %s", error)


# The open Writer of each location: the one of the loop state saved there last.
_writers: dict[str, tuple[LoopState, Writer]] = {}


def save(out_dir, run_config: RunConfig, state: LoopState) -> None:
    """Checkpoint ``state`` into ``out_dir`` (what ``roilqr run`` calls after every iteration).

    The saves of one loop state (one solve) to one location share a
    :class:`Writer`, so its arrays are written once and the writing overlaps the
    next iteration; the save of a state that carries its stop decision (the
    loop's last) is complete when this returns, and so is any earlier one once a
    save of another state there, or a :func:`load` of the location, begins.
    """
    store = open_dir(out_dir)
    open_one = _writers.get(store.uri())
    if open_one is None or open_one[0] is not state:
        _close(store.uri())
        open_one = _writers[store.uri()] = (state, Writer(store, run_config))
    open_one[1].save(state)
    if state.stop is not None:
        _close(store.uri())


def _close(uri: str) -> None:
    """Finish and forget the open Writer of the location ``uri`` (its write error, if any, is raised here)."""
    open_one = _writers.pop(uri, None)
    if open_one is not None:
        open_one[1].close()


# ---- reading -------------------------------------------------------------------


def load(out_dir) -> tuple[RunConfig, LoopState]:
    """The config and loop state of the checkpoint in ``out_dir``; anything wrong is one ConfigError line."""
    store = open_run(out_dir)
    _close(store.uri())  # a checkpoint still being written here is finished first
    path = store / CHECKPOINT_FILE
    payload = read_json(path, NO_CHECKPOINT.format(where=store.display, name=CHECKPOINT_FILE), "--resume: ")
    fmt = payload.get("format")
    if fmt == LEGACY_FORMAT:
        basis = {"memory": payload.get("basis_memory", []), "level": payload.get("basis_level", 0)}
        fields = {**payload, "basis_state": basis}
    elif fmt == CHECKPOINT_FORMAT:
        fields = payload.get("state")
    else:
        raise ConfigError(f"--resume: {path} has format {fmt!r}, expected {CHECKPOINT_FORMAT} (or {LEGACY_FORMAT})")
    opened: dict[str, dict[str, np.ndarray]] = {}

    def arrays(name: str, key: str) -> np.ndarray:
        if name not in opened:
            if not ARRAY_FILE.match(name):
                raise ValueError(f"{name!r} is not a checkpoint array file")
            with np.load(io.BytesIO(store.read_bytes(name)), allow_pickle=False) as data:
                opened[name] = {k: data[k] for k in data.files}
        return opened[name][key]

    try:
        run_config = from_dict(payload["config"])
        hints = typing.get_type_hints(LoopState)
        known = {f.name for f in dataclasses.fields(LoopState)}
        state = LoopState(**{k: _decode(hints[k], v, arrays) for k, v in fields.items() if k in known})
    except (KeyError, TypeError, ValueError, AttributeError, OSError, zipfile.BadZipFile) as exc:
        raise ConfigError(f"--resume: {path} is incomplete or damaged ({type(exc).__name__}: {exc})") from None
    return run_config, state
