"""Rotation conversions, all through roma.

6D ("rot6d") follows the official StackFLOW / pytorch3d convention (docs/method.md §0): the six numbers are
the **first two rows** of the matrix, ``[R00 R01 R02 R10 R11 R12]``, and decoding Gram–Schmidt
orthonormalises those rows. roma's ``special_gramschmidt`` works on columns, hence the transposes.
Rotation matrices act on column vectors (``x' = R x``).
"""

from __future__ import annotations

import roma
import torch
from torch import Tensor

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_rot6d",
    "random_rotation",
    "rot6d_to_matrix",
]


def rot6d_to_matrix(rot6d: Tensor) -> Tensor:
    """(..., 6) rows-convention 6D → (..., 3, 3) rotation matrices."""
    if rot6d.shape[-1] != 6:
        raise ValueError(f"rot6d must have shape (..., 6), got {tuple(rot6d.shape)}")
    rows = rot6d.reshape(*rot6d.shape[:-1], 2, 3)
    return roma.special_gramschmidt(rows.transpose(-1, -2)).transpose(-1, -2)


def matrix_to_rot6d(R: Tensor) -> Tensor:
    """(..., 3, 3) rotation matrices → (..., 6): the first two rows, flattened."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """(..., 3) axis-angle (radians) → (..., 3, 3)."""
    if rotvec.shape[-1] != 3:
        raise ValueError(f"axis-angle must have shape (..., 3), got {tuple(rotvec.shape)}")
    return roma.rotvec_to_rotmat(rotvec)


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """(..., 3, 3) → (..., 3) axis-angle (radians)."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    return roma.rotmat_to_rotvec(R)


def random_rotation(n: int, *, generator: torch.Generator, dtype=torch.float64) -> Tensor:
    """(n, 3, 3) rotations, uniform on SO(3), from an explicit generator."""
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    return roma.unitquat_to_rotmat(q / q.norm(dim=-1, keepdim=True))
