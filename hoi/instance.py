"""The HOI instance (spec §1) and how it composes into a frame.

An instance holds the body model name, shape, pose (22 rotations: [0] the global orientation
``R_hoi``, [1:] the 21 body joints), the pelvis position ``t_hoi``, the object name and the object
pose ``(R_rel, t_rel)`` relative to the pelvis frame (origin at the pelvis J0 of the body posed with
identity global orientation and zero translation, axes of the canonical body frame).

Composition in any frame F where the body has orientation ``R_hoi`` and pelvis ``t_hoi``:
``V_F = R_hoi (V(β, θ) − J0) + t_hoi``, ``R_obj = R_hoi R_rel``, ``t_obj = R_hoi t_rel + t_hoi``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["HOIInstance", "relative_object_pose", "sample_seed"]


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
    """GT relative pose (spec §1): ``R_rel = R_hoiᵀ R_obj``, ``t_rel = R_hoiᵀ (t_obj − t_hoi)``."""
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
