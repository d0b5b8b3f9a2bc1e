"""Binary masks of BEHAVE / InterCap / StackFLOW: 8-bit grey JPEG or PNG, foreground = value > 127.

JPEG ringing makes values near 0/255 noisy, hence the threshold (docs/datasets.md §1.6). The 30 fps downloads
are PNG while the 1 fps ones are JPEG, so a mask is looked up as ``.png`` first, then ``.jpg``.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from hoi.io.bounds import MAX_IMAGE_PIXELS, FileLimitError

__all__ = [
    "MASK_THRESHOLD",
    "amodal_and_visible",
    "check_image_pixels",
    "decode_image",
    "find_mask",
    "full_resolution_mask",
    "header_size",
    "image_size",
    "mask_bbox",
    "png_bit_depth",
    "read_image",
    "read_mask",
    "unoccluded_mask",
    "visible_ratio",
]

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


# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic): they carry the frame size.
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _JPEG_SOF and i + 9 <= len(data):
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return width, height
        if marker == 0xDA:  # start of scan before any frame header
            return None
        i += 2 + length
    return None


def header_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` an image's header declares, from its first bytes without decoding, or None when
    no header is recognised. PNG and JPEG are parsed here; other formats go through PIL's lazy open."""
    ihdr = _png_header(data)
    if ihdr is not None:
        return struct.unpack(">II", ihdr[:8])
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    try:
        with Image.open(io.BytesIO(data)) as im:
            return int(im.size[0]), int(im.size[1])
    except Image.DecompressionBombError:  # PIL's own limit (2 × 89 M pixels) lies above ours
        return MAX_IMAGE_PIXELS + 1, 1
    except (OSError, ValueError, SyntaxError):  # not an image PIL knows; the decoder reports it
        return None


def check_image_pixels(data: bytes, *, source: str | Path) -> None:
    """Raise :class:`~hoi.io.bounds.FileLimitError` naming ``source`` when the header declares more than
    ``MAX_IMAGE_PIXELS`` pixels: checked before decoding, which allocates width × height × channels."""
    size = header_size(data)
    if size is not None and size[0] * size[1] > MAX_IMAGE_PIXELS:
        raise FileLimitError(
            f"{source}: the image header declares {size[0]} x {size[1]} pixels, over the limit of "
            f"{MAX_IMAGE_PIXELS:,} (MAX_IMAGE_PIXELS); refusing to decode it"
        )


def decode_image(data: bytes, flags: int, *, source: str | Path) -> np.ndarray | None:
    """``cv2.imdecode`` of encoded bytes after :func:`check_image_pixels`; None when OpenCV cannot decode."""
    check_image_pixels(data, source=source)
    return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)


def _decode(path: Path, flags: int) -> np.ndarray:
    # Read the bytes and imdecode: cv2.imread silently returns None and mishandles some non-ASCII paths.
    return _decoded(path.read_bytes(), path, flags)


def _decoded(data: bytes, path: Path, flags: int) -> np.ndarray:
    image = decode_image(data, flags, source=path)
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
    data = found.read_bytes()
    if png_bit_depth(data) == 16:
        return _mask_16bit(_decoded(data, found, cv2.IMREAD_UNCHANGED), found)
    return _decoded(data, found, cv2.IMREAD_GRAYSCALE) > MASK_THRESHOLD


def _mask_16bit(values: np.ndarray, path: Path) -> np.ndarray:
    """A 16-bit mask's foreground: above half its range, as 8-bit masks are. Values that never leave the 8-bit
    range (a 0/1 label mask, 0/255 stored in 16 bits) would read as empty: refused, since OpenCV's 8-bit read
    would drop them without a word."""
    if values.ndim == 3:
        values = cv2.cvtColor(values, cv2.COLOR_BGRA2GRAY if values.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if values.any() and values.max() <= 255:
        raise ValueError(
            f"{path}: a 16-bit mask whose values stay within 0..{int(values.max())} (a label mask?); save it as "
            f"8-bit grey, foreground > {MASK_THRESHOLD}, or as 16-bit with foreground > 32767"
        )
    return values > 32767


def png_bit_depth(data: bytes) -> int | None:
    """Bits per sample a PNG's header declares (1, 2, 4, 8 or 16), or None for another format."""
    ihdr = _png_header(data)
    return ihdr[8] if ihdr is not None else None


def _png_header(data: bytes) -> bytes | None:
    """The 13 bytes of a PNG's IHDR chunk (width, height, bit depth, …), or None if ``data`` is no PNG."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 29:
        return data[16:29]
    return None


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
    except (OSError, Image.DecompressionBombError) as err:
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


def full_resolution_mask(
    mask: np.ndarray, scale: float, shape: tuple[int, int], *, source: str | Path = "mask"
) -> np.ndarray:
    """A (h, w) bool mask stored at 1 / ``scale`` of the image's resolution (StackFLOW's half-resolution
    amodal masks: scale 2) brought to the image's ``shape`` = (H, W) by nearest upsampling, so that each
    stored pixel covers scale × scale image pixels. Sides that do not match ``shape`` to within one stored
    pixel are refused, naming ``source``."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape == tuple(shape):
        return mask
    if any(abs(n * scale - m) > scale for n, m in zip(mask.shape, shape, strict=True)):
        raise ValueError(
            f"{source}: a {mask.shape[1]}x{mask.shape[0]} mask × {scale:g} does not match the image's "
            f"{shape[1]}x{shape[0]}"
        )
    up = cv2.resize(mask.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    return up.astype(bool)


def unoccluded_mask(amodal: np.ndarray, person: np.ndarray) -> np.ndarray:
    """The part of the un-occluded (amodal) object mask the person does not cover, both (H, W) bool at one
    resolution: the visible object where a dataset ships no visible object mask (InterCap, BEHAVE-Ext)."""
    return np.asarray(amodal, dtype=bool) & ~np.asarray(person, dtype=bool)


def visible_ratio(visible: np.ndarray, amodal: np.ndarray) -> float:
    """StackFLOW's visible ratio (docs/method.md §8): |visible object| / |un-occluded object|, both (H, W) bool
    at one resolution; 0 for an empty amodal mask. With ``visible = unoccluded_mask(amodal, person)`` it is
    1 − |amodal ∩ person| / |amodal|, the InterCap and BEHAVE-Ext definition."""
    area = int(np.count_nonzero(amodal))
    return float(np.count_nonzero(visible)) / area if area > 0 else 0.0


def amodal_and_visible(
    full: np.ndarray, scale: float, shape: tuple[int, int], *, visible: np.ndarray | None = None,
    person: np.ndarray | None = None, source: str | Path = "mask",
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(amodal, visible) object masks (H, W) bool at the image's ``shape``: the amodal mask ``full`` stored at
    1 / ``scale`` brought up (:func:`full_resolution_mask`), and the dataset's ``visible`` mask, or where it
    ships none the amodal mask less ``person`` (InterCap, BEHAVE-Ext). ``visible_ratio(visible, amodal)`` is
    then docs/method.md §8's ratio for either kind of dataset."""
    amodal = full_resolution_mask(full, scale, shape, source=source)
    if visible is not None:
        return amodal, np.asarray(visible, dtype=bool)
    if person is None:
        raise ValueError(f"{source}: a visible object mask or a person mask is needed for the visible object")
    return amodal, unoccluded_mask(amodal, person)
