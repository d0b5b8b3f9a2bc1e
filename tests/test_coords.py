"""The object-coordinate network: its crop and grid against EPro-PnP's layout, its loss against hand values, the
symmetries of templates against brute force, the PnP and its measurement against known poses, and a few
training steps on one instance against chance (docs/correspondences.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import REFERENCE_DEMO, REFERENCE_EPROPNP, needs_reference_demo

from hoi.datasets.epropnp import GRID_SIZE, epropnp_grid, grid_square, read_epropnp, write_epropnp
from hoi.io.safe_pickle import safe_load_pickle
from train.coords.data import grid_crop, grid_targets, half_extent, held_out, jittered_box
from train.coords.network import (
    CoordsLossConfig,
    CoordsModelConfig,
    CoordsNet,
    coords_terms,
    pixel_weights,
    reprojection_cells,
)
from train.coords.pnp import pose_error, solve_pnp
from train.coords.symmetry import (
    IDENTITY,
    Symmetry,
    padded_rotations,
    resolve_symmetry,
    symmetric_rotation_error,
    template_symmetry,
)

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


def test_held_out_takes_a_share_of_each_object_by_the_ids_coin():
    from hoi.instance import sample_seed

    objects = {f"{i:06d}": ("chair" if i % 4 == 0 else "ball") for i in range(40)}  # 10 chairs, 30 balls
    held = held_out(objects, 0.1, seed=3)
    chairs = sorted(k for k, n in objects.items() if n == "chair")
    by_coin = sorted(chairs, key=lambda k: sample_seed(3, "coords-val", k))
    assert sorted(k for k in held if objects[k] == "chair") == sorted(by_coin[:1])  # round(0.1 · 10)
    assert sum(objects[k] == "ball" for k in held) == 3
    assert (
        held_out(dict(reversed(list(objects.items()))), 0.1, seed=3) == held
    )  # the ids decide, not the order
    assert held_out({"a": "x"}, 0.5, seed=0) == set()  # an object keeps one instance to train on
    assert held_out(objects, 0.0, seed=0) == set()


def test_half_extent():
    v = np.array([[-0.1, -0.2, 0.0], [0.3, 0.2, 0.0]])
    np.testing.assert_allclose(half_extent(v), [0.2, 0.2, 1e-3])


# --- the loss --------------------------------------------------------------------------------------------------


def _batch_from_pose(R, t, side=90.0, box=(40, 30, 100, 70), shift_px=0.0, extent=(0.2, 0.1, 0.15)):
    """Cells whose x3d project exactly onto their own pixel (+ shift_px in x): noc = x3d / extent."""
    x2d = epropnp_grid(box)
    extent = np.asarray(extent)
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


def test_the_nll_trains_the_weights_and_leaves_the_coordinates_to_the_l1():
    """The gradient reaching the coordinates is the L1's, by hand: sign(noc − target) / (3 · visible cells);
    the weights get the NLL's, (|r| − 1/w) / (2 · visible cells). With the NLL's pull on the coordinates
    switched back on, it outweighs the L1's many times over on a crop of this size (why it is off)."""
    R, t = _rot([0.2, 1, 0], 30), np.array([0.0, 0.0, 2.0])
    batch = _batch_from_pose(R, t, shift_px=4.0)
    on = np.zeros((GRID_SIZE, GRID_SIZE))
    on[10:50, 5:40] = 1
    batch["on"] = torch.as_tensor(on, dtype=torch.float32)[None]
    noc = (batch["noc"] + torch.randn_like(batch["noc"]) * 0.2).requires_grad_(True)
    w = torch.full((1, 2, GRID_SIZE, GRID_SIZE), 0.7, requires_grad=True)
    cfg = CoordsLossConfig()
    terms = coords_terms(noc, w, batch, cfg)
    g_noc, g_w = torch.autograd.grad(terms["coord"] + terms["reprojection"] + terms["off_object"], [noc, w])
    n_on = on.sum()
    want = np.sign((noc - batch["noc"]).detach().numpy()) * on / (3 * n_on)
    np.testing.assert_allclose(g_noc.numpy(), want, atol=1e-9)
    r = reprojection_cells(noc.detach(), batch).abs().clamp(max=cfg.max_residual)[0].numpy()  # (4096, 2)
    want_w = np.where(on.reshape(-1, 1) > 0, (r - 1 / 0.7) / (2 * n_on), 1 / (2 * (on.size - n_on)))
    np.testing.assert_allclose(g_w[0].permute(1, 2, 0).reshape(-1, 2).numpy(), want_w, rtol=1e-4, atol=1e-9)
    full = CoordsLossConfig(reprojection_coord_grad=1.0)
    nll = coords_terms(noc, w, batch, full)["reprojection"]
    assert float(nll.detach()) == pytest.approx(float(terms["reprojection"].detach()), rel=1e-6)  # same value
    (g_nll,) = torch.autograd.grad(nll, noc)
    assert float(g_nll.norm()) > 5 * float(np.linalg.norm(want))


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


