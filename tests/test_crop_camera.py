"""The crop camera (docs/method.md §5.3, §15.3), the crop warp and its targets (§5.1, §6.1), the demo crop (§15.4)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from conftest import REFERENCE_DEMO, needs_reference_demo

from train.data.camera import cam_from_pelvis, pelvis_from_cam, project_full, project_local
from train.data.crop import (
    CropConfig,
    CropParams,
    box_center_size,
    crop_affine,
    demo_box,
    draw_jitter,
    hoi_box,
    normalise,
    replace_background,
    rot_z,
    rotate_targets,
    to_crop_normalised,
    warp_image,
    warp_points,
)

D = torch.float64


def _batch(B: int, seed: int = 0):
    """Random GT pelvises, intrinsics and boxes (float64)."""
    g = np.random.default_rng(seed)
    t = np.stack([g.uniform(-0.8, 0.8, B), g.uniform(-0.6, 0.6, B), g.uniform(1.5, 8.0, B)], 1)
    focal = g.uniform(500, 1500, (B, 2))
    principal = g.uniform([900, 700], [1100, 850], (B, 2))
    center = g.uniform([600, 400], [1400, 1100], (B, 2))
    size = g.uniform(200, 1200, B)
    return [torch.tensor(a, dtype=D) for a in (t, center, size, focal, principal)]


def _project_np(K, p):
    uvw = np.asarray(p) @ np.asarray(K).T
    return uvw[..., :2] / uvw[..., 2:3]


# --- the camera --------------------------------------------------------------------------------------------


def test_camera_round_trip_returns_gt_pelvis():
    """docs/method.md §15.3: s = fx/(box·z), (tx, ty) = crop position of the GT pelvis → the formula gives the pelvis."""
    t, center, size, focal, principal = _batch(64)
    fx, fy = focal[:, 0], focal[:, 1]
    u = fx * t[:, 0] / t[:, 2] + principal[:, 0]  # the pelvis's pixel, computed here independently
    v = fy * t[:, 1] / t[:, 2] + principal[:, 1]
    cam = torch.stack([fx / (size * t[:, 2]), (u - center[:, 0]) / size, (v - center[:, 1]) / size], 1)
    back = pelvis_from_cam(cam, center, size, focal, principal)
    assert back.dtype == D and back.shape == (64, 3)
    assert torch.allclose(back, t, atol=1e-9, rtol=0)
    assert torch.allclose(cam_from_pelvis(t, center, size, focal, principal), cam, atol=1e-9, rtol=0)


def test_camera_is_differentiable_and_batched_independently():
    t, center, size, focal, principal = _batch(4, seed=1)
    cam = cam_from_pelvis(t, center, size, focal, principal).requires_grad_(True)
    out = pelvis_from_cam(cam, center, size, focal, principal)
    out[2].sum().backward()
    assert cam.grad[2].abs().sum() > 0 and cam.grad[[0, 1, 3]].abs().sum() == 0


def test_project_local_puts_pelvis_at_tx_ty():
    t, center, size, focal, principal = _batch(16, seed=2)
    cam = cam_from_pelvis(t, center, size, focal, principal)
    pts = torch.cat([torch.zeros(16, 1, 3, dtype=D), torch.randn(16, 5, 3, dtype=D) * 0.3], 1)
    uv = project_local(pts, cam, focal, eps=0.0)
    assert uv.shape == (16, 6, 2)
    assert torch.allclose(uv[:, 0], cam[:, 1:], atol=1e-12, rtol=0)
    # ε = 1e-9 in the denominators moves it by ~ε/s ≈ 1e-8 at these scales (s ≈ 0.05–1).
    assert torch.allclose(project_local(pts, cam, focal)[:, 0], cam[:, 1:], atol=1e-7, rtol=0)
    # The pelvis's crop position is also where the full projection puts it, normalised by the box.
    K = torch.zeros(16, 3, 3, dtype=D)
    K[:, 0, 0], K[:, 1, 1], K[:, :2, 2], K[:, 2, 2] = focal[:, 0], focal[:, 1], principal, 1.0
    full = project_full(t[:, None], K)[:, 0]
    assert torch.allclose((full - center) / size[:, None], cam[:, 1:], atol=1e-9, rtol=0)


# --- the crop numbers of the reference demo (docs/method.md §15.4) ------------------------------------------------------


@needs_reference_demo
def test_demo_crop_numbers_match_spec():
    from hoi.datasets.masks import read_mask

    person = read_mask(REFERENCE_DEMO / "occlusion" / "3_3_basketball_none_026_0.person_mask.jpg")
    assert hoi_box(person, None) == (929, 511, 1216, 1309)
    assert demo_box(hoi_box(person, None)) == ((1072, 910), 957)
    base = REFERENCE_DEMO / "multi_objects" / "3_4_keyboard_typing_026_3"
    person = read_mask(f"{base}.person_mask.jpg")
    expected = {
        "keyboard": ((825, 755, 1220, 1454), ((1022, 1104), 838)),
        "stool": ((825, 755, 1220, 1454), ((1022, 1104), 838)),
        "tablesmall": ((825, 755, 1220, 1508), ((1022, 1131), 903)),
    }
    for name, (box, crop) in expected.items():
        obj = read_mask(f"{base}.object_mask.{name}.jpg")
        assert hoi_box(person, obj) == box, name
        assert demo_box(hoi_box(person, obj)) == crop, name
    # The training crop (float, no truncation) of the same box.
    c, s = box_center_size((825, 755, 1220, 1508))
    assert np.allclose(c, (1022.5, 1131.5)) and s == pytest.approx(753 * 1.2)


def test_hoi_box_uses_pixels_over_127_and_doubles_half_resolution_masks():
    person = np.zeros((40, 60), np.uint8)
    person[10:20, 5:15] = 255
    person[30, 50] = 127  # JPEG noise at the threshold: not foreground
    half = np.zeros((20, 30), np.uint8)
    half[2:4, 20:25] = 200
    assert hoi_box(person, None) == (5, 10, 14, 19)
    assert hoi_box(person, half, object_scale=2.0) == (5, 4, 48, 19)


# --- the warp and the targets -------------------------------------------------------------------------------


def _scene(seed=0, z=3.0, extent=0.5):
    g = np.random.default_rng(seed)
    K = np.array([[980.0, 0, 1019.0], [0, 979.0, 779.0], [0, 0, 1]])
    pelvis = np.array([0.3, -0.1, z])
    rel = g.uniform(-extent, extent, (22, 3))
    rel[0] = 0.0
    R0 = rot_z(0.3) @ np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    return K, pelvis, rel, R0


def test_warped_points_equal_cv2_transform_of_projected_points():
    """2-D joints through the crop: project, then the same affine as the image (cv2.transform)."""
    K, pelvis, rel, _ = _scene()
    crop = CropParams(np.array([1150.0, 700.0]), 640.0, 23.0)
    A = crop_affine(crop.center, crop.size, crop.rot_deg, 256)
    px = _project_np(K, rel + pelvis)
    ours = warp_points(px, A)
    ref = cv2.transform(px[None].astype(np.float64), A)[0]
    assert np.allclose(ours, ref, atol=1e-9)
    # The box maps onto the patch: its centre to the patch centre, +rot-rotated corners to the corners.
    a = np.deg2rad(crop.rot_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    corners = crop.center + (R @ (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]).T * crop.size / 2)).T
    assert np.allclose(warp_points(crop.center[None], A), [[128, 128]], atol=1e-9)
    assert np.allclose(warp_points(corners, A), [[0, 0], [256, 0], [256, 256], [0, 256]], atol=1e-9)
    # The same map as ProHMR's construction from three point pairs (which cv2 solves in float32).
    down, right = R @ [0, crop.size / 2], R @ [crop.size / 2, 0]
    src = np.float32([crop.center, crop.center + down, crop.center + right])
    ref_A = cv2.getAffineTransform(src, np.float32([[128, 128], [128, 256], [256, 128]]))
    assert np.allclose(A, ref_A, rtol=1e-5, atol=1e-3)


def test_image_content_follows_the_points_and_turns_by_minus_rot():
    """A bright dot in the image lands in the patch where warp_points says, rotated by −rot."""
    H, W = 300, 400
    center, size, rot = np.array([200.0, 150.0]), 200.0, 30.0
    dot = center + np.array([60.0, 0.0])  # right of the centre
    img = np.zeros((H, W, 3), np.uint8)
    cv2.circle(img, (int(dot[0]), int(dot[1])), 3, (255, 255, 255), -1)
    A = crop_affine(center, size, rot, 128)
    patch = warp_image(img, A, 128)[..., 0].astype(float)
    ys, xs = np.nonzero(patch > 60)
    found = np.array([np.average(xs, weights=patch[ys, xs]), np.average(ys, weights=patch[ys, xs])])
    want = warp_points(np.floor(dot)[None], A)[0]
    assert np.linalg.norm(found - want) < 0.5
    # −rot in image coordinates (y down): the point to the right moves up for rot > 0.
    d = (want - 64) / 128 * size
    a = np.deg2rad(-rot)
    assert np.allclose(d, [60 * np.cos(a), 60 * np.sin(a)], atol=0.6)


def test_rotated_pelvis_is_the_warped_pelvis():
    """t' (docs/method.md §6.1) gives, through the camera formula, the crop position of the warped pelvis."""
    K, pelvis, rel, R0 = _scene()
    crop = CropParams(np.array([1150.0, 700.0]), 640.0, -17.0)
    _, _, t_rot = rotate_targets(R0, rel, pelvis, K, crop)
    assert t_rot[2] == pelvis[2]
    A = crop_affine(crop.center, crop.size, crop.rot_deg, 256)
    warped = to_crop_normalised(warp_points(_project_np(K, pelvis[None]), A), 256)[0]
    cam = cam_from_pelvis(
        torch.tensor(t_rot)[None],
        torch.tensor(crop.center)[None],
        torch.tensor([crop.size]),
        torch.tensor([[K[0, 0], K[1, 1]]]),
        torch.tensor([[K[0, 2], K[1, 2]]]),
    )[0]
    assert np.allclose(cam[1:].numpy(), warped, atol=1e-9)


