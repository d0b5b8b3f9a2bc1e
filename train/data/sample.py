"""One training sample (:class:`Sample`: a source, an instance, a view, in the camera frame), a source's
sample list (:class:`Source`), and the rules every reader shares: ``kind:PATH`` specs and the suite
dataset's train / test split.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from hoi.instance import HOIInstance, sample_seed

KINDS = ("suite", "official-aug", "behave", "intercap", "wds")


Role = Literal["real", "augmented"]


@dataclass(frozen=True, eq=False)
class Sample:
    """One training view.

    instance: camera frame (pose[0] = R_hoi camera, t_hoi = camera pelvis). K (3, 3) full-image pixels.
    object_mask_path: the **amodal** (full) object mask; ``object_mask_scale`` = 2 when it is stored at
    half resolution. hoi_box: inclusive xyxy pixels when the source knows it, else None (from the masks).
    body_key: samples sharing it share shape and body pose (root-relative joints are computed once).
    """

    source: str
    role: Role
    instance_id: str
    view: int
    sample_id: str
    image_path: Path
    person_mask_path: Path
    object_mask_path: Path
    instance: HOIInstance
    K: np.ndarray
    width: int
    height: int
    visible_ratio: float
    object_mask_scale: float = 1.0
    hoi_box: tuple[float, float, float, float] | None = None
    body_key: str = ""


@dataclass
class Source:
    """A loaded source: its samples after filtering, and what the filter did (for ``describe_mix``)."""

    spec: str
    kind: str
    path: Path
    role: Role
    split: str
    samples: list[Sample]
    before_filter: int
    templates: object = None  # name -> ObjectTemplate (a TemplateLibrary or a dict-like); None: procedural
    notes: list[str] = field(default_factory=list)

    def describe(self) -> dict:
        return {
            "spec": self.spec,
            "kind": self.kind,
            "role": self.role,
            "split": self.split,
            "samples": len(self.samples),
            "before_filter": self.before_filter,
            "instances": len({s.instance_id for s in self.samples}),
            "notes": list(self.notes),
        }


def parse_source(spec: str) -> tuple[str, Path]:
    """``"kind:PATH"`` → (kind, path). Unknown kinds and missing paths raise, naming the spec."""
    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(f"data source {spec!r}: expected 'kind:PATH' with kind one of {list(KINDS)}")
    kind, path = spec.split(":", 1)
    if kind not in KINDS:
        raise ValueError(f"data source {spec!r}: unknown kind {kind!r}; choose from {list(KINDS)}")
    if not path:
        raise ValueError(f"data source {spec!r}: empty path")
    p = Path(path).expanduser()
    if kind == "wds":  # a folder, index.json, shard or shard pattern: checked by train.data.wds
        return kind, p
    if not p.exists():
        raise FileNotFoundError(f"data source {spec!r}: path {p} does not exist")
    return kind, p


def suite_split(path: Path, ids: list[str], split: str, seed: int, test_fraction: float) -> tuple[set, str]:
    """(the ids of ``split``, how it was chosen) for a suite dataset at ``path`` with instances ``ids``.

    ``path/split.json`` when present; otherwise a per-instance coin from (seed, id) with probability
    ``test_fraction`` of ``test``. The one rule the trainer, ``invoke pca`` and the shard reader share.
    """
    split_file = path / "split.json"
    if split_file.is_file():
        try:
            data = json.loads(split_file.read_text())
            chosen = data[split]
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise ValueError(f"{split_file}: expected {{'train': [ids], 'test': [ids]}} ({err})") from err
        if not isinstance(chosen, list):
            raise ValueError(f"{split_file}: field {split!r} must be a list of instance ids")
        return set(map(str, chosen)), f"split from {split_file.name}"
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"data.test_fraction must be in [0, 1), got {test_fraction}")
    # A per-instance coin from (seed, id): the split does not change when instances are added.
    test = {k for k in ids if sample_seed(seed, "split", k) / 2**63 < test_fraction}
    chosen = test if split == "test" else set(ids) - test
    return chosen, f"seeded split by instance (seed {seed}, test_fraction {test_fraction})"


def view_sample(
    spec: str,
    role: Role,
    key: str,
    view: int,
    ann,
    *,
    sample_id: str,
    image: Path,
    person_mask: Path,
    object_mask: Path,
) -> Sample:
    """A :class:`Sample` from one suite-contract view (:class:`hoi.datasets.suite.ViewAnnotation`, camera
    frame); ``object_mask`` is the amodal mask at full resolution."""
    return Sample(
        source=spec,
        role=role,
        instance_id=key,
        view=view,
        sample_id=sample_id,
        image_path=image,
        person_mask_path=person_mask,
        object_mask_path=object_mask,
        instance=ann.instance,
        K=np.asarray(ann.K, dtype=np.float64),
        width=int(ann.width),
        height=int(ann.height),
        visible_ratio=float(ann.visible_ratio),
        hoi_box=None if ann.hoi_box is None else tuple(float(b) for b in ann.hoi_box),
        body_key=f"{spec}|{key}",
    )
