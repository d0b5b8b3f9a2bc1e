"""Renderers by name: ``raster`` (pyrender through headless EGL) and ``pathtrace`` (Mitsuba 3), each
behind the :class:`render.scene.Renderer` contract.
"""

from __future__ import annotations

from collections.abc import Callable

from render.pathtrace import PathTracer  # imports Mitsuba itself on first use (render.mitsuba_util)
from render.scene import Renderer

__all__ = ["RENDERERS", "make_renderer"]


def _raster(*, width: int, height: int, **_) -> Renderer:
    from render.raster import RasterRenderer  # lazy: pyrender and OpenGL take seconds to import

    return RasterRenderer(width=width, height=height)


def _pathtrace(*, spp: int, seed: int, **_) -> Renderer:
    return PathTracer(spp=spp, seed=seed)


# name → factory.
RENDERERS: dict[str, Callable[..., Renderer]] = {"raster": _raster, "pathtrace": _pathtrace}


def make_renderer(name: str, *, width: int, height: int, spp: int = 64, seed: int = 0) -> Renderer:
    """The renderer called ``name`` (a key of :data:`RENDERERS`) for ``width × height`` views.

    ``spp`` (samples per pixel) and ``seed`` (the default sampling seed) matter to sampling renderers.
    """
    if name not in RENDERERS:
        raise ValueError(f"renderer: expected one of {sorted(RENDERERS)}, got {name!r}")
    return RENDERERS[name](width=int(width), height=int(height), spp=int(spp), seed=int(seed))
