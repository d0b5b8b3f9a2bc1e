"""Writing rendered views: atomic PNG / JPEG images and masks, contact sheets, mask overlays.

Arrays are RGB (H, W, 3) uint8 or grey (H, W) uint8; cv2 does the encoding (it wants BGR, converted
here). Every file is written to a temporary name in its folder and renamed (:mod:`hoi.io.atomic`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from hoi.io.atomic import output_path

__all__ = ["contact_sheet", "linear_to_srgb", "mask_overlay", "srgb_to_linear", "write_image", "write_mask"]

_SUFFIXES = (".png", ".jpg", ".jpeg")
PERSON_TINT = (60, 140, 255)  # RGB
OBJECT_TINT = (255, 90, 40)


def srgb_to_linear(c) -> np.ndarray:
    """sRGB in [0, 1] → linear RGB (IEC 61966-2-1 decoding), float64."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(linear) -> np.ndarray:
    """Linear RGB → sRGB in [0, 1] (IEC 61966-2-1 encoding); the input is clipped to [0, 1] first."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _as_rgb_uint8(array: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(array)
    if a.dtype == bool:
        a = a.astype(np.uint8) * 255
    if a.dtype != np.uint8:
        raise ValueError(f"{what}: expected uint8 (or bool) pixels, got {a.dtype}")
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{what}: expected (H, W) or (H, W, 3), got {a.shape}")
    return a


def write_image(
    path: str | Path, array: np.ndarray, *, jpeg_quality: int = 95, atomic: bool = True, fsync: bool = True
) -> None:
    """Write (H, W, 3) RGB or (H, W) grey uint8 as PNG or JPEG (chosen by the extension), atomically
    (see :func:`hoi.io.atomic.output_path` for ``atomic`` and ``fsync``)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise ValueError(f"write_image {path}: extension must be one of {_SUFFIXES}")
    a = np.asarray(array)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"write_image {path}: expected (H, W) or (H, W, 3) uint8, got {a.shape} {a.dtype}")
    out = a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if suffix != ".png" else []
    with output_path(path, atomic=atomic, fsync=fsync) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(out), params):
            raise OSError(f"cv2 could not write {path}")


def write_mask(path: str | Path, mask: np.ndarray, *, atomic: bool = True, fsync: bool = True) -> None:
    """Write a (H, W) bool mask as 0 / 255 (PNG is lossless; JPEG needs thresholding at 127 on load)."""
    m = np.asarray(mask)
    if m.ndim != 2 or m.dtype != bool:
        raise ValueError(f"write_mask {path}: expected a (H, W) bool mask, got {m.shape} {m.dtype}")
    write_image(path, m.astype(np.uint8) * 255, atomic=atomic, fsync=fsync)


def mask_overlay(color: np.ndarray, person_mask: np.ndarray, object_mask: np.ndarray, *, alpha: float = 0.5):
    """(H, W, 3) uint8: ``color`` tinted blue where the person is and orange where the object is."""
    img = _as_rgb_uint8(color, "mask_overlay color").astype(np.float64)
    for mask, tint, name in (
        (person_mask, PERSON_TINT, "person_mask"),
        (object_mask, OBJECT_TINT, "object_mask"),
    ):
        m = np.asarray(mask, dtype=bool)
        if m.shape != img.shape[:2]:
            raise ValueError(f"mask_overlay: {name} is {m.shape}, the image is {img.shape[:2]}")
        img[m] = (1.0 - alpha) * img[m] + alpha * np.asarray(tint, dtype=np.float64)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def contact_sheet(
    tiles: Sequence[np.ndarray],
    *,
    columns: int,
    tile_size: int | tuple[int, int],
    labels: Sequence[str] | None = None,
) -> np.ndarray:
    """Grid of tiles (uint8 RGB / grey, or bool masks), each fitted into ``tile_size`` (w, h) keeping
    its aspect (black borders), with an optional label in its top-left corner. Returns uint8 RGB
    (rows·h, columns·w, 3)."""
    if not tiles:
        raise ValueError("contact_sheet: no tiles")
    if columns < 1:
        raise ValueError(f"contact_sheet: columns must be >= 1, got {columns}")
    tw, th = (tile_size, tile_size) if isinstance(tile_size, int) else tile_size
    if tw < 1 or th < 1:
        raise ValueError(f"contact_sheet: tile_size must be positive, got {tile_size}")
    if labels is not None and len(labels) != len(tiles):
        raise ValueError(f"contact_sheet: {len(labels)} labels for {len(tiles)} tiles")
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * th, columns * tw, 3), dtype=np.uint8)
    for k, tile in enumerate(tiles):
        t = _as_rgb_uint8(tile, f"contact_sheet tile {k}")
        s = min(tw / t.shape[1], th / t.shape[0])
        w, h = max(1, round(t.shape[1] * s)), max(1, round(t.shape[0] * s))
        t = cv2.resize(t, (w, h), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        r, c = divmod(k, columns)
        y0, x0 = r * th + (th - h) // 2, c * tw + (tw - w) // 2
        sheet[y0 : y0 + h, x0 : x0 + w] = t
        if labels is not None and labels[k]:
            scale = max(0.3, th / 256.0)
            org = (c * tw + 4, r * th + int(14 * scale) + 4)
            # A dark outline keeps the white text readable on any tile.
            cv2.putText(
                sheet, str(labels[k]), org, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (0, 0, 0), 3, cv2.LINE_AA
            )
            cv2.putText(
                sheet,
                str(labels[k]),
                org,
                cv2.FONT_HERSHEY_SIMPLEX,
                0.5 * scale,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
    return sheet
