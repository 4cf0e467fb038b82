"""Remote jobs through the Ray Jobs API: `roilqr submit`, `status`, `logs` (and the job lookup of `fetch`).

A submitted job runs the same `roilqr run` on the cluster with `--address
auto`.  Token authentication stays on: Ray's client reads the token from
RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token; a missing or wrong
token, or an unreachable dashboard, becomes one clear line instead of a hang.

With ``--output s3://...`` the job writes its results to a store, so the
submitter can `roilqr fetch` them; the job's metadata records the URI (never a
secret) and its runtime_env carries the store's endpoint and region, and the
submitter's credentials only with ``--send-credentials``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import socket
import sys
import time
from urllib.parse import urlparse

from roilqr_dist.config import load_toml
from roilqr_dist.errors import ConfigError, RoilqrError, first_line
from roilqr_dist.problems import PROBLEMS

from . import storage

# Seconds to wait for the dashboard's TCP port before declaring it unreachable.
CONNECT_TIMEOUT = 10.0
# Seconds to keep resubmitting while the head answers that its job agent is not up yet (a cluster just started).
AGENT_WAIT = 60.0
NO_AGENT = "No available agent"
TERMINAL = {"SUCCEEDED", "FAILED", "STOPPED"}


def _address(args: argparse.Namespace) -> str:
    """--address, else RAY_API_SERVER_ADDRESS, else RAY_ADDRESS if it is a dashboard URL.

    (RAY_ADDRESS usually holds the GCS address HOST:6379, which is not the Jobs API.)
    """
    ray_address = os.environ.get("RAY_ADDRESS", "")
    address = (
        args.address
        or os.environ.get("RAY_API_SERVER_ADDRESS")
        or (ray_address if ray_address.startswith("http") else "")
    )
    if not address:
        raise ConfigError(
            "--address is required (the dashboard, e.g. http://127.0.0.1:8265), or set RAY_API_SERVER_ADDRESS"
        )
    if "://" not in address:
        address = f"http://{address}"
    parsed = urlparse(address)
    if parsed.scheme not in ("http", "https") or not parsed.hostname:
        raise ConfigError(f"--address must be the dashboard URL http(s)://HOST:PORT, got {address!r}")
    port = parsed.port or (443 if parsed.scheme == "https" else 8265)
    try:
        socket.create_connection((parsed.hostname, port), timeout=CONNECT_TIMEOUT).close()
    except OSError as exc:
        raise RoilqrError(
            f"cannot reach the Ray dashboard at {address} ({exc}); is the cluster up and the port right?"
        ) from None
    return address


def client(args: argparse.Namespace):
    from ray.exceptions import AuthenticationError
    from ray.job_submission import JobSubmissionClient

    address = _address(args)
    # JobSubmissionClient would silently prefer RAY_API_SERVER_ADDRESS over the
    # address it is given; make the one we checked the one it uses.
    os.environ.pop("RAY_API_SERVER_ADDRESS", None)
    # Only the Jobs API is used: keep the client off the GCS (RAY_ADDRESS), so
    # a bad token is one HTTP error here, not C++ log lines from a GCS client.
    os.environ.pop("RAY_ADDRESS", None)
    try:
        return JobSubmissionClient(address)
    except AuthenticationError as exc:
        raise RoilqrError(
            f"authentication with {address} failed: {first_line(exc)} (set RAY_AUTH_TOKEN or RAY_AUTH_TOKEN_PATH to "
            "the cluster's token)"
        ) from None
    except (ConnectionError, RuntimeError) as exc:
        raise RoilqrError(f"cannot use the Ray Jobs API at {address}: {first_line(exc)}") from None


def toml_value(value) -> str:
    """A value as a TOML literal, which is how ``--set`` parses it (JSON has no inf: u_min = -inf must survive)."""
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return json.dumps(value)


def entrypoint(args: argparse.Namespace) -> str:
    """The `roilqr run ...` command the job runs on the cluster."""
    if not args.problem:
        raise ConfigError(f"submit needs a PROBLEM ({', '.join(PROBLEMS)}, or module:Class)")
    words = ["roilqr", "run", args.problem, "--address", "auto"]
    # A local TOML file does not exist on the cluster: send its values as --set
    # pairs (before the explicit ones, so those still win).
    if args.config:
        for key, value in load_toml(args.config).items():
            words += ["--set", f"{key}={toml_value(value)}"]
    for pair in args.sets:
        words += ["--set", pair]
    ignored = [flag for flag, default in (("backend", "ray"), ("num_cpus", None)) if getattr(args, flag) != default]
    if ignored:
        print(
            f"roilqr: warning: {', '.join('--' + f.replace('_', '-') for f in ignored)} ignored by submit: the job "
            "runs on the cluster's Ray pool",
            file=sys.stderr,
        )
    if args.output and "://" in args.output:
        storage.check_uri(args.output)  # a typo fails here, not after the job has started
    elif args.output and not args.output.startswith("/"):
        print(
            f"roilqr: warning: --output {args.output} is relative to the job's working directory on the cluster",
            file=sys.stderr,
        )
    elif args.output:
        print(
            f"roilqr: warning: --output {args.output} is on the cluster's disk; use a store URI (s3://BUCKET/PREFIX) "
            "to fetch the results from here",
            file=sys.stderr,
        )
    for flag in ("preset", "basis", "seed", "workers", "max_workers", "worker_timeout", "output"):
        value = getattr(args, flag)
        if value is not None:
            words += [f"--{flag.replace('_', '-')}", str(value)]
    if args.quiet:
        words.append("--quiet")
    return shlex.join(words)


# Store settings a job needs to find the same store; not secrets, so they always travel.
STORE_ENV = ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_REGION", "AWS_DEFAULT_REGION")
# Sent only with --send-credentials (they are then visible in the job's runtime_env to whoever can read the Jobs API).
CREDENTIAL_ENV = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN")
OUTPUT_KEY = "roilqr_output"  # job metadata: where the results go (a URI or a path, never a secret)


def runtime_env(args: argparse.Namespace) -> dict:
    """The job's runtime_env: store endpoint/region always, credentials only when the user opts in."""
    env_vars = {"RAY_USAGE_STATS_ENABLED": "0"}
    names = STORE_ENV + (CREDENTIAL_ENV if getattr(args, "send_credentials", False) else ())
    env_vars.update({name: os.environ[name] for name in names if os.environ.get(name)})
    if getattr(args, "send_credentials", False) and not any(os.environ.get(n) for n in CREDENTIAL_ENV[:2]):
        raise ConfigError("--send-credentials: AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY are not set here")
    out: dict = {"env_vars": env_vars}
    if args.working_dir:
        out["working_dir"] = args.working_dir
    if args.pip:
        out["pip"] = list(args.pip)
    return out


