"""render: renderers, free-viewport augmentation and the differentiable silhouette.

Importing this package points Dr.Jit at a libLLVM >= 16 (see :mod:`hoi.llvm`) before Mitsuba is
imported anywhere, and raises :class:`hoi.llvm.LLVMNotFoundError` naming the Debian package if
there is none.
"""

from hoi.llvm import configure_drjit_llvm

configure_drjit_llvm()
