"""Kabsch / Procrustes / object pose from offsets / rotations, against known transforms."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch
from hoi_data import low_rank_anchors

from hoi.latent import fit_offset_pca
from hoi.object_pose import object_pose_from_anchors, object_pose_from_offsets
from hoi.offsets import gram_apply, materialise_offsets, stack_anchors
from hoi.procrustes import apply_rigid, apply_similarity, kabsch, similarity_procrustes
from hoi.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_rot6d,
    random_rotation,
    rot6d_to_matrix,
)

G = torch.Generator().manual_seed(0)


def test_kabsch_round_trip_batched_weighted():
    R = random_rotation(8, generator=G)
    t = torch.randn(8, 3, generator=G, dtype=torch.float64)
    q = torch.randn(8, 50, 3, generator=G, dtype=torch.float64)
    p = apply_rigid(q, R, t)
    w = torch.rand(8, 50, generator=G, dtype=torch.float64)
    for weights in (None, w):
        R_est, t_est = kabsch(q, p, weights)
        torch.testing.assert_close(R_est, R, atol=1e-6, rtol=0)
        torch.testing.assert_close(t_est, t, atol=1e-6, rtol=0)
    # Weights that are zero on corrupted points ignore them.
    p_bad = p.clone()
    p_bad[:, :10] += 5.0
    w0 = torch.ones(8, 50, dtype=torch.float64)
    w0[:, :10] = 0
    torch.testing.assert_close(kabsch(q, p_bad, w0)[0], R, atol=1e-6, rtol=0)


def test_kabsch_reflection_fix_and_float32():
    q = torch.randn(1, 30, 3, generator=G, dtype=torch.float64)
    mirrored = q * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    R, _ = kabsch(q, mirrored)
    assert torch.det(R).item() == pytest.approx(1.0, abs=1e-9)
    R32, _ = kabsch(q.float(), mirrored.float())
    assert R32.dtype == torch.float32


def test_kabsch_gradient_matches_finite_difference():
    q = torch.randn(1, 12, 3, generator=G, dtype=torch.float64)
    R = random_rotation(1, generator=G)
    p = apply_rigid(q, R, torch.zeros(1, 3, dtype=torch.float64)) + 0.01 * torch.randn(
        1, 12, 3, generator=G, dtype=torch.float64
    )
    p.requires_grad_()
    assert torch.autograd.gradcheck(lambda x: kabsch(q, x)[0].sum() + kabsch(q, x)[1].sum(), (p,))


def test_similarity_recovers_known_transform():
    R = random_rotation(4, generator=G)
    s = torch.tensor([0.5, 1.0, 1.7, 3.0], dtype=torch.float64)
    t = torch.randn(4, 3, generator=G, dtype=torch.float64)
    q = torch.randn(4, 100, 3, generator=G, dtype=torch.float64)
    p = apply_similarity(q, s, R, t)
    s_e, R_e, t_e = similarity_procrustes(q, p)
    torch.testing.assert_close(s_e, s, atol=1e-9, rtol=0)
    torch.testing.assert_close(R_e, R, atol=1e-9, rtol=0)
    torch.testing.assert_close(t_e, t, atol=1e-9, rtol=0)


def test_procrustes_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        kabsch(torch.zeros(2, 5, 3), torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match="weights"):
        kabsch(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3), torch.ones(2, 4))


def test_object_pose_from_offsets_round_trip():
    """GT offsets → (R_rel, t_rel) to 1e-6, factored (n pairs) equals dense (m·n pairs)."""
    B, m, n = 5, 40, 16
    h = torch.randn(B, m, 3, generator=G, dtype=torch.float64) * 0.4
    q = torch.randn(B, n, 3, generator=G, dtype=torch.float64) * 0.2
    R = random_rotation(B, generator=G)
    t = torch.randn(B, 3, generator=G, dtype=torch.float64)
    o = apply_rigid(q, R, t)
    y = stack_anchors(h, o)
    R_d, t_d = object_pose_from_offsets(h, materialise_offsets(y, m), q)
    R_f, t_f = object_pose_from_anchors(h, y + 0.3, q)  # a common translation of ŷ changes no offset
    for R_e, t_e in ((R_d, t_d), (R_f, t_f)):
        torch.testing.assert_close(R_e, R, atol=1e-6, rtol=0)
        torch.testing.assert_close(t_e, t, atol=1e-6, rtol=0)


def test_object_pose_after_pca_round_trip_factored_equals_dense():
    h, o = low_rank_anchors(200, 30, 10, rank=8, seed=4)
    pca = fit_offset_pca(h, o, 8)
    y = stack_anchors(h[:4], o[:4])
    gamma = torch.einsum("kac,bac->bk", pca.components, gram_apply(y - pca.mean, 30))
    y_hat = pca.mean + torch.einsum("bk,kac->bac", gamma, pca.components)
    q = o[:4] - o[:4].mean(dim=1, keepdim=True)
    R_f, t_f = object_pose_from_anchors(h[:4], y_hat, q)
    R_d, t_d = object_pose_from_offsets(h[:4], materialise_offsets(y_hat, 30), q)
    torch.testing.assert_close(R_f, R_d, atol=1e-9, rtol=0)
    torch.testing.assert_close(t_f, t_d, atol=1e-9, rtol=0)


def test_rot6d_rows_convention_and_round_trips():
    R = random_rotation(10, generator=G)
    six = matrix_to_rot6d(R)
    torch.testing.assert_close(six[:, :3], R[:, 0, :])  # the first ROW
    torch.testing.assert_close(rot6d_to_matrix(six), R, atol=1e-12, rtol=0)
    # Gram-Schmidt on rows: scaling/skewing the second row keeps the first row's direction.
    noisy = six.clone()
    noisy[:, :3] *= 2.0
    noisy[:, 3:] += 0.1 * noisy[:, :3]
    R2 = rot6d_to_matrix(noisy)
    torch.testing.assert_close(R2, R, atol=1e-12, rtol=0)
    aa = matrix_to_axis_angle(R)
    torch.testing.assert_close(axis_angle_to_matrix(aa), R, atol=1e-10, rtol=0)
    x = torch.tensor([[0.0, 0.0, np.pi / 2]], dtype=torch.float64)  # 90° about z: x → y
    torch.testing.assert_close(
        axis_angle_to_matrix(x)[0] @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
        torch.tensor([0.0, 1.0, 0], dtype=torch.float64),
        atol=1e-12,
        rtol=0,
    )
    assert roma.is_rotation_matrix(rot6d_to_matrix(torch.randn(5, 6, dtype=torch.float64)), epsilon=1e-9)
    with pytest.raises(ValueError, match="rot6d"):
        rot6d_to_matrix(torch.zeros(3, 5))
