"""Factored offsets / latent space against the dense reference (materialised offsets, sklearn PCA)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hoi_data import low_rank_anchors

from hoi.dense_reference import fit_dense_pca
from hoi.latent import LatentSpace, LatentSpaceFormatError, fit_offset_pca
from hoi.offsets import (
    difference_adjoint,
    gram_apply,
    gram_power,
    materialise_offsets,
    offset_loss,
    offset_loss_dense,
    stack_anchors,
)

M, N_OBJ, K = 44, 8, 8


def dense_operator(m: int, n: int) -> torch.Tensor:
    """The explicit difference operator D (3mn, 3(m+n)), built entry by entry."""
    D = torch.zeros(m, n, 3, m + n, 3, dtype=torch.float64)
    for i in range(m):
        for j in range(n):
            for c in range(3):
                D[i, j, c, m + j, c] = 1.0
                D[i, j, c, i, c] = -1.0
    return D.reshape(3 * m * n, 3 * (m + n))


@pytest.fixture(scope="module")
def data():
    return low_rank_anchors(400, M, N_OBJ, rank=12, seed=1)


def test_gram_closed_form_matches_explicit_operator():
    m, n = 5, 3
    D = dense_operator(m, n)
    G = D.T @ D
    y = torch.randn(4, m + n, 3, dtype=torch.float64)
    flat = y.reshape(4, -1)
    torch.testing.assert_close(gram_apply(y, m).reshape(4, -1), flat @ G, rtol=1e-12, atol=1e-12)
    evals, evecs = torch.linalg.eigh(G)
    for p in (1.0, 0.5, -0.5):
        lam = torch.where(evals > 1e-9, evals.clamp_min(1e-9) ** p, torch.zeros_like(evals))
        Gp = evecs @ torch.diag(lam) @ evecs.T
        torch.testing.assert_close(gram_power(y, m, p).reshape(4, -1), flat @ Gp, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(materialise_offsets(y, m).reshape(4, -1), flat @ D.T)
    v = torch.randn(4, m, n, 3, dtype=torch.float64)
    torch.testing.assert_close(difference_adjoint(v).reshape(4, -1), v.reshape(4, -1) @ D)


def test_pca_components_and_eigenvalues_match_sklearn(data):
    h, o = data
    ours = fit_offset_pca(h, o, K)
    dense = fit_dense_pca(h, o, K, svd_solver="full")
    np.testing.assert_allclose(ours.explained_variance.numpy(), dense.explained_variance, rtol=1e-5)
    comps = materialise_offsets(ours.components, M).reshape(K, -1).numpy()
    # Orthonormal in offset space, and each one parallel to sklearn's (distinct eigenvalues here).
    np.testing.assert_allclose(comps @ comps.T, np.eye(K), atol=1e-8)
    gaps = np.diff(dense.explained_variance) / dense.explained_variance[1:]
    assert np.all(np.abs(gaps) > 0.05), "test data must have distinct eigenvalues"
    cosines = np.abs(np.sum(comps * dense.components, axis=1))
    assert cosines.min() > 0.9999, cosines
    # Principal angles of the whole subspace as well.
    sv = np.linalg.svd(comps @ dense.components.T, compute_uv=False)
    assert sv.min() > 0.9999
    np.testing.assert_allclose(materialise_offsets(ours.mean, M).reshape(-1).numpy(), dense.mean, atol=1e-10)


def test_pca_full_eigh_path_matches_sklearn():
    # k ≥ p / 2 takes the explicit whitened scatter and a full eigh instead of ARPACK.
    m, n, k = 6, 4, 18
    h, o = low_rank_anchors(300, m, n, rank=20, seed=4)
    ours = fit_offset_pca(h, o, k)
    dense = fit_dense_pca(h, o, k, svd_solver="full")
    np.testing.assert_allclose(ours.explained_variance.numpy(), dense.explained_variance, rtol=1e-8)
    comps = materialise_offsets(ours.components, m).reshape(k, -1).numpy()
    np.testing.assert_allclose(comps @ comps.T, np.eye(k), atol=1e-10)
    np.testing.assert_allclose(comps.T @ comps, dense.components.T @ dense.components, atol=1e-8)


def test_pca_same_fit_from_float32_and_any_chunk(data):
    h, o = data
    ref = fit_offset_pca(h.float().double(), o.float().double(), K)
    for fit in (fit_offset_pca(h.float(), o.float(), K), fit_offset_pca(h.float(), o.float(), K, chunk=7)):
        torch.testing.assert_close(fit.explained_variance, ref.explained_variance, rtol=1e-12, atol=0)
        torch.testing.assert_close(fit.components, ref.components, rtol=0, atol=1e-10)
        torch.testing.assert_close(fit.mean, ref.mean, rtol=0, atol=1e-12)


def _space(h, o, k=K) -> LatentSpace:
    pca = fit_offset_pca(h, o, k)
    return LatentSpace(
        object_names=("box",),
        body_anchor_indices=torch.arange(M),
        object_anchor_indices=torch.arange(N_OBJ)[None],
        object_anchors=o[:1].clone(),
        mean=pca.mean[None],
        components=pca.components[None],
        explained_variance=pca.explained_variance[None],
        body_model="anny",
        meta={"k": k},
    )


def _aligned_dense(space, dense):
    """Flip the dense components' signs onto ours (PCA signs are arbitrary)."""
    comps = materialise_offsets(space.components[0], M).reshape(K, -1).numpy()
    signs = np.sign(np.sum(comps * dense.components, axis=1))
    return type(dense)(dense.mean, dense.components * signs[:, None], dense.explained_variance)


