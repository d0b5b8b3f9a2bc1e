"""Object templates, anchors and the Chamfer metric."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import REFERENCE_DEMO, needs_reference_demo

from hoi.anchors import AnchorConfig, sample_body_anchors, sample_object_anchors
from hoi.metrics import chamfer_distance, hoi_chamfer, sample_surface
from hoi.objects import DEFAULT_OBJECTS, load_object_mesh, make_default_object

REQUIRED = {
    "boxsmall",
    "boxmedium",
    "boxlarge",
    "basketball",
    "stool",
    "chair",
    "tablesmall",
    "backpack",
    "suitcase",
    "keyboard",
    "trashbin",
    "yogamat",
}


@pytest.mark.parametrize("name", sorted(DEFAULT_OBJECTS))
def test_default_templates_are_centred_watertight_metric(name):
    obj = make_default_object(name)
    np.testing.assert_allclose(obj.vertices.mean(axis=0), 0.0, atol=1e-12)
    assert obj.mesh.is_watertight, name
    assert 0.005 < obj.extent.min() and obj.extent.max() < 2.0  # metres, object-sized
    assert len(obj.vertices) >= 64


def test_registry_covers_behave_like_set():
    assert REQUIRED <= set(DEFAULT_OBJECTS)
    with pytest.raises(KeyError, match="unknown object 'sofa'.*boxlarge"):
        make_default_object("sofa")


@needs_reference_demo
def test_reference_basketball_ply_loads_and_centres():
    path = REFERENCE_DEMO / "occlusion" / "basketball.ply"
    raw = trimesh.load(str(path), process=False)
    obj = load_object_mesh(path)
    assert obj.vertices.shape == (508, 3) and obj.faces.shape == (1000, 3)
    np.testing.assert_allclose(obj.offset, [0.5526, 1.1407, 0.6387], atol=1e-3)  # docs/method.md §9.5
    np.testing.assert_allclose(obj.vertices + obj.offset, raw.vertices, atol=1e-6)  # order kept
    np.testing.assert_allclose(obj.extent, [0.2405, 0.2520, 0.2405], atol=1e-3)
    assert obj.mesh.area == pytest.approx(0.1835, abs=1e-3)


def test_load_rejects_missing_and_faceless(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_object_mesh(tmp_path / "nope.ply")
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(20, 3))).export(cloud)
    with pytest.raises(ValueError, match="faces"):
        load_object_mesh(cloud)


def test_body_anchors_per_part_with_replacement():
    rng = np.random.default_rng(7)
    parts = np.repeat(np.arange(22), 10)
    idx = sample_body_anchors(parts, 32, rng)
    assert idx.shape == (704,)
    np.testing.assert_array_equal(parts[idx].reshape(22, 32), np.repeat(np.arange(22), 32).reshape(22, 32))
    assert len(np.unique(idx[:32])) <= 10  # only 10 vertices per part: duplicates must occur
    again = sample_body_anchors(parts, 32, np.random.default_rng(7))
    np.testing.assert_array_equal(idx, again)
    with pytest.raises(ValueError, match="part 1 has no vertices"):
        sample_body_anchors(np.zeros(100, dtype=int), 4, rng)


def test_object_anchors_surface_even_spread_and_seeded():
    obj = make_default_object("boxmedium")
    a = sample_object_anchors(obj, 64, np.random.default_rng(1))
    b = sample_object_anchors(obj, 64, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (64,) and a.max() < len(obj.vertices)
    pts = obj.vertices[a]
    # Evenly spread: every face direction of the box holds some anchors.
    for axis in range(3):
        assert (pts[:, axis] > obj.extent[axis] / 2 - 1e-6).any() and (
            pts[:, axis] < -obj.extent[axis] / 2 + 1e-6
        ).any()
    r = sample_object_anchors(obj, 8, np.random.default_rng(1), method="random_vertex")
    assert r.shape == (8,)
    cfg = AnchorConfig(body_per_part=4, object_count=4, object_method="random_vertex")
    assert cfg.body_count == 88  # the supplement's 88/4 ablation point


def test_chamfer_equals_brute_force():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + 0.3
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    assert chamfer_distance(a, b) == pytest.approx(d.min(1).mean() + d.min(0).mean(), rel=1e-12)


def test_hoi_chamfer_alignment_removes_similarity_and_is_seeded():
    human = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    obj = trimesh.creation.box((0.2, 0.3, 0.4))
    obj.apply_translation((0.5, 0.0, 0.0))
    angle = 0.7
    R = trimesh.transformations.rotation_matrix(angle, [0, 1, 0])[:3, :3]
    s, t = 1.3, np.array([0.2, -0.1, 2.0])
    rec_h, rec_o = s * human.vertices @ R.T + t, s * obj.vertices @ R.T + t
    kw = dict(samples=4000, seed=3)
    aligned = hoi_chamfer(
        rec_h, rec_o, human.vertices, obj.vertices, human.faces, obj.faces, alignment="hoi", **kw
    )
    raw = hoi_chamfer(
        rec_h, rec_o, human.vertices, obj.vertices, human.faces, obj.faces, alignment="none", **kw
    )
    same = hoi_chamfer(
        human.vertices,
        obj.vertices,
        human.vertices,
        obj.vertices,
        human.faces,
        obj.faces,
        alignment="none",
        **kw,
    )
    # After alignment the error is the sampling floor of identical surfaces.
    assert aligned.human_cm == pytest.approx(same.human_cm, rel=0.05)
    assert aligned.object_cm == pytest.approx(same.object_cm, rel=0.05)
    assert raw.human_cm > 100 * aligned.human_cm / 10
    again = hoi_chamfer(
        rec_h, rec_o, human.vertices, obj.vertices, human.faces, obj.faces, alignment="hoi", **kw
    )
    assert again == aligned
    pts = sample_surface(obj.vertices, obj.faces, 1000, seed=1)
    assert np.abs(obj.nearest.signed_distance(pts)).max() < 1e-9
