"""Results in an object store through the CLI and the job submission (moto's S3 server on loopback).

What a user sees: `roilqr run --output s3://...`, `--resume`, `plot`, `evaluate`,
`fetch`, `submit`'s runtime_env and job metadata, and the bad inputs (exit
status, one line, no secret, no summary.json left).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import pytest

from driver import checkpoint, remote, storage
from driver.cli import build_parser, main
from roilqr_dist.errors import ConfigError


def _submit_args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["submit", "burgers", *argv])


# ---- submit: what travels to the job ----------------------------------------


def test_submit_sends_the_endpoint_not_the_secrets(s3_env):
    args = _submit_args("--output", s3_env.uri)
    env = remote.runtime_env(args)["env_vars"]
    assert env["AWS_ENDPOINT_URL"] == s3_env.server.endpoint and env["AWS_REGION"] == "us-east-1"
    assert not set(env) & set(remote.CREDENTIAL_ENV)
    assert s3_env.server.secret_key not in json.dumps(remote.runtime_env(args))
    assert remote.job_metadata(args) == {"roilqr_output": s3_env.uri}
    words = remote.entrypoint(args).split()
    assert words[words.index("--output") + 1] == s3_env.uri


def test_send_credentials_is_an_explicit_opt_in(s3_env, monkeypatch):
    env = remote.runtime_env(_submit_args("--output", s3_env.uri, "--send-credentials"))["env_vars"]
    assert (
        env["AWS_ACCESS_KEY_ID"] == s3_env.server.access_key
        and env["AWS_SECRET_ACCESS_KEY"] == s3_env.server.secret_key
    )
    monkeypatch.delenv("AWS_ACCESS_KEY_ID")
    monkeypatch.delenv("AWS_SECRET_ACCESS_KEY")
    with pytest.raises(ConfigError, match="--send-credentials"):
        remote.runtime_env(_submit_args("--send-credentials"))


def test_job_metadata_never_holds_uri_secrets():
    args = _submit_args("--output", "s3://bucket/run?region=eu-west-1")
    assert remote.job_metadata(args) == {"roilqr_output": "s3://bucket/run"}


@pytest.mark.parametrize(
    "uri, needle",
    [
        ("nosuch://bucket/run", "unknown storage scheme"),
        ("s3://KEY:SECRETVALUE@bucket/run", "credentials in the URI"),
        ("s3:///run", "needs a bucket"),
    ],
)
def test_submit_rejects_a_bad_uri_before_contacting_anything(uri, needle, capsys):
    code = main(["submit", "burgers", "--output", uri, "--address", "http://127.0.0.1:9"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and needle in err, err
    assert "SECRETVALUE" not in err


# ---- fetch -------------------------------------------------------------------


def test_fetch_refuses_an_unfinished_run_in_one_line(s3_env, tmp_path, capsys):
    store = storage.open_dir(s3_env.uri, create=True)
    store.write_text("checkpoint.json", '{"iteration": 2}')
    dest = tmp_path / "down"
    assert main(["fetch", s3_env.uri, str(dest)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no summary.json yet" in err and "--partial" in err, err
    assert not dest.exists()
    assert main(["fetch", s3_env.uri, str(dest), "--partial"]) == 0
    assert json.loads((dest / "checkpoint.json").read_text()) == {"iteration": 2}
    assert not (dest / "summary.json").exists()


def test_fetch_a_missing_bucket_is_one_line(s3_env, tmp_path, capsys):
    assert main(["fetch", "s3://no-such-bucket-here/run", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "does not exist" in err and s3_env.server.secret_key not in err


# ---- runs to the store -------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["allen_cahn", "--set", "N=16", "--set", "max_iter=4", "--backend", "serial", "--quiet"]
# Fields that legitimately differ between two runs of the same seed: wall-clock times and the run info.
VOLATILE_SUMMARY = ("seconds", "seconds_by_phase", "run")
VOLATILE_RECORD = ("seconds", "simulator_seconds")  # wall times


def _raw(server) -> pafs.S3FileSystem:
    """pyarrow alone, with the test server's key: the independent reader."""
    return pafs.S3FileSystem(
        access_key=server.access_key,
        secret_key=server.secret_key,
        endpoint_override=server.endpoint.split("://", 1)[1],
        scheme="http",
        region="us-east-1",
    )


def _raw_bytes(fs: pafs.S3FileSystem, key: str) -> bytes:
    with fs.open_input_file(key) as src:
        return src.read()


def _iteration(manifest: str) -> int:
    return json.loads(manifest)["state"]["iteration"]


def _unstamped(names) -> list[str]:
    """File names with a checkpoint array file's iteration and writer token taken out (they differ per run)."""
    return sorted(re.sub(r"^checkpoint-\d+-[0-9a-f]+\.npz$", "checkpoint-ITER-TOKEN.npz", n) for n in names)


