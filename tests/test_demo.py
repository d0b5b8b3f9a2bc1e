"""The demo's fixed camera rig and its honesty: test instances, seeds and views never reach training or the
latent fit (checked on the folders the demo's data stages actually write, at tiny sizes)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hoi.config import ConfigError, load_config
from render.cameras import kinect_intrinsics
from render.rig import RigConfig, rig_anchor, rig_cameras

W, H = 128, 96


def _centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -R.T @ t


def test_rig_extrinsics_are_fixed_relative_to_the_floor_anchor():
    # A known transform: moving the HOI on the floor moves every camera by the same floor shift, and
    # leaves the orientations unchanged.
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, 0.0, -0.3], [0.3, 1.8, 0.3], size=(200, 3))
    K = kinect_intrinsics(W, H)
    cfg = RigConfig()
    base = rig_cameras(pts, K, W, H, cfg)
    shift = np.array([0.7, 0.0, -1.1])
    moved = rig_cameras(pts + shift, K, W, H, cfg)
    assert len(base) == 4
    for a, b in zip(base, moved, strict=True):
        np.testing.assert_allclose(a.R_wc, b.R_wc, atol=1e-12)
        np.testing.assert_allclose(_centre(b.R_wc, b.t_wc) - _centre(a.R_wc, a.t_wc), shift, atol=1e-12)
    for k, cam in enumerate(base):
        c = _centre(cam.R_wc, cam.t_wc) - rig_anchor(pts)
        assert c[1] == pytest.approx(cfg.height_m)
        assert np.hypot(c[0], c[2]) == pytest.approx(cfg.distance_m)
        az = np.rad2deg(np.arctan2(c[0], c[2])) % 360.0
        assert az == pytest.approx((cfg.azimuths_deg[k] + cfg.azimuth_offset_deg) % 360.0)
        uv, z = cam.project(pts)  # a standing person, 1.8 m tall, fits the frame of every camera
        assert (z > 0).all() and (uv >= 0).all() and (uv[:, 0] < W).all() and (uv[:, 1] < H).all()
        assert np.isfinite(cam.K).all() and np.allclose(cam.K, K)


def test_rig_needs_enough_cameras_and_free_fingerprints_are_unchanged():
    from render.config import RenderConfig
    from render.instance_render import InstanceRenderer
    from render.run_folder import fingerprint

    free = load_config(RenderConfig, None, [])
    assert not any(k.startswith("cameras.rig") or k == "cameras.mode" for k in fingerprint(free))
    rig = load_config(RenderConfig, None, ["cameras.mode=rig", "views=4"])
    assert fingerprint(rig)["cameras.mode"] == "rig" and "cameras.rig.distance_m" in fingerprint(rig)
    with pytest.raises(ValueError, match="set --views 4"):
        InstanceRenderer(load_config(RenderConfig, None, ["cameras.mode=rig", "views=5"]))


@pytest.fixture(scope="module")
def demo_data(tmp_path_factory):
    """The demo's data and latent stages at tiny sizes."""
    from train.demo.config import DemoConfig
    from train.demo.run import run_demo

    out = tmp_path_factory.mktemp("demo")
    cfg = DemoConfig(
        out=out, train_instances=2, test_instances=2, test_first_instance=500_000, objects=("boxsmall",),
        resolution=(W, H), pathtrace_spp=2, aug_views=2, render_workers=1, latent_k=1, progress=False,
    )  # fmt: skip
    run_demo(cfg, stages=("render_train", "render_test", "render_augmented", "latent"))
    return cfg


def _views(folder: Path) -> dict:
    """{(instance id, view): ViewAnnotation} of a suite folder, and its instances."""
    from hoi.datasets.suite import SuiteDataset

    ds = SuiteDataset(folder)
    return ds, {(k, v): ds.view(k, v) for k in ds.instance_ids() for v in ds.views(k)}


