"""One renderer-independent scene description and one output contract.

A :class:`Scene` says what is in front of one camera; every renderer (``raster``: pyrender,
``pathtrace``: Mitsuba) turns it into the same :class:`RenderOutput`. Nothing here imports a
rendering backend.

Frames and conventions
----------------------
* World frame: metres, **y up** (the SMPL canonical frame); the floor is the plane ``y = floor_y``.
  Renderers draw it :data:`FLOOR_DROP` lower, so a mesh resting exactly on it (a box, a chair's legs)
  does not z-fight with it: coplanar depth ties resolve differently from run to run.
* Camera: OpenCV pinhole (x right, y down, z forward). ``R_wc, t_wc`` map world to camera:
  ``x_cam = R_wc @ x_world + t_wc``. ``K`` is the (3, 3) intrinsic matrix for ``width × height`` pixels.

Renderers
---------
Every renderer checks its input with :meth:`Scene.validate` (one contract, one set of error messages),
then only its own limits (pyrender: 4 lights of each kind; Mitsuba: square pixels). They follow the
:class:`Renderer` protocol and are built by name with :func:`render.renderers.make_renderer`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

__all__ = [
    "FLOOR_DROP",
    "Camera",
    "Light",
    "MeshLayer",
    "RenderOutput",
    "Renderer",
    "Scene",
    "check_camera",
    "check_layer",
    "look_at",
]

FLOOR_DROP = 1e-3  # metres

Role = Literal["person", "object"]


_WORLD_UP = np.array([0.0, 1.0, 0.0])  # world y up (the SMPL canonical frame's)


@dataclass(frozen=True)
class Camera:
    """OpenCV pinhole camera. ``K`` (3, 3); ``R_wc`` (3, 3), ``t_wc`` (3,) world→camera, metres."""

    K: np.ndarray
    R_wc: np.ndarray
    t_wc: np.ndarray
    width: int
    height: int

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points → (N, 2) pixel coordinates and (N,) camera-frame depth z."""
        pc = points_world @ self.R_wc.T + self.t_wc
        z = pc[:, 2]
        uv = (pc[:, :2] / z[:, None]) * np.diag(self.K)[:2] + self.K[:2, 2]
        return uv, z

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world → (N, 3) camera frame."""
        return points_world @ self.R_wc.T + self.t_wc


def look_at(eye: np.ndarray, target: np.ndarray, *, roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World→camera ``(R_wc (3, 3), t_wc (3,))`` of an OpenCV camera at ``eye`` looking at ``target``.

    With no roll, image x points right and image y down, and world up (+y) projects upwards;
    ``roll_deg`` then rotates the camera about its optical axis (x_cam ← Rz(roll) x_cam).
    """
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    fwd = target - eye
    if not np.linalg.norm(fwd) > 0:
        raise ValueError("look_at: eye and target coincide")
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, _WORLD_UP)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: the viewing direction is vertical; the roll is undefined")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    a = np.deg2rad(roll_deg)
    roll = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    R = roll @ R
    return R, -R @ eye


@dataclass(frozen=True)
class MeshLayer:
    """One triangle mesh. ``vertices`` (V, 3) world frame, metres; ``faces`` (F, 3) int.

    ``vertex_colors`` (V, 3) linear RGB in [0, 1]. For the object, ``template_vertices`` (V, 3) are
    the same vertices in the centred-template frame; they feed the object-coordinate map.
    """

    role: Role
    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    template_vertices: np.ndarray | None = None
    roughness: float = 0.6
    metallic: float = 0.0


@dataclass(frozen=True)
class Light:
    """A light. ``kind`` 'point' uses ``position`` (3,) world; 'directional' uses ``direction`` (3,)
    (the way the light travels). ``color`` linear RGB, ``intensity`` in W (point) or W/m² (directional)."""

    kind: Literal["point", "directional"]
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 3.0
    position: tuple[float, float, float] | None = None
    direction: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Scene:
    """Everything one view needs: the person, the object, a floor, lights and a background.

    ``background`` (H, W, 3) uint8 sRGB at the camera resolution, or None for a flat ``ambient`` colour.
    ``floor_y`` is None for no floor; ``floor_color`` linear RGB.
    """

    camera: Camera
    person: MeshLayer
    object: MeshLayer
    lights: tuple[Light, ...] = ()
    floor_y: float | None = None
    floor_color: tuple[float, float, float] = (0.5, 0.5, 0.5)
    background: np.ndarray | None = None
    ambient: tuple[float, float, float] = (0.25, 0.25, 0.25)

    def validate(self) -> Scene:
        """Check everything a renderer relies on; raise ValueError naming the field. Returns ``self``."""
        check_camera(self.camera)
        check_layer(self.person, "person")
        check_layer(self.object, "object")
        if self.object.template_vertices is None:
            raise ValueError("Scene.object.template_vertices: required (it feeds object_coords), got None")
        for i, light in enumerate(self.lights):
            _check_light(light, f"Scene.lights[{i}]")
        for name in ("floor_color", "ambient"):
            _check_rgb(getattr(self, name), f"Scene.{name}")
        if self.floor_y is not None and not np.isfinite(self.floor_y):
            raise ValueError(f"Scene.floor_y: expected a finite height in metres or None, got {self.floor_y}")
        if self.background is not None:
            bg, cam = np.asarray(self.background), self.camera
            if bg.shape != (cam.height, cam.width, 3) or bg.dtype != np.uint8:
                raise ValueError(
                    f"Scene.background: expected ({cam.height}, {cam.width}, 3) uint8 (the camera size), "
                    f"got {bg.shape} {bg.dtype}"
                )
        return self


