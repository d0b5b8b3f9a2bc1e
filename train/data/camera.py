"""The head's weak-perspective camera (docs/method.md §5.3): crop camera (s, tx, ty) ↔ camera-frame pelvis.

``cam = (s, tx, ty)``: ``(tx, ty)`` is the pelvis position in crop-normalised coordinates (units of the
box side, relative to the box centre, so the crop spans [−0.5, 0.5]) and ``s`` a scale with
``s = fx / (box_size · z)`` at pelvis depth z.

* Global (full-image) camera, for ``t_hoi`` and the translation loss:
  ``z = fx / (box_size · s)``, ``x = (tx · box_size + box_cx − cx) · z / fx``,
  ``y = (ty · box_size + box_cy − cy) · z / fy``.
* Local (crop) camera, for the 2-D losses: translation ``(tx/s, ty·fx/(fy·s), fx/(S·s))``, focal
  ``(fx/S, fy/S)``, principal point 0, S = the release's 256. Root-relative, camera-oriented points
  project to crop-normalised 2-D and the pelvis lands exactly at ``(tx, ty)``. The virtual depth
  ``fx/(S·s)`` is the true depth times ``box_size/S``, so perspective is only approximated, and the crop
  rotation is not modelled (the targets are rotated instead, docs/method.md §6.1).

ε = 1e-9 is added to every denominator, as in the release. All functions are batched torch and
differentiable; they keep the dtype of their inputs.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["cam_from_pelvis", "pelvis_from_cam", "project_full", "project_local"]

RELEASE_CROP_SIZE = 256.0
"""S of the local camera: the release's crop resolution, a constant of the parameterisation."""


def pelvis_from_cam(
    cam: Tensor, box_center: Tensor, box_size: Tensor, focal: Tensor, principal: Tensor, eps: float = 1e-9
) -> Tensor:
    """Camera-frame pelvis (B, 3), metres, from the head's camera.

    cam (B, 3) = (s, tx, ty); box_center (B, 2), box_size (B,), focal (B, 2) = (fx, fy),
    principal (B, 2) = (cx, cy), all in full-image pixels.
    """
    s, tx, ty = cam.unbind(-1)
    fx, fy = focal.unbind(-1)
    cx, cy = principal.unbind(-1)
    bx, by = box_center.unbind(-1)
    z = fx / (box_size * s + eps)
    x = (tx * box_size + bx - cx) * z / (fx + eps)
    y = (ty * box_size + by - cy) * z / (fy + eps)
    return torch.stack([x, y, z], dim=-1)


def cam_from_pelvis(
    t: Tensor, box_center: Tensor, box_size: Tensor, focal: Tensor, principal: Tensor, eps: float = 1e-9
) -> Tensor:
    """The inverse of :func:`pelvis_from_cam` (for rotation 0): t (B, 3) camera pelvis → cam (B, 3).

    ``s = fx / (box_size · z)`` and ``(tx, ty)`` = the pelvis's projection, crop-normalised.
    """
    x, y, z = t.unbind(-1)
    fx, fy = focal.unbind(-1)
    cx, cy = principal.unbind(-1)
    bx, by = box_center.unbind(-1)
    s = fx / (box_size * z + eps)
    tx = (fx * x / (z + eps) + cx - bx) / (box_size + eps)
    ty = (fy * y / (z + eps) + cy - by) / (box_size + eps)
    return torch.stack([s, tx, ty], dim=-1)


def project_local(
    points: Tensor,
    cam: Tensor,
    focal: Tensor,
    eps: float = 1e-9,
    *,
    crop_size: float | Tensor = RELEASE_CROP_SIZE,
) -> Tensor:
    """Root-relative points (B, N, 3) in camera orientation → crop-normalised 2-D (B, N, 2).

    cam (B, 3) = (s, tx, ty); focal (B, 2) = (fx, fy) full-image pixels. The pelvis (the origin) maps to
    (tx, ty) exactly. ``crop_size`` is the S of the parameterisation: the release's constant 256 by
    default (virtual depth = true depth × box_size/256). Passing ``box_size`` (B,) instead gives the
    true depth, which matters for boxes far from 256 px (small renders); only the off-axis crop is then
    approximated.
    """
    s, tx, ty = cam.unbind(-1)
    fx, fy = focal.unbind(-1)
    S = torch.as_tensor(crop_size, dtype=cam.dtype, device=cam.device).expand_as(s)
    t_loc = torch.stack([tx / (s + eps), ty * fx / (fy * s + eps), fx / (S * s + eps)], dim=-1)  # (B, 3)
    p = points + t_loc[:, None, :]
    f_loc = (focal / S[:, None])[:, None, :]  # (B, 1, 2)
    return f_loc * p[..., :2] / (p[..., 2:3] + eps)


def project_full(points: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points (B, N, 3) → full-image pixels (B, N, 2) with intrinsics K (B, 3, 3)."""
    uvw = points @ K.transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:3]