# --- symmetries --------------------------------------------------------------------------------------------------


def _signed_permutations() -> list[np.ndarray]:
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            out.append(M)
    return out


def _as_set(rotations) -> set:
    return {tuple(np.round(R, 6).ravel() + 0.0) for R in rotations}


@pytest.mark.parametrize("size", [(0.25, 0.22, 0.25), (0.45, 0.03, 0.15), (0.3, 0.3, 0.3)])
def test_box_symmetries_are_the_rotations_that_keep_its_corners(size):
    """Brute force: of the 48 signed permutations, the proper ones that map the corner set onto itself."""
    import itertools

    import trimesh

    box = trimesh.creation.box(extents=size)
    corners = np.array(list(itertools.product(*[(-s / 2, s / 2) for s in size])))
    want = [
        M
        for M in _signed_permutations()
        if np.linalg.det(M) > 0 and _as_set(corners @ M.T) == _as_set(corners)
    ]
    got = template_symmetry(box.vertices, box.faces)
    assert not got.sphere and got.order == len(want) and _as_set(got.rotations) == _as_set(want)
    np.testing.assert_allclose(got.rotations[0], np.eye(3))
    assert len(want) == {1: 24, 2: 8, 3: 4}[len(set(size))]  # distinct sides: a cube's 24 down to 4


def test_template_symmetry_of_a_sphere_a_three_legged_stool_and_the_chair():
    import trimesh

    from hoi.objects import DEFAULT_OBJECTS

    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.12)
    assert template_symmetry(ball.vertices, ball.faces).sphere
    cap = ball.submesh([np.nonzero(ball.triangles_center[:, 2] > 0)[0]], append=True)
    assert not template_symmetry(cap.vertices, cap.faces).sphere  # all points at one radius, not a sphere
    stool = DEFAULT_OBJECTS["stool"]()
    v = stool.vertices - stool.vertices.mean(axis=0)
    got = template_symmetry(v, stool.faces)  # three legs 120° apart about y
    want = [_rot([0, 1, 0], a) for a in (0, 120, 240)]
    assert got.order == 3 and _as_set(np.round(got.rotations, 5)) == _as_set(np.round(want, 5))
    chair = DEFAULT_OBJECTS["chair"]()
    got = template_symmetry(chair.vertices - chair.vertices.mean(axis=0), chair.faces)
    assert got.order == 1 and not got.sphere  # its back tells front from back


def _with_symmetry(batch, symmetry: Symmetry, order: int):
    return {
        **batch,
        "symmetry": torch.as_tensor(padded_rotations(symmetry, order))[None],
        "sphere": torch.tensor([float(symmetry.sphere)]),
    }


