"""File I/O primitives shared by the suite: the allowlist unpickler and atomic writes."""

from __future__ import annotations

from hoi.io.atomic import (
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    fsync_path,
    output_path,
)
from hoi.io.safe_pickle import (
    ALLOWED_GLOBALS,
    SafeUnpickler,
    UnsafePickleError,
    safe_load_pickle,
    safe_loads_pickle,
)

__all__ = [
    "ALLOWED_GLOBALS",
    "SafeUnpickler",
    "UnsafePickleError",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "fsync_path",
    "output_path",
    "safe_load_pickle",
    "safe_loads_pickle",
]
