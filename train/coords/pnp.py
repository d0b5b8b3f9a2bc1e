"""The object pose a PnP reads from 2D–3D correspondences, and its error against a known pose.

Used to measure a coordinate network (or any EPro-PnP-layout file): the cells whose weight is within
``keep`` of the best go to OpenCV's RANSAC EPnP, and its inliers to a Levenberg–Marquardt refinement
(``cv2.solvePnPRefineLM``). OpenCV's solvers take no per-point weights, hence the selection by weight; the
post-optimisation itself uses every weight (docs/evaluation.md).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["pose_error", "solve_pnp"]


def solve_pnp(
    x3d: np.ndarray,
    x2d: np.ndarray,
    w2d: np.ndarray,
    K: np.ndarray,
    *,
    keep: float = 0.25,
    reprojection_px: float = 8.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(R (3, 3), t (3,))`` template → camera (metres) from ``x3d`` (N, 3) template metres, ``x2d`` (N, 2)
    pixels and ``w2d`` (N, 2) ≥ 0 weights; None when fewer than 6 cells pass or RANSAC finds no pose.

    Cells with mean weight ≥ ``keep`` · the largest are used; RANSAC's inlier threshold is
    ``reprojection_px`` pixels. ``seed`` seeds OpenCV's RNG, so the same input gives the same pose.
    """
    w = np.asarray(w2d, dtype=np.float64).mean(axis=1)
    if not np.isfinite(w).all() or w.max(initial=0.0) <= 0:
        return None
    use = w >= keep * w.max()
    if use.sum() < 6:
        return None
    obj = np.ascontiguousarray(x3d[use], dtype=np.float64)
    img = np.ascontiguousarray(x2d[use], dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj, img, K, None, iterationsCount=200, reprojectionError=reprojection_px, flags=cv2.SOLVEPNP_EPNP
    )
    if not ok or inliers is None or len(inliers) < 6:
        return None
    idx = inliers[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.reshape(3)


def pose_error(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in cm) between two template → camera poses. A
    symmetric object's rotation error counts its symmetry as an error."""
    cos = (np.trace(np.asarray(R) @ np.asarray(R_gt).T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))), float(
        100 * np.linalg.norm(np.asarray(t) - t_gt)
    )
