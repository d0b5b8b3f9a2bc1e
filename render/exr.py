"""Float32 OpenEXR images (depth maps, object-coordinate maps) through the ``OpenEXR`` 3.x bindings.

Channel names: a (H, W) array is one channel ``'Z'`` (depth, metres); (H, W, 3) defaults to
``'R', 'G', 'B'`` so any EXR viewer shows it (for object coordinates: R, G, B = template x, y, z in
metres); (H, W, 4) to ``'R', 'G', 'B', 'A'``. Other channel counts need explicit names. EXR files sort
their channels by name, so the written order is kept in a ``channelOrder`` header string and
:func:`read_exr` returns the channels in that order. ZIP compression is lossless, so a float32 array
comes back bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import OpenEXR

from hoi.io.atomic import output_path

__all__ = ["read_exr", "read_exr_channels", "write_exr"]

_ORDER_KEY = "channelOrder"
_DEFAULT_NAMES = {1: ("Z",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


_COMPRESSION = {
    "zip": "ZIP_COMPRESSION",
    "rle": "RLE_COMPRESSION",
    "piz": "PIZ_COMPRESSION",
    "none": "NO_COMPRESSION",
}


def write_exr(
    path: str | Path,
    array: np.ndarray,
    channel_names: Sequence[str] | None = None,
    *,
    compression: Literal["zip", "rle", "piz", "none"] = "zip",
    atomic: bool = True,
    fsync: bool = True,
) -> None:
    """Write a float (H, W) or (H, W, C) array as float32 EXR, atomically (temp file + os.replace; see
    :func:`hoi.io.atomic.output_path` for ``atomic`` and ``fsync``).

    Float64 input is cast to float32; integer or boolean input is refused.
    """
    a = np.asarray(array)
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"write_exr {path}: expected a float array, got dtype {a.dtype}")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"write_exr {path}: expected (H, W) or (H, W, C), got shape {np.shape(array)}")
    n = a.shape[2]
    names = tuple(channel_names) if channel_names is not None else _DEFAULT_NAMES.get(n)
    if names is None:
        raise ValueError(f"write_exr {path}: {n} channels need explicit channel_names")
    if len(names) != n or len(set(names)) != n or not all(isinstance(c, str) and c for c in names):
        raise ValueError(
            f"write_exr {path}: channel_names must be {n} distinct non-empty strings, got {names}"
        )
    if any("," in c for c in names):
        raise ValueError(f"write_exr {path}: channel names may not contain ',', got {names}")
    channels = {c: np.ascontiguousarray(a[..., i], dtype=np.float32) for i, c in enumerate(names)}
    header = {
        # All lossless. RLE is ~2× faster than ZIP and ~10 % larger on the mostly-empty maps we write.
        "compression": getattr(OpenEXR, _COMPRESSION[compression]),
        "type": OpenEXR.scanlineimage,
        _ORDER_KEY: ",".join(names),
    }
    with output_path(path, atomic=atomic, fsync=fsync) as tmp, OpenEXR.File(header, channels) as f:
        f.write(str(tmp))


def read_exr_channels(path: str | Path) -> dict[str, np.ndarray]:
    """All channels of an EXR file as ``{name: (H, W) array}`` in the written order (see module doc)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"EXR file {path} does not exist")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            order = f.header().get(_ORDER_KEY)  # header() is a live view, empty once the file closes
            found = {name: np.array(ch.pixels) for name, ch in f.channels().items()}
    except Exception as e:  # the bindings raise bare RuntimeErrors for bad files
        raise ValueError(f"cannot read EXR file {path}: {e}") from e
    if isinstance(order, str) and set(order.split(",")) == set(found):
        names = order.split(",")
    else:  # a file from elsewhere: colour channels first, then the rest by name
        rank = {"R": 0, "G": 1, "B": 2, "A": 3}
        names = sorted(found, key=lambda c: (rank.get(c, 4), c))
    return {c: found[c] for c in names}


def read_exr(path: str | Path) -> np.ndarray:
    """EXR file → (H, W) for one channel, else (H, W, C) in the written channel order."""
    chans = list(read_exr_channels(path).values())
    return chans[0] if len(chans) == 1 else np.stack(chans, axis=-1)
