"""The rotational symmetries of an object template, and the symmetry-resolved coordinate targets of a batch.

A uniformly coloured ball looks the same in every orientation, and a box with two equal sides the same under
the 8 rotations that keep its shape: the object coordinate of a pixel is then not a function of the image,
and an L1 on it learns the mean over the equivalent answers. Each object's group is read from its template
(:func:`template_symmetry`): a rotation ``S`` about the centred template's origin is a symmetry when it maps
the template's surface onto itself (surface samples land within ``tol`` · the bounding-box diagonal of the
surface). Candidates: the 24 rotations of the cube (axis permutations with signs) and the rotations by
multiples of 10° about each axis, closed under composition. A template whose surface points all lie at one
distance from the origin is a sphere (every rotation is a symmetry).

If ``S`` is a symmetry, the pose ``(R S, t)`` renders the same image as ``(R, t)`` and the visible point ``x``
(template frame) of a pixel is ``Sᵀ x`` in it. The targets the loss compares against
(:func:`resolve_symmetry`):

* a finite group: of ``{Sᵀ x : S in the group}``, the one nearest (L1 over the visible cells) to the
  network's prediction, and the pose rotation ``R S`` that goes with it (the minimum over the group);
* a sphere: the camera-aligned equivalent ``R x``, with pose rotation ``I`` (the element ``S = Rᵀ``; a
  continuous group offers no finite set to take the minimum over, and this one is a function of the pixel).

The symmetries are declared by the templates themselves; ``data.symmetry: none`` or ``data.asymmetric``
(object names) turn them off, for an object whose texture tells its orientation.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from torch import Tensor

__all__ = [
    "IDENTITY",
    "Symmetry",
    "padded_rotations",
    "resolve_symmetry",
    "symmetric_rotation_error",
    "template_symmetry",
]


@dataclass(frozen=True)
class Symmetry:
    """``rotations`` (G, 3, 3) the finite group's elements, the identity first; ``sphere``: every rotation."""

    rotations: np.ndarray
    sphere: bool = False

    @property
    def order(self) -> int:
        return len(self.rotations)


IDENTITY = Symmetry(np.eye(3)[None])


def _axis_rotation(axis: int, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _candidates() -> np.ndarray:
    """(24 + 3 · 35, 3, 3): the cube's rotations and the 10° steps about x, y and z."""
    cube = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            if np.linalg.det(M) > 0:
                cube.append(M)
    steps = [_axis_rotation(ax, 10.0 * k) for ax in range(3) for k in range(1, 36)]
    return np.stack(cube + steps)


def _unique(rotations: list[np.ndarray]) -> list[np.ndarray]:
    out: list[np.ndarray] = []
    for R in rotations:
        if all(np.abs(R - Q).max() > 1e-6 for Q in out):
            out.append(R)
    return out


def _closure(group: list[np.ndarray], cap: int) -> list[np.ndarray]:
    """``group`` and all its products (at most ``cap`` elements): a set of symmetries that is a group."""
    group = _unique(group)
    while len(group) < cap:
        new = _unique(group + [A @ B for A in group for B in group])
        if len(new) == len(group):
            break
        group = new
    return group[:cap]


def template_symmetry(
    vertices: np.ndarray, faces: np.ndarray, *, tol: float = 0.01, samples: int = 600, seed: int = 0
) -> Symmetry:
    """The rotational symmetries of the centred template ``vertices`` (V, 3) metres, ``faces`` (F, 3)
    (module docstring); ``tol`` is a share of the bounding-box diagonal."""
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    points, _ = trimesh.sample.sample_surface(mesh, samples, seed=seed)
    span = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    eps = tol * span
    radius = np.linalg.norm(points, axis=1)
    if radius.max() - radius.min() <= eps and mesh.area >= 0.95 * 4 * np.pi * radius.mean() ** 2:
        return Symmetry(np.eye(3)[None], sphere=True)  # the whole sphere, not a cap of one
    found = [np.eye(3)]
    for S in _candidates():
        # most candidates fail on a few points: test those first
        for chunk in (points[:32], points[32:]):
            _, dist, _ = trimesh.proximity.closest_point(mesh, chunk @ S.T)
            if dist.max() > eps:
                break
        else:
            found.append(S)
    return Symmetry(np.stack(_closure(found, cap=96)))


def padded_rotations(symmetry: Symmetry, order: int) -> np.ndarray:
    """(order, 3, 3) float32: the group's elements, padded with the identity (a repeat leaves a minimum
    over the group unchanged)."""
    R = np.asarray(symmetry.rotations, np.float32)
    pad = np.repeat(np.eye(3, dtype=np.float32)[None], order - len(R), axis=0)
    return np.concatenate([R, pad])


def resolve_symmetry(pred: Tensor, batch: dict) -> tuple[Tensor, Tensor]:
    """Per sample, the target equivalent to ``batch["noc"]`` (B, 3, 64, 64) nearest to ``pred`` (B, 3, 64,
    64) and its pose rotation (B, 3, 3) (module docstring). ``batch["symmetry"]`` (B, G, 3, 3) and
    ``batch["sphere"]`` (B,) give each sample's group; without them the targets are returned as they are."""
    if "symmetry" not in batch:
        return batch["noc"], batch["R"]
    B, _, H, W = batch["noc"].shape
    extent = batch["half_extent"][:, None, :]  # (B, 1, 3)
    on = batch["on"].reshape(B, -1, 1)
    x = batch["noc"].flatten(2).transpose(1, 2) * extent  # (B, N, 3) metres
    S = batch["symmetry"]
    candidates = torch.einsum("bgji,bnj->bgni", S, x) / extent[:, None]  # Sᵀ x, (B, G, N, 3)
    p = pred.detach().flatten(2).transpose(1, 2)
    cost = ((candidates - p[:, None]).abs() * on[:, None]).sum(dim=(2, 3))  # (B, G)
    best = cost.argmin(dim=1)
    rows = torch.arange(B, device=x.device)
    target, R = candidates[rows, best], batch["R"] @ S[rows, best]
    sphere = batch["sphere"].reshape(B) > 0.5
    if bool(sphere.any()):
        aligned = (x @ batch["R"].transpose(1, 2)) / extent  # R x per point
        target = torch.where(sphere[:, None, None], aligned, target)
        R = torch.where(
            sphere[:, None, None], torch.eye(3, device=R.device, dtype=R.dtype).expand(B, 3, 3), R
        )
    target = (target * on).transpose(1, 2).reshape(B, 3, H, W)
    return target, R


def symmetric_rotation_error(R: np.ndarray, R_gt: np.ndarray, symmetry: Symmetry) -> float | None:
    """Degrees between ``R`` and the nearest pose rotation equivalent to ``R_gt`` (``R_gt S``, S in the group);
    None for a sphere, whose every rotation is right."""
    if symmetry.sphere:
        return None
    cos = (np.einsum("ij,gjk,ik->g", np.asarray(R_gt), symmetry.rotations, np.asarray(R)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos.max(), -1.0, 1.0))))
