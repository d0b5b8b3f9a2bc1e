"""Plain dense reference of the offset latent space, for tests and benchmarks only.

It materialises the (N, 3·m·n) offsets and runs ``sklearn.decomposition.PCA`` on them, as the
official ``extract_pca.py`` does (docs/method.md §3). Memory grows as N·m·n: never use it in the pipeline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from hoi.offsets import materialise_offsets, stack_anchors

__all__ = ["DensePCA", "fit_dense_pca"]


@dataclass(frozen=True)
class DensePCA:
    """mean (D,), components (k, D) orthonormal rows, explained_variance (k,), D = 3·m·n."""

    mean: np.ndarray
    components: np.ndarray
    explained_variance: np.ndarray

    def encode(self, offsets: Tensor) -> Tensor:
        """(B, m, n, 3) → γ (B, k) = C (x − μ)."""
        C = torch.as_tensor(self.components, dtype=offsets.dtype)
        mu = torch.as_tensor(self.mean, dtype=offsets.dtype)
        return (offsets.reshape(offsets.shape[0], -1) - mu) @ C.T

    def decode(self, gamma: Tensor, m: int, n: int) -> Tensor:
        """γ (B, k) → offsets (B, m, n, 3) = Cᵀ γ + μ."""
        C = torch.as_tensor(self.components, dtype=gamma.dtype)
        mu = torch.as_tensor(self.mean, dtype=gamma.dtype)
        return (gamma @ C + mu).reshape(gamma.shape[0], m, n, 3)


def fit_dense_pca(h: Tensor, o: Tensor, k: int, *, svd_solver: str = "full", seed: int = 0) -> DensePCA:
    """sklearn PCA on materialised offsets of h (N, m, 3), o (N, n, 3)."""
    # lazy: scikit-learn takes seconds to import; only the dense reference PCA needs it
    from sklearn.decomposition import PCA

    x = materialise_offsets(stack_anchors(h, o), h.shape[1]).reshape(h.shape[0], -1).numpy()
    pca = PCA(n_components=k, svd_solver=svd_solver, random_state=seed).fit(x)
    return DensePCA(mean=pca.mean_, components=pca.components_, explained_variance=pca.explained_variance_)