def test_a_symmetric_equivalent_prediction_costs_nothing():
    """Known transform: the coordinates of the same pixels under an equivalent pose (R S, t) are Sᵀ x; with the
    object's group the loss resolves them to zero coordinate error and zero residual, without it they are
    far off. A sphere's camera-aligned coordinates R x likewise, with pose I."""
    R, t = _rot([0.3, 1, 0.2], 50), np.array([0.05, -0.02, 2.0])
    batch = _batch_from_pose(R, t, extent=(0.2, 0.1, 0.2))  # square in x, z: the 8 rotations of a box
    corners = np.array([[x, y, z] for x in (-0.2, 0.2) for y in (-0.1, 0.1) for z in (-0.2, 0.2)])
    group = Symmetry(np.stack([M for M in _signed_permutations() if np.linalg.det(M) > 0 and _as_set(corners @ M.T) == _as_set(corners)]))  # fmt: skip
    S = _rot([0, 1, 0], 90) @ _rot([1, 0, 0], 180)
    assert any(np.allclose(S, G) for G in group.rotations)
    e = batch["half_extent"][0].numpy()
    x = batch["noc"][0].numpy().transpose(1, 2, 0) * e
    equivalent = torch.as_tensor((x @ S / e).transpose(2, 0, 1), dtype=torch.float32)[None]  # Sᵀ x per cell
    w = torch.ones(1, 2, GRID_SIZE, GRID_SIZE)
    plain = coords_terms(equivalent, w, batch, CoordsLossConfig())
    assert float(plain["coord"]) > 0.3
    for sym, pred in ((group, equivalent), (Symmetry(np.eye(3)[None], sphere=True), None)):
        if pred is None:  # the sphere: camera-aligned coordinates
            pred = torch.as_tensor((x @ R.T / e).transpose(2, 0, 1), dtype=torch.float32)[None]
        b = _with_symmetry(batch, sym, 8)
        terms = coords_terms(pred, w, b, CoordsLossConfig())
        assert float(terms["coord"]) < 1e-5
        assert float(terms["reprojection"]) < 1e-2  # w·|r| − log w at w = 1: the residual alone
        target, R_res = resolve_symmetry(pred, b)
        torch.testing.assert_close(target, pred, atol=1e-5, rtol=0)
    np.testing.assert_allclose(R_res[0].numpy(), np.eye(3), atol=1e-6)
    b = _with_symmetry(batch, IDENTITY, 8)  # padded with the identity: the plain loss
    assert float(coords_terms(equivalent, w, b, CoordsLossConfig())["coord"]) == pytest.approx(
        float(plain["coord"])
    )


def test_rotation_error_modulo_the_symmetry():
    R_gt = _rot([1, 2, 0.5], 70)
    group = Symmetry(np.stack([_rot([0, 1, 0], a) for a in (0, 90, 180, 270)]))
    R = R_gt @ _rot([0, 1, 0], 90)  # an equivalent pose: 90° plain, 0° modulo the symmetry
    assert pose_error(R, np.zeros(3), R_gt, np.zeros(3))[0] == pytest.approx(90.0)
    assert symmetric_rotation_error(R, R_gt, group) == pytest.approx(0.0, abs=1e-5)
    assert symmetric_rotation_error(R @ _rot([1, 0, 0], 10), R_gt, group) == pytest.approx(10.0, abs=1e-5)
    assert symmetric_rotation_error(R, R_gt, IDENTITY) == pytest.approx(90.0)
    assert symmetric_rotation_error(R, R_gt, Symmetry(np.eye(3)[None], sphere=True)) is None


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


