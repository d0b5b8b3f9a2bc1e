"""Independent jobs in single-threaded worker processes: both cores busy, the same bytes every run.

With two intra-op threads some CPU kernels split a reduction differently from one run to the next, so two
runs of the same training part in the last bits after a few hundred steps, and a model trained that way
is not reproducible (the demo's augmented model once moved by 1.5 cm of object error between two clean
runs on byte-identical data). With one thread per process the steps are bit-exact, and two such processes
side by side also use two cores better than one process with two threads: 60 steps of the demo's model,
start-up excluded, ran about 20 % faster per step pair that way (train/demo/run.py).

:func:`run_jobs` runs named jobs, at most ``workers`` at a time, each in a fresh spawned process with one
torch, OpenMP, MKL and OpenCV thread. Jobs start in the given order (put the longest first); which slot runs
which job changes nothing in the results, and a fresh process per job makes each result independent of the
jobs before it. A job that raises, or whose process dies (the OOM killer, a crash), stops the others and is
raised as :class:`JobError` with its name. On Linux a worker dies with its parent, so a killed run leaves no
orphan writing into the folders a re-run resumes. Workers are ordinary (not daemonic) processes: a job may
start its own, e.g. DataLoader workers.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import resource
import signal
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from multiprocessing.connection import wait
from typing import Any

__all__ = ["JobError", "run_jobs"]

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class JobError(RuntimeError):
    """A job failed in its worker: the message names the job and holds the worker's exception and traceback,
    or the exit code of a worker that died without replying."""


def _die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
        parent = mp.parent_process()
        if parent is not None and os.getppid() != parent.pid:  # the parent died before the prctl
            os._exit(1)


def _one_thread() -> None:
    """One thread for every numeric library (the environment variables are already set by the parent)."""
    import torch  # lazy: imported in the worker, after its thread limits are set

    torch.set_num_threads(1)
    try:  # lazy: imported in the worker, after its thread limits are set
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - cv2 is a dependency; a job without it needs no setting
        pass


def _worker(conn, fn: Callable, args: tuple) -> None:
    """A job's process: set up, run, send ``("ok", record)`` or ``("error", description)``."""
    _die_with_parent()
    try:
        _one_thread()
        reply = ("ok", _timed(fn, args))
    except BaseException as err:  # everything goes back to the parent, named
        reply = ("error", f"{type(err).__name__}: {err}\n{traceback.format_exc()}")
    try:
        conn.send(reply)
    finally:
        conn.close()


def _timed(fn: Callable, args: tuple) -> dict[str, Any]:
    """Run one job; its result with its wall and CPU seconds and its process's peak RSS (MB)."""
    import torch  # lazy: imported in the worker, after its thread limits are set

    t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    result = fn(*args)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "result": result,
        "seconds": time.perf_counter() - t0,
        "cpu_s": (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime),
        "peak_rss_mb": r1.ru_maxrss / 1024.0,
        "threads": torch.get_num_threads(),
    }


def run_jobs(
    jobs: Mapping[str, tuple[Callable, tuple]],
    *,
    workers: int = 2,
    poll: Callable[[list[str]], None] | None = None,
    poll_s: float = 2.0,
) -> dict[str, dict[str, Any]]:
    """Run ``{name: (function, args)}`` on single-threaded processes (``spawn``), ``workers`` at a time.

    ``function`` must be importable by name (module level) and ``args`` picklable. ``poll(finished_names)``
    is called at least every ``poll_s`` seconds and after each job ends (a progress display; an error in it
    is reported once and otherwise ignored). Returns, per name in the given order, ``{"result",
    "seconds", "cpu_s", "peak_rss_mb", "threads"}``; raises :class:`JobError` naming the first job that
    failed or whose process died, after stopping the rest.
    """
    if not jobs:
        return {}
    if workers < 1:
        raise ValueError(f"run_jobs: workers must be ≥ 1, got {workers}")
    ctx = mp.get_context("spawn")
    queue = list(jobs.items())
    running: dict[str, tuple[Any, Any]] = {}  # name -> (process, receiving end)
    done: dict[str, dict[str, Any]] = {}
    saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    os.environ.update({k: "1" for k in THREAD_VARIABLES})  # read by OpenMP and MKL when a worker loads them
    poll_failed = False
    try:
        while queue or running:
            while queue and len(running) < workers:
                name, (fn, args) = queue.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_worker, args=(send, fn, tuple(args)), name=f"job-{name}")
                proc.start()
                send.close()
                running[name] = (proc, recv)
            ready = set(wait([r for _, r in running.values()], timeout=poll_s))
            for name in [n for n, (_, r) in running.items() if r in ready]:
                proc, recv = running.pop(name)
                done[name] = _receive(name, proc, recv)
            if poll is not None and not poll_failed:
                try:
                    poll(list(done))
                except Exception as err:  # a progress display must not stop the jobs
                    poll_failed = True
                    print(
                        f"run_jobs: progress display failed ({type(err).__name__}: {err}); jobs go on",
                        flush=True,
                    )
    finally:
        for proc, _ in running.values():
            proc.terminate()
        for proc, recv in running.values():
            proc.join()
            recv.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return {name: done[name] for name in jobs}


def _receive(name: str, proc, recv) -> dict[str, Any]:
    """The record of a finished job, or :class:`JobError` if it raised or its process died."""
    try:
        status, payload = recv.recv()
    except EOFError:  # closed without a reply: the process died
        proc.join()
        raise JobError(f"job {name!r} failed: its worker process died (exit code {proc.exitcode})") from None
    finally:
        recv.close()
    proc.join()
    if status != "ok":
        raise JobError(f"job {name!r} failed: {payload}")
    return payload
