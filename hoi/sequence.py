"""Sequences of one camera: overlapping frame windows, the smoothing function, and the windowed alignment
of the sequence metric (docs/method.md §7.3 and §8; StackFLOW's ``optimization_sequence.py`` and its
BEHAVE-Ext / InterCap sequence evaluation).

Frames are the leading axis everywhere: a sequence of T frames is an array (T, ...) in the camera frame.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from hoi.procrustes import similarity_procrustes

__all__ = ["forward_window_alignment", "smoothness", "window_spans"]


def window_spans(n_frames: int, size: int = 128, stride: int = 64) -> list[tuple[int, int]]:
    """Half-open frame ranges ``[start, stop)`` of the overlapping optimisation windows.

    Windows start every ``stride`` frames and hold ``size`` frames (the last one fewer); the first window
    that reaches the last frame is the last window, so every frame lies in at least one window and, with
    ``stride = size / 2``, every frame after the first ``stride`` lies in exactly two (StackFLOW: 128 / 64).
    """
    if n_frames < 1:
        raise ValueError(f"a sequence needs at least one frame, got {n_frames}")
    if not 0 < stride <= size:
        raise ValueError(f"the stride must lie in (0, size = {size}], got {stride}")
    spans = []
    for start in range(0, n_frames, stride):
        spans.append((start, min(start + size, n_frames)))
        if start + size >= n_frames:
            break
    return spans


def smoothness(x: Tensor, velocity_weight: float = 100.0, reach: int = 3) -> Tensor:
    """Scalar smoothing penalty of a sequence x (T, ...): ``w_v · mean (x_{t+1} − x_t)²`` plus
    ``Σ_{k=1..reach} 0.5^{k−1} · mean (x_{t−k} + x_{t+k} − 2 x_t)²``.

    The means run over every frame and every element (StackFLOW's ``any_smooth_loss``): a variable with more
    elements per frame does not weigh more. A term whose frame difference does not fit in T frames is left
    out, so a single frame costs 0.
    """
    flat = x.reshape(x.shape[0], -1)
    loss = flat.new_zeros(())
    if len(flat) >= 2:
        loss = loss + velocity_weight * (flat[1:] - flat[:-1]).square().mean()
    for k in range(1, reach + 1):
        if len(flat) <= 2 * k:
            break
        second = flat[: -2 * k] + flat[2 * k :] - 2.0 * flat[k:-k]
        loss = loss + 0.5 ** (k - 1) * second.square().mean()
    return loss


def forward_window_alignment(
    rec_human: np.ndarray, rec_object: np.ndarray, gt_human: np.ndarray, gt_object: np.ndarray, window: int
) -> tuple[np.ndarray, np.ndarray]:
    """The reconstruction of every frame under the similarity fitted over its forward window.

    rec_*, gt_*: (T, V, 3) vertices in the camera frame, in metres, with equal counts in rec and GT. For
    frame i one similarity Procrustes maps the human and object vertices of frames i … i + window − 1
    jointly onto the GT (the window is cut at the end of the sequence) and is applied to frame i only:
    ``window = 1`` is the frame metric's HOI alignment, ``window = 10`` the sequence metric's, which lets a
    constant error through unchanged and exposes jitter between frames. Returns (T, Vh, 3) and (T, Vo, 3).
    """
    rec = np.concatenate([rec_human, rec_object], axis=1).astype(np.float64)
    gt = np.concatenate([gt_human, gt_object], axis=1).astype(np.float64)
    if rec.shape != gt.shape or rec.ndim != 3 or rec.shape[-1] != 3:
        raise ValueError(f"reconstruction and GT must both be (T, V, 3), got {rec.shape} and {gt.shape}")
    if window < 1:
        raise ValueError(f"the window must hold at least one frame, got {window}")
    n_frames, n_vertices = rec.shape[:2]
    aligned = np.empty_like(rec)
    for i in range(n_frames):
        stop = min(i + window, n_frames)
        src = torch.from_numpy(rec[i:stop].reshape(1, -1, 3))
        dst = torch.from_numpy(gt[i:stop].reshape(1, -1, 3))
        s, R, t = (v[0].numpy() for v in similarity_procrustes(src, dst))
        aligned[i] = s * rec[i] @ R.T + t
    n_human = rec_human.shape[1]
    return aligned[:, :n_human], aligned[:, n_human:n_vertices]