def test_the_same_renders_in_another_folder_give_the_same_training_crops(rendered, tmp_path):
    """The jitter's seed comes from (seed, epoch, source position, instance, view), not from the path."""
    import shutil

    from train.coords.data import CoordsDataConfig, CoordsDataset

    copy = tmp_path / "elsewhere" / "renamed"
    shutil.copytree(rendered, copy)

    def items(path):
        cfg = CoordsDataConfig(sources=(f"suite:{path}",), test_fraction=0.0, input_size=64, seed=5)
        ds = CoordsDataset(cfg, ["backpack"], "train")
        ds.epoch = 2
        return [ds[i] for i in range(len(ds))]

    a, b = items(rendered), items(copy)
    assert len(a) == len(b) == 4
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for key in x:
            torch.testing.assert_close(x[key], y[key], rtol=0, atol=0)
    # the jitter is on: another epoch draws other crops
    cfg = CoordsDataConfig(sources=(f"suite:{copy}",), test_fraction=0.0, input_size=64, seed=5)
    ds = CoordsDataset(cfg, ["backpack"], "train")
    ds.epoch = 3
    assert not torch.equal(ds[0]["image"], a[0]["image"])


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


def _gt_files(ds, out, rotate=None):
    """EPro-PnP files from the rendered coordinate maps (``rotate`` · x per cell), weight 1 on the visible
    object: what a perfect network would write (or one off by a known rotation)."""
    from hoi.datasets.epropnp import read_at_cells
    from hoi.datasets.masks import read_mask
    from render.exr import read_exr

    rotate = np.eye(3) if rotate is None else rotate
    for key in ds.instance_ids():
        for view in ds.views(key):
            ann = ds.view(key, view)
            x2d = epropnp_grid(ann.object_box)
            on, _ = read_at_cells(read_mask(ds.view_path(key, view, "object_mask")).astype(bool), x2d)
            x3d, _ = read_at_cells(read_exr(ds.view_path(key, view, "object_coords")), x2d)
            w2d = np.repeat(on[:, None].astype(np.float64), 2, axis=1)
            (out / key).mkdir(parents=True, exist_ok=True)
            write_epropnp(out / key / f"k{view:02d}_epropnp.pkl", x3d @ rotate.T, x2d, w2d)


def test_measure_recovers_the_truth_and_a_known_rotation(rendered, tmp_path):
    """GT correspondences give the GT pose; the same points turned by 30° about the template origin give a
    pose 30° off at the same translation, and a coordinate error of the turn's mean chord (the backpack has
    no rotational symmetry to absorb it)."""
    from hoi.datasets.suite import SuiteDataset
    from train.coords.measure import MeasureTask, measure_main

    ds = SuiteDataset(rendered)
    _gt_files(ds, tmp_path / "gt")
    out = tmp_path / "errors.json"
    report = measure_main(MeasureTask(data=f"suite:{rendered}", correspondences=tmp_path / "gt", out=out))
    s = report["objects"]["backpack"]
    assert s["views"] == len(ds.views(ds.instance_ids()[0])) and s["failed"] == 0
    # the coordinates are read at the nearest pixel of a cell, up to half a pixel away: not quite exact
    assert s["rotation_deg"] < 2 and s["rotation_sym_deg"] < 2 and s["translation_cm"] < 2
    assert s["coord_error_mm"] < 0.01 and s["chance_rotation_sym_deg"] > 60
    assert json.loads(out.read_text())["all"]["views"] == s["views"]
    Q = _rot([0, 1, 0], 30)
    _gt_files(ds, tmp_path / "turned", rotate=Q)
    turned = measure_main(MeasureTask(data=f"suite:{rendered}", correspondences=tmp_path / "turned"))
    s = turned["objects"]["backpack"]
    assert s["rotation_deg"] == pytest.approx(30.0, abs=2) and s["translation_cm"] < 2
    chords = []
    for path in sorted((tmp_path / "gt").glob("*/k*_epropnp.pkl")):
        e = read_epropnp(path)
        x = e.x3d[e.w2d[:, 0] > 0]
        chords.append(np.linalg.norm(x @ Q.T - x, axis=1).mean())
    assert s["coord_error_mm"] == pytest.approx(1000 * np.median(chords), rel=1e-3)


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
