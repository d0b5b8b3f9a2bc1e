"""One output contract, two renderers: raster (pyrender) and pathtrace (Mitsuba) agree on one scene."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from hoi.objects import make_default_object
from render.cameras import kinect_intrinsics, look_at
from render.scene import Camera, Light, MeshLayer, Scene


@pytest.fixture(scope="module")
def scene() -> Scene:
    person = trimesh.creation.capsule(height=1.2, radius=0.2, count=[24, 24])
    person.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    person.apply_translation([0.0, 0.8, 0.0])
    tpl = make_default_object("boxsmall")
    R = trimesh.transformations.rotation_matrix(0.5, [0, 1, 0])[:3, :3]
    obj_v = tpl.vertices @ R.T + [0.2, 0.9, -0.3]  # partly behind the person
    W, H = 128, 96
    R_wc, t_wc = look_at(np.array([0.6, 1.5, 2.8]), np.array([0.0, 0.85, 0.0]))
    cam = Camera(K=kinect_intrinsics(W, H) * [[1.6], [1.6], [1]], R_wc=R_wc, t_wc=t_wc, width=W, height=H)
    grey = lambda n: np.full((n, 3), 0.6)  # noqa: E731
    return Scene(
        camera=cam,
        person=MeshLayer("person", person.vertices, person.faces, vertex_colors=grey(len(person.vertices))),
        object=MeshLayer(
            "object", obj_v, tpl.faces, vertex_colors=grey(len(obj_v)), template_vertices=tpl.vertices
        ),
        lights=(Light("directional", direction=(0.2, -1.0, -0.3), intensity=3.0),),
        floor_y=0.0,
    )


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_raster_and_pathtrace_agree(scene):
    from render.pathtrace import PathTracer
    from render.raster import RasterRenderer

    with RasterRenderer(width=scene.camera.width, height=scene.camera.height) as rr:
        a = rr.render(scene)
    b = PathTracer(spp=4, seed=0).render(scene)
    assert a.object_mask_full.sum() > 40 and a.person_mask.sum() > 200
    for key in ("person_mask", "object_mask", "object_mask_full"):
        assert _iou(getattr(a, key), getattr(b, key)) > 0.95, key
    both = a.object_mask & b.object_mask
    np.testing.assert_allclose(a.depth[both], b.depth[both], atol=5e-3)
    np.testing.assert_allclose(a.object_coords[both], b.object_coords[both], atol=5e-3)
    assert a.visible_ratio == pytest.approx(b.visible_ratio, abs=0.05)
    assert a.visible_ratio < 1.0  # the person hides part of the box
