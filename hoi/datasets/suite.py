"""The suite's dataset contract: the files ``invoke render`` writes, and how every reader gets them back.

Suite layout (``DIR`` = the render's ``--out``)::

    DIR/manifest.jsonl            one JSON object per finished instance, sorted by ``instance_id``
    DIR/manifest.shardIII-of-NNN.jsonl   a shard's manifest until ``invoke merge``
    DIR/config.yaml               the render config;  DIR/run.json  its fingerprint (see render.run_folder)
    DIR/templates.json, DIR/templates/   the object templates (:mod:`hoi.templates`)
    DIR/<id>/instance.json        {"format_version", "instance" (world frame), "gates", "views": ["k00", …]}
    DIR/<id>/kVV_{color.jpg|png, person_mask.png, object_mask.png, object_mask_full.png,
                  depth.exr, object_coords.exr, params.json}

``params.json`` holds one view: the instance in the **camera** frame (``pose_rotmat[0]`` = R_hoi in the
camera frame, ``t_hoi`` = camera-frame pelvis), the camera (K, R_wc, t_wc, size) and the 2-D annotations;
:func:`params_to_json` / :func:`params_from_json` convert it to and from a :class:`ViewAnnotation`.

Format versions: 1 (the first release) stored the view's seed in ``seed`` and nothing else about the
instance's own seed or source; 2 adds ``instance_seed`` and ``source`` so that the round trip is exact.
Both are read.

The official augmented layout (docs/method.md §10, docs/datasets.md §3.7) is read by
:class:`OfficialAugDataset`.

Instance ids become folder names, so every id that enters (manifest, ``instance.json``, a source) is
checked with :func:`validate_instance_id`.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hoi.body import body25
from hoi.datasets.camera import KINECT
from hoi.datasets.masks import mask_bbox, read_mask
from hoi.instance import HOIInstance, default_gender, pose_body, relative_object_pose
from hoi.io.bounds import FileLimitError
from hoi.io.bounds import read_json as bounded_read_json
from hoi.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from hoi.templates import TemplateLibrary

__all__ = [
    "FORMAT_VERSION",
    "INSTANCE_FILE",
    "MANIFEST",
    "READABLE_VERSIONS",
    "VIEW_KINDS",
    "OfficialAugDataset",
    "SuiteDataset",
    "ViewAnnotation",
    "append_manifest",
    "inside",
    "instance_record",
    "manifest_text",
    "official_folder",
    "params_from_json",
    "params_to_json",
    "read_instance_json",
    "read_manifest",
    "shard_manifest_name",
    "validate_instance_id",
    "validate_object_name",
    "view_file",
    "view_index",
    "view_name",
]

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
MANIFEST = "manifest.jsonl"
INSTANCE_FILE = "instance.json"
VIEW_KINDS = ("color", "person_mask", "object_mask", "object_mask_full", "depth", "object_coords", "params")
_SUFFIX = {
    "person_mask": ".png",
    "object_mask": ".png",
    "object_mask_full": ".png",
    "depth": ".exr",
    "object_coords": ".exr",
    "params": ".json",
}
COLOR_FORMATS = ("jpg", "png")

# --- names ----------------------------------------------------------------------------------------------

_ID = re.compile(r"[A-Za-z0-9_.-]+")


def validate_instance_id(key, *, where: str) -> str:
    """``key`` if it is a plain name (letters, digits, ``_ - .``; no leading dot; not ``.``/``..``), else
    ValueError naming ``where``. Ids become folder names under ``--out``: nothing else may pass."""
    if not isinstance(key, str):
        raise ValueError(f"{where}: field 'instance_id' must be a string, got {type(key).__name__} {key!r}")
    if not key or not _ID.fullmatch(key) or key.startswith("."):
        raise ValueError(
            f"{where}: instance_id {key!r} is not a plain name (letters, digits, '_', '-', '.'; "
            "no leading dot, no path separator)"
        )
    return key


def validate_object_name(name, *, where: str) -> str:
    """``name`` if it is a plain name like an instance id (object names become template file names),
    else ValueError naming ``where`` and the field ``object_name``."""
    if not isinstance(name, str) or not name or not _ID.fullmatch(name) or name.startswith("."):
        raise ValueError(
            f"{where}: field 'object_name' {name!r} is not a plain name (letters, digits, '_', '-', '.'; "
            "no leading dot, no path separator)"
        )
    return name


def inside(
    root: str | Path, path: str | Path, *, what: str = "path", folder: str = "the output folder"
) -> Path:
    """``path`` resolved (symlinks followed), checked to lie strictly inside ``root``; else ValueError.

    Every path the writer deletes or replaces goes through this first, and so does every file a dataset
    reader copies (``folder="the dataset"``): a symlink that leaves the dataset is not followed.
    """
    root_r = Path(root).resolve()
    p = Path(path).resolve()
    if p == root_r or not p.is_relative_to(root_r):
        raise ValueError(f"{what} {path} resolves to {p}, which is not inside {folder} {root_r}")
    return p


def view_name(view: int) -> str:
    """``k00`` … for view index ``view``."""
    return f"k{int(view):02d}"


def view_index(name: str, *, where: str = "views") -> int:
    if not (isinstance(name, str) and re.fullmatch(r"k\d{2,}", name)):
        raise ValueError(f"{where}: view name {name!r} is not of the form kVV")
    return int(name[1:])


def view_file(view: int, kind: str, *, color_format: str = "jpg") -> str:
    """The file name of one view's ``kind`` (see :data:`VIEW_KINDS`), e.g. ``k03_object_mask_full.png``."""
    if kind == "color":
        if color_format not in COLOR_FORMATS:
            raise ValueError(f"color_format {color_format!r}; expected one of {COLOR_FORMATS}")
        return f"{view_name(view)}_color.{color_format}"
    if kind not in _SUFFIX:
        raise ValueError(f"unknown view kind {kind!r}; expected one of {VIEW_KINDS}")
    return f"{view_name(view)}_{kind}{_SUFFIX[kind]}"


