"""Locate a libLLVM that Dr.Jit's LLVM backend can use (version 16 or newer).

Dr.Jit reads ``DRJIT_LIBLLVM_PATH`` when it is first imported. LLVM 15 and older crash on
Mitsuba's kernels ("Cannot select fminimum"), so we look for 16+ ourselves and set the variable.
Nothing here imports Dr.Jit; :mod:`render.mitsuba_util` calls :func:`configure_drjit_llvm` just before
it first imports Mitsuba, so only the path tracer and the silhouette need libLLVM.
"""

from __future__ import annotations

import glob
import os
import re
from pathlib import Path

__all__ = ["MIN_LLVM_MAJOR", "LLVMNotFoundError", "configure_drjit_llvm", "find_libllvm"]

MIN_LLVM_MAJOR = 16
DEBIAN_PACKAGE = "libllvm19"
_SEARCH_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM-*.so*",
    "/usr/lib/libLLVM-*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
)


class LLVMNotFoundError(RuntimeError):
    """No libLLVM >= 16 was found for Dr.Jit."""


def _major(path: str) -> int | None:
    m = re.search(r"(?:LLVM-|llvm-|LLVM\.so\.)(\d+)", path)
    return int(m.group(1)) if m else None


def find_libllvm(search_globs: tuple[str, ...] = _SEARCH_GLOBS) -> str | None:
    """Return the path of the newest libLLVM >= 16 on this machine, or None."""
    best: tuple[int, str] | None = None
    for pattern in search_globs:
        for path in glob.glob(pattern):
            major = _major(path)
            if major is None or major < MIN_LLVM_MAJOR or not os.path.isfile(path):
                continue
            if best is None or major > best[0]:
                best = (major, path)
    return best[1] if best else None


def configure_drjit_llvm() -> str:
    """Make sure ``DRJIT_LIBLLVM_PATH`` names a usable libLLVM; return it.

    A value already in the environment wins (it must point at an existing file).
    """
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env:
        if not Path(env).is_file():
            raise LLVMNotFoundError(
                f"DRJIT_LIBLLVM_PATH={env!r} does not exist. Unset it, or point it at libLLVM-16 or newer "
                f"(Debian: apt-get install {DEBIAN_PACKAGE})."
            )
        return env
    path = find_libllvm()
    if path is None:
        raise LLVMNotFoundError(
            f"Dr.Jit needs libLLVM {MIN_LLVM_MAJOR} or newer and none was found. "
            f"On Debian/Ubuntu: apt-get install {DEBIAN_PACKAGE} (or set DRJIT_LIBLLVM_PATH)."
        )
    os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path
