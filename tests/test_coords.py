"""The object-coordinate network: its crop and grid against EPro-PnP's layout, its loss against hand values, the
PnP against known poses, and a few training steps on one instance against chance (docs/correspondences.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import REFERENCE_DEMO, REFERENCE_EPROPNP, needs_reference_demo

from hoi.datasets.epropnp import GRID_SIZE, epropnp_grid, grid_square, read_epropnp, write_epropnp
from hoi.io.safe_pickle import safe_load_pickle
from train.coords.data import grid_crop, grid_targets, half_extent, jittered_box
from train.coords.network import (
    CoordsLossConfig,
    CoordsModelConfig,
    CoordsNet,
    coords_terms,
    pixel_weights,
    reprojection_cells,
)
from train.coords.pnp import pose_error, solve_pnp

K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])


def _rot(axis, deg):
    import cv2

    R, _ = cv2.Rodrigues(np.radians(deg) * np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis))
    return R


def _project(x3d, R, t, K=K):
    cam = x3d @ R.T + t
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:]


# --- the crop and the grid ------------------------------------------------------------------------------------


def test_grid_is_epropnp_layout_and_crop_samples_the_same_square():
    box = (40, 30, 100, 70)  # 60 × 40: side 90, centre (70, 50)
    H, W = 160, 200
    ramp = np.zeros((H, W, 3), np.uint8)
    ramp[..., 0] = np.arange(W)[None, :]  # red = x, green = y: the crop's pixels say where they came from
    ramp[..., 1] = np.arange(H)[:, None]
    out = grid_crop(ramp, box, 64)
    assert out["side"] == pytest.approx(90.0)
    g = out["x2d"].reshape(GRID_SIZE, GRID_SIZE, 2)
    np.testing.assert_allclose(g[0, 0], (70 - 45, 50 - 45))
    np.testing.assert_allclose(g[0, 1] - g[0, 0], (90 / 64, 0), atol=1e-5)  # x inner
    np.testing.assert_allclose(g[1, 0] - g[0, 0], (0, 90 / 64), atol=1e-5)  # y outer
    # un-normalise the crop: patch pixel u reads the image at x0 + u · side / S, the grid's own convention
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    patch = out["image"].transpose(1, 2, 0) * std + mean
    u = np.arange(64)
    expect_x = 25 + u * 90 / 64
    np.testing.assert_allclose(patch[32, 5:60, 0] * 255, expect_x[5:60], atol=1.0)
    np.testing.assert_allclose(patch[5:60, 32, 1] * 255, (5 + u * 90 / 64)[5:60], atol=1.0)


def test_grid_targets_read_the_nearest_pixel():
    H, W = 50, 60
    rng = np.random.default_rng(0)
    coords = rng.normal(size=(H, W, 3)).astype(np.float32)
    visible = rng.random((H, W)) < 0.5
    box = (10, 12, 40, 30)
    x2d = epropnp_grid(box)
    extent = np.array([0.5, 0.25, 2.0])
    t = grid_targets(visible, coords, x2d, extent)
    noc, on = t["noc"].transpose(1, 2, 0).reshape(-1, 3), t["on"].reshape(-1)
    for i in range(0, len(x2d), 37):  # brute force, cell by cell
        c, r = int(np.floor(x2d[i, 0] + 0.5)), int(np.floor(x2d[i, 1] + 0.5))
        inside = 0 <= c < W and 0 <= r < H
        want_on = inside and visible[r, c]
        assert on[i] == want_on
        np.testing.assert_allclose(noc[i], coords[r, c] / extent if want_on else 0.0, rtol=1e-6)


def test_jitter_moves_and_scales_within_bounds_and_is_seeded():
    box = (100, 50, 200, 110)
    assert jittered_box(box, None, 0.1, 0.2) == tuple(map(float, box))
    for seed in range(20):
        x1, y1, x2, y2 = jittered_box(box, np.random.default_rng(seed), 0.1, 0.2)
        assert abs((x1 + x2) / 2 - 150) <= 10 and abs((y1 + y2) / 2 - 80) <= 6
        assert 0.8 * 100 <= x2 - x1 <= 1.2 * 100 and (x2 - x1) / (y2 - y1) == pytest.approx(100 / 60)
    a = jittered_box(box, np.random.default_rng(5), 0.1, 0.2)
    assert a == jittered_box(box, np.random.default_rng(5), 0.1, 0.2)


def test_half_extent():
    v = np.array([[-0.1, -0.2, 0.0], [0.3, 0.2, 0.0]])
    np.testing.assert_allclose(half_extent(v), [0.2, 0.2, 1e-3])


# --- the loss --------------------------------------------------------------------------------------------------


def _batch_from_pose(R, t, side=90.0, box=(40, 30, 100, 70), shift_px=0.0):
    """Cells whose x3d project exactly onto their own pixel (+ shift_px in x): noc = x3d / extent."""
    x2d = epropnp_grid(box)
    extent = np.array([0.2, 0.1, 0.15])
    # back-project each cell's pixel to depth 2 m: a point on the object that lands there
    z = 2.0
    ray = np.linalg.inv(K) @ np.concatenate([x2d - [shift_px, 0], np.ones((len(x2d), 1))], axis=1).T
    cam = (ray * z).T
    x3d = (cam - t) @ R  # camera → template
    noc = (x3d / extent).reshape(GRID_SIZE, GRID_SIZE, 3).transpose(2, 0, 1)
    f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))[None]  # noqa: E731
    return {
        "noc": f(noc), "on": f(np.ones((GRID_SIZE, GRID_SIZE))), "x2d": f(x2d), "K": f(K), "R": f(R), "t": f(t),
        "half_extent": f(extent), "side": torch.tensor([side], dtype=torch.float32),
    }  # fmt: skip


def test_reprojection_residual_is_zero_at_the_truth_and_counts_cells():
    R, t = _rot([0.3, 1, 0.2], 40), np.array([0.05, -0.02, 2.0])
    exact = _batch_from_pose(R, t)
    r = reprojection_cells(exact["noc"], exact)
    assert r.abs().max() < 1e-3
    shifted = _batch_from_pose(
        R, t, shift_px=9.0
    )  # each point lands 9 px left of its cell: 9 · 64 / 90 cells
    r = reprojection_cells(shifted["noc"], shifted)
    np.testing.assert_allclose(r[0, :, 0].numpy(), -9 * 64 / 90, atol=2e-3)
    np.testing.assert_allclose(r[0, :, 1].numpy(), 0, atol=2e-3)


def test_loss_terms_match_a_hand_computation():
    R, t = np.eye(3), np.array([0.0, 0.0, 2.0])
    batch = _batch_from_pose(R, t, shift_px=9.0)
    on = np.zeros((GRID_SIZE, GRID_SIZE))
    on[:32] = 1  # the top half is on the object
    batch["on"] = torch.as_tensor(on, dtype=torch.float32)[None]
    noc = batch["noc"] + 0.1  # coordinate error 0.1 on every axis
    w = torch.full((1, 2, GRID_SIZE, GRID_SIZE), 0.5)
    cfg = CoordsLossConfig()
    terms = coords_terms(noc, w, batch, cfg)
    assert float(terms["coord"]) == pytest.approx(0.1, rel=1e-4)
    r = reprojection_cells(noc, batch).abs().clamp(max=cfg.max_residual)[0].numpy()
    on_cells = on.reshape(-1) > 0
    want = np.mean(0.5 * r[on_cells] - np.log(0.5))  # mean over the visible cells and both axes
    assert float(terms["reprojection"]) == pytest.approx(want, rel=1e-4)
    assert float(terms["off_object"]) == pytest.approx(0.5, rel=1e-6)  # mean weight per axis off the object
    # the term's weight optimum is 1 / |r|: the 9 px shift is 6.4 cells along x, and a weight of 1 / 6.4 there
    # beats twice and half of it (the y weight, on a zero residual, is held fixed)
    exact_noc = _batch_from_pose(R, t, shift_px=9.0)["noc"]

    def term(wx: float) -> float:
        w = torch.stack([torch.full((GRID_SIZE, GRID_SIZE), wx), torch.ones(GRID_SIZE, GRID_SIZE)])[None]
        return float(coords_terms(exact_noc, w, batch, cfg)["reprojection"])

    best = 90 / (64 * 9)  # 1 / (9 px · 64 / 90 px per cell)
    assert term(best) < min(term(2 * best), term(best / 2))


def test_pixel_weights_convert_cells_to_pixels():
    w = torch.ones(2, 10, 2)
    out = pixel_weights(w, torch.tensor([64.0, 128.0]))
    np.testing.assert_allclose(out[:, 0, 0].numpy(), [1.0, 0.5])


def test_network_output_shapes_and_label_selects_channels():
    torch.manual_seed(0)
    net = CoordsNet(CoordsModelConfig(head_channels=8), CoordsLossConfig(), ["a", "b"], 64).eval()
    x = torch.randn(2, 3, 64, 64)
    noc, w = net(x, torch.tensor([0, 1]))
    assert noc.shape == (2, 3, 64, 64) and w.shape == (2, 2, 64, 64) and (w >= 0).all()
    noc_b, _ = net(x, torch.tensor([1, 1]))
    torch.testing.assert_close(noc[1], noc_b[1])
    assert not torch.allclose(noc[0], noc_b[0])  # object a's channels differ from b's
    with pytest.raises(ValueError, match="power of 2"):
        CoordsNet(CoordsModelConfig(), CoordsLossConfig(), ["a"], 96)


# --- the file and the PnP -----------------------------------------------------------------------------------------


def test_write_epropnp_round_trip_and_refusals(tmp_path):
    rng = np.random.default_rng(1)
    x3d, x2d, w2d = rng.normal(size=(4096, 3)), rng.normal(size=(4096, 2)), rng.random((4096, 2))
    path = tmp_path / "a" / "k00_epropnp.pkl"
    path.parent.mkdir()
    write_epropnp(path, x3d, x2d, w2d)
    raw = safe_load_pickle(path)  # the official layout: a plain dict of float32 arrays
    assert sorted(raw) == ["w2d", "x2d", "x3d"] and all(v.dtype == np.float32 for v in raw.values())
    e = read_epropnp(path)
    np.testing.assert_allclose(e.x3d, x3d.astype(np.float32))
    np.testing.assert_allclose(e.w2d, w2d.astype(np.float32))
    for bad in ({"w2d": -w2d}, {"x2d": x2d[:10]}, {"x3d": np.full((4096, 3), np.nan)}):
        args = {"x3d": x3d, "x2d": x2d, "w2d": w2d, **bad}
        with pytest.raises(ValueError):
            write_epropnp(tmp_path / "b.pkl", **args)
        assert not (tmp_path / "b.pkl").exists()


def test_pnp_recovers_a_known_pose_and_errors_measure_it():
    rng = np.random.default_rng(2)
    R, t = _rot([1, 0.5, -0.3], 65), np.array([0.1, -0.05, 2.5])
    x3d = rng.uniform(-0.2, 0.2, (500, 3))
    x2d = _project(x3d, R, t) + rng.normal(0, 0.5, (500, 2))
    w2d = np.ones((500, 2))
    x2d[:50] += rng.uniform(-80, 80, (50, 2))  # outliers: RANSAC drops them
    R_hat, t_hat = solve_pnp(x3d, x2d, w2d, K)
    rot, trans = pose_error(R_hat, t_hat, R, t)
    assert rot < 1.0 and trans < 1.0
    assert pose_error(_rot([0, 0, 1], 30) @ R, t + [0, 0, 0.05], R, t) == pytest.approx((30.0, 5.0), abs=1e-6)
    w2d[:] = 0  # no weight anywhere: no pose
    assert solve_pnp(x3d, x2d, w2d, K) is None


# --- training, resume, and the correspondence files ------------------------------------------------------------


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """One backpack instance, 4 views at 256 × 192 (a few seconds of rasterising)."""
    from hoi.config import load_config
    from render.config import RenderConfig
    from render.pipeline import render_dataset

    data = tmp_path_factory.mktemp("coords") / "set"
    sets = [f"out={data}", "instances=1", "views=4", "resolution=[256,192]", "contact_sheet=false", "seed=3",
            "synthetic.objects=[backpack]"]  # fmt: skip
    render_dataset(load_config(RenderConfig, None, sets), progress=False)
    return data


TINY = ["data.input_size=64", "data.test_fraction=0", "model.head_channels=32", "trainer.batch_size=4",
        "trainer.val_every=0", "trainer.progress=false", "trainer.lr=2e-3", "data.shift=0", "data.scale=0",
        "trainer.checkpoint_every=1000"]  # fmt: skip


@pytest.fixture(scope="module")
def trained(rendered, tmp_path_factory):
    from train.coords.run import train_coords_main

    run = tmp_path_factory.mktemp("coords_run") / "run"
    # one step per epoch (4 views, batch 4): 160 steps, the last 40 at a tenth of the rate
    train_coords_main(
        None, [f"suite:{rendered}"], run, False, [*TINY, "trainer.max_steps=160", "trainer.drop_lr_at=120"]
    )
    return run


def test_a_few_steps_on_one_instance_place_it_better_than_chance(rendered, trained):
    from hoi.datasets.masks import read_image
    from hoi.datasets.suite import SuiteDataset
    from train.coords.predict import predict_correspondences
    from train.coords.run import load_coords_model

    model, cfg = load_coords_model(trained)
    assert list(cfg.objects) == ["backpack"]
    ds = SuiteDataset(rendered)
    key = ds.instance_ids()[0]
    errors, chance = [], []
    rng = np.random.default_rng(0)
    for view in ds.views(key):
        ann = ds.view(key, view)
        pred = predict_correspondences(
            model, [read_image(ds.view_path(key, view, "color"))], [ann.object_box], ["backpack"]
        )[0]
        R, t = ann.instance.object_pose()
        sol = solve_pnp(pred["x3d"], pred["x2d"], pred["w2d"], ann.K)
        assert sol is not None
        errors.append(pose_error(*sol, R, t)[0])
        q = rng.normal(size=4)  # a uniformly random rotation is what chance gives
        chance.append(pose_error(_quat(q / np.linalg.norm(q)), t, R, t)[0])
    assert np.median(errors) < 30.0 < np.median(chance)


def _quat(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def test_resume_continues_and_refuses_changed_settings(rendered, tmp_path):
    from train.coords.run import train_coords_main

    run = tmp_path / "run"
    train_coords_main(None, [f"suite:{rendered}"], run, False, [*TINY, "trainer.max_steps=2"])
    result = train_coords_main(None, (), run, True, ["trainer.max_steps=4"])
    assert result.global_step == 4
    with pytest.raises(ValueError, match="model.head_channels"):
        train_coords_main(None, (), run, True, ["trainer.max_steps=6", "model.head_channels=16"])


def test_correspondences_for_a_suite_set_feed_the_evaluator(rendered, trained, tmp_path):
    from hoi.datasets.suite import SuiteDataset
    from train.coords.predict import CorrespondencesTask, correspondences_main
    from train.eval.observations import real_observations

    out = tmp_path / "pred"
    files = correspondences_main(CorrespondencesTask(checkpoint=trained, data=f"suite:{rendered}", out=out))
    ds = SuiteDataset(rendered)
    key = ds.instance_ids()[0]
    assert files == [out / key / f"k{v:02d}_epropnp.pkl" for v in ds.views(key)]
    ann = ds.view(key, 0)
    obs = real_observations(ann.K, correspondences=files[0], image_size=(ann.width, ann.height))
    assert obs.x3d.shape == (1, 4096, 3) and (obs.w2d >= 0).all()
    np.testing.assert_allclose(obs.x2d[0].numpy(), epropnp_grid(ann.object_box), atol=1e-3)


def test_correspondences_for_photos_and_their_refusals(rendered, trained, tmp_path):
    from hoi.datasets.suite import SuiteDataset
    from train.coords.predict import CorrespondencesTask, correspondences_main

    ds = SuiteDataset(rendered)
    key = ds.instance_ids()[0]
    photo = ds.view_path(key, 1, "color")
    box = list(ds.view(key, 1).object_box)
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({f"{key}/{photo.name}": {"box": box, "object": "backpack"}}))
    task = CorrespondencesTask(checkpoint=trained, images=rendered, boxes=boxes, out=tmp_path / "out")
    (written,) = correspondences_main(task)
    assert written == tmp_path / "out" / key / f"{photo.stem}.object_coor.backpack.pkl"
    x0, y0, _side = grid_square(box)
    np.testing.assert_allclose(read_epropnp(written).x2d[0], (x0, y0), atol=1e-3)
    for entry, message in (
        ({"box": box, "object": "chair"}, "field 'object'"),
        ({"box": box[:3], "object": "backpack"}, "field 'box'"),
        ({"box": [10, 10, 5, 20], "object": "backpack"}, "x2 > x1"),
    ):
        boxes.write_text(json.dumps({f"{key}/{photo.name}": entry}))
        with pytest.raises(ValueError, match=message):
            correspondences_main(task)
    boxes.write_text(json.dumps({"../outside.jpg": {"box": box, "object": "backpack"}}))
    with pytest.raises(ValueError, match="photo"):
        correspondences_main(task)


@needs_reference_demo
def test_correspondences_on_the_reference_photo_match_the_official_grid(trained, tmp_path):
    """The real BEHAVE photo, in the keyboard mask's box: the file is named as the official one, its grid lies
    where the official EPro-PnP file's does (that one rounds the crop to even pixels), and the evaluator reads it.
    The network knows only a backpack: this checks the layout, not the coordinates."""
    from hoi.datasets.masks import mask_bbox, read_mask
    from train.coords.predict import CorrespondencesTask, correspondences_main
    from train.eval.observations import real_observations

    folder = REFERENCE_DEMO / "multi_objects"
    stem = "3_4_keyboard_typing_026_3"
    box = [int(v) for v in mask_bbox(read_mask(folder / f"{stem}.object_mask.keyboard.jpg"))]
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({f"{stem}.color.jpg": {"box": box, "object": "backpack"}}))
    task = CorrespondencesTask(checkpoint=trained, images=folder, boxes=boxes, out=tmp_path / "out")
    (written,) = correspondences_main(task)
    assert written == tmp_path / "out" / f"{stem}.object_coor.backpack.pkl"
    ours, official = read_epropnp(written), read_epropnp(folder / f"{stem}.object_coor.keyboard.pkl")
    (corner, step, _) = REFERENCE_EPROPNP["keyboard"]
    np.testing.assert_allclose(official.x2d[0], corner)
    np.testing.assert_allclose(ours.x2d[0], corner, atol=2.0)
    np.testing.assert_allclose(ours.x2d[1, 0] - ours.x2d[0, 0], step, rtol=0.01)
    np.testing.assert_allclose(ours.x2d, official.x2d, atol=3.0)  # every cell within the rounding of the crop
    K = np.array(
        [[979.7844, 0, 1018.952], [0, 979.840, 779.486], [0, 0, 1]]
    )  # the demo camera (method.md §9.9)
    obs = real_observations(K, correspondences=written, image_size=(2048, 1536))
    assert obs.x3d.shape == (1, 4096, 3) and (obs.w2d >= 0).all() and obs.w2d.sum() > 0
