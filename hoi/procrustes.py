"""Closed-form rigid (Kabsch) and similarity (Umeyama) alignment, batched and differentiable.

Solved in float64 (docs/method.md §4: the 3×3 SVD is ill-conditioned in float32) and cast back. Torch has a
batched differentiable SVD; no library offers a weighted, batched, reflection-safe Kabsch with
autograd, so the few lines live here.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["apply_rigid", "apply_similarity", "kabsch", "similarity_procrustes"]


def _check(source: Tensor, target: Tensor, weights: Tensor | None) -> None:
    if source.dim() != 3 or source.shape[-1] != 3 or source.shape != target.shape:
        raise ValueError(
            f"source and target must both be (B, N, 3), got {tuple(source.shape)} and {tuple(target.shape)}"
        )
    if weights is not None and weights.shape != source.shape[:2]:
        raise ValueError(f"weights must be (B, N) = {tuple(source.shape[:2])}, got {tuple(weights.shape)}")


def _weighted_cross(source: Tensor, target: Tensor, weights: Tensor | None):
    """Centroids and weighted cross-covariance in float64."""
    q = source.double()
    p = target.double()
    if weights is None:
        w = torch.full(q.shape[:2], 1.0 / q.shape[1], dtype=torch.float64, device=q.device)
    else:
        w = weights.double()
        w = w / w.sum(dim=1, keepdim=True).clamp_min(1e-300)
    q_bar = (w[..., None] * q).sum(dim=1)
    p_bar = (w[..., None] * p).sum(dim=1)
    qc = q - q_bar[:, None]
    pc = p - p_bar[:, None]
    M = torch.einsum("bn,bni,bnj->bij", w, pc, qc)  # Σ w (p − p̄)(q − q̄)ᵀ
    return w, q_bar, p_bar, qc, M


def _rotation_from_cross(M: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    U, S, Vh = torch.linalg.svd(M)
    d = torch.det(U @ Vh)
    D = torch.ones_like(S)
    D = torch.stack([D[:, 0], D[:, 1], torch.sign(d) + (d == 0)], dim=-1)  # reflection fix
    R = U @ torch.diag_embed(D) @ Vh
    return R, S, D


def kabsch(source: Tensor, target: Tensor, weights: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Rigid (R, t) minimising ``Σ w ‖R q + t − p‖²``.

    source q, target p: (B, N, 3); weights (B, N) ≥ 0 or None (uniform).
    Returns R (B, 3, 3) with det +1 and t (B, 3), in the input dtype.
    """
    _check(source, target, weights)
    _, q_bar, p_bar, _, M = _weighted_cross(source, target, weights)
    R, _, _ = _rotation_from_cross(M)
    t = p_bar - torch.einsum("bij,bj->bi", R, q_bar)
    return R.to(source.dtype), t.to(source.dtype)


def similarity_procrustes(
    source: Tensor, target: Tensor, weights: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Similarity (s, R, t) minimising ``Σ w ‖s R q + t − p‖²`` (Umeyama 1991).

    source, target: (B, N, 3). Returns s (B,), R (B, 3, 3), t (B, 3) in the input dtype.
    """
    _check(source, target, weights)
    w, q_bar, p_bar, qc, M = _weighted_cross(source, target, weights)
    R, S, D = _rotation_from_cross(M)
    var_q = (w[..., None] * qc.square()).sum(dim=(1, 2))
    s = (S * D).sum(dim=-1) / var_q.clamp_min(1e-300)
    t = p_bar - s[:, None] * torch.einsum("bij,bj->bi", R, q_bar)
    dt = source.dtype
    return s.to(dt), R.to(dt), t.to(dt)


def apply_rigid(points: Tensor, R: Tensor, t: Tensor) -> Tensor:
    """(B, N, 3) points → ``R p + t`` with R (B, 3, 3), t (B, 3)."""
    return torch.einsum("bij,bnj->bni", R, points) + t[:, None]


def apply_similarity(points: Tensor, s: Tensor, R: Tensor, t: Tensor) -> Tensor:
    """(B, N, 3) points → ``s R p + t``."""
    return s[:, None, None] * torch.einsum("bij,bnj->bni", R, points) + t[:, None]