def _assert_same_checkpoint(a, b) -> None:
    """The two checkpoints hold the same loop state (wall times and pool-only record fields aside), bit for bit."""
    (config_a, state_a), (config_b, state_b) = checkpoint.load(a), checkpoint.load(b)
    assert config_a == config_b and state_a.iteration == state_b.iteration
    np.testing.assert_array_equal(state_a.controls, state_b.controls)
    assert len(state_a.basis_state.memory) == len(state_b.basis_state.memory)
    for x, y in zip(state_a.basis_state.memory, state_b.basis_state.memory, strict=True):
        np.testing.assert_array_equal(x, y)
    assert _stable({"records": [r.to_dict() for r in state_a.records]}) == _stable(
        {"records": [r.to_dict() for r in state_b.records]}
    )


def _raw_names(fs: pafs.S3FileSystem, prefix: str) -> list[str]:
    return sorted(
        i.base_name
        for i in fs.get_file_info(pafs.FileSelector(prefix, allow_not_found=True))
        if i.type == pafs.FileType.File
    )


def _stable(doc: dict) -> dict:
    out = {k: v for k, v in doc.items() if k not in VOLATILE_SUMMARY}
    if "records" in out:
        out["records"] = [{k: v for k, v in r.items() if k not in VOLATILE_RECORD} for r in out["records"]]
    return out


def _cli(*argv: str, env: dict | None = None, timeout: float = 240) -> subprocess.CompletedProcess:
    full = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0", **(env or {}))
    return subprocess.run(
        [sys.executable, "-m", "driver", *argv],
        check=False,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=full,
        cwd=ROOT,
    )


@pytest.mark.slow
def test_run_to_s3_writes_every_artifact_equal_to_a_local_run(s3_env, tmp_path):
    local = tmp_path / "local"
    assert main(["run", *SMALL, "--output", str(local)]) == 0
    assert main(["run", *SMALL, "--output", s3_env.uri]) == 0
    fs, prefix = _raw(s3_env.server), s3_env.uri.removeprefix("s3://")
    names = _raw_names(fs, prefix)
    assert _unstamped(names) == _unstamped(p.name for p in local.iterdir())
    assert {
        "summary.json",
        "checkpoint.json",
        "iterations.parquet",
        "trajectory.parquet",
        "policy.npz",
        "convergence.png",
        "state.png",
        "controls.png",
    } <= set(names)
    assert _stable(json.loads(_raw_bytes(fs, f"{prefix}/summary.json"))) == _stable(
        json.loads((local / "summary.json").read_text())
    )
    _assert_same_checkpoint(s3_env.uri, local)
    iterations = pq.read_table(f"{prefix}/iterations.parquet", filesystem=fs)
    reference = pq.read_table(local / "iterations.parquet")
    assert iterations.schema == reference.schema and iterations.schema.metadata == reference.schema.metadata
    for column in (c for c in reference.column_names if not c.startswith("seconds_")):
        assert iterations.column(column).equals(reference.column(column)), column
    assert pq.read_table(f"{prefix}/trajectory.parquet", filesystem=fs).equals(
        pq.read_table(local / "trajectory.parquet"), check_metadata=True
    )
    with (
        np.load(io.BytesIO(_raw_bytes(fs, f"{prefix}/policy.npz")), allow_pickle=False) as a,
        np.load(local / "policy.npz", allow_pickle=False) as b,
    ):
        assert sorted(a.files) == sorted(b.files)
        for key in b.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    for png in (n for n in names if n.endswith(".png")):
        assert _raw_bytes(fs, f"{prefix}/{png}").startswith(b"\x89PNG\r\n\x1a\n"), png
    assert not any(n.startswith(".") for n in names)  # no temporaries in the store


