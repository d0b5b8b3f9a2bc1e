"""Input paths checked before they are read: a missing path, a folder where a file belongs (or the reverse)
each get their own one-line error naming the path and what was expected of it."""

from __future__ import annotations

from pathlib import Path

__all__ = ["input_file", "input_folder"]


def input_file(path: str | Path, what: str, *, example: str = "") -> Path:
    """``path`` as a :class:`~pathlib.Path` if it is an existing file. ``what`` names it in the error (a flag
    such as ``--checkpoint``, or ``checkpoint``); ``example``: a file to suggest when a folder is given.

    Raises FileNotFoundError when nothing is there, IsADirectoryError when it is a folder.
    """
    path = Path(path)
    if path.is_dir():
        hint = f" such as {path / example}" if example else ""
        raise IsADirectoryError(f"{what} {path} is a folder; give a file{hint}")
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    return path


def input_folder(path: str | Path, what: str) -> Path:
    """``path`` as a :class:`~pathlib.Path` if it is an existing folder; errors as :func:`input_file`'s."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{what} {path} is a file; give a folder")
    if not path.is_dir():
        raise FileNotFoundError(f"{what} {path} does not exist")
    return path
