"""Evaluation metrics (docs/method.md §8): Chamfer distance with and without HOI alignment, per frame and
over the forward windows of a sequence.

Per mesh: 10,000 area-uniform surface samples (trimesh), the **sum** of the two directional mean
nearest-neighbour distances (not squared), in metres; reported here in **cm**. "HOI aligned" fits one
similarity Procrustes from the reconstruction to the GT on the concatenated human + object vertices
(falling back to the human vertices when the counts differ) and applies it to both meshes.
Sampling is seeded per call, unlike the official code (docs/method.md §13).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from hoi.procrustes import similarity_procrustes
from hoi.sequence import forward_window_alignment

__all__ = ["HOIChamfer", "chamfer_distance", "hoi_chamfer", "sample_surface", "sequence_hoi_chamfer"]

Alignment = Literal["hoi", "none", "human"]


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int) -> np.ndarray:
    """(count, 3) area-uniform random points on the mesh surface (trimesh), from ``seed``."""
    faces = np.asarray(faces)
    if faces.ndim != 2 or len(faces) == 0:
        raise ValueError("faces is empty: cannot sample a surface")
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), faces, process=False)
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return points


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Bidirectional Chamfer ``mean_a min_b ‖a − b‖ + mean_b min_a ‖a − b‖`` for (N, 3), (M, 3) points."""
    d_ab, _ = cKDTree(b).query(a, k=1)
    d_ba, _ = cKDTree(a).query(b, k=1)
    return float(d_ab.mean() + d_ba.mean())


@dataclass(frozen=True)
class HOIChamfer:
    """Chamfer distances in cm for one frame."""

    human_cm: float
    object_cm: float
    alignment: str  # an Alignment, or "window W" for the sequence metric's forward windows


def hoi_chamfer(
    rec_human: np.ndarray,
    rec_object: np.ndarray,
    gt_human: np.ndarray,
    gt_object: np.ndarray,
    human_faces: np.ndarray,
    object_faces: np.ndarray,
    *,
    gt_human_faces: np.ndarray | None = None,
    gt_object_faces: np.ndarray | None = None,
    alignment: Alignment = "hoi",
    samples: int = 10_000,
    seed: int = 7,
) -> HOIChamfer:
    """Human and object Chamfer (cm) of a reconstruction against GT; vertex arrays (V, 3) in metres."""
    rec_h = np.asarray(rec_human, dtype=np.float64)
    rec_o = np.asarray(rec_object, dtype=np.float64)
    if alignment != "none":
        use_hoi = alignment == "hoi" and len(rec_h) == len(gt_human) and len(rec_o) == len(gt_object)
        src = np.concatenate([rec_h, rec_o]) if use_hoi else rec_h
        dst = np.concatenate([gt_human, gt_object]) if use_hoi else np.asarray(gt_human)
        if len(src) != len(dst):
            raise ValueError(f"alignment needs equal vertex counts, got {len(src)} and {len(dst)}")
        s, R, t = (
            v[0].numpy()
            for v in similarity_procrustes(torch.from_numpy(src)[None], torch.from_numpy(dst)[None].double())
        )
        rec_h = s * rec_h @ R.T + t
        rec_o = s * rec_o @ R.T + t
    gt_hf = human_faces if gt_human_faces is None else gt_human_faces
    gt_of = object_faces if gt_object_faces is None else gt_object_faces
    # Distinct seeds per surface so that rec and GT of identical meshes are not sampled identically.
    ch = chamfer_distance(
        sample_surface(rec_h, human_faces, samples, seed), sample_surface(gt_human, gt_hf, samples, seed + 1)
    )
    co = chamfer_distance(
        sample_surface(rec_o, object_faces, samples, seed + 2),
        sample_surface(gt_object, gt_of, samples, seed + 3),
    )
    return HOIChamfer(human_cm=100.0 * ch, object_cm=100.0 * co, alignment=alignment)


def sequence_hoi_chamfer(
    rec_human: np.ndarray,
    rec_object: np.ndarray,
    gt_human: np.ndarray,
    gt_object: np.ndarray,
    human_faces: np.ndarray,
    object_faces: np.ndarray,
    *,
    window: int,
    samples: int = 10_000,
    seed: int = 7,
) -> list[HOIChamfer]:
    """Per-frame human and object Chamfer (cm) of a sequence (T, V, 3) after the forward-window alignment of
    :func:`hoi.sequence.forward_window_alignment` (``window`` 1: the frame metric; 10: the sequence metric)."""
    aligned_h, aligned_o = forward_window_alignment(rec_human, rec_object, gt_human, gt_object, window)
    return [
        replace(
            hoi_chamfer(
                h, o, gh, go, human_faces, object_faces, alignment="none", samples=samples, seed=seed
            ),
            alignment=f"window {window}",
        )
        for h, o, gh, go in zip(aligned_h, aligned_o, gt_human, gt_object, strict=True)
    ]
