"""``executor=ray``: the render pipeline's instances as tasks on Ray actors, one renderer per actor.

Each actor (:class:`RenderActor`, ``num_cpus=1``) builds one :class:`render.pipeline.InstanceRenderer`
(body model, source, EGL context) when it starts and renders one instance per call into the output
folder (a filesystem every node reaches, or the WebDataset staging folder). The driver keeps two calls
in flight per actor, writes the manifest itself as results come back (so a retried call cannot add a
line twice), shows progress and builds the summary.

Guarantees, as for the local pipeline: the same bytes (the renderer is the same code with one torch
thread per process; each instance's randomness comes from (seed, instance id)); an actor process that
dies is restarted and its calls retried (``max_restarts`` / ``max_task_retries``), and the instance's
temporary folder is cleared by the retry; an actor past its restarts gets no more calls, and what is
left when every actor is gone is reported as failed; a killed driver resumes from the manifest. An
instance that raises is reported with its key (``{key: "ErrorType: message"}``) and the others go on;
the run then raises :class:`InstanceFailures` after the manifest and summary are written.

``ray_address``: None starts a local cluster (or uses the one this process already started with
``ray.init``), ``auto`` joins the cluster of this node (``ray start --head`` / ``--address``), and
``HOST:PORT`` a given head node. ``workers``: the number of actors; 1 means one per CPU of the cluster.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable
from pathlib import Path

__all__ = ["InstanceFailures", "RenderActor", "render_on_ray", "start_actors"]

MAX_RESTARTS = 4  # actor process deaths survived (per actor)
MAX_TASK_RETRIES = 3  # retries of one call after its actor died
IN_FLIGHT = 2  # calls queued per actor: the next instance starts while the driver records the last
ACTOR_PROBE_S = (
    120  # how long a failed actor may take to restart (it rebuilds its renderer) before it counts as gone
)


class InstanceFailures(RuntimeError):
    """Some instances failed (the others were rendered and recorded); ``failed`` maps key → error."""

    def __init__(self, failed: dict[str, str], summary: dict | None = None):
        self.failed, self.summary = dict(failed), summary
        shown = "; ".join(f"{k}: {v}" for k, v in sorted(failed.items())[:5])
        more = f" (+{len(failed) - 5} more)" if len(failed) > 5 else ""
        super().__init__(
            f"{len(failed)} instance(s) failed, the others were rendered: {shown}{more}; "
            "fix them and run again to resume"
        )


class RenderActor:
    """One renderer per actor process (wrapped with ``ray.remote`` by :func:`start_actors`)."""

    def __init__(self, cfg, factory: Callable | None = None):
        from render.pipeline import InstanceRenderer

        self.renderer = factory(cfg) if factory is not None else InstanceRenderer(cfg)

    def pid(self) -> int:
        return os.getpid()

    def render(self, key: str, out_dir: str) -> tuple[str, str, dict | str]:
        """``("ok", key, manifest entry)`` or ``("error", key, message)``: an instance's own error is a
        value, not retried (it would fail again); only a dead process is retried."""
        try:
            return "ok", key, self.renderer.render(key, Path(out_dir))
        except Exception as err:  # reported with the key; the run goes on
            return "error", key, f"{type(err).__name__}: {err}"


def _connect(address: str | None) -> bool:
    """Connect to (or start) the cluster; True when this call started it (and should shut it down)."""
    import ray

    if ray.is_initialized():
        return False
    ray.init(address=address, include_dashboard=False, log_to_driver=True)
    return True


def start_actors(cfg, n: int | None = None, *, factory: Callable | None = None) -> list:
    """``n`` render actors (default: ``cfg.workers``, or one per cluster CPU when that is 1)."""
    import ray

    if n is None:
        n = cfg.workers if cfg.workers > 1 else max(1, int(ray.cluster_resources().get("CPU", 1)))
    remote = ray.remote(num_cpus=1, max_restarts=MAX_RESTARTS, max_task_retries=MAX_TASK_RETRIES)(RenderActor)
    return [remote.remote(cfg, factory) for _ in range(n)]


def render_on_ray(
    cfg,
    keys: list[str],
    out_dir: Path,
    on_entry: Callable[[dict], None],
    *,
    progress: bool = True,
    factory: Callable | None = None,
) -> dict[str, str]:
    """Render ``keys`` into ``out_dir`` on Ray actors; ``on_entry`` (the driver's recorder) gets each
    finished instance's manifest entry once. Returns ``{key: error}`` of the failed instances."""
    import ray
    from ray.exceptions import RayError

    started = _connect(cfg.ray_address)
    actors = start_actors(cfg, factory=factory)
    queue, pending, failed = deque(keys), {}, {}
    dead: set[int] = set()  # actors past their restarts: a call to one fails at once, so none is sent

    def submit(i: int) -> None:
        key = queue.popleft()
        pending[actors[i].render.remote(key, str(out_dir))] = (key, i)

    def alive(i: int) -> bool:
        """After a failed call: whether actor ``i`` came back (it may have restarts left) or is gone."""
        try:
            ray.get(actors[i].pid.remote(), timeout=ACTOR_PROBE_S)
            return True
        except RayError:
            return False

    try:
        for _ in range(IN_FLIGHT):
            for i in range(len(actors)):
                if queue:
                    submit(i)
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            key, i = pending.pop(ref)
            try:
                status, _, value = ray.get(ref)
            except RayError as err:  # the call's retries ran out: its actor kept dying (or is gone)
                status, value = "error", f"{type(err).__name__}: {str(err).splitlines()[0]}"
                if not alive(i):
                    dead.add(i)
            if status == "ok":
                on_entry(value)
            else:
                failed[key] = value
            if queue and i not in dead:
                submit(i)
        for key in queue:  # every actor is gone: the rest is reported, not silently dropped
            failed[key] = f"RayActorError: no render actor left (each died more than {MAX_RESTARTS} times)"
    finally:
        for actor in actors:
            ray.kill(actor, no_restart=True)
        if started:
            ray.shutdown()
    return failed
