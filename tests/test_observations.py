"""Observations (train/eval/observations.py): the real reference-demo files read as they are (docs/method.md §15.5 grid
checks), simulated observations of a rendered set (grid geometry against the GT pose, determinism per
seed, the noise models), and clear errors on bad inputs."""

from __future__ import annotations

import json
import pickle
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import REFERENCE_DEMO, REFERENCE_EPROPNP, needs_reference_demo

from hoi.config import load_config
from train.eval.observations import (
    GRID_SIZE,
    Observations,
    SimulationConfig,
    epropnp_grid,
    real_observations,
    simulate_mask,
    simulated_observations,
)

DEMO = REFERENCE_DEMO / "multi_objects" / "3_4_keyboard_typing_026_3"
K_DEMO = np.array([[979.7844, 0, 1018.952], [0, 979.840, 779.486], [0, 0, 1]])
EXACT = SimulationConfig(seed=3, coord_noise_m=0.0, outlier_fraction=0.0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from hoi.datasets.suite import SuiteDataset
    from render.config import RenderConfig
    from render.pipeline import render_dataset

    out = tmp_path_factory.mktemp("obs") / "data"
    sets = [f"out={out}", "instances=2", "views=2", "resolution=[96,72]", "contact_sheet=false"]
    render_dataset(load_config(RenderConfig, None, sets), progress=False)
    return SuiteDataset(out)


# --- real files -------------------------------------------------------------------------------------------


@needs_reference_demo
@pytest.mark.parametrize("obj", sorted(REFERENCE_EPROPNP))
def test_reference_demo_reads_as_is(obj):
    corner, step, w_sum = REFERENCE_EPROPNP[obj]
    obs = real_observations(
        K_DEMO,
        keypoints=f"{DEMO}.color_keypoints.json",
        correspondences=f"{DEMO}.object_coor.{obj}.pkl",
        person_mask=f"{DEMO}.person_mask.jpg",
        object_mask=f"{DEMO}.object_mask.{obj}.jpg",
        image=f"{DEMO}.color.jpg",
    )
    assert len(obs) == 1 and obs.keypoints.shape == (1, 25, 3)
    conf = obs.keypoints[0, :, 2]
    assert (conf > 0.2).all() and (conf < 0.95).all()  # README: all 25 in 0.23–0.94
    assert obs.person_mask.shape == obs.object_mask.shape == (1, 1536, 2048)
    # docs/method.md §15.5: a 64 × 64 grid, row-major with y outer, x inner; known corner and step.
    x2d = obs.x2d[0].double().numpy()
    assert x2d.shape == (GRID_SIZE**2, 2)
    np.testing.assert_allclose(x2d[0], corner)
    np.testing.assert_allclose(x2d[1] - x2d[0], (step, 0))
    np.testing.assert_allclose(x2d[64] - x2d[0], (0, step))
    grid = x2d.reshape(GRID_SIZE, GRID_SIZE, 2)
    np.testing.assert_allclose(np.diff(grid[..., 0], axis=1), step, atol=1e-3)
    np.testing.assert_allclose(np.diff(grid[..., 1], axis=0), step, atol=1e-3)
    assert float(obs.w2d.sum()) == pytest.approx(w_sum, abs=0.01)
    # The generator lays its grid out the same way over a box of the same object.
    gen = epropnp_grid((0, 0, step * GRID_SIZE / 1.5, 10)).reshape(GRID_SIZE, GRID_SIZE, 2)
    np.testing.assert_allclose(np.diff(gen[..., 0], axis=1), step)
    np.testing.assert_allclose(np.diff(gen[..., 1], axis=0), step)
    # Its mask bbox (visible; EPro-PnP used the amodal one) predicts the keyboard's grid to a few px.
    if obj == "keyboard":
        from hoi.datasets.masks import mask_bbox

        g = epropnp_grid(mask_bbox(obs.object_mask[0].numpy() > 0.5))
        assert np.abs(g - x2d).max() < 3.0


@needs_reference_demo
def test_malicious_pickle_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("owned",))

    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"x3d": Evil()}))
    with pytest.raises(ValueError, match="evil.pkl"):
        real_observations(K_DEMO, correspondences=path)