def shard_manifest_name(shard: tuple[int, int]) -> str:
    """``manifest.jsonl`` for an unsharded run, ``manifest.shardIII-of-NNN.jsonl`` for shard I of N."""
    i, n = shard
    return MANIFEST if n == 1 else f"manifest.shard{i:03d}-of-{n:03d}.jsonl"


# --- manifest -------------------------------------------------------------------------------------------


def read_manifest(path: str | Path, *, torn_tail_ok: bool = True) -> list[dict]:
    """Entries of a ``manifest.jsonl`` (missing file: none). Each line must be a JSON object with a plain
    string ``instance_id``; an error names ``file:line``. A torn last line (a kill mid-append) is dropped
    when ``torn_tail_ok``."""
    path = Path(path)
    if not path.is_file():
        return []
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not UTF-8 text ({err})") from None
    lines = text.split("\n")
    torn_tail = torn_tail_ok and not text.endswith("\n")  # the last line was never completed
    entries = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        try:
            entry = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            if torn_tail and n == len(lines):
                continue
            raise ValueError(
                f"{where}: corrupt manifest line (not JSON); delete the line or re-render"
            ) from None
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: a manifest line must be a JSON object, got {type(entry).__name__}")
        if "instance_id" not in entry:
            raise ValueError(f"{where}: field 'instance_id' is missing")
        validate_instance_id(entry["instance_id"], where=where)
        entries.append(entry)
    return entries


def manifest_text(entries: list[dict]) -> str:
    """Manifest bytes: one sorted-key line per entry, in ``instance_id`` order (canonical)."""
    ordered = sorted(entries, key=lambda e: e["instance_id"])
    return "".join(json.dumps(e, sort_keys=True, allow_nan=False) + "\n" for e in ordered)


