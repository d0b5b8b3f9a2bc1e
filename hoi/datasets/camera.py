"""Camera conventions of BEHAVE and InterCap, and world → camera conversion of body and object poses.

Every camera here is OpenCV-style (x right, y down, z forward), metres, column vectors. The suite
stores one direction only, **world → camera**: ``x_cam = R_wc · x_world + t_wc``.

* BEHAVE ``config.json`` holds camera → world: ``x_world = R_k · x_k + t_k`` (docs/datasets.md §1.7), so
  ``R_wc = R_kᵀ``, ``t_wc = −R_kᵀ t_k``.
* InterCap ``Color*.json`` holds world → camera with a Rodrigues vector: ``x_cam = Rod(R) · x_world + T``
  (docs/datasets.md §2.2), so ``R_wc = Rod(R)``, ``t_wc = T``.

SMPL-family models rotate the body about the rest pelvis J0, not about the origin, so a rigid change of
frame moves ``transl`` by an extra ``(R_wc − I) J0`` (docs/method.md §1, docs/datasets.md §1.8).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "KINECT",
    "KINECT_INTRINSICS",
    "KINECT_SIZE",
    "Intrinsics",
    "axis_angle_to_matrix_np",
    "behave_world_to_camera",
    "intercap_world_to_camera",
    "invert_rigid",
    "kinect_intrinsics",
    "object_world_to_camera",
    "smpl_world_to_camera",
    "transform_points",
]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a full-resolution colour image: pixels; ``width``/``height`` in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera at ``width × height``: x terms scale by ``width / self.width``, y terms by
        ``height / self.height`` (a size of another aspect ratio gives non-square pixels)."""
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"intrinsics: width and height must be positive, got {width}×{height}")
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height))


# The fixed Kinect camera of the demo and of StackFLOW's augmented data (docs/method.md §9.9, §10).
KINECT_SIZE = (2048, 1536)  # (width, height) in pixels of the intrinsics below
KINECT_INTRINSICS = (1018.952, 779.486, 979.7844, 979.840)  # (cx, cy, fx, fy), docs/method.md §9.9
KINECT = Intrinsics(
    fx=KINECT_INTRINSICS[2],
    fy=KINECT_INTRINSICS[3],
    cx=KINECT_INTRINSICS[0],
    cy=KINECT_INTRINSICS[1],
    width=KINECT_SIZE[0],
    height=KINECT_SIZE[1],
)


def kinect_intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) K of the fixed BEHAVE-augmentation Kinect camera at ``width × height`` pixels.

    x terms scale by ``width / 2048`` and y terms by ``height / 1536`` (as docs/datasets.md halves K for
    half-resolution images); a size that is not 4:3 therefore gives non-square pixels.
    """
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"kinect_intrinsics: width and height must be positive, got {width}×{height}")
    return KINECT.scaled(width, height).K


def _mat(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {x.shape}")
    return x


def _vec(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1:] != (3,):
        raise ValueError(f"{name} must have shape (..., 3), got {x.shape}")
    return x


def _apply(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) @ (..., 3) → (..., 3), broadcasting."""
    return (R @ v[..., None])[..., 0]


def axis_angle_to_matrix_np(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle, radians (Rodrigues vector) → (..., 3, 3) float64 rotation matrices."""
    rotvec = _vec(rotvec, "rotvec")
    flat = np.array(rotvec.reshape(-1, 3))  # a writable copy: scipy rejects read-only buffers
    return Rotation.from_rotvec(flat).as_matrix().reshape(*rotvec.shape[:-1], 3, 3)


def invert_rigid(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``x ↦ R x + t``: returns ``(Rᵀ, −Rᵀ t)``. R (..., 3, 3), t (..., 3)."""
    R, t = _mat(R, "R"), _vec(t, "t")
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -_apply(Rt, t)


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) points → (N, 3) ``R · p + t``. R (3, 3), t (3,)."""
    points, R, t = _vec(points, "points"), _mat(R, "R"), _vec(t, "t")
    return points @ R.T + t


def behave_world_to_camera(R_k: np.ndarray, t_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BEHAVE ``config.json`` (camera k → world) → world → camera ``(R_wc (3, 3), t_wc (3,))``."""
    return invert_rigid(R_k, t_k)


def intercap_world_to_camera(rvec: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """InterCap ``Color*.json`` ``R`` (3,) Rodrigues, ``T`` (3,) metres → ``(R_wc (3, 3), t_wc (3,))``."""
    return axis_angle_to_matrix_np(rvec), _vec(T, "T").copy()


def smpl_world_to_camera(
    global_orient: np.ndarray,
    transl: np.ndarray,
    j0: np.ndarray,
    R_wc: np.ndarray,
    t_wc: np.ndarray,
    *,
    exact: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Re-express SMPL/SMPL-H/SMPL-X root parameters from the world frame in a camera frame.

    The body is ``v = R_g (v0 − J0) + J0 + t`` with ``J0`` the rest-pose pelvis of the shaped model
    (zero pose, zero ``transl``). Applying ``x ↦ R_wc x + t_wc`` gives, exactly,
    ``R_g' = R_wc R_g`` and ``t' = R_wc (t + J0) + t_wc − J0``.

    ``exact=False`` reproduces the official BEHAVE/StackFLOW preprocessing, which **omits the J0
    term**: ``t' = R_wc t + t_wc`` (docs/method.md §1; docs/datasets.md §1.8). Its bodies are off by
    ``(R_wc − I) J0`` (centimetres for a side Kinect); use it only to match StackFLOW's annotation files.

    Args:
        global_orient: (..., 3, 3) root rotation, world frame.
        transl: (..., 3) model ``transl``, metres, world frame.
        j0: (..., 3) rest pelvis of the shaped model, metres, model frame (depends on betas only).
        R_wc: (3, 3) world → camera rotation. t_wc: (3,) metres.

    Returns:
        ``(R_g' (..., 3, 3), t' (..., 3))`` in the camera frame.
    """
    R_g, t, j0 = _mat(global_orient, "global_orient"), _vec(transl, "transl"), _vec(j0, "j0")
    R_wc, t_wc = _mat(R_wc, "R_wc"), _vec(t_wc, "t_wc")
    R_cam = R_wc @ R_g
    if exact:
        t_cam = _apply(R_wc, t + j0) + t_wc - j0
    else:
        t_cam = _apply(R_wc, t) + t_wc
    return R_cam, t_cam


def object_world_to_camera(
    R: np.ndarray, t: np.ndarray, R_wc: np.ndarray, t_wc: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Object pose ``v_world = R v + t`` (centred template) → camera: ``(R_wc R, R_wc t + t_wc)``.

    R (..., 3, 3), t (..., 3) world frame; R_wc (3, 3), t_wc (3,). No pivot term: the template is
    already centred, so the rotation acts about the origin of the template frame.
    """
    R, t = _mat(R, "R"), _vec(t, "t")
    R_wc, t_wc = _mat(R_wc, "R_wc"), _vec(t_wc, "t_wc")
    return R_wc @ R, _apply(R_wc, t) + t_wc
