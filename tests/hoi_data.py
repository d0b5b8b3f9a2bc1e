"""Synthetic anchor data with a known, well-separated spectrum, shared by the core tests."""

from __future__ import annotations

import torch


def low_rank_anchors(
    N: int, m: int, n: int, rank: int, *, seed: int = 0, noise: float = 1e-3, dtype=torch.float64
):
    """h (N, m, 3), o (N, n, 3): a mean pose plus ``rank`` factors with geometric scales, plus noise."""
    g = torch.Generator().manual_seed(seed)
    p = 3 * (m + n)
    base = torch.randn(p, generator=g, dtype=dtype) * 0.3
    basis = torch.linalg.qr(torch.randn(p, rank, generator=g, dtype=dtype))[0]
    scales = 0.2 * 0.75 ** torch.arange(rank, dtype=dtype)
    coeff = torch.randn(N, rank, generator=g, dtype=dtype) * scales
    y = base + coeff @ basis.T + noise * torch.randn(N, p, generator=g, dtype=dtype)
    y = y.reshape(N, m + n, 3)
    return y[:, :m], y[:, m:]
