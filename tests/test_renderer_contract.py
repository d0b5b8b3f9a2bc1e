"""One output contract, two renderers: raster (pyrender) and pathtrace (Mitsuba) agree on one scene."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from conftest import ROOT

from hoi.objects import make_default_object
from render.cameras import kinect_intrinsics
from render.scene import Camera, Light, MeshLayer, Scene, look_at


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


def test_make_renderer_builds_each_renderer_by_name(scene):
    from render.pathtrace import PathTracer
    from render.raster import RasterRenderer
    from render.renderers import RENDERERS, make_renderer

    W, H = scene.camera.width, scene.camera.height
    kinds = {"raster": RasterRenderer, "pathtrace": PathTracer}
    assert sorted(RENDERERS) == sorted(kinds)
    for name, cls in kinds.items():
        renderer = make_renderer(name, width=W, height=H, spp=2, seed=3)
        try:
            assert isinstance(renderer, cls)
            out = renderer.render(scene, seed=7)
            assert out.color.shape == (H, W, 3) and out.object_mask_full.any()
        finally:
            renderer.close()
    with pytest.raises(
        ValueError, match=r"renderer: expected one of \['pathtrace', 'raster'\], got 'vulkan'"
    ):
        make_renderer("vulkan", width=W, height=H)


def test_path_tracer_seed_per_view(scene):
    from render.pathtrace import PathTracer

    pt = PathTracer(spp=2, seed=0)
    a, b, c = (pt.render(scene, seed=s).color for s in (5, 5, 6))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.array_equal(pt.render(scene).color, pt.render(scene, seed=0).color)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda s: replace(s, camera=replace(s.camera, K=np.eye(2))), r"Scene\.camera\.K"),
        (lambda s: replace(s, camera=replace(s.camera, width=0)), r"Scene\.camera\.width"),
        (lambda s: replace(s, person=replace(s.person, role="object")), r"Scene\.person\.role"),
        (lambda s: replace(s, person=replace(s.person, vertices=s.person.vertices * np.nan)), "NaN"),
        (
            lambda s: replace(s, object=replace(s.object, faces=s.object.faces[:, :2])),
            r"Scene\.object\.faces",
        ),
        (lambda s: replace(s, object=replace(s.object, faces=s.object.faces[:0])), r"Scene\.object\.faces"),
        (lambda s: replace(s, object=replace(s.object, template_vertices=None)), "template_vertices"),
        (lambda s: replace(s, object=replace(s.object, vertex_colors=np.ones((3, 3)))), "vertex_colors"),
        (lambda s: replace(s, object=replace(s.object, roughness=2.0)), r"Scene\.object\.roughness"),
        (lambda s: replace(s, lights=(Light("point"),)), r"Scene\.lights\[0\]\.position"),
        (lambda s: replace(s, lights=(Light("directional", direction=(0, 0, 0)),)), "non-zero"),
        (lambda s: replace(s, lights=(Light("spot"),)), r"Scene\.lights\[0\]\.kind"),  # type: ignore[arg-type]
        (lambda s: replace(s, ambient=(0.1, -0.2, 0.1)), r"Scene\.ambient"),
        (lambda s: replace(s, background=np.zeros((4, 4, 3), np.uint8)), r"Scene\.background"),
    ],
)
def test_both_renderers_refuse_a_bad_scene_with_one_message(scene, change, message):
    from render.pathtrace import PathTracer
    from render.raster import RasterRenderer

    bad = change(scene)
    with pytest.raises(ValueError, match=message):
        bad.validate()
    with RasterRenderer(width=scene.camera.width, height=scene.camera.height) as rr:
        with pytest.raises(ValueError, match=message):
            rr.render(bad)
    with pytest.raises(ValueError, match=message):
        PathTracer(spp=1).render(bad)
    assert scene.validate() is scene


def test_render_imports_without_libllvm(tmp_path):
    """`import render` and everything short of Mitsuba work with Dr.Jit pointed at a missing libLLVM;
    Mitsuba itself then fails with the error that names the variable and the Debian package."""
    code = (
        "import sys\n"
        "import render, render.exr, render.cameras, render.raster, render.scene, render.appearance\n"
        "assert 'mitsuba' not in sys.modules and 'drjit' not in sys.modules, 'Mitsuba was imported'\n"
        "import numpy as np\n"
        "from render.exr import read_exr, write_exr\n"
        "write_exr(sys.argv[1], np.ones((2, 3), np.float32))\n"
        "assert (read_exr(sys.argv[1]) == 1).all()\n"
        "from render.mitsuba_util import mitsuba_modules\n"
        "try:\n"
        "    mitsuba_modules()\n"
        "except Exception as e:\n"
        "    print(type(e).__name__, e)\n"
    )
    env = {
        **os.environ,
        "DRJIT_LIBLLVM_PATH": str(tmp_path / "nowhere" / "libLLVM.so"),
        "CUDA_VISIBLE_DEVICES": "",
    }
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "d.exr")],
        env=env,
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    assert "LLVMNotFoundError" in out.stdout and "nowhere" in out.stdout and "libllvm" in out.stdout
