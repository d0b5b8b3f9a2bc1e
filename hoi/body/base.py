"""The body-model interface every backend (anny, SMPL, SMPL-H, SMPL-X) implements.

Frame and units, for every backend: the SMPL canonical body frame, metres, y up, the body facing +z and
its left side at +x at identity pose. Pose: ``(B, 22, 3, 3)`` rotation matrices acting on column vectors;
``pose[:, 0]`` is the global orientation, ``pose[:, 1:]`` the 21 SMPL body joints, each relative to its
parent (SMPL convention). The global orientation rotates the body about the pelvis ``J0`` of the shaped
rest body, exactly as smplx does::

    v = R0 (v_local - J0) + J0 + transl

where ``v_local`` is the body posed with identity global orientation and zero translation. This module
holds that shared part (input checks, the global rigid transform); a backend only implements
``_forward_local`` (identity global orientation, zero translation), ``default_shape`` and ``rest_pelvis``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from torch import Tensor

from hoi.body.skeleton import NUM_BODY_JOINTS


@dataclass(frozen=True)
class BodyOutput:
    """Posed body, in the same frame as the ``transl`` it was built with (metres).

    Attributes:
        vertices: (B, V, 3) mesh vertices.
        joints: (B, 22, 3) SMPL-order body joints (``hoi.body.skeleton.SMPL_JOINT_NAMES``).
    """

    vertices: Tensor
    joints: Tensor


class BodyModel(torch.nn.Module, metaclass=abc.ABCMeta):
    """Abstract body model: pose (B, 22, 3, 3), shape (B, shape_dim), transl (B, 3) -> ``BodyOutput``.

    Attributes (set by every backend):
        name: ``'anny'``, ``'smpl'``, ``'smplh'`` or ``'smplx'``.
        shape_dim: length of the shape vector (10 betas for the SMPL family, the phenotype count for anny).
        faces: (F, 3) int64 buffer, triangle vertex indices.
        parts: (V,) int64 buffer, the SMPL body part (0..21, ``SMPL_JOINT_NAMES`` order) of each vertex.
        keypoint_weights: (11, V) buffer, rows regress the vertex-based keypoints
            ``hoi.body.skeleton.FACE_FOOT_KEYPOINT_NAMES`` (nose, eyes, ears, toes, heels) from vertices;
            each row sums to 1.
    """

    name: str
    shape_dim: int
    faces: Tensor
    parts: Tensor
    keypoint_weights: Tensor

    @property
    def num_vertices(self) -> int:
        return int(self.parts.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the model's buffers and outputs."""
        return self.keypoint_weights.dtype

    @property
    def device(self) -> torch.device:
        return self.keypoint_weights.device

    @abc.abstractmethod
    def default_shape(self, batch_size: int) -> Tensor:
        """(B, shape_dim) default shape: zero betas (SMPL family) or anny's mean phenotype."""

    @abc.abstractmethod
    def _rest_pelvis(self, shape: Tensor) -> Tensor:
        """(B, 3) pelvis J0 of the shaped rest body, for a checked ``shape`` (B, shape_dim)."""

    @abc.abstractmethod
    def _forward_local(self, body_pose: Tensor, shape: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Body with identity global orientation and zero translation.

        Args:
            body_pose: (B, 21, 3, 3) parent-relative rotations of SMPL joints 1..21, checked, model dtype.
            shape: (B, shape_dim), checked, model dtype.
        Returns:
            vertices (B, V, 3), joints (B, 22, 3) and the rest pelvis J0 (B, 3), metres, canonical frame.
        """

    def rest_pelvis(self, shape: Tensor | None) -> Tensor:
        """(B, 3) pelvis joint J0 of the shaped body at identity pose and zero translation, metres.

        It is the pivot of the global orientation, needed e.g. for the exact world -> camera conversion
        ``t' = R_c^T (t + J0 - T_c) - J0`` (spec §1). ``shape=None`` gives the default shape, B = 1.
        """
        shape = self._check_shape(shape, batch_size=None)
        return self._rest_pelvis(shape)

    def forward(self, pose: Tensor, shape: Tensor | None = None, transl: Tensor | None = None) -> BodyOutput:
        """Pose the body.

        Args:
            pose: (B, 22, 3, 3) rotation matrices: [0] global orientation, [1:] SMPL body joints 1..21
                relative to their parents, canonical axes. Cast to the model dtype.
            shape: (B, shape_dim), or None for the default shape.
            transl: (B, 3) metres, or None for zero.
        Returns:
            ``BodyOutput`` with ``v = R0 (v_local - J0) + J0 + transl`` (see the module docstring).
        Raises:
            ValueError: on a wrong shape, a non-floating tensor or a NaN/inf value in any argument.
        """
        pose = self._check_pose(pose)
        batch_size = pose.shape[0]
        shape = self._check_shape(shape, batch_size=batch_size)
        transl = self._check_transl(transl, batch_size=batch_size)
        vertices, joints, pelvis = self._forward_local(pose[:, 1:], shape)
        return BodyOutput(
            vertices=_rigid_about(vertices, pose[:, 0], pelvis, transl),
            joints=_rigid_about(joints, pose[:, 0], pelvis, transl),
        )

    # ---- input checks -------------------------------------------------------------------------------

    def _as_model_tensor(self, name: str, value: object, expected: str) -> Tensor:
        if not isinstance(value, Tensor):
            raise ValueError(
                f"{name}: expected a torch.Tensor of shape {expected}, got {type(value).__name__}"
            )
        if not value.is_floating_point():
            raise ValueError(
                f"{name}: expected a floating-point tensor of shape {expected}, got {value.dtype}"
            )
        return value.to(dtype=self.dtype)

    @staticmethod
    def _check_finite(name: str, value: Tensor) -> None:
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name}: contains NaN or inf values")

    def _check_pose(self, pose: object) -> Tensor:
        expected = f"(B, {NUM_BODY_JOINTS}, 3, 3)"
        pose = self._as_model_tensor("pose", pose, expected)
        if pose.ndim != 4 or tuple(pose.shape[1:]) != (NUM_BODY_JOINTS, 3, 3) or pose.shape[0] == 0:
            raise ValueError(
                f"pose: expected shape {expected} rotation matrices (global orientation first), "
                f"got {tuple(pose.shape)}"
            )
        self._check_finite("pose", pose)
        return pose

    def _check_shape(self, shape: object, *, batch_size: int | None) -> Tensor:
        if shape is None:
            return self.default_shape(1 if batch_size is None else batch_size)
        b = "B" if batch_size is None else str(batch_size)
        expected = f"({b}, {self.shape_dim})"
        shape = self._as_model_tensor("shape", shape, expected)
        if (
            shape.ndim != 2
            or shape.shape[1] != self.shape_dim
            or shape.shape[0] == 0
            or (batch_size is not None and shape.shape[0] != batch_size)
        ):
            raise ValueError(
                f"shape: expected shape {expected} for the {self.name} model, got {tuple(shape.shape)}"
            )
        self._check_finite("shape", shape)
        return shape

    def _check_transl(self, transl: object, *, batch_size: int) -> Tensor:
        if transl is None:
            return torch.zeros(batch_size, 3, dtype=self.dtype, device=self.device)
        expected = f"({batch_size}, 3)"
        transl = self._as_model_tensor("transl", transl, expected)
        if tuple(transl.shape) != (batch_size, 3):
            raise ValueError(f"transl: expected shape {expected} (metres), got {tuple(transl.shape)}")
        self._check_finite("transl", transl)
        return transl


def _rigid_about(points: Tensor, rotation: Tensor, pivot: Tensor, transl: Tensor) -> Tensor:
    """``R (p - pivot) + pivot + t`` for points (B, N, 3), rotation (B, 3, 3), pivot and t (B, 3)."""
    centred = points - pivot[:, None, :]
    return centred @ rotation.transpose(1, 2) + (pivot + transl)[:, None, :]