@pytest.mark.slow
def test_resume_from_the_store_after_killing_the_driver(s3_env, tmp_path):
    """SIGKILL the driver mid-run writing to S3, resume from the store: the final cost of an uninterrupted run."""
    args = ["allen_cahn", "--set", "N=48", "--set", "tol=0", "--set", "max_iter=12", "--backend", "serial", "--quiet"]
    assert main(["run", *args, "--output", str(tmp_path / "full")]) == 0
    store = storage.open_dir(s3_env.uri)
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    proc = subprocess.Popen([sys.executable, "-m", "driver", "run", *args, "--output", s3_env.uri], env=env, cwd=ROOT)
    deadline = time.time() + 120
    try:
        while time.time() < deadline:
            if store.exists("checkpoint.json") and _iteration(store.read_text("checkpoint.json")) >= 3:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert 3 <= checkpoint.load(s3_env.uri)[1].iteration < 12, "the driver was not killed mid-run"
    assert not store.exists("summary.json")
    resumed = _cli("run", "--resume", s3_env.uri, "--backend", "serial", "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    a = json.loads((tmp_path / "full" / "summary.json").read_text())
    b = json.loads(store.read_text("summary.json"))
    assert b["run"]["resumed"] is True
    assert [r["cost"] for r in a["records"]] == [r["cost"] for r in b["records"]]
    assert a["final_cost"] == b["final_cost"] and a["initial_cost"] == b["initial_cost"]
    np.testing.assert_array_equal(
        checkpoint.load(tmp_path / "full")[1].controls, checkpoint.load(s3_env.uri)[1].controls
    )


@pytest.mark.slow
def test_plot_evaluate_and_load_on_the_uri(s3_env, tmp_path):
    from driver import api

    local = tmp_path / "local"
    assert main(["run", *SMALL, "--output", str(local)]) == 0
    assert main(["run", *SMALL, "--output", s3_env.uri]) == 0
    fs, prefix = _raw(s3_env.server), s3_env.uri.removeprefix("s3://")
    fs.delete_file(f"{prefix}/state.png")
    assert main(["plot", s3_env.uri]) == 0
    assert _raw_bytes(fs, f"{prefix}/state.png").startswith(b"\x89PNG")  # redrawn from the store's files alone
    evaluate = ["--backend", "serial", "--episodes", "3", "--noise", "0.02", "--seed", "5"]
    assert main(["evaluate", str(local), *evaluate]) == 0
    assert main(["evaluate", s3_env.uri, *evaluate]) == 0
    got = pq.read_table(f"{prefix}/evaluation.parquet", filesystem=fs)
    want = pq.read_table(local / "evaluation.parquet")
    for column in want.column_names:
        assert got.column(column).equals(want.column(column)), column
    assert _raw_bytes(fs, f"{prefix}/evaluation.png").startswith(b"\x89PNG")
    remote, here = api.load(s3_env.uri), api.load(local)
    assert remote.final_cost == here.final_cost
    np.testing.assert_array_equal(remote.controls, here.controls)
    np.testing.assert_array_equal(remote.states, here.states)


@pytest.mark.slow
def test_fetch_copies_a_finished_run(s3_env, tmp_path):
    assert main(["run", *SMALL, "--output", s3_env.uri]) == 0
    dest = tmp_path / "down"
    assert main(["fetch", s3_env.uri, str(dest)]) == 0
    fs, prefix = _raw(s3_env.server), s3_env.uri.removeprefix("s3://")
    assert sorted(p.name for p in dest.iterdir()) == _raw_names(fs, prefix)
    for p in dest.iterdir():
        assert p.read_bytes() == _raw_bytes(fs, f"{prefix}/{p.name}"), p.name


# ---- bad inputs through the CLI: exit status, one line, no secret, no summary.json, fast -----


def _bad_run(uri: str, code: int, env: dict | None = None, secrets: tuple[str, ...] = ()) -> str:
    started = time.monotonic()
    done = _cli("run", *SMALL, "--output", uri, env=env, timeout=120)
    elapsed = time.monotonic() - started
    lines = done.stderr.strip().splitlines()
    assert done.returncode == code, done.stderr
    assert len(lines) == 1 and lines[0].startswith("roilqr: error:"), done.stderr
    assert "Traceback" not in done.stderr + done.stdout
    for secret in secrets:
        assert secret not in done.stderr + done.stdout
    # A fresh interpreter importing numpy/scipy/pyarrow takes a few seconds of this on a loaded 2-core machine.
    assert elapsed < 30, f"{elapsed:.1f} s"
    return lines[0]


def test_cli_unknown_scheme_exit_2():
    assert "nosuch://bucket/run: not a results location" in _bad_run("nosuch://bucket/run", 2)


def test_cli_missing_bucket_exit_2(s3_env):
    assert "does not exist" in _bad_run("s3://no-such-bucket-x/run", 2, secrets=(s3_env.server.secret_key,))


def test_cli_refused_credentials_exit_1_and_nothing_written(s3_env):
    wrong = "WrongSecretValue0123456789abcdefghijklmn"
    line = _bad_run(s3_env.uri, 1, env={"AWS_SECRET_ACCESS_KEY": wrong}, secrets=(wrong, s3_env.server.secret_key))
    assert "refused the credentials" in line and s3_env.uri in line
    assert _raw_names(_raw(s3_env.server), s3_env.uri.removeprefix("s3://")) == []


def test_cli_unreachable_endpoint_exit_1(s3_env):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    line = _bad_run(
        s3_env.uri, 1, env={"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}, secrets=(s3_env.server.secret_key,)
    )
    assert "cannot reach the store" in line


@pytest.mark.slow
def test_api_run_output_uri_then_load_and_evaluate(s3_env):
    from driver import api

    result = api.run("allen_cahn", set={"N": 12, "max_iter": 2}, backend="serial", output=s3_env.uri, progress=False)
    assert result.output == s3_env.uri  # a URI stays a URI (no local Path made of it)
    back = api.load(s3_env.uri)
    assert back.output == s3_env.uri and back.final_cost == result.final_cost and back.records == result.records
    np.testing.assert_array_equal(back.policy.feedback, result.policy.feedback)
    api.evaluate(result, backend="serial", episodes=2, noise=0.01)
    assert storage.open_dir(s3_env.uri).exists("evaluation.parquet")
