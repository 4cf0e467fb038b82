"""`roilqr submit` against a head whose job agent is not up yet: resubmit with the same id, never twice.

A just-started head answers the Jobs API before its job agent registers; Ray's
own wait is 10 s, and on a loaded machine the agent takes longer.  These tests
drive :func:`driver.remote.submit` with a client that answers as Ray's
``JobSubmissionClient`` does (its ``RuntimeError`` text), since a real head
cannot be held in that state on demand; the text itself is checked against the
installed Ray's Jobs head, so a Ray that words it otherwise fails here.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from driver import remote
from roilqr_dist.errors import RoilqrError

NO_AGENT = "Request failed with status code 500: No available agent to submit job, please try again later.."


class StartingHead:
    """Refuses ``refusals`` submissions as Ray's head does while its agent is down, then accepts (once per id)."""

    def __init__(self, refusals: int, lost_reply: bool = False):
        self.refusals, self.lost_reply, self.ids, self.calls = refusals, lost_reply, set(), 0

    def submit_job(self, **kw):
        self.calls += 1
        if self.calls <= self.refusals:
            raise RuntimeError(NO_AGENT)
        sid = kw["submission_id"]
        if sid in self.ids:
            raise RuntimeError(
                "Request failed with status code 400: Traceback (most recent call last):\n"
                f'  File "job_manager.py", line 561\nValueError: Job with submission_id {sid} already exists.'
            )
        self.ids.add(sid)
        if self.lost_reply:  # the agent took the job, but the reply was a timeout
            self.lost_reply = False
            raise RuntimeError(NO_AGENT)
        return sid


def test_the_refusal_text_is_the_installed_rays():
    source = Path(importlib.util.find_spec("ray.dashboard.modules.job.job_head").origin).read_text()
    assert f'text="{remote.NO_AGENT} to submit job' in source


def test_a_head_without_its_agent_is_asked_again_with_the_same_id(capsys, monkeypatch):
    monkeypatch.setattr(remote.time, "sleep", lambda s: None)
    head = StartingHead(refusals=3)
    job_id = remote.submit(head, entrypoint="roilqr run burgers")
    assert head.calls == 4 and head.ids == {job_id} and job_id.startswith("roilqr_")
    assert capsys.readouterr().err.count("job agent is not up yet") == 1  # said once, not per try


def test_a_try_that_reached_the_agent_is_not_run_twice(monkeypatch):
    monkeypatch.setattr(remote.time, "sleep", lambda s: None)
    head = StartingHead(refusals=1, lost_reply=True)
    job_id = remote.submit(head, entrypoint="roilqr run burgers", submission_id="mine")
    assert job_id == "mine" and head.ids == {"mine"} and head.calls == 3


def test_an_agent_that_never_comes_is_one_line_after_the_wait(monkeypatch):
    clock = iter(range(0, 1000, 7))
    monkeypatch.setattr(remote.time, "monotonic", lambda: float(next(clock)))
    monkeypatch.setattr(remote.time, "sleep", lambda s: None)
    head = StartingHead(refusals=10**6)
    with pytest.raises(RoilqrError, match="^Ray Jobs API request failed: .*No available agent") as err:
        remote.submit(head, wait_s=60.0, entrypoint="x")
    assert "\n" not in str(err.value) and 8 <= head.calls <= 11  # tried for about 60 s of the clock, then stopped


def test_other_errors_are_not_retried():
    class Refuses:
        calls = 0

        def submit_job(self, **kw):
            self.calls += 1
            raise RuntimeError("Request failed with status code 400: runtime_env: bad working_dir")

    head = Refuses()
    with pytest.raises(RoilqrError, match="bad working_dir"):
        remote.submit(head, entrypoint="x")
    assert head.calls == 1
