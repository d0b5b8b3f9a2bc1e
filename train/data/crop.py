"""The network's input crop and the targets that follow it (docs/method.md §5.1, §6.1).

* HOI box: the union of the person-mask box and the full (amodal) object-mask box, pixels > 127;
  ``box_size = max(w, h) · 1.2``, centre = box centre (:func:`hoi_box`, :func:`box_center_size`). The
  demos' simpler integer crop is :func:`demo_box`.
* Training jitter, ProHMR-style and unclipped (:func:`draw_jitter`): ``centre += (tx·w, ty·w)`` with
  **both** offsets scaled by the box width w (the padded square side, ``box_cx += tx · box_size`` as in
  the release), ``tx, ty ~ N(0,1)/3 · 0.1``; ``box_size *= 1 + N(0,1)/3 · 0.3``
  (≥ 1); in-plane rotation ``N(0,1)/3 · 30°`` with probability 0.5, else 0; no flip.
* The patch is the affine warp (bilinear, black border) of the ``box_size`` square centred on the box
  and rotated by ``+rot`` onto ``S × S`` (:func:`crop_affine`), so the content appears rotated by −rot.
* Targets (:func:`rotate_targets`): global orientation and 3-D joints premultiplied by ``R_z(−rot)``;
  2-D points through the same affine, then ``/S − 0.5``; the pelvis's projection rotated by −rot about
  the (jittered) box centre and back-projected at its depth.
* Colour scale U[0.8, 1.2] per channel, clip to [0, 255]; background replacement (CDPN) from a user
  folder before cropping; ImageNet normalisation (:func:`normalise`).

Every random draw comes from the ``np.random.Generator`` passed in, in a fixed order (see
:func:`draw_jitter`), so a sample's crop depends only on its seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import cv2
import numpy as np

from hoi.config import Fraction, ImageSide, Interval, NonNegativeFloat, PositiveFloat

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "CropConfig",
    "CropParams",
    "box_center_size",
    "colour_scale",
    "crop_affine",
    "demo_box",
    "draw_jitter",
    "hoi_box",
    "normalise",
    "replace_background",
    "rot_z",
    "rotate_targets",
    "to_crop_normalised",
    "warp_image",
    "warp_points",
]

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406])
IMAGENET_STD = np.array([0.229, 0.224, 0.225])


@dataclass(frozen=True)
class CropConfig:
    """Crop and augmentation settings (docs/method.md §5.1 defaults)."""

    size: ImageSide = 256  # S, the patch side in pixels
    padding: PositiveFloat = 1.2  # box_size = max(w, h) · padding (hoi_img_padding_ratio 0.2)
    center_jitter: NonNegativeFloat = 0.1  # tx, ty ~ N(0,1)/3 · this, in box widths
    scale_jitter: NonNegativeFloat = 0.3  # s = 1 + N(0,1)/3 · this
    rotation_jitter_deg: NonNegativeFloat = 30.0  # rot = N(0,1)/3 · this
    rotation_prob: Fraction = 0.5  # the release reuses aug_ratio here
    colour_scale: Annotated[tuple[float, float], Interval(0.0)] = (0.8, 1.2)  # per-channel factor, U(lo, hi)
    background_prob: Fraction = 0.5  # used only when a background folder is given
    release_normalisation: bool = False  # True: (x − mean)/std on 0–255 values, as the release weights expect


@dataclass(frozen=True)
class CropParams:
    """One sample's crop: centre (2,) and side, full-image pixels; in-plane rotation in degrees."""

    center: np.ndarray
    size: float
    rot_deg: float = 0.0


# --- boxes ---------------------------------------------------------------------------------------------


def _mask_box(mask: np.ndarray, scale: float = 1.0) -> tuple[float, float, float, float] | None:
    """Tight inclusive box of pixels > 127 (bool masks: True), times ``scale`` (2 for half-res masks)."""
    m = np.asarray(mask)
    m = m > 127 if m.dtype != bool else m
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        return None
    return (cols[0] * scale, rows[0] * scale, cols[-1] * scale, rows[-1] * scale)


