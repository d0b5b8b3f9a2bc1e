"""`invoke render` end to end: determinism, shards, workers, resume, file contents, real-data sources."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from body_fixtures import write_fake_smplh, write_fake_smplx
from conftest import ROOT
from dataset_fixtures import write_behave_fixture, write_intercap_fixture

from hoi.config import ConfigError, load_config
from hoi.objects import load_object_mesh, make_default_object
from render.config import RenderConfig
from render.exr import read_exr
from render.instance_render import instance_from_params
from render.pipeline import render_dataset
from render.run_folder import merge_manifests, read_manifest

SMALL = ["instances=3", "views=2", "resolution=[64,48]", "contact_sheet=false"]


def _cfg(out: Path, *extra: str) -> RenderConfig:
    return load_config(RenderConfig, None, [f"out={out}", *SMALL, *extra])


def _files(folder: Path) -> dict[str, bytes]:
    """All output files except the configs (which name the output folder) and shard manifests."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.name.startswith(("config", "manifest.shard"))
    }


@pytest.fixture(scope="module")
def full_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("full")
    summary = render_dataset(_cfg(out), progress=False)
    assert summary["instances"] == 3 and summary["views"] == 6
    return out


def test_same_seed_same_bytes_with_two_workers(full_run, tmp_path):
    render_dataset(_cfg(tmp_path, "workers=2"), progress=False)
    a, b = _files(full_run), _files(tmp_path)
    assert a.keys() == b.keys() and len(a) > 10
    assert [k for k in a if a[k] != b[k]] == []
    other = tmp_path / "seed1"
    render_dataset(_cfg(other, "seed=1"), progress=False)
    assert _files(other)["000000/k00_params.json"] != a["000000/k00_params.json"]


def test_shards_merged_equal_one_full_run(full_run, tmp_path):
    from render.instance_sources import iter_shard

    keys = sorted(
        json.loads(line)["instance_id"] for line in (full_run / "manifest.jsonl").read_text().splitlines()
    )
    # Shard 1 is mid-instance when shard 0 starts: shard 0 must leave its temporary folder alone.
    busy = tmp_path / f".{next(iter(iter_shard(keys, (1, 2))))}.tmp"
    busy.mkdir()
    (busy / "k00_color.jpg").write_bytes(b"being written")
    render_dataset(_cfg(tmp_path, "shard=[0,2]"), progress=False)
    assert (busy / "k00_color.jpg").read_bytes() == b"being written"
    render_dataset(_cfg(tmp_path, "shard=[1,2]"), progress=False)
    assert not busy.exists()  # its own shard (re)starts the instance
    assert not (tmp_path / "manifest.jsonl").exists()
    merge_manifests(tmp_path)
    assert _files(tmp_path) == _files(full_run)


