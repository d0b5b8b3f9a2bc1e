"""BEHAVE (Bhatnagar et al., CVPR 2022) reader: layout, calibration, fits, 30 fps parameters, image ids.

Layout and conventions follow docs/datasets.md §1 (section numbers below refer to it):

* world frame = colour camera of Kinect 1; ``config.json`` maps camera k → world (§1.7);
* SMPL-H fits ``person/fit02/person_fit.pkl`` = ``{pose (156,), betas (10,), trans (3,)}`` in the world
  frame, gender from ``info.json`` or the subject table (§1.8);
* object fits ``<objdir>/fit01/<objdir>_fit.pkl`` = ``{angle (3,), trans (3,)}`` posing the **centred**
  simplified template: ``v_world = Rod(angle) (v − mean(v)) + trans`` (§1.9). ``<objdir>`` is ``chair``
  for both chairs and ``sports ball`` for both balls in the release; the raw name is accepted too (§1.5).

All paths are built from components under the dataset root given by the caller, never by string
replacement on a full path (§3).

:class:`HOIAnnotation` is the dataset-neutral record renderers and trainers consume; the InterCap reader
produces the same type.
"""

from __future__ import annotations

import re
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hoi.datasets.camera import (
    Intrinsics,
    axis_angle_to_matrix_np,
    behave_world_to_camera,
    object_world_to_camera,
    smpl_world_to_camera,
)
from hoi.datasets.masks import find_mask
from hoi.io.bounds import PICKLE_LIMITS, FileLimitError
from hoi.io.bounds import read_json as bounded_read_json
from hoi.io.safe_pickle import safe_load_pickle

__all__ = [
    "BEHAVE_IMAGE_SIZE",
    "BEHAVE_OBJECTS",
    "BEHAVE_OBJECT_DIR_ALIASES",
    "BEHAVE_SUBJECT_GENDER",
    "BehaveDataset",
    "Fit30fps",
    "HOIAnnotation",
    "SequenceInfo",
    "behave_aug_image_id",
    "behave_image_id",
    "checked_vector",
    "frame_seconds",
    "parse_behave_image_id",
    "parse_behave_sequence",
    "read_30fps_params",
    "read_behave_extrinsics",
    "read_behave_intrinsics",
    "read_json",
    "require_field",
]

BEHAVE_IMAGE_SIZE = (2048, 1536)
"""(width, height) of BEHAVE colour images, pixels."""

BEHAVE_OBJECTS: tuple[str, ...] = (
    "backpack",
    "basketball",
    "boxlarge",
    "boxlong",
    "boxmedium",
    "boxsmall",
    "boxtiny",
    "chairblack",
    "chairwood",
    "keyboard",
    "monitor",
    "plasticcontainer",
    "stool",
    "suitcase",
    "tablesmall",
    "tablesquare",
    "toolbox",
    "trashbin",
    "yogaball",
    "yogamat",
)
"""The 20 objects, alphabetical = StackFLOW's label index (docs/datasets.md §1.10)."""

BEHAVE_OBJECT_DIR_ALIASES: dict[str, str] = {
    "chairwood": "chair",
    "chairblack": "chair",
    "basketball": "sports ball",
    "yogaball": "sports ball",
}
"""Frame sub-folder of an object when it is not the object name (detectron2 class names, §1.5)."""

BEHAVE_SUBJECT_GENDER: dict[int, Literal["male", "female"]] = {
    1: "male",
    2: "male",
    3: "male",
    4: "male",
    5: "male",
    6: "female",
    7: "female",
    8: "female",
}

# Simplified template used for registration (behave-dataset `_mesh_template`), then StackFLOW's search order.
_TEMPLATE_SUFFIX = {
    "chairblack": "_f2500",
    "chairwood": "_f2500",
    "monitor": "_closed_f1000",
    "tablesquare": "_f2000",
}
_TEMPLATE_FALLBACKS = ("_f1000", "_f2000", "_f2500", "_closed_f1000")

_SEQUENCE_RE = re.compile(r"^Date(\d{2})_Sub(\d{2})_([a-z]+)(?:_(.+))?$")
_FRAME_RE = re.compile(r"^t(\d+\.\d{3})$")

Gender = Literal["male", "female", "neutral"]


# --------------------------------------------------------------------------------------------------------
# validation


def checked_vector(value: Any, *, source: str | Path, field: str, size: int) -> np.ndarray:
    """``value`` as a flat float64 array of exactly ``size`` finite numbers, else ValueError naming
    ``source`` and ``field``. Any shape with the right size is accepted ((1, n) and (n,) alike)."""
    try:
        array = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{source}: field '{field}' is not a numeric array ({err})") from err
    if array.size != size:
        raise ValueError(
            f"{source}: field '{field}' has {array.size} numbers (shape {np.shape(value)}); expected {size}"
        )
    if not np.isfinite(array).all():
        raise ValueError(f"{source}: field '{field}' contains NaN or inf")
    return array


