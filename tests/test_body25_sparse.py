"""Sparse BODY_25 keypoint weights (hoi.body.body25.sparse_keypoint_weights) against the dense regressor:
a brute-force reference of the truncation, and anny's keypoints over seeded random poses and shapes from the
few vertices kept, skinned alone (the post-optimisation's path), against the full mesh and dense weights."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch

from hoi.body import body25, build_body_model
from hoi.body.base import BodyOutput
from hoi.body.body25 import body25_vertex_ids, sparse_keypoint_weights

TOLERANCE_M = 1e-3  # stated bound: 1 mm (measured ≈ 0.2 mm at the default mass 0.99)


@pytest.fixture(scope="module")
def anny():
    return build_body_model("anny", dtype=torch.float64)


def _brute_force(weights: np.ndarray, mass: float) -> np.ndarray:
    """Row by row: take entries largest first (ties by vertex id) until their sum reaches mass × total."""
    out = np.zeros_like(weights)
    for k, row in enumerate(weights):
        total, acc = row.sum(), 0.0
        for v in sorted(range(len(row)), key=lambda i: (-row[i], i)):
            if acc >= mass * total:
                break
            out[k, v] = row[v]
            acc += row[v]
        out[k] *= total / out[k].sum()
    return out


def test_truncation_matches_brute_force():
    rng = np.random.default_rng(0)
    weights = rng.exponential(size=(5, 40)) ** 3 * (rng.random((5, 40)) < 0.7)
    weights[2] = 0.0
    weights[2, 7] = 1.0  # a one-vertex row (smplx's picks) stays as it is
    for mass in (0.5, 0.9, 0.99, 1.0):
        got = sparse_keypoint_weights(torch.from_numpy(weights), mass).numpy()
        np.testing.assert_allclose(got, _brute_force(weights, mass), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got.sum(1), weights.sum(1), rtol=1e-12)
    np.testing.assert_array_equal(
        sparse_keypoint_weights(torch.from_numpy(weights), 1.0).numpy() != 0, weights != 0
    )
    assert (sparse_keypoint_weights(torch.from_numpy(weights), 0.5).numpy() != 0).sum() < (
        weights != 0
    ).sum() / 3


def test_truncation_rejects_bad_input():
    good = torch.ones(2, 4)
    for bad, match in (
        (torch.ones(4), r"\(K, V\)"),
        (torch.tensor([[1.0, -0.1]]), "≥ 0"),
        (torch.tensor([[1.0, float("nan")]]), "finite"),
        (torch.tensor([[1.0, 0.0], [0.0, 0.0]]), r"rows \[1\] sum to 0"),
    ):
        with pytest.raises(ValueError, match=match):
            sparse_keypoint_weights(bad)
    for mass in (0.0, 1.5):
        with pytest.raises(ValueError, match="mass"):
            sparse_keypoint_weights(good, mass)


def _keypoints_on_subset(anny, pose, shape, weights) -> torch.Tensor:
    """BODY_25 from only the vertices ``weights`` reads, skinned alone (as train.eval.postopt does)."""
    ids = body25_vertex_ids(anny, keypoint_weights=weights)
    out = anny(pose, shape, vertex_ids=ids)
    return body25(anny, out, vertex_ids=ids, keypoint_weights=weights), ids


def test_anny_sparse_keypoints_match_the_dense_regressor(anny):
    rng = np.random.default_rng(41)
    pose = roma.rotvec_to_rotmat(torch.from_numpy(rng.normal(0.0, 0.5, (16, 22, 3))))
    shape = torch.from_numpy(rng.uniform(0.0, 1.0, (16, 6)))
    with torch.no_grad():
        dense = body25(anny, anny(pose, shape))  # the full mesh and anny's own regressor
        sparse, ids = _keypoints_on_subset(anny, pose, shape, sparse_keypoint_weights(anny.keypoint_weights))
        assert len(ids) <= 400 and len(body25_vertex_ids(anny)) > 5000  # 301 of the dense 5,927
        error = (sparse - dense).norm(dim=-1)
        assert float(error.max()) <= TOLERANCE_M
        # The joint keypoints (neck ... ankles, mid-hip) do not read the vertices: identical.
        vertex_rows = [0, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24]
        assert float(np.delete(error.numpy(), vertex_rows, axis=1).max()) == 0.0
        # The bound is not loose: keeping half of each row's mass misses it.
        crude, _ = _keypoints_on_subset(
            anny, pose, shape, sparse_keypoint_weights(anny.keypoint_weights, 0.5)
        )
        assert float((crude - dense).norm(dim=-1).max()) > 2 * TOLERANCE_M


def test_body25_checks_keypoint_weights(anny):
    out = BodyOutput(vertices=torch.zeros(1, anny.num_vertices, 3, dtype=torch.float64),
                     joints=torch.zeros(1, 22, 3, dtype=torch.float64))  # fmt: skip
    with pytest.raises(ValueError, match=r"keypoint_weights: expected shape \(11, 13718\)"):
        body25(anny, out, keypoint_weights=torch.ones(11, 10))
