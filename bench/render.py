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


def case_pipeline_overhead(instances: int, views: int, resolution: int, repeats: int = 7) -> dict:
    """Full raster pipeline with writing (ours) vs raw renderer calls on the same scenes (baseline).

    Instances come from a dataset rendered beforehand (``source=dataset``), so instance generation is
    not part of either figure: the overhead is scene building, appearance, checks and file writing.
    """
    from hoi.config import load_config
    from render.pipeline import InstanceRenderer, RenderConfig, render_dataset

    size = f"resolution=[{resolution},{resolution * 3 // 4}]"
    with tempfile.TemporaryDirectory(prefix="bench-render-") as tmp:
        base = [f"instances={instances}", f"views={views}", size, "contact_sheet=false"]
        render_dataset(load_config(RenderConfig, None, [f"out={tmp}/src", *base]), progress=False)
        cfg = load_config(
            RenderConfig, None, [f"out={tmp}/ours", "source=dataset", f"root={tmp}/src", "seed=3", *base]
        )
        worker = InstanceRenderer(cfg)  # warm start: imports, EGL, body model
        ours, raw = [], []
        # Interleaved pairs, and the median of the per-pair ratios: this machine's speed drifts by tens of
        # per cent between runs, and a ratio of adjacent timings cancels most of that drift.
        for rep in range(repeats):
            worker.scene_log = []
            out = Path(tmp) / f"ours{rep}"
            out.mkdir()
            t0 = time.perf_counter()
            for key in worker.source.keys():
                worker.render(key, out)
            ours.append(time.perf_counter() - t0)
            scenes = worker.scene_log
            t0 = time.perf_counter()
            for scene in scenes:
                worker.renderer.render(scene)
            raw.append(time.perf_counter() - t0)
    ratios = [o / r for o, r in zip(ours, raw, strict=True)]
    return {
        "ours_s": float(np.median(ours)),
        "baseline_s": float(np.median(raw)),
        "overhead": float(np.median(ratios)) - 1.0,
        "overhead_per_repeat": [x - 1.0 for x in ratios],
        "images": len(scenes),
    }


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
    res["raster_512_w1"] = run_isolated("bench.render:case_raster", 512, 1, views)
    res["raster_raw_256"] = run_isolated("bench.render:case_raster_raw", 256, views)
    res["raster_256_w1_breakdown"] = run_isolated("bench.render:case_raster_breakdown", 256, views)
    # Images per second of the full renderer over plain colour + depth passes per second (issue 11 §3: goal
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
