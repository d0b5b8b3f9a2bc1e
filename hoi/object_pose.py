"""Closed-form object pose (R_rel, t_rel) from offsets (docs/method.md §4, "decode_object_RT").

Every body anchor i proposes ``P_ij = h_i + d_ij`` for object anchor j. Kabsch on all m·n pairs with
uniform weights equals Kabsch on the n per-anchor means ``P̄_j = mean_i P_ij`` (docs/method.md §4.4). With a
factored decode ``d̂_ij = ô_j − ĥ_i`` this mean is ``h̄ − mean(ĥ) + ô_j``: n pairs, no m·n tensor.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from hoi.latent import LatentSpace
from hoi.offsets import split_anchors
from hoi.procrustes import kabsch

__all__ = ["object_in_camera", "object_pose", "object_pose_from_anchors", "object_pose_from_offsets"]


def object_pose_from_anchors(h: Tensor, y_hat: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    """Pose from decoded anchors.

    h: (B, m, 3) body anchors of the current body (pelvis frame); y_hat: (B, m + n, 3) decoded anchors
    (:meth:`hoi.latent.LatentSpace.decode`); q: (B, n, 3) object anchors in the centred template.
    Returns R_rel (B, 3, 3), t_rel (B, 3) with ``o ≈ R q + t``.
    """
    m = h.shape[-2]
    h_hat, o_hat = split_anchors(y_hat, m)
    targets = o_hat + (h.mean(dim=-2, keepdim=True) - h_hat.mean(dim=-2, keepdim=True))
    return kabsch(q, targets)


def object_pose_from_offsets(h: Tensor, d: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    """Pose from dense offsets d (B, m, n, 3): Kabsch on all m·n pairs (the official form)."""
    B, m, n, _ = d.shape
    targets = (h[:, :, None, :] + d).reshape(B, m * n, 3)
    sources = q[:, None, :, :].expand(B, m, n, 3).reshape(B, m * n, 3)
    return kabsch(sources, targets)


def object_pose(
    latent: LatentSpace, gamma: Tensor, labels: Tensor, h: Tensor, *, y_hat: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Closed-form (R_rel (B, 3, 3), t_rel (B, 3)) from γ (B, k) and the body anchors h (B, m, 3) (docs/method.md §4).

    ``y_hat``: ``latent.decode(gamma, labels)`` (B, m + n, 3) if the caller has it already. Non-finite inputs
    give NaN outputs instead of an SVD error.
    """
    if y_hat is None:
        y_hat = latent.decode(gamma, labels)
    q = latent.object_anchors[labels].to(gamma.dtype)
    if not (torch.isfinite(y_hat).all() and torch.isfinite(h).all()):
        B = gamma.shape[0]
        nan = gamma.new_full((), math.nan)
        return nan.expand(B, 3, 3), nan.expand(B, 3)
    return object_pose_from_anchors(h, y_hat, q)


def object_in_camera(R_hoi: Tensor, t_hoi: Tensor, R_rel: Tensor, t_rel: Tensor) -> tuple[Tensor, Tensor]:
    """(R_obj (B, 3, 3), t_obj (B, 3)), object template → camera, from the body's global pose (R_hoi, t_hoi)
    and the object's pose in the pelvis frame (R_rel, t_rel)."""
    return R_hoi @ R_rel, torch.einsum("bij,bj->bi", R_hoi, t_rel) + t_hoi
