"""InterCap's test split as evaluation samples (docs/method.md §8, docs/datasets.md §2 and §3).

The ``test`` sequences of StackFLOW's ``intercap_split.json`` (the split cannot be re-derived, docs/datasets.md
§2.6), every annotated frame of each of the six cameras, by sequence, frame and camera; the sample id is
StackFLOW's image id (``01_01_0_1_00000``). What each reads (:mod:`train.eval.real_test` says how it is used):

* the ground truth: the original (un-tuned) fit meshes ``Res/…/Mesh/<frame>_second.ply`` (SMPL-X) and
  ``<frame>_second_obj.ply``, as StackFLOW evaluates against them;
* the masks: StackFLOW's person mask ``mask/…/Frames_Cam<c>/mask/<frame>_person.jpg`` and its half-resolution
  un-occluded object mask ``object_coor_maps/…/obj_full_mask/<frame>.jpg``. InterCap ships no visible object
  mask, so the visible object is the un-occluded mask less the person, and the visible ratio is
  ``1 − |amodal ∩ person| / |amodal|``. The amodal mask's resolution is read from the file (StackFLOW's are
  960 × 540; a full-resolution one serves as well);
* the observations: StackFLOW's ``openpose/…/Frames_Cam<c>/color/<frame>_keypoints.json`` and
  ``epro_pnp/…/Frames_Cam<c>/obj_coor/<frame>.pkl``.

The calibration set of a sequence is InterCap's own table (``calibration="official"`` of the reader), the one the
fits were made with; StackFLOW's code uses ``calibration_third`` for every sequence, which moves cameras 2 and 3
by up to about 8 cm for the sequences that table gives another set.
"""

from __future__ import annotations

from pathlib import Path

from hoi.datasets.behave import HOIAnnotation
from hoi.datasets.intercap import InterCapDataset, intercap_split_sequences
from hoi.datasets.masks import find_mask
from train.eval.real_test import RealEntry, RealTestSet, needed_files, real_test_set
from train.eval.samples import EvalConfig

__all__ = ["intercap_test_set"]

CAMERAS = range(1, 7)


def intercap_test_set(root: str | Path, cfg: EvalConfig) -> RealTestSet:
    """The test split of the InterCap root ``root`` (the split file ``cfg.split_file``, default
    ``ROOT/intercap_split.json``): what each (frame, camera) reads, and what is missing."""
    ds = InterCapDataset(root)
    if not (ds.root / "RGBD_Images").is_dir():
        raise FileNotFoundError(
            f"intercap root {ds.root} has no 'RGBD_Images' folder (the colour images); is it an InterCap root?"
        )
    spec = f"intercap:{ds.root}"
    _, sequences = intercap_split_sequences(spec, ds.root, "test", cfg.split_file, setting="--split-file")
    anns = [a for c in CAMERAS for a in ds.annotations(sequences, camera=c, on_missing="skip")]
    anns.sort(key=lambda a: (a.sequence, a.frame, a.camera))
    absent = {f"{q}_{c}": f"no images at {ds.image_dir(q, c)}" for q in sequences for c in CAMERAS
              if not ds.image_dir(q, c).is_dir()}  # fmt: skip
    return real_test_set("intercap", ds.root, anns, lambda ann: _entry(ds, ann, cfg), absent)


def _entry(ds: InterCapDataset, ann: HOIAnnotation, cfg: EvalConfig) -> tuple[RealEntry | None, str]:
    seq, frame, c = ann.sequence, ann.frame, ann.camera
    masks = {
        "person mask": find_mask(ds.person_mask_path(seq, c, frame)),
        "un-occluded object mask": find_mask(ds.full_mask_path(seq, c, frame)),
    }
    body, obj = ds.mesh_paths(seq, frame)
    meshes = {"person fit mesh": body, "object fit mesh": obj}
    files = {"keypoints": ds.openpose_path(seq, c, frame), "correspondences": ds.epropnp_path(seq, c, frame)}
    use, why = needed_files(ann, cfg, masks, meshes, files)
    if why:
        return None, why
    return RealEntry(
        ann, masks["person mask"], masks["un-occluded object mask"], None, use["keypoints"],
        use["correspondences"], body, obj,
    ), ""  # fmt: skip
