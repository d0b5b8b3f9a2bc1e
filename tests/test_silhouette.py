"""The Mitsuba silhouette term against independent truths: rasterised / exact pixel coverage of the
projected meshes, finite differences of an exact coverage loss, and a pose recovered by optimisation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import roma
import torch
import trimesh
from scipy.spatial import ConvexHull

from render.silhouette import SilhouetteConfig, SilhouetteRenderer, fold_camera

W, H = 64, 56
# fx != fy and an off-centre principal point exercise the whole camera fold.
K_NP = np.array([[66.0, 0.0, 33.3], [0.0, 63.0, 25.1], [0.0, 0.0, 1.0]])


def _camera() -> tuple[np.ndarray, np.ndarray]:
    """A camera 2.5 m from the origin, turned a little."""
    R = roma.rotvec_to_rotmat(torch.tensor([0.1, -0.25, 0.05], dtype=torch.float64)).numpy()
    return R, np.array([0.0, 0.0, 2.5])


def _project(verts_world: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    cam = verts_world @ R.T + t
    return cam[:, :2] / cam[:, 2:] * np.diag(K)[:2] + K[:2, 2]


def _raster_coverage(uv: np.ndarray, faces: np.ndarray, h: int, w: int, ss: int = 8) -> np.ndarray:
    """Per-pixel coverage of projected triangles: cv2.fillConvexPoly at ``ss``× supersampling, box-averaged.
    OpenCV pixel (0, 0) is centred at (0, 0), so sub-pixel centres sit at (u + 0.5)·ss − 0.5. One call
    per triangle: fillPoly with many polygons would cancel where they overlap."""
    fine = np.zeros((h * ss, w * ss), np.uint8)
    pts = np.round(((uv + 0.5) * ss - 0.5) * 16).astype(np.int32)  # 4 fractional bits (shift=4)
    for f in faces:
        cv2.fillConvexPoly(fine, pts[f], 1, lineType=cv2.LINE_8, shift=4)
    return fine.reshape(h, ss, w, ss).mean(axis=(1, 3))


# Exact coverage of convex polygons, in float64. cv2.intersectConvexConvex works in float32, which is
# too coarse for finite differences; shapely is not a dependency. Polygons are (N, 2), counter-clockwise.
def _hull(uv: np.ndarray) -> np.ndarray:
    return uv[ConvexHull(uv).vertices]


def _clip(poly: np.ndarray, n: np.ndarray, c: float) -> np.ndarray:
    """The part of a convex polygon with n·p <= c (one Sutherland–Hodgman step)."""
    if len(poly) == 0:
        return poly
    d = poly @ n - c
    out = []
    for k in range(len(poly)):
        p, q, dp, dq = poly[k], poly[(k + 1) % len(poly)], d[k], d[(k + 1) % len(poly)]
        if dp <= 0:
            out.append(p)
        if (dp < 0) != (dq < 0) and dp != dq:
            out.append(p + (q - p) * (dp / (dp - dq)))
    return np.array(out).reshape(-1, 2)


def _intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    for k in range(len(b)):
        edge = b[(k + 1) % len(b)] - b[k]
        n = np.array([edge[1], -edge[0]])  # outward normal of a counter-clockwise polygon
        a = _clip(a, n, n @ b[k])
    return a


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _convex_coverage(poly: np.ndarray, h: int, w: int) -> np.ndarray:
    """(h, w) area of a convex polygon inside each pixel; pixel (i, j) is [j ± 0.5] × [i ± 0.5]."""
    cov = np.zeros((h, w))
    if len(poly) < 3:
        return cov
    lo, hi = np.floor(poly.min(0) + 0.5).astype(int), np.floor(poly.max(0) + 0.5).astype(int)
    ex, ey = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    for i in range(max(lo[1], 0), min(hi[1] + 1, h)):
        row = _clip(_clip(poly, ey, i + 0.5), -ey, 0.5 - i)
        for j in range(max(lo[0], 0), min(hi[0] + 1, w)):
            cov[i, j] = _area(_clip(_clip(row, ex, j + 0.5), -ex, 0.5 - j))
    return cov


def _exact_two_channel(uv_p: np.ndarray, uv_o: np.ndarray, h: int, w: int) -> np.ndarray:
    """(2, h, w) exact visible coverage of two convex meshes, the person in front of the object."""
    hp, ho = _hull(uv_p), _hull(uv_o)
    hidden = _intersect(ho, hp)
    return np.stack([_convex_coverage(hp, h, w), _convex_coverage(ho, h, w) - _convex_coverage(hidden, h, w)])


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float32)


@pytest.fixture(scope="module")
def meshes() -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    person = trimesh.creation.torus(0.35, 0.12, major_sections=32, minor_sections=12)  # non-convex
    person.apply_transform(trimesh.transformations.rotation_matrix(0.6, [1, 0, 0]))
    obj = trimesh.creation.box((0.5, 0.4, 0.45))
    return person, obj


# ----------------------------------------------------------------------------------------- forward
def test_forward_matches_rasterised_coverage(meshes):
    person, obj = meshes
    R, t = _camera()
    vp = person.vertices + np.array([-0.45, 0.1, 0.0])
    vo = obj.vertices @ roma.rotvec_to_rotmat(torch.tensor([0.3, 0.6, 0.0])).numpy().T + [0.55, -0.05, 0.3]
    renderer = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(W, H, spp=64))
    img = renderer(_t(vp)[None], _t(vo)[None], _t(K_NP), _t(R), _t(t))
    assert img.shape == (1, 2, H, W) and img.dtype == torch.float32
    assert float(img.min()) >= 0.0 and float(img.max()) <= 1.0
    for ch, (verts, faces) in enumerate([(vp, person.faces), (vo, obj.faces)]):
        truth = _raster_coverage(_project(verts, K_NP, R, t), faces, H, W)
        got = img[0, ch].numpy()
        soft_iou = np.minimum(got, truth).sum() / np.maximum(got, truth).sum()
        assert truth.sum() > 100, (
            "the mesh must cover a fair part of the image for this test to mean anything"
        )
        assert soft_iou > 0.95, f"channel {ch}: soft IoU {soft_iou:.3f}"
        hard = (got > 0.5) & (truth > 0.5)
        assert hard.sum() / ((got > 0.5) | (truth > 0.5)).sum() > 0.9


def test_person_occludes_object(meshes):
    _, obj = meshes
    person = trimesh.creation.box((0.4, 0.4, 0.4))
    R, t = np.eye(3), np.zeros(3)
    K = np.array([[70.0, 0, W / 2 - 0.5], [0, 70.0, H / 2 - 0.5], [0, 0, 1]])
    vp = person.vertices + np.array([0.1, 0.0, 2.0])  # in front of, and partly over, the object
    vo = obj.vertices + np.array([-0.15, 0.05, 3.0])
    renderer = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(W, H, spp=32))
    both = renderer(_t(vp)[None], _t(vo)[None], _t(K), _t(R), _t(t))[0].numpy()
    far = vp + np.array([0.0, 0.0, 50.0])  # same person far behind: it no longer hides anything
    alone = renderer(_t(far)[None], _t(vo)[None], _t(K), _t(R), _t(t))[0].numpy()
    person_core = cv2.erode(
        (_raster_coverage(_project(vp, K, R, t), person.faces, H, W) > 0.99).astype(np.uint8), np.ones((3, 3))
    )
    hidden = person_core.astype(bool) & (alone[1] > 0.99)
    assert hidden.sum() > 20, "the set-up must put part of the object behind the person"
    assert np.all(both[1][hidden] == 0.0)
    assert np.all(both[0][hidden] == 1.0)
    assert np.all(both.sum(0) <= 1.0 + 1e-6)  # each sample sees one surface
    # Away from the person the object is untouched.
    free = ~cv2.dilate(person_core, np.ones((5, 5))).astype(bool)
    np.testing.assert_allclose(both[1][free], alone[1][free], atol=1e-6)
    # And the visible object agrees with the exact (object minus person) coverage.
    exact = _exact_two_channel(_project(vp, K, R, t), _project(vo, K, R, t), H, W)
    assert np.abs(both - exact).sum() / exact.sum() < 0.05


def test_batch_equals_loop_and_camera_broadcast(meshes):
    person, obj = meshes
    R, t = _camera()
    vp = np.stack([person.vertices + np.array([-0.4, 0, 0]), person.vertices + np.array([-0.3, 0.1, 0.2])])
    vo = np.stack([obj.vertices + np.array([0.5, 0, 0]), obj.vertices + np.array([0.4, -0.1, 0])])
    renderer = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(32, 24, spp=8))
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    batch = renderer(_t(vp), _t(vo), _t(K), _t(R), _t(t))
    Kb, Rb, tb = (np.stack([x, x]) for x in (K, R, t))
    batch_b = renderer(_t(vp), _t(vo), _t(Kb), _t(Rb), _t(tb))
    torch.testing.assert_close(batch, batch_b, rtol=0, atol=0)
    for b in range(2):
        single = renderer(_t(vp[b : b + 1]), _t(vo[b : b + 1]), _t(K), _t(R), _t(t))
        torch.testing.assert_close(batch[b : b + 1], single, rtol=0, atol=0)
    assert not torch.equal(batch[0], batch[1])


def test_inward_wound_closed_mesh_is_turned_outward(meshes):
    _, obj = meshes
    R, t, K = np.eye(3), np.zeros(3), np.array([[40.0, 0, 23.5], [0, 40.0, 19.5], [0, 0, 1]])
    vp, vo = obj.vertices + np.array([-0.4, 0, 3.0]), obj.vertices + np.array([0.4, 0, 3.0])
    out = SilhouetteRenderer(obj.faces, obj.faces, SilhouetteConfig(W, H, spp=16))
    inward = SilhouetteRenderer(obj.faces[:, ::-1], obj.faces, SilhouetteConfig(W, H, spp=16))
    args = (_t(vp)[None], _t(vo)[None], _t(K), _t(R), _t(t))
    torch.testing.assert_close(out(*args), inward(*args), rtol=0, atol=0)


def test_fold_camera_preserves_projection():
    gen = torch.Generator().manual_seed(0)
    pts = torch.randn(2, 50, 3, generator=gen, dtype=torch.float64) * 0.5
    K = torch.tensor(
        [[[500.0, 2.0, 300.0], [0, 480.0, 200.0], [0, 0, 1]], [[90.0, 0, 40.0], [0, 95.0, 31.0], [0, 0, 1]]]
    )
    K = K.double()
    R = roma.rotvec_to_rotmat(torch.randn(2, 3, generator=gen, dtype=torch.float64) * 0.3)
    t = torch.tensor([[0.1, -0.2, 4.0], [0.0, 0.3, 3.0]], dtype=torch.float64)
    Kc = torch.tensor(SilhouetteConfig(64, 48).canonical_K)
    folded = fold_camera(pts, K, R, t, Kc)
    cam = torch.einsum("bij,bvj->bvi", R, pts) + t[:, None]
    uv = torch.einsum("bij,bvj->bvi", K, cam)
    uv_c = folded @ Kc.T
    torch.testing.assert_close(uv_c[..., :2] / uv_c[..., 2:], uv[..., :2] / uv[..., 2:])
    torch.testing.assert_close(folded[..., 2], cam[..., 2])


# ----------------------------------------------------------------------------------------- gradients
# Truth: central differences of the *exact* coverage loss of two convex meshes (float64 polygon
# clipping), which has no Monte Carlo noise. The step is 1e-3 m / 1e-3 rad rather than the usual 1e-2:
# the exact loss has kinks wherever a projected vertex or edge crosses a pixel boundary, and on this
# set-up the central difference at 1e-2 is off by up to 3 % (rotation) while at 1e-3 and 1e-4 it agrees
# to 1e-4. Mitsuba has open gradient-correctness reports (mitsuba3 #1648, #1895 — the latter for cubes);
# the cube here (sharp edges, occluding the object) shows no bias beyond noise in Mitsuba 3.9.1.
# Tolerances from 16 seeds at 64 spp on this set-up (see _GRAD_SEEDS): one render's translation
# gradient scatters by ~3 % of its norm and the rotation one by ~1 %; averaging 4 seeds halves that,
# so 8 % / 5 % are > 3σ, yet a missing occlusion term or a wrong sign fails by far more.
GW, GH = 32, 32
GK = np.array([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]])
_GRAD_SEEDS = 4


def _weights() -> np.ndarray:
    yy, xx = np.meshgrid(np.linspace(0, 1, GH), np.linspace(0, 1, GW), indexing="ij")
    return np.stack([np.sin(3 * xx + 1) + yy, np.cos(2 * yy) + xx**2])


def _exact_loss(vp: np.ndarray, vo: np.ndarray) -> float:
    uv_p, uv_o = (_project(v, GK, np.eye(3), np.zeros(3)) for v in (vp, vo))
    return float((_exact_two_channel(uv_p, uv_o, GH, GW) * _weights()).sum())


def _rotate_about_centre(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    c = v.mean(0)
    return (v - c) @ roma.rotvec_to_rotmat(torch.tensor(axis * angle)).numpy().T + c


def _gradient_setup() -> tuple[trimesh.Trimesh, trimesh.Trimesh, np.ndarray, np.ndarray, np.ndarray]:
    """A box (person) in front of, and partly over, an ellipsoid (object); an axis for rotating it."""
    person = trimesh.creation.box((0.4, 0.3, 0.5))
    obj = trimesh.creation.icosphere(2, 1.0)
    obj.vertices *= [0.2, 0.12, 0.15]
    vp = person.vertices @ roma.rotvec_to_rotmat(torch.tensor([0.3, 0.5, 0.1])).numpy().T + [0.12, 0.05, 3.0]
    vo = obj.vertices @ roma.rotvec_to_rotmat(torch.tensor([-0.2, 0.4, 0.3])).numpy().T + [-0.15, -0.05, 4.0]
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    return person, obj, vp, vo, axis


def _mitsuba_gradients(integrator: str, seeds: range) -> np.ndarray:
    """(len(seeds), 4): d loss / d (person translation x, y, z; object rotation angle)."""
    person, obj, vp0, vo0, axis = _gradient_setup()
    renderer = SilhouetteRenderer(
        person.faces, obj.faces, SilhouetteConfig(GW, GH, spp=64, integrator=integrator)
    )
    weights = _t(_weights())[None]
    Vp, Vo, ax = _t(vp0), _t(vo0), _t(axis)
    centre = Vo.mean(0)
    grads = []
    for seed in seeds:
        shift = torch.zeros(3, requires_grad=True)
        angle = torch.zeros((), requires_grad=True)
        vo = (Vo - centre) @ roma.rotvec_to_rotmat(ax * angle).T + centre
        img = renderer((Vp + shift)[None], vo[None], _t(GK), torch.eye(3), torch.zeros(3), seed=seed)
        (img * weights).sum().backward()
        grads.append(np.concatenate([shift.grad.numpy(), [angle.grad.item()]]))
    return np.array(grads)


@pytest.mark.parametrize("integrator", ["emission_projective", "direct_projective", "prb_projective"])
def test_gradients_match_exact_finite_differences(integrator):
    _, _, vp0, vo0, axis = _gradient_setup()
    assert vp0[:, 2].max() < vo0[:, 2].min(), "the person must lie wholly in front for the exact truth"
    uv_p, uv_o = (_project(v, GK, np.eye(3), np.zeros(3)) for v in (vp0, vo0))
    hidden = _area(_intersect(_hull(uv_o), _hull(uv_p)))
    assert 0.2 < hidden / _area(_hull(uv_o)) < 0.8, "the person must hide part of the object"
    h = 1e-3
    fd = [(_exact_loss(vp0 + e, vo0) - _exact_loss(vp0 - e, vo0)) / (2 * h) for e in np.eye(3) * h]
    rot = [_exact_loss(vp0, _rotate_about_centre(vo0, axis, s * h)) for s in (1, -1)]
    fd = np.array([*fd, (rot[0] - rot[1]) / (2 * h)])

    grad = _mitsuba_gradients(integrator, range(_GRAD_SEEDS)).mean(0)
    err_t = np.linalg.norm(grad[:3] - fd[:3]) / np.linalg.norm(fd[:3])
    err_r = abs(grad[3] - fd[3]) / abs(fd[3])
    assert err_t < 0.08, f"translation gradient {grad[:3]} vs exact FD {fd[:3]}: relative error {err_t:.3f}"
    assert err_r < 0.05, f"rotation gradient {grad[3]} vs exact FD {fd[3]}: relative error {err_r:.3f}"


def test_emission_integrator_renders_what_mitsubas_own_integrators_render():
    """Our one-ray emission_projective against Mitsuba's prb_projective (depth 1) and direct_projective on
    a scene where the person hides part of the object, a mesh partly outside the frame and a batch: the
    same images and the same vertex gradients, to the bit, for the fused MSE path at post-optimisation's
    sample counts."""
    person, obj, vp0, vo0, _ = _gradient_setup()
    K, R, t = _t(GK), torch.eye(3), torch.zeros(3)
    offsets = torch.tensor([[0.0, 0.0, 0.0], [0.03, -0.02, 0.1], [0.9, 0.0, 0.0]])  # the last: half out
    vp = _t(vp0)[None] + offsets[:, None]
    vo = _t(vo0)[None].expand(3, -1, -1)
    target = torch.zeros(3, 2, GH, GW)
    target[:, :, GH // 4 : GH // 2, GW // 3 :] = 1.0
    out = {}
    for name in ("emission_projective", "prb_projective", "direct_projective"):
        renderer = SilhouetteRenderer(
            person.faces, obj.faces, SilhouetteConfig(GW, GH, spp=4, spp_grad=1, integrator=name)
        )
        vp_, vo_ = vp.clone().requires_grad_(True), vo.clone().requires_grad_(True)
        loss, img = renderer.mse(vp_, vo_, K, R, t, target, seed=3)
        loss.sum().backward()
        out[name] = (img, vp_.grad, vo_.grad)
    ours = out.pop("emission_projective")
    with torch.no_grad():  # the object alone: the person moved far out of the frame
        alone = renderer(vp + torch.tensor([100.0, 0.0, 0.0]), vo, K, R, t, seed=3)
    assert 0 < ours[0][0, 1].sum() < 0.9 * alone[0, 1].sum()  # the person hides part of the object
    assert 0 < ours[0][2, 0].sum() < ours[0][0, 0].sum()  # the third person is cut off by the frame
    assert ours[1].abs().sum() > 0 and ours[2].abs().sum() > 0
    for name, theirs in out.items():
        for a, b in zip(ours, theirs):
            torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)


def test_backward_uses_each_calls_own_vertices():
    """mi.render's backward re-renders the scene as it is at backward time; ours must not: another
    call in between, or a batch, leaves each element's gradient as if it had been rendered alone."""
    person, obj, vp0, vo0, _ = _gradient_setup()
    renderer = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(GW, GH, spp=32))
    weights = _t(_weights())[None]
    K, R, t = _t(GK), torch.eye(3), torch.zeros(3)
    offsets = [np.zeros(3), np.array([0.2, -0.1, 0.3])]

    def grad_alone(offset: np.ndarray) -> torch.Tensor:
        shift = torch.zeros(3, requires_grad=True)
        img = renderer((_t(vp0 + offset) + shift)[None], _t(vo0)[None], K, R, t)
        (img * weights).sum().backward()
        return shift.grad

    alone = [grad_alone(o) for o in offsets]
    assert not torch.allclose(alone[0], alone[1], rtol=0.1)

    shift = torch.zeros(3, requires_grad=True)
    img = renderer((_t(vp0) + shift)[None], _t(vo0)[None], K, R, t)
    with torch.no_grad():
        renderer(_t(vp0 + offsets[1])[None], _t(vo0)[None], K, R, t)  # moves the scene's mesh
    (img * weights).sum().backward()
    torch.testing.assert_close(shift.grad, alone[0], rtol=1e-4, atol=1e-4)

    shifts = torch.zeros(2, 3, requires_grad=True)
    batch = torch.stack([_t(vp0 + o) for o in offsets]) + shifts[:, None, :]
    img = renderer(batch, _t(vo0)[None].expand(2, -1, -1), K, R, t)
    (img * weights).sum().backward()
    for b in range(2):
        torch.testing.assert_close(shifts.grad[b], alone[b], rtol=1e-4, atol=1e-4)


