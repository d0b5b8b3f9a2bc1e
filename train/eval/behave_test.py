"""BEHAVE's official test split as evaluation samples (docs/method.md §8, docs/datasets.md §1 and §3).

Every (frame, Kinect) of the ``split.json`` test sequences with both fits, at 1 fps, by sequence, frame and
Kinect; the sample id is StackFLOW's image id (``3_3_chairwood_sit_003_1``). What each reads
(:mod:`train.eval.real_test` says how it is used):

* the ground truth: ``person/fit02/person_fit.ply`` (the gendered SMPL-H) and ``<object>/fit01/<object>_fit.ply``;
* the masks: the person mask, the visible object mask, and the un-occluded one (the release's
  ``k<k>.obj_rend_full`` or StackFLOW's half-resolution ``object_coor_maps/…/k<k>.mask_full.jpg``);
* the observations: StackFLOW's ``openpose/…/k<k>.color_keypoints.json`` (a file with no person gives no
  keypoint term for that image, as OpenPose saw none) and ``epro_pnp/…/k<k>.obj_coor.pkl``.
"""

from __future__ import annotations

from pathlib import Path

from hoi.datasets.behave import BehaveDataset, HOIAnnotation
from hoi.datasets.masks import find_mask
from train.eval.real_test import RealEntry, RealTestSet, needed_files, real_test_set
from train.eval.samples import EvalConfig

__all__ = ["behave_test_set"]


def behave_test_set(root: str | Path, cfg: EvalConfig) -> RealTestSet:
    """The test split of the BEHAVE root ``root``: what each (frame, Kinect) reads, and what is missing
    (the observation files ``cfg`` does without are not needed)."""
    ds = BehaveDataset(root)
    anns = [a for k in range(4) for a in ds.annotations(split="test", camera=k, on_missing="skip")]
    anns.sort(key=lambda a: (a.sequence, a.frame, a.camera))
    absent = {q: "listed in split.json (test) but not under sequences/" for q in ds.split()["test"]
              if not ds.sequence_dir(q).is_dir()}  # fmt: skip
    return real_test_set("behave", ds.root, anns, lambda ann: _entry(ds, ann, cfg), absent)


def _entry(ds: BehaveDataset, ann: HOIAnnotation, cfg: EvalConfig) -> tuple[RealEntry | None, str]:
    seq, frame, k = ann.sequence, ann.frame, ann.camera
    full = find_mask(ds.object_full_mask_path(seq, frame, k))
    if full is None and ds.full_mask_half_path(seq, frame, k).is_file():
        full = ds.full_mask_half_path(seq, frame, k)
    masks = {
        "person mask": find_mask(ds.person_mask_path(seq, frame, k)),
        "visible object mask": find_mask(ds.object_mask_path(seq, frame, k)),
        "un-occluded object mask": full,
    }
    meshes = {
        "person fit mesh": ds.person_fit_mesh_path(seq, frame),
        "object fit mesh": ds.object_fit_mesh_path(seq, frame),
    }
    files = {"keypoints": ds.openpose_path(seq, frame, k), "correspondences": ds.epropnp_path(seq, frame, k)}
    use, why = needed_files(ann, cfg, masks, meshes, files)
    if why:
        return None, why
    return RealEntry(
        ann, masks["person mask"], full, masks["visible object mask"], use["keypoints"],
        use["correspondences"], *meshes.values(),
    ), ""  # fmt: skip
