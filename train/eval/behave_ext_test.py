"""BEHAVE-Ext's test keyframes as evaluation samples (docs/method.md §8, docs/datasets.md §1.12 and §3).

The images of ``behave-split-30fps-keyframes.pkl['test']`` (at the root, or ``cfg.split_file``), one (sequence,
frame, Kinect) each as StackFLOW's frame evaluation takes them, sorted by sequence, frame and Kinect; a second-part sequence of
:data:`hoi.datasets.behave_ext.MERGED_SEQUENCES` is read as its parent. The sample id is StackFLOW's 30 fps
image id (``3_3_chairwood_sit_003.033_1``). What each reads (:mod:`train.eval.real_test` says how it is used):

* the ground truth: BEHAVE-Ext ships no fit meshes, so the body is the **gendered** SMPL-H (``info.json`` or the
  subject table) posed by the frame's npz row, and the object the centred template under the row's pose,
  both brought into the Kinect's frame as the 1 fps fits are; the SMPL-H files come from ``cfg.body_model_dir``
  (``smplh/SMPLH_MALE.npz`` and ``SMPLH_FEMALE.npz``);
* the masks: StackFLOW's person mask ``person_mask/…/k<k>.person_mask.jpg`` (or the release's 30 fps mask in the
  frame folder) and its half-resolution un-occluded object mask ``object_coor_maps_extend/…/k<k>.mask_full.jpg``.
  There is no visible object mask: the visible object is the un-occluded mask less the person, and the visible
  ratio ``1 − |amodal ∩ person| / |amodal|``;
* the observations: StackFLOW's ``openpose_extend/…/k<k>.color_keypoints.json`` and
  ``epro_pnp_extend/…/k<k>.obj_coor.pkl``.

A keyframe without parameters (a video frame the npz files do not list), images, masks or the observation files
of the terms that run is listed with the reason, not dropped.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from hoi.body import build_body_model
from hoi.body.smplx_body import resolve_model_file
from hoi.datasets.behave import HOIAnnotation
from hoi.datasets.behave_ext import BehaveExtDataset
from hoi.datasets.masks import find_mask
from hoi.instance import instance_from_annotation, pose_body
from train.eval.real_test import RealEntry, RealTestSet, needed_files, real_test_set
from train.eval.samples import EvalConfig

__all__ = ["GenderedSMPLH", "behave_ext_test_set"]


class GenderedSMPLH:
    """The ground-truth body of a BEHAVE-Ext annotation: SMPL-H of the annotation's gender from ``model_dir``,
    one model per gender built on first use. Called with an annotation, it gives the camera-frame vertices
    (6890, 3) metres and the faces (13776, 3)."""

    def __init__(self, model_dir: str | Path | None, genders, *, where: str) -> None:
        if model_dir is None:
            raise ValueError(
                f"{where}: the ground truth is the gendered SMPL-H posed by the 30 fps parameters; give "
                "--body-model-dir DIR holding smplh/SMPLH_MALE.npz and smplh/SMPLH_FEMALE.npz"
            )
        self.model_dir = Path(model_dir)
        for gender in sorted(set(genders)):  # a missing file is named now, before anything is written
            resolve_model_file("smplh", self.model_dir, gender)
        self._bodies: dict[str, object] = {}

    def body(self, gender: str):
        if gender not in self._bodies:
            self._bodies[gender] = build_body_model("smplh", model_dir=self.model_dir, gender=gender)
        return self._bodies[gender]

    def __call__(self, ann: HOIAnnotation) -> tuple[np.ndarray, np.ndarray]:
        body = self.body(ann.gender)
        # As the 1 fps fits become camera-frame instances (the SMPL-H rotates about its rest pelvis).
        inst = instance_from_annotation(ann, body, ann.img_id, source="behave-ext")
        posed = pose_body(body, inst.in_frame(ann.R_wc, ann.t_wc))
        return posed.vertices, body.faces.cpu().numpy().astype(np.int64)


def behave_ext_test_set(root: str | Path, cfg: EvalConfig) -> RealTestSet:
    """The test keyframes of the BEHAVE-Ext root ``root``: what each (keyframe, Kinect) reads, what is missing
    and why, and the gendered SMPL-H of ``cfg.body_model_dir`` for the ground truth."""
    ds = BehaveExtDataset(root)
    anns, absent = ds.keyframe_annotations(ds.keyframes("test", cfg.split_file))
    test = real_test_set("behave-ext", ds.root, anns, lambda ann: _entry(ds, ann, cfg), absent)
    genders = {e.ann.gender for e in test.entries.values()}
    bodies = GenderedSMPLH(cfg.body_model_dir, genders, where=f"behave-ext root {ds.root}")
    return replace(test, body_gt=bodies)


def _entry(ds: BehaveExtDataset, ann: HOIAnnotation, cfg: EvalConfig) -> tuple[RealEntry | None, str]:
    seq, frame, k = ann.sequence, ann.frame, ann.camera
    half = ds.full_mask_half_path(seq, frame, k)
    masks = {
        "person mask": find_mask(ds.person_mask_path(seq, frame, k)),
        "un-occluded object mask": half if half.is_file() else None,
    }
    files = {"keypoints": ds.openpose_path(seq, frame, k), "correspondences": ds.epropnp_path(seq, frame, k)}
    use, why = needed_files(ann, cfg, masks, {}, files)
    if why:
        return None, why
    return RealEntry(
        ann, masks["person mask"], half, None, use["keypoints"], use["correspondences"], None, None
    ), ""  # fmt: skip
