"""The Mitsuba path tracer's labels against independent truths: trimesh ray casting through pixel
centres (masks, depth), cv2 rasterisation of projected faces and projected surface samples (amodal
mask), distance to the template surface (object coordinates); plus compositing and determinism."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import roma
import torch
import trimesh

from render.mitsuba_util import make_mesh, mitsuba_modules, perspective_sensor
from render.pathtrace import PathTracer
from render.scene import Camera, Light, MeshLayer, Scene

W, H = 64, 48
OBJ_T = np.array([0.2, 0.55, -0.45])  # object translation (world, metres)


def _look_at(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV world → camera rotation and translation for a camera at ``eye`` looking at ``target``."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 1.0, 0.0])  # right = forward × up (world y up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # down
    R = np.stack([x, y, z])
    return R, -R @ eye


def _scene(*, floor: bool = True, background: np.ndarray | None = None, fx: float = 70.0) -> Scene:
    person = trimesh.creation.capsule(height=1.2, radius=0.25, count=[16, 16])
    person.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    person.vertices += [-0.25, 0.85, 0.0]
    template = trimesh.creation.box((0.6, 0.4, 0.45))
    R_o = roma.rotvec_to_rotmat(torch.tensor([0.2, 0.7, 0.1], dtype=torch.float64)).numpy()
    obj_v = template.vertices @ R_o.T + OBJ_T  # behind the person, partly hidden by it
    R, t = _look_at(np.array([0.3, 1.2, 3.2]), np.array([0.0, 0.7, 0.0]))
    K = np.array([[fx, 0.0, 33.2], [0.0, 70.0, 22.9], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(0)
    return Scene(
        camera=Camera(K, R, t, W, H),
        person=MeshLayer(
            "person", person.vertices, person.faces, vertex_colors=np.full((len(person.vertices), 3), 0.6)
        ),
        object=MeshLayer(
            "object",
            obj_v,
            template.faces,
            vertex_colors=rng.uniform(0.2, 0.9, (len(obj_v), 3)),
            template_vertices=template.vertices,
        ),
        lights=(
            Light("point", position=(1.0, 3.0, 2.0), intensity=300.0),
            Light("directional", direction=(0.3, -1, -0.2)),
        ),
        floor_y=0.0 if floor else None,
        background=background,
    )


def _rays(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(H·W, 3) world origins and unit directions through the OpenCV pixel centres (u, v) = (j, i)."""
    jj, ii = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    pix = np.stack([jj.ravel(), ii.ravel(), np.ones(jj.size)], -1).astype(np.float64)
    d = (np.linalg.inv(cam.K) @ pix.T).T @ cam.R_wc  # camera → world: R_wcᵀ d
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(-cam.R_wc.T @ cam.t_wc, d.shape).copy(), d


