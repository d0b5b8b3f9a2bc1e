"""Kinect intrinsics and free-viewport camera sampling around a human-object pair (docs/method.md §0, §9.9, §10).

World frame: metres, y up. A view is given by :class:`ViewParams` (azimuth, elevation, fill fraction,
look-at offset, roll); :func:`camera_from_params` turns it into an OpenCV :class:`~render.scene.Camera`
that looks at the centre of the points' bounding box plus the offset, from the distance at which the
points' 2-D bounding box fills the requested fraction of the frame. :func:`sample_views` draws stratified
views and keeps only those that see every point.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np

from hoi.config import Fraction, Interval, NonNegativeFloat, PositiveInt, Range
from hoi.datasets.camera import KINECT_INTRINSICS, KINECT_SIZE, kinect_intrinsics
from render.rig import RigConfig
from render.scene import Camera, look_at

__all__ = [
    "KINECT_INTRINSICS",
    "KINECT_SIZE",
    "ViewParams",
    "ViewSamplerConfig",
    "camera_from_params",
    "fill_fraction",
    "kinect_intrinsics",
    "sample_view_params",
    "sample_views",
]


@dataclass(frozen=True)
class ViewSamplerConfig:
    """Ranges for free-viewport views. Angles in degrees, lengths in metres.

    * ``elevation_deg``: camera height above the horizon seen from the box centre (positive looks down);
    * ``fill``: fraction of the frame taken by the points' 2-D bounding box (its larger side relative
      to the matching image side);
    * ``lookat_jitter_m``: the look-at point is the box centre plus a uniform offset in ±this per axis;
    * ``roll_deg``: uniform roll about the optical axis in ±this;
    * ``azimuth_jitter``: jitter of the stratified azimuths, as a fraction of one stratum (0 = evenly
      spaced, 1 = anywhere in the stratum); a global random phase is always added;
    * ``max_tries``: draws per view before :func:`sample_views` gives up on a view that leaves the frame.
    """

    elevation_deg: Annotated[tuple[float, float], Interval(-89, 89)] = (-10.0, 45.0)
    fill: Annotated[tuple[float, float], Interval(0, 1, open_lo=True, open_hi=True)] = (0.4, 0.8)
    lookat_jitter_m: NonNegativeFloat = 0.05
    roll_deg: Annotated[float, Range(0, 90, open_hi=True)] = 5.0
    azimuth_jitter: Fraction = 1.0
    max_tries: PositiveInt = 50
    # free: the sampled views above; rig: a fixed 4-camera rig like BEHAVE's Kinects (render/rig.py)
    mode: Literal["free", "rig"] = "free"
    rig: RigConfig = field(default_factory=RigConfig)

    def __post_init__(self) -> None:
        lo, hi = self.elevation_deg
        if not -89.0 <= lo <= hi <= 89.0:
            raise ValueError(
                f"ViewSamplerConfig.elevation_deg: need -89 <= lo <= hi <= 89, got {self.elevation_deg}"
            )
        lo, hi = self.fill
        if not 0.0 < lo <= hi < 1.0:
            raise ValueError(f"ViewSamplerConfig.fill: need 0 < lo <= hi < 1, got {self.fill}")
        if self.lookat_jitter_m < 0 or not 0 <= self.roll_deg < 90:
            raise ValueError(
                f"ViewSamplerConfig: lookat_jitter_m must be >= 0 and roll_deg in [0, 90), got "
                f"{self.lookat_jitter_m}, {self.roll_deg}"
            )
        if not 0.0 <= self.azimuth_jitter <= 1.0 or self.max_tries < 1:
            raise ValueError(
                f"ViewSamplerConfig: azimuth_jitter in [0, 1] and max_tries >= 1, got "
                f"{self.azimuth_jitter}, {self.max_tries}"
            )


@dataclass(frozen=True)
class ViewParams:
    """One view: degrees for angles, ``lookat_offset`` (3,) world metres from the box centre."""

    azimuth_deg: float
    elevation_deg: float
    fill: float
    lookat_offset: tuple[float, float, float]
    roll_deg: float


def fill_fraction(uv: np.ndarray, width: int, height: int) -> float:
    """Larger side of the (N, 2) pixels' bounding box relative to the matching image side."""
    ext = uv.max(0) - uv.min(0)
    return float(max(ext[0] / width, ext[1] / height))


