"""Size limits for untrusted files: nesting depth, element counts, array sizes, file size.

A small file can still exhaust memory or the stack: a pickle that references one list twice at each of 30
levels expands to 2³⁰ elements when converted with ``np.asarray``; a 100k-deep JSON array overflows the
parser's stack. :func:`check_tree` walks a loaded object as the tree a consumer would expand (shared
references counted each time they are reached) and stops at the first limit; :func:`read_json` reads a
JSON file under the same limits. Every error is a :class:`FileLimitError` (a ValueError) naming the file.

The ``MAX_*`` constants bound what a header declares before anything is allocated: an image's pixels, a
tar member's bytes, the names a brace pattern expands to, and the latent dimensions ``build.k``.

The defaults pass every real and documented dataset file (docs/datasets.md: the deepest is a StackFLOW
annotation list, depth 3; the largest arrays are PCA components, 135,168 × 32 doubles) with a wide margin.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "JSON_LIMITS",
    "MAX_IMAGE_PIXELS",
    "MAX_LATENT_K",
    "MAX_SHARD_PATTERN_EXPANSION",
    "MAX_TAR_MEMBER_BYTES",
    "PICKLE_LIMITS",
    "FileLimitError",
    "Limits",
    "check_file_size",
    "check_tree",
    "loads_json",
    "read_bounded",
    "read_json",
]


class FileLimitError(ValueError):
    """A file exceeds a size, depth or count limit; the message names the file and the limit."""


@dataclass(frozen=True)
class Limits:
    """Bounds for one untrusted file. ``max_items``/``max_total_bytes`` count shared references each time."""

    max_file_bytes: int = 4 << 30
    max_depth: int = 32
    max_items: int = 50_000_000
    max_array_bytes: int = 2 << 30
    max_total_bytes: int = 16 << 30


PICKLE_LIMITS = Limits()
JSON_LIMITS = Limits(max_file_bytes=256 << 20)

# Pixels (width × height) an image header may declare before it is decoded: 8192² = 67,108,864, the
# largest render side (ImageSide) squared and over 20× a BEHAVE or InterCap frame (2048 × 1536). Decoded
# as 8-bit RGB that is 192 MiB; PIL warns from 89 M pixels, so every accepted image opens silently.
MAX_IMAGE_PIXELS = 8192 * 8192
# Bytes of one WebDataset tar member, read from its header before the member is read: an 8192² view's
# uncompressed float32 EXR with 3 channels is 768 MiB, the largest member a render can write.
MAX_TAR_MEMBER_BYTES = 1 << 30
# Names a ``wds:`` brace pattern may expand to; expansion stops at the first name past it. 100,000 shards
# of the default 256 instances is 25.6 M instances; a larger selection names the shard folder instead.
MAX_SHARD_PATTERN_EXPANSION = 100_000
# Latent dimensions ``build.k``: the components array holds k × (body + object anchors) × 3 values per
# object, zero-padded when the data has fewer than k + 1 instances. 1024 is 32× the paper's k.
MAX_LATENT_K = 1024


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB" if n >= 2**30 else f"{n / 2**20:.3g} MiB"


def _children(node: Any) -> tuple | list | None:
    if isinstance(node, dict):
        return [*node.keys(), *node.values()]
    if isinstance(node, (list, tuple, set, frozenset)):
        return node
    if isinstance(node, np.ndarray) and node.dtype.hasobject:
        return node.ravel().tolist()
    return None


def check_tree(obj: Any, limits: Limits = PICKLE_LIMITS, *, source: str = "<data>") -> None:
    """Raise :class:`FileLimitError` if ``obj`` nests deeper, holds more, or expands larger than ``limits``.

    Containers are dicts, lists, tuples, sets and object arrays; other numpy arrays count their bytes.
    The expanded size is computed on the reference graph (each object once, linear time), so a bomb of
    2³⁰ elements is refused in microseconds. A container that contains itself is refused.
    """
    # Post-order walk without recursion; memo: id -> (elements, array bytes, height) of the expanded tree.
    memo: dict[int, tuple[int, int, int]] = {}
    on_path: set[int] = set()
    stack: list[tuple[Any, int, bool]] = [(obj, 0, False)]
    while stack:
        node, depth, done = stack.pop()
        key = id(node)
        kids = _children(node)
        if done:
            on_path.discard(key)
            items, nbytes, height = len(kids), 0, 0
            for kid in kids:
                k_items, k_bytes, k_height = memo.get(id(kid), (0, _leaf_bytes(kid, limits, source), -1))
                items, nbytes, height = items + k_items, nbytes + k_bytes, max(height, k_height + 1)
            if items > limits.max_items:
                raise FileLimitError(
                    f"{source}: expands to more than {limits.max_items:,} elements (shared references "
                    "counted each time); refusing what looks like a decompression bomb"
                )
            if nbytes > limits.max_total_bytes:
                raise FileLimitError(
                    f"{source}: its arrays expand to more than {_gib(limits.max_total_bytes)}; refusing it"
                )
            memo[key] = (items, nbytes, height)
            continue
        if kids is None:
            _leaf_bytes(node, limits, source)
            continue
        if key in memo:
            continue
        if key in on_path:
            raise FileLimitError(f"{source}: a container refers to itself; not a dataset file")
        if depth >= limits.max_depth:
            raise FileLimitError(
                f"{source}: nested more than {limits.max_depth} levels deep; not a dataset file (or a crafted one)"
            )
        on_path.add(key)
        stack.append((node, depth, True))
        stack.extend((kid, depth + 1, False) for kid in kids if id(kid) not in memo)


def _leaf_bytes(node: Any, limits: Limits, source: str) -> int:
    if not isinstance(node, np.ndarray):
        return 0
    if node.nbytes > limits.max_array_bytes:
        raise FileLimitError(
            f"{source}: an array of {_gib(node.nbytes)} exceeds the {_gib(limits.max_array_bytes)} limit"
        )
    return node.nbytes


def check_file_size(path: Path, limits: Limits, *, what: str) -> None:
    """Refuse ``path`` before reading it when missing (FileNotFoundError) or larger than
    ``limits.max_file_bytes`` (:class:`FileLimitError`); ``what`` names the format in the messages."""
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    size = path.stat().st_size
    if size > limits.max_file_bytes:
        raise FileLimitError(
            f"{path}: {_gib(size)} exceeds the {_gib(limits.max_file_bytes)} limit for {what}"
        )


def read_bounded(path: str | Path, limits: Limits, *, what: str) -> bytes:
    """The bytes of ``path``, refused before reading as :func:`check_file_size` says."""
    path = Path(path)
    check_file_size(path, limits, what=what)
    return path.read_bytes()


def read_json(path: str | Path, limits: Limits = JSON_LIMITS) -> Any:
    """Parse a JSON file under ``limits``; errors (missing, too large, not UTF-8, not JSON, too deep) name it."""
    return loads_json(read_bounded(path, limits, what="JSON file"), limits, source=str(path))


def loads_json(data: bytes | str, limits: Limits = JSON_LIMITS, *, source: str = "<json>") -> Any:
    """:func:`read_json` for bytes already read (e.g. one manifest line); ``source`` names them."""
    try:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
    except UnicodeDecodeError as err:
        raise ValueError(f"{source}: not UTF-8 text (byte {err.start}); JSON files must be UTF-8") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{source}: not valid JSON at line {err.lineno}, column {err.colno} ({err.msg})"
        ) from None
    except RecursionError:
        raise FileLimitError(f"{source}: nested too deeply to parse (limit {limits.max_depth})") from None
    check_tree(obj, limits, source=source)
    return obj
