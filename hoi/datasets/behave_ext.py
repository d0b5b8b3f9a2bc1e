"""BEHAVE-Ext reader: BEHAVE's 30 fps version laid out as StackFLOW expects it (docs/datasets.md §1.12, §3).

The root is a BEHAVE root (``split.json``, ``calibs/``, ``objects/``) that also holds:

* ``raw_images/<seq>/info.json`` and ``raw_images/<seq>/t<sec>/k<k>.color.jpg``: the frames extracted from
  the videos by behave-dataset's ``tools/video2images.py`` (folder names ``t%08.3f``);
* ``behave-30fps-params-v1/<seq>/{smpl,object}_fit_all.npz``: the parameters, one file pair per sequence,
  joined on ``frame_times`` (:func:`hoi.datasets.behave.read_30fps_params`);
* ``behave-split-30fps-keyframes.pkl`` (VisTracker's ``behave-splits.zip``): ``{'train': [...], 'test': [...]}``
  of ``<seq>/<frame>/k<k>.<…>`` strings, the frames the per-frame metric is computed on;
* StackFLOW's derived files: ``person_mask/<seq>/<frame>/k<k>.person_mask.jpg`` (PointRend),
  ``object_coor_maps_extend/…/k<k>.mask_full.jpg`` (un-occluded object, half resolution) and ``k<k>.obj_coor.pkl``,
  ``openpose_extend/…/k<k>.color_keypoints.json`` and ``epro_pnp_extend/…/k<k>.obj_coor.pkl``.

Six sequences have their parameters split over two folders (:data:`MERGED_SEQUENCES`); as StackFLOW does, each
second part is read as frames of its parent sequence: image ids, frame folders and derived files use the
parent's name, and the parameters are the union of both folders (the second part's row wins on a frame both
list, which StackFLOW's concatenate-then-look-up also gives).

The camera-frame ground truth is built as for the 1 fps fits (:meth:`BehaveDataset.fit_annotation`): an npz
row means what a 1 fps pickle pair means (the same world frame and centred templates).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from hoi.datasets.behave import (
    BehaveDataset,
    Fit30fps,
    HOIAnnotation,
    behave_image_id,
    frame_seconds,
    parse_behave_sequence,
    read_30fps_params,
)
from hoi.datasets.masks import find_mask
from hoi.io.safe_pickle import safe_load_pickle

__all__ = [
    "KEYFRAMES_FILE",
    "MERGED_SEQUENCES",
    "PARAMS_FOLDER",
    "BehaveExtDataset",
    "Keyframe",
    "read_keyframes",
]

PARAMS_FOLDER = "behave-30fps-params-v1"
KEYFRAMES_FILE = "behave-split-30fps-keyframes.pkl"

MERGED_SEQUENCES: dict[str, str] = {
    "Date02_Sub02_monitor_move2": "Date02_Sub02_monitor_move",
    "Date02_Sub02_toolbox_part2": "Date02_Sub02_toolbox",
    "Date03_Sub04_boxtiny_part2": "Date03_Sub04_boxtiny",
    "Date03_Sub04_yogaball_play2": "Date03_Sub04_yogaball_play",
    "Date03_Sub05_chairwood_part2": "Date03_Sub05_chairwood",
    "Date04_Sub05_monitor_part2": "Date04_Sub05_monitor",
}
"""Second parameter folder → the sequence it belongs to (StackFLOW's ``seq_renames``)."""

_CAMERA_FILE_RE = re.compile(r"^k(\d)(?:\..*)?$")


@dataclass(frozen=True)
class Keyframe:
    """One entry of the keyframe split: ``listed`` as written, ``sequence`` the (merged) sequence it is a
    frame of, ``frame`` its folder name (``t0003.033``), ``camera`` the Kinect the entry names."""

    listed: str
    sequence: str
    frame: str
    camera: int


def _parse_keyframe(path: Path, split: str, i: int, entry: object) -> Keyframe:
    where = f"{path}: field '{split}' entry {i}"
    if not isinstance(entry, str):
        raise ValueError(
            f"{where} is a {type(entry).__name__}; expected a '<sequence>/<frame>/k<k>.<…>' string"
        )
    parts = entry.strip("/").split("/")
    camera = _CAMERA_FILE_RE.match(parts[-1]) if len(parts) == 3 else None
    if camera is None:
        raise ValueError(f"{where} {entry!r} is not '<sequence>/<frame>/k<k>.<…>'")
    sequence, frame = parts[0], parts[1]
    try:
        parse_behave_sequence(sequence)
        frame_seconds(frame)
    except ValueError as err:
        raise ValueError(f"{where} {entry!r}: {err}") from err
    return Keyframe(entry, MERGED_SEQUENCES.get(sequence, sequence), frame, int(camera.group(1)))


def read_keyframes(path: str | Path, split: str = "test") -> list[Keyframe]:
    """The ``split`` entries of a keyframe pickle, in file order, read with the restricted unpickler.

    Raises FileNotFoundError for a missing file, :class:`hoi.io.UnsafePickleError` for a pickle that names a
    global outside the allowlist, and ValueError naming the file and the field for anything but a dict whose
    ``split`` is a non-empty list of ``<sequence>/<frame>/k<k>.<…>`` strings.
    """
    path = Path(path)
    data = safe_load_pickle(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict with 'train' and 'test' lists, got {type(data).__name__}")
    if split not in data:
        raise ValueError(f"{path}: field '{split}' is missing (keys: {sorted(map(str, data))})")
    entries = data[split]
    if not isinstance(entries, (list, tuple)):
        raise ValueError(
            f"{path}: field '{split}' is a {type(entries).__name__}; expected a list of keyframes"
        )
    if not entries:
        raise ValueError(f"{path}: field '{split}' is empty: no keyframe to evaluate")
    return [_parse_keyframe(path, split, i, e) for i, e in enumerate(entries)]


class BehaveExtDataset(BehaveDataset):
    """Reader for a BEHAVE-Ext root (see the module docstring): the frames under ``raw_images/``, their npz
    parameters, the keyframe split and StackFLOW's ``*_extend`` derived files. Calibration, ``info.json``,
    templates and the ground truth in a camera frame are :class:`BehaveDataset`'s.

    Raises FileNotFoundError if ``root``, ``root/raw_images`` or ``root/behave-30fps-params-v1`` is missing.
    """

    frames_folder = "raw_images"
    derived_suffix = "_extend"  # openpose_extend/, epro_pnp_extend/, object_coor_maps_extend/

    def __init__(self, root: str | Path) -> None:
        super().__init__(root)
        self._fits: dict[str, tuple[dict[str, Fit30fps] | None, str]] = {}

    def _check_layout(self) -> None:
        if not self.root.is_dir():
            raise FileNotFoundError(f"behave-ext root {self.root} does not exist")
        need = {
            self.frames_folder: "the 30 fps frames, raw_images/<sequence>/t<sec>/k<k>.color.jpg",
            PARAMS_FOLDER: "the 30 fps parameters, <sequence>/{smpl,object}_fit_all.npz",
        }
        for name, what in need.items():
            if not (self.root / name).is_dir():
                raise FileNotFoundError(
                    f"behave-ext root {self.root} has no '{name}' folder ({what}); is it a BEHAVE-Ext root?"
                )

    # --- the split and the parameters ----------------------------------------------------------------

    def keyframes(self, split: str = "test", path: str | Path | None = None) -> list[Keyframe]:
        """:func:`read_keyframes` of ``path`` (default ``ROOT/behave-split-30fps-keyframes.pkl``)."""
        path = Path(path) if path is not None else self.root / KEYFRAMES_FILE
        if not path.is_file():
            raise FileNotFoundError(
                f"behave-ext root {self.root}: no keyframe split {path} (VisTracker's behave-splits.zip holds "
                f"{KEYFRAMES_FILE}); put it there or name it with --split-file"
            )
        return read_keyframes(path, split)

    def params_dirs(self, sequence: str) -> list[Path]:
        """The parameter folders of a (merged) sequence: its own, then its second part's."""
        parts = [sequence, *(part for part, parent in MERGED_SEQUENCES.items() if parent == sequence)]
        return [self.root / PARAMS_FOLDER / name for name in parts]

    def fits(self, sequence: str) -> tuple[dict[str, Fit30fps] | None, str]:
        """(``{frame: Fit30fps}`` of a sequence and its second part, or None; the files read, or why there
        are none). A folder without one of its two files counts as absent; a malformed file raises."""
        if sequence not in self._fits:
            self._fits[sequence] = self._read_fits(sequence)
        return self._fits[sequence]

    def _read_fits(self, sequence: str) -> tuple[dict[str, Fit30fps] | None, str]:
        found = [d for d in self.params_dirs(sequence) if d.is_dir()]
        if not found:
            return None, f"no 30 fps parameters ({self.params_dirs(sequence)[0]} does not exist)"
        merged: dict[str, Fit30fps] = {}
        for folder in found:
            try:
                merged |= read_30fps_params(self.root, folder.name)  # the second part last: its rows win
            except FileNotFoundError as err:
                return None, f"no 30 fps parameters ({err})"
        order = sorted(merged, key=frame_seconds)
        return {f: merged[f] for f in order}, " and ".join(str(d) for d in found)

    # --- annotations -----------------------------------------------------------------------------------

    def keyframe_annotations(
        self, keyframes: Iterable[Keyframe]
    ) -> tuple[list[HOIAnnotation], dict[str, str]]:
        """(one annotation per listed image, i.e. (sequence, frame, Kinect), that has parameters; ``{image id: why
        not}`` for the others), sorted by sequence, frame and Kinect. An image listed twice is taken once. These
        are the images StackFLOW's frame evaluation takes (the Kinect is the entry's ``k<k>`` file name)."""
        images = dict.fromkeys((k.sequence, k.frame, k.camera) for k in keyframes)
        anns, absent = [], {}
        for sequence, frame, k in sorted(images, key=lambda q: (q[0], frame_seconds(q[1]), q[2])):
            fit, why = self._keyframe_fit(sequence, frame)  # the npz files are read once per sequence
            if fit is None:
                absent[behave_image_id(sequence, frame, k, millis=True)] = why
                continue
            anns.append(
                self.fit_annotation(
                    sequence, frame, k, fit.smplh, fit.obj, source=why, dataset="behave_30fps"
                )
            )
        return anns, absent

    def _keyframe_fit(self, sequence: str, frame: str) -> tuple[Fit30fps | None, str]:
        """(the frame's parameters, the files they come from), or (None, why there are none)."""
        if not self.sequence_dir(sequence).is_dir():
            return None, f"no frames at {self.sequence_dir(sequence)} (extract them with video2images.py)"
        fits, where = self.fits(sequence)
        if fits is None:
            return None, where
        if frame not in fits:
            return None, f"no 30 fps parameters: {frame} is not in both npz files of {where}"
        return fits[frame], where

    # --- per-camera files (StackFLOW's *_extend folders) ---------------------------------------------

    def person_mask_path(self, sequence: str, frame: str, k: int) -> Path:
        """StackFLOW's ``person_mask/…/k<k>.person_mask`` (no extension; see :func:`find_mask`), or, where it
        has none, the release's 30 fps mask moved into the frame folder (VisTracker's ``rename_masks.py``)."""
        derived = self.root / "person_mask" / sequence / frame / f"k{k}.person_mask"
        shipped = self.frame_dir(sequence, frame) / f"k{k}.person_mask"
        return shipped if find_mask(derived) is None and find_mask(shipped) is not None else derived
