"""Where HOI instances come from: ``synthetic`` (embedded), ``behave``, ``intercap`` or ``dataset``.

Each source yields ``(index, instance_id)`` keys cheaply and builds the instance for a key on
demand, so shards and resumes skip work without building what they skip. Real-data instances are
brought into the renderer's world frame (y up, floor at y = 0): BEHAVE and InterCap world frames are
OpenCV camera frames (y down), so they are turned 180° about x and lowered onto the floor.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

from hoi.body.base import BodyModel
from hoi.datasets.behave import BehaveDataset, HOIAnnotation
from hoi.datasets.intercap import InterCapDataset
from hoi.datasets.suite import SuiteDataset, validate_instance_id
from hoi.instance import HOIInstance, instance_from_annotation, pose_body
from hoi.templates import TemplateLibrary
from render.synthetic import SyntheticGenerator

__all__ = ["InstanceSource", "annotation_to_instance", "build_source"]

SourceName = Literal["synthetic", "behave", "intercap", "dataset"]
_Y_UP = np.diag([1.0, -1.0, -1.0])  # OpenCV (y down) world → y-up world


class InstanceSource(Protocol):
    def keys(self) -> list[str]: ...

    def instance(self, key: str) -> tuple[HOIInstance, dict]: ...

    def templates(self) -> TemplateLibrary: ...


class SyntheticSource:
    def __init__(self, body: BodyModel, count: int, seed: int, cfg, first: int = 0):

        self.count, self.first = count, first  # ids first … first + count - 1 (disjoint sets)
        self.generator = SyntheticGenerator(body, cfg, seed=seed)

    def keys(self) -> list[str]:
        return [f"{i:06d}" for i in range(self.first, self.first + self.count)]

    def instance(self, key: str) -> tuple[HOIInstance, dict]:
        return self.generator.generate(int(key))

    def templates(self) -> TemplateLibrary:
        return self.generator.templates  # shared: each procedural mesh is built once per process


def annotation_to_instance(ann: HOIAnnotation, body: BodyModel, instance_id: str) -> HOIInstance:
    """A dataset annotation → an instance in the y-up, floor-at-0 render world.

    :func:`hoi.instance.instance_from_annotation` gives it in the dataset's world frame (an OpenCV
    camera frame, y down); here it is turned 180° about x and lowered so its lowest vertex is at y = 0.
    """
    inst = instance_from_annotation(ann, body, instance_id, source="dataset")
    pose = inst.pose.copy()
    pose[0] = _Y_UP @ pose[0]
    inst = HOIInstance(**{**inst.__dict__, "pose": pose, "t_hoi": _Y_UP @ inst.t_hoi})
    floor = float(pose_body(body, inst).vertices[:, 1].min())
    return HOIInstance(**{**inst.__dict__, "t_hoi": inst.t_hoi - np.array([0.0, floor, 0.0])})


class AnnotationSource:
    """BEHAVE or InterCap annotations (one instance per annotated frame, camera-independent)."""

    def __init__(self, name: str, root: Path, body: BodyModel, split: str | None, count: int | None):
        if name == "behave":
            anns = BehaveDataset(root).annotations(split=split, camera=1, on_missing="skip")
        else:
            anns = InterCapDataset(root).annotations(camera=1)
        self.body = body
        self.anns: dict[str, HOIAnnotation] = {}
        self._templates = TemplateLibrary(procedural_fallback=False)
        for ann in anns:
            key = validate_instance_id(ann.img_id.replace("/", "_"), where=f"{name} root {root}: image id")
            self.anns[key] = ann
            # The dataset's own scan for every object: a re-render of the output gets the same mesh.
            self._templates.add_mesh(ann.object_name, ann.object_template)
            if count is not None and len(self.anns) >= count:
                break
        if not self.anns:
            raise ValueError(f"{name} root {root}: no annotated frames found")

    def keys(self) -> list[str]:
        return list(self.anns)

    def instance(self, key: str) -> tuple[HOIInstance, dict]:
        return annotation_to_instance(self.anns[key], self.body, key), {}

    def templates(self) -> TemplateLibrary:
        return self._templates


class DatasetSource:
    """Instances of a dataset this suite wrote, read through :class:`hoi.datasets.suite.SuiteDataset`."""

    def __init__(self, root: Path, count: int | None):
        self.dataset = SuiteDataset(root)
        ids = self.dataset.instance_ids()
        self.ids = ids[:count] if count else ids
        self._templates = self.dataset.templates()

    def keys(self) -> list[str]:
        return list(self.ids)

    def instance(self, key: str) -> tuple[HOIInstance, dict]:
        return self.dataset.instance(key), {}

    def templates(self) -> TemplateLibrary:
        return self._templates


def build_source(
    name: str,
    *,
    body: BodyModel,
    root: Path | None,
    count: int | None,
    seed: int,
    synthetic_cfg,
    split: str | None = None,
    first: int = 0,
) -> InstanceSource:
    """The named source. Unknown names raise with the valid ones."""
    if name == "synthetic":
        return SyntheticSource(body, count or 8, seed, synthetic_cfg, first)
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
