"""Physically based renderer for :class:`render.scene.Scene` with Mitsuba 3.

Three renders of one Mitsuba scene make a :class:`render.scene.RenderOutput`:

1. colour: the ``path`` integrator (``spp`` samples, ``max_depth``), principled BSDFs whose base colour
   is the per-vertex colour (``mesh_attribute`` texture), the scene's point / directional lights, a
   ``constant`` environment of ``scene.ambient`` radiance and an optional floor rectangle at
   ``y = floor_y`` that receives shadows. Emitters are hidden from camera rays, so the alpha channel
   says where geometry (floor included) was hit; the background image (or the flat ambient colour) is
   composited behind it in linear RGB, then encoded as sRGB uint8;
2. labels: the ``aov`` integrator, one ray through each pixel *centre* (a non-jittered 1-spp stratified
   sampler), for world position, shape id and triangle index. They give the visible person / object
   masks, the camera-frame depth and, through barycentric coordinates of the hit point in its
   triangle, the object's centred-template coordinates (exact for any deformation of the template);
3. the amodal object mask: the same labels for a scene holding the object alone.

Light units: a point light's ``intensity`` is its power in W, emitted uniformly (radiant intensity
``W / 4π`` per steradian); a directional light's is its irradiance in W/m². Same seed → same bytes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from render.images import linear_to_srgb, srgb_to_linear
from render.mitsuba_util import make_mesh, mitsuba_modules, one_drjit_thread, perspective_sensor, shape_id
from render.scene import FLOOR_DROP, Camera, Light, MeshLayer, RenderOutput, Scene

__all__ = ["PathTracer", "linear_to_srgb", "srgb_to_linear"]

_DEFAULT_COLOR = (0.6, 0.6, 0.6)  # linear base colour of a mesh given without vertex colours
_FLOOR_HALF_SIZE = 50.0  # metres; far enough that its edge is rarely in view


def _light_dict(light: Light) -> dict[str, Any]:
    rgb = np.asarray(light.color, dtype=np.float64) * float(light.intensity)
    if light.kind == "point":
        return {
            "type": "point",
            "position": [float(x) for x in light.position],  # type: ignore[union-attr]
            "intensity": {"type": "rgb", "value": (rgb / (4.0 * np.pi)).tolist()},
        }
    return {
        "type": "directional",
        "direction": [float(x) for x in light.direction],  # type: ignore[union-attr]
        "irradiance": {"type": "rgb", "value": rgb.tolist()},
    }


def _mesh_bsdf(layer: MeshLayer) -> dict[str, Any]:
    base: dict[str, Any]
    if layer.vertex_colors is None:
        base = {"type": "rgb", "value": list(_DEFAULT_COLOR)}
    else:
        base = {"type": "mesh_attribute", "name": "vertex_color"}
    # Two-sided, so that meshes with inward or mixed winding are not black from one side.
    return {
        "type": "twosided",
        "bsdf": {
            "type": "principled",
            "base_color": base,
            "roughness": float(layer.roughness),
            "metallic": float(layer.metallic),
        },
    }


def _mesh(name: str, layer: MeshLayer, *, shaded: bool) -> Any:
    attrs = {}
    if shaded and layer.vertex_colors is not None:
        attrs["vertex_color"] = np.clip(np.asarray(layer.vertex_colors, dtype=np.float32), 0.0, 1.0)
    return make_mesh(
        name,
        np.asarray(layer.vertices),
        np.asarray(layer.faces),
        bsdf=_mesh_bsdf(layer) if shaded else {"type": "diffuse"},
        vertex_attributes=attrs,
        vertex_normals=shaded,
    )


def _floor(scene: Scene) -> dict[str, Any]:
    mi, _ = mitsuba_modules()
    verts = np.concatenate([scene.person.vertices, scene.object.vertices])
    cx, cz = verts[:, 0].mean(), verts[:, 2].mean()
    # Mitsuba's rectangle spans [-1, 1]² in z = 0 with normal +z; turn the normal to +y.
    to_world = (
        mi.ScalarTransform4f()
        .translate([float(cx), float(scene.floor_y) - FLOOR_DROP, float(cz)])
        .rotate([1.0, 0.0, 0.0], -90.0)
        .scale([_FLOOR_HALF_SIZE, _FLOOR_HALF_SIZE, 1.0])
    )
    return {
        "type": "rectangle",
        "to_world": to_world,
        "bsdf": {
            "type": "diffuse",
            "reflectance": {"type": "rgb", "value": [float(c) for c in scene.floor_color]},
        },
    }


def _barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N, 3) points in (N, 3) triangles → (N, 3) barycentric weights (least squares in the plane)."""
    e1, e2, r = b - a, c - a, p - a
    d11, d12, d22 = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
    r1, r2 = (r * e1).sum(-1), (r * e2).sum(-1)
    det = d11 * d22 - d12 * d12
    det = np.where(np.abs(det) > 1e-30, det, 1e-30)
    u = (d22 * r1 - d12 * r2) / det
    v = (d11 * r2 - d12 * r1) / det
    return np.stack([1.0 - u - v, u, v], axis=-1)


