"""Shared Mitsuba plumbing: variant choice, OpenCV camera → ``perspective`` sensor, numpy → ``mi.Mesh``.

Mitsuba is imported on first use (:func:`mitsuba_modules`), never at import of this module. The variant
is Mitsuba's one process-wide setting: ``cuda_ad_rgb`` when torch sees a CUDA device and Mitsuba can
start it, else ``llvm_ad_rgb``. Both are differentiable RGB variants, so the silhouette term and the
path tracer share one. Dr.Jit is pointed at a libLLVM >= 16 here, just before Mitsuba is first imported
(:func:`hoi.llvm.configure_drjit_llvm`), so nothing else in ``render`` needs libLLVM; on a CUDA machine
without it the CUDA variant is used and only the LLVM one is unavailable.

Camera conventions
------------------
Our cameras are OpenCV pinholes (x right, y down, z forward; ``x_cam = R_wc @ x_world + t_wc``; pixel
``(u, v)`` = ``(0, 0)`` is the *centre* of the top-left pixel). Mitsuba's camera looks along +z with
x left and y up, so its local frame is OpenCV's turned 180° about z: ``diag(-1, -1, 1)``. Mitsuba puts
pixel centres at half-integers, so an OpenCV principal point ``cx`` sits at film coordinate ``cx + 0.5``.
"""

from __future__ import annotations

import contextlib
import functools
from types import ModuleType
from typing import Any

import numpy as np
import torch

from hoi.llvm import LLVMNotFoundError, configure_drjit_llvm

__all__ = [
    "OPENCV_FROM_MITSUBA_CAMERA",
    "make_mesh",
    "mitsuba_modules",
    "mitsuba_variant",
    "perspective_sensor",
    "shape_id",
]

# Rotation taking Mitsuba camera-local coordinates (x left, y up, z forward) to OpenCV's (x right,
# y down, z forward). It is its own inverse.
OPENCV_FROM_MITSUBA_CAMERA = np.diag([-1.0, -1.0, 1.0])

# Mitsuba's perspective sensor has square pixels; fx and fy may differ by this relative amount (real
# calibrations differ by ~1e-4) before we refuse, since the error at 1000 px from the centre is 1 px.
_MAX_ASPECT_MISMATCH = 1e-3


@functools.cache
def _choose_variant() -> str:
    candidates = ["llvm_ad_rgb"]
    if torch.cuda.is_available():
        candidates.insert(0, "cuda_ad_rgb")
    errors = []
    try:
        configure_drjit_llvm()  # Dr.Jit reads DRJIT_LIBLLVM_PATH when it is first imported, just below
    except LLVMNotFoundError as exc:
        if candidates == ["llvm_ad_rgb"]:
            raise
        candidates.remove("llvm_ad_rgb")
        errors.append(f"llvm_ad_rgb: {exc}")
    import mitsuba as mi  # lazy: Mitsuba (and libLLVM) load only when a path-traced or silhouette render runs

    for name in candidates:
        if name not in mi.variants():
            errors.append(f"{name}: not compiled into this Mitsuba build")
            continue
        try:
            mi.set_variant(name)
            return name
        except Exception as exc:  # the CUDA variant raises when no driver/OptiX can be started
            errors.append(f"{name}: {exc}")
    raise RuntimeError("no differentiable Mitsuba RGB variant could be started: " + "; ".join(errors))


def mitsuba_variant() -> str:
    """Name of the Mitsuba variant in use, choosing and setting it on the first call.

    If other code switched Mitsuba to another variant since, ours is set again (scene objects built
    in our variant are only valid while it is active).
    """
    name = _choose_variant()
    import mitsuba as mi  # lazy: Mitsuba (and libLLVM) load only when a path-traced or silhouette render runs

    if mi.variant() != name:
        mi.set_variant(name)
    return name


def mitsuba_modules() -> tuple[ModuleType, ModuleType]:
    """``(mitsuba, drjit)`` with our variant set (see :func:`mitsuba_variant`)."""
    mitsuba_variant()
    import drjit as dr  # lazy: Dr.Jit (and libLLVM) load only when a Mitsuba render runs
    import mitsuba as mi  # lazy: Mitsuba (and libLLVM) load only when a path-traced or silhouette render runs

    return mi, dr


@contextlib.contextmanager
def one_drjit_thread():
    """Run the enclosed Mitsuba work on one Dr.Jit thread, then restore the process's thread count.

    With several threads, Mitsuba accumulates samples (a pixel's, or a gradient's scatter into the vertex
    buffer) with atomic adds whose order varies from run to run, so results differ in the last bits; on one
    thread they are the same bytes every time. Parallelism comes from worker processes instead.
    """
    _, dr = mitsuba_modules()
    before = dr.thread_count()
    dr.set_thread_count(1)
    try:
        yield
    finally:
        dr.set_thread_count(before)