def test_demo_sets_are_disjoint_and_the_latent_space_saw_train_only(demo_data):
    from hoi.body import build_body_model
    from hoi.latent import LatentSpace
    from hoi.latent_build import LatentBuildConfig, build_latent_space
    from train.demo.config import demo_paths
    from train.demo.stages import train_data_specs

    p = demo_paths(demo_data)
    train, train_views = _views(p["captured_train"])
    test, test_views = _views(p["captured_test"])
    aug, aug_views = _views(p["augmented"])
    train_ids, test_ids, aug_ids = train.instance_ids(), test.instance_ids(), aug.instance_ids()
    assert len(train_ids) == 2 and len(test_ids) == 2
    # Instances: ids and per-instance seeds of the test set appear nowhere else.
    assert not set(test_ids) & (set(train_ids) | set(aug_ids))
    assert aug_ids == train_ids
    seeds = lambda ds: {ds.instance(k).seed for k in ds.instance_ids()}  # noqa: E731
    assert not seeds(test) & (seeds(train) | seeds(aug))
    assert seeds(aug) == seeds(train)
    # The augmented set re-renders the train instances (same bodies and object poses), from its own views.
    for k in aug_ids:
        a, b = aug.instance(k), train.instance(k)
        np.testing.assert_allclose(a.pose, b.pose)
        np.testing.assert_allclose(a.t_rel, b.t_rel)
    view_seeds = lambda views: {a.seed for a in views.values()}  # noqa: E731
    assert not view_seeds(test_views) & (view_seeds(train_views) | view_seeds(aug_views))
    # The trainer's sources and split files: no test folder, every train instance in 'train'.
    for name in ("captured", "augmented"):
        assert not any(str(p["captured_test"]) in spec for spec in train_data_specs(demo_data, name))
    for folder, ids, split in ((p["captured_train"], train_ids, "train"), (p["augmented"], aug_ids, "train"),
                               (p["captured_test"], test_ids, "test")):  # fmt: skip
        recorded = json.loads((folder / "split.json").read_text())
        assert sorted(recorded[split]) == ids and not recorded["test" if split == "train" else "train"]
    # The latent fit: the recorded ids are the train ids, and refitting on them (not on train + test)
    # reproduces the saved space.
    record = json.loads(p["latent_record"].read_text())
    assert record["instance_ids"] == train_ids
    saved = LatentSpace.load(p["latent"])
    body = build_body_model("anny")
    cfg = LatentBuildConfig(k=demo_data.latent_k)
    tpl = train.templates().subset(["boxsmall"])
    refit, _ = build_latent_space([train.instance(k) for k in train_ids], body, tpl, cfg)
    np.testing.assert_allclose(refit.mean.numpy(), saved.mean.numpy(), atol=1e-9)
    leaky, _ = build_latent_space([*(train.instance(k) for k in train_ids), *(test.instance(k) for k in test_ids)],
                                  body, tpl, cfg)  # fmt: skip
    assert not np.allclose(leaky.mean.numpy(), saved.mean.numpy(), atol=1e-6)


def test_captured_sets_use_the_fixed_rig(demo_data):
    from train.demo.config import demo_paths

    p = demo_paths(demo_data)
    cams: dict[int, list[np.ndarray]] = {}
    for folder in (p["captured_train"], p["captured_test"]):
        ds, views = _views(folder)
        for k in ds.instance_ids():
            assert ds.views(k) == [0, 1, 2, 3]  # a fixed rig keeps all four views
        for (_, v), a in views.items():
            cams.setdefault(v, []).append(a.R_wc)
            assert _centre(a.R_wc, a.t_wc)[1] == pytest.approx(RigConfig().height_m)
            assert 0.0 <= a.visible_ratio <= 1.0
            uv = a.joints_2d  # the person is inside the frame of every camera
            assert (uv >= 0).all() and (uv[:, 0] < a.width).all() and (uv[:, 1] < a.height).all()
    for Rs in cams.values():  # the same orientation for every instance, train and test
        for R in Rs[1:]:
            np.testing.assert_allclose(R, Rs[0], atol=1e-9)