def append_manifest(path: str | Path, entry: dict) -> None:
    """Append one line and flush it to disk (a kill leaves at most a torn last line)."""
    validate_instance_id(entry.get("instance_id"), where=str(path))
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(entry, sort_keys=True, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())


# --- instance.json --------------------------------------------------------------------------------------


def instance_record(inst: HOIInstance, gates: dict, views: list[str]) -> dict:
    """The content of ``<id>/instance.json``: the world-frame instance, its gate report, its view names."""
    return {
        "format_version": FORMAT_VERSION,
        "instance": inst.to_json(),
        "gates": gates,
        "views": list(views),
    }


def _read_json(path: Path) -> dict:
    try:
        data = bounded_read_json(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing") from None
    except FileLimitError:
        raise
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: unreadable JSON ({type(err).__name__}: {err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def _version(d: dict, where: str) -> int:
    v = d.get("format_version", 1)
    if v not in READABLE_VERSIONS:
        raise ValueError(f"{where}: field 'format_version' is {v!r}; this reader knows {READABLE_VERSIONS}")
    return int(v)


def read_instance_json(path: str | Path, *, key: str | None = None) -> tuple[HOIInstance, dict]:
    """``(world-frame instance, the whole record)`` of an ``instance.json``. The instance id is checked
    to be a plain name and, when ``key`` is given, to equal it (the folder name)."""
    path = Path(path)
    data = _read_json(path)
    _version(data, str(path))
    if not isinstance(data.get("instance"), dict):
        raise ValueError(f"{path}: field 'instance' is missing or not an object")
    validate_instance_id(data["instance"].get("instance_id"), where=f"{path}: instance")
    validate_object_name(data["instance"].get("object_name"), where=f"{path}: instance")
    inst = HOIInstance.from_json(data["instance"], where=str(path))
    if key is not None and inst.instance_id != key:
        raise ValueError(f"{path}: instance_id {inst.instance_id!r} differs from its manifest id {key!r}")
    views = data.get("views", [])
    if not isinstance(views, list):
        raise ValueError(f"{path}: field 'views' must be a list of view names")
    for name in views:
        view_index(name, where=f"{path}: views")
    return inst, data


# --- params.json ↔ ViewAnnotation -------------------------------------------------------------------------

Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class ViewAnnotation:
    """One view, parsed and checked.

    instance: the HOI in the **camera** frame (pose[0] = R_hoi camera frame, t_hoi = camera pelvis, m).
    K (3, 3) pixels; R_wc (3, 3), t_wc (3,) world → camera (identity for the official layout, whose
    params are already in the camera frame); width, height pixels.
    joints_2d (22, 2) SMPL-order joints, body25_2d (25, 2) OpenPose BODY_25, pixels (NaN when unknown).
    person_box, object_box (amodal), hoi_box (their union): inclusive xyxy pixels, or None (empty mask).
    visible_ratio: visible share of the object's amodal mask. seed: the view's seed.
    """

    instance: HOIInstance
    K: np.ndarray
    R_wc: np.ndarray
    t_wc: np.ndarray
    width: int
    height: int
    joints_2d: np.ndarray
    body25_2d: np.ndarray
    person_box: Box | None
    object_box: Box | None
    hoi_box: Box | None
    visible_ratio: float
    seed: int

    def world_instance(self) -> HOIInstance:
        """The instance back in the world frame (``x_w = R_wcᵀ (x_c − t_wc)``)."""
        return self.instance.in_frame(self.R_wc.T, -self.R_wc.T @ self.t_wc)


def union_box(a: Box | None, b: Box | None) -> Box | None:
    if a is None or b is None:
        return None
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def _arr(d: dict, key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    if key not in d:
        raise ValueError(f"{where}: field {key!r} is missing")
    try:
        a = np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: field {key!r} is not an array of numbers") from None
    if a.shape != shape:
        raise ValueError(f"{where}: field {key!r} has shape {a.shape}, expected {shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{where}: field {key!r} contains NaN or inf")
    return a


def _box(v, where: str, name: str) -> Box | None:
    if v is None:
        return None
    if not (isinstance(v, list | tuple) and len(v) == 4 and all(isinstance(x, int) for x in v)):
        raise ValueError(f"{where}: field 'boxes.{name}' must be 4 integers (x1, y1, x2, y2) or null")
    return tuple(int(x) for x in v)


def _field(d: dict, key: str, types, where: str):
    if key not in d:
        raise ValueError(f"{where}: field {key!r} is missing")
    if not isinstance(d[key], types) or isinstance(d[key], bool):
        raise ValueError(f"{where}: field {key!r} has the wrong type ({type(d[key]).__name__})")
    return d[key]


def params_to_json(a: ViewAnnotation) -> dict:
    """``params.json`` content (current :data:`FORMAT_VERSION`) of one view."""

    ci = a.instance
    R_obj, t_obj = ci.object_pose()
    return {
        "format_version": FORMAT_VERSION,
        "body_model": ci.body_model,
        "shape": ci.shape.tolist(),
        "pose_rotmat": ci.pose.tolist(),  # (22, 3, 3): [0] global orientation in the camera frame
        "pose_axis_angle": matrix_to_axis_angle(torch.as_tensor(ci.pose)).tolist(),
        "t_hoi": ci.t_hoi.tolist(),  # camera-frame pelvis, metres
        "gender": ci.gender,
        "camera": {
            "K": np.asarray(a.K).tolist(),
            "R_wc": np.asarray(a.R_wc).tolist(),
            "t_wc": np.asarray(a.t_wc).tolist(),
            "width": int(a.width),
            "height": int(a.height),
        },
        "object": {
            "name": ci.object_name,
            "R": R_obj.tolist(),
            "t": t_obj.tolist(),
            "R_rel": ci.R_rel.tolist(),
            "t_rel": ci.t_rel.tolist(),
        },
        "joints_2d": np.asarray(a.joints_2d).tolist(),  # (22, 2) SMPL-order body joints, pixels
        "body25_2d": np.asarray(a.body25_2d).tolist(),  # (25, 2) OpenPose BODY_25, pixels
        "boxes": {
            "person": list(a.person_box) if a.person_box else None,
            "object": list(a.object_box) if a.object_box else None,
            "hoi": list(a.hoi_box) if a.hoi_box else None,
        },
        "visible_ratio": float(a.visible_ratio),
        "instance_id": ci.instance_id,
        "interaction": ci.interaction,
        "source": ci.source,
        "instance_seed": int(ci.seed),
        "seed": int(a.seed),
    }


def params_from_json(d: dict, *, where: str = "params.json") -> ViewAnnotation:
    """Inverse of :func:`params_to_json`; reads format versions 1 and 2. Errors name ``where`` and the field."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    version = _version(d, where)
    obj = _field(d, "object", dict, where)
    cam = _field(d, "camera", dict, where)
    boxes = _field(d, "boxes", dict, where)
    validate_instance_id(d.get("instance_id"), where=where)
    inst = HOIInstance.from_json(
        {
            "instance_id": d["instance_id"],
            "body_model": _field(d, "body_model", str, where),
            "shape": d.get("shape"),
            "pose": d.get("pose_rotmat"),
            "t_hoi": d.get("t_hoi"),
            "object_name": _field(obj, "name", str, f"{where}: object"),
            "R_rel": obj.get("R_rel"),
            "t_rel": obj.get("t_rel"),
            "gender": d.get("gender", "neutral"),
            "interaction": d.get("interaction", ""),
            # v1 wrote only the view seed, and no source: the instance's own are unknown there.
            "source": d.get("source", "") if version >= 2 else "",
            "seed": d.get("instance_seed", 0) if version >= 2 else 0,
        },
        where=where,
    )
    w, h = _field(cam, "width", int, f"{where}: camera"), _field(cam, "height", int, f"{where}: camera")
    ratio = _field(d, "visible_ratio", int | float, where)
    return ViewAnnotation(
        instance=inst,
        K=_arr(cam, "K", (3, 3), f"{where}: camera"),
        R_wc=_arr(cam, "R_wc", (3, 3), f"{where}: camera"),
        t_wc=_arr(cam, "t_wc", (3,), f"{where}: camera"),
        width=w,
        height=h,
        joints_2d=_arr(d, "joints_2d", (22, 2), where),
        body25_2d=_arr(d, "body25_2d", (25, 2), where),
        person_box=_box(boxes.get("person"), where, "person"),
        object_box=_box(boxes.get("object"), where, "object"),
        hoi_box=_box(boxes.get("hoi"), where, "hoi"),
        visible_ratio=float(ratio),
        seed=int(_field(d, "seed", int, where)),
    )


# --- the suite dataset ----------------------------------------------------------------------------------


class SuiteDataset:
    """A dataset written by ``invoke render`` (merged manifest), read through the contract above."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / MANIFEST
        if self.root.is_file():
            raise NotADirectoryError(
                f"{self.root}: a file, not a dataset folder (give the folder `invoke render` wrote)"
            )
        if not path.is_file():
            shards = sorted(self.root.glob("manifest.shard*-of-*.jsonl"))
            hint = f"; run `invoke merge --out {self.root}` first" if shards else " (render a dataset first)"
            raise FileNotFoundError(f"{path}: not a dataset written by `invoke render` (no manifest){hint}")
        self.entries: dict[str, dict] = {}
        for e in read_manifest(path):
            if e["instance_id"] in self.entries:
                raise ValueError(f"{path}: instance_id {e['instance_id']!r} is listed twice")
            self.entries[e["instance_id"]] = e
        self._records: dict[str, tuple[HOIInstance, dict]] = {}

    def instance_ids(self) -> list[str]:
        """Finished instances (at least one view), sorted."""
        return sorted(k for k, e in self.entries.items() if e.get("views", 1) != 0)

    def _record(self, key: str) -> tuple[HOIInstance, dict]:
        if key not in self.entries:
            raise KeyError(f"{self.root}: instance {key!r} is not in {MANIFEST}")
        if key not in self._records:
            self._records[key] = read_instance_json(self.root / key / INSTANCE_FILE, key=key)
        return self._records[key]

    def instance(self, key: str) -> HOIInstance:
        """The world-frame instance of ``key``."""
        return self._record(key)[0]

    def gates(self, key: str) -> dict:
        return self._record(key)[1].get("gates", {})

    def views(self, key: str) -> list[int]:
        """The view indices present (0 … views − 1)."""
        return [view_index(n) for n in self._record(key)[1].get("views", [])]

    def view_path(self, key: str, view: int, kind: str) -> Path:
        folder = self.root / validate_instance_id(key, where=str(self.root))
        if kind == "color":
            for fmt in COLOR_FORMATS:
                p = folder / view_file(view, "color", color_format=fmt)
                if p.is_file():
                    return p
            return folder / view_file(view, "color")
        return folder / view_file(view, kind)

    def view(self, key: str, view: int) -> ViewAnnotation:
        path = self.view_path(key, view, "params")
        return params_from_json(_read_json(path), where=str(path))

    def templates(self):
        """The :class:`hoi.templates.TemplateLibrary` recorded with the dataset."""

        return TemplateLibrary.load(self.root)


# --- the official augmented layout (docs/method.md §10) ---------------------------------------------------------------


def official_folder(inst: HOIInstance) -> tuple[str, str, str]:
    """``(sequence, frame, avatar)`` folder names of ``inst`` in ``rendered_images/`` (each a plain name).

    Synthetic instances: ``Synthetic_<object>_<interaction>`` / ``t<id mod 10000>.000``; BEHAVE-style
    ids ``<seq>_<sec>_<cam>``: ``<seq>`` / ``t<sec>.000``; any other id: the id / ``t0000.000``. The
    avatar folder is the body model.
    """
    key = validate_instance_id(inst.instance_id, where="instance")
    if inst.source == "synthetic":
        seq = f"Synthetic_{inst.object_name}_{inst.interaction or 'none'}"
        frame = f"t{int(key) % 10000:04d}.000" if key.isdigit() else "t0000.000"
    else:
        parts = key.rsplit("_", 2)
        if len(parts) == 3 and parts[1].isdigit() and parts[0]:
            seq, frame = parts[0], f"t{int(parts[1]) % 10000:04d}.000"
        else:
            seq, frame = key, "t0000.000"
    for name in (seq, inst.body_model):
        validate_instance_id(name, where=f"instance {key}: official folder")
    return seq, frame, inst.body_model


def _mask_box(mask: np.ndarray) -> Box | None:

    return mask_bbox(mask) if mask.any() else None


class OfficialAugDataset:
    """StackFLOW's ``rendered_images/<seq>/<frame>/<avatar>/kVV_*`` augmented data (docs/method.md §10).

    ``root`` is the BEHAVE root (or any folder) holding ``rendered_images/``, or that folder itself.
    Views carry the fixed Kinect intrinsics scaled to the mask size, R_wc = I (the params are in the render
    camera), boxes from the masks (``object_mask`` is the amodal mask there), and a visible ratio
    estimated as the share of the object mask not covered by the person mask. Gender is male (docs/method.md §10).

    ``body`` (male SMPL-H for the official data): needed to turn the official ``transl`` (smplx
    semantics, pelvis = J0 + transl) into the pelvis, and to project the 2-D joints; without it, only
    files written with ``transl_is_pelvis`` (this suite's mirror) are readable, and joints are NaN.
    """

    def __init__(self, root: str | Path, *, body=None):
        root = Path(root)
        self.root = root if root.name == "rendered_images" else root / "rendered_images"
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: no rendered_images/ folder (official augmented layout)")
        self.body = body
        self._items: list[tuple[str, int]] = []
        for params in sorted(self.root.glob("*/*/*/k*_params.json")):
            seq, frame, avatar = params.parent.relative_to(self.root).parts
            key = f"{seq}/{frame}/{avatar}"
            for part in (seq, frame, avatar):
                validate_instance_id(part, where=str(params.parent))
            self._items.append((key, view_index(params.name.split("_", 1)[0], where=str(params))))

    def items(self) -> list[tuple[str, int]]:
        """``(folder key "<seq>/<frame>/<avatar>", view)`` pairs, sorted."""
        return list(self._items)

    def _folder(self, key: str) -> Path:
        parts = key.split("/")
        if len(parts) != 3:
            raise ValueError(f"{self.root}: key {key!r} is not <seq>/<frame>/<avatar>")
        for part in parts:
            validate_instance_id(part, where=str(self.root))
        return self.root.joinpath(*parts)

    def image_path(self, key: str, view: int) -> Path:
        return self._folder(key) / f"{view_name(view)}_hoi_color.jpg"

    def mask_paths(self, key: str, view: int) -> tuple[Path, Path]:
        """(person mask, amodal object mask)."""
        folder = self._folder(key)
        return folder / f"{view_name(view)}_person_mask.jpg", folder / f"{view_name(view)}_object_mask.jpg"

    def view_instance(self, key: str, view: int) -> HOIInstance:
        """The HOI of one view's ``params.json``, in the render camera's frame (the layout's own frame).

        ``transl`` is smplx's (pelvis = J0(β) + transl) unless the file says ``transl_is_pelvis``; J0 then
        needs ``body=`` of the file's ``body_model``.
        """

        path = self._folder(key) / f"{view_name(view)}_params.json"
        d = _read_json(path)
        sp = _field(d, "smplh_params", dict, str(path))
        ort = _field(d, "object_RT", dict, str(path))
        where = f"{path}: smplh_params"
        pose_aa = _arr(sp, "pose", (72,), where).reshape(24, 3)[:22]
        pose = axis_angle_to_matrix(torch.as_tensor(pose_aa)).numpy()
        betas = np.asarray(sp.get("betas"), dtype=np.float64)
        if betas.ndim != 1 or not np.isfinite(betas).all():
            raise ValueError(f"{where}: field 'betas' must be a flat list of finite numbers")
        transl = _arr(sp, "transl", (3,), where)
        body_model = str(d.get("body_model", "smplh"))
        if d.get("transl_is_pelvis", False):
            t_hoi = transl
        elif self.body is None:
            raise ValueError(f"{path}: 'transl' is smplx's (pelvis = J0 + transl); pass body= to read it")
        elif self.body.name != body_model:  # J0 depends on the model: another body's would shift the pelvis
            raise ValueError(
                f"{path}: field 'body_model' is {body_model!r}, but the body passed is {self.body.name!r}"
            )
        else:
            with torch.no_grad():
                j0 = self.body.rest_pelvis(torch.tensor(betas[None], dtype=self.body.dtype))[0].double()
            t_hoi = transl + j0.numpy()
        R_obj = _arr(ort, "R", (3, 3), f"{path}: object_RT")
        t_obj = _arr(ort, "T", (3,), f"{path}: object_RT")
        R_rel, t_rel = relative_object_pose(pose[0], t_hoi, R_obj, t_obj)
        seq = key.split("/")[0]
        name = validate_object_name(d.get("object_name") or _object_from_sequence(seq), where=str(path))
        return HOIInstance(
            instance_id=f"{key.replace('/', '_')}_{view_name(view)}",
            body_model=body_model,
            shape=betas,
            pose=pose,
            t_hoi=t_hoi,
            object_name=str(name),
            R_rel=R_rel,
            t_rel=t_rel,
            gender=default_gender("smplh"),
            source="official_aug",
        )

    def view(self, key: str, view: int) -> ViewAnnotation:

        inst = self.view_instance(key, view)
        person_path, object_path = self.mask_paths(key, view)
        person, obj = read_mask(person_path), read_mask(object_path)
        if person.shape != obj.shape:
            raise ValueError(f"{object_path}: size {obj.shape} differs from the person mask's {person.shape}")
        H, W = obj.shape
        K = KINECT.scaled(W, H).K
        j2d = np.full((22, 2), np.nan)
        k2d = np.full((25, 2), np.nan)
        if self.body is not None and self.body.name == inst.body_model:
            posed = pose_body(self.body, inst)
            j2d = _project(K, posed.joints)
            with torch.no_grad():
                k2d = _project(K, body25(self.body, posed.output)[0].double().numpy())
        pb, ob = _mask_box(person), _mask_box(obj)
        area = int(obj.sum())
        return ViewAnnotation(
            instance=inst,
            K=K,
            R_wc=np.eye(3),
            t_wc=np.zeros(3),
            width=W,
            height=H,
            joints_2d=j2d,
            body25_2d=k2d,
            person_box=pb,
            object_box=ob,
            hoi_box=union_box(pb, ob),
            visible_ratio=float((obj & ~person).sum() / area) if area else 0.0,
            seed=0,
        )


def _object_from_sequence(seq: str) -> str:
    """``Date03_Sub03_chairwood_sit`` → ``chairwood``; ``Synthetic_boxsmall_hold_front`` → ``boxsmall``."""
    parts = seq.split("_")
    if parts[0] == "Synthetic" and len(parts) >= 2:
        return parts[1]
    if len(parts) >= 3:
        return parts[2]
    raise ValueError(f"rendered_images/{seq}: cannot tell the object from the sequence name")


def _project(K: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points → (N, 2) pixels."""
    uv = points[:, :2] / points[:, 2:3]
    return uv * np.diag(K)[:2] + K[:2, 2]
