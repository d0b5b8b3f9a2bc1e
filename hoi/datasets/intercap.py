"""InterCap (Huang et al., GCPR 2022) reader: layout, calibration sets, SMPL-X and object fits, image ids.

Layout and conventions follow docs/datasets.md §2 (section numbers below refer to it):

* world = colour camera 1; ``Data/calibration_<set>/Color[_c].json`` maps world → camera c:
  ``x_cam = Rod(R) x_world + T`` (§2.2) — the opposite direction from BEHAVE;
* the calibration set of a sequence comes from InterCap's ``get_idx`` table (first/second/third);
  StackFLOW uses ``third`` everywhere (pass ``calibration="third"`` to match it);
* ``Res/<sub>/<obj>/Seg_<n>/res_1.pkl`` (SMPL-X, list of per-frame dicts, (1, n) arrays),
  ``res_2.pkl`` (``ob_pose``/``ob_trans`` per frame, lists or arrays, (1, 3) or (3,)) or the newer
  ``res.pkl`` (one dict of (T, ·) arrays) (§2.3);
* ``objs/<id>.ply`` templates are **not centred**, and the raw ``ob_pose``/``ob_trans`` act on the raw
  vertices: ``v_world = Rod(ob_pose) v + ob_trans`` (§2.4). :class:`HOIAnnotation` refers to the centred
  template ``v_c = v − c`` (c = vertex mean), so ``R = Rod(ob_pose)`` and ``t = ob_trans + R c``.

Sequence ids are ``<sub>_<obj>_<n>`` (``01_01_0``), frames are 5-digit (``00000``), image ids
``<sub>_<obj>_<n>_<cam>_<frame>`` (§3.1).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hoi.datasets.behave import HOIAnnotation, checked_vector, read_json, require_field
from hoi.datasets.camera import Intrinsics, axis_angle_to_matrix_np, intercap_world_to_camera
from hoi.datasets.masks import image_size
from hoi.io.safe_pickle import safe_load_pickle
from hoi.objects import load_object_mesh

__all__ = [
    "INTERCAP_IMAGE_SIZE",
    "INTERCAP_OBJECTS",
    "INTERCAP_SUBJECT_GENDER",
    "CalibrationSet",
    "InterCapDataset",
    "SMPLXFit",
    "intercap_calibration_set",
    "intercap_image_id",
    "intercap_split_sequences",
    "parse_intercap_image_id",
    "parse_intercap_sequence",
    "read_intercap_camera",
]

INTERCAP_IMAGE_SIZE = (1920, 1080)
"""(width, height) of InterCap colour images, pixels; used when the image itself is not on disk."""

INTERCAP_OBJECTS: dict[str, str] = {
    "01": "suitcase1",
    "02": "skate",
    "03": "sports",
    "04": "umbrella",
    "05": "tennis",
    "06": "suitcase2",
    "07": "chair1",
    "08": "bottle",
    "09": "cup",
    "10": "chair2",
}
"""Object id → StackFLOW name; label index = id − 1 (§2.4)."""

# 5 male / 5 female as in the paper; StackFLOW's table has 09 = male, which we treat as wrong (§2.5).
INTERCAP_SUBJECT_GENDER: dict[int, Literal["male", "female"]] = {
    1: "male",
    2: "male",
    3: "female",
    4: "male",
    5: "male",
    6: "female",
    7: "female",
    8: "female",
    9: "female",
    10: "male",
}

CalibrationSet = Literal["first", "second", "third"]

_SEQ_RE = re.compile(r"^(\d{2})_(\d{2})_(\d+)$")
_FRAME_RE = re.compile(r"^\d{5}$")
_SMPLX_SIZES = {
    "global_orient": 3,
    "body_pose": 63,
    "betas": 10,
    "transl": 3,
    "jaw_pose": 3,
    "leye_pose": 3,
    "reye_pose": 3,
    "expression": 10,
}
_REQUIRED = ("global_orient", "body_pose", "betas", "transl")


def parse_intercap_sequence(sequence: str) -> tuple[int, int, int]:
    """``01_01_0`` → ``(subject 1, object 1, segment 0)``."""
    match = _SEQ_RE.match(sequence)
    if match is None:
        raise ValueError(f"{sequence!r} is not an InterCap sequence id (<sub>_<obj>_<seg>, e.g. 01_01_0)")
    sub, obj, seg = (int(g) for g in match.groups())
    if not (1 <= sub <= 10 and 1 <= obj <= 10):
        raise ValueError(f"{sequence!r}: subject and object ids must be 01–10")
    return sub, obj, seg


def intercap_image_id(sequence: str, camera: int, frame: str) -> str:
    """``01_01_0_1_00000`` (camera 1–6, 5-digit frame)."""
    parse_intercap_sequence(sequence)
    if not _FRAME_RE.match(frame):
        raise ValueError(f"{frame!r} is not a 5-digit InterCap frame id")
    return f"{sequence}_{camera}_{frame}"


def parse_intercap_image_id(img_id: str) -> tuple[str, int, str]:
    """Inverse of :func:`intercap_image_id`: ``(sequence, camera, frame)``."""
    parts = img_id.split("_")
    if len(parts) != 5 or not parts[3].isdigit() or not _FRAME_RE.match(parts[4]):
        raise ValueError(f"{img_id!r} is not an InterCap image id (<sub>_<obj>_<seg>_<cam>_<frame5>)")
    sequence = "_".join(parts[:3])
    parse_intercap_sequence(sequence)
    return sequence, int(parts[3]), parts[4]


def intercap_calibration_set(subject: int, obj: int) -> CalibrationSet:
    """InterCap's ``get_idx`` table (§2.2): which ``calibration_<set>`` applies to (subject, object)."""
    if subject in (8, 9, 10) or (subject in (1, 2, 4, 5, 6, 7) and obj >= 8):
        return "second"
    if (subject == 3 and obj >= 8) or (subject in (5, 6, 7) and obj <= 7):
        return "third"
    return "first"  # subjects 1–3 / objects 1–7, subject 4 / objects 1–4, and anything unmatched


