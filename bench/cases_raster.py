"""Raster-renderer throughput: images per second for free-viewport views of one person-object scene.

The scene stands in for an augmentation sample: a ~14k-vertex capsule "person" (SMPL-H has 6890
vertices, anny ~14k) coloured by :func:`render.appearance.body_vertex_colors`, a 642-vertex object,
a floor with a shadow-casting key light plus point lights, and a procedural background. ``resolution``
is the image width; the height is 3/4 of it (the Kinect aspect). Each worker process owns one
:class:`render.raster.RasterRenderer` (one GL context) and renders whole views; start-up (imports,
EGL, a warm-up render) is left out of the timing.
"""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np

__all__ = ["bench_raster", "bench_raw_raster", "make_scenes"]

_SEED = 0


def make_scenes(width: int, height: int, views: int, seed: int = _SEED) -> list:
    """``views`` Scenes of one HOI from cameras around it (deterministic for a seed)."""
    import trimesh

    from render.appearance import (
        body_vertex_colors,
        object_material,
        procedural_background,
        sample_ambient,
        sample_lights,
    )
    from render.cameras import ViewSamplerConfig, kinect_intrinsics, sample_views
    from render.scene import MeshLayer, Scene

    rng = np.random.default_rng(seed)
    person = trimesh.creation.capsule(height=1.2, radius=0.25, count=[120, 120])
    person.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # stand up (y)
    person.apply_translation([0.0, 0.85, 0.0])
    v = np.asarray(person.vertices)
    # Rough SMPL parts by height: feet, shins, thighs, pelvis, torso, neck, head.
    parts = np.digitize(v[:, 1], [0.1, 0.5, 0.85, 1.0, 1.45, 1.55]).astype(np.int64)
    parts = np.array([10, 4, 1, 0, 6, 12, 15])[parts]
    person_layer = MeshLayer(
        "person", v, np.asarray(person.faces), body_vertex_colors(parts, rng, vertices=v)
    )
    template = trimesh.creation.icosphere(3, radius=0.15)
    tv = np.asarray(template.vertices)
    color, roughness, metallic = object_material(rng)
    obj = MeshLayer(
        "object",
        tv + np.array([0.45, 0.9, 0.1]),
        np.asarray(template.faces),
        np.tile(color, (len(tv), 1)),
        template_vertices=tv,
        roughness=roughness,
        metallic=metallic,
    )
    points = np.concatenate([person_layer.vertices, obj.vertices])
    cams = sample_views(
        points, views, kinect_intrinsics(width, height), width, height, ViewSamplerConfig(), rng
    )
    centre = 0.5 * (points.min(0) + points.max(0))
    return [
        Scene(
            camera=cam,
            person=person_layer,
            object=obj,
            lights=sample_lights(rng, centre),
            floor_y=0.0,
            background=procedural_background(width, height, rng),
            ambient=sample_ambient(rng),
        )
        for cam in cams
    ]


# One renderer and scene list per worker process (set by the pool initializer, never in the parent).
_WORKER: dict = {}


def _init_worker(width: int, height: int, views: int, started) -> None:
    from render.raster import RasterRenderer

    _WORKER["scenes"] = make_scenes(width, height, views)
    _WORKER["renderer"] = RasterRenderer(width=width, height=height)
    _WORKER["renderer"].render(_WORKER["scenes"][0])  # warm-up: shader compilation, buffers
    started.wait()  # the parent starts the clock once every worker is here


def _render_view(index: int) -> int:
    out = _WORKER["renderer"].render(_WORKER["scenes"][index])
    return int(out.object_mask.sum())  # something small back, so the work cannot be skipped


def bench_raster(resolution: int, workers: int, *, views: int = 24) -> dict:
    """Render ``views`` views at ``resolution`` × 3/4·``resolution`` with ``workers`` spawned processes.

    Returns ``{'images_per_s', 'ours_s'}``: throughput and wall seconds for all views.
    """
    if resolution < 8 or workers < 1 or views < 1:
        raise ValueError(
            f"bench_raster: need resolution >= 8, workers >= 1, views >= 1; "
            f"got {resolution}, {workers}, {views}"
        )
    width, height = int(resolution), round(resolution * 3 / 4)
    ctx = mp.get_context("spawn")  # EGL contexts do not survive fork
    started = ctx.Barrier(workers + 1)
    with ctx.Pool(workers, initializer=_init_worker, initargs=(width, height, views, started)) as pool:
        started.wait(timeout=600)
        t0 = time.perf_counter()
        pool.map(_render_view, range(views), chunksize=1)
        seconds = time.perf_counter() - t0
    return {"images_per_s": views / seconds, "ours_s": seconds}


def bench_raw_raster(scenes: list) -> float:
    """Seconds for ``RasterRenderer.render`` on every scene, in this process, after one warm-up render."""
    from render.raster import RasterRenderer

    if not scenes:
        raise ValueError("bench_raw_raster: no scenes")
    cam = scenes[0].camera
    with RasterRenderer(width=cam.width, height=cam.height) as renderer:
        renderer.render(scenes[0])
        t0 = time.perf_counter()
        for scene in scenes:
            renderer.render(scene)
        return time.perf_counter() - t0
