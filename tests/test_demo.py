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
    run_demo(cfg, stages=("render_train", "render_augmented", "render_validation", "render_test", "latent"))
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
    val, val_views = _views(p["validation"])
    aug, aug_views = _views(p["augmented"])
    train_ids, test_ids, aug_ids = train.instance_ids(), test.instance_ids(), aug.instance_ids()
    val_ids = val.instance_ids()
    assert len(train_ids) == 2 and len(test_ids) == 2 and len(val_ids) == demo_data.val_instances
    # Instances: ids and per-instance seeds of the test set, and of the validation set, appear nowhere else.
    assert not set(test_ids) & (set(train_ids) | set(aug_ids) | set(val_ids))
    assert not set(val_ids) & (set(train_ids) | set(aug_ids))
    assert aug_ids == train_ids
    seeds = lambda ds: {ds.instance(k).seed for k in ds.instance_ids()}  # noqa: E731
    assert not seeds(test) & (seeds(train) | seeds(aug) | seeds(val))
    assert not seeds(val) & (seeds(train) | seeds(aug))
    assert seeds(aug) == seeds(train)
    # The augmented set re-renders the train instances (same bodies and object poses), from its own views.
    for k in aug_ids:
        a, b = aug.instance(k), train.instance(k)
        np.testing.assert_allclose(a.pose, b.pose)
        np.testing.assert_allclose(a.t_rel, b.t_rel)
    view_seeds = lambda views: {a.seed for a in views.values()}  # noqa: E731
    assert not view_seeds(test_views) & (
        view_seeds(train_views) | view_seeds(aug_views) | view_seeds(val_views)
    )
    assert not view_seeds(val_views) & (view_seeds(train_views) | view_seeds(aug_views))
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
    """Each ablation's switch wins over the demo's post-optimisation overrides and the tune stage's choice
    (which raises w_offset well above the YAML's 1)."""
    from train.demo.config import RECIPES, load_demo_config
    from train.demo.stages import recipe_postopt_config
    from train.eval.evaluate import postopt_config

    cfg = load_demo_config()
    w_off = 100.0
    tuned = (f"w_offset={w_off}", "w_coor=0.3", "w_silhouette=30")
    got = {name: recipe_postopt_config(cfg, name, tuned) for name in RECIPES}
    assert got["paper"].w_coor == 0.3 and got["paper_silhouette"].w_silhouette == 30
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
    overrides = [f"out={out}", "seeds=2"]
    results = run_demo(load_demo_config(quick=True, overrides=overrides))
    names = {
        "postopt_vs_none_smpl",
        "postopt_vs_none_object",
        "both_vs_offset_only",
        "both_vs_2d3d_only",
        "augmented_vs_real_only_smpl",
        "augmented_vs_real_only_object",
        "silhouette_vs_paper_object",
        "silhouette_vs_paper_object_low_visibility",
        "silhouette_vs_paper_object_mid_visibility",
        "silhouette_vs_paper_object_high_visibility",
        "silhouette_vs_offset_only_object",
        "augmented_vs_real_only_smpl_mode",
        "augmented_vs_real_only_object_mode",
    }
    assert {c["name"] for c in results["comparisons"]} == names
    for c in results["comparisons"]:
        assert set(c) >= {
            "name",
            "metric",
            "baseline",
            "ours",
            "holds",
            "status",
            "ci95",
            "n_instances",
            "n_seeds",
        }
        assert c["holds"] == (c["status"] == "holds")
        if c["n_views"] == 0:  # a visibility bin the two quick test views miss
            assert c["status"] == "not measured" and "visibility" in c["name"], c
            continue
        assert np.isfinite(c["baseline"]) and np.isfinite(c["ours"]), c
        assert (
            c["n_seeds"] == 2
            and c["n_instances"] >= 1
            and c["ci95"][0] <= c["mean_difference"] <= c["ci95"][1]
        )
        assert c["status"] in ("holds", "not established", "reversed")
    assert results["seeds"] == 2 and results["cpu_s"] > 0 and "cores" in results["cpu"]
    # Two seeds: two trainer runs per model from different seeds, each evaluated with every recipe.
    import torch
    import yaml

    from train.demo.config import MODEL_RECIPES, eval_folder, run_folder

    cfg = load_demo_config(quick=True, overrides=overrides)
    trainer = [yaml.safe_load((run_folder(cfg, "augmented", k) / "config.yaml").read_text())["trainer"]
               for k in (0, 1)]  # fmt: skip
    assert trainer[0]["seed"] != trainer[1]["seed"]
    assert trainer[0]["drop_lr_at_step"] == round(cfg.lr_drop_at * cfg.train_steps)
    a, b = (torch.load(run_folder(cfg, "augmented", k) / "checkpoints" / "last.pt", weights_only=True)["model"]
            for k in (0, 1))  # fmt: skip
    assert any(not torch.equal(a[n], b[n]) for n in a), "the two seeds trained the same model"
    for k in (0, 1):
        for model, recipes in MODEL_RECIPES.items():
            for recipe in recipes:
                assert (eval_folder(cfg, model, recipe, k) / "summary.json").is_file(), (k, model, recipe)
    # The tune stage: its record, its evaluations on validation views only, and no test view among them
    # (the test set is rendered after it).
    tune = json.loads((out / "tune.json").read_text())
    val_ids = set(tune["validation"]["instance_ids"])
    from hoi.datasets.suite import SuiteDataset

    test_ids = set(SuiteDataset(out / "data" / "captured_test").instance_ids())
    assert val_ids and not val_ids & test_ids
    tuned_ids = {json.loads(line)["sample_id"].rsplit("/", 1)[0] for f in (out / "tune").glob("**/samples.jsonl")
                 for line in f.read_text().splitlines() if line.strip()}  # fmt: skip
    assert tuned_ids and tuned_ids <= val_ids
    assert len(tune["points"]) == 2 and tune["chosen"] in [pt["overrides"] for pt in tune["points"]]
    assert tune["chosen"] == min(tune["points"], key=lambda pt: pt["score"])["overrides"]
    # The evaluate stage ran the chosen weights.
    used = json.loads((eval_folder(cfg, "captured", "paper", 1) / "eval_config.json").read_text())["postopt"]
    for item in (*tune["chosen"], *tune["silhouette"]["chosen"]):
        key, value = item.split("=")
        assert float(used[key]) == float(value), item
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
        curves = curves_from_jsonl(run_folder(cfg, name, 0) / "log.jsonl")
        assert "total" in curves and "loss_offset" in curves and "epoch" not in curves, sorted(curves)
    assert not any(s in html for s in ('src="http', "src='http", 'href="http'))
    # A second run resumes: every stage is skipped and the results are the same.
    again = run_demo(load_demo_config(quick=True, overrides=overrides))
    assert again["comparisons"] == results["comparisons"]
    # A stage marked done whose output was deleted runs again (here the report), and writes it again.
    (out / "report.html").unlink()
    marker = (out / "stages" / "report.json").stat().st_mtime_ns
    capsys.readouterr()
    rerun = run_demo(load_demo_config(quick=True, overrides=overrides))
    assert "report: marked done, but" in capsys.readouterr().out
    assert (out / "report.html").is_file() and (out / "stages" / "report.json").stat().st_mtime_ns != marker
    assert rerun["comparisons"] == results["comparisons"]


