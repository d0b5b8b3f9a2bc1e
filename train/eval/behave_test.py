"""BEHAVE's official test split as evaluation samples (docs/method.md §8, docs/datasets.md §1 and §3).

Every (frame, Kinect) of the ``split.json`` test sequences with both fits, at 1 fps, by sequence, frame and
Kinect; the sample id is StackFLOW's image id (``3_3_chairwood_sit_003_1``). For each:

* the **ground truth** is the dataset's own fitted meshes, ``person/fit02/person_fit.ply`` (the gendered
  SMPL-H) and ``<object>/fit01/<object>_fit.ply``, brought into the camera frame, ``x_cam = R_wc x + t_wc``;
* the **network input** is the crop of the union of the person mask and the un-occluded object mask (the
  GT box, as the official protocol assumes it known), from the colour image;
* the **observations** are StackFLOW's derived files: the OpenPose JSON (``openpose/…/k<k>.color_keypoints.json``;
  a file with no person gives no keypoint term for that image, as OpenPose saw none) and the EPro-PnP pickle
  (``epro_pnp/…/k<k>.obj_coor.pkl``), with the person and visible object masks;
* the **visible ratio** is ``|visible object mask| / |un-occluded mask|`` at full resolution (the release's
  ``k<k>.obj_rend_full`` or StackFLOW's half-resolution ``object_coor_maps/…/k<k>.mask_full.jpg``).

A (frame, Kinect) without one of the files it needs is not evaluated and not silently dropped: it is listed
with the reason (:func:`behave_test_set`'s ``missing``), and the summary counts and lists it. The observation
files are needed only for the terms that read them (none for ``recipe none``, none of those ``without``
names).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from hoi.datasets.behave import BehaveDataset, HOIAnnotation
from hoi.datasets.masks import find_mask, read_image, read_mask
from hoi.templates import TemplateLibrary
from train.data.crop import hoi_box
from train.eval.observations import real_observations
from train.eval.samples import OBSERVATION_FILES, EvalConfig, EvalSample, crop_input

__all__ = ["BehaveTestSet", "behave_test_set"]


@dataclass(frozen=True)
class _Entry:
    ann: HOIAnnotation
    person: Path
    visible: Path
    full: Path
    full_scale: float
    keypoints: Path | None
    correspondences: Path | None
    person_mesh: Path
    object_mesh: Path


@dataclass(frozen=True)
class BehaveTestSet:
    """The evaluable samples (id → what to read) and the ones that are not (id → why), by sequence, frame and
    Kinect."""

    root: Path
    entries: dict[str, _Entry]
    missing: dict[str, str]
    templates: TemplateLibrary

    def sample_ids(self, limit: int | None = None) -> list[str]:
        ids = list(self.entries)
        return ids if limit is None else ids[:limit]

    def check(self, ids: list[str], cfg: EvalConfig) -> None:
        """Nothing to refuse: a sample that lacks a file is in :attr:`missing`, not in the ids."""

    def samples(self, object_names, cfg: EvalConfig, *, skip=frozenset(), ids=None) -> Iterator[EvalSample]:
        """:class:`train.eval.evaluate.EvalSample` of ``ids`` (default :meth:`sample_ids` with ``cfg.limit``)."""
        for sid in self.sample_ids(cfg.limit) if ids is None else ids:
            if sid not in skip:
                yield self.sample(sid, None, object_names, cfg)

    def sample(self, sid: str, body, object_names, cfg: EvalConfig) -> EvalSample:
        """One sample; ``body`` is unused (the ground truth is the fit meshes): the interface test sets share."""
        e = self.entries[sid]
        ann = e.ann
        if ann.object_name not in object_names:
            raise KeyError(
                f"{self.root}: {sid}: object {ann.object_name!r} is not in the model's {list(object_names)}"
            )
        person, full = read_mask(e.person), read_mask(e.full)
        box = hoi_box(person, full, object_scale=e.full_scale)
        inputs = crop_input(read_image(ann.image_path), box, ann.K, cfg)
        inputs["object_label"] = torch.tensor(list(object_names).index(ann.object_name))
        obs = real_observations(
            ann.K, keypoints=e.keypoints, correspondences=e.correspondences, person_mask=e.person,
            object_mask=e.visible, image_size=ann.image_size, allow_no_person=True,
        )  # fmt: skip
        tpl = self.templates.get(ann.object_name)
        gt_h, gt_hf = _camera_mesh(e.person_mesh, ann)
        gt_o, gt_of = _camera_mesh(e.object_mesh, ann)
        visible = float(read_mask(e.visible).sum()) / max(float(full.sum()) * e.full_scale**2, 1.0)
        return EvalSample(
            sample_id=sid, object_name=ann.object_name, inputs=inputs, observations=obs, gt_human=gt_h,
            gt_object=gt_o, object_vertices=tpl.vertices, object_faces=tpl.faces, visible_ratio=visible,
            image_path=str(ann.image_path), gt_human_faces=gt_hf, gt_object_faces=gt_of,
        )  # fmt: skip


def behave_test_set(root: str | Path, cfg: EvalConfig) -> BehaveTestSet:
    """The test split of the BEHAVE root ``root``: what each (frame, Kinect) reads, and what is missing
    (the observation files ``cfg`` does without are not needed)."""
    ds = BehaveDataset(root)
    entries: dict[str, _Entry] = {}
    missing: dict[str, str] = {}
    templates = TemplateLibrary(procedural_fallback=False)
    anns = [a for k in range(4) for a in ds.annotations(split="test", camera=k, on_missing="skip")]
    for ann in sorted(anns, key=lambda a: (a.sequence, a.frame, a.camera)):
        templates.add_mesh(ann.object_name, ann.object_template)
        entry, why = _entry(ds, ann, cfg)
        if entry is None:
            missing[ann.img_id] = why
        else:
            entries[ann.img_id] = entry
    if not entries and not missing:
        raise ValueError(f"behave root {ds.root}: the test split has no frame with both fits")
    if not entries:  # an evaluation of nothing: say why, before any output is written
        sid, why = next(iter(missing.items()))
        raise FileNotFoundError(
            f"behave root {ds.root}: none of the {len(missing)} test samples has every file it needs (first: "
            f"{sid}: {why}); the README's BEHAVE section lists the layout"
        )
    return BehaveTestSet(ds.root, entries, missing, templates)


def _entry(ds: BehaveDataset, ann: HOIAnnotation, cfg: EvalConfig) -> tuple[_Entry | None, str]:
    seq, frame, k = ann.sequence, ann.frame, ann.camera
    person, visible = (
        find_mask(ds.person_mask_path(seq, frame, k)),
        find_mask(ds.object_mask_path(seq, frame, k)),
    )
    full, scale = find_mask(ds.object_full_mask_path(seq, frame, k)), 1.0
    if full is None and ds.full_mask_half_path(seq, frame, k).is_file():
        full, scale = ds.full_mask_half_path(seq, frame, k), 2.0
    files = {"keypoints": ds.openpose_path(seq, frame, k), "correspondences": ds.epropnp_path(seq, frame, k)}
    # the network mode (recipe none) reads no observation
    used = [] if cfg.recipe == "none" else [t for t in OBSERVATION_FILES if t not in cfg.without]
    needed = {
        "colour image": ann.image_path if ann.image_path is not None and ann.image_path.is_file() else None,
        "person mask": person,
        "visible object mask": visible,
        "un-occluded object mask": full,
        "person fit mesh": _existing(ds.person_fit_mesh_path(seq, frame)),
        "object fit mesh": _existing(ds.object_fit_mesh_path(seq, frame)),
        **{f"{t} file": (p if p.is_file() else None) for t, p in files.items() if t in used},
    }
    absent = [name for name, p in needed.items() if p is None]
    if absent:
        return None, "no " + ", no ".join(absent)
    use = {t: (files[t] if t in used else None) for t in OBSERVATION_FILES}
    meshes = needed["person fit mesh"], needed["object fit mesh"]
    return _Entry(ann, person, visible, full, scale, use["keypoints"], use["correspondences"], *meshes), ""


def _existing(path: Path | None) -> Path | None:
    return path if path is not None and path.is_file() else None


def _camera_mesh(path: Path, ann: HOIAnnotation) -> tuple[np.ndarray, np.ndarray]:
    """A fitted mesh (world frame) in the camera frame: vertices (V, 3) metres, faces (F, 3)."""
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises several types for broken files
        raise ValueError(f"{path}: cannot read mesh ({type(err).__name__}: {err})") from err
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all() or len(mesh.faces) == 0:
        raise ValueError(f"{path}: not a mesh of finite (V, 3) vertices with faces")
    return v @ np.asarray(ann.R_wc).T + np.asarray(ann.t_wc), np.asarray(mesh.faces, dtype=np.int64)
