"""Restricted unpickling for dataset and derived files (docs/datasets.md §4).

Every dataset pickle we need (BEHAVE fits, InterCap ``res_*.pkl``, StackFLOW lists, EPro-PnP outputs)
holds only builtins containers, numbers, strings and numpy arrays/scalars. :class:`SafeUnpickler`
resolves exactly the globals those need and refuses every other one, so a file cannot run code
(``os.system``), pull in torch or sklearn, or rebuild chumpy objects.

Python-2 pickles (InterCap's older files) store raw bytes as ``str``; decoding them with the default
ASCII fails, and :func:`safe_load_pickle` then retries with ``encoding='latin1'`` as StackFLOW does.

Allowlisted globals can still be abused for size: ``numpy.ndarray((10**10,))`` allocates 75 GiB, an
object array's state can claim any shape, a list referenced twice per level expands exponentially. The
numpy constructors are therefore served through size-checked wrappers, and the loaded object is checked
against :class:`hoi.io.bounds.Limits` (depth, elements, array bytes) before it is returned.
"""

from __future__ import annotations

import _codecs
import collections
import importlib
import io
import pickle
import struct
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from hoi.io.bounds import PICKLE_LIMITS, FileLimitError, Limits, check_file_size, check_tree

__all__ = [
    "ALLOWED_GLOBALS",
    "FileLimitError",
    "Limits",
    "SafeUnpickler",
    "UnsafePickleError",
    "safe_load_pickle",
    "safe_loads_pickle",
]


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
"""The (module, name) pairs a dataset pickle may reference (docs/datasets.md §4)."""


class _CheckedArray(np.ndarray):
    """An ndarray being unpickled: its ``__setstate__`` checks the claimed shape before numpy allocates.

    (numpy allocates an object array of the state's shape before it looks at the data.) Loaded arrays
    are turned back into plain ndarrays by :func:`_plain` before the caller sees them.
    """

    _max_bytes: int = 0
    _source: str = ""

    def __setstate__(self, state: Any) -> None:
        try:
            shape, dtype, data = state[1], np.dtype(state[2]), state[4]
            count = int(np.prod(shape, dtype=object))
        except (TypeError, ValueError, IndexError) as err:
            raise ValueError(f"{self._source}: malformed numpy array state ({err})") from None
        _check_nbytes(count * dtype.itemsize, self._max_bytes, self._source)
        if dtype.hasobject and (not isinstance(data, list) or len(data) != count):
            raise ValueError(
                f"{self._source}: object array claims {count} items but stores a different number"
            )
        super().__setstate__(state)


def _check_nbytes(nbytes: int, limit: int, source: str) -> None:
    if nbytes > limit:
        raise FileLimitError(
            f"{source}: a numpy array of {nbytes / 2**30:.3g} GiB exceeds the {limit / 2**30:.3g} GiB limit; "
            "refusing it (crafted file?)"
        )


def _array_bytes(shape: Any, dtype: Any, source: str) -> int:
    try:
        dims = (shape,) if isinstance(shape, int) else tuple(shape)
        return int(np.prod([int(d) for d in dims], dtype=object)) * np.dtype(dtype).itemsize
    except (TypeError, ValueError) as err:
        raise ValueError(f"{source}: malformed numpy array arguments ({err})") from None


