"""A decimated stand-in for a body mesh whose vertices follow the full mesh: each proxy vertex is a fixed
barycentric combination of three full-mesh vertices, found once on the rest mesh.

What it is for: the differentiable silhouette (``render.silhouette``) rebuilds its acceleration structure
for every image and step, in time linear in the triangles, and at the 128² crops of the post-optimisation
a body of 27k triangles draws the same outline as one of 4k (the silhouettes differ by well under a pixel,
tests/test_body_proxy.py). Because the proxy vertices are linear in the full ones, gradients go back to
the body through :meth:`MeshProxy.apply` like any other tensor operation.

The decimation is quadric edge collapse (``fast_simplification``, the library trimesh's own
``simplify_quadric_decimation`` calls) at the least aggressive setting that reaches the requested
reduction and keeps a closed body closed (for anny's 85 %: ``agg=3``); the transfer is
the closest point of the rest mesh, as in mesh registration. Both are deterministic for given inputs.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from torch import Tensor

__all__ = ["MeshProxy", "body_proxy", "decimate"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MeshProxy:
    """``faces`` (F', 3) int64 into the proxy's V' vertices; proxy vertex i =
    ``Σ_k weights[i, k] · v[vertex_ids[i, k]]`` of the full mesh's vertices v (V, 3)."""

    faces: np.ndarray
    vertex_ids: np.ndarray  # (V', 3) int64
    weights: np.ndarray  # (V', 3) float64, rows ≥ 0 summing to 1

    @property
    def num_vertices(self) -> int:
        return int(self.vertex_ids.shape[0])

    @functools.cached_property
    def support(self) -> np.ndarray:
        """(S,) int64, sorted: the full-mesh vertices the proxy reads (S ≤ 3 V'), so a caller can skin
        only these and pass them to :meth:`apply` with ``support=True``."""
        return np.unique(self.vertex_ids)

    @functools.cached_property
    def _support_ids(self) -> np.ndarray:
        return np.searchsorted(self.support, self.vertex_ids)

    def apply(self, vertices: Tensor, *, support: bool = False) -> Tensor:
        """(B, V, 3) full-mesh vertices (any frame) → (B, V', 3) proxy vertices, differentiable. With
        ``support``, ``vertices`` is (B, S, 3): the full mesh's vertices at :attr:`support` only."""
        ids = self._support_ids if support else self.vertex_ids
        idx = torch.as_tensor(ids, device=vertices.device)
        w = torch.as_tensor(self.weights, dtype=vertices.dtype, device=vertices.device)
        picked = vertices[:, idx.reshape(-1)].reshape(vertices.shape[0], *idx.shape, 3)  # (B, V', 3, 3)
        return torch.einsum("bvkc,vk->bvc", picked, w)


def _quadric_collapse(mesh, reduction: float) -> tuple[np.ndarray, np.ndarray]:
    """Decimated (V', 3) points and (F', 3) faces of a ``trimesh.Trimesh`` at the least aggressive setting of
    ``fast_simplification`` that removes ``reduction`` of the faces (to 2 %) and keeps a closed mesh closed.

    The lowest setting stalls: at ``agg=2`` (what earlier versions used) anny's 27,420 faces stop at
    7,618 for any reduction ≥ 0.72. When no setting reaches the target closed, the closed result with the
    fewest faces is returned, with a warning.
    """
    import fast_simplification  # lazy: the quadric decimation is needed only when the body proxy is built

    vertices, faces, closed = mesh.vertices, mesh.faces, mesh.is_watertight
    target = (1.0 - reduction) * len(faces)
    reached = lambda f: len(f) <= 1.02 * target  # noqa: E731 (within 2 % of the requested count)
    best = None
    for agg in range(2, 11):
        points, new_faces = fast_simplification.simplify(
            vertices.astype(np.float32), faces.astype(np.int32), target_reduction=reduction, agg=agg
        )
        if closed and not trimesh.Trimesh(points, new_faces, process=False).is_watertight:
            continue
        if best is None or len(new_faces) < len(best[1]):
            best = (points, new_faces)
        if reached(new_faces):
            break
    if best is None:
        raise ValueError(f"decimate: no setting keeps the closed mesh closed at reduction {reduction}")
    if not reached(best[1]):
        log.warning(
            "decimate: reduction %s asks for %d faces; the closest that stays closed has %d",
            reduction, round(target), len(best[1]),
        )  # fmt: skip
    return np.asarray(best[0], dtype=np.float64), np.asarray(best[1], dtype=np.int64)


def decimate(vertices: np.ndarray, faces: np.ndarray, reduction: float) -> MeshProxy:
    """The proxy of a mesh: ``vertices`` (V, 3) its rest pose, ``faces`` (F, 3); ``reduction`` in [0, 1)
    the fraction of faces to remove (0 = the mesh itself, identity weights)."""

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if not 0.0 <= reduction < 1.0:
        raise ValueError(f"decimate: reduction must be in [0, 1), got {reduction}")
    if reduction == 0.0:
        ids = np.repeat(np.arange(len(vertices))[:, None], 3, axis=1)
        weights = np.tile([1.0, 0.0, 0.0], (len(vertices), 1))
        return MeshProxy(faces.copy(), ids, weights)
    full = trimesh.Trimesh(vertices, faces, process=False)
    points, new_faces = _quadric_collapse(full, reduction)
    closest, _, triangle = trimesh.proximity.closest_point(full, points)
    corners = faces[triangle]  # (V', 3)
    bary = trimesh.triangles.points_to_barycentric(vertices[corners], closest)
    bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return MeshProxy(new_faces, corners.astype(np.int64), bary)


def body_proxy(body, reduction: float) -> MeshProxy:
    """The proxy of a :class:`hoi.body.base.BodyModel`'s mesh, decimated at its default shape and rest pose
    (the weights then hold for any shape and pose: they tie each proxy vertex to one small triangle)."""
    with torch.no_grad():
        pose = torch.eye(3, dtype=body.dtype, device=body.device).expand(1, 22, 3, 3)
        rest = body(pose, body.default_shape(1), None).vertices[0]
    return decimate(rest.double().cpu().numpy(), body.faces.cpu().numpy(), reduction)
