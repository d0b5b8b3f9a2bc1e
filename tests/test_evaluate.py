"""The evaluator (train/eval/evaluate.py): GT meshes and metrics against independent computations, per-sample
JSONL and its resume, the summary tables, the recipes end to end, loading a run's checkpoint."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch
from conftest import needs_reference_demo
from eval_fixtures import (
    assert_at_sampling_floor,
    behave_setup,
    intercap_setup,
    make_tiny_setup,
    save_run_checkpoint,
    tiny_run_config,
)
from scipy.spatial.distance import cdist

from hoi.datasets.masks import read_mask
from hoi.metrics import sample_surface
from train.eval.evaluate import EvalConfig, evaluate, evaluate_main, postopt_config, suite_samples
from train.eval.observations import SimulationConfig
from train.eval.results import SAMPLES_FILE, SUMMARY_FILE, summarise

FAST = dict(crop_size=64, chamfer_samples=1500, batch_size=3)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return make_tiny_setup(tmp_path_factory.mktemp("evaluate"))


class _GTModel(torch.nn.Module):
    """Predicts the GT of each sample (looked up by its crop centre): the evaluator must score it ≈ 0."""

    def __init__(self, model, samples):
        super().__init__()
        self.body, self.object_names = model.body, model.object_names
        self.gt = {tuple(s.inputs["box_center"].tolist()): s for s in samples}

    def predict(self, batch):
        rows = [self.gt[tuple(c.tolist())] for c in batch["box_center"]]
        f = lambda a: torch.tensor(np.stack(a), dtype=torch.float32)  # noqa: E731
        out = {"vertices": f([s.gt_human for s in rows])}
        poses = [s.instance.object_pose() for s in rows]
        out["R_obj"], out["t_obj"] = f([p[0] for p in poses]), f([p[1] for p in poses])
        return out


def test_gt_prediction_scores_near_zero_and_metric_is_brute_force(setup, tmp_path):
    cfg = EvalConfig(recipe="none", **{**FAST, "chamfer_samples": 10_000})
    samples = list(suite_samples(setup["dataset"], setup["model"].body, setup["model"].object_names, cfg))
    assert len(samples) == 4 and samples[0].sample_id.endswith("/k00")
    s = samples[0]
    # GT meshes: the body posed by the camera-frame instance, the template under the GT pose.
    from hoi.instance import pose_body

    np.testing.assert_allclose(s.gt_human, pose_body(setup["model"].body, s.instance).vertices)
    R, t = s.instance.object_pose()
    np.testing.assert_allclose(s.gt_object, s.object_vertices @ R.T + t)
    summary = evaluate(_GTModel(setup["model"], samples), None, cfg, samples=samples, out=tmp_path)
    rows = [json.loads(x) for x in (tmp_path / SAMPLES_FILE).read_text().splitlines()]
    assert len(rows) == 4 and summary["samples"] == 4
    for r in rows:  # identical meshes: only the sampling floor remains (≈ 1.5 cm on a body at 10k points)
        for align in ("hoi", "none"):
            assert r["init"][align]["human"] < 2.0 and r["init"][align]["object"] < 1.2, r
    # The Chamfer value against a brute-force (dense distance matrix) computation on the same samples.
    from train.eval.evaluate import _chamfer

    faces = setup["model"].body.faces.numpy()
    shifted = s.gt_object + np.array([0.03, 0.0, 0.0])
    got = _chamfer(s.gt_human, shifted, s, faces, replace(cfg, chamfer_samples=800))["none"]["object"]
    a = sample_surface(shifted, s.object_faces, 800, 7 + 2)
    b = sample_surface(s.gt_object, s.object_faces, 800, 7 + 3)
    d = cdist(a, b)
    assert got == pytest.approx(100 * (d.min(axis=1).mean() + d.min(axis=0).mean()), rel=1e-9)


def test_summary_tables():
    def row(sid, obj, vis, h, o):
        c = {"hoi": {"human": h, "object": o}, "none": {"human": 2 * h, "object": 2 * o}}
        return {"sample_id": sid, "object": obj, "visible_ratio": vis, "init": c,
                "seconds": {"inference": 0.1, "postopt": 1.0, "silhouette": 0.0}}  # fmt: skip

    rows = [row("a", "box", 0.9, 1.0, 4.0), row("b", "box", 0.1, 3.0, 8.0), row("c", "ball", 0.5, 5.0, 6.0)]
    s = summarise(rows, 0.3)
    assert s["all"]["init"]["hoi"]["human"]["mean"] == pytest.approx(3.0)
    assert s["all"]["init"]["hoi"]["human"]["std"] == pytest.approx(np.std([1.0, 3.0, 5.0]))
    assert s["visible>0.3"]["init"]["none"]["object"]["mean"] == pytest.approx(10.0)
    assert s["per_object"]["box"]["init"]["hoi"]["object"]["mean"] == pytest.approx(6.0)
    assert s["seconds_per_image"]["postopt"] == pytest.approx(1.0)
    # The printed table follows the threshold of the summary (one row per subset at the mode).
    from train.eval.results import format_summary

    lines = format_summary(summarise(rows, 0.5)).splitlines()
    assert [line.split()[0] for line in lines[1:3]] == ["all", "visible>0.5"]
    assert lines[2].split()[2] == "1.00"  # only sample a (ratio 0.9) is above 0.5


def test_evaluate_recipe_resumes(setup, tmp_path):
    """A paper-recipe run (short schedule) writes one row per sample with both stages; a killed run (torn
    last line) resumes: finished rows are kept as they are and only the missing samples are computed."""
    pcfg = replace(postopt_config("paper"), stages=1, steps=3)
    cfg = EvalConfig(recipe="paper", postopt=pcfg, simulation=SimulationConfig(seed=2), **FAST)
    summary = evaluate(setup["model"], setup["data"], cfg, out=tmp_path)
    lines = (tmp_path / SAMPLES_FILE).read_text().splitlines()
    assert len(lines) == 4
    first = json.loads(lines[0])
    assert set(first) >= {"init", "post", "seconds", "visible_ratio", "object"}
    assert first["postopt_steps"] == 3 and first["seconds"]["postopt"] > 0
    assert summary["all"]["post"]["hoi"]["object"]["n"] == 4
    assert json.loads((tmp_path / SUMMARY_FILE).read_text())["samples"] == 4
    # Kill mid-write: two rows and half of the third remain.
    (tmp_path / SAMPLES_FILE).write_text(lines[0] + "\n" + lines[1] + "\n" + lines[2][:20])
    again = evaluate(setup["model"], setup["data"], cfg, out=tmp_path)
    lines2 = (tmp_path / SAMPLES_FILE).read_text().splitlines()
    assert len(lines2) == 4 and lines2[:2] == lines[:2]
    assert [json.loads(x)["sample_id"] for x in lines2] == [json.loads(x)["sample_id"] for x in lines]
    # The recomputed rows are those of the uninterrupted run although their batch differs (seeded
    # per sample; 3 steps stay short of the batch-level early stop). Float noise only (seen: ≤ 3e-5):
    # BLAS results and Adam's eps against the 1/B-scaled gradients depend on the batch size; another
    # seed or sample would move a Chamfer value by percents.
    for old, new in zip(lines[2:], lines2[2:], strict=True):
        a, b = json.loads(old), json.loads(new)
        for stage in ("init", "post"):
            for align in ("hoi", "none"):
                for part in ("human", "object"):
                    assert b[stage][align][part] == pytest.approx(a[stage][align][part], rel=1e-3), (
                        stage,
                        a,
                        b,
                    )
    assert again["samples"] == 4
    with pytest.raises(ValueError, match="other settings"):
        evaluate(setup["model"], setup["data"], replace(cfg, recipe="none"), out=tmp_path)


def test_real_observations_are_the_files_beside_each_view_and_the_summary_names_the_terms(setup, tmp_path):
    """Real observations read k<view>_keypoints.json beside each view (written here from the GT BODY_25
    projection): the post-optimisation reads those values, and with --without correspondences the summary
    lists the keypoint term and no 2D–3D term; simulated ones with --without keypoints the reverse."""
    import shutil

    from hoi.datasets.suite import SuiteDataset
    from train.eval.keypoints import write_openpose_json

    data = tmp_path / "data"
    shutil.copytree(setup["data"], data)
    ds = SuiteDataset(data)
    written = {}
    for key in ds.instance_ids():
        for view in ds.views(key):
            b25 = ds.view(key, view).body25_2d  # NaN where unknown: confidence 0 there
            seen = np.isfinite(b25).all(axis=1, keepdims=True)
            kp = np.where(seen, np.concatenate([b25, np.ones((25, 1))], axis=1), 0.0)
            write_openpose_json(ds.view_path(key, view, "params").parent / f"k{view:02d}_keypoints.json", kp)
            written[f"{key}/k{view:02d}"] = kp
    pcfg = replace(postopt_config("paper"), stages=1, steps=2)
    real = EvalConfig(recipe="paper", postopt=pcfg, observations="real", without=("correspondences",), **FAST)
    samples = list(suite_samples(ds, setup["model"].body, setup["model"].object_names, real))
    for s in samples:
        np.testing.assert_allclose(s.observations.keypoints[0].numpy(), written[s.sample_id], atol=1e-3)
        assert s.observations.x2d is None
    summary = evaluate(setup["model"], data, real, out=tmp_path / "real")
    assert summary["postopt_terms"] == ["offset", "keypoints", "theta_post", "gamma_post"]
    assert (summary["observations"], summary["without"]) == ("real", ["correspondences"])
    sim = replace(real, observations="simulated", without=("keypoints",))
    summary = evaluate(setup["model"], data, sim, out=tmp_path / "sim")
    assert summary["postopt_terms"] == ["offset", "coor", "theta_post", "gamma_post"]
    with pytest.raises(ValueError, match="eval.without: unknown"):
        EvalConfig(without=("masks",))


def test_wrong_object_name_is_reported(setup):
    cfg = EvalConfig(recipe="none", **FAST)
    with pytest.raises(KeyError, match="is not in the model's"):
        next(suite_samples(setup["dataset"], setup["model"].body, ("chairwood",), cfg))


def test_evaluate_main_loads_a_run(setup, tmp_path):
    from hoi.config import save_config
    from train.fit.checkpoints import CHECKPOINT_FORMAT, save_checkpoint
    from train.fit.run import TrainRunConfig

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    cfg = TrainRunConfig(model=setup["model_cfg"], latent=setup["latent"], body="anny")
    cfg = replace(cfg, data=replace(cfg.data, crop=replace(cfg.data.crop, size=64)))
    save_config(cfg, run / "config.yaml")
    save_checkpoint(
        run / "checkpoints" / "last.pt",
        {"format_version": CHECKPOINT_FORMAT, "model": setup["model"].state_dict()},
    )
    summary = evaluate_main(run / "checkpoints" / "last.pt", f"suite:{setup['data']}", recipe="none", limit=2)
    assert summary["samples"] == 2
    assert (run / "eval" / "none" / SAMPLES_FILE).is_file()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate_main(run / "missing.pt", setup["data"], recipe="none")


def test_a_checkpoint_evaluates_by_the_run_config_it_stores(setup, tmp_path):
    """The trainer stores the run config in every checkpoint: the evaluator reads that one, so a run whose
    config.yaml was damaged, rewritten for another model, or deleted still evaluates its checkpoints."""
    from hoi.config import ConfigError, save_config
    from train.eval.checkpoint import run_config

    run = tmp_path / "run"
    cfg = tiny_run_config(setup)
    # written as the trainer writes every checkpoint (its configs, mix and RNG states beside the weights)
    ckpt = save_run_checkpoint(run / "checkpoints" / "best.pt", setup["model"], cfg)
    (run / "config.yaml").write_text("model: {backbone: [unclosed\n")
    summary = evaluate_main(ckpt, f"suite:{setup['data']}", recipe="none", limit=1)
    assert summary["samples"] == 1 and (run / "eval" / "none" / SAMPLES_FILE).is_file()
    save_config(replace(cfg, model=replace(cfg.model, head_hidden=64)), run / "config.yaml")  # would not fit
    assert run_config(ckpt) == cfg
    (run / "config.yaml").unlink()
    assert run_config(ckpt) == cfg
    # a stored config that is damaged is an error naming the checkpoint and the key
    with pytest.raises(ConfigError, match=r"best\.pt: run_config: model\.nope"):
        run_config(ckpt, {"run_config": json.dumps({"model": {"nope": 1}})})
    with pytest.raises(ValueError, match="run_config is not JSON"):
        run_config(ckpt, {"run_config": "{oops"})


# --- BEHAVE's test split -------------------------------------------------------------------------------------


def test_behave_test_split_reads_the_fits_the_derived_files_and_lists_what_is_missing(tmp_path):
    """On a BEHAVE root with StackFLOW's derived files for one frame: every Kinect of that frame is a sample
    (GT from the fit meshes in the camera frame, equal to the template under the fit's pose; the visible
    ratio from the masks); the frame without derived files is listed with the reason, not dropped; the
    evaluation runs end to end and its summary counts it."""
    import cv2
    from dataset_fixtures import BEHAVE_FRAMES

    from hoi.datasets.behave import BehaveDataset
    from train.eval.behave_test import behave_test_set

    b = behave_setup(tmp_path)
    root, models, frames, latent, tiny, model = (
        b[k] for k in ("root", "models", "frames", "latent", "tiny", "model")
    )
    cfg = EvalConfig(recipe="paper", observations="real", postopt=replace(postopt_config("paper"), stages=1, steps=2),
                     crop_size=64, chamfer_samples=1500, batch_size=2)  # fmt: skip
    test = behave_test_set(root, cfg)
    first = BEHAVE_FRAMES[0]
    assert len(test.entries) == 4 and {e.ann.frame for e in test.entries.values()} == {first}
    assert len(test.missing) == 4 and all("no keypoints file" in why for why in test.missing.values())
    ds = BehaveDataset(root)
    for sid in test.sample_ids():
        s = test.sample(sid, None, model.object_names, cfg)
        ann = test.entries[sid].ann
        R, t = ann.object_in_camera()
        tpl = frames.templates.get(ann.object_name).vertices
        np.testing.assert_allclose(s.gt_object, tpl @ R.T + t, atol=1e-5)
        if ann.camera == 1:  # the release's full-resolution un-occluded mask
            vis = cv2.imread(
                str(ds.object_mask_path(ann.sequence, ann.frame, 1)) + ".jpg", cv2.IMREAD_GRAYSCALE
            )
            full = cv2.imread(
                str(ds.object_full_mask_path(ann.sequence, ann.frame, 1)) + ".jpg", cv2.IMREAD_GRAYSCALE
            )
            assert s.visible_ratio == pytest.approx((vis > 127).sum() / (full > 127).sum())
            assert s.visible_ratio < 0.95
    summary = evaluate(model, test, cfg, out=tmp_path / "ev")
    assert summary["samples"] == 4 and summary["missing"]["count"] == 4
    assert summary["postopt_terms"][:3] == ["offset", "keypoints", "coor"]
    assert set(json.loads((tmp_path / "ev" / SUMMARY_FILE).read_text())["missing"]["samples"]) == set(
        test.missing
    )
    # without the keypoint term, the frame that has only its masks is still missing its EPro-PnP file
    again = behave_test_set(root, replace(cfg, without=("keypoints",)))
    assert len(again.entries) == 4 and all("no correspondences file" in w for w in again.missing.values())
    # `invoke evaluate --data behave:ROOT` of a checkpoint: real observations by default; the network mode
    # needs no derived file, so the frame with masks only (its k1: the release's un-occluded mask) is evaluated
    from train.fit.run import TrainRunConfig

    run_cfg = TrainRunConfig(model=tiny, latent=latent, body="smplh", body_model_dir=models)
    run_cfg = replace(run_cfg, data=replace(run_cfg.data, crop=replace(run_cfg.data.crop, size=64)))
    ckpt = save_run_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt", model, run_cfg)
    summary = evaluate_main(ckpt, f"behave:{root}", recipe="none", out=tmp_path / "none")
    assert summary["observations"] == "real" and summary["samples"] == 5 and summary["missing"]["count"] == 3
    assert (tmp_path / "none" / "report.html").is_file()
    with pytest.raises(ValueError, match="no rendered ground truth to simulate from"):
        evaluate_main(ckpt, f"behave:{root}", recipe="none", observations="simulated", out=tmp_path / "sim")


def test_intercap_test_split_reads_the_split_file_the_second_meshes_and_derives_the_visible_mask(tmp_path):
    """On an InterCap root whose derived files are camera 1's (OpenPose for the first frame only): the test
    sequences of intercap_split.json, every camera; GT = the ``_second`` meshes in the camera frame (the
    template under the fit's pose); the visible object = the amodal mask less the person, and its ratio the
    pixels counted by hand (the person covers the top 100 of the object's 240 rows); what lacks a file is
    listed with the reason; the evaluation runs end to end; the split file is found or named."""
    import cv2
    from dataset_fixtures import INTERCAP_FRAMES

    from train.eval.intercap_test import intercap_test_set

    b = intercap_setup(tmp_path)
    root, model = b["root"], b["model"]
    cfg = EvalConfig(recipe="paper", observations="real", postopt=replace(postopt_config("paper"), stages=1, steps=2),
                     crop_size=64, chamfer_samples=1500, batch_size=2)  # fmt: skip
    test = intercap_test_set(root, cfg)
    assert list(test.entries) == [f"01_01_0_1_{INTERCAP_FRAMES[0]}"]
    assert len(test.missing) == 11  # frame 2 of camera 1: no OpenPose; cameras 2-6: no masks either
    assert "no keypoints file" in test.missing[f"01_01_0_1_{INTERCAP_FRAMES[1]}"]
    assert all(
        "no person mask, no un-occluded object mask" in w for k, w in test.missing.items() if k[8] != "1"
    )
    (sid,) = test.sample_ids()
    s, e = test.sample(sid, None, model.object_names, cfg), test.entries[sid]
    R, t = e.ann.object_in_camera()
    np.testing.assert_allclose(
        s.gt_object, b["frames"].templates.get("suitcase1").vertices @ R.T + t, atol=1e-5
    )
    full = cv2.imread(str(e.full), cv2.IMREAD_GRAYSCALE) > 127  # 960 × 540
    person = cv2.imread(str(e.person), cv2.IMREAD_GRAYSCALE) > 127  # 1920 × 1080
    amodal = np.repeat(np.repeat(full, 2, axis=0), 2, axis=1)
    assert s.visible_ratio == pytest.approx(1 - (amodal & person).sum() / amodal.sum())
    assert s.visible_ratio == pytest.approx(1 - 100 / 240, abs=0.01)
    np.testing.assert_array_equal(s.observations.object_mask[0].numpy() > 0.5, amodal & ~person)
    assert float(s.observations.keypoints[0, :, 2].sum()) > 0
    summary = evaluate(model, test, cfg, out=tmp_path / "ev")
    assert summary["samples"] == 1 and summary["missing"]["count"] == 11
    assert summary["postopt_terms"][:3] == ["offset", "keypoints", "coor"]
    # `invoke evaluate --data intercap:ROOT`: real observations; another split file by --split-file
    from train.fit.run import TrainRunConfig

    run_cfg = TrainRunConfig(model=b["tiny"], latent=b["latent"], body="smplx", body_model_dir=b["models"])
    run_cfg = replace(run_cfg, data=replace(run_cfg.data, crop=replace(run_cfg.data.crop, size=64)))
    ckpt = save_run_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt", model, run_cfg)
    # a test sequence of the split that is not on disk is listed, camera by camera, not dropped
    (tmp_path / "more.json").write_text(json.dumps({"train": [], "test": ["01_01_0", "02_01_0"]}))
    more = intercap_test_set(root, replace(cfg, split_file=str(tmp_path / "more.json")))
    assert len(more.missing) == 17 and "no images at" in more.missing["02_01_0_4"]
    (root / "intercap_split.json").rename(tmp_path / "split.json")
    with pytest.raises(FileNotFoundError, match=r"intercap_split.json.*--split-file"):
        evaluate_main(ckpt, f"intercap:{root}", recipe="none", out=tmp_path / "none")
    assert not (tmp_path / "none").exists()
    summary = evaluate_main(ckpt, f"intercap:{root}", recipe="none", out=tmp_path / "none",
                            split_file=tmp_path / "split.json")  # fmt: skip
    assert summary["observations"] == "real" and summary["samples"] == 2 and summary["missing"]["count"] == 10
    assert (tmp_path / "none" / "report.html").is_file()
    # a killed run (one row and a torn line left) resumes: the finished row stays as it is
    lines = (tmp_path / "none" / SAMPLES_FILE).read_text().splitlines()
    (tmp_path / "none" / SAMPLES_FILE).write_text(lines[0] + "\n" + lines[1][:15])
    again = evaluate_main(ckpt, f"intercap:{root}", recipe="none", out=tmp_path / "none",
                          split_file=tmp_path / "split.json")  # fmt: skip
    resumed = (tmp_path / "none" / SAMPLES_FILE).read_text().splitlines()
    assert again["samples"] == 2 and resumed[0] == lines[0] and len(resumed) == 2
    assert again["missing"] == summary["missing"]
    # another test set into the same folder would mix two evaluations: refused, naming what differs
    import shutil

    shutil.copytree(root, tmp_path / "other")
    with pytest.raises(ValueError, match=r"other settings \(test_set differ"):
        evaluate_main(ckpt, f"intercap:{tmp_path / 'other'}", recipe="none", out=tmp_path / "none",
                      split_file=tmp_path / "split.json")  # fmt: skip


needs_mediapipe = pytest.mark.skipif(
    importlib.util.find_spec("mediapipe") is None, reason="mediapipe is not installed"
)


def _detect_cfg() -> EvalConfig:
    return EvalConfig(recipe="paper", observations="real", keypoints="detect", without=("correspondences",),
                      postopt=replace(postopt_config("paper"), stages=1, steps=2), crop_size=64,
                      chamfer_samples=1500, batch_size=2)  # fmt: skip


@needs_mediapipe
def test_detected_keypoints_replace_the_openpose_files(tmp_path):
    """`--keypoints detect` on a real test set: the offline detector runs on each image inside the GT box, so a
    sample needs no OpenPose file (BEHAVE's second frame, evaluated without its absent EPro-PnP files, joins);
    the keypoints are the detector's on the image in that box; the summary says so."""
    from train.data.crop import hoi_box
    from train.eval.behave_test import behave_test_set
    from train.eval.keypoints import detect_body25
    from train.eval.results import format_summary

    b = behave_setup(tmp_path)
    cfg = _detect_cfg()
    test = behave_test_set(b["root"], cfg)
    assert len(test.entries) == 5 and len(test.missing) == 3  # no file is needed for keypoints now
    assert all(e.keypoints is None for e in test.entries.values())
    sid, e = next(iter(test.entries.items()))
    kp = test.sample(sid, None, b["model"].object_names, cfg).observations.keypoints[0].numpy()
    person, full = read_mask(e.person), read_mask(e.full)
    box = hoi_box(person, full, object_scale=person.shape[1] / full.shape[1])
    np.testing.assert_allclose(kp, detect_body25(cv2.imread(str(e.ann.image_path)), box=box), atol=1e-4)
    summary = evaluate(b["model"], test, cfg, out=tmp_path / "ev")
    assert summary["samples"] == 5 and summary["keypoints"] == "detect"
    assert "(real observations, detected keypoints; without correspondences)" in format_summary(summary)
    assert "keypoint_detector" not in summary  # no GT BODY_25 to measure it against


@needs_mediapipe
def test_detected_keypoints_on_a_suite_set_and_their_error_against_the_gt(setup, tmp_path):
    """`--keypoints detect` on a rendered set: each view's keypoints are the detector's on its colour image
    inside the GT HOI box, in place of the simulated ones, while the grid and masks are drawn as with simulated
    keypoints; each row keeps them beside the GT BODY_25 and the summary reports the error, the figures of the
    detections against the annotations. The people of the tiny renders (70-100 px tall) are all found, within
    a sixth of their height (median). With real observations no k<view>_keypoints.json is needed."""
    from train.eval.keypoints import DETECTED_JOINTS, detect_body25, keypoint_errors
    from train.eval.results import format_summary

    ds, body, names = setup["dataset"], setup["model"].body, setup["model"].object_names
    cfg = replace(_detect_cfg(), observations="simulated", without=())
    detected = {s.sample_id: s for s in suite_samples(ds, body, names, cfg)}
    simulated = {s.sample_id: s for s in suite_samples(ds, body, names, replace(cfg, keypoints="files"))}
    views = [(key, view) for key in ds.instance_ids() for view in ds.views(key)]
    fresh, gt, ratio, height = [], [], [], []
    for key, view in views:
        ann, s = ds.view(key, view), detected[f"{key}/k{view:02d}"]
        fresh.append(detect_body25(cv2.imread(str(ds.view_path(key, view, "color"))), box=ann.hoi_box))
        gt.append(ann.body25_2d)
        ratio.append(ann.visible_ratio)
        height.append(ann.person_box[3] - ann.person_box[1] + 1)
        np.testing.assert_allclose(s.observations.keypoints[0].numpy(), fresh[-1], atol=1e-4)
        other = simulated[s.sample_id].observations
        assert not torch.equal(s.observations.keypoints, other.keypoints)
        for name in ("x2d", "x3d", "w2d", "person_mask", "object_mask"):
            torch.testing.assert_close(getattr(s.observations, name), getattr(other, name), rtol=0, atol=0)
    summary = evaluate(setup["model"], setup["data"], cfg, out=tmp_path / "sim")
    report = summary["keypoint_detector"]
    assert report["samples"] == 4 and report["miss_rate"] == 0.0
    assert report["median_px"] < np.median(height) / 6
    sides = [max(a.person_box[2] - a.person_box[0], a.person_box[3] - a.person_box[1]) + 1
             for a in (ds.view(k, v) for k, v in views)]  # fmt: skip
    want = keypoint_errors(np.stack(fresh), np.stack(gt), ratio, scale=sides, joints=DETECTED_JOINTS)
    assert report["joints"] == want["joints"] == 4 * 23 and report["detected"] == want["detected"]
    assert report["median_px"] == pytest.approx(want["median_px"], abs=1e-3)
    assert report["by_visible_ratio"].keys() == want["by_visible_ratio"].keys()
    assert json.loads((tmp_path / "sim" / SUMMARY_FILE).read_text())["keypoint_detector"] == report
    rows = [json.loads(x) for x in (tmp_path / "sim" / SAMPLES_FILE).read_text().splitlines()]
    assert all(r["keypoint_detector"]["missed"] == 0 for r in rows)
    assert f"keypoint detector vs GT, {4 * 23} joints (median / p90, missed):" in format_summary(summary)
    # Real observations: the correspondence files would be read, the keypoint files are not needed.
    real = replace(cfg, observations="real", without=("correspondences",))
    assert evaluate(setup["model"], setup["data"], real, out=tmp_path / "real")["keypoint_detector"] == report
    # Without the keypoint term, nothing is detected and nothing reported.
    off = evaluate(setup["model"], setup["data"], replace(cfg, without=("keypoints",)), out=tmp_path / "off")
    assert "keypoint_detector" not in off and "keypoint detector" not in format_summary(off)


@needs_mediapipe
@needs_reference_demo
def test_detected_keypoints_match_openpose_on_a_real_photo(tmp_path):
    """On a real BEHAVE photo put in place of one Kinect's image (with its person mask), the detected BODY_25
    of a test-set sample is within 15 px (median) of the OpenPose output shipped with the photo."""
    import shutil

    from conftest import REFERENCE_DEMO
    from dataset_fixtures import BEHAVE_FRAMES

    from hoi.datasets.openpose import read_openpose
    from train.eval.behave_test import behave_test_set

    b = behave_setup(tmp_path)
    cfg = _detect_cfg()
    test = behave_test_set(b["root"], cfg)
    sid, e = next(
        (k, e) for k, e in test.entries.items() if e.ann.camera == 1 and e.ann.frame == BEHAVE_FRAMES[0]
    )
    photo = REFERENCE_DEMO / "multi_objects" / "3_4_keyboard_typing_026_3.color.jpg"
    shutil.copy(photo, e.ann.image_path)
    shutil.copy(photo.with_name("3_4_keyboard_typing_026_3.person_mask.jpg"), e.person)
    kp = test.sample(sid, None, b["model"].object_names, cfg).observations.keypoints[0].numpy()
    reference = read_openpose(photo.with_name("3_4_keyboard_typing_026_3.color_keypoints.json"))
    both = (kp[:, 2] > 0) & (reference[:, 2] > 0)
    assert both.sum() >= 20  # all but the small toes, which the detector does not give
    assert np.median(np.linalg.norm(kp[both, :2] - reference[both, :2], axis=1)) <= 15.0


def _input_key(inputs: dict, i: int | None = None) -> tuple:
    """A sample's network input as a key: its crop centre and image sum (the fixture's frames share boxes)."""
    pick = (lambda v: v[i]) if i is not None else (lambda v: v)
    return (*pick(inputs["box_center"]).tolist(), round(float(pick(inputs["image"]).sum()), 2))


class _Predict(torch.nn.Module):
    """Predicts given meshes, looked up by :func:`_input_key`: {key: (vertices (V, 3), R_obj, t_obj)}."""

    def __init__(self, model, by_input):
        super().__init__()
        self.body, self.object_names, self.by_input = model.body, model.object_names, by_input

    def predict(self, batch):
        rows = [self.by_input[_input_key(batch, i)] for i in range(len(batch["box_center"]))]
        f = lambda a: torch.tensor(np.stack(a), dtype=torch.float32)  # noqa: E731
        return {
            "vertices": f([r[0] for r in rows]),
            "R_obj": f([r[1] for r in rows]),
            "t_obj": f([r[2] for r in rows]),
        }


@pytest.mark.parametrize("kind", ["behave", "intercap"])
def test_real_ground_truth_scores_at_the_sampling_floor_and_a_shift_as_brute_force_gives(tmp_path, kind):
    """A real test split's ground truth posed independently (the body model from the fits in the camera frame,
    the template under the object fit) scored against the evaluator's GT (the fit meshes, world → camera):
    the sampling floor only; the object moved by 5 cm scores what the dense brute-force Chamfer gives.
    BEHAVE: the male SMPL-H and the fit PLYs; InterCap: the neutral SMPL-X and the ``_second`` PLYs."""
    from hoi.instance import instance_from_annotation, pose_body
    from train.eval.evaluate import REAL_TEST_SETS

    b = (behave_setup if kind == "behave" else intercap_setup)(tmp_path)
    cfg = EvalConfig(recipe="none", observations="real", crop_size=64, chamfer_samples=10_000, batch_size=2)
    test = REAL_TEST_SETS[kind](b["root"], cfg)
    samples = list(test.samples(b["model"].object_names, cfg))
    by_input, shifted = {}, {}
    for s in samples:
        ann = test.entries[s.sample_id].ann
        cam = instance_from_annotation(ann, b["body"], ann.frame, source=kind).in_frame(ann.R_wc, ann.t_wc)
        R, t = ann.object_in_camera()
        by_input[_input_key(s.inputs)] = (pose_body(b["body"], cam).vertices, R, t)
        np.testing.assert_allclose(by_input[_input_key(s.inputs)][0], s.gt_human, atol=1e-5)
        np.testing.assert_allclose(s.object_vertices @ R.T + t, s.gt_object, atol=1e-5)
        shifted[s.sample_id] = (pose_body(b["body"], cam).vertices, R, t + np.array([0.05, 0.0, 0.0]))
    # the network mode needs no observation file: BEHAVE's frame 2 k1 too; InterCap's masks are camera 1's
    assert len(samples) == {"behave": 5, "intercap": 2}[kind] == len(by_input)
    summary = evaluate(_Predict(b["model"], by_input), None, cfg, samples=samples, out=tmp_path / "gt")
    rows = [json.loads(x) for x in (tmp_path / "gt" / SAMPLES_FILE).read_text().splitlines()]
    assert summary["samples"] == len(samples)
    from train.eval.evaluate import _chamfer

    faces = b["body"].faces.numpy()
    # identical meshes up to float32: the sampling floor of each (to 0.1 mm), no more
    assert_at_sampling_floor(rows, samples, faces, cfg)

    s = samples[0]
    verts, R, t = shifted[s.sample_id]
    moved = s.object_vertices @ R.T + t
    got = _chamfer(verts, moved, s, b["body"].faces.numpy(), replace(cfg, chamfer_samples=800))["none"][
        "object"
    ]
    a = sample_surface(moved, s.object_faces, 800, 7 + 2)
    gt_faces = s.gt_object_faces if s.gt_object_faces is not None else s.object_faces
    g = sample_surface(s.gt_object, gt_faces, 800, 7 + 3)
    d = cdist(a, g)
    assert got == pytest.approx(100 * (d.min(axis=1).mean() + d.min(axis=0).mean()), rel=1e-9)
    assert 4.0 < got < 11.0  # a 5 cm shift: between one and two shifts' worth of directional means


@needs_mediapipe
def test_predicted_observations_are_the_detector_the_network_files_and_noisy_masks(setup, tmp_path):
    """`--observations predicted` on a rendered set: the keypoints are the detector's, the correspondences the
    k<view>_epropnp.pkl files `invoke correspondences` writes beside each view (written here: the GT coordinate
    map read on the grid, moved 1 cm), the masks the simulated ones (boundary noise), as the simulation draws
    them without its own grid. Files missing are named with the command that writes them; the detector is part
    of what predicted means, and real test sets are refused."""
    import shutil

    from hoi.datasets.epropnp import epropnp_grid, read_at_cells, write_epropnp
    from hoi.datasets.suite import SuiteDataset
    from render.exr import read_exr
    from train.eval.evaluate import _observations_for

    data = tmp_path / "data"
    shutil.copytree(setup["data"], data)
    ds, body, names = SuiteDataset(data), setup["model"].body, setup["model"].object_names
    pcfg = replace(postopt_config("paper"), stages=1, steps=2)
    cfg = EvalConfig(recipe="paper", postopt=pcfg, observations="predicted", keypoints="detect", **FAST)
    with pytest.raises(FileNotFoundError, match=r"k00_epropnp.pkl: no such file.*invoke correspondences"):
        evaluate(setup["model"], data, cfg, out=tmp_path / "none")
    written = {}
    for key in ds.instance_ids():
        for view in ds.views(key):
            ann = ds.view(key, view)
            x2d = epropnp_grid(ann.object_box)
            on, _ = read_at_cells(read_mask(ds.view_path(key, view, "object_mask")), x2d)
            x3d = read_at_cells(read_exr(ds.view_path(key, view, "object_coords"))[..., :3], x2d)[0] + 0.01
            w2d = 0.02 * on[:, None].repeat(2, axis=1)
            write_epropnp(
                ds.view_path(key, view, "params").parent / f"k{view:02d}_epropnp.pkl", x3d, x2d, w2d
            )
            written[f"{key}/k{view:02d}"] = (x3d, x2d, w2d)
    predicted = {s.sample_id: s for s in suite_samples(ds, body, names, cfg)}
    no_grid = replace(cfg, observations="simulated", simulation=SimulationConfig(grid=False))
    simulated = {s.sample_id: s for s in suite_samples(ds, body, names, no_grid)}
    assert predicted.keys() == written.keys()
    for sid, s in predicted.items():
        obs, other = s.observations, simulated[sid].observations
        for got, want in zip((obs.x3d, obs.x2d, obs.w2d), written[sid]):
            np.testing.assert_allclose(got[0].numpy(), want, atol=1e-6)
        for name in ("keypoints", "person_mask", "object_mask"):  # the detector's; the simulated masks
            torch.testing.assert_close(getattr(obs, name), getattr(other, name), rtol=0, atol=0)
        key, view = sid.rsplit("/k", 1)
        rendered = read_mask(ds.view_path(key, int(view), "object_mask"))
        flipped = obs.object_mask[0].numpy().astype(bool) != rendered
        assert flipped.any() and flipped.sum() < 0.5 * rendered.sum()  # boundary noise, not another mask
    summary = evaluate(setup["model"], data, cfg, out=tmp_path / "pred")
    assert summary["observations"] == "predicted" and summary["keypoint_detector"]["samples"] == 4
    assert summary["postopt_terms"][:3] == ["offset", "keypoints", "coor"]
    from train.eval.report import write_eval_report

    pages = [p.read_text() for p in write_eval_report(tmp_path / "pred")]  # the detector's table on the page
    median = f"{summary['keypoint_detector']['median_px']:.2f}"
    assert all("Keypoint detector" in page and median in page for page in pages)
    with pytest.raises(ValueError, match="predicted takes the detector's keypoints"):
        replace(cfg, keypoints="files")
    with pytest.raises(ValueError, match="--observations predicted: for suite: test sets"):
        _observations_for("behave", "predicted", None)


def test_the_simulated_observations_are_set_from_the_command_line(setup, tmp_path):
    """`--set observations.KEY=VALUE` reaches the simulation (recorded in eval_config.json; with no noise and no
    dropout the keypoints are the GT BODY_25 projections), the other keys the recipe; a wrong key is named."""
    from hoi.config import ConfigError
    from train.eval.evaluate import simulation_config

    sim, rest = simulation_config(
        ["observations.keypoint_noise_px=0", "steps=2", "observations.keypoint_dropout=0"]
    )
    assert (sim.keypoint_noise_px, sim.keypoint_dropout, rest) == (0.0, 0.0, ("steps=2",))
    ds, body, names = setup["dataset"], setup["model"].body, setup["model"].object_names
    cfg = EvalConfig(recipe="paper", simulation=sim, **FAST)
    for s in suite_samples(ds, body, names, cfg):
        key, view = s.sample_id.rsplit("/k", 1)
        gt = ds.view(key, int(view)).body25_2d
        seen = np.isfinite(gt).all(axis=1)
        np.testing.assert_allclose(s.observations.keypoints[0, seen, :2].numpy(), gt[seen], atol=1e-4)
    ckpt = save_run_checkpoint(
        tmp_path / "run" / "checkpoints" / "last.pt", setup["model"], tiny_run_config(setup)
    )
    evaluate_main(ckpt, f"suite:{setup['data']}", recipe="paper", limit=1,
                  overrides=["observations.keypoint_noise_px=0", "stages=1", "steps=1"], out=tmp_path / "ev")  # fmt: skip
    recorded = json.loads((tmp_path / "ev" / "eval_config.json").read_text())
    assert recorded["simulation"]["keypoint_noise_px"] == 0.0 and recorded["postopt"]["steps"] == 1
    with pytest.raises(ConfigError, match=r"--set observations.keypoint_nois: unknown key"):
        evaluate_main(ckpt, f"suite:{setup['data']}", recipe="paper", overrides=["observations.keypoint_nois=0"],
                      out=tmp_path / "bad")  # fmt: skip
    assert not (tmp_path / "bad").exists()
