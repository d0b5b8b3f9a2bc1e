"""``invoke render``: HOI instances → free-viewport views → files, resumable and shardable.

Stages, per instance (Kubric's scene → render → write):

1. **instance**: from the source (synthetic generator, BEHAVE / InterCap annotations, or a dataset
   this suite wrote);
2. **scene**: body and object meshes in the y-up world, appearance (clothes, material, lights,
   floor, background), ``views`` sampled cameras;
3. **render**: the raster (pyrender) or path-traced (Mitsuba) renderer, same output contract; views
   under the visible-ratio threshold are redrawn;
4. **write**: every file into a hidden temporary folder, renamed into place when the instance is
   complete, then one line appended to ``manifest.jsonl``.

Every random choice comes from a generator seeded by (seed, instance id[, view]), so shards, worker
counts and resumes give the same bytes. A re-run skips instances already in the manifest; ``run.json``
records the settings that decide the bytes (:func:`fingerprint`), and a resume with other settings
stops, naming the keys. An instance whose views were all dropped is not recorded as done.

The file layout is :mod:`hoi.datasets.suite` (names, manifest, ``instance.json``, ``params.json``), the
object meshes are :mod:`hoi.templates` (stored with the dataset). Instance ids are checked to be plain
names, and every path deleted or replaced is checked to lie inside ``--out``.
This module drives the run; :class:`render.instance_render.InstanceRenderer` renders one instance at a time
(benches and tests drive it directly), :mod:`render.run_folder` keeps the folder's bookkeeping.
"""

from __future__ import annotations

import time
from pathlib import Path

from tqdm import tqdm

from hoi.datasets.suite import (
    INSTANCE_FILE,
    append_manifest,
    manifest_text,
    shard_manifest_name,
    validate_instance_id,
)
from hoi.io.atomic import atomic_write_text
from hoi.jobs.failures import InstanceFailures
from render.appearance import (
    BackgroundFolder,
)
from render.config import RenderConfig
from render.instance_render import (
    InstanceRenderer,
    probe_source,
    render_keys,
)
from render.instance_sources import iter_shard
from render.run_folder import (
    check_paths,
    read_manifest,
    run_summary,
    start_run,
)
from render.webdataset_io import render_webdataset

__all__ = ["render_dataset"]


def render_dataset(cfg: RenderConfig, *, progress: bool = True) -> dict:
    """Render (or resume) the dataset; returns the summary.

    Everything is checked (paths, source, shard, backgrounds, a resume's settings) before the output
    folder or its ``config.yaml`` is written.
    """
    if cfg.layout == "webdataset":  # tar shards: its own driver around the same renderer and executors
        return render_webdataset(cfg, progress=progress)
    out = check_paths(cfg)
    t0 = time.perf_counter()
    worker = InstanceRenderer(cfg) if cfg.workers <= 1 and cfg.executor == "local" else None
    manifest, done, todo = _prepare_run(cfg, out, worker)

    results: list[dict] = []
    bar = tqdm(total=len(todo), unit="inst", disable=not progress, desc=f"render {cfg.source}")
    images = 0

    def record(entry: dict) -> None:
        nonlocal images
        results.append(entry)
        if entry["views"] > 0:  # an instance without views is not done
            append_manifest(manifest, entry)
        images += entry["views"]
        bar.update(1)
        bar.set_postfix(img_s=f"{images / max(time.perf_counter() - t0, 1e-9):.2f}")

    failed = render_keys(cfg, worker, todo, out, record, progress=progress)
    bar.close()
    # Canonical order, so any worker count or resume gives the same manifest bytes.
    entries = sorted(read_manifest(manifest), key=lambda e: e["instance_id"])
    atomic_write_text(manifest, manifest_text(entries))
    summary = run_summary(cfg, out, entries, results, len(done), images, time.perf_counter() - t0)
    if cfg.executor == "ray" and todo and failed:  # the others are recorded; name the failed keys
        raise InstanceFailures(failed, {**summary, "failed": failed})
    return summary


def _prepare_run(
    cfg: RenderConfig, out: Path, worker: InstanceRenderer | None
) -> tuple[Path, set[str], list[str]]:
    """Check the source, shard, backgrounds and a resume's settings, then write the run's files.

    Returns the shard's manifest path, the keys already done and the keys still to render.
    """
    source = worker.source if worker else probe_source(cfg)
    if worker is None and cfg.background_dir:
        BackgroundFolder(cfg.background_dir)  # checked here, not first in the worker processes
    keys = [validate_instance_id(k, where=f"source {cfg.source}") for k in source.keys()]
    todo_all = list(iter_shard(keys, cfg.shard))  # this shard touches only its own keys
    manifest = out / shard_manifest_name(cfg.shard)
    finished = read_manifest(manifest)
    start_run(out, cfg, source, started=bool(finished) or any(out.glob("*/" + INSTANCE_FILE)), folder=out)
    done = {e["instance_id"] for e in finished if e.get("views", 1) > 0}
    finished = [e for e in finished if e["instance_id"] in done]
    if manifest.is_file():  # rewrite without a torn line (or an old zero-view entry) before appending
        atomic_write_text(manifest, manifest_text(finished))

    # A killed run's unfinished `.{key}.tmp` is cleared when that key is redone; other shards' temporary
    # folders are theirs, maybe in progress.
    return manifest, done, [k for k in todo_all if k not in done]