def _local_vs_warped(K, pelvis, rel, R0, crop, S=256, image_rot=None):
    """max |project_local(rotated joints) − warped 2-D joints| in crop units (image turned by image_rot)."""
    rot = crop.rot_deg if image_rot is None else image_rot
    A = crop_affine(crop.center, crop.size, rot, S)
    j2d = to_crop_normalised(warp_points(_project_np(K, rel + pelvis), A), S)
    _, rel_rot, t_rot = rotate_targets(R0, rel, pelvis, K, crop)
    f = torch.tensor([[K[0, 0], K[1, 1]]])
    c, size = torch.tensor(crop.center)[None], torch.tensor([crop.size])
    cam = cam_from_pelvis(torch.tensor(t_rot)[None], c, size, f, torch.tensor([[K[0, 2], K[1, 2]]]))
    uv = project_local(torch.tensor(rel_rot)[None], cam, f, crop_size=S)[0].numpy()
    return np.abs(uv - j2d).max()


def test_rotated_joints_through_local_camera_match_warped_joints():
    """Rotation consistency (rot ≠ 0): R_z(−rot) on the 3-D joints ≈ the image rotation of the crop.

    Exact (1e-9) where the local camera is exact: box side = S, box centre = principal point, fx = fy.
    Otherwise the local camera is an approximation (docs/method.md §5.3: its depth is the true depth × box/S, the
    crop is off-axis, fx ≠ fy), already at rot = 0: for a body of ±0.5 m × ±0.5 m × ±0.15 m at 3 m in a
    640 px box it is ~0.02 crop units. The rotation must add nothing to it beyond second order
    (tolerance: 25 % of the rot = 0 error, plus 1e-3), while the wrong rotation sign is ≥ 5× off.
    """
    K, pelvis, rel, R0 = _scene(z=3.0)
    square = K.copy()
    square[1, 1] = square[
        0, 0
    ]  # a rotation of the pixels is a rotation about the optical axis only if fx = fy
    for rot in (25.0, -40.0):
        exact = CropParams(K[:2, 2].copy(), 256.0, rot)
        assert _local_vs_warped(square, pelvis, rel, R0, exact) < 1e-9
    rel = rel * np.array([1.0, 1.0, 0.3])
    centre = np.array([1150.0, 700.0])
    base = _local_vs_warped(K, pelvis, rel, R0, CropParams(centre, 640.0, 0.0))
    assert 1e-4 < base < 0.05, base  # the approximation, measured here
    for rot in (25.0, -40.0):
        err = _local_vs_warped(K, pelvis, rel, R0, CropParams(centre, 640.0, rot))
        assert err < 1.25 * base + 1e-3, (rot, err, base)
        wrong = _local_vs_warped(K, pelvis, rel, R0, CropParams(centre, 640.0, rot), image_rot=-rot)
        assert wrong > 5 * base, (rot, wrong, base)


