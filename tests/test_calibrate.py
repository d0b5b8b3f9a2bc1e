"""``invoke calibrate-observations`` (train/eval/calibrate.py): the noise fits recover the parameters the
observations were drawn with, and the command measures a rendered set, writes a SimulationConfig that
``evaluate --simulation`` reads, and refuses what it cannot measure."""

from __future__ import annotations

import importlib.util
import json
import shutil

import numpy as np
import pytest
from eval_fixtures import make_tiny_setup, save_run_checkpoint, tiny_run_config

from hoi.config import load_config
from train.eval.calibrate import (
    CalibrateTask,
    calibrate_observations,
    fit_coordinate_noise,
    fit_keypoint_noise,
)
from train.eval.observations import SimulationConfig, simulate_keypoints, smooth_field


def test_the_keypoint_fit_recovers_the_noise_the_dropout_and_the_swaps_drawn():
    """Detections drawn from 600 random skeletons with σ = 3 px, 10 % dropout and 20 % of the right/left
    pairs swapped: the fit gives them back."""
    rng = np.random.default_rng(0)
    truth = SimulationConfig(keypoint_noise_px=3.0, keypoint_dropout=0.1, keypoint_swap=0.2)
    gt = rng.uniform([100, 50], [300, 450], (600, 25, 2))  # joints tens of pixels apart, as on a person
    gt[::7, 3] = np.nan  # some joints without a GT
    detected = np.stack([simulate_keypoints(g, truth, rng) for g in gt])
    fit = fit_keypoint_noise(detected, gt, joints=np.ones(25, bool))
    assert fit["keypoint_noise_px"] == pytest.approx(3.0, rel=0.05)
    assert fit["keypoint_dropout"] == pytest.approx(0.1, abs=0.01)
    assert fit["keypoint_swap"] == pytest.approx(0.2, abs=0.02)
    clean = fit_keypoint_noise(gt_with_confidence(gt), gt, joints=np.ones(25, bool))
    assert clean == {"keypoint_noise_px": 0.0, "keypoint_dropout": 0.0, "keypoint_swap": 0.0}


def gt_with_confidence(gt: np.ndarray) -> np.ndarray:
    return np.concatenate([np.nan_to_num(gt), np.isfinite(gt).all(axis=2, keepdims=True)], axis=2)


def test_the_coordinate_fit_recovers_white_smooth_and_outlying_errors():
    """Error grids of 300 views drawn as the simulation draws them (a smooth field of 5 mm RMS and σ 6 cells,
    2 mm white noise, 3 % uniform outliers, a third of the cells invalid): the fit gives the four back."""
    rng = np.random.default_rng(1)
    grids = []
    for _ in range(300):
        e = smooth_field(rng, 64, 6.0, 0.005) + rng.normal(0.0, 0.002, (64, 64, 3))
        out = rng.random((64, 64)) < 0.03
        e[out] = rng.uniform(-0.2, 0.2, (int(out.sum()), 3))
        e[:, :20] = np.nan  # cells off the object
        grids.append(e)
    fit = fit_coordinate_noise(grids, weights=rng.uniform(0.01, 0.03, 1000))
    assert fit["coord_smooth_m"] == pytest.approx(0.005, rel=0.15)
    assert fit["coord_smooth_cells"] == pytest.approx(6.0, rel=0.15)
    assert fit["coord_noise_m"] == pytest.approx(0.002, rel=0.2)
    assert fit["outlier_fraction"] == pytest.approx(0.03, abs=0.005)
    assert fit["weight_range"] == pytest.approx((0.012, 0.028), abs=0.001)
    white = fit_coordinate_noise([rng.normal(0.0, 0.003, (64, 64, 3)) for _ in range(50)])
    assert white["coord_smooth_m"] < 0.001 and white["coord_noise_m"] == pytest.approx(0.003, rel=0.05)


needs_mediapipe = pytest.mark.skipif(
    importlib.util.find_spec("mediapipe") is None, reason="mediapipe is not installed"
)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return make_tiny_setup(tmp_path_factory.mktemp("calibrate"))