def read_intercap_camera(path: str | Path) -> tuple[Intrinsics, np.ndarray, np.ndarray]:
    """``Color[_c].json`` → ``(intrinsics, R_wc (3, 3), t_wc (3,))``; width/height default to 1920×1080."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object with keys c, f, R, T")
    c = checked_vector(require_field(path, data, "c"), source=path, field="c", size=2)
    f = checked_vector(require_field(path, data, "f"), source=path, field="f", size=2)
    rvec = checked_vector(require_field(path, data, "R"), source=path, field="R", size=3)
    T = checked_vector(require_field(path, data, "T"), source=path, field="T", size=3)
    intr = Intrinsics(
        fx=f[0], fy=f[1], cx=c[0], cy=c[1], width=INTERCAP_IMAGE_SIZE[0], height=INTERCAP_IMAGE_SIZE[1]
    )
    R_wc, t_wc = intercap_world_to_camera(rvec, T)
    return intr, R_wc, t_wc


SMPLXFit = dict[str, np.ndarray]
"""Per-frame SMPL-X parameters, float64, world frame: global_orient (3,), body_pose (63,), betas (10,),
transl (3,), jaw_pose/leye_pose/reye_pose (3,), expression (10,), and left_hand_pose/right_hand_pose
(12 PCA or 45 axis-angle) when present."""


def _per_frame(path: Path, value: Any, key: str, width: int) -> np.ndarray:
    """A per-frame field stored as (T, w) array, (T, 1, w) array or a list of (w,)/(1, w) arrays → (T, w)."""
    try:
        rows = [np.asarray(v, dtype=np.float64).reshape(-1) for v in value]
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: field '{key}' is not a per-frame numeric array ({err})") from err
    for i, row in enumerate(rows):
        if row.size != width:
            raise ValueError(f"{path}: field '{key}[{i}]' has {row.size} numbers; expected {width}")
    out = np.stack(rows) if rows else np.zeros((0, width))
    if not np.isfinite(out).all():
        raise ValueError(f"{path}: field '{key}' contains NaN or inf")
    return out


def _smplx_from_dict(path: Path, entry: Any, where: str) -> SMPLXFit:
    if not isinstance(entry, dict):
        raise ValueError(f"{path}: {where} is a {type(entry).__name__}, expected a dict of SMPL-X arrays")
    fit: SMPLXFit = {}
    for key, size in _SMPLX_SIZES.items():
        if key in entry:
            fit[key] = checked_vector(entry[key], source=path, field=f"{where}.{key}", size=size)
        elif key in _REQUIRED:
            raise ValueError(f"{path}: field '{where}.{key}' is missing")
        else:
            fit[key] = np.zeros(size)
    for key in ("left_hand_pose", "right_hand_pose"):
        if key in entry:
            value = np.asarray(entry[key], dtype=np.float64).reshape(-1)
            if not 1 <= value.size <= 45 or not np.isfinite(value).all():
                raise ValueError(
                    f"{path}: field '{where}.{key}' has {value.size} numbers or is not finite; "
                    f"expected hand PCA coefficients or 45 axis-angle values"
                )
            fit[key] = value
    return fit


class InterCapDataset:
    """Reader for an InterCap root (``RGBD_Images/``, ``Res/``, ``Data/calibration_*``, ``objs/``).

    ``calibration``: ``"official"`` picks the set per sequence with InterCap's ``get_idx`` table; a set
    name forces it for every sequence (StackFLOW uses ``"third"``). Raises FileNotFoundError for a
    missing root.
    """

    def __init__(
        self, root: str | Path, *, calibration: Literal["official"] | CalibrationSet = "official"
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"InterCap root {self.root} does not exist")
        if calibration not in ("official", "first", "second", "third"):
            raise ValueError(
                f"calibration must be 'official', 'first', 'second' or 'third', got {calibration!r}"
            )
        self.calibration = calibration
        self._template_means: dict[str, np.ndarray] = {}

    # --- paths ----------------------------------------------------------------------------------------

    def _seq_parts(self, sequence: str) -> tuple[str, str, str]:
        sub, obj, seg = parse_intercap_sequence(sequence)
        return f"{sub:02d}", f"{obj:02d}", f"Seg_{seg}"

    def image_dir(self, sequence: str, camera: int) -> Path:
        return Path(self.root, "RGBD_Images", *self._seq_parts(sequence), f"Frames_Cam{camera}", "color")

    def image_path(self, sequence: str, camera: int, frame: str) -> Path:
        return self.image_dir(sequence, camera) / f"{frame}.jpg"

    def res_dir(self, sequence: str) -> Path:
        return Path(self.root, "Res", *self._seq_parts(sequence))

    def mesh_paths(self, sequence: str, frame: str) -> tuple[Path, Path]:
        """``(Mesh/<frame>_second.ply, Mesh/<frame>_second_obj.ply)``, world frame."""
        mesh_dir = self.res_dir(sequence) / "Mesh"
        return mesh_dir / f"{frame}_second.ply", mesh_dir / f"{frame}_second_obj.ply"

    def person_mask_path(self, sequence: str, camera: int, frame: str) -> Path:
        """StackFLOW's PointRend person mask ``mask/…/Frames_Cam<c>/mask/<frame>_person.jpg``."""
        return Path(
            self.root,
            "mask",
            *self._seq_parts(sequence),
            f"Frames_Cam{camera}",
            "mask",
            f"{frame}_person.jpg",
        )

    def full_mask_path(self, sequence: str, camera: int, frame: str) -> Path:
        """StackFLOW's un-occluded object mask at half resolution (960 × 540),
        ``object_coor_maps/…/Frames_Cam<c>/obj_full_mask/<frame>.jpg``."""
        parts = self._seq_parts(sequence)
        return Path(
            self.root, "object_coor_maps", *parts, f"Frames_Cam{camera}", "obj_full_mask", f"{frame}.jpg"
        )

    def coor_map_path(self, sequence: str, camera: int, frame: str) -> Path:
        """StackFLOW's half-resolution object-coordinate map ``object_coor_maps/…/obj_coor/<frame>.pkl``."""
        parts = self._seq_parts(sequence)
        return Path(self.root, "object_coor_maps", *parts, f"Frames_Cam{camera}", "obj_coor", f"{frame}.pkl")

    def openpose_path(self, sequence: str, camera: int, frame: str) -> Path:
        parts = self._seq_parts(sequence)
        return Path(self.root, "openpose", *parts, f"Frames_Cam{camera}", "color", f"{frame}_keypoints.json")

    def epropnp_path(self, sequence: str, camera: int, frame: str) -> Path:
        return Path(
            self.root,
            "epro_pnp",
            *self._seq_parts(sequence),
            f"Frames_Cam{camera}",
            "obj_coor",
            f"{frame}.pkl",
        )

    def object_template_path(self, obj: int | str) -> Path:
        """``objs/<id>.ply`` (raw, **uncentred** template) for an id (1, ``"01"``) or StackFLOW name."""
        obj_id = self._object_id(obj)
        path = self.root / "objs" / f"{obj_id}.ply"
        if not path.is_file():
            raise FileNotFoundError(f"InterCap object template {path} does not exist")
        return path

    @staticmethod
    def _object_id(obj: int | str) -> str:
        if isinstance(obj, str) and obj in INTERCAP_OBJECTS.values():
            return next(k for k, v in INTERCAP_OBJECTS.items() if v == obj)
        obj_id = f"{int(obj):02d}"
        if obj_id not in INTERCAP_OBJECTS:
            raise ValueError(
                f"unknown InterCap object {obj!r}; ids are 01–10 or names {list(INTERCAP_OBJECTS.values())}"
            )
        return obj_id

    # --- listing --------------------------------------------------------------------------------------

    def sequences(self) -> list[str]:
        """Sorted ``<sub>_<obj>_<n>`` ids of every ``Seg_<n>`` under ``RGBD_Images/`` or ``Res/``."""
        found = set()
        for top in ("RGBD_Images", "Res"):
            for seg_dir in sorted(self.root.glob(f"{top}/[0-9][0-9]/[0-9][0-9]/Seg_*")):
                sub, obj, seg = seg_dir.parent.parent.name, seg_dir.parent.name, seg_dir.name[4:]
                if seg_dir.is_dir() and seg.isdigit():
                    found.add(f"{sub}_{obj}_{int(seg)}")
        return sorted(found, key=parse_intercap_sequence)

    def frames(self, sequence: str, camera: int = 1) -> list[str]:
        """Sorted 5-digit frame ids with a colour image for ``camera``."""
        folder = self.image_dir(sequence, camera)
        if not folder.is_dir():
            raise FileNotFoundError(f"image folder {folder} does not exist")
        return sorted(p.stem for p in folder.glob("*.jpg") if _FRAME_RE.match(p.stem))

    # --- calibration ----------------------------------------------------------------------------------

    def calibration_set(self, sequence: str) -> CalibrationSet:
        if self.calibration != "official":
            return self.calibration
        sub, obj, _ = parse_intercap_sequence(sequence)
        return intercap_calibration_set(sub, obj)

    def camera(self, sequence: str, camera: int) -> tuple[Intrinsics, np.ndarray, np.ndarray]:
        """``(intrinsics, R_wc (3, 3), t_wc (3,))`` of colour camera 1–6 for a sequence."""
        if camera not in range(1, 7):
            raise ValueError(f"InterCap cameras are 1–6, got {camera}")
        name = "Color.json" if camera == 1 else f"Color_{camera}.json"
        return read_intercap_camera(
            self.root / "Data" / f"calibration_{self.calibration_set(sequence)}" / name
        )

    # --- fits -----------------------------------------------------------------------------------------

    def read_smplx_fits(self, sequence: str) -> list[SMPLXFit]:
        """Per-frame SMPL-X fits (world frame), index = frame number.

        Source, first found: ``res.pkl`` (newer release); ``res_2.pkl`` when it carries batched SMPL-X
        keys (the final, contact-aware stage that ``_second.ply`` shows); else ``res_1.pkl``.
        """
        res_dir = self.res_dir(sequence)
        for name in ("res.pkl", "res_2.pkl"):
            path = res_dir / name
            if path.is_file():
                data = safe_load_pickle(path)
                if isinstance(data, dict) and all(k in data for k in _REQUIRED):
                    return self._batched_smplx(path, data)
                if name == "res.pkl":
                    raise ValueError(f"{path}: expected a dict with per-frame SMPL-X arrays")
        path = res_dir / "res_1.pkl"
        if not path.is_file():
            raise FileNotFoundError(
                f"no SMPL-X fits for {sequence}: none of res.pkl, res_2.pkl, res_1.pkl in {res_dir}"
            )
        data = safe_load_pickle(path)
        if not isinstance(data, list):
            raise ValueError(f"{path}: expected a list of per-frame dicts, got {type(data).__name__}")
        return [_smplx_from_dict(path, entry, f"[{i}]") for i, entry in enumerate(data)]

    @staticmethod
    def _batched_smplx(path: Path, data: dict) -> list[SMPLXFit]:
        n = len(data["transl"])
        fields = {}
        for key, size in _SMPLX_SIZES.items():
            if key not in data:
                continue
            rows = _per_frame(path, data[key], key, size)
            if len(rows) == 1 and n > 1:  # betas stored once per sequence
                rows = np.repeat(rows, n, axis=0)
            if len(rows) != n:
                raise ValueError(f"{path}: field '{key}' has {len(rows)} rows; 'transl' has {n}")
            fields[key] = rows
        for key in ("left_hand_pose", "right_hand_pose"):
            if key in data:
                try:
                    fields[key] = np.asarray(data[key], dtype=np.float64).reshape(n, -1)
                except (TypeError, ValueError) as err:
                    raise ValueError(
                        f"{path}: field '{key}' is not a (T, C) array with T = {n} ({err})"
                    ) from err
        entries = [{k: v[i] for k, v in fields.items()} for i in range(n)]
        return [_smplx_from_dict(path, e, f"[{i}]") for i, e in enumerate(entries)]

    def read_object_fits(self, sequence: str) -> tuple[np.ndarray, np.ndarray]:
        """Raw ``(ob_pose (T, 3), ob_trans (T, 3))`` for the **uncentred** template, world frame.

        From ``res.pkl`` if present, else ``res_2.pkl``; lists or arrays, (1, 3) or (3,) per frame.
        """
        res_dir = self.res_dir(sequence)
        path = next((res_dir / n for n in ("res.pkl", "res_2.pkl") if (res_dir / n).is_file()), None)
        if path is None:
            raise FileNotFoundError(
                f"no object fits for {sequence}: neither res.pkl nor res_2.pkl in {res_dir}"
            )
        data = safe_load_pickle(path)
        if not isinstance(data, dict):
            raise ValueError(
                f"{path}: expected a dict with 'ob_pose' and 'ob_trans', got {type(data).__name__}"
            )
        pose = _per_frame(path, require_field(path, data, "ob_pose"), "ob_pose", 3)
        trans = _per_frame(path, require_field(path, data, "ob_trans"), "ob_trans", 3)
        if len(pose) != len(trans):
            raise ValueError(
                f"{path}: field 'ob_trans' has {len(trans)} frames but 'ob_pose' has {len(pose)}"
            )
        return pose, trans

    def template_mean(self, obj: int | str) -> np.ndarray:
        """(3,) vertex mean c of the raw template ``objs/<id>.ply``, metres (cached)."""
        obj_id = self._object_id(obj)
        if obj_id not in self._template_means:
            self._template_means[obj_id] = load_object_mesh(self.object_template_path(obj_id)).offset
        return self._template_means[obj_id]

    def object_pose_centred(
        self, sequence: str, ob_pose: np.ndarray, ob_trans: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Raw InterCap pose → pose of the centred template: ``R = Rod(ob_pose)``, ``t = ob_trans + R c``.

        ob_pose, ob_trans: (..., 3) world frame; returns (R (..., 3, 3), t (..., 3)).
        """
        _, obj, _ = parse_intercap_sequence(sequence)
        c = self.template_mean(obj)
        R = axis_angle_to_matrix_np(ob_pose)
        return R, np.asarray(ob_trans, dtype=np.float64) + (R @ c[:, None])[..., 0]

    # --- annotations ----------------------------------------------------------------------------------

    def annotations(
        self,
        sequences: Sequence[str] | None = None,
        camera: int = 1,
        *,
        on_missing: Literal["raise", "skip"] = "raise",
    ) -> Iterator[HOIAnnotation]:
        """Yield one :class:`HOIAnnotation` per image frame of ``camera`` that has SMPL-X and object fits.

        ``sequences=None`` walks every sequence on disk (use a split file, e.g. StackFLOW's
        ``intercap_split.json``, to choose). Frames past the end of the fits are skipped (§2.3). A listed
        sequence without images raises FileNotFoundError, or is skipped with ``on_missing="skip"``.
        """
        names = self.sequences() if sequences is None else list(sequences)
        for sequence in names:
            sub, obj, _ = parse_intercap_sequence(sequence)
            if not self.image_dir(sequence, camera).is_dir():
                if on_missing == "raise":
                    raise FileNotFoundError(
                        f"sequence {sequence!r}: no images at {self.image_dir(sequence, camera)}"
                    )
                continue
            frames = self.frames(sequence, camera)
            bodies = self.read_smplx_fits(sequence)
            ob_pose, ob_trans = self.read_object_fits(sequence)
            R_obj, t_obj = self.object_pose_centred(sequence, ob_pose, ob_trans)
            intr, R_wc, t_wc = self.camera(sequence, camera)
            template = self.object_template_path(obj)
            size = image_size(self.image_path(sequence, camera, frames[0])) if frames else INTERCAP_IMAGE_SIZE
            res_dir = self.res_dir(sequence)
            for frame in frames:
                i = int(frame)
                if i >= len(bodies) or i >= len(ob_pose):
                    continue
                fit = bodies[i]
                hands = [fit[k] for k in ("left_hand_pose", "right_hand_pose") if k in fit]
                hand_pca = None
                pose_rows = [
                    fit["global_orient"],
                    fit["body_pose"],
                    fit["jaw_pose"],
                    fit["leye_pose"],
                    fit["reye_pose"],
                ]
                if len(hands) == 2 and hands[0].size == 45 and hands[1].size == 45:
                    pose_rows += hands
                elif len(hands) == 2:
                    hand_pca = np.stack(hands)
                yield HOIAnnotation(
                    img_id=intercap_image_id(sequence, camera, frame),
                    dataset="intercap",
                    sequence=sequence,
                    frame=frame,
                    camera=camera,
                    gender=INTERCAP_SUBJECT_GENDER[sub],
                    body_model="smplx",
                    betas=fit["betas"],
                    pose=np.concatenate(pose_rows).reshape(-1, 3),
                    transl=fit["transl"],
                    object_name=INTERCAP_OBJECTS[f"{obj:02d}"],
                    object_template=template,
                    object_R=R_obj[i],
                    object_t=t_obj[i],
                    K=intr.K,
                    R_wc=R_wc,
                    t_wc=t_wc,
                    image_size=size,
                    image_path=self.image_path(sequence, camera, frame),
                    hand_pca=hand_pca,
                    expression=fit["expression"],
                    source=str(res_dir),
                )


def intercap_split_sequences(
    spec, path: Path, split: str, split_file=None, *, setting: str = "data.intercap_split"
) -> tuple[Path, list[str]]:
    """(the split file, the sequences of ``split`` it lists): StackFLOW's ``intercap_split.json``, by default
    at the root; ``setting`` is the option that names another file (said when there is none)."""
    split_path = Path(split_file) if split_file is not None else path / "intercap_split.json"
    if not split_path.is_file():
        raise FileNotFoundError(
            f"data source {spec!r}: no InterCap split file {split_path}; the official split cannot be "
            f"re-derived (docs/datasets.md §2.6): put StackFLOW's intercap_split.json there or set {setting}"
        )
    try:
        sequences = json.loads(split_path.read_text())[split]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{split_path}: expected {{'train': [...], 'test': [...]}} ({err})") from err
    if not isinstance(sequences, list) or not all(isinstance(q, str) for q in sequences):
        raise ValueError(f"{split_path}: field {split!r} must be a list of sequence ids such as '01_01_0'")
    return split_path, sequences
