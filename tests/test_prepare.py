"""``invoke prepare``: the amodal masks and object-coordinate maps StackFLOW derives, rendered from the fits.

Truths: every coordinate-map pixel, taken through the ground-truth pose and the halved calibration, lands on
its own pixel centre (to 0.5 px); the mask agrees with rays cast through pixel centres onto the posed mesh; a
plain release root trains on every view once prepared; shards cover the split once and write the same bytes.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh
from dataset_fixtures import INTERCAP_FRAMES, INTERCAP_SEQUENCE, write_behave_fixture, write_intercap_fixture

from hoi.datasets.behave import BehaveDataset
from hoi.datasets.epropnp import read_object_coor_map
from hoi.datasets.intercap import InterCapDataset
from hoi.datasets.masks import read_mask
from hoi.objects import load_object_mesh
from render.prepare import PrepareTask, format_prepare, half_resolution_camera, prepare, prepare_views


def _check_view(ann, mask_path, coor_path) -> int:
    """Reprojection of every coordinate pixel (≤ 0.5 px) and the mask against cast rays; returns the pixels."""
    coor = read_object_coor_map(coor_path)
    mask = read_mask(mask_path)
    cam = half_resolution_camera(ann)
    assert mask.shape == (cam.height, cam.width)
    R, t = ann.object_in_camera()
    rows, cols = np.nonzero(np.abs(coor.coor).sum(-1) > 0)
    p = coor.coor[rows, cols].astype(np.float64) @ R.T + t
    uv = p[:, :2] / p[:, 2:] * np.diag(cam.K)[:2] + cam.K[:2, 2]
    np.testing.assert_array_less(np.abs(uv - np.stack([cols + coor.l, rows + coor.u], axis=1)), 0.5)
    # the box is StackFLOW's: from the first masked row and column to the last, which it leaves out
    fg_rows, fg_cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    assert (coor.u, coor.l, coor.u + coor.h, coor.l + coor.w) == (
        fg_rows[0],
        fg_cols[0],
        fg_rows[-1],
        fg_cols[-1],
    )
    box = mask[coor.u : coor.u + coor.h, coor.l : coor.l + coor.w]
    assert box.sum() == len(rows)
    # the coordinates are those of the surface each pixel's ray meets first (cast on the posed mesh), to 2 mm
    tpl = load_object_mesh(ann.object_template)
    mesh = trimesh.Trimesh(np.asarray(tpl.vertices) @ R.T + t, tpl.faces, process=False)
    pick = np.random.default_rng(1).choice(len(rows), min(300, len(rows)), replace=False)
    i, j = rows[pick] + coor.u, cols[pick] + coor.l
    d = np.stack(
        [(j - cam.K[0, 2]) / cam.K[0, 0], (i - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(j, float)], 1
    )
    hits, ray, _ = mesh.ray.intersects_location(np.zeros_like(d), d, multiple_hits=False)
    assert len(set(ray)) > 0.98 * len(pick)  # rays that graze an edge may miss
    surface = (hits - t) @ R  # Rᵀ (x − t): the template frame
    np.testing.assert_allclose(surface, coor.coor[rows[pick][ray], cols[pick][ray]], atol=2e-3)
    # the mask against rays through pixel centres (a random sample of the box, one pixel margin)
    rng = np.random.default_rng(0)
    i = rng.integers(max(coor.u - 1, 0), coor.u + coor.h + 2, 1500)
    j = rng.integers(max(coor.l - 1, 0), coor.l + coor.w + 2, 1500)
    d = np.stack(
        [(j - cam.K[0, 2]) / cam.K[0, 0], (i - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(j, float)], 1
    )
    hit = mesh.ray.intersects_any(np.zeros_like(d), d)
    assert (hit == mask[i, j]).mean() > 0.99
    return len(rows)


def test_behave_prepare_renders_masks_and_maps_that_reproject_and_make_a_plain_release_trainable(tmp_path):
    from body_fixtures import write_fake_smplh

    from hoi.body import build_body_model
    from train.data.sources import load_source

    root = write_behave_fixture(tmp_path / "B", variants={"missing_fit"})
    body = build_body_model("smplh", model_dir=write_fake_smplh(tmp_path / "models", 0), gender="male")
    before = load_source(f"behave:{root}", "real", split="test", body=body, min_visible_ratio=0.0)
    summary = prepare(PrepareTask(data=f"behave:{root}", split="test"), progress=False)
    # frame 1 has both fits for 4 Kinects; frame 2 has no object fit: listed, not fatal
    assert summary["views"] == summary["rendered"] == 4 and summary["missing"]["count"] == 4
    assert all("no person or object fit" in why for why in summary["missing"]["views"].values())
    ds = BehaveDataset(root)
    views, _ = prepare_views("behave", root, "test")
    for v in views:
        assert v.mask == ds.full_mask_half_path(v.ann.sequence, v.ann.frame, v.ann.camera)
        assert _check_view(v.ann, v.mask, v.coor) > 200
        # the visible ratio of docs/method.md §8: the release's visible mask over the amodal one × 4
        vis = read_mask(ds.object_mask_path(v.ann.sequence, v.ann.frame, v.ann.camera))
        assert summary["visible_ratio"][v.ann.img_id] == pytest.approx(
            vis.sum() / (4 * read_mask(v.mask).sum())
        )
    written = json.loads((root / "object_coor_maps" / "prepare_test.json").read_text())
    assert written["missing"] == summary["missing"]
    # a run again renders nothing and leaves the files as they are
    files = [f for v in views for f in (v.coor, v.mask)]
    stamps = {f: f.stat().st_mtime_ns for f in files}
    again = prepare(PrepareTask(data=f"behave:{root}", split="test"), progress=False)
    assert again["rendered"] == 0 and again["already_there"] == 4
    assert stamps == {f: f.stat().st_mtime_ns for f in files}
    assert "already there 4" in format_prepare(again)
    # a view killed between its two files (the map written, not the mask) is rendered again, and only it
    data = views[1].mask.read_bytes()
    views[1].mask.unlink()
    again = prepare(PrepareTask(data=f"behave:{root}", split="test"), progress=False)
    assert again["rendered"] == 1 and views[1].mask.read_bytes() == data
    assert all(f.stat().st_mtime_ns == stamps[f] for f in files if f not in (views[1].coor, views[1].mask))
    # a mask that came without its map (shipped) is kept; only the map is written
    shipped = views[2].mask.read_bytes()[:-2] + b"\xff\xd9"  # other bytes, still a JPEG
    views[2].mask.write_bytes(shipped)
    views[2].coor.unlink()
    prepare(PrepareTask(data=f"behave:{root}", split="test"), progress=False)
    assert views[2].mask.read_bytes() == shipped and views[2].coor.is_file()
    # the training source, which needs an amodal mask per view, now takes every fitted view
    after = load_source(f"behave:{root}", "real", split="test", body=body, min_visible_ratio=0.0)
    assert len(before.samples) < len(after.samples) == 4


def test_intercap_prepare_in_stackflows_layout_with_the_occlusion_ratio(tmp_path):
    root = write_intercap_fixture(tmp_path / "I", variants={"stackflow"})
    (root / "intercap_split.json").write_text(json.dumps({"train": [INTERCAP_SEQUENCE], "test": []}))
    for path in (root / "object_coor_maps").rglob("*"):  # StackFLOW's own files out: prepare writes them
        if path.is_file():
            path.unlink()
    summary = prepare(PrepareTask(data=f"intercap:{root}"), progress=False)
    assert summary["views"] == 12 and summary["missing"]["count"] == 0
    ds = InterCapDataset(root)
    for v in prepare_views("intercap", root, "train")[0]:
        a = v.ann
        assert v.mask == ds.full_mask_path(a.sequence, a.camera, a.frame) and read_mask(v.mask).shape == (
            540,
            960,
        )
        if read_object_coor_map(v.coor) is not None:
            _check_view(a, v.mask, v.coor)
        ratio = summary["visible_ratio"][a.img_id]
        if a.camera != 1:  # StackFLOW's person masks are camera 1's only
            assert ratio is None
            continue
        person, full = read_mask(v.person), read_mask(v.mask)
        amodal = np.repeat(np.repeat(full, 2, axis=0), 2, axis=1)
        assert ratio == pytest.approx(1 - (amodal & person).sum() / amodal.sum())
    assert {f"01_01_0_1_{f}" for f in INTERCAP_FRAMES} <= set(summary["visible_ratio"])


def test_shards_cover_the_split_once_and_write_the_bytes_of_one_run(tmp_path):
    one = write_behave_fixture(tmp_path / "one")
    two = tmp_path / "two"
    shutil.copytree(one, two)
    prepare(PrepareTask(data=f"behave:{one}", split="test"), progress=False)
    halves = [
        prepare(PrepareTask(data=f"behave:{two}", split="test", shard=(i, 2)), progress=False) for i in (0, 1)
    ]
    assert sum(h["views"] for h in halves) == 8 and not set(halves[0]["visible_ratio"]) & set(
        halves[1]["visible_ratio"]
    )
    assert (two / "object_coor_maps" / "prepare_test_shard1of2.json").is_file()
    files = sorted(p.relative_to(one) for p in (one / "object_coor_maps").rglob("k*.*"))
    assert len(files) == 16
    for rel in files:
        assert (one / rel).read_bytes() == (two / rel).read_bytes(), rel


def test_prepare_refuses_other_data_and_names_the_intercap_split_file(tmp_path):
    with pytest.raises(ValueError, match="prepare reads behave:ROOT or intercap:ROOT"):
        prepare(PrepareTask(data=f"suite:{tmp_path}"), progress=False)
    root = write_intercap_fixture(tmp_path / "I")
    with pytest.raises(FileNotFoundError, match="intercap_split.json.*--intercap-split"):
        prepare(PrepareTask(data=f"intercap:{root}"), progress=False)
    assert not (root / "object_coor_maps").exists()
    with pytest.raises(ValueError, match="the train split has no frame to prepare"):
        prepare(PrepareTask(data=f"behave:{write_behave_fixture(tmp_path / 'B')}"), progress=False)
    assert not (tmp_path / "B" / "object_coor_maps").exists()


def test_a_view_that_fails_is_named_and_the_summary_is_written(tmp_path):
    from hoi.jobs.failures import InstanceFailures

    root = write_behave_fixture(tmp_path / "B")
    for template in (root / "objects" / "chairwood").glob("*.ply"):
        template.write_bytes(b"ply\nnot a mesh\n")
    with pytest.raises(InstanceFailures, match=r"8 view\(s\) failed.*3_3_chairwood_sit_003_0: ValueError"):
        prepare(PrepareTask(data=f"behave:{root}", split="test"), progress=False)
    summary = json.loads((root / "object_coor_maps" / "prepare_test.json").read_text())
    assert len(summary["failed"]) == 8 and summary["rendered"] == 0
