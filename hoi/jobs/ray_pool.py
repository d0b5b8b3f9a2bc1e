"""Jobs on Ray actors that each hold one expensive worker object (a renderer, a model): ``executor=ray``.

:class:`PoolActor` (``num_cpus=1``, or one GPU) builds its worker once when it starts (body model, source,
EGL context, network) and runs one job per call. :func:`drive` keeps two calls in flight per actor and
hands each result to the driver's ``on_result`` as it comes back, so the driver alone writes the manifest
or the result rows (a retried call cannot add a line twice), shows progress and builds the summary.
``invoke render --set executor=ray`` runs instances this way (:func:`render.instance_render.render_on_ray`),
``invoke evaluate --executor ray`` batches of samples (:mod:`train.eval.evaluate`), and ``bench.render``
raster views.

Guarantees, as for the local pipeline: the same bytes (the worker is the same code with one torch
thread per process; each job's randomness comes from its seed and key); an actor process that dies is
restarted and its calls retried (``max_restarts`` / ``max_task_retries``); an actor past its restarts
gets no more calls, and what is left when every actor is gone is reported as failed; a killed driver
takes its actors with it (Ray kills the actors of a dead owner) and resumes from what it recorded. A job
that raises is reported with its key (``{key: "ErrorType: message"}``) and the others go on; the caller
then raises :class:`hoi.jobs.failures.InstanceFailures` after it has recorded the rest.

``address``: None starts a local cluster (or uses the one this process already started with
``ray.init``; never one that ``ray start`` runs on this node), ``auto`` joins the cluster of this node
(``ray start --head`` / ``--address``), and ``HOST:PORT`` a given head node. ``progress``: False keeps the
driver quiet (no cluster line, no failure lines, Ray's own logs and the workers' output not forwarded).
Ray itself is imported inside the functions that use it: it is a heavy optional dependency.
"""

from __future__ import annotations

import logging
import os
import sys
from collections import deque
from collections.abc import Callable, Sequence

from tqdm import tqdm

__all__ = [
    "PoolActor",
    "connect",
    "drive",
    "map_on_actors",
    "start_actors",
]

MAX_RESTARTS = 4  # actor process deaths survived (per actor)
MAX_TASK_RETRIES = 3  # retries of one call after its actor died
IN_FLIGHT = 2  # calls queued per actor: the next job starts while the driver records the last
ACTOR_PROBE_S = (
    120  # how long a failed actor may take to restart (it rebuilds its worker) before it counts as gone
)


class PoolActor:
    """Holds ``build()``'s object for the life of the actor process; ``call`` runs one job on it.

    Wrapped with ``ray.remote`` by :func:`start_actors`. Subclasses only rename it: Ray titles the
    process after the class (``ray::RenderActor``), which is what ``ps`` and ``ray status`` show.
    """

    def __init__(self, build: Callable[[], object]):
        self.worker = build()

    def pid(self) -> int:
        return os.getpid()

    def call(self, method: str, *args) -> tuple[str, object]:
        """``("ok", result)`` or ``("error", "ErrorType: message")``: a job's own error is a value, not
        retried (it would fail again); only a dead process is retried."""
        try:
            return "ok", getattr(self.worker, method)(*args)
        except Exception as err:  # reported with the job's key by the driver; the run goes on
            return "error", f"{type(err).__name__}: {err}"


def connect(address: str | None, *, progress: bool = True) -> bool:
    """Connect to (or start) the cluster; True when this call started it (and should shut it down)."""
    import ray  # lazy: Ray is a heavy optional dependency (executor=ray only)

    if ray.is_initialized():
        return False
    try:
        ray.init(
            address=address or "local",  # None: a new cluster, not one `ray start` left on this node
            include_dashboard=False,
            log_to_driver=progress,
            logging_level=logging.INFO if progress else logging.WARNING,
        )
    except ConnectionError as err:  # Ray's own message names neither of the two usual causes
        raise ConnectionError(
            f"ray address {address!r}: {err}. Is the cluster up (`ray status --address {address}`)? Ray "
            "2.60 clusters use token authentication: on this machine set RAY_AUTH_MODE=token and give it "
            "the head node's token (~/.ray/auth_token, or RAY_AUTH_TOKEN)"
        ) from err
    return True


