"""Raster-renderer throughput: images per second for free-viewport views of one person-object scene.

The scene stands in for an augmentation sample: a ~14k-vertex capsule "person" (SMPL-H has 6890
vertices, anny ~14k) coloured by :func:`render.appearance.body_vertex_colors`, a 642-vertex object,
a floor with a shadow-casting key light plus point lights, and a procedural background. Like the views of
one instance in ``invoke render``, the views share the meshes, lights and ambient level; each has its own
camera and background. ``resolution`` is the image width; the height is 3/4 of it (the Kinect aspect). Each worker process owns one
:class:`render.raster.RasterRenderer` (one GL context) and renders whole views; start-up (imports,
EGL, a warm-up render) is left out of the timing.
"""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np

__all__ = ["bench_raster", "bench_raster_breakdown", "bench_raw_passes", "bench_raw_raster", "make_scenes"]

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
    lights, ambient = sample_lights(rng, centre), sample_ambient(rng)  # per instance, as in the pipeline
    return [
        Scene(
            camera=cam,
            person=person_layer,
            object=obj,
            lights=lights,
            floor_y=0.0,
            background=procedural_background(width, height, rng),
            ambient=ambient,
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


def _raw_pass(renderer, scene) -> None:
    """One plain pyrender colour + depth pass of ``scene`` (default flags: no shadows, no segmentation),
    on the scene ``renderer`` would build: the unit :func:`bench_raster_breakdown` counts in."""
    import pyrender

    from render import raster

    gl_scene, _, _, near, far = renderer._build(scene)
    K = scene.camera.K
    camera = pyrender.IntrinsicsCamera(
        fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=near, zfar=far
    )
    raster._add(gl_scene, camera=camera, matrix=raster._camera_pose(scene.camera))
    renderer._gl.render(gl_scene)


def bench_raw_passes(resolution: int, *, views: int = 24) -> dict:
    """Plain colour + depth passes per second on :func:`make_scenes` views, one process, after a warm-up."""
    from render.raster import RasterRenderer

    width, height = int(resolution), round(resolution * 3 / 4)
    scenes = make_scenes(width, height, views)
    with RasterRenderer(width=width, height=height) as renderer:
        _raw_pass(renderer, scenes[0])
        t0 = time.perf_counter()
        for scene in scenes:
            _raw_pass(renderer, scene)
        seconds = time.perf_counter() - t0
    return {"passes_per_s": views / seconds, "ours_s": seconds}


def bench_raster_breakdown(resolution: int, *, views: int = 24) -> dict:
    """Where one ``RasterRenderer.render`` spends its time, in seconds per view, and the raw pass beside it.

    Full renders and raw passes alternate view by view in one process, so ``efficiency`` (raw pass seconds
    ÷ full render seconds, i.e. full images/s ÷ raw passes/s) is immune to the machine's drift. The pass
    figures time pyrender's calls: ``shadow_maps`` (the 2048² depth pass of each directional light, run
    once per instance: the views share their lights), ``colour`` (the MSAA forward pass and read-back),
    ``labels`` and ``amodal`` (the flat segmentation passes); ``other`` is the rest (scene set-up, object
    coordinates, compositing).
    """
    import pyrender
    from OpenGL.GL import glFinish

    from render.raster import RasterRenderer

    width, height = int(resolution), round(resolution * 3 / 4)
    scenes = make_scenes(width, height, views)
    spent = {"shadow_maps": 0.0, "colour": 0.0, "labels": 0.0, "amodal": 0.0}
    shadow_pass, gl_render = pyrender.Renderer._shadow_mapping_pass, pyrender.OffscreenRenderer.render
    timing = [False]

    def timed_shadow(self, *args):
        t = time.perf_counter()
        shadow_pass(self, *args)
        glFinish()  # GL calls return before the work is done: wait for it, or the colour pass is charged
        spent["shadow_maps"] += time.perf_counter() - t

    def timed_render(self, scene, flags=pyrender.RenderFlags.NONE, seg_node_map=None):
        if not timing[0]:
            return gl_render(self, scene, flags=flags, seg_node_map=seg_node_map)
        t, shadows_before = time.perf_counter(), spent["shadow_maps"]
        out = gl_render(self, scene, flags=flags, seg_node_map=seg_node_map)
        seg = flags & pyrender.RenderFlags.SEG
        kind = "colour" if not seg else "labels" if len(seg_node_map) > 1 else "amodal"
        spent[kind] += time.perf_counter() - t - (spent["shadow_maps"] - shadows_before)
        return out

    # Patched on the classes (this runs in its own process): instance attributes would make reference
    # cycles through pyrender objects whose __del__ frees GL names.
    pyrender.Renderer._shadow_mapping_pass = timed_shadow
    pyrender.OffscreenRenderer.render = timed_render
    try:
        with RasterRenderer(width=width, height=height) as renderer:
            renderer.render(scenes[0])  # warm-up: shader compilation, buffers
            renderer._lights = None  # so that the first timed view renders its shadow map again
            spent["shadow_maps"] = 0.0
            full = raw = 0.0
            for scene in scenes:
                timing[0] = True
                t = time.perf_counter()
                renderer.render(scene)
                full += time.perf_counter() - t
                timing[0] = False
                t = time.perf_counter()
                _raw_pass(renderer, scene)
                raw += time.perf_counter() - t
    finally:
        pyrender.Renderer._shadow_mapping_pass = shadow_pass
        pyrender.OffscreenRenderer.render = gl_render
    per_view = {k: v / views for k, v in spent.items()}
    per_view["other"] = full / views - sum(per_view.values())
    return {
        "ours_s": full,
        "baseline_s": raw,
        "efficiency": raw / full,
        "render_s_per_view": full / views,
        "raw_pass_s_per_view": raw / views,
        **{f"{k}_s_per_view": v for k, v in per_view.items()},
    }
