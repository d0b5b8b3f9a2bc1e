"""The body model evaluated once for a prediction: rotations, root-relative joints, vertices and the
pelvis-frame anchors, from one batched call (what the training losses, the validation metric and the
post-optimisation all read).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from hoi.body.base import BodyModel, RestState
from hoi.rotations import rot6d_to_matrix

__all__ = ["BodyEval", "evaluate_body"]


@dataclass(frozen=True)
class BodyEval:
    """The body model on one prediction (B bodies).

    rotmats (B, 22, 3, 3); joints (B, 22, 3) root-relative, camera orientation; vertices (B, V, 3)
    root-relative, camera orientation, or None when only the anchors were posed; anchors (B, m, 3) body
    anchors in the pelvis frame (identity global orientation, pelvis at the origin), as
    :func:`hoi.latent_build.anchors_of`.
    """

    rotmats: Tensor
    joints: Tensor
    vertices: Tensor | None
    anchors: Tensor


def evaluate_body(
    body: BodyModel,
    pose: Tensor,
    shape: Tensor | RestState,
    anchor_idx: Tensor,
    *,
    mesh: bool = True,
    shape_index: Tensor | None = None,
    pelvis_frame: bool = False,
) -> BodyEval:
    """Pose the body once: pose (B, 22, 3, 3) or rot6d (B, 132), shape (B, shape_dim), or (S, shape_dim)
    distinct shapes with ``shape_index`` (B,) the row of each body (the body model's ``shape_index``), or
    ``body.rest_state(shape)`` for shapes fixed across calls (the shape part computed once, same result).

    The pelvis-frame anchors come from the same call: ``v − J0 = R0 (v_local − J0)``, so
    ``h = R0ᵀ (v − J0)`` needs no second body evaluation. ``mesh=False`` skins only the m anchor
    vertices (``vertex_ids``; the losses read nothing else) and leaves ``vertices`` None; with
    ``pelvis_frame`` it skins them in that frame (:meth:`hoi.body.base.BodyModel.pelvis_frame`: no rotation to
    the camera and back, the same values up to float rounding; the post-optimisation's path). A non-finite
    input returns NaN outputs (the body model would raise), so the caller's terms turn non-finite and can
    be reported by name.
    """
    if pelvis_frame and mesh:
        raise ValueError("evaluate_body: pelvis_frame=True skins the anchors only; pass mesh=False with it")
    rotmats = rot6d_to_matrix(pose.reshape(-1, 22, 6)) if pose.shape[-1] == 132 else pose
    B = rotmats.shape[0]
    finite_shape = isinstance(shape, RestState) or bool(torch.isfinite(shape).all())  # a state is checked
    if not (finite_shape and torch.isfinite(rotmats).all()):
        nan = rotmats.new_full((), math.nan)
        V, m = body.num_vertices, anchor_idx.shape[0]
        return BodyEval(
            rotmats, nan.expand(B, 22, 3), nan.expand(B, V, 3) if mesh else None, nan.expand(B, m, 3)
        )
    dtype = rotmats.dtype
    if pelvis_frame and not mesh:  # pelvis-frame points skinned there, never rotated out and back
        local = body.pelvis_frame(rotmats, shape, vertex_ids=anchor_idx, shape_index=shape_index)
        joints = local.joints.to(dtype) @ rotmats[:, 0].transpose(1, 2)  # row-vector form of R0 x
        return BodyEval(rotmats, joints, None, local.vertices.to(dtype))
    out = body(rotmats, shape, vertex_ids=None if mesh else anchor_idx, shape_index=shape_index)
    root = out.joints[:, :1]
    joints = (out.joints - root).to(dtype)
    vertices = (out.vertices - root).to(dtype)
    anchors = (vertices[:, anchor_idx] if mesh else vertices) @ rotmats[:, 0]  # row-vector form of R0ᵀ x
    return BodyEval(rotmats, joints, vertices if mesh else None, anchors)