def test_encode_decode_loss_agree_with_dense(data):
    h, o = data
    space = _space(h, o)
    dense = _aligned_dense(space, fit_dense_pca(h, o, K))
    labels = torch.zeros(16, dtype=torch.long)
    hb, ob = h[:16], o[:16]
    offsets = materialise_offsets(stack_anchors(hb, ob), M)
    g_ours = space.encode(hb, ob, labels)
    g_dense = dense.encode(offsets)
    torch.testing.assert_close(g_ours, g_dense, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(space.encode_offsets(offsets, labels), g_dense, rtol=1e-5, atol=1e-7)
    decoded = space.decode_offsets(g_ours, labels)
    torch.testing.assert_close(decoded, dense.decode(g_ours, M, N_OBJ), rtol=1e-5, atol=1e-7)
    # Loss between the true anchors and the decode, factored vs dense.
    y = stack_anchors(hb, ob)
    y_hat = space.decode(g_ours, labels)
    torch.testing.assert_close(offset_loss(y, y_hat, M), offset_loss_dense(y, y_hat, M), rtol=1e-5, atol=1e-9)


def test_offset_loss_gradients_agree_with_dense():
    g = torch.Generator().manual_seed(3)
    y = torch.randn(4, M + N_OBJ, 3, dtype=torch.float64, generator=g, requires_grad=True)
    y_hat = torch.randn(4, M + N_OBJ, 3, dtype=torch.float64, generator=g, requires_grad=True)
    ga = torch.autograd.grad(offset_loss(y, y_hat, M).sum(), (y, y_hat))
    gb = torch.autograd.grad(offset_loss_dense(y, y_hat, M).sum(), (y, y_hat))
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-9)
    assert torch.autograd.gradcheck(
        lambda a, b: offset_loss(a, b, 6),
        (y[:, :10].detach().requires_grad_(), y_hat[:, :10].detach().requires_grad_()),
    )


def test_encode_gradients_agree_with_dense(data):
    h, o = data
    space = _space(h, o)
    dense = _aligned_dense(space, fit_dense_pca(h, o, K))
    hb = h[:3].clone().requires_grad_()
    ob = o[:3].clone().requires_grad_()
    labels = torch.zeros(3, dtype=torch.long)
    w = torch.randn(3, K, dtype=torch.float64)
    ga = torch.autograd.grad((space.encode(hb, ob, labels) * w).sum(), (hb, ob))
    gb = torch.autograd.grad(
        (dense.encode(materialise_offsets(stack_anchors(hb, ob), M)) * w).sum(), (hb, ob)
    )
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-9)


def test_round_trip_save_load_and_corrupt_files(tmp_path, data):
    h, o = data
    space = _space(h, o)
    path = tmp_path / "latent.safetensors"
    space.save(path)
    back = LatentSpace.load(path)
    assert back.object_names == ("box",) and back.meta == {"k": K} and back.body_model == "anny"
    torch.testing.assert_close(back.components, space.components)
    labels = torch.zeros(2, dtype=torch.long)
    torch.testing.assert_close(back.encode(h[:2], o[:2], labels), space.encode(h[:2], o[:2], labels))
    # Truncated file.
    bad = tmp_path / "truncated.safetensors"
    bad.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(LatentSpaceFormatError, match="truncated.safetensors"):
        LatentSpace.load(bad)
    # Garbage and a missing file.
    (tmp_path / "garbage.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(LatentSpaceFormatError, match="garbage"):
        LatentSpace.load(tmp_path / "garbage.safetensors")
    with pytest.raises(LatentSpaceFormatError, match="no such"):
        LatentSpace.load(tmp_path / "absent.safetensors")
    with pytest.raises(KeyError, match="unknown object 'chair'"):
        space.label("chair")


def test_fit_rejects_bad_input(data):
    h, o = data
    bad = h.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        fit_offset_pca(bad, o, K)
    bad_o = o.clone()
    bad_o[-1, -1, 2] = float("inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        fit_offset_pca(h, bad_o, K)
    with pytest.raises(ValueError, match="expected h"):
        fit_offset_pca(h[..., :2], o, K)
    with pytest.raises(ValueError, match="k="):
        fit_offset_pca(h, o, 10_000)
