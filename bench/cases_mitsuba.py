"""Benchmark cases for the Mitsuba parts of ``render/``: the differentiable silhouette and the path tracer.

Each case returns a dict of numbers (seconds, rates, sizes) and prints nothing. The first call of a
Mitsuba kernel compiles it (Dr.Jit caches kernels on disk), so every case does one untimed warm-up and
reports it as ``warmup_s``.
"""

from __future__ import annotations

import time

import numpy as np
import torch
import trimesh

__all__ = ["bench_pathtrace", "bench_silhouette"]


def _body_and_object() -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The anny body (identity pose, default phenotype, ~14k vertices) and the ``boxsmall`` template
    held in front of the chest, in a y-up world with the pelvis at (0, 0.85, 0)."""
    import torch

    from hoi.body import build_body_model
    from hoi.objects import make_default_object

    body = build_body_model("anny")
    with torch.no_grad():
        out = body(torch.eye(3).expand(1, 22, 3, 3))
    v = out.vertices[0].double().numpy()
    v = v - out.joints[0, 0].double().numpy() + np.array([0.0, 0.85, 0.0])
    person = trimesh.Trimesh(v, body.faces.numpy(), process=False)
    box = make_default_object("boxsmall")
    obj = trimesh.Trimesh(box.vertices + np.array([0.0, 1.05, 0.3]), box.faces, process=False)
    return person, obj


def _camera(resolution: int, azimuth: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV K, R_wc, t_wc: a camera 3 m away at height 1 m, looking at (0, 0.85, 0)."""
    eye = np.array([3.0 * np.sin(azimuth), 1.0, 3.0 * np.cos(azimuth)])
    z = np.array([0.0, 0.85, 0.0]) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    f = 1.1 * resolution
    K = np.array([[f, 0.0, (resolution - 1) / 2], [0.0, f, (resolution - 1) / 2], [0.0, 0.0, 1.0]])
    return K, R, -R @ eye


def bench_silhouette(resolution: int, *, iters: int = 5, spp: int = 16) -> dict:
    """Forward + backward of an MSE silhouette loss (both vertex tensors require grad) at
    ``resolution``² pixels. Returns ``s_per_iter`` (mean seconds per timed iteration) and ``ours_s``
    (total timed seconds), plus the set-up."""
    from render.mitsuba_util import mitsuba_variant
    from render.silhouette import SilhouetteConfig, SilhouetteRenderer

    body, obj = _body_and_object()
    K, R, t = (torch.as_tensor(a, dtype=torch.float32) for a in _camera(resolution))
    renderer = SilhouetteRenderer(body.faces, obj.faces, SilhouetteConfig(resolution, resolution, spp=spp))
    vp0 = torch.as_tensor(body.vertices, dtype=torch.float32)[None]
    vo0 = torch.as_tensor(obj.vertices, dtype=torch.float32)[None]
    with torch.no_grad():
        target = renderer(vp0 + 0.02, vo0 - 0.02, K, R, t)

    def step(seed: int) -> None:
        vp = vp0.clone().requires_grad_(True)
        vo = vo0.clone().requires_grad_(True)
        loss = ((renderer(vp, vo, K, R, t, seed=seed) - target) ** 2).mean()
        loss.backward()

    t0 = time.perf_counter()
    step(0)
    warmup = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(iters):
        step(i + 1)
    total = time.perf_counter() - t0
    return {
        "s_per_iter": total / iters,
        "ours_s": total,
        "warmup_s": warmup,
        "resolution": resolution,
        "iters": iters,
        "spp": spp,
        "person_vertices": len(body.vertices),
        "object_vertices": len(obj.vertices),
        "variant": mitsuba_variant(),
    }


def bench_pathtrace(resolution: int = 256, *, views: int = 3, spp: int = 64) -> dict:
    """Path-traced :class:`RenderOutput` views (colour + labels + amodal mask) at ``resolution``².
    Returns ``images_per_s`` and ``ours_s`` (total timed seconds for ``views`` views)."""
    from render.mitsuba_util import mitsuba_variant
    from render.pathtrace import PathTracer
    from render.scene import Camera, Light, MeshLayer, Scene

    body, obj = _body_and_object()
    rng = np.random.default_rng(0)
    person = MeshLayer(
        "person", body.vertices, body.faces, vertex_colors=np.full((len(body.vertices), 3), 0.55)
    )
    centre = obj.vertices.mean(0)
    objl = MeshLayer(
        "object",
        obj.vertices,
        obj.faces,
        vertex_colors=rng.uniform(0.2, 0.9, (len(obj.vertices), 3)),
        template_vertices=obj.vertices - centre,
    )
    lights = (
        Light("point", position=(1.5, 3.0, 2.0), intensity=200.0),
        Light("directional", direction=(0.2, -1.0, -0.3)),
    )

    def scene(azimuth: float) -> Scene:
        K, R, t = _camera(resolution, azimuth)
        return Scene(Camera(K, R, t, resolution, resolution), person, objl, lights=lights, floor_y=0.0)

    tracer = PathTracer(spp=spp, max_depth=6, seed=0)
    t0 = time.perf_counter()
    tracer.render(scene(0.0))
    warmup = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(views):
        tracer.render(scene(0.4 * (k + 1)))
    total = time.perf_counter() - t0
    return {
        "images_per_s": views / total,
        "ours_s": total,
        "warmup_s": warmup,
        "resolution": resolution,
        "views": views,
        "spp": spp,
        "variant": mitsuba_variant(),
    }
