"""driver.checkpoint: the JSON manifest + npz array files, locally and in an object store (moto on loopback).

Truth is the live LoopState of a real solve (serial burgers, small), compared
field by field with what loads back, arrays bit for bit; the files are read
with plain ``json`` / ``numpy`` where the format itself is checked.
"""

from __future__ import annotations

import dataclasses
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from driver import checkpoint, storage
from driver.formats import CHECKPOINT_FORMAT
from roilqr_dist.backend import SerialBackend
from roilqr_dist.config import resolve
from roilqr_dist.errors import ConfigError, RoilqrError
from roilqr_dist.solver import solve

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from checkpoint_cost import json_save  # noqa: E402 - from benchmarks/, on the path just above

SETTINGS = {"n_nodes": 20, "T": 8, "seed": 3}


def deep_equal(a, b, where: str = "state") -> None:
    """a == b, arrays bit for bit (NaN equal to NaN), dataclasses and containers member by member."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), where
        assert a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            deep_equal(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            deep_equal(x, y, f"{where}.{i}")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            deep_equal(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, float) and np.isnan(a):
        assert isinstance(b, float) and np.isnan(b), where
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


def solve_saving(out, background: bool = True):
    """A real solve that checkpoints into ``out`` after every iteration as ``roilqr run`` does
    (``checkpoint.save``), or with a Writer that writes in the foreground; the live states it saved, as copies."""
    run_config = resolve("burgers", SETTINGS)
    problem = run_config.build_problem()
    states = []
    with checkpoint.Writer(out, run_config, background=False) as writer, SerialBackend(problem) as backend:

        def on_iteration(record, state):
            if background:
                checkpoint.save(out, run_config, state)
            else:
                writer.save(state)
            states.append(dataclasses.replace(state, records=list(state.records), simulations=dict(state.simulations)))

        solve(problem, run_config.solver, backend, on_iteration=on_iteration)
    return run_config, states


@pytest.fixture(params=["local", "s3"])
def location(request, tmp_path):
    if request.param == "local":
        return tmp_path / "run"
    return request.getfixturevalue("s3_env").uri


def test_every_field_round_trips_bit_exactly(location):
    run_config, states = solve_saving(location)
    loaded_config, loaded = checkpoint.load(location)
    assert loaded_config == run_config
    deep_equal(loaded, states[-1])
    assert len(loaded.basis_state.memory) >= 1  # the write-once part is exercised


def test_arrays_are_in_npz_files_and_unchanged_ones_are_written_once(tmp_path):
    out = tmp_path / "run"
    _, states = solve_saving(out)
    manifest = json.loads((out / "checkpoint.json").read_text())
    assert manifest["format"] == CHECKPOINT_FORMAT
    state = manifest["state"]
    assert set(state["controls"]) == {"$npz", "key"}
    memory = state["basis_state"]["memory"]
    assert memory and all(set(ref) == {"$npz", "key"} for ref in memory)
    # a remembered trajectory lives in the file of the iteration that first saved it, read here with numpy alone
    final = states[-1]
    for ref, trajectory in zip(memory, final.basis_state.memory, strict=True):
        with np.load(io.BytesIO((out / ref["$npz"]).read_bytes()), allow_pickle=False) as data:
            np.testing.assert_array_equal(data[ref["key"]], trajectory)
    first_saved = {int(ref["$npz"].split("-")[1]) for ref in memory}
    assert min(first_saved) < final.iteration  # referenced again, not rewritten by the last save
    # only the array files the manifest names are left
    named = {ref["$npz"] for ref in _refs(state)}
    assert sorted(p.name for p in out.iterdir()) == sorted({"checkpoint.json", *named})


def test_a_new_writer_over_an_old_checkpoint_leaves_only_its_own_files(tmp_path):
    out = tmp_path / "run"
    solve_saving(out)
    old = {p.name for p in out.glob("checkpoint-*.npz")}
    run_config, state = checkpoint.load(out)
    checkpoint.save(out, run_config, state)  # a resumed run's first save: every array rewritten
    new = {p.name for p in out.glob("checkpoint-*.npz")}
    assert new and not new & old
    deep_equal(checkpoint.load(out)[1], state)


def test_the_all_json_format_1_still_loads(tmp_path):
    out = tmp_path / "run"
    run_config, states = solve_saving(out)
    state = states[-1]
    old = storage.open_dir(tmp_path / "old", create=True)
    json_save(old, run_config, state)  # the benchmark's copy of the format-1 writer
    _, loaded = checkpoint.load(tmp_path / "old")
    for name in ("iteration", "controls", "mu", "initial_cost", "seconds", "records", "simulations", "basis_state"):
        deep_equal(getattr(loaded, name), getattr(state, name), name)


def test_bad_checkpoints_are_one_line(tmp_path):
    out = tmp_path / "run"
    solve_saving(out, background=False)
    manifest = json.loads((out / "checkpoint.json").read_text())
    (out / "checkpoint.json").write_text(json.dumps({**manifest, "format": "roilqr-checkpoint/9"}))
    with pytest.raises(ConfigError, match=r"has format 'roilqr-checkpoint/9', expected roilqr-checkpoint/2"):
        checkpoint.load(out)
    (out / "checkpoint.json").write_text(json.dumps(manifest))
    for path in out.glob("checkpoint-*.npz"):
        path.unlink()
    with pytest.raises(ConfigError) as info:
        checkpoint.load(out)
    assert "has no checkpoint-" in str(info.value) and "\n" not in str(info.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="a run there stopped before its first iteration's checkpoint"):
        checkpoint.load(empty)


def test_a_write_error_surfaces_at_the_next_save_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    out = tmp_path / "run"
    run_config, states = solve_saving(out)
    writer = checkpoint.Writer(out, run_config)
    original = storage.RunStore.write_bytes

    def full_disk(store, name, data):
        if name == "checkpoint.json":
            raise RoilqrError(f"cannot write {store.uri(name)}: No space left on device")
        return original(store, name, data)

    monkeypatch.setattr(storage.RunStore, "write_bytes", full_disk)
    writer.save(states[0])
    with pytest.raises(RoilqrError, match="No space left"):
        writer.close()
    deep_equal(checkpoint.load(out)[1], states[-1])  # the checkpoint in place is untouched


def _refs(value):
    if isinstance(value, dict):
        if "$npz" in value:
            yield value
            return
        for v in value.values():
            yield from _refs(v)
    elif isinstance(value, list):
        for v in value:
            yield from _refs(v)
