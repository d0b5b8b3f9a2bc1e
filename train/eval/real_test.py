"""A real dataset's official test split as evaluation samples: what the BEHAVE, InterCap and BEHAVE-Ext test sets
share (docs/method.md §8).

Each (frame, camera) of the split is an :class:`RealEntry`, the files it reads:

* the **ground truth** is the dataset's fitted meshes (world frame), brought into the camera frame,
  ``x_cam = R_wc x + t_wc``; where a dataset ships parameters only (BEHAVE-Ext), the body its test set
  poses from them (``body_gt``) and the template under the object's pose;
* the **network input** is the crop of the union of the person mask and the un-occluded object mask (the GT
  box, as the official protocol assumes it known), from the colour image;
* the **observations** are StackFLOW's OpenPose JSON and EPro-PnP pickle, with the person mask and the visible
  object mask: the dataset's own, or, where it ships none (InterCap, BEHAVE-Ext), the un-occluded mask less
  the person;
* the **visible ratio** is ``|visible object| / |un-occluded object|`` at full resolution, which for the
  derived visible mask is InterCap's and BEHAVE-Ext's ``1 − |amodal ∩ person| / |amodal|``.

A (frame, camera) without one of the files it needs is not evaluated and not silently dropped:
:func:`real_test_set` lists it with the reason (``missing``), and the summary counts and lists it. The
observation files are needed only for the terms that read them (none for ``recipe none``, none of those
``without`` names).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh

from hoi.datasets.behave import HOIAnnotation
from hoi.datasets.masks import amodal_and_visible, read_image, read_mask, visible_ratio
from hoi.templates import TemplateLibrary
from train.data.crop import hoi_box
from train.eval.keypoints import LazyBody25Detector
from train.eval.observations import real_observations
from train.eval.samples import OBSERVATION_FILES, EvalConfig, EvalSample, crop_input, file_terms, used_terms

__all__ = ["RealEntry", "RealTestSet", "needed_files", "real_test_set"]


@dataclass(frozen=True)
class RealEntry:
    """What one (frame, camera) of a real test split reads."""

    ann: HOIAnnotation
    person: Path  # person mask, full resolution
    full: Path  # un-occluded (amodal) object mask, at full or (StackFLOW's) half resolution
    visible: Path | None  # the dataset's visible object mask; None: the un-occluded mask less the person
    keypoints: Path | None  # OpenPose JSON (None: the term is not used)
    correspondences: Path | None  # EPro-PnP pickle (None: the term is not used)
    person_mesh: Path | None  # the fitted body mesh, world frame (None: the test set's body_gt)
    object_mesh: Path | None  # the fitted object mesh, world frame (None: the template under the GT pose)


@dataclass(frozen=True)
class RealTestSet:
    """The evaluable samples (id → what to read) and the ones that are not (id → why), in split order;
    ``kind`` is the data kind (``behave``, ``intercap``, ``behave-ext``). ``body_gt``: the ground-truth body
    of an annotation (camera-frame vertices (V, 3) metres, faces (F, 3)) where the dataset ships no fit mesh."""

    kind: str
    root: Path
    entries: dict[str, RealEntry]
    missing: dict[str, str]
    templates: TemplateLibrary
    # the keypoint detector of ``keypoints: detect`` (BGR image, box → BODY_25 (25, 3) pixels), started on first use
    detector: LazyBody25Detector = field(default_factory=LazyBody25Detector, repr=False, compare=False)
    body_gt: Callable[[HOIAnnotation], tuple[np.ndarray, np.ndarray]] | None = field(default=None, repr=False)

    @property
    def name(self) -> str:
        """``kind:ROOT``, what ``eval_config.json`` records (a resume into another test set is refused)."""
        return f"{self.kind}:{Path(self.root).resolve()}"

    def sample_ids(self, limit: int | None = None) -> list[str]:
        ids = list(self.entries)
        return ids if limit is None else ids[:limit]

    def check(self, ids: list[str], cfg: EvalConfig) -> None:
        """Nothing to refuse: a sample that lacks a file is in :attr:`missing`, not in the ids."""

    def samples(self, object_names, cfg: EvalConfig, *, skip=frozenset(), ids=None) -> Iterator[EvalSample]:
        """:class:`train.eval.samples.EvalSample` of ``ids`` (default :meth:`sample_ids` with ``cfg.limit``)."""
        for sid in self.sample_ids(cfg.limit) if ids is None else ids:
            if sid not in skip:
                yield self.sample(sid, None, object_names, cfg)

    def sample(self, sid: str, body, object_names, cfg: EvalConfig) -> EvalSample:
        """One sample; ``body`` (the model's) is unused, the ground truth being the dataset's: the interface
        test sets share."""
        e = self.entries[sid]
        ann = e.ann
        if ann.object_name not in object_names:
            raise KeyError(
                f"{self.root}: {sid}: object {ann.object_name!r} is not in the model's {list(object_names)}"
            )
        person, full = read_mask(e.person), read_mask(e.full)
        scale = person.shape[1] / full.shape[1]  # 1 for a full-resolution amodal mask, 2 for StackFLOW's
        shipped = None if e.visible is None else read_mask(e.visible)
        amodal, visible = amodal_and_visible(
            full, scale, person.shape, visible=shipped, person=person, source=e.full
        )
        box = hoi_box(person, full, object_scale=scale)
        image = read_image(ann.image_path)
        inputs = crop_input(image, box, ann.K, cfg)
        inputs["object_label"] = torch.tensor(list(object_names).index(ann.object_name))
        keypoints = e.keypoints
        if cfg.keypoints == "detect" and "keypoints" in used_terms(cfg):  # inside the GT box, as OpenPose ran
            keypoints = self.detector(image[:, :, ::-1], box=box)
        obs = real_observations(
            ann.K, keypoints=keypoints, correspondences=e.correspondences, person_mask=e.person,
            object_mask=visible if e.visible is None else e.visible, image_size=ann.image_size,
            allow_no_person=True,
        )  # fmt: skip
        tpl = self.templates.get(ann.object_name)
        gt_h, gt_hf, gt_o, gt_of = self._ground_truth(e, tpl)
        return EvalSample(
            sample_id=sid, object_name=ann.object_name, inputs=inputs, observations=obs, gt_human=gt_h,
            gt_object=gt_o, object_vertices=tpl.vertices, object_faces=tpl.faces,
            visible_ratio=visible_ratio(visible, amodal), image_path=str(ann.image_path), gt_human_faces=gt_hf,
            gt_object_faces=gt_of,
        )  # fmt: skip

    def _ground_truth(
        self, e: RealEntry, tpl
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """(body vertices (V, 3), faces (F, 3), object vertices (Vo, 3), faces or None for the template's),
        camera frame, metres."""
        if e.person_mesh is not None:
            gt_h, gt_hf = _camera_mesh(e.person_mesh, e.ann)
        elif self.body_gt is not None:
            gt_h, gt_hf = self.body_gt(e.ann)
        else:
            raise ValueError(f"{self.root}: {e.ann.img_id}: no person fit mesh and no body to pose its fit")
        if e.object_mesh is not None:
            gt_o, gt_of = _camera_mesh(e.object_mesh, e.ann)
        else:  # the centred template under the GT pose, with its own faces
            R, t = e.ann.object_in_camera()
            gt_o, gt_of = tpl.vertices @ R.T + t, None
        return gt_h, gt_hf, gt_o, gt_of


Entry = Callable[[HOIAnnotation], tuple[RealEntry | None, str]]


def real_test_set(
    kind: str,
    root: Path,
    annotations: Iterable[HOIAnnotation],
    entry: Entry,
    absent: dict[str, str] | None = None,
    body_gt: Callable[[HOIAnnotation], tuple[np.ndarray, np.ndarray]] | None = None,
) -> RealTestSet:
    """The test set of ``annotations`` (in the order given), each made a :class:`RealEntry` by ``entry`` or
    listed as missing with its reason; ``absent``: what of the split is not on disk at all (listed first);
    ``body_gt``: see :class:`RealTestSet`. A split with no sample, or none with every file it needs, is an
    error that names the first and why (before any output is written)."""
    entries: dict[str, RealEntry] = {}
    missing: dict[str, str] = dict(absent or {})
    templates = TemplateLibrary(procedural_fallback=False)
    for ann in annotations:
        templates.add_mesh(ann.object_name, ann.object_template)
        found, why = entry(ann)
        if found is None:
            missing[ann.img_id] = why
        else:
            entries[ann.img_id] = found
    if not entries and not missing:
        raise ValueError(f"{kind} root {root}: the test split has no frame with both fits")
    if not entries:  # an evaluation of nothing: say why
        sid, why = next(iter(missing.items()))
        raise FileNotFoundError(
            f"{kind} root {root}: none of the {len(missing)} test samples has every file it needs (first: "
            f"{sid}: {why}); {_LAYOUT_DOC.get(kind, kind)} lists the layout"
        )
    return RealTestSet(kind, root, entries, missing, templates, body_gt=body_gt)


_LAYOUT_DOC = {
    "behave": "the README's BEHAVE section",
    "intercap": "the README's InterCap section",
    "behave-ext": "docs/evaluation.md's BEHAVE-Ext paragraph",
}


def needed_files(
    ann: HOIAnnotation, cfg: EvalConfig, masks: dict[str, Path | None], meshes: dict[str, Path],
    observations: dict[str, Path],
) -> tuple[dict[str, Path | None], str]:  # fmt: skip
    """(the observation file of each term, or None where the term is unused; the reason the sample cannot be
    evaluated, empty when it can). ``masks``: found mask files (None: not found) by name; ``meshes``: the fit
    meshes by name; ``observations``: the file each term would read."""
    used = file_terms(cfg)
    needed = {
        "colour image": ann.image_path if ann.image_path is not None and ann.image_path.is_file() else None,
        **masks,
        **{name: (p if p is not None and p.is_file() else None) for name, p in meshes.items()},
        **{f"{t} file": (p if p.is_file() else None) for t, p in observations.items() if t in used},
    }
    absent = [name for name, p in needed.items() if p is None]
    use = {t: (observations[t] if t in used else None) for t in OBSERVATION_FILES}
    return use, ("no " + ", no ".join(absent) if absent else "")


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
