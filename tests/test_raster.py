"""RasterRenderer against independent geometry: cv2.fillPoly silhouettes, known depths, template surfaces."""

from __future__ import annotations

import cv2
import numpy as np
import pyrender
import pytest
import trimesh

from render.raster import RasterRenderer
from render.scene import Camera, Light, MeshLayer, Scene, look_at

W, H = 96, 72
# A narrower lens than the Kinect's so that 96×72 pixels still resolve the shapes; an off-centre
# principal point catches half-pixel and axis mistakes.
K = np.array([[150.0, 0.0, 47.1], [0.0, 148.0, 35.7], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def renderer():
    with RasterRenderer(width=W, height=H) as r:
        yield r


def _camera(eye, target=(0.0, 0.8, 0.0), roll_deg=0.0) -> Camera:
    R, t = look_at(np.asarray(eye, float), np.asarray(target, float), roll_deg=roll_deg)
    return Camera(K=K, R_wc=R, t_wc=t, width=W, height=H)


def _layer(role, mesh: trimesh.Trimesh, color, template=None) -> MeshLayer:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    return MeshLayer(
        role=role,
        vertices=v,
        faces=np.asarray(mesh.faces),
        vertex_colors=np.tile(np.asarray(color, float), (len(v), 1)),
        template_vertices=template,
    )


def _object(mesh: trimesh.Trimesh, R: np.ndarray, t) -> MeshLayer:
    """Object layer: ``mesh`` is the centred template; world = R · template + t."""
    tmpl = np.asarray(mesh.vertices, dtype=np.float64) - mesh.vertices.mean(0)
    world = tmpl @ R.T + np.asarray(t, float)
    return MeshLayer("object", world, np.asarray(mesh.faces), np.tile([0.2, 0.5, 0.9], (len(world), 1)), tmpl)


def _fill(cam: Camera, layer: MeshLayer) -> np.ndarray:
    """Independent silhouette: projected faces filled by cv2 on an 8× grid, read at the pixel centres.

    cv2 also fills every pixel an edge touches, so at 1× it grows shapes by up to a pixel; at 8× that
    bias is 1/8 pixel. Pixel (i, j) has its centre at (u, v) = (j, i), grid point (8i + 4, 8j + 4).
    """
    uv, z = cam.project(layer.vertices)
    if (z <= 0).any():
        raise AssertionError("test scene has vertices behind the camera")
    s = 8
    canvas = np.zeros((s * H + s, s * W + s), np.uint8)
    for tri in np.rint((uv[layer.faces] * s + s // 2) * 16).astype(
        np.int32
    ):  # one call each: fillPoly XORs overlaps
        cv2.fillConvexPoly(canvas, tri, 1, lineType=cv2.LINE_8, shift=4)
    return canvas[s // 2 :: s, s // 2 :: s][:H, :W].astype(bool)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / float((a | b).sum())


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


LIGHTS = (Light("directional", intensity=3.0, direction=(0.3, -1.0, -0.4)),)


def _two_body_scene(**kw) -> Scene:
    person = _layer(
        "person",
        trimesh.creation.icosphere(3, radius=0.35).apply_translation([-0.45, 0.8, 0.0]),
        (0.8, 0.4, 0.3),
    )
    obj = _object(trimesh.creation.box([0.4, 0.5, 0.3]), _rotation(0), [0.45, 0.75, 0.1])
    base = dict(camera=_camera([0.3, 1.4, 3.2]), person=person, object=obj, lights=LIGHTS)
    base.update(kw)
    return Scene(**base)


def test_masks_match_projected_faces(renderer):
    scene = _two_body_scene(floor_y=0.0)
    out = renderer.render(scene)
    assert out.color.shape == (H, W, 3) and out.color.dtype == np.uint8
    for m in (out.person_mask, out.object_mask, out.object_mask_full):
        assert m.shape == (H, W) and m.dtype == bool
    person_ref, object_ref = _fill(scene.camera, scene.person), _fill(scene.camera, scene.object)
    assert not (person_ref & object_ref).any()  # the scene is laid out without occlusion
    assert person_ref.sum() > 300 and object_ref.sum() > 300
    assert _iou(out.person_mask, person_ref) > 0.95
    assert _iou(out.object_mask_full, object_ref) > 0.95
    assert np.array_equal(out.object_mask, out.object_mask_full)
    assert out.visible_ratio == 1.0


def test_occlusion_visible_inside_amodal(renderer):
    # The person box stands between the camera and the object box and hides part of it.
    person = _layer(
        "person", trimesh.creation.box([0.4, 0.6, 0.2]).apply_translation([-0.17, 0.8, 0.8]), (0.9, 0.9, 0.9)
    )
    obj = _object(trimesh.creation.box([0.6, 0.6, 0.6]), np.eye(3), [0.1, 0.8, -0.2])
    scene = Scene(camera=_camera([0.0, 0.8, 3.5]), person=person, object=obj, lights=LIGHTS)
    out = renderer.render(scene)
    full_ref = _fill(scene.camera, obj)
    person_ref = _fill(scene.camera, person)
    assert _iou(out.object_mask_full, full_ref) > 0.95
    assert _iou(out.object_mask, full_ref & ~person_ref) > 0.95
    assert not (out.object_mask & ~out.object_mask_full).any()
    assert not (out.object_mask & out.person_mask).any()
    assert 0.2 < out.visible_ratio < 0.9
    # The amodal depth equals the visible depth on the visible object and lies behind the person elsewhere.
    full_depth = out.extras["object_depth_full"]
    assert np.allclose(full_depth[out.object_mask], out.depth[out.object_mask], atol=1e-5)
    hidden = out.object_mask_full & out.person_mask
    assert hidden.sum() > 50 and (full_depth[hidden] > out.depth[hidden] + 0.3).all()


def test_reused_renderer_follows_new_layers(renderer):
    # The same layer objects keep their GL meshes; a new layer (the person moved) must be re-uploaded.
    scene = _two_body_scene()
    first = renderer.render(scene)
    moved = MeshLayer("person", scene.person.vertices + np.array([0.0, 0.25, 0.0]), scene.person.faces)
    second = renderer.render(Scene(camera=scene.camera, person=moved, object=scene.object, lights=LIGHTS))
    assert _iou(second.person_mask, _fill(scene.camera, moved)) > 0.95
    assert not np.array_equal(first.person_mask, second.person_mask)
    again = renderer.render(scene)
    assert np.array_equal(again.color, first.color) and np.array_equal(again.depth, first.depth)


def test_object_pose_is_fitted_once_per_layer(renderer, monkeypatch):
    # The views of one object layer share one fit; a new layer (the object moved) gets its own, and its
    # object coordinates equal a fresh renderer's.
    import render.raster as raster

    fits, fit = [], raster._object_pose
    monkeypatch.setattr(raster, "_object_pose", lambda layer: fits.append(layer) or fit(layer))
    scene = _two_body_scene()
    for eye in ([0.3, 1.4, 3.2], [1.2, 1.1, 2.9]):
        renderer.render(Scene(camera=_camera(eye), person=scene.person, object=scene.object, lights=LIGHTS))
    moved = _object(trimesh.creation.box([0.4, 0.5, 0.3]), _rotation(1), [0.4, 0.8, 0.0])
    out = renderer.render(Scene(camera=scene.camera, person=scene.person, object=moved, lights=LIGHTS))
    assert len(fits) == 2 and fits[0] is scene.object and fits[1] is moved
    with RasterRenderer(width=W, height=H) as fresh:
        want = fresh.render(Scene(camera=scene.camera, person=scene.person, object=moved, lights=LIGHTS))
    assert out.object_mask.sum() > 100 and np.array_equal(out.object_coords, want.object_coords)


def test_depth_of_axis_aligned_front_face(renderer):
    # Camera on the +z axis looking down -z: the front face z = 0.25 of a box lies at depth 3 - 0.25 m.
    cam = Camera(K=K, R_wc=np.diag([1.0, -1.0, -1.0]), t_wc=np.array([0.0, 0.8, 3.0]), width=W, height=H)
    person = _layer(
        "person", trimesh.creation.box([0.5, 0.5, 0.5]).apply_translation([-0.4, 0.8, 0.0]), (0.7, 0.7, 0.7)
    )
    obj = _object(trimesh.creation.box([0.4, 0.4, 0.4]), np.eye(3), [0.4, 0.8, -0.2])
    out = renderer.render(Scene(camera=cam, person=person, object=obj, lights=LIGHTS, floor_y=0.3))

    def front(x0, x1, y0, y1, z):  # the front face alone, shrunk by a pixel (its rim mixes in the sides)
        quad = MeshLayer(
            "object",
            np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]),
            np.array([[0, 1, 2], [0, 2, 3]]),
        )
        return cv2.erode(_fill(cam, quad).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)

    inner_p = front(-0.65, -0.15, 0.55, 1.05, 0.25) & out.person_mask
    inner_o = front(0.2, 0.6, 0.6, 1.0, 0.0) & out.object_mask
    assert inner_p.sum() > 50 and inner_o.sum() > 30
    assert np.abs(out.depth[inner_p] - 2.75).max() < 1e-3
    assert np.abs(out.depth[inner_o] - 3.0).max() < 1e-3  # face at z = -0.2 + 0.2 = 0
    assert out.depth.dtype == np.float32
    # The floor is drawn in colour but never enters the depth map.
    assert (out.depth[~(out.person_mask | out.object_mask)] == 0).all()


def test_object_coords_lie_on_template(renderer):
    for seed in range(3):
        template = trimesh.creation.icosphere(2, radius=0.3)
        template.vertices[:, 1] *= 1.6  # an ellipsoid, so a wrong rotation would leave the surface
        obj = _object(template, _rotation(seed), [0.4, 0.9, 0.0])
        person = _layer(
            "person",
            trimesh.creation.box([0.3, 1.2, 0.3]).apply_translation([-0.5, 0.8, 0.0]),
            (0.5, 0.5, 0.5),
        )
        scene = Scene(camera=_camera([0.4, 1.6, 3.0]), person=person, object=obj, lights=LIGHTS)
        out = renderer.render(scene)
        coords = out.object_coords[out.object_mask]
        assert coords.shape[0] > 100 and out.object_coords.dtype == np.float32
        centred = trimesh.Trimesh(obj.template_vertices, obj.faces, process=False)
        _, dist, _ = trimesh.proximity.closest_point(centred, coords.astype(np.float64))
        assert dist.max() < 2e-3
        # The visible half of the surface: coords span a good part of the template, facing the camera.
        assert np.ptp(coords, axis=0).min() > 0.2
        assert (out.object_coords[~out.object_mask] == 0).all()


def test_non_rigid_object_is_refused(renderer):
    scene = _two_body_scene()
    bad = MeshLayer(
        "object",
        scene.object.vertices * 1.1,
        scene.object.faces,
        template_vertices=scene.object.template_vertices,
    )
    with pytest.raises(ValueError, match="rigid"):
        renderer.render(Scene(camera=scene.camera, person=scene.person, object=bad))


def test_deterministic_bytes(renderer):
    scene = _two_body_scene(
        floor_y=0.0, background=np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    )
    a, b = renderer.render(scene), renderer.render(scene)
    with RasterRenderer(width=W, height=H) as other:
        c = other.render(scene)
    for name in ("color", "person_mask", "object_mask", "object_mask_full", "depth", "object_coords"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes() == getattr(c, name).tobytes(), name


def test_background_composited_off_geometry(renderer):
    bg = np.random.default_rng(1).integers(0, 256, (H, W, 3), dtype=np.uint8)
    scene = _two_body_scene(background=bg)
    out = renderer.render(scene)
    covered = _fill(scene.camera, scene.person) | _fill(scene.camera, scene.object)
    near = cv2.dilate(covered.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # antialiased rim
    assert np.array_equal(out.color[~near], bg[~near])
    assert (np.abs(out.color[covered].astype(int) - bg[covered]).sum(-1) > 0).mean() > 0.95
    # With no background the backdrop is the ambient colour.
    flat = renderer.render(_two_body_scene(ambient=(0.2, 0.2, 0.2)))
    expected = round(0.2 ** (1 / 2.2) * 255)
    assert (flat.color[~near] == expected).all()


def test_floor_is_drawn_and_shadowed():
    # A box hovering above the floor, lit straight from above: its shadow is the square just below it.
    cam = _camera([0.0, 2.2, 2.4], target=(0.0, 0.2, 0.0))
    person = _layer(
        "person", trimesh.creation.box([0.1, 0.1, 0.1]).apply_translation([-0.9, 0.05, -0.9]), (0.5, 0.5, 0.5)
    )
    obj = _object(trimesh.creation.box([0.5, 0.1, 0.5]), np.eye(3), [0.0, 0.6, 0.0])
    bg = np.zeros((H, W, 3), np.uint8)
    scene = Scene(
        camera=cam,
        person=person,
        object=obj,
        floor_y=0.0,
        floor_color=(0.6, 0.6, 0.6),
        background=bg,
        lights=(Light("directional", intensity=4.0, direction=(0.0, -1.0, 0.0)),),
        ambient=(0.05, 0.05, 0.05),
    )
    with RasterRenderer(width=W, height=H) as r:
        out = r.render(scene)
    g = np.mgrid[-0.2:0.2:21j, -0.2:0.2:21j].reshape(2, -1).T
    shadow_pts = np.column_stack([g[:, 0], np.zeros(len(g)), g[:, 1]])
    side = np.array([0.6, 0.0, 0.0])
    lit_pts = np.concatenate([shadow_pts + side, shadow_pts - side])  # lit floor either side of the shadow
    uv_s, _ = cam.project(shadow_pts)
    uv_l, _ = cam.project(lit_pts)
    lum = out.color.astype(float).mean(-1)
    occupied = out.person_mask | out.object_mask
    sel_s = [(round(v), round(u)) for u, v in uv_s if not occupied[round(v), round(u)]]
    assert len(sel_s) > 10  # part of the shadow is seen past the box
    shadow_lum = np.mean([lum[p] for p in sel_s])
    lit_lum = np.mean([lum[round(v), round(u)] for u, v in uv_l])
    assert lit_lum > 1.5 * shadow_lum
    floor_px = ~occupied & (out.color.sum(-1) > 0)
    assert floor_px.sum() > 0.3 * H * W and (out.depth[floor_px] == 0).all()


def test_point_light_power_matches_directional_irradiance():
    # A point light of power P at height d gives the floor point below it E = P / (4π d²), the same
    # shading there as a directional light of irradiance E shining straight down.
    cam = _camera([0.0, 2.0, 2.0], target=(0.0, 0.0, 0.0))
    person = _layer(
        "person", trimesh.creation.box([0.1, 0.1, 0.1]).apply_translation([-1.0, 0.05, -1.0]), (0.5, 0.5, 0.5)
    )
    obj = _object(trimesh.creation.box([0.1, 0.1, 0.1]), np.eye(3), [1.0, 0.05, -1.0])
    E, d = 1.5, 2.0
    common = dict(camera=cam, person=person, object=obj, floor_y=0.0, ambient=(0.0, 0.0, 0.0))
    point = Scene(lights=(Light("point", intensity=E * 4 * np.pi * d**2, position=(0.0, d, 0.0)),), **common)
    direc = Scene(lights=(Light("directional", intensity=E, direction=(0.0, -1.0, 0.0)),), **common)
    with RasterRenderer(width=W, height=H, shadows=False) as r:
        a, b = r.render(point).color, r.render(direc).color
    u, v = np.rint(cam.project(np.zeros((1, 3)))[0][0]).astype(int)
    assert 40 < int(b[v, u, 0]) < 250
    assert np.abs(a[v, u].astype(int) - b[v, u]).max() <= 2


def test_input_errors(renderer):
    scene = _two_body_scene()
    with pytest.raises(ValueError, match="96×72"):
        RasterRenderer(width=64, height=48).render(scene)
    with pytest.raises(ValueError, match="background"):
        renderer.render(_two_body_scene(background=np.zeros((10, 10, 3), np.uint8)))
    with pytest.raises(ValueError, match="position"):
        renderer.render(_two_body_scene(lights=(Light("point"),)))
    bad = MeshLayer("person", scene.person.vertices, scene.person.faces + 10_000)
    with pytest.raises(ValueError, match=r"Scene\.person\.faces"):
        renderer.render(Scene(camera=scene.camera, person=bad, object=scene.object))


def test_shadow_maps_reused_across_views_give_fresh_bytes(monkeypatch):
    """One renderer keeps each light's shadow map while the lights, layers and floor stay the same; every
    view must equal a render by a fresh renderer, also after the lights or the person change."""
    from dataclasses import replace

    key = Light("directional", intensity=3.0, direction=(0.4, -1.0, -0.3))
    base = _two_body_scene(
        floor_y=0.0, lights=(key, Light("point", intensity=20.0, position=(1.0, 2.0, 1.0)))
    )
    views = [
        replace(base, camera=_camera(eye)) for eye in ([0.3, 1.4, 3.2], [-1.5, 1.8, 2.5], [2.0, 1.0, 2.0])
    ]
    relit = replace(views[1], lights=(replace(key, direction=(-0.6, -1.0, 0.2)),))
    moved = replace(views[2], person=replace(base.person, vertices=base.person.vertices + [0.0, 0.0, 0.3]))
    sequence = [*views, relit, moved, views[0]]
    calls = []
    shadow_pass = pyrender.Renderer._shadow_mapping_pass
    monkeypatch.setattr(
        pyrender.Renderer, "_shadow_mapping_pass", lambda *a: (calls.append(1), shadow_pass(*a))
    )
    with RasterRenderer(width=W, height=H) as reused:
        outs = [reused.render(s) for s in sequence]
    assert len(calls) == 4  # the first view, the new light, the moved person, the first view's light again
    for k, (scene, out) in enumerate(zip(sequence, outs, strict=True)):
        with RasterRenderer(width=W, height=H) as fresh:
            assert np.array_equal(out.color, fresh.render(scene).color), f"view {k}"
    assert not np.array_equal(outs[1].color, outs[3].color)  # the relit view's shadow moved


def test_a_renderer_closed_in_the_middle_of_another_ones_render():
    """The garbage collector may close a leaked renderer while another one renders on the same thread (its
    ``__del__`` releases its EGL context): the rendering one's context must stay current."""
    scene = _two_body_scene()
    with RasterRenderer(width=W, height=H) as ref:
        want = ref.render(scene)
    a = RasterRenderer(width=W, height=H)
    b = RasterRenderer(width=W, height=H)
    inner = a._gl._renderer.render

    def render_while_b_is_collected(*args, **kwargs):
        b.close()  # as b.__del__ would, from a garbage collection inside a's render
        return inner(*args, **kwargs)

    a._gl._renderer.render = render_while_b_is_collected
    try:
        got = a.render(scene)
    finally:
        a.close()
    assert got.color.tobytes() == want.color.tobytes()
    assert got.person_mask.tobytes() == want.person_mask.tobytes()