def _direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector from the target to the camera; azimuth about +y from +z, elevation above the horizon."""
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    return np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])


def camera_from_params(
    points_world: np.ndarray, params: ViewParams, K: np.ndarray, width: int, height: int
) -> Camera:
    """Camera for one :class:`ViewParams`; ``points_world`` (N, 3) are the person and object points.

    The distance is found by bisection on the measured fill fraction of the projected points (exact for
    the actual perspective, which a bounding-sphere formula is not).
    """
    pts = np.asarray(points_world, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
        raise ValueError(f"points_world: expected (N, 3) with N >= 2, got {pts.shape}")
    K = np.asarray(K, dtype=np.float64)
    centre = 0.5 * (pts.min(0) + pts.max(0))
    target = centre + np.asarray(params.lookat_offset, dtype=np.float64)
    d = _direction(params.azimuth_deg, params.elevation_deg)
    R, _ = look_at(target + d, target, roll_deg=params.roll_deg)
    rel = pts - target
    fwd_off = rel @ R[2]  # depth of each point relative to the target, along the optical axis
    lat = rel @ R[:2].T  # (N, 2) offsets across the optical axis (camera x, y)
    radius = float(np.linalg.norm(rel, axis=1).max())

    def fill_at(r: float) -> float:
        z = r + fwd_off
        uv = lat / z[:, None] * np.diag(K)[:2]
        return fill_fraction(uv, width, height)

    # Closest distance keeps every point at least 5 % of the HOI radius in front of the camera.
    lo = max(0.0, -fwd_off.min()) + 0.05 * radius
    hi = max(2.0 * lo, radius)
    if fill_at(lo) <= params.fill:
        r = lo  # even the closest admissible camera fills less than asked
    else:
        while fill_at(hi) > params.fill:
            hi *= 2.0
        while hi - lo > 1e-6 * hi:  # ~20 halvings; far below a pixel at any resolution
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if fill_at(mid) > params.fill else (lo, mid)
        r = 0.5 * (lo + hi)
    eye = target + r * d
    return Camera(K=K, R_wc=R, t_wc=-R @ eye, width=int(width), height=int(height))


def sample_view_params(n_views: int, cfg: ViewSamplerConfig, rng: np.random.Generator) -> list[ViewParams]:
    """``n_views`` views with azimuths stratified over the full circle (stratum k of n, plus a phase)."""
    if n_views < 1:
        raise ValueError(f"n_views must be >= 1, got {n_views}")
    phase = rng.uniform(0.0, 360.0)
    out = []
    for k in range(n_views):
        u = 0.5 + cfg.azimuth_jitter * (rng.uniform() - 0.5)
        out.append(_draw(cfg, rng, azimuth=(phase + 360.0 * (k + u) / n_views) % 360.0))
    return out


def _draw(cfg: ViewSamplerConfig, rng: np.random.Generator, *, azimuth: float) -> ViewParams:
    j = cfg.lookat_jitter_m
    return ViewParams(
        azimuth_deg=float(azimuth),
        elevation_deg=float(rng.uniform(*cfg.elevation_deg)),
        fill=float(rng.uniform(*cfg.fill)),
        lookat_offset=tuple(float(x) for x in rng.uniform(-j, j, size=3)),
        roll_deg=float(rng.uniform(-cfg.roll_deg, cfg.roll_deg)),
    )


def _sees_all(cam: Camera, pts: np.ndarray) -> bool:
    uv, z = cam.project(pts)
    # Pixel (i, j) spans [j - 0.5, j + 0.5]; the image spans [-0.5, W - 0.5].
    return bool(
        (z > 0).all()
        and (uv >= -0.5).all()
        and (uv[:, 0] <= cam.width - 0.5).all()
        and (uv[:, 1] <= cam.height - 0.5).all()
    )


def sample_views(
    points_world: np.ndarray,
    n_views: int,
    K: np.ndarray,
    width: int,
    height: int,
    cfg: ViewSamplerConfig,
    rng: np.random.Generator,
) -> list[Camera]:
    """``n_views`` cameras around ``points_world`` (N, 3), world frame, metres (y up).

    Views come from :func:`sample_view_params`; a view whose points leave the frame is redrawn (same
    azimuth, new elevation / fill / offset / roll) up to ``cfg.max_tries`` times, then ValueError.
    """
    pts = np.asarray(points_world, dtype=np.float64)
    cams = []
    for params in sample_view_params(n_views, cfg, rng):
        for _ in range(cfg.max_tries):
            cam = camera_from_params(pts, params, K, width, height)
            if _sees_all(cam, pts):
                break
            params = _draw(cfg, rng, azimuth=params.azimuth_deg)
        else:
            raise ValueError(
                f"sample_views: no view at azimuth {params.azimuth_deg:.1f}° kept every point inside the "
                f"{width}×{height} frame after {cfg.max_tries} tries; lower ViewSamplerConfig.fill"
            )
        cams.append(cam)
    return cams
