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

from render.mitsuba_util import make_mesh, mitsuba_modules, perspective_sensor, shape_id
from render.scene import FLOOR_DROP, Camera, Light, MeshLayer, RenderOutput, Scene

__all__ = ["PathTracer", "linear_to_srgb", "srgb_to_linear"]

_DEFAULT_COLOR = (0.6, 0.6, 0.6)  # linear base colour of a mesh given without vertex colours
_FLOOR_HALF_SIZE = 50.0  # metres; far enough that its edge is rarely in view


def srgb_to_linear(srgb: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 decoding of values in [0, 1]."""
    return np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding; input clipped to [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _check_layer(name: str, layer: MeshLayer, role: str) -> None:
    if layer.role != role:
        raise ValueError(f"scene.{name}.role: expected {role!r}, got {layer.role!r}")
    v, f = np.asarray(layer.vertices), np.asarray(layer.faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"scene.{name}.vertices: expected shape (V, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"scene.{name}.vertices: contains NaN or inf")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(
            f"scene.{name}.faces: expected a non-empty int array of shape (F, 3), got {f.dtype} {f.shape}"
        )
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"scene.{name}.faces: indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    for field in ("vertex_colors", "template_vertices"):
        value = getattr(layer, field)
        if value is not None and np.asarray(value).shape != v.shape:
            raise ValueError(f"scene.{name}.{field}: expected shape {v.shape}, got {np.asarray(value).shape}")


def _check_scene(scene: Scene) -> None:
    cam = scene.camera
    if not isinstance(cam, Camera):
        raise ValueError(f"scene.camera: expected a Camera, got {type(cam).__name__}")
    _check_layer("person", scene.person, "person")
    _check_layer("object", scene.object, "object")
    if scene.object.template_vertices is None:
        raise ValueError("scene.object.template_vertices: required for object_coords, got None")
    if scene.background is not None:
        bg = np.asarray(scene.background)
        if bg.shape != (cam.height, cam.width, 3) or bg.dtype != np.uint8:
            raise ValueError(
                f"scene.background: expected uint8 ({cam.height}, {cam.width}, 3), got {bg.dtype} {bg.shape}"
            )
    for i, light in enumerate(scene.lights):
        if light.kind == "point" and light.position is None:
            raise ValueError(f"scene.lights[{i}].position: required for a point light")
        if light.kind == "directional" and light.direction is None:
            raise ValueError(f"scene.lights[{i}].direction: required for a directional light")
        if light.kind not in ("point", "directional"):
            raise ValueError(f"scene.lights[{i}].kind: expected 'point' or 'directional', got {light.kind!r}")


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

    def render(self, scene: Scene) -> RenderOutput:
        """Render one view. Arrays at the camera resolution (see :class:`RenderOutput`)."""
        _check_scene(scene)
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
        rgba = np.array(mi.render(mscene, seed=self.seed, spp=self.spp), dtype=np.float64)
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