def test_dropping_back_faces_changes_neither_image_nor_gradient():
    """Closed meshes go to Mitsuba with their camera-facing faces only; the same renderer with every face
    (the meshes treated as open) gives the same image and, up to Monte Carlo noise, the same gradient."""
    person, obj, vp0, vo0, axis = _gradient_setup()
    K, R, t = _t(GK), torch.eye(3), torch.zeros(3)
    weights = _t(_weights())[None]
    Vo, ax = _t(vo0), _t(axis)
    out = []
    for cull in (True, False):
        renderer = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(GW, GH, spp=64))
        if not cull:
            renderer._closed = {"person": False, "object": False}
        grads, images = [], []
        for seed in range(4):
            shift = torch.zeros(3, requires_grad=True)
            angle = torch.zeros((), requires_grad=True)
            vo = (Vo - Vo.mean(0)) @ roma.rotvec_to_rotmat(ax * angle).T + Vo.mean(0)
            img = renderer((_t(vp0) + shift)[None], vo[None], K, R, t, seed=seed)
            (img * weights).sum().backward()
            grads.append(torch.cat([shift.grad, angle.grad[None]]))
            images.append(img.detach())
        n_faces = len(renderer._params["person.faces"]) // 3
        out.append((torch.stack(images), torch.stack(grads).mean(0), n_faces))
    (img_c, grad_c, faces_c), (img_a, grad_a, faces_a) = out
    assert faces_c < faces_a == len(person.faces)
    torch.testing.assert_close(img_c, img_a, rtol=0, atol=1e-6)
    assert float((grad_c - grad_a).norm() / grad_a.norm()) < 0.05, (grad_c, grad_a)


