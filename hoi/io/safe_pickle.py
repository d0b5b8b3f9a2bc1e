"""Restricted unpickling for dataset and derived files (spec datasets.md §4).

Every dataset pickle we need (BEHAVE fits, InterCap ``res_*.pkl``, StackFLOW lists, EPro-PnP outputs)
holds only builtins containers, numbers, strings and numpy arrays/scalars. :class:`SafeUnpickler`
resolves exactly the globals those need and refuses every other one, so a file cannot run code
(``os.system``), pull in torch or sklearn, or rebuild chumpy objects.

Python-2 pickles (InterCap's older files) store raw bytes as ``str``; decoding them with the default
ASCII fails, and :func:`safe_load_pickle` then retries with ``encoding='latin1'`` as StackFLOW does.
"""

from __future__ import annotations

import collections
import importlib
import io
import pickle
import struct
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ALLOWED_GLOBALS", "SafeUnpickler", "UnsafePickleError", "safe_load_pickle", "safe_loads_pickle"]


class UnsafePickleError(pickle.UnpicklingError, ValueError):
    """A pickle references a global outside the allowlist. The message names the file and the global."""


def _numpy_core(submodule: str) -> Any:
    # NumPy 2 moved numpy.core to numpy._core; numpy.core.* still imports but warns, so resolve the
    # real module once and serve both spellings from it.
    try:
        return importlib.import_module(f"numpy._core.{submodule}")
    except ImportError:  # NumPy 1.x
        return importlib.import_module(f"numpy.core.{submodule}")


def _allowed_globals() -> dict[tuple[str, str], Any]:
    multiarray = _numpy_core("multiarray")
    numeric = _numpy_core("numeric")
    import _codecs

    table: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("_codecs", "encode"): _codecs.encode,
        ("collections", "OrderedDict"): collections.OrderedDict,
    }
    for core in ("numpy.core", "numpy._core"):
        table[(f"{core}.multiarray", "_reconstruct")] = multiarray._reconstruct
        table[(f"{core}.multiarray", "scalar")] = multiarray.scalar
        table[(f"{core}.numeric", "_frombuffer")] = numeric._frombuffer
    return table


ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(_allowed_globals())
"""The (module, name) pairs a dataset pickle may reference (spec datasets.md §4)."""


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`ALLOWED_GLOBALS` and no persistent ids.

    ``source`` names the file in error messages.
    """

    def __init__(self, file: Any, *, source: str = "<bytes>", encoding: str = "ASCII") -> None:
        super().__init__(file, encoding=encoding)
        self._source = source
        self._table = _allowed_globals()

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self._table[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"{self._source}: refused global {module}.{name}; dataset pickles may only reference "
                f"numpy arrays/scalars, _codecs.encode and collections.OrderedDict. Load model or "
                f"checkpoint files with their own loader (torch.load(weights_only=True), joblib, .npz)."
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._source}: refused persistent id {pid!r} (torch-style archive?)")


# Errors a truncated or garbled stream raises from inside pickle / numpy's reconstruction.
_CORRUPT = (
    EOFError,
    pickle.UnpicklingError,
    ValueError,
    TypeError,
    IndexError,
    KeyError,
    AttributeError,
    struct.error,
    OverflowError,
)


def safe_loads_pickle(data: bytes, *, source: str = "<bytes>") -> Any:
    """Unpickle ``data`` with the allowlist; see :func:`safe_load_pickle` for the errors."""
    try:
        return SafeUnpickler(io.BytesIO(data), source=source).load()
    except UnicodeDecodeError:
        # Python-2 pickle: its ``str`` holds raw bytes (numpy buffers); latin1 maps them 1:1.
        pass
    except UnsafePickleError:
        raise
    except _CORRUPT as err:
        raise ValueError(f"{source}: corrupt or truncated pickle ({type(err).__name__}: {err})") from err
    try:
        return SafeUnpickler(io.BytesIO(data), source=source, encoding="latin1").load()
    except UnsafePickleError:
        raise
    except (*_CORRUPT, UnicodeDecodeError) as err:
        raise ValueError(f"{source}: corrupt or truncated pickle ({type(err).__name__}: {err})") from err


def safe_load_pickle(path: str | Path) -> Any:
    """Load a dataset pickle from ``path`` through :class:`SafeUnpickler`.

    Raises FileNotFoundError if the file is missing, :class:`UnsafePickleError` (a ValueError) naming
    the file and the refused ``module.name`` for a disallowed global, and ValueError naming the file
    for a truncated or corrupt stream.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pickle {path} does not exist")
    return safe_loads_pickle(path.read_bytes(), source=str(path))