def test_resume_after_kill_loses_nothing(full_run, tmp_path):
    code = (
        "import sys; from hoi.config import load_config; from render.config import RenderConfig; from render.pipeline import render_dataset\n"
        f"render_dataset(load_config(RenderConfig, None, {[f'out={tmp_path}', *SMALL]!r}), progress=False)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=ROOT)
    manifest = tmp_path / "manifest.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (manifest.exists() and manifest.read_text().strip()):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = manifest.read_text().count("\n")
    assert 1 <= done < 3, "the kill should land mid-run"
    summary = render_dataset(_cfg(tmp_path), progress=False)
    assert summary["skipped"] == done and summary["new_instances"] == 3 - done
    assert _files(tmp_path) == _files(full_run)
    assert not list(tmp_path.glob(".*.tmp"))


def test_params_round_trip_and_agree_with_images(full_run):
    folder = full_run / "000000"
    meta = json.loads((folder / "instance.json").read_text())
    params = json.loads((folder / "k00_params.json").read_text())
    cam = params["camera"]
    K, R_wc, t_wc = (np.asarray(cam[k]) for k in ("K", "R_wc", "t_wc"))
    inst_cam = instance_from_params(params)
    from hoi.instance import HOIInstance

    world = HOIInstance.from_json(meta["instance"])
    expect = world.in_frame(R_wc, t_wc)
    np.testing.assert_allclose(inst_cam.pose, expect.pose, atol=1e-9)
    np.testing.assert_allclose(inst_cam.t_hoi, expect.t_hoi, atol=1e-9)
    R_obj, t_obj = inst_cam.object_pose()
    np.testing.assert_allclose(R_obj, params["object"]["R"], atol=1e-9)
    # The object, posed from params.json alone, projects inside the amodal mask written to disk.
    tpl = make_default_object(params["object"]["name"])
    pts = trimesh.sample.sample_surface(tpl.mesh, 500, seed=0)[0] @ R_obj.T + t_obj
    uv = pts[:, :2] / pts[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    full = cv2.imread(str(folder / "k00_object_mask_full.png"), cv2.IMREAD_GRAYSCALE)
    full = cv2.dilate(full, np.ones((3, 3), np.uint8)) > 127  # 1-px tolerance at 64×48
    H, W = full.shape
    px = np.clip(np.floor(uv).astype(int), 0, [W - 1, H - 1])
    assert full[px[:, 1], px[:, 0]].mean() > 0.97
    assert full.mean() < 0.5  # and the mask is not trivially everything
    # Depth + K + params pose give back the object-coordinate map (template frame).
    depth = read_exr(folder / "k00_depth.exr")
    coords = read_exr(folder / "k00_object_coords.exr")
    vis = cv2.imread(str(folder / "k00_object_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    ys, xs = np.nonzero(vis)
    assert len(ys) > 0
    z = depth[ys, xs]
    cam_pts = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], axis=1)
    np.testing.assert_allclose((cam_pts - t_obj) @ R_obj, coords[ys, xs], atol=5e-3)
    assert np.abs(tpl.mesh.nearest.signed_distance(coords[ys, xs])).max() < 5e-3
    # 2-D joints: the pelvis projects where the camera-frame pelvis does.
    p = np.asarray(params["t_hoi"])
    np.testing.assert_allclose(params["joints_2d"][0], p[:2] / p[2] * np.diag(K)[:2] + K[:2, 2], atol=1e-6)
    assert len(params["body25_2d"]) == 25 and 0.3 <= params["visible_ratio"] <= 1.0


def test_official_layout_and_rerender_dataset(full_run, tmp_path):
    render_dataset(_cfg(tmp_path / "off", "layout=official", "instances=1"), progress=False)
    files = sorted((tmp_path / "off" / "rendered_images").rglob("k00_*"))
    assert {f.name for f in files} == {
        "k00_hoi_color.jpg",
        "k00_person_mask.jpg",
        "k00_object_mask.jpg",
        "k00_params.json",
    }
    official = json.loads(next(f for f in files if f.suffix == ".json").read_text())
    assert len(official["smplh_params"]["pose"]) == 72 and np.asarray(official["object_RT"]["R"]).shape == (
        3,
        3,
    )
    # The mirror reads back (hoi.datasets.suite.OfficialAugDataset) as the suite view it came from.
    from hoi.datasets.suite import OfficialAugDataset, SuiteDataset

    (key, view), *_ = OfficialAugDataset(tmp_path / "off").items()
    mirror = OfficialAugDataset(tmp_path / "off").view(key, view)
    suite = SuiteDataset(tmp_path / "off").view("000000", view)
    np.testing.assert_allclose(mirror.instance.pose, suite.instance.pose, atol=1e-9)
    np.testing.assert_allclose(mirror.instance.t_hoi, suite.instance.t_hoi, atol=1e-12)
    for got, want in zip(mirror.instance.object_pose(), suite.instance.object_pose(), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-9)
    np.testing.assert_allclose(mirror.K, suite.K, atol=1e-12)
    assert mirror.instance.object_name == suite.instance.object_name
    np.testing.assert_allclose(mirror.object_box, suite.object_box, atol=1)  # JPEG masks: ±1 px
    # Re-render a dataset this suite wrote: same instances, new views.
    again = render_dataset(
        _cfg(tmp_path / "again", "source=dataset", f"root={full_run}", "seed=5"), progress=False
    )
    assert again["instances"] == 3
    a = json.loads((full_run / "000001" / "instance.json").read_text())["instance"]
    b = json.loads((tmp_path / "again" / "000001" / "instance.json").read_text())["instance"]
    assert a["pose"] == b["pose"] and a["object_name"] == b["object_name"]


def test_behave_and_intercap_fixtures_render(tmp_path):
    models = tmp_path / "models"
    write_fake_smplh(models, seed=0, gender="male")
    write_fake_smplx(models, seed=0, gender="neutral")
    behave = write_behave_fixture(tmp_path / "B")
    s = render_dataset(_cfg(tmp_path / "ob", "source=behave", f"root={behave}", "body=smplh", f"body_model_dir={models}",
                            "visibility_filter=false"), progress=False)  # fmt: skip
    assert s["instances"] == 2 and s["views"] == 4
    params = json.loads(next((tmp_path / "ob").glob("*/k00_params.json")).read_text())
    assert params["body_model"] == "smplh" and params["object"]["name"] == "chairwood"
    _rerender_behave_dataset_gets_its_own_meshes(tmp_path, behave, models)
    intercap = write_intercap_fixture(tmp_path / "I")
    s = render_dataset(_cfg(tmp_path / "oi", "source=intercap", f"root={intercap}", "body=smplx", f"body_model_dir={models}",
                            "visibility_filter=false"), progress=False)  # fmt: skip
    assert s["instances"] == 2


def test_bad_inputs_give_clear_errors_and_no_partial_instance(tmp_path):
    with pytest.raises(ConfigError, match="source: 'flickr' is not one of"):
        _cfg(tmp_path, "source=flickr")
    with pytest.raises(FileNotFoundError, match="backgrounds"):
        render_dataset(_cfg(tmp_path / "o1", f"background_dir={tmp_path / 'backgrounds'}"), progress=False)
    models = tmp_path / "models"
    write_fake_smplh(models, seed=0, gender="male")
    # A corrupt fit file: the error names it, and no instance folder is left behind.
    behave = write_behave_fixture(tmp_path / "B")
    fit = next(behave.rglob("person_fit.pkl"))
    fit.write_bytes(fit.read_bytes()[:20])
    out = tmp_path / "o2"
    with pytest.raises(ValueError, match="person_fit.pkl"):
        render_dataset(
            _cfg(out, "source=behave", f"root={behave}", "body=smplh", f"body_model_dir={models}"),
            progress=False,
        )
    assert not [p for p in out.iterdir() if p.is_dir()] if out.exists() else True
    # A missing template.
    behave2 = write_behave_fixture(tmp_path / "B2")
    for p in (behave2 / "objects" / "chairwood").glob("*.ply"):
        p.unlink()
    with pytest.raises((FileNotFoundError, ValueError), match="chairwood"):
        render_dataset(
            _cfg(
                tmp_path / "o3", "source=behave", f"root={behave2}", "body=smplh", f"body_model_dir={models}"
            ),
            progress=False,
        )
    with pytest.raises(ValueError, match="needs --root"):
        render_dataset(_cfg(tmp_path / "o4", "source=behave"), progress=False)


def test_objects_resting_on_the_floor_render_the_same_bytes_every_time(tmp_path):
    # A pushed bin stands exactly on the floor plane. Drawn there, the floor z-fights with the bin's base
    # and the tie resolves differently from render to render (a few pixels' colour changed between runs).
    from render.instance_render import InstanceRenderer

    over = ["instances=1", "views=4", "resolution=[96,72]", "seed=7", "contact_sheet=false"]
    over += ["synthetic.interactions=[push]", "synthetic.objects=[trashbin]", f"out={tmp_path}"]
    worker = InstanceRenderer(load_config(RenderConfig, None, over))
    worker.scene_log = []
    worker.render(next(iter(worker.source.keys())), tmp_path)
    for scene in worker.scene_log:
        assert scene.object.vertices[:, 1].min() == pytest.approx(scene.floor_y, abs=1e-9)
        first = worker.renderer.render(scene).color
        for _ in range(5):
            assert np.array_equal(worker.renderer.render(scene).color, first)


def _rerender_behave_dataset_gets_its_own_meshes(tmp_path: Path, behave: Path, models: Path) -> None:
    """`--source dataset` on a BEHAVE-derived dataset renders (and fits) the BEHAVE scan, not a stand-in."""
    from dataset_fixtures import BEHAVE_TEMPLATE_FILE

    from hoi.anchors import AnchorConfig
    from hoi.body import build_body_model
    from hoi.latent_build import LatentBuildConfig, latent_from_dataset
    from hoi.templates import TemplateLibrary

    scan = load_object_mesh(behave / "objects" / "chairwood" / BEHAVE_TEMPLATE_FILE["chairwood"])
    again = tmp_path / "again"
    s = render_dataset(_cfg(again, "source=dataset", f"root={tmp_path / 'ob'}", "body=smplh",
                            f"body_model_dir={models}", "visibility_filter=false", "seed=3"), progress=False)  # fmt: skip
    assert s["instances"] == 2
    lib = TemplateLibrary.load(again)
    assert lib.records["chairwood"].kind == "mesh" and lib.records["chairwood"].path.is_relative_to(again)
    np.testing.assert_array_equal(lib.get("chairwood").vertices, scan.vertices)
    # The rendered object-coordinate map lies on the scan's surface (and on no procedural chair).
    folder = next(p for p in again.iterdir() if (p / "instance.json").is_file())
    coords = read_exr(folder / "k00_object_coords.exr")
    vis = cv2.imread(str(folder / "k00_object_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    assert vis.sum() > 10
    _, dist, _ = trimesh.proximity.closest_point(scan.mesh, coords[vis])
    assert dist.max() < 5e-3
    # The latent space of the re-rendered dataset anchors on the same scan.
    body = build_body_model("smplh", model_dir=models, gender="male")
    cfg = LatentBuildConfig(k=1, anchors=AnchorConfig(body_per_part=1, object_count=4))
    space, _ = latent_from_dataset(again, body, cfg)
    idx = space.object_anchor_indices[space.label("chairwood")].numpy()
    np.testing.assert_allclose(space.object_anchors[space.label("chairwood")].numpy(), scan.vertices[idx])


def test_path_tracer_seed_is_the_recorded_view_seed(tmp_path):
    from render.instance_render import InstanceRenderer

    worker = InstanceRenderer(_cfg(tmp_path, "instances=1", "views=2", "visibility_filter=false"))
    seen = []

    class Recorder:  # stands in for a seeded renderer (render.scene.Renderer): records each view's seed
        def render(self, scene, *, seed=None):
            seen.append(seed)
            return raster.render(scene, seed=seed)

    raster, worker.renderer = worker.renderer, Recorder()
    worker.render("000000", tmp_path)
    recorded = [json.loads((tmp_path / "000000" / f"k0{v}_params.json").read_text())["seed"] for v in (0, 1)]
    assert len(set(recorded)) == 2 and seen == [r % 2**31 for r in recorded]


def test_an_instance_folder_is_flushed_once_then_published(tmp_path, monkeypatch):
    # Durability policy: no file of the private folder is fsynced on its own; the folder is flushed once
    # (one syncfs of its filesystem) before the rename, then the output folder (the rename) is flushed.
    import hoi.io.atomic as A
    import render.instance_render as P

    real_syncfs = A._syncfs()
    if real_syncfs is None:
        pytest.skip("no syncfs on this platform (the per-file fallback is tested below)")
    synced, fsynced = [], []

    def syncfs(fd: int) -> int:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        return real_syncfs(fd)

    monkeypatch.setattr(A, "_syncfs", lambda: syncfs)
    for module in (A, P):
        monkeypatch.setattr(module, "fsync_path", lambda path: fsynced.append(Path(path)))
    out = tmp_path / "o"
    out.mkdir()
    P.InstanceRenderer(_cfg(out, "instances=1", "views=2", "visibility_filter=false")).render("000000", out)
    assert synced == [str(out / ".000000.tmp")] and fsynced == [out]
    assert sorted(p.name for p in (out / "000000").iterdir()) == sorted(
        ["instance.json"] + [f"k0{v}_{kind}" for v in (0, 1) for kind in (
            "color.jpg", "person_mask.png", "object_mask.png", "object_mask_full.png", "depth.exr",
            "object_coords.exr", "params.json")]
    )  # fmt: skip


@pytest.mark.parametrize("syncfs", [None, lambda fd: -1], ids=["no syncfs", "syncfs fails"])
def test_flush_folder_falls_back_to_fsync_every_file(tmp_path, monkeypatch, syncfs):
    import hoi.io.atomic as P

    for name in ("b.exr", "a.png"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    fsynced = []
    monkeypatch.setattr(P, "_syncfs", lambda: syncfs)
    monkeypatch.setattr(P, "fsync_path", lambda path: fsynced.append(Path(path)))
    P.flush_folder(tmp_path)
    assert fsynced == [tmp_path / "a.png", tmp_path / "b.exr", tmp_path]
    fsynced.clear()
    P.flush_folder(tmp_path, [tmp_path / "b.exr"])  # only the files named, then the folder
    assert fsynced == [tmp_path / "b.exr", tmp_path]


def test_a_run_whose_views_are_all_dropped_ends_with_its_summary(tmp_path):
    out = tmp_path / "o"
    s = render_dataset(_cfg(out, "instances=1", "views=2", "min_visible_ratio=1.0", "view_redraws=1",
                            "synthetic.interactions=[sit]", "synthetic.objects=[chair]", "contact_sheet=true"),
                       progress=False)  # fmt: skip
    assert s["instances"] == 0 and s["views"] == 0 and s["dropped_views"] == 2
    assert s["instances_without_views"] == ["000000"]
    assert "min_visible_ratio=1.0" in s["warning"] and "000000" in s["warning"]
    assert read_manifest(out / "manifest.jsonl") == []  # not recorded as done
    assert (
        not (out / "000000").exists()
        and not list(out.glob(".*.tmp"))
        and not (out / "contact_sheet.png").exists()
    )


def _victims(tmp_path: Path) -> tuple[Path, Path, dict]:
    """An earlier render folder and a sibling beside it, with their contents, to check nothing moved."""
    victim = tmp_path / "out" / "victim"
    sibling = tmp_path / "out" / "sibling"
    for folder in (victim, sibling, tmp_path / "abs_target", tmp_path / "dir"):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "sentinel.txt").write_text(f"keep {folder.name}")
    snapshot = {str(p): p.read_bytes() for p in sorted(tmp_path.rglob("*")) if p.is_file()}
    return victim, sibling, snapshot


@pytest.mark.parametrize("form", [".", "..", "absolute", "../../dir", "official instance_id"])
def test_crafted_ids_touch_nothing_outside_out(full_run, tmp_path, form):
    """Containment (docs/hardening.md): every id form leaves the folders beside (and the earlier render in) --out alone."""
    ds = tmp_path / "ds"
    ds.mkdir()
    record = json.loads((full_run / "000000" / "instance.json").read_text())
    key = {".": ".", "..": "..", "absolute": str(tmp_path / "abs_target"), "../../dir": "../../dir"}.get(
        form, "000000"
    )
    if form == "official instance_id":
        record["instance"]["instance_id"] = "../../../../elsewhere/x_1_2"
    for folder in (ds, ds / "000000"):
        folder.mkdir(exist_ok=True)
        (folder / "instance.json").write_text(json.dumps(record))
    (ds / "manifest.jsonl").write_text(json.dumps({"instance_id": key}) + "\n")
    victim, _, before = _victims(tmp_path)
    with pytest.raises(ValueError, match="not a plain name"):
        render_dataset(_cfg(victim, "source=dataset", f"root={ds}", "instances=1", "views=1", "layout=both"),
                       progress=False)  # fmt: skip
    after = {str(p): p.read_bytes() for p in sorted(tmp_path.rglob("*")) if p.is_file()}
    assert after == before  # nothing written, deleted or replaced anywhere
    assert not (tmp_path / "elsewhere").exists()


def test_resume_with_other_settings_is_refused_naming_the_keys(tmp_path):
    out = tmp_path / "r"
    render_dataset(_cfg(out, "instances=1", "views=1", "seed=0"), progress=False)
    config = (out / "config.yaml").read_bytes()
    for _ in ("fingerprint", "legacy config.yaml"):
        with pytest.raises(ValueError, match=r"other settings: resolution .*seed \(0 there, 7 now\)"):
            render_dataset(
                _cfg(out, "instances=2", "views=1", "seed=7", "resolution=[96,72]"), progress=False
            )
        assert (out / "config.yaml").read_bytes() == config and not (out / "000001").exists()
        # Then as a folder written before run.json: its config.yaml decides.
        (out / "run.json").unlink(missing_ok=True)
    # The same settings resume (and may extend the instance count).
    s = render_dataset(_cfg(out, "instances=2", "views=1", "seed=0"), progress=False)
    assert s["skipped"] == 1 and s["new_instances"] == 1


def test_out_inside_or_equal_to_root_is_refused(full_run, tmp_path):
    before = {str(p): p.read_bytes() for p in sorted(full_run.rglob("*")) if p.is_file()}
    for out in (full_run, full_run / "again", tmp_path / "x" / ".."):
        with pytest.raises(ValueError, match="out: "):
            root = full_run if out != tmp_path / "x" / ".." else tmp_path / "x"
            (tmp_path / "x").mkdir(exist_ok=True)
            render_dataset(_cfg(out, "source=dataset", f"root={root}"), progress=False)
    assert {str(p): p.read_bytes() for p in sorted(full_run.rglob("*")) if p.is_file()} == before