def hoi_box(
    person_mask: np.ndarray, object_full_mask: np.ndarray | None, *, object_scale: float = 1.0
) -> tuple[float, float, float, float]:
    """Union (x1, y1, x2, y2) of the person and full-object mask boxes, full-image pixels.

    Masks are (H, W) uint8 (foreground > 127) or bool. ``object_scale`` = 2 for BEHAVE/InterCap's
    half-resolution full masks. An empty object mask contributes nothing; an empty union raises.
    """
    boxes = [_mask_box(person_mask)]
    if object_full_mask is not None:
        boxes.append(_mask_box(object_full_mask, object_scale))
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        raise ValueError("hoi_box: both masks are empty (no pixel > 127), so there is no HOI box")
    b = np.array(boxes)
    return (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max()))


def box_center_size(box, padding: float = 1.2) -> tuple[np.ndarray, float]:
    """(centre (2,), side) of an xyxy box: side = max(w, h) · padding, w = x2 − x1."""
    x1, y1, x2, y2 = (float(v) for v in box)
    return np.array([(x1 + x2) / 2, (y1 + y2) / 2]), max(x2 - x1, y2 - y1) * padding


def demo_box(box, padding: float = 1.2) -> tuple[tuple[int, int], int]:
    """The demos' integer crop (docs/method.md §5.1): side ``int(padding · max(w, h))``, centre truncated to int."""
    x1, y1, x2, y2 = (float(v) for v in box)
    return (int((x1 + x2) / 2), int((y1 + y2) / 2)), int(padding * max(x2 - x1, y2 - y1))


# --- jitter ----------------------------------------------------------------------------------------------


def draw_jitter(
    center: np.ndarray, size: float, cfg: CropConfig, rng: np.random.Generator, *, train: bool
) -> tuple[CropParams, np.ndarray]:
    """The crop of one sample and its colour scale (3,).

    Draws, always in this order so that changing one setting does not shift the others: tx, ty, scale,
    rotation normal, rotation coin, 3 colour scales. ``train=False`` gives the plain box and scale 1.
    """
    center = np.asarray(center, dtype=np.float64)
    if not train:
        return CropParams(center.copy(), float(size), 0.0), np.ones(3)
    n = rng.standard_normal(4)
    coin = rng.random()
    lo, hi = cfg.colour_scale
    colour = rng.uniform(lo, hi, size=3)
    # The release shifts by the (padded, square) box width for both axes: box_cx += tx · box_size.
    new_center = center + np.array([n[0], n[1]]) / 3 * cfg.center_jitter * size
    new_size = max(size * (1 + n[2] / 3 * cfg.scale_jitter), 1.0)
    rot = float(n[3] / 3 * cfg.rotation_jitter_deg) if coin < cfg.rotation_prob else 0.0
    return CropParams(new_center, float(new_size), rot), colour


# --- the warp ------------------------------------------------------------------------------------------


def crop_affine(center, size: float, rot_deg: float, out_size: int) -> np.ndarray:
    """(2, 3) affine: full-image pixels → patch pixels.

    The ``size`` square centred on ``center`` and rotated by ``+rot_deg`` maps onto ``out_size²``: patch
    centre = box centre, patch half-side = size/2 (ProHMR's ``gen_trans_from_patch_cv``). In closed form
    ``x ↦ S/2 + (S/size) R(−rot) (x − centre)``, in float64 (cv2.getAffineTransform solves it in float32).
    """
    c = np.asarray(center, dtype=np.float64)
    a = np.deg2rad(rot_deg)
    R_inv = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])  # R(−rot), image axes (y down)
    M = out_size / float(size) * R_inv
    return np.concatenate([M, (out_size / 2 - M @ c)[:, None]], axis=1)


