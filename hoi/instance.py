"""The HOI instance (docs/method.md §1) and how it composes into a frame.

An instance holds the body model name, shape, pose (22 rotations: [0] the global orientation
``R_hoi``, [1:] the 21 body joints), the pelvis position ``t_hoi``, the object name and the object
pose ``(R_rel, t_rel)`` relative to the pelvis frame (origin at the pelvis J0 of the body posed with
identity global orientation and zero translation, axes of the canonical body frame).

Composition in any frame F where the body has orientation ``R_hoi`` and pelvis ``t_hoi``:
``V_F = R_hoi (V(β, θ) − J0) + t_hoi``, ``R_obj = R_hoi R_rel``, ``t_obj = R_hoi t_rel + t_hoi``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import torch

from hoi.rotations import axis_angle_to_matrix

if TYPE_CHECKING:  # hoi.body imports torch; keep `import hoi.instance` light
    from hoi.body.base import BodyModel, BodyOutput

__all__ = [
    "HOIInstance",
    "PosedBody",
    "default_gender",
    "instance_from_annotation",
    "pose_body",
    "relative_object_pose",
    "sample_seed",
]


def _arr(x, shape: tuple[int, ...], name: str, where: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{where}: field {name!r} has shape {a.shape}, expected {shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{where}: field {name!r} contains NaN or inf")
    return a


@dataclass(frozen=True)
class HOIInstance:
    """One human–object interaction, independent of any camera.

    shape (S,); pose (22, 3, 3) rotation matrices (pose[0] = R_hoi in the instance's world frame);
    t_hoi (3,) pelvis position in that frame, metres; R_rel (3, 3), t_rel (3,) object in the pelvis frame.
    """

    instance_id: str
    body_model: str
    shape: np.ndarray
    pose: np.ndarray
    t_hoi: np.ndarray
    object_name: str
    R_rel: np.ndarray
    t_rel: np.ndarray
    gender: str = "neutral"
    interaction: str = ""
    source: str = "synthetic"
    seed: int = 0

    @property
    def R_hoi(self) -> np.ndarray:
        return self.pose[0]

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(R_obj (3, 3), t_obj (3,)) in the instance's world frame."""
        return self.R_hoi @ self.R_rel, self.R_hoi @ self.t_rel + self.t_hoi

    def in_frame(self, R: np.ndarray, t: np.ndarray) -> HOIInstance:
        """The same instance in a frame reached by ``x' = R x + t`` (e.g. world → camera)."""
        pose = self.pose.copy()
        pose[0] = R @ self.pose[0]
        return replace(self, pose=pose, t_hoi=R @ self.t_hoi + t)

    def to_json(self) -> dict:
        return {
            "instance_id": self.instance_id,
            "body_model": self.body_model,
            "shape": self.shape.tolist(),
            "pose": self.pose.tolist(),
            "t_hoi": self.t_hoi.tolist(),
            "object_name": self.object_name,
            "R_rel": self.R_rel.tolist(),
            "t_rel": self.t_rel.tolist(),
            "gender": self.gender,
            "interaction": self.interaction,
            "source": self.source,
            "seed": int(self.seed),
        }

    @classmethod
    def from_json(cls, d: dict, *, where: str = "instance") -> HOIInstance:
        """Inverse of :meth:`to_json`; raises ValueError naming ``where`` and the bad field."""
        missing = [
            k
            for k in ("instance_id", "body_model", "shape", "pose", "t_hoi", "object_name", "R_rel", "t_rel")
            if k not in d
        ]
        if missing:
            raise ValueError(f"{where}: missing field(s) {missing}")
        shape = np.asarray(d["shape"], dtype=np.float64)
        if shape.ndim != 1:
            raise ValueError(f"{where}: field 'shape' must be a flat list, got shape {shape.shape}")
        return cls(
            instance_id=str(d["instance_id"]),
            body_model=str(d["body_model"]),
            shape=_arr(shape, shape.shape, "shape", where),
            pose=_arr(d["pose"], (22, 3, 3), "pose", where),
            t_hoi=_arr(d["t_hoi"], (3,), "t_hoi", where),
            object_name=str(d["object_name"]),
            R_rel=_arr(d["R_rel"], (3, 3), "R_rel", where),
            t_rel=_arr(d["t_rel"], (3,), "t_rel", where),
            gender=str(d.get("gender", "neutral")),
            interaction=str(d.get("interaction", "")),
            source=str(d.get("source", "")),
            seed=int(d.get("seed", 0)),
        )


def relative_object_pose(R_hoi, t_hoi, R_obj, t_obj) -> tuple[np.ndarray, np.ndarray]:
    """GT relative pose (docs/method.md §1): ``R_rel = R_hoiᵀ R_obj``, ``t_rel = R_hoiᵀ (t_obj − t_hoi)``."""
    R_hoi = np.asarray(R_hoi)
    return R_hoi.T @ np.asarray(R_obj), R_hoi.T @ (np.asarray(t_obj) - np.asarray(t_hoi))


def sample_seed(global_seed: int, *keys: int | str) -> int:
    """A per-sample seed from (global seed, sample id, …): independent of order, shard and resume."""
    ints = [int(global_seed)]
    for k in keys:
        if isinstance(k, str):
            ints.extend(k.encode())  # strings as their bytes, so ids like 'seq/frame' work too
            ints.append(0xFFFF)
        else:
            ints.append(int(k))
    return int(np.random.SeedSequence(ints).generate_state(1, dtype=np.uint64)[0] % (2**63))


def default_gender(body_model: str, gender: str | None = None) -> str:
    """The body-model gender used when none is given: male SMPL-H (as StackFLOW does), neutral otherwise.

    The one place this rule lives (docs/method.md §1; the official augmented data also treats gender as male).
    """
    if gender is not None:
        return gender
    return "male" if body_model == "smplh" else "neutral"


@dataclass(frozen=True)
class PosedBody:
    """A body posed for an instance, in the instance's frame.

    vertices (V, 3), joints (22, 3) float64 metres; ``output`` is the body model's own batch-of-one
    output (for regressors such as :func:`hoi.body.body25`).
    """

    vertices: np.ndarray
    joints: np.ndarray
    output: BodyOutput


def pose_body(body: BodyModel, inst: HOIInstance) -> PosedBody:
    """Pose ``body`` for ``inst``: ``V = R_hoi (V(β, θ) − J0) + t_hoi`` in the instance's frame.

    The model rotates about the rest pelvis J0, so its ``transl`` is ``t_hoi − J0``.
    """

    if inst.body_model != body.name:
        raise ValueError(f"instance {inst.instance_id}: body model {inst.body_model!r}, given {body.name!r}")
    # Copies: instance arrays may be read-only views, which torch.as_tensor would warn about.
    shape = torch.tensor(np.array(inst.shape)[None], dtype=body.dtype)
    with torch.no_grad():
        j0 = body.rest_pelvis(shape)[0].double().numpy()
        out = body(
            torch.tensor(np.array(inst.pose)[None], dtype=body.dtype),
            shape,
            torch.as_tensor((inst.t_hoi - j0)[None], dtype=body.dtype),
        )
    return PosedBody(out.vertices[0].double().numpy(), out.joints[0].double().numpy(), out)


def instance_from_annotation(
    ann, body: BodyModel, instance_id: str, *, source: str = "dataset"
) -> HOIInstance:
    """A BEHAVE / InterCap annotation (:class:`hoi.datasets.behave.HOIAnnotation`) → an instance in the
    annotation's **world** frame (``ann.R_wc``, ``ann.t_wc`` take it to the camera frame).

    The first 22 joints of ``ann.pose`` become rotation matrices; ``t_hoi = J0(β) + transl`` (smplx
    semantics: the model rotates about the rest pelvis); the object pose is made relative to the pelvis
    frame (docs/method.md §1). The gender is the annotation's.
    """

    pose_aa = torch.tensor(np.array(ann.pose, dtype=np.float64).reshape(-1, 3)[:22])
    pose = axis_angle_to_matrix(pose_aa).numpy()
    betas = np.asarray(ann.betas, dtype=np.float64)
    with torch.no_grad():
        j0 = body.rest_pelvis(torch.tensor(betas[None], dtype=body.dtype))[0].double().numpy()
    t_hoi = j0 + np.asarray(ann.transl, dtype=np.float64)
    R_obj, t_obj = np.asarray(ann.object_R, dtype=np.float64), np.asarray(ann.object_t, dtype=np.float64)
    R_rel, t_rel = relative_object_pose(pose[0], t_hoi, R_obj, t_obj)
    return HOIInstance(
        instance_id=instance_id,
        body_model=body.name,
        shape=betas,
        pose=pose,
        t_hoi=t_hoi,
        object_name=ann.object_name,
        R_rel=R_rel,
        t_rel=t_rel,
        gender=ann.gender,
        interaction="",
        source=source,
    )
