"""Render suite (``invoke bench --suite render``): raster / path-tracer throughput, pipeline overhead,
differentiable-silhouette cost. Each case runs in a fresh process (see :mod:`bench.harness`)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from bench.harness import run_isolated


def case_raster(resolution: int, workers: int, views: int) -> dict:
    from bench.cases_raster import bench_raster

    r = bench_raster(resolution, workers, views=views)
    return {"ours_s": r["ours_s"], "images_per_s": r["images_per_s"], "workers": workers, "views": views}


def case_raster_raw(resolution: int, views: int) -> dict:
    """One plain pyrender colour + depth pass per view on the ``case_raster`` scenes: the unit of work."""
    from bench.cases_raster import bench_raw_passes

    r = bench_raw_passes(resolution, views=views)
    return {"ours_s": r["ours_s"], "passes_per_s": r["passes_per_s"], "views": views}


def case_raster_breakdown(resolution: int, views: int) -> dict:
    """Seconds per pass of one ``RasterRenderer.render``, and raw passes interleaved in the same process."""
    from bench.cases_raster import bench_raster_breakdown

    return {**bench_raster_breakdown(resolution, views=views), "views": views}


def _fresh_layers(scenes: list) -> list:
    """Equal scenes whose person / object layers are new objects (shared within the list, as the views of
    one instance share theirs): a renderer that caches by layer identity sees them as a new instance."""
    from dataclasses import replace

    new: dict = {}
    for s in scenes:
        for layer in (s.person, s.object):
            new.setdefault(id(layer), replace(layer))
    return [replace(s, person=new[id(s.person)], object=new[id(s.object)]) for s in scenes]


def case_pipeline_overhead(instances: int, views: int, resolution: int, repeats: int = 9) -> dict:
    """Full raster pipeline with writing (ours) vs raw renderer calls on the same scenes (baseline).

    Instances come from a dataset rendered beforehand (``source=dataset``), so instance generation is
    not part of either figure: the overhead is scene building, appearance, checks and file writing.

    Each instance is rendered by the pipeline, then its logged scenes by the bare renderer, right after:
    this machine's speed drifts by tens of per cent within seconds (other jobs on its two cores), and a
    ratio of adjacent timings cancels most of that. The raw scenes get fresh layer objects, so the
    renderer uploads the meshes and renders the shadow maps once per instance, as the pipeline does.
    ``overhead`` is the median over ``repeats`` of Σ ours / Σ raw − 1 (all instances of one repeat);
    ``overhead_pairs_median`` the median over every (repeat, instance) pair.
    """
    from bench.harness import machine_load
    from hoi.config import load_config
    from render.config import RenderConfig
    from render.instance_render import InstanceRenderer
    from render.pipeline import render_dataset

    size = f"resolution=[{resolution},{resolution * 3 // 4}]"
    load_before = machine_load()
    with tempfile.TemporaryDirectory(prefix="bench-render-") as tmp:
        base = [f"instances={instances}", f"views={views}", size, "contact_sheet=false"]
        render_dataset(load_config(RenderConfig, None, [f"out={tmp}/src", *base]), progress=False)
        cfg = load_config(
            RenderConfig, None, [f"out={tmp}/ours", "source=dataset", f"root={tmp}/src", "seed=3", *base]
        )
        worker = InstanceRenderer(cfg)  # warm start: imports, EGL, body model
        keys = list(worker.source.keys())
        ours, raw = np.zeros((repeats, len(keys))), np.zeros((repeats, len(keys)))
        images = 0
        for rep in range(repeats):
            out = Path(tmp) / f"ours{rep}"
            out.mkdir()
            for i, key in enumerate(keys):
                worker.scene_log = []
                t0 = time.perf_counter()
                worker.render(key, out)
                ours[rep, i] = time.perf_counter() - t0
                scenes = _fresh_layers(worker.scene_log)
                t0 = time.perf_counter()
                for scene in scenes:
                    worker.renderer.render(scene)
                raw[rep, i] = time.perf_counter() - t0
                images += len(scenes) if rep == 0 else 0
    per_repeat = ours.sum(axis=1) / raw.sum(axis=1) - 1.0
    return {
        "ours_s": float(np.median(ours.sum(axis=1))),
        "baseline_s": float(np.median(raw.sum(axis=1))),
        "overhead": float(np.median(per_repeat)),
        "overhead_per_repeat": [round(float(x), 4) for x in per_repeat],
        "overhead_pairs_median": float(np.median(ours / raw - 1.0)),
        "images": images,
        "repeats": repeats,
        "load_1min_before": load_before,
        "load_1min_after": machine_load(),
    }


class _RasterViews:
    """The ``case_raster`` job's state on one Ray actor: its scenes and one warmed-up RasterRenderer."""

    def __init__(self, width: int, height: int, views: int):
        from bench.cases_raster import make_scenes
        from render.raster import RasterRenderer

        self.scenes = make_scenes(width, height, views)
        self.renderer = RasterRenderer(width=width, height=height)
        self.renderer.render(self.scenes[0])  # warm-up: shader compilation, buffers

    def render(self, index: int) -> int:
        return int(self.renderer.render(self.scenes[index]).object_mask.sum())  # small, cannot be skipped