_TEXT_CODECS = frozenset({"latin1", "latin-1", "iso-8859-1", "iso8859-1", "l1", "ascii", "utf-8", "utf8"})


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`ALLOWED_GLOBALS` and no persistent ids.

    ``source`` names the file in error messages; numpy arrays larger than ``limits.max_array_bytes`` are
    refused before they are allocated.
    """

    def __init__(
        self, file: Any, *, source: str = "<bytes>", encoding: str = "ASCII", limits: Limits = PICKLE_LIMITS
    ) -> None:
        super().__init__(file, encoding=encoding)
        self._source = source
        self._limits = limits
        self._table = self._guarded(_allowed_globals())

    def _guarded(self, table: dict[tuple[str, str], Any]) -> dict[tuple[str, str], Any]:
        source, limit = self._source, self._limits.max_array_bytes
        checked = type("_CheckedArray", (_CheckedArray,), {"_max_bytes": limit, "_source": source})

        def ndarray(shape, dtype=float, *args, **kwargs):
            _check_nbytes(_array_bytes(shape, dtype, source), limit, source)
            return np.ndarray(shape, dtype, *args, **kwargs)

        def encode(obj, encoding="utf-8", errors="strict"):
            if str(encoding).lower() not in _TEXT_CODECS:
                raise UnsafePickleError(f"{source}: refused _codecs.encode with codec {encoding!r}")
            return table[("_codecs", "encode")](obj, encoding, errors)

        out = dict(table)
        out[("numpy", "ndarray")] = ndarray
        out[("_codecs", "encode")] = encode
        for key, real in table.items():
            if key[1] == "_reconstruct":

                def reconstruct(subtype, shape, dtype, _real=real):
                    if subtype is not ndarray:
                        raise UnsafePickleError(f"{source}: refused _reconstruct of {subtype!r}")
                    _check_nbytes(_array_bytes(shape, np.uint8, source), limit, source)
                    return _real(checked, shape, dtype)

                out[key] = reconstruct
        return out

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


def _plain(obj: Any, seen: dict[int, Any]) -> Any:
    """Replace the unpickler's :class:`_CheckedArray` instances by plain ndarrays, keeping shared references.

    Called after :func:`check_tree`, so the recursion depth is bounded by ``Limits.max_depth``.
    """
    key = id(obj)
    if key in seen:
        return seen[key]
    if isinstance(obj, _CheckedArray):
        out = obj.view(np.ndarray)
        if out.dtype.hasobject:
            flat = out.reshape(-1)
            for i, v in enumerate(flat):
                flat[i] = _plain(v, seen)
    elif isinstance(obj, dict):
        seen[key] = obj
        for k, v in obj.items():
            obj[k] = _plain(v, seen)
        out = obj
    elif isinstance(obj, list):
        seen[key] = obj
        obj[:] = [_plain(v, seen) for v in obj]
        out = obj
    elif isinstance(obj, tuple):
        items = [_plain(v, seen) for v in obj]
        out = obj if all(a is b for a, b in zip(items, obj)) else tuple(items)
    else:
        return obj
    seen[key] = out
    return out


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


def _load(stream: BinaryIO, source: str, encoding: str, limits: Limits) -> Any:
    obj = SafeUnpickler(stream, source=source, encoding=encoding, limits=limits).load()
    check_tree(obj, limits, source=source)
    return _plain(obj, {})


def safe_loads_pickle(data: bytes, *, source: str = "<bytes>", limits: Limits = PICKLE_LIMITS) -> Any:
    """Unpickle ``data`` with the allowlist and ``limits``; see :func:`safe_load_pickle` for the errors."""
    return _load_stream(io.BytesIO(data), source, limits)


def _load_stream(stream: BinaryIO, source: str, limits: Limits) -> Any:
    try:
        try:
            return _load(stream, source, "ASCII", limits)
        except UnicodeDecodeError:
            # Python-2 pickle: its ``str`` holds raw bytes (numpy buffers); latin1 maps them 1:1.
            stream.seek(0)
            return _load(stream, source, "latin1", limits)
    except (UnsafePickleError, FileLimitError):
        raise
    except RecursionError:
        raise FileLimitError(f"{source}: nested too deeply (more than {limits.max_depth} levels)") from None
    except MemoryError:
        raise FileLimitError(f"{source}: unpickling ran out of memory; refusing it (crafted file?)") from None
    except (*_CORRUPT, UnicodeDecodeError) as err:
        raise ValueError(f"{source}: corrupt or truncated pickle ({type(err).__name__}: {err})") from err


def safe_load_pickle(path: str | Path, *, limits: Limits = PICKLE_LIMITS) -> Any:
    """Load a dataset pickle from ``path`` through :class:`SafeUnpickler`.

    Raises FileNotFoundError if the file is missing, :class:`UnsafePickleError` (a ValueError) naming
    the file and the refused ``module.name`` for a disallowed global, :class:`FileLimitError` (a
    ValueError) naming the file for one beyond ``limits`` (size, depth, elements, array bytes), and
    ValueError naming the file for a truncated or corrupt stream.
    """
    path = Path(path)
    check_file_size(path, limits, what="pickle")
    # Unpickled from the file, not from its bytes read first: a 350 MB PCA pickle is held once, as arrays.
    with open(path, "rb") as stream:
        return _load_stream(stream, str(path), limits)