def _check_camera(K: np.ndarray, R_wc: np.ndarray, t_wc: np.ndarray, width: int, height: int) -> None:
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
    if R_wc.shape != (3, 3):
        raise ValueError(f"R_wc: expected shape (3, 3), got {R_wc.shape}")
    if t_wc.shape != (3,):
        raise ValueError(f"t_wc: expected shape (3,), got {t_wc.shape}")
    if not (isinstance(width, int | np.integer) and isinstance(height, int | np.integer)):
        raise ValueError(f"width/height: expected ints, got {width!r} x {height!r}")
    if width < 1 or height < 1:
        raise ValueError(f"width/height: expected positive, got {width} x {height}")
    if not np.allclose(R_wc @ R_wc.T, np.eye(3), atol=1e-5) or np.linalg.det(R_wc) < 0:
        raise ValueError("R_wc: expected a rotation matrix (orthonormal, det +1)")
    fx, fy, skew = K[0, 0], K[1, 1], K[0, 1]
    if fx <= 0 or fy <= 0 or K[1, 0] != 0 or np.any(K[2] != (0, 0, 1)):
        raise ValueError(
            f"K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}"
        )
    if abs(skew) > 1e-9 * fx:
        raise ValueError(f"K: Mitsuba's perspective sensor has no skew, got K[0, 1] = {skew}")
    if abs(fx / fy - 1.0) > _MAX_ASPECT_MISMATCH:
        raise ValueError(
            f"K: Mitsuba's perspective sensor has square pixels; fx = {fx} and fy = {fy} differ by more "
            f"than {_MAX_ASPECT_MISMATCH:.0e} (relative). Resample the image to square pixels first."
        )


def perspective_sensor(
    K: np.ndarray,
    R_wc: np.ndarray,
    t_wc: np.ndarray,
    width: int,
    height: int,
    *,
    spp: int,
    rfilter: str = "box",
    pixel_format: str = "rgb",
    sampler: str = "independent",
    sample_border: bool = False,
    near_clip: float = 1e-3,
) -> dict[str, Any]:
    """A Mitsuba ``perspective`` sensor dict reproducing an OpenCV camera exactly.

    ``K`` (3, 3) intrinsics for ``width × height`` pixels; ``R_wc`` (3, 3), ``t_wc`` (3,) world → camera,
    metres. The vertical field of view comes from ``fy``; Mitsuba has square pixels, so ``fx`` must match
    ``fy`` to 0.1 % (else ValueError). ``sampler`` 'stratified' with ``spp=1`` samples pixel centres
    only (used for the AOV masks); 'independent' jitters samples over each pixel.
    """
    mi, _ = mitsuba_modules()
    K = np.asarray(K, dtype=np.float64)
    R_wc = np.asarray(R_wc, dtype=np.float64)
    t_wc = np.asarray(t_wc, dtype=np.float64)
    _check_camera(K, R_wc, t_wc, width, height)
    fy, cx, cy = K[1, 1], K[0, 2], K[1, 2]
    # camera → world, then Mitsuba's local frame is OpenCV's turned 180° about z.
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = R_wc.T @ OPENCV_FROM_MITSUBA_CAMERA
    cam_to_world[:3, 3] = -R_wc.T @ t_wc
    sampler_dict: dict[str, Any] = {"type": sampler, "sample_count": int(spp)}
    if sampler == "stratified":
        sampler_dict["jitter"] = False
    return {
        "type": "perspective",
        "fov_axis": "y",
        "fov": float(np.degrees(2.0 * np.arctan(height / (2.0 * fy)))),
        # Offsets are fractions of the film size, positive towards -u / -v (measured in test_silhouette).
        "principal_point_offset_x": float((width / 2.0 - (cx + 0.5)) / width),
        "principal_point_offset_y": float((height / 2.0 - (cy + 0.5)) / height),
        "near_clip": near_clip,
        "far_clip": 1e4,
        "to_world": mi.ScalarTransform4f(cam_to_world.tolist()),
        "film": {
            "type": "hdrfilm",
            "width": int(width),
            "height": int(height),
            "rfilter": {"type": rfilter},
            "pixel_format": pixel_format,
            "sample_border": sample_border,
        },
        "sampler": sampler_dict,
    }


def make_mesh(
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    bsdf: dict[str, Any] | None = None,
    emitter: dict[str, Any] | None = None,
    vertex_attributes: dict[str, np.ndarray] | None = None,
    vertex_normals: bool = False,
) -> Any:
    """An ``mi.Mesh`` from numpy. ``vertices`` (V, 3) float, ``faces`` (F, 3) int in [0, V).

    ``vertex_attributes`` maps names starting with ``vertex_`` to (V, C) arrays (read by the
    ``mesh_attribute`` texture). With ``vertex_normals`` Mitsuba computes smooth normals (and recomputes
    them whenever the positions are updated); without, shading uses face normals.
    """
    mi, _ = mitsuba_modules()
    vertices = np.asarray(vertices, dtype=np.float32)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{name} vertices: expected shape (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{name} faces: expected integer shape (F, 3), got {faces.dtype} {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(
            f"{name} faces: indices must lie in [0, {len(vertices)}), got [{faces.min()}, {faces.max()}]"
        )
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = mi.load_dict(bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    mesh = mi.Mesh(
        name,
        len(vertices),
        len(faces),
        props=props,
        has_vertex_normals=vertex_normals,
        has_vertex_texcoords=False,
    )
    for attr, values in (vertex_attributes or {}).items():
        values = np.asarray(values, dtype=np.float32)
        if not attr.startswith("vertex_") or values.ndim != 2 or len(values) != len(vertices):
            raise ValueError(
                f"{name} attribute {attr!r}: expected 'vertex_*' with shape (V, C), got {values.shape}"
            )
        mesh.add_attribute(attr, values.shape[1], mi.Float(values.ravel()))
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(vertices.ravel())
    params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
    params.update()
    return mesh


def shape_id(shape: Any) -> int:
    """The value Mitsuba's ``shape_index`` AOV writes for pixels that see ``shape`` (0 = nothing hit)."""
    mi, dr = mitsuba_modules()
    return int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0])