def warp_image(image: np.ndarray, A: np.ndarray, out_size: int) -> np.ndarray:
    """Bilinear affine warp with a black border: (H, W, C) → (out_size, out_size, C)."""
    return cv2.warpAffine(
        image,
        A,
        (out_size, out_size),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def warp_points(points: np.ndarray, A: np.ndarray) -> np.ndarray:
    """(N, 2) image pixels through the (2, 3) affine → (N, 2) patch pixels."""
    p = np.asarray(points, dtype=np.float64)
    return p @ A[:, :2].T + A[:, 2]


def to_crop_normalised(patch_points: np.ndarray, out_size: int) -> np.ndarray:
    """Patch pixels → crop-normalised ``/S − 0.5`` (the crop spans [−0.5, 0.5])."""
    return np.asarray(patch_points) / out_size - 0.5


# --- targets -------------------------------------------------------------------------------------------


def rot_z(angle_rad: float) -> np.ndarray:
    """R_z(a) = [[cos a, −sin a, 0], [sin a, cos a, 0], [0, 0, 1]] (docs/method.md §6.1)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_targets(
    global_orient: np.ndarray, joints_rel: np.ndarray, t_hoi: np.ndarray, K: np.ndarray, crop: CropParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Targets under the crop rotation (docs/method.md §6.1): ``(R_z(−rot) R0, joints_rel R_z(−rot)ᵀ, t')``.

    global_orient (3, 3) camera frame; joints_rel (N, 3) root-relative, camera orientation;
    t_hoi (3,) camera pelvis. ``t'``: the pelvis's projection rotated by −rot about the (jittered) box
    centre, back-projected at the original depth. For rot = 0 everything is returned unchanged.
    """
    Rz = rot_z(-np.deg2rad(crop.rot_deg))
    t = np.asarray(t_hoi, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    p = np.array([fx * t[0] / t[2] + cx, fy * t[1] / t[2] + cy])
    p_rot = crop.center + Rz[:2, :2] @ (p - crop.center)
    t_new = np.array([(p_rot[0] - cx) * t[2] / fx, (p_rot[1] - cy) * t[2] / fy, t[2]])
    return Rz @ global_orient, np.asarray(joints_rel) @ Rz.T, t_new


# --- appearance ----------------------------------------------------------------------------------------


def replace_background(image: np.ndarray, keep: np.ndarray, background: np.ndarray) -> np.ndarray:
    """CDPN's background change: crop ``background`` top-left to the image aspect, resize to the image,
    keep the original pixels where ``keep`` (H, W) bool (person ∪ full object). uint8 (H, W, 3)."""
    H, W = image.shape[:2]
    bh, bw = background.shape[:2]
    if bw * H > bh * W:  # too wide: keep the left part
        cw, ch = max(1, round(bh * W / H)), bh
    else:
        cw, ch = bw, max(1, round(bw * H / W))
    bg = cv2.resize(background[:ch, :cw], (W, H), interpolation=cv2.INTER_LINEAR)
    return np.where(keep[..., None], image, bg)


def colour_scale(patch: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Per-channel multiplicative scale, clipped to [0, 255]; float32 (S, S, 3)."""
    return np.clip(patch.astype(np.float32) * scale.astype(np.float32), 0.0, 255.0)


def normalise(patch_rgb: np.ndarray, *, release: bool = False) -> np.ndarray:
    """(S, S, 3) RGB in 0–255 → (3, S, S) float32.

    Standard ImageNet: ``(x/255 − mean)/std``. ``release=True``: the release's ``(x − mean)/std`` on
    0–255 values without /255 (docs/method.md §5.1), which the official checkpoints expect.
    """
    x = patch_rgb.astype(np.float32)
    if not release:
        x = x / 255.0
    x = (x - IMAGENET_MEAN.astype(np.float32)) / IMAGENET_STD.astype(np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))