def start_actors(
    actor_cls: type, init_args: tuple, n: int | None = None, *, gpus: float = 0.0, progress: bool = False
) -> list:
    """``n`` actors ``actor_cls(*init_args)`` (default: one per cluster CPU, or per GPU with ``gpus``)."""
    import ray  # lazy: Ray is a heavy optional dependency (executor=ray only)

    res = ray.cluster_resources()
    if gpus and res.get("GPU", 0) < gpus:  # the actors would wait for a GPU forever
        raise RuntimeError(f"{actor_cls.__name__}: needs a GPU, but the Ray cluster has none ({res})")
    if n is None or n < 1:
        n = max(1, int(res.get("GPU", 0) // gpus if gpus else res.get("CPU", 1)))
    remote = ray.remote(
        num_cpus=1, num_gpus=gpus, max_restarts=MAX_RESTARTS, max_task_retries=MAX_TASK_RETRIES
    )(actor_cls)
    if progress:
        _say(f"ray: {n} {actor_cls.__name__}(s) on a cluster of {res.get('CPU', 0):g} CPU(s)")
    return [remote.remote(*init_args) for _ in range(n)]


def _say(message: str) -> None:

    tqdm.write(message, file=sys.stderr)  # above the caller's bar, not through it


def drive(
    actors: list,
    jobs: Sequence[tuple[str, str, tuple]],
    on_result: Callable[[str, object], None],
    *,
    progress: bool = False,
) -> dict[str, str]:
    """Run each job ``(key, method, args)`` as ``actor.call(method, *args)``, :data:`IN_FLIGHT` per actor;
    ``on_result(key, result)`` gets each finished job once, in the order they finish. Returns
    ``{key: error}`` of the jobs that raised, or whose actor kept dying."""
    import ray  # lazy: Ray is a heavy optional dependency (executor=ray only)
    from ray.exceptions import RayError  # lazy: Ray is a heavy optional dependency (executor=ray only)

    queue, pending, failed = deque(jobs), {}, {}
    dead: set[int] = set()  # actors past their restarts: a call to one fails at once, so none is sent

    def submit(i: int) -> None:
        key, method, args = queue.popleft()
        pending[actors[i].call.remote(method, *args)] = (key, i)

    def alive(i: int) -> bool:
        """After a failed call: whether actor ``i`` came back (it may have restarts left) or is gone."""
        try:
            ray.get(actors[i].pid.remote(), timeout=ACTOR_PROBE_S)
            return True
        except RayError:
            return False

    for _ in range(IN_FLIGHT):
        for i in range(len(actors)):
            if queue:
                submit(i)
    while pending:
        (ref,), _ = ray.wait(list(pending), num_returns=1)
        key, i = pending.pop(ref)
        try:
            status, value = ray.get(ref)
        except RayError as err:  # the call's retries ran out: its actor kept dying (or is gone)
            status, value = "error", f"{type(err).__name__}: {str(err).splitlines()[0]}"
            if not alive(i):
                dead.add(i)
        if status == "ok":
            on_result(key, value)
        else:
            failed[key] = value
            if progress:
                _say(f"ray: {key} failed: {value}")
        if queue and i not in dead:
            submit(i)
    for key, _, _ in queue:  # every actor is gone: the rest is reported, not silently dropped
        failed[key] = f"RayActorError: no actor left (each died more than {MAX_RESTARTS} times)"
    return failed


def map_on_actors(
    actor_cls: type,
    init_args: tuple,
    jobs: Sequence[tuple[str, str, tuple]],
    on_result: Callable[[str, object], None],
    *,
    address: str | None = None,
    workers: int | None = None,
    gpus: float = 0.0,
    progress: bool = True,
) -> dict[str, str]:
    """Connect, start ``workers`` actors, :func:`drive` the jobs, then stop the actors (and the cluster
    when this call started it). Returns ``{key: error}`` of the failed jobs."""
    import ray  # lazy: Ray is a heavy optional dependency (executor=ray only)

    started = connect(address, progress=progress)
    try:
        actors = start_actors(actor_cls, init_args, workers, gpus=gpus, progress=progress)
        try:
            return drive(actors, jobs, on_result, progress=progress)
        finally:
            for actor in actors:
                ray.kill(actor, no_restart=True)
    finally:
        if started:
            ray.shutdown()
