"""Binary masks of BEHAVE / InterCap / StackFLOW: 8-bit grey JPEG or PNG, foreground = value > 127.

JPEG ringing makes values near 0/255 noisy, hence the threshold (docs/datasets.md §1.6). The 30 fps downloads
are PNG while the 1 fps ones are JPEG, so a mask is looked up as ``.png`` first, then ``.jpg``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image

__all__ = ["MASK_THRESHOLD", "find_mask", "image_size", "mask_bbox", "read_image", "read_mask"]

MASK_THRESHOLD = 127
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _candidates(path: Path) -> list[Path]:
    # Path("k1.person_mask").suffix is ".person_mask", so only strip real image suffixes.
    has_suffix = path.suffix.lower() in _IMAGE_SUFFIXES
    base = path.with_suffix("") if has_suffix else path
    candidates = [base.with_name(base.name + ".png"), base.with_name(base.name + ".jpg")]
    return candidates + ([path] if has_suffix and path not in candidates else [])


def find_mask(path: str | Path) -> Path | None:
    """The existing file for a mask path given with or without extension (``.png`` first), else None."""
    for candidate in _candidates(Path(path)):
        if candidate.is_file():
            return candidate
    return None


def _decode(path: Path, flags: int) -> np.ndarray:
    # np.fromfile + imdecode: cv2.imread silently returns None and mishandles some non-ASCII paths.
    image = cv2.imdecode(np.fromfile(path, dtype=np.uint8), flags)
    if image is None:
        raise ValueError(f"{path}: cannot decode image")
    return image


def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask as (H, W) bool (grey value > 127), trying ``<base>.png``, ``<base>.jpg``, then the path
    as given (e.g. ``.jpeg``).

    Raises FileNotFoundError naming the paths tried, ValueError if the file cannot be decoded.
    """
    found = find_mask(path)
    if found is None:
        tried = ", ".join(str(p) for p in _candidates(Path(path)))
        raise FileNotFoundError(f"mask not found; tried {tried}")
    return _decode(found, cv2.IMREAD_GRAYSCALE) > MASK_THRESHOLD


def read_image(path: str | Path) -> np.ndarray:
    """Read a colour image as (H, W, 3) uint8 **RGB**."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    return cv2.cvtColor(_decode(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` in pixels of a JPEG/PNG, read from the header without decoding pixels."""

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except OSError as err:
        raise ValueError(f"{path}: cannot read image header ({err})") from err


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Tight box ``(x1, y1, x2, y2)`` of a (H, W) bool mask, inclusive pixel indices.

    Raises ValueError for an empty mask (there is no box).
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {mask.shape}")
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        raise ValueError("mask is empty: no foreground pixel, so no bounding box")
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])