def test_comparison_pools_seeds_and_bins_by_visibility(tmp_path):
    """A comparison over two seeds' made-up samples.jsonl: only views both runs hold, the optimised stage
    where a row has one (else the network mode), ours − baseline pooled over seeds, instances as clusters;
    a visibility bin keeps only its views."""
    from train.demo.config import DemoConfig, eval_folder
    from train.demo.findings import COMPARISONS, comparison_record

    cfg = DemoConfig(out=tmp_path, seeds=2, bootstrap_samples=500)
    rng = np.random.default_rng(0)
    want, low_vis = [], []
    for k in range(2):
        base, ours = [], []
        for i in range(6):
            for v in range(2):
                a, b, vis = *rng.uniform(2, 20, 2), (0.3 if i < 2 else 0.9)
                sid = f"{500000 + i}/k{v:02d}"
                base.append({"sample_id": sid, "visible_ratio": vis, "init": {"hoi": {"object": 99.0}},
                             "post": {"hoi": {"object": a}}})  # fmt: skip
                ours.append({"sample_id": sid, "visible_ratio": vis, "post": {"hoi": {"object": b}},
                             "init": {"hoi": {"object": 98.0}}})  # fmt: skip
                want.append(b - a)
                if vis < 0.5:
                    low_vis.append(b - a)
        base.append({"sample_id": "999/k00", "visible_ratio": 1.0, "post": {"hoi": {"object": 1.0}}})
        for (model, recipe), rows in (
            (("augmented", "paper"), base),
            (("augmented", "paper_silhouette"), ours),
        ):
            folder = eval_folder(cfg, model, recipe, k)
            folder.mkdir(parents=True)
            (folder / "samples.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    got = comparison_record("silhouette_vs_paper_object", COMPARISONS["silhouette_vs_paper_object"], cfg)
    assert got["n_views"] == 24 and got["n_seeds"] == 2 and got["n_instances"] == 6
    assert got["mean_difference"] == pytest.approx(np.mean(want))
    assert got["ours"] - got["baseline"] == pytest.approx(np.mean(want))
    assert got["per_seed"] == pytest.approx([np.mean(want[:12]), np.mean(want[12:])])
    lo, hi = got["ci95"]
    assert lo < np.mean(want) < hi and got["holds"] == (got["status"] == "holds")
    low = comparison_record(
        "silhouette_vs_paper_object_low_visibility",
        COMPARISONS["silhouette_vs_paper_object_low_visibility"],
        cfg,
    )
    assert low["n_views"] == 8 and low["n_instances"] == 2
    assert low["mean_difference"] == pytest.approx(np.mean(low_vis))
    mid = comparison_record(
        "silhouette_vs_paper_object_mid_visibility",
        COMPARISONS["silhouette_vs_paper_object_mid_visibility"],
        cfg,
    )
    assert mid["status"] == "not measured" and mid["baseline"] is None and not mid["holds"]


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