def test_rotate_targets_premultiplies_global_orientation():
    K, pelvis, rel, R0 = _scene()
    crop = CropParams(np.array([1000.0, 800.0]), 500.0, 30.0)
    R0_new, rel_new, _ = rotate_targets(R0, rel, pelvis, K, crop)
    Rz = rot_z(-np.pi / 6)
    assert np.allclose(R0_new, Rz @ R0) and np.allclose(rel_new, rel @ Rz.T)
    assert np.allclose(
        Rz, [[np.cos(np.pi / 6), np.sin(np.pi / 6), 0], [-np.sin(np.pi / 6), np.cos(np.pi / 6), 0], [0, 0, 1]]
    )
    same = rotate_targets(R0, rel, pelvis, K, CropParams(crop.center, crop.size, 0.0))
    assert np.allclose(same[0], R0) and np.allclose(same[1], rel) and np.allclose(same[2], pelvis)


# --- jitter, colour, background, normalisation -------------------------------------------------------------


def test_jitter_statistics_follow_the_spec():
    cfg = CropConfig()
    rng = np.random.default_rng(0)
    c0, s0 = np.array([500.0, 400.0]), 300.0
    draws = [draw_jitter(c0, s0, cfg, rng, train=True) for _ in range(4000)]
    off = np.array([(p.center - c0) / s0 for p, _ in draws])  # both axes in units of the box width
    assert np.allclose(off.std(0), 0.1 / 3, rtol=0.06)
    scale = np.array([p.size / s0 for p, _ in draws])
    assert scale.std() == pytest.approx(0.1, rel=0.06) and scale.mean() == pytest.approx(1.0, abs=0.01)
    rot = np.array([p.rot_deg for p, _ in draws])
    assert (rot != 0).mean() == pytest.approx(0.5, abs=0.03)
    assert rot[rot != 0].std() == pytest.approx(10.0, rel=0.06)
    colours = np.array([c for _, c in draws])
    assert colours.min() >= 0.8 and colours.max() <= 1.2
    plain, colour = draw_jitter(c0, s0, cfg, rng, train=False)
    assert (
        np.array_equal(plain.center, c0) and plain.size == s0 and plain.rot_deg == 0 and (colour == 1).all()
    )
    # Seeded: the same generator state gives the same crop.
    a = draw_jitter(c0, s0, cfg, np.random.default_rng(5), train=True)[0]
    b = draw_jitter(c0, s0, cfg, np.random.default_rng(5), train=True)[0]
    assert np.array_equal(a.center, b.center) and a.rot_deg == b.rot_deg


def test_normalisation_standard_and_release():
    mean = np.array([0.485, 0.456, 0.406])
    patch = np.broadcast_to(mean * 255, (4, 4, 3))
    assert np.abs(normalise(patch)).max() < 1e-5
    assert normalise(patch).shape == (3, 4, 4)
    release = normalise(np.broadcast_to(mean, (4, 4, 3)), release=True)
    assert np.abs(release).max() < 1e-5
    assert normalise(np.full((2, 2, 3), 255.0), release=True).min() > 1000  # 0–255 values, no /255


def test_background_replacement_keeps_the_masked_pixels():
    img = np.full((40, 80, 3), 7, np.uint8)
    keep = np.zeros((40, 80), bool)
    keep[10:20, 10:30] = True
    bg = np.zeros((100, 100, 3), np.uint8)
    bg[:50, :, 0] = 200  # top half red: the top-left 100×50 crop of the 2:1 target is all red
    out = replace_background(img, keep, bg)
    assert (out[keep] == 7).all()
    assert (out[~keep][:, 0] == 200).all()
