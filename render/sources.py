"""Where HOI instances come from: ``synthetic`` (embedded), ``behave``, ``intercap`` or ``dataset``.

Each source yields ``(index, instance_id)`` keys cheaply and builds the instance for a key on
demand, so shards and resumes skip work without building what they skip. Real-data instances are
brought into the renderer's world frame (y up, floor at y = 0): BEHAVE and InterCap world frames are
OpenCV camera frames (y down), so they are turned 180° about x and lowered onto the floor.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
import torch

from hoi.body.base import BodyModel
from hoi.datasets.behave import HOIAnnotation
from hoi.instance import HOIInstance, relative_object_pose
from hoi.rotations import axis_angle_to_matrix

__all__ = ["InstanceSource", "build_source"]

SourceName = Literal["synthetic", "behave", "intercap", "dataset"]
_Y_UP = np.diag([1.0, -1.0, -1.0])  # OpenCV (y down) world → y-up world


class InstanceSource(Protocol):
    def keys(self) -> list[str]: ...

    def instance(self, key: str) -> tuple[HOIInstance, dict]: ...


class SyntheticSource:
    def __init__(self, body: BodyModel, count: int, seed: int, cfg):
        from render.synthetic import SyntheticGenerator

        self.count = count
        self.generator = SyntheticGenerator(body, cfg, seed=seed)

    def keys(self) -> list[str]:
        return [f"{i:06d}" for i in range(self.count)]

    def instance(self, key: str) -> tuple[HOIInstance, dict]:
        return self.generator.generate(int(key))


def annotation_to_instance(ann: HOIAnnotation, body: BodyModel, instance_id: str) -> HOIInstance:
    """A dataset annotation (world frame, y down) → an instance in the y-up, floor-at-0 render world."""
    pose_aa = torch.tensor(np.array(ann.pose).reshape(-1, 3)[:22], dtype=torch.float64)
    pose = axis_angle_to_matrix(pose_aa).numpy()
    betas = torch.tensor(np.array(ann.betas)[None], dtype=body.dtype)
    j0 = body.rest_pelvis(betas)[0].double().numpy()
    t_hoi = j0 + np.asarray(ann.transl, dtype=np.float64)  # smplx transl semantics: pelvis = J0 + transl
    R_obj, t_obj = np.asarray(ann.object_R, dtype=np.float64), np.asarray(ann.object_t, dtype=np.float64)
    R_rel, t_rel = relative_object_pose(pose[0], t_hoi, R_obj, t_obj)
    pose[0] = _Y_UP @ pose[0]
    inst = HOIInstance(
        instance_id=instance_id,
        body_model=body.name,
        shape=np.asarray(ann.betas, dtype=np.float64),
        pose=pose,
        t_hoi=_Y_UP @ t_hoi,
        object_name=ann.object_name,
        R_rel=R_rel,
        t_rel=t_rel,
        gender=ann.gender,
        interaction="",
        source="dataset",
    )
    with torch.no_grad():
        out = body(
            torch.as_tensor(inst.pose[None], dtype=body.dtype),
            betas,
            torch.as_tensor((inst.t_hoi - j0)[None], dtype=body.dtype),
        )
    floor = float(out.vertices[0, :, 1].min())
    return HOIInstance(**{**inst.__dict__, "t_hoi": inst.t_hoi - np.array([0.0, floor, 0.0])})


class AnnotationSource:
    """BEHAVE or InterCap annotations (one instance per annotated frame, camera-independent)."""

    def __init__(self, name: str, root: Path, body: BodyModel, split: str | None, count: int | None):
        if name == "behave":
            from hoi.datasets.behave import BehaveDataset

            anns = BehaveDataset(root).annotations(split=split, camera=1, on_missing="skip")
        else:
            from hoi.datasets.intercap import InterCapDataset

            anns = InterCapDataset(root).annotations(camera=1)
        self.body = body
        self.anns: dict[str, HOIAnnotation] = {}
        for ann in anns:
            key = ann.img_id.replace("/", "_")
            self.anns[key] = ann
            if count is not None and len(self.anns) >= count:
                break
        if not self.anns:
            raise ValueError(f"{name} root {root}: no annotated frames found")

    def keys(self) -> list[str]:
        return list(self.anns)

    def instance(self, key: str) -> tuple[HOIInstance, dict]:
        return annotation_to_instance(self.anns[key], self.body, key), {}


class DatasetSource:
    """Instances of a dataset this suite wrote (``manifest.jsonl`` + ``<id>/instance.json``)."""

    def __init__(self, root: Path, count: int | None):
        manifest = Path(root) / "manifest.jsonl"
        if not manifest.is_file():
            raise FileNotFoundError(f"{manifest}: not a dataset written by `invoke render` (no manifest)")
        ids = []
        for n, line in enumerate(manifest.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                ids.append(json.loads(line)["instance_id"])
            except (json.JSONDecodeError, KeyError) as err:
                raise ValueError(f"{manifest}:{n}: field 'instance_id' unreadable ({err})") from err
        self.root = Path(root)
        self.ids = ids[:count] if count else ids

    def keys(self) -> list[str]:
        return list(self.ids)

    def instance(self, key: str) -> tuple[HOIInstance, dict]:
        path = self.root / key / "instance.json"
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{path}: unreadable instance file ({err})") from err
        return HOIInstance.from_json(data["instance"], where=str(path)), {}


def build_source(
    name: str,
    *,
    body: BodyModel,
    root: Path | None,
    count: int | None,
    seed: int,
    synthetic_cfg,
    split: str | None = None,
) -> InstanceSource:
    """The named source. Unknown names raise with the valid ones."""
    if name == "synthetic":
        return SyntheticSource(body, count or 8, seed, synthetic_cfg)
    if name in ("behave", "intercap", "dataset"):
        if root is None:
            raise ValueError(f"source {name!r} needs --root PATH")
        if not Path(root).exists():
            raise FileNotFoundError(f"--root {root} does not exist")
        if name == "dataset":
            return DatasetSource(Path(root), count)
        return AnnotationSource(name, Path(root), body, split, count)
    raise ValueError(f"unknown source {name!r}; choose from synthetic, behave, intercap, dataset")


def iter_shard(keys: list[str], shard: tuple[int, int]) -> Iterator[str]:
    """Keys of shard I of N (round robin, by position), for any batch scheduler."""
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard must be I/N with 0 <= I < N, got {i}/{n}")
    return (k for pos, k in enumerate(keys) if pos % n == i)
