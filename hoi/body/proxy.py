"""A decimated stand-in for a body mesh whose vertices follow the full mesh: each proxy vertex is a fixed
barycentric combination of three full-mesh vertices, found once on the rest mesh.

What it is for: the differentiable silhouette (``render.silhouette``) rebuilds its acceleration structure
for every image and step, in time linear in the triangles, and at the 128² crops of the post-optimisation
a body of 27k triangles draws the same outline as one of 5k (the silhouettes differ by well under a pixel,
tests/test_body_proxy.py). Because the proxy vertices are linear in the full ones, gradients go back to
the body through :meth:`MeshProxy.apply` like any other tensor operation.

The decimation is quadric edge collapse (``fast_simplification``, the library trimesh's own
``simplify_quadric_decimation`` calls) at its least aggressive setting, which keeps anny's closed body
closed down to ~80 % fewer faces; the transfer is the closest point of the rest mesh, as in mesh
registration. Both are deterministic for given inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["MeshProxy", "body_proxy", "decimate"]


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

    def apply(self, vertices: Tensor) -> Tensor:
        """(B, V, 3) full-mesh vertices (any frame) → (B, V', 3) proxy vertices, differentiable."""
        idx = torch.as_tensor(self.vertex_ids, device=vertices.device)
        w = torch.as_tensor(self.weights, dtype=vertices.dtype, device=vertices.device)
        picked = vertices[:, idx.reshape(-1)].reshape(vertices.shape[0], *idx.shape, 3)  # (B, V', 3, 3)
        return torch.einsum("bvkc,vk->bvc", picked, w)


def decimate(vertices: np.ndarray, faces: np.ndarray, reduction: float) -> MeshProxy:
    """The proxy of a mesh: ``vertices`` (V, 3) its rest pose, ``faces`` (F, 3); ``reduction`` in [0, 1)
    the fraction of faces to remove (0 = the mesh itself, identity weights)."""
    import fast_simplification
    import trimesh

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if not 0.0 <= reduction < 1.0:
        raise ValueError(f"decimate: reduction must be in [0, 1), got {reduction}")
    if reduction == 0.0:
        ids = np.repeat(np.arange(len(vertices))[:, None], 3, axis=1)
        weights = np.tile([1.0, 0.0, 0.0], (len(vertices), 1))
        return MeshProxy(faces.copy(), ids, weights)
    points, new_faces = fast_simplification.simplify(
        vertices.astype(np.float32), faces.astype(np.int32), target_reduction=reduction, agg=2
    )
    points = np.asarray(points, dtype=np.float64)
    full = trimesh.Trimesh(vertices, faces, process=False)
    closest, _, triangle = trimesh.proximity.closest_point(full, points)
    corners = faces[triangle]  # (V', 3)
    bary = trimesh.triangles.points_to_barycentric(vertices[corners], closest)
    bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return MeshProxy(np.asarray(new_faces, dtype=np.int64), corners.astype(np.int64), bary)


def body_proxy(body, reduction: float) -> MeshProxy:
    """The proxy of a :class:`hoi.body.base.BodyModel`'s mesh, decimated at its default shape and rest pose
    (the weights then hold for any shape and pose: they tie each proxy vertex to one small triangle)."""
    with torch.no_grad():
        pose = torch.eye(3, dtype=body.dtype, device=body.device).expand(1, 22, 3, 3)
        rest = body(pose, body.default_shape(1), None).vertices[0]
    return decimate(rest.double().cpu().numpy(), body.faces.cpu().numpy(), reduction)
