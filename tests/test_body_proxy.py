"""The decimated body proxy of the silhouette term (hoi.body.proxy) against the full mesh it stands for:
surface distance on a posed, shaped body (dense point samples), outline agreement under an independent
supersampled rasteriser, and the silhouette gradient that reaches the body."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import trimesh

from hoi.body import build_body_model
from hoi.body.proxy import body_proxy, decimate
from hoi.rotations import axis_angle_to_matrix
from render.silhouette import SilhouetteConfig, SilhouetteRenderer
from train.eval.postopt import PostOptConfig

RES = 128
K = np.array([[190.0, 0.0, 63.5], [0.0, 190.0, 63.5], [0.0, 0.0, 1.0]])  # the body fills ~3/4 of the crop


@pytest.fixture(scope="module")
def body():
    return build_body_model("anny")


@pytest.fixture(scope="module")
def proxy(body):
    return body_proxy(body, PostOptConfig().silhouette_body_reduction)  # the post-optimisation's


@pytest.fixture(scope="module")
def posed(body) -> np.ndarray:
    """(V, 3) camera-frame vertices of a seeded random pose and shape, 3 m in front of the camera."""
    rng = np.random.default_rng(5)
    rotvec = 0.25 * rng.normal(size=(22, 3))
    rotvec[0] = [np.pi, 0.3, 0.0]  # upside down in canonical axes = upright for the OpenCV camera
    rotvec[16:18] += [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]  # arms out: a contour with gaps and thin parts
    shape = torch.as_tensor(rng.uniform(0.3, 0.7, size=(1, body.shape_dim)), dtype=body.dtype)
    with torch.no_grad():
        out = body(
            axis_angle_to_matrix(torch.tensor(rotvec[None])).to(body.dtype),
            shape,
            torch.tensor([[0.0, 0.1, 3.0]], dtype=body.dtype),
        )
    return out.vertices[0].double().numpy()


def _coverage(verts: np.ndarray, faces: np.ndarray, ss: int = 8) -> np.ndarray:
    """(RES, RES) covered fraction per pixel: every projected triangle filled at ss× supersampling."""
    uv = verts[:, :2] / verts[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    fine = np.zeros((RES * ss, RES * ss), np.uint8)
    pts = np.round(((uv + 0.5) * ss - 0.5) * 16).astype(np.int32)
    for f in faces:
        cv2.fillConvexPoly(fine, pts[f], 1, lineType=cv2.LINE_8, shift=4)
    return fine.reshape(RES, ss, RES, ss).mean(axis=(1, 3))


def test_the_proxy_is_a_closed_mesh_with_far_fewer_faces(body, proxy, posed):
    target = (1 - PostOptConfig().silhouette_body_reduction) * len(body.faces)
    assert 0.9 * target < len(proxy.faces) <= 1.02 * target  # the reduction asked for, not a stall
    np.testing.assert_allclose(proxy.weights.sum(axis=1), 1.0, atol=1e-9)
    assert (proxy.weights >= 0).all()
    mesh = trimesh.Trimesh(proxy.apply(torch.tensor(posed[None]))[0].numpy(), proxy.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent  # so the renderer drops back faces
    assert mesh.volume > 0  # outward, as the full mesh


def test_proxy_surface_stays_within_millimetres_of_the_posed_body(body, proxy, posed):
    full = trimesh.Trimesh(posed, body.faces.numpy(), process=False)
    small = trimesh.Trimesh(proxy.apply(torch.tensor(posed[None]))[0].numpy(), proxy.faces, process=False)
    # Both directions, on dense area samples (a Hausdorff estimate), for a shape and pose not decimated.
    for a, b in ((full, small), (small, full)):
        points = a.sample(20_000, seed=1)
        _, dist, _ = trimesh.proximity.closest_point(b, points)
        assert np.percentile(dist, 99) < 0.004 and dist.mean() < 0.0015, (dist.mean(), dist.max())


def test_proxy_outline_agrees_with_the_full_mesh_to_a_fraction_of_a_pixel(body, proxy, posed):
    full = _coverage(posed, body.faces.numpy())
    small = _coverage(proxy.apply(torch.tensor(posed[None]))[0].numpy(), proxy.faces)
    edge = cv2.Canny((full > 0.5).astype(np.uint8) * 255, 50, 150) > 0
    # Mean outline displacement = the differing area over the outline length, in pixels.
    displacement = np.abs(full - small).sum() / edge.sum()
    assert full.sum() > 1500 and displacement < 0.1, (full.sum(), displacement)


def test_silhouette_gradient_through_the_proxy_matches_the_full_mesh(body, proxy, posed):
    cfg = SilhouetteConfig(width=RES, height=RES, spp=16, spp_grad=16, integrator="prb_projective")
    box = trimesh.creation.box((0.3, 0.3, 0.3))
    obj = torch.tensor(np.asarray(box.vertices)[None] + [0.5, 0.2, 2.8], dtype=torch.float32)
    Kt = torch.tensor(K, dtype=torch.float32)
    # The target: the full body 3 cm to the side; the loss pulls the body back along x (and a little else).
    shift = torch.tensor([0.03, 0.0, 0.0])
    full_r = SilhouetteRenderer(body.faces.numpy(), box.faces, cfg)
    with torch.no_grad():
        target = full_r(
            torch.tensor(posed[None], dtype=torch.float32) + shift, obj, Kt, torch.eye(3), torch.zeros(3)
        )

    def grad(renderer, to_mesh) -> torch.Tensor:
        t = torch.zeros(3, requires_grad=True)
        total = torch.zeros(3)
        for seed in range(4):
            verts = to_mesh(torch.tensor(posed[None], dtype=torch.float32) + t)
            loss, _ = renderer.mse(verts, obj, Kt, torch.eye(3), torch.zeros(3), target, seed=seed)
            (g,) = torch.autograd.grad(loss.sum(), t)
            total += g
        return total

    g_full = grad(full_r, lambda v: v)
    g_proxy = grad(SilhouetteRenderer(proxy.faces, box.faces, cfg), proxy.apply)
    cosine = float(torch.dot(g_full, g_proxy) / (g_full.norm() * g_proxy.norm()))
    assert g_full[0] < 0 and cosine > 0.98, (g_full, g_proxy)
    assert abs(float(g_proxy.norm() / g_full.norm()) - 1) < 0.1


def test_proxy_from_its_support_equals_the_proxy_from_the_whole_mesh(proxy, posed):
    """The support holds every vertex the proxy reads: the rest of the mesh set to NaN changes nothing, and
    the proxy of the support alone is the proxy of the whole mesh, bit for bit."""
    v = torch.tensor(posed[None])
    support = proxy.support
    assert len(support) < len(posed) // 2  # the silhouette steps skin less than half the mesh
    poisoned = torch.full_like(v, float("nan"))
    poisoned[:, support] = v[:, support]
    whole = proxy.apply(v)
    torch.testing.assert_close(proxy.apply(poisoned), whole, rtol=0, atol=0)
    torch.testing.assert_close(proxy.apply(v[:, support], support=True), whole, rtol=0, atol=0)


def test_an_unreachable_reduction_warns_and_keeps_the_mesh_closed(body, caplog):
    with caplog.at_level("WARNING", logger="hoi.body.proxy"):
        small = body_proxy(body, 0.99)
    assert "the closest that stays closed" in caplog.text
    rest = small.apply(torch.tensor(np.zeros((1, body.num_vertices, 3))))  # topology only
    assert trimesh.Trimesh(rest[0].numpy(), small.faces, process=False).is_watertight


def test_reduction_zero_is_the_mesh_itself_and_bad_reductions_are_refused(body):
    v = np.random.default_rng(0).normal(size=(body.num_vertices, 3))
    same = decimate(v, body.faces.numpy(), 0.0)
    np.testing.assert_array_equal(same.faces, body.faces.numpy())
    np.testing.assert_allclose(same.apply(torch.tensor(v[None]))[0].numpy(), v)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="reduction must be in"):
            decimate(v, body.faces.numpy(), bad)
