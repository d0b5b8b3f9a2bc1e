"""Atomic file writes: write a temporary file in the target folder, fsync it, then ``os.replace``.

A reader never sees a half-written file: either the old file (or none) or the complete new one. A
failure while writing removes the temporary file and leaves the target untouched.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "flush_folder",
    "fsync_path",
    "output_path",
]


@functools.cache
def _umask() -> int:
    # Read the umask without os.umask(), which would briefly change it for every thread.
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    return 0o022


def fsync_path(path: str | Path) -> None:
    """Flush a file, or a folder's entries (which makes renames into it durable), to disk.

    Folders cannot be opened this way on Windows; there only files are flushed.
    """
    if os.name != "posix" and Path(path).is_dir():
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is fsynced and renamed onto ``path``.

    ``fsync=False`` keeps the atomic rename but leaves flushing to the caller (e.g. files in a temporary
    folder that is itself published by one rename, flushed with :func:`fsync_path` off the hot path).

    The temporary name keeps the final suffix (``.x.1a2b.tmp.png`` for ``x.png``), so writers that pick
    the format from the extension (``cv2.imwrite``, ``np.savez``, ``trimesh.export``) still work. The
    parent folder must exist. On an exception the temporary file is removed and the error propagates.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise FileNotFoundError(f"cannot write {path}: folder {folder} does not exist")
    fd, tmp_name = tempfile.mkstemp(dir=folder, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        # mkstemp creates 0600; give the final file the permissions a plain open() would.
        os.chmod(tmp, 0o666 & ~_umask())
        yield tmp
        if fsync:
            fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    if fsync:
        fsync_path(folder)


@contextlib.contextmanager
def output_path(path: str | Path, *, atomic: bool = True, fsync: bool = True) -> Iterator[Path]:
    """:func:`atomic_path`, or with ``atomic=False`` the path itself (for files inside a private temporary
    folder that is published as a whole by one rename), flushed afterwards if ``fsync``."""
    if atomic:
        with atomic_path(path, fsync=fsync) as tmp:
            yield tmp
        return
    path = Path(path)
    try:
        yield path
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        raise
    if fsync:
        fsync_path(path)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()


def atomic_write_text(path: str | Path, text: str, *, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | Path, obj: Any, *, indent: int | None = 2) -> None:
    """Serialise ``obj`` as JSON (NaN/inf refused: they are not JSON) and write it atomically."""
    atomic_write_text(path, json.dumps(obj, indent=indent, allow_nan=False) + "\n")


@functools.cache
def _syncfs():
    """libc's ``syncfs`` (Linux), or None where there is none."""

    try:
        return getattr(ctypes.CDLL(None, use_errno=True), "syncfs", None)
    except OSError:
        return None


def flush_folder(folder: str | Path, files: list[Path] | None = None) -> None:
    """Make ``files`` (default: every file directly in ``folder``) and the folder's entries durable.

    On Linux this is one ``syncfs(2)`` of the folder's filesystem: one journal commit for all of the
    folder's files (e.g. one rendered instance). An ``fsync`` per file costs one commit each (on ext4
    ~0.35 ms of CPU and ~3 ms of wall per file; ~0.5 ms of CPU for a whole instance of 7 files per view
    with syncfs), and on a small machine that CPU is taken from the work itself. syncfs also writes back
    whatever else is dirty on that filesystem, which the kernel would write back within seconds anyway. Elsewhere, or where syncfs
    reports an error, every file is fsynced, then the folder; a failing fsync raises OSError.
    """
    folder = Path(folder)
    syncfs = _syncfs()
    if syncfs is not None:
        fd = os.open(folder, os.O_RDONLY)
        try:
            if syncfs(fd) == 0:
                return
        finally:
            os.close(fd)
    for path in sorted(folder.iterdir()) if files is None else files:
        if path.is_file():
            fsync_path(path)
    fsync_path(folder)
