"""hoi.jobs.processes: jobs on single-threaded spawned processes, results by name, failures named."""

from __future__ import annotations

import math
import operator
import os
import time

import pytest

from hoi.jobs.processes import JobError, run_jobs


def test_jobs_run_single_threaded_and_come_back_by_name():
    seen = []
    before = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    jobs = {
        "b": (operator.add, (2, 3)),
        "a": (operator.mul, (4, 5)),
        "env": (os.getenv, ("OMP_NUM_THREADS",)),
    }
    out = run_jobs(jobs, poll=seen.append, poll_s=0.05)
    assert list(out) == ["b", "a", "env"] and out["b"]["result"] == 5 and out["a"]["result"] == 20
    assert out["env"]["result"] == "1"  # what OpenMP and MKL read when the worker loads them
    assert {r["threads"] for r in out.values()} == {1}
    assert all(r["seconds"] >= 0 and r["peak_rss_mb"] > 0 for r in out.values())
    assert seen and sorted(seen[-1]) == ["a", "b", "env"]
    assert {k: os.environ.get(k) for k in before} == before  # the parent's settings restored
    assert run_jobs({}) == {}


def test_a_failing_job_is_named_and_stops_the_run():
    with pytest.raises(JobError, match="job 'bad' failed: ValueError: math domain error"):
        run_jobs({"ok": (operator.add, (1, 1)), "bad": (math.sqrt, (-1.0,))})


def test_a_worker_that_dies_is_named_instead_of_hanging():
    """A job whose process dies without a reply (here it exits at once, as after the OOM killer) is a
    JobError with its exit code, and the job beside it is stopped."""
    with pytest.raises(JobError, match=r"job 'dies' failed: its worker process died \(exit code 3\)"):
        run_jobs({"dies": (os._exit, (3,)), "sleeps": (time.sleep, (60,))}, poll_s=0.1)


def test_a_failing_progress_display_does_not_stop_the_jobs(capsys):
    def broken(_finished):
        raise RuntimeError("no terminal")

    out = run_jobs({"a": (operator.add, (1, 2))}, poll=broken, poll_s=0.05)
    assert out["a"]["result"] == 3 and "progress display failed" in capsys.readouterr().out
