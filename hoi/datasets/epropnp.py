"""StackFLOW's EPro-PnP 2D–3D correspondences and GT coordinate maps.

Formats: docs/method.md §9.3, docs/datasets.md §3.3–3.4.

* ``*.object_coor.<obj>.pkl`` (demo) / ``epro_pnp/<seq>/<frame>/k<c>.obj_coor.pkl`` (datasets):
  ``{x3d (4096, 3), x2d (4096, 2), w2d (4096, 2)[, pose_opt (7,)]}`` float32.
* ``object_coor_maps/<seq>/<frame>/k<c>.obj_coor.pkl``: ``{u, l, h, w: int, coor (h, w, 3) float32}`` at
  half resolution, or an empty dict when the object is not rendered.
"""

from __future__ import annotations

import pickle  # writing only: every read goes through hoi.io.safe_pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hoi.io.atomic import atomic_write_bytes
from hoi.io.safe_pickle import safe_load_pickle

__all__ = [
    "GRID_PAD",
    "GRID_SIZE",
    "EProPnP",
    "ObjectCoorMap",
    "epropnp_grid",
    "grid_square",
    "read_at_cells",
    "read_epropnp",
    "read_object_coor_map",
    "write_epropnp",
]

GRID_SIZE = 64  # EPro-PnP's output map is 64 × 64 (docs/method.md §9.3)
GRID_PAD = 1.5  # crop side = 1.5 · max side of the object box (EPro-PnP's pad ratio)


@dataclass(frozen=True, eq=False)  # eq=False: array fields
class EProPnP:
    """EPro-PnP output for one object in one image.

    x3d: (N, 3) float32, metres, centred-template frame (N = 64·64 grid cells, row-major, y outer).
    x2d: (N, 2) float32, full-resolution pixels (x, y) of the grid cells; may lie outside the image.
    w2d: (N, 2) float32 ≥ 0, per-axis weights of the L1 reprojection loss.
    pose_opt: (7,) float32 translation xyz then quaternion wxyz, or None (absent in the demo files).
    """

    x3d: np.ndarray
    x2d: np.ndarray
    w2d: np.ndarray
    pose_opt: np.ndarray | None = None


def grid_square(object_box, pad: float = GRID_PAD) -> tuple[float, float, float]:
    """``(x0, y0, side)`` full-resolution pixels of EPro-PnP's square crop around an inclusive xyxy object box:
    side ``pad · max(x2 − x1, y2 − y1)``, centred on the box, ``(x0, y0)`` its top-left corner."""
    x1, y1, x2, y2 = (float(v) for v in object_box)
    side = pad * max(x2 - x1, y2 - y1)
    return (x1 + x2) / 2 - side / 2, (y1 + y2) / 2 - side / 2, side


def epropnp_grid(object_box, size: int = GRID_SIZE, pad: float = GRID_PAD) -> np.ndarray:
    """(size², 2) pixels of EPro-PnP's grid over an inclusive xyxy object box: cell (r, c) =
    ``(x0 + c·s/size, y0 + r·s/size)`` of :func:`grid_square`'s crop, row-major with y outer
    (docs/method.md §9.3)."""
    x0, y0, s = grid_square(object_box, pad)
    r, c = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    return np.stack([x0 + c * s / size, y0 + r * s / size], axis=-1).reshape(-1, 2)


