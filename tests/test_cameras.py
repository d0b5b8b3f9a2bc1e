"""Free-viewport camera sampling: visibility, fill fraction, elevation, stratified azimuths, look-at."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from render.cameras import (
    KINECT_INTRINSICS,
    ViewParams,
    ViewSamplerConfig,
    camera_from_params,
    fill_fraction,
    kinect_intrinsics,
    sample_view_params,
    sample_views,
)
from render.scene import look_at

W, H = 256, 192


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    """A standing 1.7 m capsule (person) and a box (object) beside it, world frame, y up."""
    person = trimesh.creation.capsule(height=1.2, radius=0.25)
    person.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    person.apply_translation([0.0, 0.85, 0.0])
    box = trimesh.creation.box([0.4, 0.3, 0.5]).apply_translation([0.5, 0.4, 0.3])
    return np.concatenate([person.vertices, box.vertices])


def _centre(points):
    return 0.5 * (points.min(0) + points.max(0))


def _eye(cam) -> np.ndarray:
    return -cam.R_wc.T @ cam.t_wc


def test_kinect_intrinsics_scale():
    cx, cy, fx, fy = KINECT_INTRINSICS
    K = kinect_intrinsics(2048, 1536)
    assert np.allclose(K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    assert (cx, cy, fx, fy) == (1018.952, 779.486, 979.7844, 979.840)
    assert np.allclose(kinect_intrinsics(1024, 768), K * [[0.5], [0.5], [1.0]])
    with pytest.raises(ValueError):
        kinect_intrinsics(0, 10)


def test_look_at_axes():
    R, t = look_at(np.array([0.0, 1.0, 3.0]), np.array([0.0, 1.0, 0.0]))
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R, np.diag([1.0, -1.0, -1.0]))  # looking down -z: x right, y down
    assert np.allclose(R @ [0.0, 1.0, 0.0] + t, [0.0, 0.0, 3.0])
    Rr, _ = look_at(np.array([0.0, 1.0, 3.0]), np.array([0.0, 1.0, 0.0]), roll_deg=90.0)
    assert np.allclose(Rr[2], R[2])  # roll keeps the optical axis


def test_views_see_every_point(points):
    K = kinect_intrinsics(W, H)
    cfg = ViewSamplerConfig()
    for seed in range(5):
        cams = sample_views(points, 12, K, W, H, cfg, np.random.default_rng(seed))
        assert len(cams) == 12
        for cam in cams:
            uv, z = cam.project(points)
            assert (z > 0).all()
            assert (uv >= -0.5).all() and (uv[:, 0] <= W - 0.5).all() and (uv[:, 1] <= H - 0.5).all()
            assert np.allclose(cam.R_wc @ cam.R_wc.T, np.eye(3)) and np.isclose(np.linalg.det(cam.R_wc), 1.0)
            # Elevation of the camera seen from the box centre, widened by what the look-at jitter allows.
            rel = _eye(cam) - _centre(points)
            elev = np.degrees(np.arcsin(rel[1] / np.linalg.norm(rel)))
            slack = np.degrees(np.arcsin(np.sqrt(3) * cfg.lookat_jitter_m / np.linalg.norm(rel)))
            assert cfg.elevation_deg[0] - slack <= elev <= cfg.elevation_deg[1] + slack


def test_measured_fill_and_elevation_match_params(points):
    K = kinect_intrinsics(W, H)
    cfg = ViewSamplerConfig()
    params = sample_view_params(50, cfg, np.random.default_rng(3))
    for p in params:
        assert cfg.fill[0] <= p.fill <= cfg.fill[1]
        assert cfg.elevation_deg[0] <= p.elevation_deg <= cfg.elevation_deg[1]
        assert abs(p.roll_deg) <= cfg.roll_deg and max(map(abs, p.lookat_offset)) <= cfg.lookat_jitter_m
        cam = camera_from_params(points, p, K, W, H)
        uv, z = cam.project(points)
        assert (z > 0).all()
        assert abs(fill_fraction(uv, W, H) - p.fill) < 1e-3
        rel = _eye(cam) - (_centre(points) + p.lookat_offset)
        assert np.isclose(np.degrees(np.arcsin(rel[1] / np.linalg.norm(rel))), p.elevation_deg)


def test_look_at_centre_projects_to_principal_point(points):
    K = kinect_intrinsics(W, H)
    cfg = ViewSamplerConfig()
    centre = _centre(points)
    for cam in sample_views(points, 12, K, W, H, cfg, np.random.default_rng(7)):
        uv, z = cam.project(centre[None])
        # The look-at target is the centre plus an offset of at most √3·jitter metres.
        bound = K[0, 0] * np.sqrt(3) * cfg.lookat_jitter_m / (z[0] - np.sqrt(3) * cfg.lookat_jitter_m)
        assert np.linalg.norm(uv[0] - K[:2, 2]) <= bound + 1e-9
    # Without jitter or roll the centre lands on the principal point and world up points up the image.
    still = dataclasses.replace(cfg, lookat_jitter_m=0.0, roll_deg=0.0)
    for cam in sample_views(points, 6, K, W, H, still, np.random.default_rng(8)):
        uv, _ = cam.project(np.stack([centre, centre + np.array([0.0, 0.1, 0.0])]))
        assert np.allclose(uv[0], K[:2, 2], atol=1e-6)
        assert uv[1, 1] < uv[0, 1] and abs(uv[1, 0] - uv[0, 0]) < 1e-6
        assert abs(cam.R_wc[0, 1]) < 1e-12  # image x stays horizontal


def test_stratified_azimuths_cover_the_circle(points):
    K = kinect_intrinsics(W, H)
    cams = sample_views(points, 12, K, W, H, ViewSamplerConfig(), np.random.default_rng(11))
    rel = np.array([_eye(c) for c in cams]) - _centre(points)
    az = np.sort(np.degrees(np.arctan2(rel[:, 0], rel[:, 2])) % 360)
    gaps = np.diff(np.concatenate([az, az[:1] + 360]))
    assert gaps.max() < 2 * 360 / 12 + 3  # at most two strata apart (plus the look-at jitter)
    params = sample_view_params(
        12, dataclasses.replace(ViewSamplerConfig(), azimuth_jitter=0.0), np.random.default_rng(0)
    )
    a = np.sort([p.azimuth_deg for p in params])
    assert np.allclose(np.diff(a), 30.0)


def test_same_seed_same_cameras(points):
    K = kinect_intrinsics(W, H)
    a = sample_views(points, 12, K, W, H, ViewSamplerConfig(), np.random.default_rng(5))
    b = sample_views(points, 12, K, W, H, ViewSamplerConfig(), np.random.default_rng(5))
    c = sample_views(points, 12, K, W, H, ViewSamplerConfig(), np.random.default_rng(6))
    for x, y in zip(a, b):
        assert np.array_equal(x.R_wc, y.R_wc) and np.array_equal(x.t_wc, y.t_wc)
    assert not np.allclose(a[0].t_wc, c[0].t_wc)


def test_config_and_input_errors(points):
    with pytest.raises(ValueError, match="elevation_deg"):
        ViewSamplerConfig(elevation_deg=(10.0, 95.0))
    with pytest.raises(ValueError, match="fill"):
        ViewSamplerConfig(fill=(0.5, 1.2))
    with pytest.raises(ValueError, match="n_views"):
        sample_view_params(0, ViewSamplerConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="points_world"):
        camera_from_params(
            points[:, :2], ViewParams(0.0, 10.0, 0.5, (0.0, 0.0, 0.0), 0.0), kinect_intrinsics(W, H), W, H
        )
