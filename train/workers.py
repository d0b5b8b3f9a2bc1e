"""Independent jobs in single-threaded worker processes: both cores busy, the same bytes every run.

With two intra-op threads some CPU kernels split a reduction differently from one run to the next, so two
runs of the same training part in the last bits after a few hundred steps, and a model trained that way
is not reproducible (the demo's augmented model once moved by 1.5 cm of object error between two clean
runs on byte-identical data). With one thread per process the steps are bit-exact, and two such processes
side by side also use two cores better than one process with two threads: the demo's training ran at 1.6
steps/s against 1.2 (train/demo.py).

:func:`run_jobs` runs named jobs on ``workers`` spawned processes, each with one torch, OpenMP, MKL and
OpenCV thread. Jobs are handed out in the given order (put the longest first); which worker runs which job
changes nothing in the results. A failing job stops the others and is re-raised with its name. On Linux a
worker dies with its parent, so a killed run leaves no orphan writing into the folders a re-run resumes.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import resource
import signal
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["JobError", "run_jobs"]

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class JobError(RuntimeError):
    """A job failed in its worker; the message names the job, the cause is the worker's exception."""


def _die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _init_worker() -> None:
    """Pool initializer: one thread for every numeric library, and no life beyond the parent's."""
    _die_with_parent()
    for name in THREAD_VARIABLES:
        os.environ[name] = "1"
    import torch

    torch.set_num_threads(1)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - cv2 is a dependency; a job without it needs no setting
        pass


def _timed(fn: Callable, args: tuple) -> dict[str, Any]:
    """Run one job; its result with its wall and CPU seconds and the worker's peak RSS (MB)."""
    import torch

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
    """Run ``{name: (function, args)}`` on ``workers`` single-threaded processes (``spawn``).

    ``function`` must be importable by name (module level) and ``args`` picklable. ``poll(finished_names)``
    is called every ``poll_s`` seconds and as each job ends (a progress display). Returns, per name,
    ``{"result", "seconds", "cpu_s", "peak_rss_mb", "threads"}``; raises :class:`JobError` naming the first
    job that failed, after stopping the rest.
    """
    if not jobs:
        return {}
    ctx = mp.get_context("spawn")
    # Set before the workers start: OpenMP and MKL read their thread counts when they load.
    saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    os.environ.update({k: "1" for k in THREAD_VARIABLES})
    try:
        pool = ctx.Pool(min(workers, len(jobs)), initializer=_init_worker)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    pending = {name: pool.apply_async(_timed, (fn, tuple(args))) for name, (fn, args) in jobs.items()}
    done: dict[str, dict[str, Any]] = {}
    try:
        while pending:
            for name in [n for n, r in pending.items() if r.ready()]:
                try:
                    done[name] = pending.pop(name).get()
                except BaseException as err:
                    raise JobError(f"job {name!r} failed: {type(err).__name__}: {err}") from err
            if poll is not None:
                poll(list(done))
            if pending:
                next(iter(pending.values())).wait(poll_s)
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.close()
        pool.join()
    return {name: done[name] for name in jobs}