def read_at_cells(a: np.ndarray, x2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The values of a map ``a`` (H, W, …) at the nearest pixel of each grid cell ``x2d`` (N, 2), 0 (False)
    for cells outside the image, and which cells fall inside (N,). A rendered coordinate map is read at the
    nearest pixel: a bilinear read would blend surface coordinates with the map's zeros at the silhouette."""
    H, W = a.shape[:2]
    col, row = np.rint(x2d[:, 0]).astype(np.int64), np.rint(x2d[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    out = np.zeros((len(x2d), *a.shape[2:]), dtype=a.dtype)
    out[inside] = a[row[inside], col[inside]]
    return out, inside


def _load_dict(path: Path) -> dict:
    data = safe_load_pickle(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict, got {type(data).__name__}")
    return data


def _array(path: Path, data: dict, key: str, width: int | None) -> np.ndarray:
    if key not in data:
        raise ValueError(f"{path}: field '{key}' is missing (keys: {sorted(map(str, data))})")
    value = np.asarray(data[key])
    if not np.issubdtype(value.dtype, np.number) or np.issubdtype(value.dtype, np.complexfloating):
        raise ValueError(f"{path}: field '{key}' has dtype {value.dtype}; expected a real number array")
    if width is not None and (value.ndim != 2 or value.shape[1] != width):
        raise ValueError(f"{path}: field '{key}' has shape {value.shape}; expected (N, {width})")
    if not np.isfinite(value).all():
        raise ValueError(f"{path}: field '{key}' contains NaN or inf")
    return value.astype(np.float32, copy=False)


def read_epropnp(path: str | Path) -> EProPnP:
    """Read an EPro-PnP pickle through the allowlist unpickler, checking keys, shapes and dtypes.

    Raises FileNotFoundError for a missing file and ValueError naming the file and the key otherwise.
    Unknown extra keys are ignored.
    """
    path = Path(path)
    data = _load_dict(path)
    x3d = _array(path, data, "x3d", 3)
    x2d = _array(path, data, "x2d", 2)
    w2d = _array(path, data, "w2d", 2)
    for key, value in (("x2d", x2d), ("w2d", w2d)):
        if len(value) != len(x3d):
            raise ValueError(f"{path}: field '{key}' has {len(value)} rows but 'x3d' has {len(x3d)}")
    if (w2d < 0).any():
        raise ValueError(f"{path}: field 'w2d' has negative weights; expected ≥ 0")
    pose_opt = None
    if data.get("pose_opt") is not None:
        pose_opt = _array(path, data, "pose_opt", None).reshape(-1)
        if pose_opt.shape != (7,):
            raise ValueError(
                f"{path}: field 'pose_opt' has {pose_opt.size} numbers; expected 7 (t xyz, q wxyz)"
            )
    return EProPnP(x3d=x3d, x2d=x2d, w2d=w2d, pose_opt=pose_opt)


def write_epropnp(path: str | Path, x3d: np.ndarray, x2d: np.ndarray, w2d: np.ndarray) -> None:
    """Write ``{x3d (N, 3), x2d (N, 2), w2d (N, 2)}`` float32 in the official pickle layout, atomically.

    Plain dicts of numpy arrays, which the restricted unpickler of :func:`read_epropnp` (and StackFLOW's own
    loader) reads; the same checks as the reader run first, so a file it would refuse is never written.
    """
    path = Path(path)
    arrays = {
        k: np.ascontiguousarray(v, dtype=np.float32) for k, v in (("x3d", x3d), ("x2d", x2d), ("w2d", w2d))
    }
    for key, width in (("x3d", 3), ("x2d", 2), ("w2d", 2)):
        a = arrays[key]
        if a.ndim != 2 or a.shape[1] != width or len(a) != len(arrays["x3d"]) or not np.isfinite(a).all():
            raise ValueError(f"write_epropnp({path}): {key} must be finite (N, {width}), got {a.shape}")
    if (arrays["w2d"] < 0).any():
        raise ValueError(f"write_epropnp({path}): w2d must be ≥ 0")
    atomic_write_bytes(path, pickle.dumps(arrays, protocol=4))


@dataclass(frozen=True, eq=False)
class ObjectCoorMap:
    """GT object-coordinate map of the visible surface, half-resolution pixels.

    u, l: top row and left column of the box; h, w: its size. coor: (h, w, 3) float32, centred-template
    coordinates ``Rᵀ (p_cam − t)`` in metres, 0 off the object.
    """

    u: int
    l: int
    h: int
    w: int
    coor: np.ndarray


def read_object_coor_map(path: str | Path) -> ObjectCoorMap | None:
    """Read ``k<c>.obj_coor.pkl``; None for the empty dict StackFLOW writes when the object is not visible."""
    path = Path(path)
    data = _load_dict(path)
    if not data:
        return None
    box = {}
    for key in ("u", "l", "h", "w"):
        if key not in data:
            raise ValueError(f"{path}: field '{key}' is missing")
        value = np.asarray(data[key])
        if value.size != 1 or not np.issubdtype(value.dtype, np.number) or value.reshape(()) % 1 != 0:
            raise ValueError(f"{path}: field '{key}' must be one integer, got {data[key]!r}")
        box[key] = int(value.reshape(()))
    coor = _array(path, data, "coor", None)
    if coor.shape != (box["h"], box["w"], 3):
        raise ValueError(f"{path}: field 'coor' has shape {coor.shape}; expected ({box['h']}, {box['w']}, 3)")
    return ObjectCoorMap(coor=coor, **box)
