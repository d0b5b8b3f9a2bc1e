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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

__all__ = ["FLOOR_DROP", "Camera", "Light", "MeshLayer", "RenderOutput", "Scene"]

FLOOR_DROP = 1e-3  # metres

Role = Literal["person", "object"]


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