def case_ray_local(resolution: int, workers: int, views: int) -> dict:
    """``case_raster``'s job (same scenes, one view per call) on ``workers`` actors of a local Ray cluster
    of ``workers`` CPUs, through the render executor's pieces; start-up is left out of the timing, as there."""
    from functools import partial

    import ray

    from hoi.jobs.ray_pool import PoolActor, drive, start_actors

    width, height = int(resolution), round(resolution * 3 / 4)
    ray.init(
        address="local",
        num_cpus=workers,
        object_store_memory=80 * 1024**2,
        include_dashboard=False,
        log_to_driver=False,
    )
    try:
        actors = start_actors(PoolActor, (partial(_RasterViews, width, height, views),), workers)
        ray.get([a.pid.remote() for a in actors])  # every actor has built and warmed up its renderer
        t0 = time.perf_counter()
        failed = drive(actors, [(str(i), "render", (i,)) for i in range(views)], lambda _k, _v: None)
        seconds = time.perf_counter() - t0
    finally:
        ray.shutdown()
    if failed:
        raise RuntimeError(f"ray_local: views failed: {failed}")
    return {"ours_s": seconds, "images_per_s": views / seconds, "workers": workers, "views": views}


def _ray_local_vs(baseline: dict, views: int) -> dict:
    """``ray_local_w2`` (256 px, 2 workers) and its images/s over ``baseline``'s, from the same bench run
    (the goal: within 25 % of ``raster_256_w2``, i.e. ``vs_raster_256_w2`` ≥ 0.75)."""
    case = run_isolated("bench.render:case_ray_local", 256, 2, views)
    return {**case, "vs_raster_256_w2": case["images_per_s"] / baseline["images_per_s"]}


def case_pathtrace(resolution: int, views: int) -> dict:
    from bench.cases_mitsuba import bench_pathtrace

    r = bench_pathtrace(resolution, views=views)
    return {"ours_s": r["ours_s"], "images_per_s": r["images_per_s"]}


def case_silhouette(resolution: int, iters: int) -> dict:
    from bench.cases_mitsuba import bench_silhouette

    r = bench_silhouette(resolution, iters=iters)
    return {"ours_s": r["ours_s"], "s_per_iter": r["s_per_iter"]}


def run_render(*, quick: bool = False) -> dict:
    views = 8 if quick else 48
    res = {}
    res["raster_256_w1"] = run_isolated("bench.render:case_raster", 256, 1, views)
    res["raster_256_w2"] = run_isolated("bench.render:case_raster", 256, 2, views)
    res["ray_local_w2"] = _ray_local_vs(res["raster_256_w2"], views)
    res["raster_512_w1"] = run_isolated("bench.render:case_raster", 512, 1, views)
    res["raster_raw_256"] = run_isolated("bench.render:case_raster_raw", 256, views)
    res["raster_256_w1_breakdown"] = run_isolated("bench.render:case_raster_breakdown", 256, views)
    # Images per second of the full renderer over plain colour + depth passes per second (goal
    # >= 0.5). The breakdown case's `efficiency` is the same ratio from interleaved timings in one process.
    res["raster_efficiency"] = {
        "efficiency": res["raster_256_w1"]["images_per_s"] / res["raster_raw_256"]["passes_per_s"],
        "note": "raster_256_w1 images/s / raster_raw_256 passes/s",
    }
    res["pipeline_overhead"] = run_isolated(
        "bench.render:case_pipeline_overhead", 2 if quick else 4, 3 if quick else 12, 256
    )
    res["pathtrace_256"] = run_isolated(
        "bench.render:case_pathtrace", 64 if quick else 256, 1 if quick else 3
    )
    res["silhouette_128"] = run_isolated(
        "bench.render:case_silhouette", 32 if quick else 128, 2 if quick else 5
    )
    res["silhouette_256"] = run_isolated(
        "bench.render:case_silhouette", 64 if quick else 256, 2 if quick else 5
    )
    return res