def test_fused_mse_equals_render_then_loss():
    """renderer.mse (the gradient pass inside the forward, one scene build per element) gives the same
    per-sample losses and the same gradients as rendering, then the MSE, then backward, with the same seed;
    also with unequal per-sample loss weights and another call between forward and backward."""
    person, obj, vp0, vo0, _ = _gradient_setup()
    renderer = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(GW, GH, spp=8, spp_grad=2))
    K, R, t = _t(GK), torch.eye(3), torch.zeros(3)
    offsets = torch.tensor([[0.0, 0.0, 0.0], [0.03, -0.02, 0.1]])
    with torch.no_grad():
        target = renderer(_t(vp0)[None] + offsets[:, None] + 0.02, _t(vo0)[None].expand(2, -1, -1), K, R, t)
    weights = torch.tensor([1.0, -2.5])

    def run(fused: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        shifts = torch.zeros(2, 3, requires_grad=True)
        rot = torch.zeros(2, 3, requires_grad=True)
        vp = _t(vp0)[None] + offsets[:, None] + shifts[:, None]
        vo = _t(vo0)[None] @ roma.rotvec_to_rotmat(rot).transpose(1, 2)
        if fused:
            loss, img = renderer.mse(vp, vo, K, R, t, target, seed=5)
            assert not img.requires_grad
        else:
            loss = (renderer(vp, vo, K, R, t, seed=5) - target).square().mean(dim=(1, 2, 3))
        with torch.no_grad():
            renderer.mse(vp + 0.1, vo, K, R, t, target, seed=9)  # moves the scene's meshes in between
        (loss * weights).sum().backward()
        return loss.detach(), shifts.grad, rot.grad

    fused, plain = run(True), run(False)
    assert (plain[0] > 0).all() and plain[1].abs().sum() > 0 and plain[2].abs().sum() > 0
    for a, b in zip(fused, plain):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_few_gradient_samples_agree_with_a_high_spp_reference():
    """The gradient pass samples silhouette edges only, so at post-optimisation's 128² and 1 edge sample
    per pixel (docs/benchmarks.md) one render's gradient of an MSE (person translation, object rotation)
    already points where the 64-spp one does: cosine >= 0.9 for each of four seeds against the mean of four
    64/64-spp gradients. A wrong sign or a missing occlusion term gives a cosine far below that."""
    person, obj, vp0, vo0, axis = _gradient_setup()
    res = 128
    K = _t([[160.0, 0, 63.5], [0, 160.0, 63.5], [0, 0, 1]])  # GK's view at 4× the pixels
    R, t = torch.eye(3), torch.zeros(3)
    ref_renderer = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(res, res, spp=64))
    with torch.no_grad():
        moved = _t(_rotate_about_centre(vo0, axis, 0.05))[None]
        target = ref_renderer(_t(vp0 + [0.01, -0.01, 0.0])[None], moved, K, R, t)
    Vo, ax = _t(vo0), _t(axis)

    def grad(renderer: SilhouetteRenderer, seed: int) -> torch.Tensor:
        shift = torch.zeros(3, requires_grad=True)
        angle = torch.zeros((), requires_grad=True)
        vo = (Vo - Vo.mean(0)) @ roma.rotvec_to_rotmat(ax * angle).T + Vo.mean(0)
        renderer.mse((_t(vp0) + shift)[None], vo[None], K, R, t, target, seed=seed)[0].sum().backward()
        return torch.cat([shift.grad, angle.grad[None]])

    ref = torch.stack([grad(ref_renderer, s) for s in range(4)]).mean(0)
    cheap = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(res, res, spp=8, spp_grad=1))
    cos = [float(torch.nn.functional.cosine_similarity(grad(cheap, 10 + s), ref, dim=0)) for s in range(4)]
    assert min(cos) >= 0.9, cos