def job_metadata(args: argparse.Namespace) -> dict[str, str]:
    """What `roilqr status` shows and `roilqr fetch JOB` follows: the output location, without user info or query."""
    return {OUTPUT_KEY: storage.display_uri(args.output)} if args.output else {}


def output_of(args: argparse.Namespace, job_id: str) -> str:
    """The output location recorded with a submitted job (for `roilqr fetch JOB`)."""
    info = _guarded(client(args).get_job_info, job_id)
    output = (info.metadata or {}).get(OUTPUT_KEY)
    if not output:
        raise ConfigError(f"job {job_id} was submitted without --output; its results are on the cluster's disk")
    if "://" not in output:
        raise ConfigError(f"job {job_id} wrote its results to {output} on the cluster's disk, not to a store")
    return output


def _guarded(call, *a, **kw):
    from ray.exceptions import AuthenticationError

    try:
        return call(*a, **kw)
    except AuthenticationError as exc:
        raise RoilqrError(f"authentication failed: {first_line(exc)}") from None
    except (ConnectionError, RuntimeError) as exc:
        raise RoilqrError(f"Ray Jobs API request failed: {first_line(exc)}") from None


def submit(jobs, wait_s: float = AGENT_WAIT, **kw) -> str:
    """``jobs.submit_job(**kw)``, again while the head says its job agent is not up, for about ``wait_s``.

    A head that was just started answers the Jobs API before its job agent has
    registered (Ray itself waits only 10 s for it, within each try, so the last
    try may end up to 10 s after ``wait_s``).  The submission id is fixed
    before the first try, so a try that did reach the agent is never run twice:
    a later try that finds the id taken means the job was submitted.
    """
    import uuid

    kw.setdefault("submission_id", f"roilqr_{uuid.uuid4().hex[:16]}")
    deadline, tries = time.monotonic() + wait_s, 0

    def attempt() -> str | None:
        try:
            return jobs.submit_job(**kw)
        except RuntimeError as exc:  # the head's HTTP error, its text in full (first_line would cut it)
            if tries and f"submission_id {kw['submission_id']} already exists" in str(exc):
                return kw["submission_id"]
            if NO_AGENT in str(exc) and time.monotonic() < deadline:
                return None
            raise

    while (job_id := _guarded(attempt)) is None:
        if not tries:
            print("roilqr: the cluster's job agent is not up yet; submitting again ...", file=sys.stderr, flush=True)
        tries += 1
        time.sleep(1.0)
    return job_id


def follow(jobs, job_id: str, poll: float = 1.0) -> str:
    """Print the job's logs as they grow, until it ends; return its final status."""
    shown = 0
    while True:
        status = str(_guarded(jobs.get_job_status, job_id).value)
        logs = _guarded(jobs.get_job_logs, job_id)
        if len(logs) > shown:
            sys.stdout.write(logs[shown:])
            sys.stdout.flush()
            shown = len(logs)
        if status in TERMINAL:
            return status
        time.sleep(poll)


def main(args: argparse.Namespace) -> int:
    if args.command == "submit":
        command = entrypoint(args)
        env = runtime_env(args)
        jobs = client(args)
        job_id = submit(jobs, entrypoint=command, runtime_env=env, metadata=job_metadata(args))
        print(job_id, flush=True)
        if args.output:
            print(f"roilqr: results go to {storage.display_uri(args.output)}", file=sys.stderr)
        if not args.wait:
            return 0
        status = follow(jobs, job_id)
        print(f"roilqr: job {job_id} {status}", file=sys.stderr)
        return 0 if status == "SUCCEEDED" else 1
    jobs = client(args)
    if args.command == "status":
        info = _guarded(jobs.get_job_info, args.job_id)
        print(f"{args.job_id} {info.status.value}" + (f": {info.message}" if info.message else ""))
        output = (info.metadata or {}).get(OUTPUT_KEY)
        print(
            f"output: {output}" if output else "output: default (runs/ in the job's working directory on the cluster)"
        )
        return 0
    if args.command == "logs":
        if args.follow:
            status = follow(jobs, args.job_id)
            return 0 if status == "SUCCEEDED" else 1
        sys.stdout.write(_guarded(jobs.get_job_logs, args.job_id))
        return 0
    raise ConfigError(f"unknown remote command {args.command!r}")  # pragma: no cover