def test_rig_views_are_deterministic(demo_data, tmp_path):
    from render.instance_render import InstanceRenderer
    from train.demo.config import demo_paths
    from train.demo.stages import render_config

    p = demo_paths(demo_data)
    rcfg = render_config(demo_data, "captured_test")
    key = sorted(x.name for x in p["captured_test"].iterdir() if x.is_dir())[0]
    InstanceRenderer(rcfg).render(key, tmp_path)
    for v in range(4):
        name = f"k{v:02d}_params.json"
        assert (tmp_path / key / name).read_bytes() == (p["captured_test"] / key / name).read_bytes()


def test_demo_refuses_a_folder_with_other_settings(demo_data):
    from dataclasses import replace

    from train.demo.run import run_demo

    with pytest.raises(ConfigError, match="train_instances"):
        run_demo(replace(demo_data, train_instances=3), stages=())


def test_recipes_keep_their_switches_over_the_demo_weights():
    """Each ablation's switch wins over the demo's post-optimisation overrides (the full config raises
    w_offset well above the YAML's 1)."""
    from train.demo.config import RECIPES, load_demo_config
    from train.demo.stages import recipe_postopt_config
    from train.eval.evaluate import postopt_config

    cfg = load_demo_config()
    w_off = float(next(o for o in cfg.postopt_overrides if o.startswith("w_offset=")).split("=")[1])
    assert w_off > 1
    got = {name: recipe_postopt_config(cfg, name) for name in RECIPES}
    assert got["none"] is None
    assert got["offset_only"].w_coor == 0 and got["offset_only"].w_offset == w_off
    assert got["2d3d_only"].w_offset == 0 and got["2d3d_only"].w_coor > 0
    assert got["paper"].w_offset == w_off and got["paper"].w_coor > 0 and not got["paper"].silhouette
    assert got["paper_silhouette"].silhouette and got["paper_silhouette"].w_offset == w_off
    release = postopt_config("release")  # its own weights, the demo's steps
    assert got["release"].recipe == "release" and got["release"].lr == release.lr
    assert got["release"].w_keypoints == release.w_keypoints
    for name, pcfg in got.items():
        if pcfg is not None:
            assert pcfg.steps == cfg.postopt_steps and (pcfg.lr == 0.05 or name == "release"), name