def test_inconsistent_winding_is_repaired(meshes):
    _, obj = meshes
    mixed = obj.faces.copy()
    mixed[::3] = mixed[::3, ::-1]  # every third triangle wound the other way
    R, t, K = np.eye(3), np.zeros(3), np.array([[40.0, 0, 31.5], [0, 40.0, 27.5], [0, 0, 1]])
    args = (
        _t(obj.vertices + np.array([-0.4, 0, 3.0]))[None],
        _t(obj.vertices + np.array([0.4, 0, 3.0]))[None],
    )
    good = SilhouetteRenderer(obj.faces, obj.faces, SilhouetteConfig(W, H, spp=16))(
        *args, _t(K), _t(R), _t(t)
    )
    fixed = SilhouetteRenderer(mixed, mixed, SilhouetteConfig(W, H, spp=16))(*args, _t(K), _t(R), _t(t))
    torch.testing.assert_close(fixed, good, rtol=0, atol=0)
    assert good[0, 0].sum() > 30


# ----------------------------------------------------------------------------------------- optimisation
def test_adam_recovers_object_translation():
    person, obj = trimesh.creation.box((0.3, 0.6, 0.3)), trimesh.creation.box((0.35, 0.3, 0.4))
    res = 48
    K = _t([[60.0, 0, 23.5], [0, 60.0, 23.5], [0, 0, 1]])
    R, t = torch.eye(3), torch.zeros(3)
    vp = _t(person.vertices + np.array([-0.45, 0.0, 2.5]))[None]
    vo = _t(obj.vertices @ roma.rotvec_to_rotmat(torch.tensor([0.2, 0.5, 0.0])).numpy().T + [0.15, 0.0, 2.4])[
        None
    ]
    true_shift = torch.tensor([0.05, 0.05, 0.0])
    renderer = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(res, res, spp=8))
    with torch.no_grad():
        target = SilhouetteRenderer(person.faces, obj.faces, SilhouetteConfig(res, res, spp=64))(
            vp, vo + true_shift, K, R, t
        )
    shift = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([shift], lr=0.01)
    for it in range(80):
        opt.zero_grad()
        img = renderer(vp, vo + shift, K, R, t, seed=it + 1)
        loss = ((img - target) ** 2).sum()
        loss.backward()
        opt.step()
    err = (shift.detach() - true_shift).abs()
    assert float(err.max()) < 0.01, f"recovered {shift.detach().tolist()}, true {true_shift.tolist()}"


