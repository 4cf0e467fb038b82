"""Results in an object store through the CLI and the job submission (moto's S3 server on loopback).

What a user sees: `roilqr run --output s3://...`, `--resume`, `plot`, `evaluate`,
`fetch`, `submit`'s runtime_env and job metadata, and the bad inputs (exit
status, one line, no secret, no summary.json left).
"""

from __future__ import annotations

import argparse
import json

import pytest

from driver import remote, storage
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
    assert env["AWS_ACCESS_KEY_ID"] == s3_env.server.access_key and env["AWS_SECRET_ACCESS_KEY"] == s3_env.server.secret_key
    monkeypatch.delenv("AWS_ACCESS_KEY_ID")
    monkeypatch.delenv("AWS_SECRET_ACCESS_KEY")
    with pytest.raises(ConfigError, match="--send-credentials"):
        remote.runtime_env(_submit_args("--send-credentials"))


def test_job_metadata_never_holds_uri_secrets():
    args = _submit_args("--output", "s3://bucket/run?region=eu-west-1")
    assert remote.job_metadata(args) == {"roilqr_output": "s3://bucket/run"}


@pytest.mark.parametrize(
    "uri, needle",
    [("nosuch://bucket/run", "unknown storage scheme"), ("s3://KEY:SECRETVALUE@bucket/run", "credentials in the URI"), ("s3:///run", "needs a bucket")],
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
