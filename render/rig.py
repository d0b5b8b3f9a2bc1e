"""A fixed 4-camera rig around the scene, like BEHAVE's Kinects (the demo's "captured" stand-in).

BEHAVE films every frame with the same four Kinects, placed around the capture area at about 1.2 m
and 2.5–3 m from the subject, all looking at the middle of the scene. :func:`rig_cameras` builds
that rig for one instance: the cameras stand at fixed azimuths (``azimuths_deg`` + ``azimuth_offset_deg``,
about world +y from +z), ``height_m`` above the floor (y = 0) and ``distance_m`` (horizontal) from the
HOI's floor anchor, the floor point under the centre of the person-and-object bounding box, and look at
the anchor raised to ``target_height_m``. Relative to that anchor the extrinsics are the same for every
instance: nothing is drawn, so a rig view is never redrawn (``render/pipeline.py`` keeps it and records
its visible ratio). Intrinsics are the Kinect's (:func:`render.cameras.kinect_intrinsics`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np

from hoi.config import Check, PositiveFloat
from render.scene import Camera, look_at

__all__ = ["RigConfig", "rig_anchor", "rig_camera", "rig_cameras"]


def _angles_ok(a) -> bool:
    return len(a) >= 1 and all(-360.0 <= float(x) <= 360.0 for x in a)


@dataclass(frozen=True)
class RigConfig:
    """The fixed rig (``cameras.rig.*`` in a render config). Degrees and metres, world y up.

    * ``azimuths_deg``: one camera per entry, view ``k`` is camera ``k``;
    * ``azimuth_offset_deg``: added to every azimuth (BEHAVE's Kinects are not square to the person);
    * ``height_m``: camera height above the floor; ``target_height_m``: height of the look-at point;
    * ``distance_m``: horizontal distance from the instance's floor anchor.
    """

    azimuths_deg: Annotated[tuple[float, ...], Check(_angles_ok, "1+ angles in [-360, 360]")] = (
        0.0,
        90.0,
        180.0,
        270.0,
    )
    azimuth_offset_deg: Annotated[float, Check(lambda a: -360.0 <= a <= 360.0, "in [-360, 360]")] = 20.0
    height_m: PositiveFloat = 1.2
    target_height_m: PositiveFloat = 0.9
    distance_m: Annotated[float, Check(lambda d: 0.5 <= d <= 20.0, "in [0.5, 20] m")] = 2.7


def rig_anchor(points_world: np.ndarray) -> np.ndarray:
    """(3,) floor point under the centre of the (N, 3) points' bounding box (world, y up, floor y = 0)."""
    pts = np.asarray(points_world, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 1:
        raise ValueError(f"points_world: expected (N, 3) with N >= 1, got {pts.shape}")
    centre = 0.5 * (pts.min(0) + pts.max(0))
    return np.array([centre[0], 0.0, centre[2]])


def rig_camera(
    points_world: np.ndarray, view: int, K: np.ndarray, width: int, height: int, cfg: RigConfig
) -> Camera:
    """Camera ``view`` of the rig around the (N, 3) world points of one instance (person and object).

    ``R_wc`` depends only on ``cfg`` and ``view``; ``t_wc = -R_wc (anchor + offset_k)``, so the camera
    centre minus :func:`rig_anchor` is the same for every instance.
    """

    n = len(cfg.azimuths_deg)
    if not 0 <= view < n:
        raise ValueError(f"cameras.rig: view {view} out of range; the rig has {n} cameras (set --views {n})")
    anchor = rig_anchor(points_world)
    az = np.deg2rad(cfg.azimuths_deg[view] + cfg.azimuth_offset_deg)
    eye = anchor + np.array([cfg.distance_m * np.sin(az), cfg.height_m, cfg.distance_m * np.cos(az)])
    target = anchor + np.array([0.0, cfg.target_height_m, 0.0])
    R, t = look_at(eye, target)
    return Camera(K=np.asarray(K, dtype=np.float64), R_wc=R, t_wc=t, width=int(width), height=int(height))


def rig_cameras(
    points_world: np.ndarray, K: np.ndarray, width: int, height: int, cfg: RigConfig
) -> list[Camera]:
    """Every camera of the rig (one per ``cfg.azimuths_deg`` entry), see :func:`rig_camera`."""
    return [rig_camera(points_world, v, K, width, height, cfg) for v in range(len(cfg.azimuths_deg))]