@pytest.mark.e2e
def test_quick_demo_runs_every_stage_and_writes_every_file(tmp_path, capsys):
    """`invoke demo --quick` end to end: every stage runs and every file is written (the comparisons are
    not meaningful at this size, so only their presence and form are checked). `invoke test --fast` skips it."""
    from train.demo.config import STAGES, load_demo_config
    from train.demo.run import run_demo

    out = tmp_path / "demo"
    results = run_demo(load_demo_config(quick=True, overrides=[f"out={out}"]))
    names = {
        "postopt_vs_none_smpl",
        "postopt_vs_none_object",
        "both_vs_offset_only",
        "both_vs_2d3d_only",
        "augmented_vs_real_only_smpl",
        "augmented_vs_real_only_object",
        "silhouette_vs_paper_object",
        "augmented_vs_real_only_smpl_mode",
        "augmented_vs_real_only_object_mode",
    }
    assert {c["name"] for c in results["comparisons"]} == names
    for c in results["comparisons"]:
        assert set(c) >= {"name", "metric", "baseline", "ours", "holds"}
        assert np.isfinite(c["baseline"]) and np.isfinite(c["ours"]), c
        assert c["holds"] == (c["ours"] < c["baseline"])
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["comparisons"] == results["comparisons"]
    assert on_disk["wall_s"] > 0 and on_disk["peak_rss_mb"] > 0
    for name in STAGES:
        assert (out / "stages" / f"{name}.json").is_file(), name
    html = (out / "report.html").read_text()
    assert "<canvas" in html or "<img" in html
    # Predicted observations (quick.yaml): the coordinate network trained beside the models, its files beside
    # the test views and their PnP error, the detector's error; both in results.json and on the page.
    obs = on_disk["observations"]
    assert obs["kind"] == "predicted" and obs["correspondences"]["all"]["views"] == 8
    assert obs["keypoint_detector"]["samples"] == 2
    assert (out / "coords" / "checkpoints" / "last.pt").is_file() and (out / "coords_errors.json").is_file()
    assert len(list((out / "data" / "captured_test").glob("*/k0*_epropnp.pkl"))) == 8
    assert "Coordinate network" in html and "Keypoint detector" in html
    # The evaluator's report inside: best / median / worst overlays with their meshes, and both models'
    # training curves read from their real log.jsonl (loss terms, not bookkeeping).
    for label in ("best", "median", "worst"):
        assert f"{label}: " in html, label
    assert list(out.glob("*.glb")) or list(out.glob("**/*.glb"))
    from train.report.page import curves_from_jsonl

    for name in ("captured", "augmented"):
        curves = curves_from_jsonl(out / "train" / name / "log.jsonl")
        assert "total" in curves and "loss_offset" in curves and "epoch" not in curves, sorted(curves)
    assert not any(s in html for s in ('src="http', "src='http", 'href="http'))
    # A second run resumes: every stage is skipped and the results are the same.
    again = run_demo(load_demo_config(quick=True, overrides=[f"out={out}"]))
    assert again["comparisons"] == results["comparisons"]
    # A stage marked done whose output was deleted runs again (here the report), and writes it again.
    (out / "report.html").unlink()
    marker = (out / "stages" / "report.json").stat().st_mtime_ns
    capsys.readouterr()
    rerun = run_demo(load_demo_config(quick=True, overrides=[f"out={out}"]))
    assert "report: marked done, but" in capsys.readouterr().out
    assert (out / "report.html").is_file() and (out / "stages" / "report.json").stat().st_mtime_ns != marker
    assert rerun["comparisons"] == results["comparisons"]


def test_paired_difference_is_the_mean_and_standard_error_of_per_view_differences():
    """Against numpy on made-up rows: only views both runs hold, the stage after post-optimisation where a
    row has one (else the network mode), ours − baseline."""
    from train.demo.findings import paired_difference

    rng = np.random.default_rng(0)
    base, ours, want = {}, {}, []
    for i in range(40):
        a, b = rng.uniform(2, 20, 2)
        base[f"v{i}"] = {"init": {"hoi": {"object": 99.0}}, "post": {"hoi": {"object": a}}}
        ours[f"v{i}"] = {"init": {"hoi": {"object": b}}}  # the network mode only (recipe none)
        want.append(b - a)
    base["only_base"] = {"init": {"hoi": {"object": 1.0}}}
    got = paired_difference(base, ours, "object")
    want = np.array(want)
    assert got["n"] == 40
    assert got["mean"] == pytest.approx(want.mean())
    assert got["se"] == pytest.approx(want.std(ddof=1) / np.sqrt(40))
    assert got["ours_better"] == pytest.approx((want < 0).mean())
    assert paired_difference({}, ours, "object") is None
    base["v0"]["post"]["hoi"]["object"] = float("nan")  # a view without a finite value is left out
    assert paired_difference(base, ours, "object")["n"] == 39
    one = paired_difference({"v1": base["v1"]}, ours, "object")
    assert one["n"] == 1 and one["se"] is None and one["mean"] == pytest.approx(want[1])


def test_simulated_observations_skip_the_coordinate_network(demo_data):
    """With observations: simulated the demo neither trains the coordinate network nor predicts correspondences,
    and no stage waits for their files."""
    from dataclasses import replace

    from train.demo.config import stage_outputs
    from train.demo.stages import stage_correspondences

    cfg = replace(demo_data, observations="simulated")
    assert stage_correspondences(cfg) == {"skipped": "observations: simulated"}
    assert stage_outputs(cfg, "correspondences") == []
    assert not any("coords" in str(p) for p in stage_outputs(cfg, "train"))
    assert any("coords" in str(p) for p in stage_outputs(demo_data, "train"))