def test_bad_inputs_give_clear_errors(tmp_path):
    empty = tmp_path / "none_keypoints.json"
    empty.write_text(json.dumps({"version": 1.3, "people": []}))
    with pytest.raises(ValueError, match=r"none_keypoints.json.*'people' holds no person"):
        real_observations(np.eye(3), keypoints=empty)
    assert (real_observations(np.eye(3), keypoints=empty, allow_no_person=True).keypoints == 0).all()
    with pytest.raises(FileNotFoundError, match="missing_mask"):
        real_observations(np.eye(3), person_mask=tmp_path / "missing_mask.png")
    text = tmp_path / "photo.jpg"
    text.write_text("this is not a JPEG")
    with pytest.raises(ValueError, match="photo.jpg: not an image"):
        real_observations(np.eye(3), image=text)
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        real_observations(np.eye(3), correspondences=tmp_path / "nope.pkl")
    with pytest.raises(ValueError, match="keypoint_dropout"):
        SimulationConfig(keypoint_dropout=1.5)


@needs_reference_demo
def test_mask_of_wrong_size_is_refused(tmp_path):
    with pytest.raises(ValueError, match="person_mask is 2048x1536, the image is 640x480"):
        real_observations(K_DEMO, person_mask=f"{DEMO}.person_mask.jpg", image_size=(640, 480))


# --- simulated ----------------------------------------------------------------------------------------------


def _grid_error(dataset, key, view, cfg):
    """Pixel distance of each on-object cell's GT-posed x3d from its x2d, the on-object cells, the obs."""
    ann = dataset.view(key, view)
    R, t = ann.instance.object_pose()
    o = simulated_observations(dataset, key, view, cfg)
    on = o.w2d[0, :, 0].numpy() > 0
    p = (o.x3d[0].double().numpy()[on] @ R.T + t) @ ann.K.T
    return np.linalg.norm(p[:, :2] / p[:, 2:] - o.x2d[0].numpy()[on], axis=1), on, o


def test_simulated_grid_projects_onto_its_pixels(dataset):
    """With the GT pose, each on-object cell's x3d projects onto its x2d: within the nearest-pixel read
    (≤ √2/2 px) without noise, and within the projected noise with it."""
    for key in dataset.instance_ids():
        for view in dataset.views(key):
            ann = dataset.view(key, view)
            e, on, o = _grid_error(dataset, key, view, EXACT)
            assert on.sum() > 50 and e.max() < 0.75
            assert (o.w2d[0][~torch.from_numpy(on)] == 0).all()  # no weight off the object
            e_noisy, _, _ = _grid_error(dataset, key, view, replace(EXACT, coord_noise_m=0.01))
            depth = float(np.linalg.norm(ann.instance.object_pose()[1]))
            assert np.median(e_noisy) < 0.75 + 3 * 0.01 * ann.K[0, 0] / depth
            assert np.median(e_noisy) > np.median(e)


def test_simulated_outliers_and_keypoints(dataset):
    key = dataset.instance_ids()[0]
    ann = dataset.view(key, 0)
    cfg = SimulationConfig(seed=0, outlier_fraction=0.5, coord_noise_m=0.0, keypoint_dropout=0.4,
                           keypoint_noise_px=1.0)  # fmt: skip
    o = simulated_observations(dataset, key, 0, cfg)
    exact = simulated_observations(dataset, key, 0, replace(cfg, outlier_fraction=0.0))
    on = o.w2d[0, :, 0] > 0
    moved = (o.x3d[0][on] - exact.x3d[0][on]).norm(dim=1) > 1e-6
    assert 0.35 < moved.float().mean() < 0.65
    kp = o.keypoints[0].numpy()
    seen = kp[:, 2] > 0
    assert 5 <= (~seen).sum() <= 17  # 40 % of 25 dropped, loosely
    assert np.abs(kp[seen, :2] - ann.body25_2d[seen]).max() < 5.0
    assert np.abs(kp[seen, :2] - ann.body25_2d[seen]).std() > 0.3


