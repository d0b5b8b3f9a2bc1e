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

Vertex subsets. ``forward(..., vertex_ids=ids)`` returns only the vertices ``ids`` (any order, repeats
allowed), equal to the full result's ``vertices[:, ids]``, with the joints unchanged; a backend computes
them by blending and skinning only those vertices (its joints never need the full mesh), so a loss that
reads a few hundred anchors pays for those, not for the whole mesh.

Shared shapes. ``forward(pose, shape, shape_index=idx)`` takes S distinct shapes (S, shape_dim) and the
(B,) index of each body's shape; the shape-dependent part (blend shapes of the rest mesh and skeleton,
rest joints) is computed once per distinct shape. Equal to ``forward(pose, shape[idx])``; it pays off
when several bodies share one shape (a mode and its samples, which share β̂).

Fixed shapes. ``state = body.rest_state(shape)`` computes that shape part once for S shapes that stay
fixed over many calls (a post-optimisation, where β is not a variable); ``forward(pose, state)`` (and
``shape_index`` (B,) as above) then equals ``forward(pose, shape)`` and only poses and skins. A backend
without a precomputation (the base default) recomputes the shape part from ``state.shape``; anny poses a
state through a cheaper kinematic chain, equal up to float rounding (``AnnyBody._posed_reduced``).

Pelvis frame. ``pelvis_frame(pose, shape)`` is the body at identity global orientation with the rest pelvis
at the origin, ``v_local − J0``: the frame of the body anchors, skinned there directly.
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