def _raycast(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Independent labels by trimesh ray casting: (H, W) label 0 none / 1 person / 2 object / 3 floor,
    (H, W) camera-frame depth of the first hit, (H, W, 3) world hit point."""
    cam = scene.camera
    meshes = [trimesh.Trimesh(scene.person.vertices, scene.person.faces, process=False)]
    meshes.append(trimesh.Trimesh(scene.object.vertices, scene.object.faces, process=False))
    both = trimesh.util.concatenate(meshes)
    n_person = len(scene.person.faces)
    origins, dirs = _rays(cam)
    t_best = np.full(len(dirs), np.inf)
    label = np.zeros(len(dirs), np.int64)
    hit_pts = np.zeros((len(dirs), 3))
    locs, ray_idx, tri_idx = trimesh.ray.ray_triangle.RayMeshIntersector(both).intersects_location(
        origins, dirs, multiple_hits=False
    )
    t = np.einsum("ij,ij->i", locs - origins[ray_idx], dirs[ray_idx])
    t_best[ray_idx], hit_pts[ray_idx] = t, locs
    label[ray_idx] = np.where(tri_idx < n_person, 1, 2)
    if scene.floor_y is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            tf = (scene.floor_y - origins[:, 1]) / dirs[:, 1]
        floor = (tf > 0) & (tf < t_best) & (tf < 40.0)  # the rendered floor is a 100 m square
        label[floor], t_best[floor] = 3, tf[floor]
        hit_pts[floor] = origins[floor] + tf[floor, None] * dirs[floor]
    depth = np.where(np.isfinite(t_best), cam.to_camera(hit_pts)[:, 2], 0.0)
    return (
        label.reshape(cam.height, cam.width),
        depth.reshape(cam.height, cam.width),
        hit_pts.reshape(cam.height, cam.width, 3),
    )


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def rendered():
    scene = _scene()
    return scene, PathTracer(spp=8, max_depth=4, seed=3).render(scene)


def test_output_contract(rendered):
    _, out = rendered
    assert out.color.shape == (H, W, 3) and out.color.dtype == np.uint8
    for m in (out.person_mask, out.object_mask, out.object_mask_full):
        assert m.shape == (H, W) and m.dtype == bool
    assert out.depth.shape == (H, W) and out.depth.dtype == np.float32
    assert out.object_coords.shape == (H, W, 3) and out.object_coords.dtype == np.float32
    assert not np.any(out.person_mask & out.object_mask)
    assert np.all(out.object_mask <= out.object_mask_full)
    assert np.all(out.depth[~(out.person_mask | out.object_mask)] == 0)
    assert np.all(out.object_coords[~out.object_mask] == 0)
    assert 0.3 < out.visible_ratio < 1.0, (
        "the set-up must let the object hide part of the person and vice versa"
    )


def test_masks_and_depth_match_ray_casting(rendered):
    scene, out = rendered
    label, depth, _ = _raycast(scene)
    assert (label == 1).sum() > 100 and (label == 2).sum() > 60
    assert _iou(out.person_mask, label == 1) > 0.97
    assert _iou(out.object_mask, label == 2) > 0.97
    both = (out.person_mask & (label == 1)) | (out.object_mask & (label == 2))
    err = np.abs(out.depth[both] - depth[both])
    assert err.max() < 0.01, f"depth differs by up to {err.max():.4f} m"


def test_amodal_mask_matches_projection(rendered):
    scene, out = rendered
    cam = scene.camera
    uv, _ = cam.project(scene.object.vertices)
    # Projected faces filled at 8× supersampling; a pixel is in when its centre's neighbourhood is
    # mostly covered (cv2's fill at 1× takes every pixel an edge touches, too many for a small mask).
    ss = 8
    fine = np.zeros((H * ss, W * ss), np.uint8)
    pts = np.round(((uv + 0.5) * ss - 0.5) * 16).astype(np.int32)  # 4 fractional bits (shift=4)
    for f in scene.object.faces:
        cv2.fillConvexPoly(fine, pts[f], 1, lineType=cv2.LINE_8, shift=4)
    raster = fine.reshape(H, ss, W, ss).mean(axis=(1, 3)) > 0.5
    assert raster.sum() > 60
    assert _iou(out.object_mask_full, raster) > 0.9
    # Points on the object surface land in the amodal mask (even where the person hides them).
    mesh = trimesh.Trimesh(scene.object.vertices, scene.object.faces, process=False)
    samples, _ = trimesh.sample.sample_surface(mesh, 2000, seed=0)
    px = np.rint(cam.project(samples)[0]).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    assert inside.all()
    # A projection within half a pixel of the outline may round to a pixel whose centre is outside.
    grown = cv2.dilate(out.object_mask_full.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert grown[px[:, 1], px[:, 0]].all()
    assert out.object_mask_full[px[:, 1], px[:, 0]].mean() > 0.9
    # Amodal really is amodal: some of those points are hidden behind the person.
    assert (out.person_mask & out.object_mask_full)[px[:, 1], px[:, 0]].mean() > 0.1


def test_object_coords_lie_on_the_template(rendered):
    scene, out = rendered
    template = trimesh.Trimesh(scene.object.template_vertices, scene.object.faces, process=False)
    coords = out.object_coords[out.object_mask].astype(np.float64)
    _, dist, _ = trimesh.proximity.closest_point(template, coords)
    assert dist.max() < 0.01, f"object coordinates up to {dist.max():.4f} m off the template surface"
    # And they are the right points: mapping them back with the object's pose gives the ray-cast hits.
    _, _, hits = _raycast(scene)
    R_o = roma.rotvec_to_rotmat(torch.tensor([0.2, 0.7, 0.1], dtype=torch.float64)).numpy()
    world = coords @ R_o.T + OBJ_T
    label, _, _ = _raycast(scene)
    agree = (label == 2)[out.object_mask]
    assert np.abs(world[agree] - hits[out.object_mask][agree]).max() < 0.01


def test_same_seed_same_bytes():
    scene = _scene()
    a = PathTracer(spp=4, max_depth=3, seed=7).render(scene)
    b = PathTracer(spp=4, max_depth=3, seed=7).render(scene)
    c = PathTracer(spp=4, max_depth=3, seed=8).render(scene)
    assert a.color.tobytes() == b.color.tobytes()
    for name in ("person_mask", "object_mask", "object_mask_full", "depth", "object_coords"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    assert a.color.tobytes() != c.color.tobytes()


def test_background_is_composited_where_nothing_is_hit():
    rng = np.random.default_rng(1)
    bg = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    out = PathTracer(spp=4, max_depth=3).render(_scene(floor=False, background=bg))
    empty = out.extras["alpha"] == 0
    assert empty.sum() > 0.5 * H * W
    np.testing.assert_array_equal(out.color[empty], bg[empty])
    assert np.any(out.color[out.person_mask] != bg[out.person_mask])
    # With a floor filling the lower image, the floor hides the background there.
    floored = PathTracer(spp=4, max_depth=3).render(_scene(floor=True, background=bg))
    assert (floored.extras["alpha"] > 0).sum() > (out.extras["alpha"] > 0).sum()


def test_floor_receives_the_persons_shadow():
    scene = _scene()
    lit = replace(scene, lights=(Light("directional", direction=(0.0, -1.0, -0.6), intensity=4.0),))
    out = PathTracer(spp=32, max_depth=2).render(lit)
    label, _, hits = _raycast(lit)
    floor = label == 3
    # Floor points whose ray towards the light (against its direction) meets the person are in shadow.
    d = -np.array([0.0, -1.0, -0.6]) / np.linalg.norm([0.0, -1.0, -0.6])
    person = trimesh.Trimesh(lit.person.vertices, lit.person.faces, process=False)
    pts = hits[floor] + 1e-4 * d
    shadowed = trimesh.ray.ray_triangle.RayMeshIntersector(person).intersects_any(
        pts, np.broadcast_to(d, pts.shape)
    )
    assert shadowed.sum() > 5, "the set-up must cast a visible shadow"
    lum = out.color[floor].astype(float).mean(-1)
    assert lum[shadowed].mean() < 0.7 * lum[~shadowed].mean()


def test_sensor_reproduces_opencv_projection():
    """Every pixel's first hit, re-projected with the OpenCV camera, lands on that pixel's centre."""
    mi, _ = mitsuba_modules()
    scene = _scene()
    cam = scene.camera
    box = trimesh.creation.box((3.0, 3.0, 0.1))
    verts = box.vertices @ cam.R_wc + (-cam.R_wc.T @ cam.t_wc) + cam.R_wc[2] * 2.0  # a slab 2 m ahead
    mscene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "aov", "aovs": "pos:position"},
            "sensor": perspective_sensor(cam.K, cam.R_wc, cam.t_wc, W, H, spp=1, sampler="stratified"),
            "slab": make_mesh("slab", verts, box.faces),
        }
    )
    pos = np.array(mi.render(mscene))[..., :3].reshape(-1, 3).astype(np.float64)
    uv, z = cam.project(pos)
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    assert np.all(z > 1.0)
    np.testing.assert_allclose(uv, np.stack([jj.ravel(), ii.ravel()], -1), atol=2e-3)


def test_bad_input_names_the_field():
    scene = _scene()
    with pytest.raises(ValueError, match="template_vertices"):
        PathTracer(spp=1).render(
            replace(scene, object=MeshLayer("object", scene.object.vertices, scene.object.faces))
        )
    with pytest.raises(ValueError, match="background"):
        PathTracer(spp=1).render(_scene(background=np.zeros((H, W), np.uint8)))
    with pytest.raises(ValueError, match="K"):
        PathTracer(spp=1).render(_scene(fx=80.0))  # Mitsuba has square pixels
    with pytest.raises(ValueError, match=r"person\.faces"):
        bad = MeshLayer("person", scene.person.vertices, scene.person.faces + 10_000)
        PathTracer(spp=1).render(replace(scene, person=bad))
    with pytest.raises(ValueError, match="spp"):
        PathTracer(spp=0)