def read_json(path: Path) -> Any:
    """Parse a JSON file; FileNotFoundError if missing, ValueError naming the file if malformed or beyond
    the size / depth limits of :mod:`hoi.io.bounds`."""
    return bounded_read_json(path)


def _read_dict_pickle(path: Path) -> dict:
    data = safe_load_pickle(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict, got {type(data).__name__}")
    return data


def require_field(path: Path, data: dict, key: str) -> Any:
    """``data[key]``, else ValueError naming the file, the field and the keys that are there."""
    if key not in data:
        raise ValueError(f"{path}: field '{key}' is missing (keys: {sorted(map(str, data))})")
    return data[key]


def _rotation(value: Any, *, source: Path, field: str) -> np.ndarray:
    R = checked_vector(value, source=source, field=field, size=9).reshape(3, 3)
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise ValueError(f"{source}: field '{field}' is not a rotation matrix (row-major 3×3)")
    return R


# --------------------------------------------------------------------------------------------------------
# the annotation record shared by BEHAVE and InterCap


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=np.float64)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)  # eq=False: array fields make field-wise == ambiguous
class HOIAnnotation:
    """One (frame, camera) ground truth: body and object in the **world** frame, plus the camera.

    Body (SMPL-H for BEHAVE, SMPL-X for InterCap; model built with ``gender``):
        betas: (10,) shape coefficients.
        pose: (J, 3) axis-angle, radians, model joint order; ``pose[0]`` is the global orientation in the
            world frame and ``pose[1:22]`` the 21 body joints. SMPL-H: J = 52 (body + 2 × 15 hand joints).
            SMPL-X: J = 25 (body, jaw, left eye, right eye) with the hands in ``hand_pca``, or J = 55 with
            full hand poses.
        transl: (3,) metres, the model's ``transl`` (added after posing, no root centring), world frame.
        hand_pca: (2, C) left/right hand PCA coefficients (InterCap, C = 12), or None.
        expression: (10,) SMPL-X expression, or None.

    Object (pose of the **mean-centred** template ``v_c = v − mean(v)`` of ``object_template``):
        object_R: (3, 3), object_t: (3,) metres: ``v_world = object_R v_c + object_t``.

    Camera (full-resolution colour image, OpenCV axes):
        K: (3, 3) pixels. R_wc: (3, 3), t_wc: (3,) metres, ``x_cam = R_wc x_world + t_wc``.
        image_size: (width, height) pixels.

    Arrays are read-only float64 copies. Use :meth:`body_in_camera` / :meth:`object_in_camera` for
    camera-frame parameters.
    """

    img_id: str
    dataset: Literal["behave", "behave_30fps", "intercap"]
    sequence: str
    frame: str
    camera: int
    gender: Gender
    body_model: Literal["smplh", "smplx"]
    betas: np.ndarray
    pose: np.ndarray
    transl: np.ndarray
    object_name: str
    object_template: Path
    object_R: np.ndarray
    object_t: np.ndarray
    K: np.ndarray
    R_wc: np.ndarray
    t_wc: np.ndarray
    image_size: tuple[int, int]
    image_path: Path | None = None
    hand_pca: np.ndarray | None = None
    expression: np.ndarray | None = None
    source: str = field(default="", compare=False)
    """Files the record was read from, for error messages."""

    def __post_init__(self) -> None:
        where = self.source or self.img_id
        shapes: dict[str, tuple[int, ...]] = {
            "betas": (10,),
            "transl": (3,),
            "object_R": (3, 3),
            "object_t": (3,),
            "K": (3, 3),
            "R_wc": (3, 3),
            "t_wc": (3,),
        }
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ValueError(f"{where}: field '{name}' has shape {value.shape}; expected {shape}")
        pose = np.asarray(self.pose)
        if pose.ndim != 2 or pose.shape[1] != 3 or pose.shape[0] < 22:
            raise ValueError(f"{where}: field 'pose' has shape {pose.shape}; expected (J ≥ 22, 3) axis-angle")
        if self.body_model not in ("smplh", "smplx"):
            raise ValueError(
                f"{where}: field 'body_model' is {self.body_model!r}; expected 'smplh' or 'smplx'"
            )
        if self.gender not in ("male", "female", "neutral"):
            raise ValueError(f"{where}: field 'gender' is {self.gender!r}; expected male, female or neutral")
        if self.hand_pca is not None and (np.ndim(self.hand_pca) != 2 or np.shape(self.hand_pca)[0] != 2):
            raise ValueError(
                f"{where}: field 'hand_pca' has shape {np.shape(self.hand_pca)}; expected (2, C)"
            )
        if self.expression is not None and np.shape(self.expression) != (10,):
            raise ValueError(
                f"{where}: field 'expression' has shape {np.shape(self.expression)}; expected (10,)"
            )
        names = [*shapes, "pose", "hand_pca", "expression"]
        for name in names:
            value = getattr(self, name)
            if value is None:
                continue
            value = _frozen(value)
            if not np.isfinite(value).all():
                raise ValueError(f"{where}: field '{name}' contains NaN or inf")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))
        object.__setattr__(self, "object_template", Path(self.object_template))

    @property
    def global_orient(self) -> np.ndarray:
        """(3, 3) root rotation, world frame."""
        return axis_angle_to_matrix_np(self.pose[0])

    @property
    def pose_rotmat(self) -> np.ndarray:
        """(J, 3, 3) rotation matrices of :attr:`pose` (joint 0 in the world frame)."""
        return axis_angle_to_matrix_np(self.pose)

    def body_in_camera(self, j0: np.ndarray, *, exact: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame ``(global_orient (3, 3), transl (3,))``.

        ``j0`` (3,): rest-pose pelvis of the shaped body model (``rest_pelvis(betas)``), metres.
        ``exact=False`` reproduces StackFLOW's BEHAVE preprocessing, which drops the J0 term
        (see :func:`hoi.datasets.camera.smpl_world_to_camera`).
        """
        return smpl_world_to_camera(self.global_orient, self.transl, j0, self.R_wc, self.t_wc, exact=exact)

    def body_params_in_camera(
        self, j0: np.ndarray, *, joints: int = 22, exact: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(pose (joints, 3, 3), transl (3,))`` for a body model ``forward(pose, shape, transl)``: joint 0
        is the camera-frame global orientation, joints 1… the body pose unchanged (hands excluded at 22)."""
        if not 1 <= joints <= len(self.pose):
            raise ValueError(f"joints must be in 1..{len(self.pose)}, got {joints}")
        rotmats = self.pose_rotmat[:joints].copy()
        rotmats[0], transl = self.body_in_camera(j0, exact=exact)
        return rotmats, transl

    def object_in_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame ``(R (3, 3), t (3,))`` of the centred template."""
        return object_world_to_camera(self.object_R, self.object_t, self.R_wc, self.t_wc)


# --------------------------------------------------------------------------------------------------------
# names and ids (§1.2, §1.4, §3.1)


def parse_behave_sequence(name: str) -> tuple[int, int, str, str | None]:
    """``Date03_Sub03_chairwood_sit`` → ``(3, 3, 'chairwood', 'sit')``; the action may be absent (None)."""
    match = _SEQUENCE_RE.match(name)
    if match is None:
        raise ValueError(f"{name!r} is not a BEHAVE sequence name (Date<DD>_Sub<SS>_<object>[_<action>])")
    day, sub, obj, action = match.groups()
    return int(day), int(sub), obj, action


def frame_seconds(frame: str) -> float:
    """``t0003.033`` → 3.033 (capture time in seconds)."""
    match = _FRAME_RE.match(frame)
    if match is None:
        raise ValueError(f"{frame!r} is not a BEHAVE frame folder name (t<seconds, 3 decimals>)")
    return float(match.group(1))


def _frame_ms(frame: str) -> tuple[int, int]:
    match = _FRAME_RE.match(frame)
    if match is None:
        raise ValueError(f"{frame!r} is not a BEHAVE frame folder name (t<seconds, 3 decimals>)")
    sec, ms = match.group(1).split(".")
    return int(sec), int(ms)


def behave_image_id(sequence: str, frame: str, camera: int, *, millis: bool = False) -> str:
    """StackFLOW image id: ``3_3_chairwood_sit_003_1`` (1 fps) or ``3_3_chairwood_sit_003.033_1`` (30 fps,
    ``millis=True``). A missing action is written ``none``."""
    day, sub, obj, action = parse_behave_sequence(sequence)
    sec, ms = _frame_ms(frame)
    stamp = f"{sec:03d}.{ms:03d}" if millis else f"{sec:03d}"
    if not millis and ms != 0:
        raise ValueError(f"frame {frame!r} is not a whole second; use millis=True for 30 fps frames")
    return f"{day}_{sub}_{obj}_{action or 'none'}_{stamp}_{camera}"


def behave_aug_image_id(sequence: str, frame: str, avatar: int, view: int) -> str:
    """Augmented-data id ``3_3_chairwood_sit_003_01_05`` (avatar 1–8, view 0–11)."""
    day, sub, obj, action = parse_behave_sequence(sequence)
    sec, _ = _frame_ms(frame)
    return f"{day}_{sub}_{obj}_{action or 'none'}_{sec:03d}_{avatar:02d}_{view:02d}"


def parse_behave_image_id(img_id: str) -> tuple[str, str, int]:
    """Inverse of :func:`behave_image_id`: ``(sequence, frame folder, camera)``."""
    tokens = img_id.split("_")
    if len(tokens) < 6 or not tokens[0].isdigit() or not tokens[1].isdigit() or not tokens[-1].isdigit():
        raise ValueError(f"{img_id!r} is not a BEHAVE image id (<day>_<sub>_<obj>_<action|none>_<sec>_<cam>)")
    day, sub, obj, stamp, cam = int(tokens[0]), int(tokens[1]), tokens[2], tokens[-2], int(tokens[-1])
    action = "_".join(tokens[3:-2])
    sequence = f"Date{day:02d}_Sub{sub:02d}_{obj}" + ("" if action == "none" else f"_{action}")
    try:
        sec, _, ms = stamp.partition(".")
        frame = f"t{int(sec):04d}.{int(ms or 0):03d}"
    except ValueError as err:
        raise ValueError(f"{img_id!r}: time stamp {stamp!r} is not <sss> or <sss.mmm>") from err
    return sequence, frame, cam


# --------------------------------------------------------------------------------------------------------
# calibration files (§1.7)


def read_behave_intrinsics(path: str | Path) -> Intrinsics:
    """``calibration.json`` → colour-camera :class:`Intrinsics`, read by name (``color.fx`` …)."""
    path = Path(path)
    data = read_json(path)
    color = data.get("color") if isinstance(data, dict) else None
    if not isinstance(color, dict):
        raise ValueError(f"{path}: field 'color' is missing or not an object")
    values = {}
    for key in ("fx", "fy", "cx", "cy", "width", "height"):
        values[key] = float(
            checked_vector(require_field(path, color, key), source=path, field=f"color.{key}", size=1)[0]
        )
    return Intrinsics(
        fx=values["fx"],
        fy=values["fy"],
        cx=values["cx"],
        cy=values["cy"],
        width=int(values["width"]),
        height=int(values["height"]),
    )


def read_behave_extrinsics(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``config.json`` → ``(R (3, 3), t (3,))`` mapping camera k → world: ``x_world = R x_k + t``, metres."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object with 'rotation' and 'translation'")
    R = _rotation(require_field(path, data, "rotation"), source=path, field="rotation")
    t = checked_vector(require_field(path, data, "translation"), source=path, field="translation", size=3)
    return R, t


# --------------------------------------------------------------------------------------------------------
# sequence metadata (§1.3)


@dataclass(frozen=True)
class SequenceInfo:
    """``sequences/<name>/info.json``, with its relative paths joined to the sequence folder."""

    name: str
    date: int
    subject: int
    object_name: str
    action: str | None
    gender: Literal["male", "female"]
    kinects: tuple[int, ...]
    config_dir: Path
    intrinsic_dir: Path
    empty_dir: Path | None


# --------------------------------------------------------------------------------------------------------
# 30 fps parameters (§1.12)


@dataclass(frozen=True, eq=False)
class Fit30fps:
    """One 30 fps frame, world frame, float64.

    ``smplh`` = {pose (156,), betas (10,), trans (3,)}; ``obj`` = {angle (3,), trans (3,)}.
    """

    frame: str
    smplh: dict[str, np.ndarray]
    obj: dict[str, np.ndarray]


def _npz_get(path: Path, data: Any, key: str) -> np.ndarray:
    if key not in data.files:
        raise ValueError(f"{path}: field '{key}' is missing (keys: {sorted(data.files)})")
    _check_npz_member(path, data, key)
    try:  # np.load is lazy: a pickled (object) member only fails here
        return data[key]
    except ValueError as err:
        raise ValueError(f"{path}: field '{key}' cannot be read without pickle ({err})") from err


def _check_npz_member(path: Path, data: Any, key: str) -> None:
    # A compressed member can claim (and inflate to) any size: read its header before the array.
    try:
        with data.zip.open(f"{key}.npy") as f:
            fmt = np.lib.format
            read = fmt.read_array_header_1_0 if fmt.read_magic(f) == (1, 0) else fmt.read_array_header_2_0
            shape, _, dtype = read(f)
    except (OSError, ValueError, KeyError, UnicodeDecodeError):
        return  # the read below reports a malformed member with the file and field
    nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if nbytes > PICKLE_LIMITS.max_array_bytes:
        raise FileLimitError(
            f"{path}: field '{key}' claims {nbytes / 2**30:.3g} GiB (shape {shape}); refusing it"
        )


def _npz_rows(path: Path, data: Any, key: str, width: int, rows: int) -> np.ndarray:
    raw = _npz_get(path, data, key)
    try:
        value = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: field '{key}' is not numeric ({err})") from err
    if value.shape == (width,):  # a per-sequence constant (e.g. betas) stored once
        value = np.broadcast_to(value, (rows, width))
    if value.shape != (rows, width):
        raise ValueError(
            f"{path}: field '{key}' has shape {value.shape}; "
            f"expected ({rows}, {width}) to match 'frame_times'"
        )
    if not np.isfinite(value).all():
        raise ValueError(f"{path}: field '{key}' contains NaN or inf")
    return value


def _npz_frames(path: Path, data: Any) -> list[str]:
    frames = [str(f) for f in np.asarray(_npz_get(path, data, "frame_times")).reshape(-1)]
    if len(set(frames)) != len(frames):
        raise ValueError(f"{path}: field 'frame_times' has duplicate entries")
    for frame in frames:
        frame_seconds(frame)
    return frames


def _load_npz(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a readable pickle-free .npz ({err})") from err


def read_30fps_params(
    root: str | Path, sequence: str, *, folder: str = "behave-30fps-params-v1"
) -> dict[str, Fit30fps]:
    """Read ``<root>/<folder>/<sequence>/{smpl,object}_fit_all.npz`` joined on ``frame_times``.

    Not every video frame has parameters and the SMPL and object files can have different row counts
    (§1.12), so rows are matched by frame time, never by index; frames present in only one file are
    dropped. Within one file, a field whose row count differs from ``frame_times`` raises ValueError
    naming the file and field. Returns ``{frame: Fit30fps}`` in frame-time order.
    """
    seq_dir = Path(root, folder, sequence)
    smpl_path, obj_path = seq_dir / "smpl_fit_all.npz", seq_dir / "object_fit_all.npz"
    with _load_npz(smpl_path) as smpl:
        smpl_frames = _npz_frames(smpl_path, smpl)
        n = len(smpl_frames)
        poses = _npz_rows(smpl_path, smpl, "poses", 156, n)
        betas = _npz_rows(smpl_path, smpl, "betas", 10, n)
        trans = _npz_rows(smpl_path, smpl, "trans", 3, n)
    with _load_npz(obj_path) as obj:
        obj_frames = _npz_frames(obj_path, obj)
        m = len(obj_frames)
        angles = _npz_rows(obj_path, obj, "angles", 3, m)
        obj_trans = _npz_rows(obj_path, obj, "trans", 3, m)
    obj_row = {frame: i for i, frame in enumerate(obj_frames)}
    out: dict[str, Fit30fps] = {}
    for i, frame in sorted(enumerate(smpl_frames), key=lambda item: frame_seconds(item[1])):
        j = obj_row.get(frame)
        if j is None:
            continue
        out[frame] = Fit30fps(
            frame=frame,
            smplh={"pose": poses[i].copy(), "betas": betas[i].copy(), "trans": trans[i].copy()},
            obj={"angle": angles[j].copy(), "trans": obj_trans[j].copy()},
        )
    return out


# --------------------------------------------------------------------------------------------------------
# the dataset


class BehaveDataset:
    """Reader for a BEHAVE root (``split.json``, ``calibs/``, ``objects/``, ``sequences/``) and the files
    StackFLOW writes next to them (``openpose/``, ``epro_pnp/``, ``object_coor_maps/``).

    Raises FileNotFoundError if ``root`` or ``root/sequences`` does not exist.
    """

    frames_folder = "sequences"
    derived_suffix = ""  # StackFLOW's derived folders: openpose/, epro_pnp/, object_coor_maps/
    """The folder of one sub-folder per sequence holding its frame folders (BEHAVE-Ext: ``raw_images``)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._check_layout()
        self._info_cache: dict[str, SequenceInfo] = {}
        self._camera_cache: dict[tuple[str, int], tuple[Intrinsics, np.ndarray, np.ndarray]] = {}

    def _check_layout(self) -> None:
        if not self.root.is_dir():
            raise FileNotFoundError(f"BEHAVE root {self.root} does not exist")
        if not (self.root / "sequences").is_dir():
            raise FileNotFoundError(f"BEHAVE root {self.root} has no 'sequences' folder")

    # --- listing ------------------------------------------------------------------------------------

    def split(self) -> dict[str, list[str]]:
        """``split.json`` → ``{"train": [...], "test": [...]}`` (sequence names)."""
        path = self.root / "split.json"
        data = read_json(path)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected an object with 'train' and 'test' lists")
        out = {}
        for key in ("train", "test"):
            names = require_field(path, data, key)
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise ValueError(f"{path}: field '{key}' must be a list of sequence names")
            out[key] = list(names)
        return out

    def sequence_dir(self, sequence: str) -> Path:
        return self.root / self.frames_folder / sequence

    def sequences(self) -> list[str]:
        """Sorted sequence folders under ``sequences/`` (:attr:`frames_folder`)."""
        return sorted(p.name for p in (self.root / self.frames_folder).iterdir() if p.is_dir())

    def frames(self, sequence: str) -> list[str]:
        """Sorted frame folders (``t0003.000`` …) of a sequence; ``info.json`` and other files are ignored."""
        seq_dir = self.sequence_dir(sequence)
        if not seq_dir.is_dir():
            raise FileNotFoundError(f"sequence folder {seq_dir} does not exist")
        frames = [p.name for p in seq_dir.iterdir() if p.is_dir() and _FRAME_RE.match(p.name)]
        return sorted(frames, key=frame_seconds)

    def frame_dir(self, sequence: str, frame: str) -> Path:
        return self.sequence_dir(sequence) / frame

    # --- metadata and calibration -----------------------------------------------------------------

    def sequence_info(self, sequence: str) -> SequenceInfo:
        """Parse ``info.json``; without it (or for null fields) fall back to the name and the defaults of the
        official reader (``calibs/DateXX/config``, ``calibs/intrinsics``, 3 Kinects, subject-table gender)."""
        if sequence in self._info_cache:
            return self._info_cache[sequence]
        date, subject, obj, action = parse_behave_sequence(sequence)
        seq_dir = self.sequence_dir(sequence)
        path = seq_dir / "info.json"
        data: dict = {}
        if path.is_file():
            data = read_json(path)
            if not isinstance(data, dict):
                raise ValueError(f"{path}: expected a JSON object")

        def rel(key: str, default: Path | None) -> Path | None:
            value = data.get(key)
            if value is None:
                return default
            if not isinstance(value, str):
                raise ValueError(f"{path}: field '{key}' must be a path string or null")
            return seq_dir / value  # relative to the sequence folder; absolute paths pass through

        config_dir = rel("config", self.root / "calibs" / f"Date{date:02d}" / "config")
        intrinsic_dir = rel("intrinsic", self.root / "calibs" / "intrinsics")
        empty_dir = rel("empty", None)
        cat = data.get("cat") or obj
        if cat not in BEHAVE_OBJECTS:
            raise ValueError(f"{path}: field 'cat' is {cat!r}; expected one of {list(BEHAVE_OBJECTS)}")
        gender = data.get("gender") or BEHAVE_SUBJECT_GENDER.get(subject)
        if gender not in ("male", "female"):
            raise ValueError(f"{path}: field 'gender' is {gender!r}; expected 'male' or 'female'")
        kinects = data.get("kinects")
        if kinects is None:
            kinects = [0, 1, 2]  # the official reader assumes 3 Kinects when the key is absent
        if not isinstance(kinects, list) or not all(isinstance(k, int) for k in kinects):
            raise ValueError(f"{path}: field 'kinects' must be a list of camera indices")
        info = SequenceInfo(
            name=sequence,
            date=date,
            subject=subject,
            object_name=cat,
            action=action,
            gender=gender,
            kinects=tuple(kinects),
            config_dir=config_dir,
            intrinsic_dir=intrinsic_dir,
            empty_dir=empty_dir,
        )
        self._info_cache[sequence] = info
        return info

    def intrinsics(self, k: int, *, intrinsic_dir: Path | None = None) -> Intrinsics:
        """Colour intrinsics of Kinect ``k`` from ``calibs/intrinsics/<k>/calibration.json``."""
        folder = intrinsic_dir if intrinsic_dir is not None else self.root / "calibs" / "intrinsics"
        return read_behave_intrinsics(folder / str(k) / "calibration.json")

    def extrinsics(self, date: int | str, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R (3, 3), t (3,))`` camera k → world of a date (3 or ``"Date03"``), from its ``config.json``."""
        name = date if isinstance(date, str) else f"Date{date:02d}"
        return read_behave_extrinsics(self.root / "calibs" / name / "config" / str(k) / "config.json")

    def camera(self, sequence: str, k: int) -> tuple[Intrinsics, np.ndarray, np.ndarray]:
        """``(intrinsics, R_wc (3, 3), t_wc (3,))`` of Kinect ``k`` for a sequence, via its ``info.json``."""
        info = self.sequence_info(sequence)
        intr = self.intrinsics(k, intrinsic_dir=info.intrinsic_dir)
        R_k, t_k = read_behave_extrinsics(info.config_dir / str(k) / "config.json")
        R_wc, t_wc = behave_world_to_camera(R_k, t_k)
        return intr, R_wc, t_wc

    # --- objects --------------------------------------------------------------------------------------

    def object_template_path(self, name: str) -> Path:
        """The simplified template ``objects/<name>/<name>_fXXXX.ply`` (the registration one first, then
        StackFLOW's order ``_f1000``, ``_f2000``, ``_f2500``, ``_closed_f1000``)."""
        folder = self.root / "objects" / name
        suffixes = [_TEMPLATE_SUFFIX.get(name, "_f1000"), *_TEMPLATE_FALLBACKS]
        tried = [folder / f"{name}{suffix}.ply" for suffix in dict.fromkeys(suffixes)]
        for path in tried:
            if path.is_file():
                return path
        raise FileNotFoundError(f"no template for object {name!r}; tried {', '.join(map(str, tried))}")

    def object_dir(self, sequence: str, frame: str, *, fit_name: str = "fit01") -> Path | None:
        """The frame's object folder holding ``<fit_name>/``: raw name, then ``chair`` / ``sports ball``."""
        obj = self.sequence_info(sequence).object_name
        frame_dir = self.frame_dir(sequence, frame)
        for name in dict.fromkeys([obj, BEHAVE_OBJECT_DIR_ALIASES.get(obj, obj)]):
            if (frame_dir / name / fit_name).is_dir():
                return frame_dir / name
        return None

    # --- fits ------------------------------------------------------------------------------------------

    def smplh_fit_path(self, sequence: str, frame: str, *, fit_name: str = "fit02") -> Path:
        return self.frame_dir(sequence, frame) / "person" / fit_name / "person_fit.pkl"

    def read_smplh_fit(
        self, sequence: str, frame: str, *, fit_name: str = "fit02"
    ) -> dict[str, np.ndarray] | None:
        """``{pose (156,), betas (10,), trans (3,)}`` float64, world frame, or None when the frame has no fit.

        Unknown extra keys are ignored. A corrupt file or a wrong shape raises ValueError naming the file
        and the field.
        """
        path = self.smplh_fit_path(sequence, frame, fit_name=fit_name)
        if not path.is_file():
            return None
        data = _read_dict_pickle(path)
        sizes = {"pose": 156, "betas": 10, "trans": 3}
        return {
            k: checked_vector(require_field(path, data, k), source=path, field=k, size=n)
            for k, n in sizes.items()
        }

    def object_fit_path(self, sequence: str, frame: str, *, fit_name: str = "fit01") -> Path | None:
        obj_dir = self.object_dir(sequence, frame, fit_name=fit_name)
        return None if obj_dir is None else obj_dir / fit_name / f"{obj_dir.name}_fit.pkl"

    def object_fit_mesh_path(self, sequence: str, frame: str, *, fit_name: str = "fit01") -> Path | None:
        obj_dir = self.object_dir(sequence, frame, fit_name=fit_name)
        return None if obj_dir is None else obj_dir / fit_name / f"{obj_dir.name}_fit.ply"

    def person_fit_mesh_path(self, sequence: str, frame: str, *, fit_name: str = "fit02") -> Path:
        return self.frame_dir(sequence, frame) / "person" / fit_name / "person_fit.ply"

    def read_object_fit(
        self, sequence: str, frame: str, *, fit_name: str = "fit01"
    ) -> dict[str, np.ndarray] | None:
        """``{angle (3,), trans (3,)}`` float64 posing the centred template into the world, or None."""
        path = self.object_fit_path(sequence, frame, fit_name=fit_name)
        if path is None or not path.is_file():
            return None
        data = _read_dict_pickle(path)
        return {
            k: checked_vector(require_field(path, data, k), source=path, field=k, size=3)
            for k in ("angle", "trans")
        }

    # --- per-camera files ------------------------------------------------------------------------------

    def image_path(self, sequence: str, frame: str, k: int) -> Path:
        return self.frame_dir(sequence, frame) / f"k{k}.color.jpg"

    def depth_path(self, sequence: str, frame: str, k: int) -> Path:
        """16-bit PNG, millimetres, registered to the colour image; read with ``cv2.IMREAD_ANYDEPTH``."""
        return self.frame_dir(sequence, frame) / f"k{k}.depth.png"

    def person_mask_path(self, sequence: str, frame: str, k: int) -> Path:
        """Mask path **without** extension: pass to :func:`hoi.datasets.masks.read_mask` (png, then jpg)."""
        return self.frame_dir(sequence, frame) / f"k{k}.person_mask"

    def object_mask_path(self, sequence: str, frame: str, k: int) -> Path:
        """Visible-object mask without extension (the old name ``k<k>.obj_mask`` if only that exists)."""

        frame_dir = self.frame_dir(sequence, frame)
        new, old = frame_dir / f"k{k}.obj_rend_mask", frame_dir / f"k{k}.obj_mask"
        return old if find_mask(new) is None and find_mask(old) is not None else new

    def object_full_mask_path(self, sequence: str, frame: str, k: int) -> Path:
        """Un-occluded object mask (test sequences, separate download), without extension."""
        return self.frame_dir(sequence, frame) / f"k{k}.obj_rend_full"

    def _derived(self, folder: str, sequence: str, frame: str, name: str) -> Path:
        """A file of StackFLOW's derived folders (``openpose``, ``epro_pnp``, ``object_coor_maps``), whose names
        carry :attr:`derived_suffix` (``_extend`` for the 30 fps version)."""
        return self.root / f"{folder}{self.derived_suffix}" / sequence / frame / name

    def openpose_path(self, sequence: str, frame: str, k: int) -> Path:
        return self._derived("openpose", sequence, frame, f"k{k}.color_keypoints.json")

    def epropnp_path(self, sequence: str, frame: str, k: int) -> Path:
        return self._derived("epro_pnp", sequence, frame, f"k{k}.obj_coor.pkl")

    def coor_map_path(self, sequence: str, frame: str, k: int) -> Path:
        return self._derived("object_coor_maps", sequence, frame, f"k{k}.obj_coor.pkl")

    def full_mask_half_path(self, sequence: str, frame: str, k: int) -> Path:
        """StackFLOW's half-resolution un-occluded mask ``object_coor_maps/…/k<k>.mask_full.jpg``."""
        return self._derived("object_coor_maps", sequence, frame, f"k{k}.mask_full.jpg")

    # --- annotations -----------------------------------------------------------------------------------

    def annotations(
        self,
        split: Literal["train", "test"] | None = "test",
        camera: int = 1,
        *,
        on_missing: Literal["raise", "skip"] = "raise",
        smplh_fit: str = "fit02",
        object_fit: str = "fit01",
        sequences: Sequence[str] | None = None,
    ) -> Iterator[HOIAnnotation]:
        """Yield one :class:`HOIAnnotation` per frame that has both fits, for Kinect ``camera``.

        ``split=None`` walks every sequence on disk; otherwise the names of ``split.json``, in file order;
        ``sequences`` names the sequences itself (``split`` is then ignored).
        A listed sequence missing on disk raises FileNotFoundError (``on_missing="raise"``) or is skipped.
        Sequences whose ``kinects`` do not include ``camera`` are skipped; so are frames without a fit.
        """
        if sequences is not None:
            names = list(sequences)
        elif split is None:
            names = self.sequences()
        elif split in ("train", "test"):
            names = self.split()[split]
        else:
            raise ValueError(f"split must be 'train', 'test' or None, got {split!r}")
        if on_missing not in ("raise", "skip"):
            raise ValueError(f"on_missing must be 'raise' or 'skip', got {on_missing!r}")
        for sequence in names:
            if not self.sequence_dir(sequence).is_dir():
                if on_missing == "raise":
                    raise FileNotFoundError(
                        f"sequence {sequence!r} from {self.root / 'split.json'} ({split}) is not under "
                        f"{self.root / 'sequences'}; pass on_missing='skip' for a partial download"
                    )
                continue
            if camera not in self.sequence_info(sequence).kinects:
                continue
            for frame in self.frames(sequence):
                body = self.read_smplh_fit(sequence, frame, fit_name=smplh_fit)
                obj = self.read_object_fit(sequence, frame, fit_name=object_fit)
                if body is None or obj is None:
                    continue
                source = self.smplh_fit_path(sequence, frame, fit_name=smplh_fit)
                yield self.fit_annotation(sequence, frame, camera, body, obj, source=str(source))

    def fit_annotation(
        self,
        sequence: str,
        frame: str,
        camera: int,
        body: dict[str, np.ndarray],
        obj: dict[str, np.ndarray],
        *,
        source: str,
        dataset: Literal["behave", "behave_30fps"] = "behave",
    ) -> HOIAnnotation:
        """The :class:`HOIAnnotation` of one frame's fits seen by Kinect ``camera``: ``body`` = {pose (156,),
        betas (10,), trans (3,)} and ``obj`` = {angle (3,), trans (3,)}, world frame (a 1 fps pickle pair or
        a 30 fps npz row, which mean the same). 30 fps frames get the millisecond image id."""
        info = self.sequence_info(sequence)
        intr, R_wc, t_wc = self._cached_camera(sequence, camera)
        return HOIAnnotation(
            img_id=behave_image_id(sequence, frame, camera, millis=dataset == "behave_30fps"),
            dataset=dataset,
            sequence=sequence,
            frame=frame,
            camera=camera,
            gender=info.gender,
            body_model="smplh",
            betas=body["betas"],
            pose=np.asarray(body["pose"]).reshape(52, 3),
            transl=body["trans"],
            object_name=info.object_name,
            object_template=self.object_template_path(info.object_name),
            object_R=axis_angle_to_matrix_np(obj["angle"]),
            object_t=obj["trans"],
            K=intr.K,
            R_wc=R_wc,
            t_wc=t_wc,
            image_size=(intr.width, intr.height),
            image_path=self.image_path(sequence, frame, camera),
            source=source,
        )

    def _cached_camera(self, sequence: str, k: int) -> tuple[Intrinsics, np.ndarray, np.ndarray]:
        # A sequence's thousands of frames share its four cameras: read each calibration once.
        key = (sequence, k)
        if key not in self._camera_cache:
            self._camera_cache[key] = self.camera(sequence, k)
        return self._camera_cache[key]
