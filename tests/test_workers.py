"""train.workers: jobs on single-threaded spawned processes, results by name, failures named."""

from __future__ import annotations

import math
import operator
import os

import pytest

from train.workers import JobError, run_jobs


def test_jobs_run_single_threaded_and_come_back_by_name():
    seen = []
    before = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    out = run_jobs({"b": (operator.add, (2, 3)), "a": (operator.mul, (4, 5))}, poll=seen.append, poll_s=0.05)
    assert list(out) == ["b", "a"] and out["b"]["result"] == 5 and out["a"]["result"] == 20
    assert {r["threads"] for r in out.values()} == {1}
    assert all(r["seconds"] >= 0 and r["peak_rss_mb"] > 0 for r in out.values())
    assert seen and sorted(seen[-1]) == ["a", "b"]
    assert {k: os.environ.get(k) for k in before} == before  # the parent's settings restored
    assert run_jobs({}) == {}


def test_a_failing_job_is_named_and_stops_the_run():
    with pytest.raises(JobError, match="job 'bad' failed: ValueError: math domain error"):
        run_jobs({"ok": (operator.add, (1, 1)), "bad": (math.sqrt, (-1.0,))})
