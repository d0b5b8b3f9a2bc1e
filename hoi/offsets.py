"""Human–object offsets in factored form.

The offsets of one instance are ``d_ij = o_j − h_i`` for ``m`` body anchors ``h`` and ``n`` object
anchors ``o`` (docs/method.md §3, layout ``[i][j][xyz]``). Stacking the anchors as ``y = (h, o)`` of shape
``(m + n, 3)``, the offset vector is ``x = D y`` for a fixed difference operator ``D`` that acts on
each coordinate alike. Its Gram matrix ``G = DᵀD`` has a closed form,

    (G y)_h_i = n (h_i − ō),        (G y)_o_j = m (o_j − h̄),

whose eigen-decomposition is also closed form: eigenvalue ``n`` on centred body anchors, ``m`` on
centred object anchors, ``m + n`` on the direction ``e = (−n·1_m, m·1_n)`` (the mean offset
``δ = ō − h̄``) and 0 on a common translation. So every power ``G^p`` costs O(m + n) and
``‖D y‖² = yᵀ G y`` is evaluated without ever materialising the ``3·m·n`` offsets.

All functions take anchors stacked body-first, ``y`` (..., m + n, 3), and the body count ``m``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "difference_adjoint",
    "gram_apply",
    "gram_power",
    "materialise_offsets",
    "offset_loss",
    "offset_loss_dense",
    "split_anchors",
    "stack_anchors",
]


def stack_anchors(h: Tensor, o: Tensor) -> Tensor:
    """(..., m, 3) body anchors and (..., n, 3) object anchors → (..., m + n, 3)."""
    if h.shape[-1] != 3 or o.shape[-1] != 3 or h.shape[:-2] != o.shape[:-2]:
        raise ValueError(
            f"expected h (..., m, 3) and o (..., n, 3), got {tuple(h.shape)} and {tuple(o.shape)}"
        )
    return torch.cat([h, o], dim=-2)


def split_anchors(y: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """(..., m + n, 3) → ((..., m, 3), (..., n, 3))."""
    if y.shape[-1] != 3 or not 0 < m < y.shape[-2]:
        raise ValueError(f"expected y (..., m + n, 3) with 0 < m={m} < m + n, got {tuple(y.shape)}")
    return y[..., :m, :], y[..., m:, :]


def materialise_offsets(y: Tensor, m: int) -> Tensor:
    """Dense offsets ``d_ij = o_j − h_i``: (..., m + n, 3) → (..., m, n, 3). Memory O(m·n)."""
    h, o = split_anchors(y, m)
    return o.unsqueeze(-3) - h.unsqueeze(-2)


def difference_adjoint(d: Tensor) -> Tensor:
    """``Dᵀ v`` for an offset-shaped ``v`` (..., m, n, 3) → anchor-shaped (..., m + n, 3).

    ``(Dᵀ v)_h_i = −Σ_j v_ij`` and ``(Dᵀ v)_o_j = Σ_i v_ij``; used to encode dense (official) offsets.
    """
    if d.dim() < 3 or d.shape[-1] != 3:
        raise ValueError(f"expected offsets (..., m, n, 3), got {tuple(d.shape)}")
    return torch.cat([-d.sum(dim=-2), d.sum(dim=-3)], dim=-2)


def gram_power(y: Tensor, m: int, power: float) -> Tensor:
    """``G^p y`` in closed form, O(m + n). Negative powers are pseudo-inverse powers (null space → 0).

    y: (..., m + n, 3) → (..., m + n, 3).
    """
    h, o = split_anchors(y, m)
    n = o.shape[-2]
    h_mean = h.mean(dim=-2, keepdim=True)
    o_mean = o.mean(dim=-2, keepdim=True)
    delta = o_mean - h_mean  # (..., 1, 3): mean offset
    # y = centred parts + (δ / (m + n)) e + common translation; scale each eigen-part by λ^p.
    coef = delta * ((m + n) ** (power - 1.0))
    h_out = (n**power) * (h - h_mean) - n * coef
    o_out = (m**power) * (o - o_mean) + m * coef
    return torch.cat([h_out, o_out], dim=-2)


def gram_apply(y: Tensor, m: int) -> Tensor:
    """``G y`` (..., m + n, 3): ``(G y)_h_i = n (h_i − ō)``, ``(G y)_o_j = m (o_j − h̄)``."""
    h, o = split_anchors(y, m)
    n = o.shape[-2]
    return torch.cat([n * (h - o.mean(dim=-2, keepdim=True)), m * (o - h.mean(dim=-2, keepdim=True))], dim=-2)


def offset_loss(y: Tensor, y_hat: Tensor, m: int) -> Tensor:
    """Squared-L2 offset loss ``Σ_ij ‖d_ij − d̂_ij‖² = (y − ŷ)ᵀ G (y − ŷ)`` (paper eq. 4), O(m + n).

    y, y_hat: (B, m + n, 3) → (B,). Differentiable in both arguments.
    """
    if y.shape != y_hat.shape:
        raise ValueError(
            f"y and y_hat must have the same shape, got {tuple(y.shape)} and {tuple(y_hat.shape)}"
        )
    r = y - y_hat
    h, o = split_anchors(r, m)
    n = o.shape[-2]
    # Σ_ij ‖o_j − h_i‖² = n Σ‖h‖² + m Σ‖o‖² − 2 (Σh)·(Σo)
    return (
        n * h.square().sum(dim=(-2, -1))
        + m * o.square().sum(dim=(-2, -1))
        - 2.0 * (h.sum(dim=-2) * o.sum(dim=-2)).sum(dim=-1)
    )


def offset_loss_dense(y: Tensor, y_hat: Tensor, m: int) -> Tensor:
    """Dense reference of :func:`offset_loss`: materialises both offset sets (tests and benchmarks only)."""
    d = materialise_offsets(y, m)
    d_hat = materialise_offsets(y_hat, m)
    return torch.einsum("...ijc,...ijc->...", d - d_hat, d - d_hat)