@dataclass(frozen=True)
class RestState:
    """The shape part of a forward pass for S fixed shapes (:meth:`BodyModel.rest_state`); pass it as
    ``shape`` to :meth:`BodyModel.forward`.

    Attributes:
        model: ``name`` of the body model that made it.
        shape: (S, shape_dim) the shapes, checked, model dtype and device, no autograd graph.
        data: the backend's precomputed tensors (empty for a backend that recomputes from ``shape``).
    """

    model: str
    shape: Tensor
    data: dict[str, Tensor]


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
    def _forward_local(
        self, body_pose: Tensor, shape: Tensor, vertex_ids: Tensor | None, shape_index: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Body with identity global orientation and zero translation.

        Args:
            body_pose: (B, 21, 3, 3) parent-relative rotations of SMPL joints 1..21, checked, model dtype.
            shape: (B, shape_dim), or (S, shape_dim) with ``shape_index``; checked, model dtype.
            vertex_ids: (V',) int64 checked vertex indices on the model device, or None for all vertices.
            shape_index: (B,) int64 checked row of ``shape`` for each body, or None (row b for body b).
        Returns:
            vertices (B, V, 3) (or (B, V', 3): the vertices ``vertex_ids`` only), joints (B, 22, 3) and the
            rest pelvis J0 (B, 3), metres, canonical frame.
        """

    def _rest_data(self, shape: Tensor) -> dict[str, Tensor]:
        """The backend's shape part for checked shapes (S, shape_dim), for :meth:`rest_state`; none here."""
        return {}

    def _forward_rest(
        self, body_pose: Tensor, rest: RestState, vertex_ids: Tensor | None, shape_index: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``_forward_local`` from a :class:`RestState`; here by recomputing the shape part."""
        return self._forward_local(body_pose, rest.shape, vertex_ids, shape_index)

    def rest_state(self, shape: Tensor | None) -> RestState:
        """The shape part of :meth:`forward` for shapes (S, shape_dim) that stay fixed across calls
        (``None``: the default shape, S = 1); see the module docstring.

        Raises:
            ValueError: a bad shape (as ``forward``), or one that requires grad: the state is computed once
                and reused, so it cannot carry a gradient to the shape (detach it, or pass the shape itself).
        """
        shape = self._check_shape(shape, batch_size=None)
        if shape.requires_grad:
            raise ValueError(
                "shape: a rest state is for a fixed shape, got one that requires grad (detach it)"
            )
        with torch.no_grad():
            return RestState(model=self.name, shape=shape, data=self._rest_data(shape))

    def rest_pelvis(self, shape: Tensor | None) -> Tensor:
        """(B, 3) pelvis joint J0 of the shaped body at identity pose and zero translation, metres.

        It is the pivot of the global orientation, needed e.g. for the exact world -> camera conversion
        ``t' = R_c^T (t + J0 - T_c) - J0`` (docs/method.md §1). ``shape=None`` gives the default shape, B = 1.
        """
        shape = self._check_shape(shape, batch_size=None)
        return self._rest_pelvis(shape)

    def forward(
        self,
        pose: Tensor,
        shape: Tensor | RestState | None = None,
        transl: Tensor | None = None,
        *,
        vertex_ids: Tensor | None = None,
        shape_index: Tensor | None = None,
    ) -> BodyOutput:
        """Pose the body.

        Args:
            pose: (B, 22, 3, 3) rotation matrices: [0] global orientation, [1:] SMPL body joints 1..21
                relative to their parents, canonical axes. Cast to the model dtype.
            shape: (B, shape_dim), or None for the default shape, or a :class:`RestState` of this model
                (S = B shapes, or any S with ``shape_index``).
            transl: (B, 3) metres, or None for zero.
            vertex_ids: (V',) integer vertex indices in ``0..V-1`` (any order, repeats allowed), or None.
                When given, only those vertices are blended and skinned and ``vertices`` is (B, V', 3),
                equal to the full result's ``vertices[:, vertex_ids]``; the joints are unchanged.
            shape_index: (B,) integer row of ``shape`` (then (S, shape_dim), S distinct shapes) for each
                body, or None. The shape part is computed once per row; equal to ``shape[shape_index]``.
        Returns:
            ``BodyOutput`` with ``v = R0 (v_local - J0) + J0 + transl`` (see the module docstring).
        Raises:
            ValueError: on a wrong shape, a non-floating tensor or a NaN/inf value in any argument, or
                ``vertex_ids`` / ``shape_index`` not a 1-D integer tensor of valid indices.
        """
        pose, transl, (vertices, joints, pelvis) = self._posed_local(
            pose, shape, transl, vertex_ids, shape_index
        )
        return BodyOutput(
            vertices=_rigid_about(vertices, pose[:, 0], pelvis, transl),
            joints=_rigid_about(joints, pose[:, 0], pelvis, transl),
        )

    def pelvis_frame(
        self,
        pose: Tensor,
        shape: Tensor | RestState | None = None,
        *,
        vertex_ids: Tensor | None = None,
        shape_index: Tensor | None = None,
    ) -> BodyOutput:
        """The body in its pelvis frame: posed by ``pose[:, 1:]`` with identity global orientation, the rest
        pelvis J0 at the origin, ``v_local − J0`` (the frame of the body anchors, docs/method.md §3).

        Equal to ``R0ᵀ (forward(pose, shape).vertices − J0)`` for any global orientation ``pose[:, 0]`` (which
        does not enter), without rotating the vertices to the world and back. Arguments as :meth:`forward`.
        """
        _, _, (vertices, joints, pelvis) = self._posed_local(pose, shape, None, vertex_ids, shape_index)
        return BodyOutput(vertices=vertices - pelvis[:, None], joints=joints - pelvis[:, None])

    def _posed_local(self, pose, shape, transl, vertex_ids, shape_index):
        """Checked pose and transl, and the backend's (vertices, joints, rest pelvis) at identity global
        orientation and zero translation (:meth:`_forward_local` / :meth:`_forward_rest`)."""
        pose = self._check_pose(pose)
        batch_size = pose.shape[0]
        rest = self._check_rest(shape, batch_size if shape_index is None else None)
        if rest is not None:
            shape = rest.shape
        elif shape_index is None:
            shape = self._check_shape(shape, batch_size=batch_size)
        else:
            if shape is None:
                raise ValueError("shape_index: needs the distinct shapes (S, shape_dim) as shape, got None")
            shape = self._check_shape(shape, batch_size=None)
        if shape_index is not None:
            shape_index = _check_index("shape_index", shape_index, shape.shape[0], self.device, "shape rows")
            if shape_index.shape[0] != batch_size:
                raise ValueError(
                    f"shape_index: expected one row index per body, shape ({batch_size},), "
                    f"got {tuple(shape_index.shape)}"
                )
        transl = self._check_transl(transl, batch_size=batch_size)
        if vertex_ids is not None:
            where = f"vertices of the {self.name} model"
            vertex_ids = _check_index("vertex_ids", vertex_ids, self.num_vertices, self.device, where)
        if rest is None:
            return pose, transl, self._forward_local(pose[:, 1:], shape, vertex_ids, shape_index)
        return pose, transl, self._forward_rest(pose[:, 1:], rest, vertex_ids, shape_index)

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

    def _check_rest(self, shape: object, batch_size: int | None) -> RestState | None:
        """``shape`` if it is a usable :class:`RestState` of this model (S = ``batch_size`` unless None)."""
        if not isinstance(shape, RestState):
            return None
        if shape.model != self.name or shape.shape.shape[1] != self.shape_dim:
            raise ValueError(f"shape: a rest state of the {shape.model} model, this is the {self.name} model")
        if shape.shape.device != self.device or shape.shape.dtype != self.dtype:
            raise ValueError(
                f"shape: rest state on {shape.shape.device} ({shape.shape.dtype}), the model is on "
                f"{self.device} ({self.dtype}); make it again after moving the model"
            )
        if batch_size is not None and shape.shape.shape[0] != batch_size:
            raise ValueError(
                f"shape: a rest state of {shape.shape.shape[0]} shapes for {batch_size} bodies; "
                f"pass shape_index (B,) to pick a row per body"
            )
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


def _check_index(name: str, index: object, size: int, device: torch.device, what: str) -> Tensor:
    """A 1-D integer tensor of indices in ``0..size-1``, as int64 on ``device``; else a ValueError."""
    if not isinstance(index, Tensor) or index.is_floating_point() or index.is_complex():
        got = index.dtype if isinstance(index, Tensor) else type(index).__name__
        raise ValueError(f"{name}: expected an integer torch.Tensor of shape (N,), got {got}")
    if index.ndim != 1 or index.dtype == torch.bool:
        raise ValueError(
            f"{name}: expected a 1-D integer tensor (N,), got {index.dtype} of shape {tuple(index.shape)}"
        )
    index = index.to(device=device, dtype=torch.int64)
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= size):
        raise ValueError(
            f"{name}: indices must lie in 0..{size - 1} ({what}), "
            f"got the range {int(index.min())}..{int(index.max())}"
        )
    return index


def _rigid_about(points: Tensor, rotation: Tensor, pivot: Tensor, transl: Tensor) -> Tensor:
    """``R (p - pivot) + pivot + t`` for points (B, N, 3), rotation (B, 3, 3), pivot and t (B, 3)."""
    centred = points - pivot[:, None, :]
    return centred @ rotation.transpose(1, 2) + (pivot + transl)[:, None, :]