def test_smooth_coordinate_error_has_its_rms_and_correlation(dataset):
    """coord_smooth_m adds a field of that RMS per axis whose neighbouring cells agree (white noise's would
    not), only to the cells that are not outliers, and leaves every other draw as it was."""
    from train.eval.observations import smooth_field

    draws = np.stack([smooth_field(np.random.default_rng(i), GRID_SIZE, 8.0, 0.02) for i in range(150)])
    assert draws.shape == (150, GRID_SIZE, GRID_SIZE, 3)
    # the expected square per axis, over the whole grid and at its centre (no edge effect), is 0.02²
    np.testing.assert_allclose(np.sqrt(np.mean(draws**2, axis=(0, 1, 2))), 0.02, rtol=0.1)
    np.testing.assert_allclose(np.sqrt(np.mean(draws[:, 24:40, 24:40] ** 2, axis=(0, 1, 2))), 0.02, rtol=0.15)
    assert abs(np.corrcoef(draws[..., 0].ravel(), draws[..., 1].ravel())[0, 1]) < 0.05  # axes independent
    f = draws[0]
    d = f - f.mean(axis=(0, 1))
    rho = np.sum(d[:, 1:] * d[:, :-1]) / np.sqrt(np.sum(d[:, 1:] ** 2) * np.sum(d[:, :-1] ** 2))
    assert rho > 0.95  # σ = 8 cells: neighbours nearly equal
    key = dataset.instance_ids()[0]
    base = replace(EXACT, outlier_fraction=0.2)
    plain = simulated_observations(dataset, key, 0, base)
    smooth = simulated_observations(dataset, key, 0, replace(base, coord_smooth_m=0.02))
    assert torch.equal(plain.x2d, smooth.x2d) and torch.equal(plain.w2d, smooth.w2d)
    assert torch.equal(plain.keypoints, smooth.keypoints)
    on = plain.w2d[0, :, 0] > 0
    moved = (smooth.x3d[0] - plain.x3d[0]).norm(dim=1)
    assert (moved[~on] == 0).all()
    share = (moved[on] > 0).float().mean()  # the outliers keep their uniform draw
    assert 0.7 < share < 0.9
    assert 0.005 < moved[on][moved[on] > 0].median() < 0.1


def test_simulated_masks_flip_only_boundary_pixels():
    mask = np.zeros((40, 50), bool)
    mask[10:30, 15:35] = True
    cfg = SimulationConfig(mask_boundary_px=1, mask_flip=0.5)
    noisy = simulate_mask(mask, cfg, np.random.default_rng(0))
    changed = noisy ^ mask
    ring = np.zeros_like(mask)
    ring[9:31, 14:36] = True
    ring[11:29, 16:34] = False
    assert changed.any() and not (changed & ~ring).any()
    assert 0.3 < changed[ring].mean() < 0.7


def test_simulation_is_deterministic_per_sample(dataset):
    key = dataset.instance_ids()[1]
    cfg = SimulationConfig(seed=5)
    a = simulated_observations(dataset, key, 1, cfg)
    simulated_observations(dataset, key, 0, cfg)  # another sample in between changes nothing
    b = simulated_observations(dataset, key, 1, cfg)
    c = simulated_observations(dataset, key, 1, replace(cfg, seed=6))
    for name in ("keypoints", "x3d", "w2d", "person_mask", "object_mask"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name))
    assert not torch.equal(a.x3d, c.x3d) and not torch.equal(a.keypoints, c.keypoints)
    # A part switched off leaves the other parts' draws as they were.
    d = simulated_observations(dataset, key, 1, replace(cfg, keypoints=False))
    assert d.keypoints is None
    torch.testing.assert_close(d.x3d, a.x3d)


def test_detected_keypoints_leave_the_other_draws_as_they_were(dataset):
    """A detector's keypoints in place of the simulated ones: the keypoint part is exactly them, and the grid
    (noise, outliers, smooth field, weights) and both masks' flips are those of the simulated run."""
    key = dataset.instance_ids()[0]
    cfg = SimulationConfig(seed=4, outlier_fraction=0.2, coord_smooth_m=0.01, mask_flip=0.5)
    simulated = simulated_observations(dataset, key, 1, cfg)
    kp = np.column_stack([np.arange(50.0).reshape(25, 2), np.full(25, 0.7)])
    kp[3] = 0.0  # a joint the detector missed
    detected = simulated_observations(dataset, key, 1, cfg, keypoints=kp)
    np.testing.assert_allclose(detected.keypoints[0].numpy(), kp)
    assert not torch.equal(detected.keypoints, simulated.keypoints)
    for name in ("x2d", "x3d", "w2d", "person_mask", "object_mask"):
        torch.testing.assert_close(getattr(detected, name), getattr(simulated, name), rtol=0, atol=0)
    off = simulated_observations(dataset, key, 1, replace(cfg, keypoints=False), keypoints=kp)
    assert off.keypoints is None  # the part switched off wins over the detector's keypoints


def test_observations_stack_and_check_shapes(dataset):
    keys = dataset.instance_ids()
    obs = [simulated_observations(dataset, k, 0, EXACT) for k in keys]
    both = Observations.stack(obs)
    assert len(both) == 2 and both.x2d.shape == (2, 4096, 2)
    torch.testing.assert_close(both.select([1]).x3d, obs[1].x3d)
    with pytest.raises(ValueError, match="present for some samples only"):
        Observations.stack([obs[0], replace(obs[1], keypoints=None)])
    with pytest.raises(ValueError, match="keypoints"):
        Observations(K=torch.eye(3)[None], keypoints=torch.zeros(1, 18, 3))
