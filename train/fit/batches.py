"""A collated batch on its way to the model: moved to the device, and counted (images/s, weighted means).

A batch is what the DataLoader's ``collate_fn`` returns: a tensor ``(B, …)``, a mapping of tensors ``(B, …)``
and per-sample lists (ids, names), or a list/tuple of tensors. Training and validation read batches the
same way, so both use these two functions.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

__all__ = ["count_samples", "to_device"]


def to_device(batch: Any, device: torch.device) -> Any:
    """``batch`` with every tensor on ``device`` (non-blocking: pinned CUDA copies overlap); the rest as is."""
    if isinstance(batch, Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)) and batch and isinstance(batch[0], Tensor):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def count_samples(batch: Any) -> int:
    """B: the leading size of the first tensor with one (or the length of the first per-sample list)."""
    if isinstance(batch, Tensor):
        return int(batch.shape[0])
    if isinstance(batch, Mapping):
        for v in batch.values():
            if isinstance(v, Tensor) and v.ndim > 0:
                return int(v.shape[0])
            if isinstance(v, (list, tuple)):
                return len(v)
    if isinstance(batch, (list, tuple)) and batch:
        return count_samples(batch[0])
    raise TypeError(f"cannot tell the batch size of a {type(batch).__name__}")