@needs_mediapipe
def test_calibrate_observations_measures_a_set_and_evaluate_reads_the_fit(setup, tmp_path):
    """On a rendered set whose correspondence files were drawn with a known model: the command writes a
    SimulationConfig YAML and a report of the measured figures beside those of the fitted simulation;
    `evaluate --simulation FILE` uses it; a set without the files, or a real set, is refused."""
    from hoi.datasets.epropnp import write_epropnp
    from hoi.datasets.masks import read_mask
    from hoi.datasets.suite import SuiteDataset
    from render.exr import read_exr
    from train.eval.evaluate import evaluate_main
    from train.eval.observations import simulate_grid

    data = tmp_path / "data"
    shutil.copytree(setup["data"], data)
    task = CalibrateTask(data=f"suite:{data}", out=tmp_path / "cal" / "sim.yaml")
    with pytest.raises(FileNotFoundError, match=r"k00_epropnp.pkl: no such file.*invoke correspondences"):
        calibrate_observations(task, progress=None)
    with pytest.raises(ValueError, match="measures on a rendered set, suite:DIR"):
        calibrate_observations(CalibrateTask(data=f"behave:{data}", out=task.out), progress=None)
    drawn = SimulationConfig(
        coord_noise_m=0.002, coord_smooth_m=0.004, coord_smooth_cells=5.0, outlier_fraction=0.05
    )
    ds, templates = SuiteDataset(data), SuiteDataset(data).templates()
    rng = np.random.default_rng(2)
    for key in ds.instance_ids():
        for view in ds.views(key):
            ann = ds.view(key, view)
            coords = read_exr(ds.view_path(key, view, "object_coords"))[..., :3]
            visible = read_mask(ds.view_path(key, view, "object_mask"))
            tpl = templates.get(ann.instance.object_name)
            x2d, x3d, w2d = simulate_grid(coords, visible, ann.object_box, tpl.vertices, drawn, rng)
            write_epropnp(
                ds.view_path(key, view, "params").parent / f"k{view:02d}_epropnp.pkl", x3d, x2d, w2d
            )
    cfg, report = calibrate_observations(task, progress=None)
    assert load_config(SimulationConfig, task.out) == cfg
    assert json.loads((tmp_path / "cal" / "sim.json").read_text()) == json.loads(json.dumps(report))
    measured, simulated = report["measured"], report["simulated_with_fit"]
    assert report["views"] == 4 and measured["correspondences"]["cells"] > 1000
    for part, key in (("keypoints", "median_px"), ("correspondences", "median_mm")):
        assert simulated[part][key] == pytest.approx(measured[part][key], rel=0.35), (part, report)
    assert 0.01 < cfg.outlier_fraction < 0.1 and cfg.weight_range[0] >= drawn.weight_range[0] - 1e-9
    ckpt = save_run_checkpoint(
        tmp_path / "run" / "checkpoints" / "last.pt", setup["model"], tiny_run_config(setup)
    )
    evaluate_main(
        ckpt, f"suite:{setup['data']}", recipe="none", limit=1, simulation=task.out, out=tmp_path / "ev"
    )
    recorded = json.loads((tmp_path / "ev" / "eval_config.json").read_text())["simulation"]
    assert recorded["coord_smooth_m"] == pytest.approx(cfg.coord_smooth_m)
    with pytest.raises(FileNotFoundError, match="--simulation .*missing.yaml does not exist"):
        evaluate_main(ckpt, f"suite:{setup['data']}", recipe="none", simulation=tmp_path / "missing.yaml")


def test_the_committed_demo_calibration_is_a_simulation_config_with_its_report():
    """configs/eval/observations/demo.yaml (what `evaluate --simulation` takes) loads, and its report holds the
    measured figures and those of the fit, whose keypoint noise and outliers are the fitted values."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs" / "eval" / "observations"
    cfg = load_config(SimulationConfig, root / "demo.yaml")
    report = json.loads((root / "demo.json").read_text())
    assert report["fitted"]["keypoint_noise_px"] == pytest.approx(cfg.keypoint_noise_px)
    assert report["fitted"]["outlier_fraction"] == pytest.approx(cfg.outlier_fraction)
    assert report["measured"]["correspondences"]["outlier_fraction"] == pytest.approx(cfg.outlier_fraction)
    assert set(report["simulated_with_fit"]) == {"keypoints", "correspondences"}