class PathTracer:
    """Mitsuba path tracer producing the :class:`RenderOutput` contract.

    ``spp`` samples per pixel for the colour image, ``max_depth`` the longest light path (Mitsuba's
    convention: 1 = only emitters seen directly, 2 = direct lighting), ``seed`` for the sampler.
    """

    def __init__(self, *, spp: int = 64, max_depth: int = 6, seed: int = 0) -> None:
        for name, value, lo in (("spp", spp, 1), ("max_depth", max_depth, 1), ("seed", seed, 0)):
            if not isinstance(value, int) or value < lo:
                raise ValueError(f"PathTracer.{name}: expected an int >= {lo}, got {value!r}")
        self.spp = spp
        self.max_depth = max_depth
        self.seed = seed

    def close(self) -> None:
        """Nothing to free (Mitsuba scenes are built per view); for the :class:`render.scene.Renderer` protocol."""

    def __enter__(self) -> PathTracer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, scene: Scene, *, seed: int | None = None) -> RenderOutput:
        """Render one view. Arrays at the camera resolution (see :class:`RenderOutput`).

        ``seed`` (an int in [0, 2³¹)) seeds the colour sampler for this view; None uses ``self.seed``.

        The view renders on one Dr.Jit thread (the process's thread count is restored afterwards): with
        several, the colour of a few pixels came out a level or so apart from run to run when another process
        loaded the CPU (Mitsuba accumulates each pixel's samples with atomic adds, whose order then varies).
        Worker processes (``--workers N``) use the other cores.
        """
        with one_drjit_thread():
            return self._render(scene, seed)

    def _render(self, scene: Scene, seed: int | None) -> RenderOutput:
        scene.validate()
        if seed is None:
            seed = self.seed
        if not isinstance(seed, int | np.integer) or not 0 <= seed < 2**31:
            raise ValueError(f"PathTracer.render: seed must be an int in [0, 2**31), got {seed!r}")
        mi, _ = mitsuba_modules()
        cam = scene.camera
        H, W = cam.height, cam.width

        person = _mesh("person", scene.person, shaded=True)
        obj = _mesh("object", scene.object, shaded=True)
        desc: dict[str, Any] = {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": self.max_depth, "hide_emitters": True},
            "sensor": perspective_sensor(cam.K, cam.R_wc, cam.t_wc, W, H, spp=self.spp, pixel_format="rgba"),
            "person": person,
            "object": obj,
            "ambient": {
                "type": "constant",
                "radiance": {"type": "rgb", "value": [float(a) for a in scene.ambient]},
            },
        }
        for i, light in enumerate(scene.lights):
            desc[f"light_{i}"] = _light_dict(light)
        if scene.floor_y is not None:
            desc["floor"] = _floor(scene)
        mscene = mi.load_dict(desc)

        # ------------------------------------------------------------------ colour
        rgba = np.array(mi.render(mscene, seed=int(seed), spp=self.spp), dtype=np.float64)
        if scene.background is not None:
            behind = srgb_to_linear(np.asarray(scene.background, dtype=np.float64) / 255.0)
        else:
            behind = np.broadcast_to(np.asarray(scene.ambient, dtype=np.float64), (H, W, 3))
        alpha = np.clip(rgba[..., 3:4], 0.0, 1.0)
        linear = rgba[..., :3] + (1.0 - alpha) * behind  # rgb is already alpha-weighted (emitters hidden)
        color = np.round(linear_to_srgb(linear) * 255.0).astype(np.uint8)

        # ------------------------------------------------------------------ labels at pixel centres
        aov = self._labels(mscene, cam)
        sid = np.rint(aov[..., 3]).astype(np.int64)
        person_mask = sid == shape_id(person)
        object_mask = sid == shape_id(obj)
        pos = aov[..., :3].astype(np.float64)
        depth = np.zeros((H, W), np.float32)
        hit = person_mask | object_mask
        depth[hit] = cam.to_camera(pos[hit])[:, 2]

        coords = np.zeros((H, W, 3), np.float32)
        if object_mask.any():
            faces = np.asarray(scene.object.faces)[np.rint(aov[..., 4][object_mask]).astype(np.int64)]
            v = np.asarray(scene.object.vertices, dtype=np.float64)
            bary = _barycentric(pos[object_mask], v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]])
            tmpl = np.asarray(scene.object.template_vertices, dtype=np.float64)[faces]  # (N, 3, 3)
            coords[object_mask] = np.einsum("nk,nkc->nc", bary, tmpl)

        # ------------------------------------------------------------------ amodal object mask
        alone = _mesh("object", scene.object, shaded=False)
        alone_scene = mi.load_dict({"type": "scene", "object": alone})
        object_mask_full = np.rint(self._labels(alone_scene, cam)[..., 3]).astype(np.int64) == shape_id(alone)

        return RenderOutput(
            color=color,
            person_mask=person_mask,
            object_mask=object_mask,
            object_mask_full=object_mask_full,
            depth=depth,
            object_coords=coords,
            extras={"alpha": alpha[..., 0].astype(np.float32)},
        )

    def _labels(self, mscene: Any, cam: Camera) -> np.ndarray:
        """(H, W, 5) world position xyz, shape id, triangle index of the first hit at each pixel centre."""
        mi, _ = mitsuba_modules()
        integrator = mi.load_dict({"type": "aov", "aovs": "pos:position,sid:shape_index,prim:prim_index"})
        sensor = mi.load_dict(
            perspective_sensor(cam.K, cam.R_wc, cam.t_wc, cam.width, cam.height, spp=1, sampler="stratified")
        )
        return np.array(mi.render(mscene, sensor=sensor, integrator=integrator, seed=0, spp=1))