# ----------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"verts_person": torch.zeros(1, 8, 2)}, "verts_person"),
        ({"verts_object": torch.zeros(8, 3)}, "verts_object"),
        ({"verts_object": torch.zeros(2, 8, 3)}, "verts_object"),
        ({"verts_person": torch.zeros(1, 5, 3)}, "verts_person"),
        ({"K": torch.zeros(2, 3, 3)}, "K"),
        ({"K": torch.zeros(3, 4)}, "K"),
        ({"R_wc": torch.zeros(1, 2, 2)}, "R_wc"),
        ({"t_wc": torch.zeros(4)}, "t_wc"),
        ({"t_wc": torch.zeros(3, dtype=torch.int64)}, "t_wc"),
    ],
)
def test_bad_input_names_the_argument(kwargs, name):
    box = trimesh.creation.box((0.3, 0.3, 0.3))
    renderer = SilhouetteRenderer(box.faces, box.faces, SilhouetteConfig(16, 16, spp=4))
    args = {
        "verts_person": torch.zeros(1, 8, 3),
        "verts_object": torch.zeros(1, 8, 3),
        "K": torch.eye(3),
        "R_wc": torch.eye(3),
        "t_wc": torch.zeros(3),
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        renderer(**args)


def test_bad_faces_and_config():
    with pytest.raises(ValueError, match="faces_person"):
        SilhouetteRenderer(np.zeros((4, 4), int), np.zeros((1, 3), int), SilhouetteConfig(8, 8))
    with pytest.raises(ValueError, match="faces_object"):
        SilhouetteRenderer(np.zeros((1, 3), int), np.zeros((2, 3)), SilhouetteConfig(8, 8))
    with pytest.raises(ValueError, match="integrator"):
        SilhouetteConfig(8, 8, integrator="path")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="width"):
        SilhouetteConfig(0, 8)
    with pytest.raises(ValueError, match="spp_grad"):
        SilhouetteConfig(8, 8, spp_grad=0)
    box = trimesh.creation.box((0.3, 0.3, 0.3))
    renderer = SilhouetteRenderer(box.faces, box.faces, SilhouetteConfig(16, 16, spp=4))
    v = torch.zeros(1, 8, 3)
    with pytest.raises(ValueError, match="target"):
        renderer.mse(v, v, torch.eye(3), torch.eye(3), torch.zeros(3), torch.zeros(1, 2, 8, 8))
