"""Training data sources named ``kind:PATH``: one list of samples each, in the camera frame, filtered.

Kinds:

* ``suite:DIR``: a dataset written by ``invoke render`` (:class:`hoi.datasets.suite.SuiteDataset`).
  ``DIR/split.json`` (``{"train": [ids], "test": [ids]}``) is used when present; otherwise each instance
  goes to ``test`` with probability ``test_fraction`` from a seed of (seed, instance id), so every
  view of an instance lands on the same side.
* ``official-aug:DIR``: StackFLOW's ``rendered_images/`` layout (:class:`OfficialAugDataset`); training
  data only (its ``test`` split is empty).
* ``behave:ROOT``: real BEHAVE frames, all Kinects, official ``split.json`` split; male SMPL-H body
  (spec §1), betas as the fit holds them. The full object mask is ``k<c>.obj_rend_full`` (full
  resolution) or StackFLOW's half-resolution ``object_coor_maps/…/k<c>.mask_full.jpg``.
* ``wds:PATH_OR_PATTERN``: WebDataset shards of a suite dataset (:mod:`train.wds_source`): the same
  samples, ids and split as the folder it came from; read by random access or streamed.
* ``intercap:ROOT``: real InterCap frames, six cameras, neutral SMPL-X, split from
  ``intercap_split`` (default ``ROOT/intercap_split.json``, StackFLOW's file: the split cannot be
  re-derived, datasets.md §2.6); full masks ``object_coor_maps/…/obj_full_mask/<frame>.jpg`` (half res).

A :class:`Sample` is one (source, instance, view) with its image and mask paths and the instance in
the camera frame. Samples below ``min_visible_ratio`` are dropped; a source left empty raises an error
that names the source, its count before filtering and the setting to change.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from hoi.instance import HOIInstance, sample_seed

__all__ = ["KINDS", "Sample", "Source", "load_source", "parse_source", "suite_split", "view_sample"]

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
    if kind == "wds":  # a folder, index.json, shard or shard pattern: checked by train.wds_source
        return kind, p
    if not p.exists():
        raise FileNotFoundError(f"data source {spec!r}: path {p} does not exist")
    return kind, p


def load_source(
    spec: str,
    role: Role,
    *,
    split: Literal["train", "test"] = "train",
    min_visible_ratio: float = 0.3,
    seed: int = 0,
    test_fraction: float = 0.1,
    body=None,
    intercap_split: Path | None = None,
    allow_empty: bool = False,
) -> Source:
    """Read, split and filter one source. ``body`` is the body model (needed by behave / intercap, and
    by official-aug files with smplx ``transl``). ``allow_empty``: return an empty source instead of
    raising (validation sets, where e.g. augmented data has no test split)."""
    if role not in ("real", "augmented"):
        raise ValueError(f"data source {spec!r}: role {role!r} must be 'real' or 'augmented'")
    if split not in ("train", "test"):
        raise ValueError(f"data source {spec!r}: split {split!r} must be 'train' or 'test'")
    kind, path = parse_source(spec)
    if kind == "suite":
        samples, templates, notes = _suite(spec, path, role, split, seed, test_fraction)
    elif kind == "official-aug":
        samples, templates, notes = _official(spec, path, role, split, body)
    elif kind == "behave":
        samples, templates, notes = _behave(spec, path, role, split, body)
    elif kind == "wds":
        from train.wds_source import wds_samples

        samples, templates, notes = wds_samples(spec, str(path), role, split, seed, test_fraction)
    else:
        samples, templates, notes = _intercap(spec, path, role, split, body, intercap_split)
    before = len(samples)
    kept = [s for s in samples if s.visible_ratio >= min_visible_ratio]
    if not kept and not allow_empty:
        why = (
            "it has no samples at all"
            if before == 0
            else f"all {before} have visible_ratio < {min_visible_ratio}"
        )
        raise ValueError(
            f"data source {spec!r} ({role}, split {split!r}): no samples after filtering; {before} before "
            f"the visible-ratio filter ({why}). Lower data.min_visible_ratio, check the split "
            f"(data.test_fraction / split.json), or drop the source."
        )
    return Source(spec, kind, path, role, split, kept, before, templates, notes)


# --- suite ---------------------------------------------------------------------------------------------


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


def _suite(spec, path, role, split, seed, test_fraction):
    from hoi.datasets.suite import SuiteDataset

    ds = SuiteDataset(path)
    ids = ds.instance_ids()
    chosen, note = suite_split(path, ids, split, seed, test_fraction)
    samples = []
    for key in ids:
        if key not in chosen:
            continue
        for v in ds.views(key):
            samples.append(
                view_sample(
                    spec,
                    role,
                    key,
                    v,
                    ds.view(key, v),
                    sample_id=f"{path.name}/{key}/k{v:02d}",
                    image=ds.view_path(key, v, "color"),
                    person_mask=ds.view_path(key, v, "person_mask"),
                    object_mask=ds.view_path(key, v, "object_mask_full"),
                )
            )
    try:
        templates = ds.templates()
    except FileNotFoundError:
        templates = None
    return samples, templates, [note]


# --- official augmented layout ----------------------------------------------------------------------------


def _official(spec, path, role, split, body):
    from hoi.datasets.suite import OfficialAugDataset

    ds = OfficialAugDataset(path, body=body)
    samples = []
    if split == "train":  # augmented data is training data only
        for key, v in ds.items():
            person, obj = ds.mask_paths(key, v)
            samples.append(
                view_sample(
                    spec,
                    role,
                    key,
                    v,
                    ds.view(key, v),
                    sample_id=f"{key}/k{v:02d}",
                    image=ds.image_path(key, v),
                    person_mask=person,
                    object_mask=obj,
                )
            )
    return samples, None, ["official augmented layout: visible ratio estimated from the masks"]


# --- real datasets --------------------------------------------------------------------------------------------


def _need_body(spec: str, body, name: str):
    if body is None:
        raise ValueError(
            f"data source {spec!r}: needs the {name} body model (pass body=, e.g. "
            f"build_body_model('{name}', model_dir=...)); the pelvis J0 depends on the shape"
        )
    if body.name != name:
        raise ValueError(f"data source {spec!r}: expects a {name} body model, got {body.name!r}")


def _visible_ratio(visible: Path | None, full: Path, full_scale: float) -> float:
    """|visible object mask| / |amodal mask| (both > 127), areas at full resolution; 1 without a visible mask."""
    import cv2

    if visible is None:
        return 1.0
    vis = cv2.imread(str(visible), cv2.IMREAD_GRAYSCALE)
    ful = cv2.imread(str(full), cv2.IMREAD_GRAYSCALE)
    if vis is None or ful is None:
        raise ValueError(f"cannot read mask {visible if vis is None else full}")
    area = float((ful > 127).sum()) * full_scale**2
    return float((vis > 127).sum()) / area if area > 0 else 0.0


def _camera_sample(spec, role, ann, body, sample_id, person, full, scale, visible, templates):
    from hoi.instance import instance_from_annotation

    inst = instance_from_annotation(ann, body, sample_id.replace("/", "_"), source=ann.dataset)
    inst = inst.in_frame(ann.R_wc, ann.t_wc)
    if ann.object_name not in templates:
        templates[ann.object_name] = ann.object_template
    return Sample(
        source=spec,
        role=role,
        instance_id=f"{ann.sequence}/{ann.frame}",
        view=int(ann.camera),
        sample_id=sample_id,
        image_path=Path(ann.image_path),
        person_mask_path=person,
        object_mask_path=full,
        instance=inst,
        K=np.asarray(ann.K, dtype=np.float64),
        width=int(ann.image_size[0]),
        height=int(ann.image_size[1]),
        visible_ratio=_visible_ratio(visible, full, scale),
        object_mask_scale=scale,
        body_key=f"{spec}|{ann.sequence}/{ann.frame}",
    )


def _mesh_templates(paths: dict[str, Path]):
    from hoi.templates import TemplateLibrary

    lib = TemplateLibrary(procedural_fallback=False)
    for name, p in paths.items():
        lib.add_mesh(name, p)
    return lib


def _behave(spec, path, role, split, body):
    from hoi.datasets.behave import BehaveDataset
    from hoi.datasets.masks import find_mask

    _need_body(spec, body, "smplh")
    ds = BehaveDataset(path)
    samples, templates, skipped = [], {}, 0
    for k in range(4):
        for ann in ds.annotations(split=split, camera=k, on_missing="skip"):
            person = find_mask(ds.person_mask_path(ann.sequence, ann.frame, k))
            full, scale = find_mask(ds.object_full_mask_path(ann.sequence, ann.frame, k)), 1.0
            if full is None:
                half = ds.full_mask_half_path(ann.sequence, ann.frame, k)
                full, scale = (half, 2.0) if half.is_file() else (None, 1.0)
            if person is None or full is None or ann.image_path is None or not ann.image_path.is_file():
                skipped += 1
                continue
            visible = find_mask(ds.object_mask_path(ann.sequence, ann.frame, k))
            sid = f"behave/{ann.img_id}"
            samples.append(
                _camera_sample(spec, role, ann, body, sid, person, full, scale, visible, templates)
            )
    notes = [f"official split.json ({split}), Kinects 0-3, male SMPL-H"]
    if skipped:
        notes.append(f"{skipped} frames skipped: no image, person mask or full object mask")
    return samples, _mesh_templates(templates), notes


def _intercap(spec, path, role, split, body, split_file):
    from hoi.datasets.intercap import InterCapDataset, parse_intercap_sequence

    _need_body(spec, body, "smplx")
    split_path = Path(split_file) if split_file is not None else path / "intercap_split.json"
    if not split_path.is_file():
        raise FileNotFoundError(
            f"data source {spec!r}: no InterCap split file {split_path}; the official split cannot be "
            "re-derived (datasets.md §2.6): put StackFLOW's intercap_split.json there or set data.intercap_split"
        )
    try:
        sequences = json.loads(split_path.read_text())[split]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{split_path}: expected {{'train': [...], 'test': [...]}} ({err})") from err
    ds = InterCapDataset(path)
    samples, templates, skipped = [], {}, 0
    for cam in range(1, 7):
        for ann in ds.annotations(sequences, camera=cam, on_missing="skip"):
            person = ds.person_mask_path(ann.sequence, cam, ann.frame)
            sub, obj, seg = parse_intercap_sequence(ann.sequence)
            parts = (f"{sub:02d}", f"{obj:02d}", f"Seg_{seg}", f"Frames_Cam{cam}", "obj_full_mask")
            full = Path(path, "object_coor_maps", *parts, f"{ann.frame}.jpg")
            if not person.is_file() or not full.is_file() or ann.image_path is None:
                skipped += 1
                continue
            sid = f"intercap/{ann.img_id}"
            samples.append(_camera_sample(spec, role, ann, body, sid, person, full, 2.0, None, templates))
    notes = [f"split {split_path.name} ({split}), cameras 1-6, neutral SMPL-X, no visible mask: ratio 1"]
    if skipped:
        notes.append(f"{skipped} frames skipped: no person mask or full object mask")
    return samples, _mesh_templates(templates), notes
