"""Anchor sampling (docs/method.md §2): body anchors per part, object anchors evenly over the surface.

* Body: for each of the 22 parts in SMPL joint order, ``per_part`` vertices of that part drawn **with
  replacement** (duplicates possible, as in the official code), flattened part-major.
* Object: ``count`` anchors. ``surface_even`` follows [rel]: trimesh's Poisson-disk
  ``sample_surface_even`` (radius 2 cm for BEHAVE, 1 cm for InterCap), redrawn until ``count`` points
  come back, and the anchor is the **first vertex of each sampled face**. ``random_vertex`` follows the
  [exp] anchor ablation: vertices drawn uniformly.

The supplement's ablation (88/4, 176/8, 352/16, 704/32 body/object anchors) is ``per_part`` 4…32 with
``object_count`` 4…32 and ``object_method='random_vertex'``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import trimesh

from hoi.config import NonNegativeFloat, PositiveInt, Seed
from hoi.objects import ObjectTemplate

__all__ = ["AnchorConfig", "sample_body_anchors", "sample_object_anchors"]


@dataclass(frozen=True)
class AnchorConfig:
    """Anchor counts and method. Defaults: the main model, 704 × 64 (config follows [rel])."""

    body_per_part: PositiveInt = 32
    num_parts: PositiveInt = 22
    object_count: PositiveInt = 64
    object_method: Literal["surface_even", "random_vertex"] = "surface_even"
    object_radius: NonNegativeFloat = 0.02  # metres; [rel] uses 0.02 for BEHAVE, 0.01 for InterCap
    seed: Seed = 7

    @property
    def body_count(self) -> int:
        return self.body_per_part * self.num_parts


def sample_body_anchors(
    parts: np.ndarray, per_part: int, rng: np.random.Generator, num_parts: int = 22
) -> np.ndarray:
    """parts (V,) int part label per vertex → (num_parts·per_part,) int64 vertex indices, part-major."""
    parts = np.asarray(parts)
    if parts.ndim != 1:
        raise ValueError(f"parts must be (V,), got {parts.shape}")
    if per_part < 1:
        raise ValueError(f"per_part must be ≥ 1, got {per_part}")
    out = []
    for part in range(num_parts):
        members = np.flatnonzero(parts == part)
        if members.size == 0:
            raise ValueError(f"body part {part} has no vertices; cannot place anchors on it")
        out.append(members[rng.integers(0, members.size, size=per_part)])
    return np.concatenate(out).astype(np.int64)


def sample_object_anchors(
    template: ObjectTemplate,
    count: int,
    rng: np.random.Generator,
    *,
    method: Literal["surface_even", "random_vertex"] = "surface_even",
    radius: float = 0.02,
    max_tries: int = 50,
) -> np.ndarray:
    """(count,) int64 vertex indices into ``template.vertices``."""
    if count < 1:
        raise ValueError(f"count must be ≥ 1, got {count}")
    if method == "random_vertex":
        return rng.integers(0, len(template.vertices), size=count).astype(np.int64)
    if method != "surface_even":
        raise ValueError(f"unknown object anchor method {method!r}; use 'surface_even' or 'random_vertex'")
    mesh = template.mesh
    r = radius
    for _ in range(max_tries):
        _, face_idx = trimesh.sample.sample_surface_even(mesh, count, radius=r, seed=rng)
        if len(face_idx) >= count:
            return template.faces[face_idx[:count], 0].astype(np.int64)
        r *= 0.8  # the Poisson-disk radius does not fit this many points on a small object: shrink it
    raise ValueError(f"object {template.name!r}: could not sample {count} surface-even anchors")