def check_camera(cam: Camera) -> None:
    """Raise ValueError naming the field of a camera a renderer cannot use."""
    if not isinstance(cam, Camera):
        raise ValueError(f"Scene.camera: expected a Camera, got {type(cam).__name__}")
    for name, shape in (("K", (3, 3)), ("R_wc", (3, 3)), ("t_wc", (3,))):
        a = np.asarray(getattr(cam, name))
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise ValueError(f"Scene.camera.{name}: expected finite {shape}, got {a.shape}")
    if not (isinstance(cam.width, int | np.integer) and isinstance(cam.height, int | np.integer)):
        raise ValueError(f"Scene.camera.width/height: expected ints, got {cam.width!r} × {cam.height!r}")
    if cam.width < 1 or cam.height < 1:
        raise ValueError(f"Scene.camera.width/height: expected positive, got {cam.width} × {cam.height}")
    K = np.asarray(cam.K)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"Scene.camera.K: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")


def check_layer(layer: MeshLayer, slot: str) -> None:
    """Raise ValueError naming the field of a mesh layer a renderer cannot use (``slot``: person or object)."""
    where = f"Scene.{slot}"
    if layer.role != slot:
        raise ValueError(f"{where}.role: expected {slot!r}, got {layer.role!r}")
    v, f = np.asarray(layer.vertices), np.asarray(layer.faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"{where}.vertices: expected (V, 3) with V > 0, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{where}.vertices: contains NaN or inf")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{where}.faces: expected a non-empty (F, 3) integer array, got {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"{where}.faces: indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    for name in ("vertex_colors", "template_vertices"):
        value = getattr(layer, name)
        if value is not None and np.shape(value) != v.shape:
            raise ValueError(f"{where}.{name}: expected {v.shape}, got {np.shape(value)}")
    for name in ("roughness", "metallic"):
        if not 0.0 <= float(getattr(layer, name)) <= 1.0:
            raise ValueError(f"{where}.{name}: expected a value in [0, 1], got {getattr(layer, name)}")


def _check_rgb(value, where: str) -> None:
    c = np.asarray(value, dtype=np.float64)
    if c.shape != (3,) or not np.all(np.isfinite(c)) or (c < 0).any():
        raise ValueError(f"{where}: expected 3 finite non-negative linear RGB values, got {value}")


def _check_light(light: Light, where: str) -> None:
    if light.kind not in ("point", "directional"):
        raise ValueError(f"{where}.kind: expected 'point' or 'directional', got {light.kind!r}")
    _check_rgb(light.color, f"{where}.color")
    if not (np.isfinite(light.intensity) and light.intensity >= 0):
        raise ValueError(f"{where}.intensity: expected a finite value >= 0, got {light.intensity}")
    name, value = ("position", light.position) if light.kind == "point" else ("direction", light.direction)
    if value is None:
        raise ValueError(f"{where}.{name}: required for a {light.kind} light")
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{where}.{name}: expected 3 finite values, got {value}")
    if light.kind == "directional" and not np.linalg.norm(a) > 0:
        raise ValueError(f"{where}.direction: must be non-zero, got {value}")


@dataclass
class RenderOutput:
    """One rendered view. All arrays are (H, W[, C]) at the camera resolution.

    * ``color`` uint8 sRGB (H, W, 3);
    * ``person_mask``, ``object_mask`` (visible part), ``object_mask_full`` (amodal): bool (H, W);
    * ``depth`` float32 (H, W), camera-frame z in metres of the nearest person/object surface, 0 elsewhere;
    * ``object_coords`` float32 (H, W, 3): centred-template xyz of the visible object surface, 0 elsewhere.
    """

    color: np.ndarray
    person_mask: np.ndarray
    object_mask: np.ndarray
    object_mask_full: np.ndarray
    depth: np.ndarray
    object_coords: np.ndarray
    extras: dict = field(default_factory=dict)

    @property
    def visible_ratio(self) -> float:
        """Visible / amodal object pixels (0 when the object is out of view)."""
        full = int(self.object_mask_full.sum())
        return float(self.object_mask.sum()) / full if full else 0.0


class Renderer(Protocol):
    """What the pipeline needs of a renderer: one view per call, and a way to free its resources.

    ``seed`` drives any sampling (the path tracer's; None: the renderer's own default seed); a
    deterministic renderer ignores it. Equal scenes and seeds give equal bytes.
    """

    def render(self, scene: Scene, *, seed: int | None = None) -> RenderOutput: ...

    def close(self) -> None: ...
