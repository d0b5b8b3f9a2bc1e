"""Training data: sources, mixing rules, the batch on a tiny rendered set, keypoints, errors (docs/method.md §5.1, §6)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from hoi.objects import make_default_object
from train.data.crop import CropConfig, crop_affine, to_crop_normalised, warp_points
from train.data.dataset import (
    KEYPOINTS_FILE,
    DataConfig,
    TrainDataset,
    build_loader,
    farthest_point_keypoints,
    object_keypoints,
    select_alpha_views,
    sources_from_cli,
)
from train.data.sample import Sample, parse_source
from train.data.sources import load_source

OBJECTS = (
    "backpack",
    "basketball",
    "boxlarge",
    "boxmedium",
    "boxsmall",
    "chair",
    "keyboard",
    "stool",
    "suitcase",
    "tablesmall",
    "trashbin",
    "yogaball",
    "yogamat",
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """3 instances × 2 views at 64×48, suite and official layouts."""
    from hoi.config import load_config
    from render.config import RenderConfig
    from render.pipeline import render_dataset

    out = tmp_path_factory.mktemp("tiny") / "set"
    cfg = load_config(
        RenderConfig,
        None,
        [f"out={out}", "instances=3", "views=2", "resolution=[64,48]", "contact_sheet=false", "layout=both"],
    )
    render_dataset(cfg, progress=False)
    return out


@pytest.fixture(scope="module")
def anny():
    from hoi.body import build_body_model

    return build_body_model("anny")


def _cfg(tiny, **kw) -> DataConfig:
    base = dict(real=(f"suite:{tiny}",), crop=CropConfig(size=64), num_workers=0, test_fraction=0.0)
    return DataConfig(**{**base, **kw})


# --- the batch ------------------------------------------------------------------------------------------------


def test_batch_shapes_and_types(tiny, anny):
    big = np.zeros((1500, 1500, 3), np.uint8)
    cv2.warpAffine(
        big, np.eye(2, 3), (1500, 1500)
    )  # a parallel cv2 call in the parent: forked workers must not hang
    cfg = _cfg(tiny, num_workers=2)
    loader = build_loader(cfg, OBJECTS, batch_size=3, body=anny, epoch=1, timeout=60)
    batch = next(iter(loader))
    shapes = {
        "image": (3, 3, 64, 64),
        "box_size": (3,),
        "box_center": (3, 2),
        "focal": (3, 2),
        "principal": (3, 2),
        "pose": (3, 22, 3, 3),
        "shape": (3, 6),
        "joints_3d": (3, 22, 3),
        "joints_2d": (3, 22, 2),
        "t_hoi": (3, 3),
        "R_rel": (3, 3, 3),
        "t_rel": (3, 3),
        "object_label": (3,),
        "object_kpts_3d": (3, 16, 3),
        "object_kpts_2d": (3, 16, 2),
        "object_kpts_weight": (3, 16),
        "visible_ratio": (3,),
        "is_augmented": (3,),
    }
    for key, shape in shapes.items():
        assert tuple(batch[key].shape) == shape, key
        want = {"object_label": torch.int64, "is_augmented": torch.bool}.get(key, torch.float32)
        assert batch[key].dtype == want, key
    assert isinstance(batch["sample_id"], list) and len(batch["sample_id"]) == 3
    assert torch.allclose(
        batch["pose"] @ batch["pose"].transpose(-1, -2), torch.eye(3).expand(3, 22, 3, 3), atol=1e-5
    )
    assert torch.allclose(batch["joints_3d"][:, 0], torch.zeros(3, 3))  # root-relative
    # ImageNet-normalised: black border pixels read −mean/std.
    assert batch["image"].min() >= -2.2 and batch["image"].max() <= 2.7


def test_gt_matches_the_renderer_and_the_pelvis_lies_on_the_mask(tiny, anny):
    """Eval crop (rot = 0): 3-D joints projected = the renderer's params.json 2-D joints; the GT pelvis,
    through the camera formula, lands on the person mask in the image and in the crop."""
    from hoi.datasets.suite import SuiteDataset
    from train.data.camera import cam_from_pelvis

    ds = TrainDataset(_cfg(tiny), OBJECTS, body=anny, train=False)
    suite = SuiteDataset(tiny)
    assert len(ds) == 6
    for i in range(len(ds)):
        s, b = ds.samples[i], ds[i]
        ann = suite.view(s.instance_id, s.view)
        A = crop_affine(b["box_center"].double().numpy(), float(b["box_size"]), 0.0, 64)
        ref = to_crop_normalised(warp_points(ann.joints_2d, A), 64)
        assert np.abs(ref - b["joints_2d"].numpy()).max() < 1e-4
        cam = cam_from_pelvis(
            *(b[k][None].double() for k in ("t_hoi", "box_center", "box_size", "focal", "principal"))
        )
        assert np.allclose(cam[0, 1:].numpy(), b["joints_2d"][0].numpy(), atol=1e-5)
        px = b["box_center"].numpy() + cam[0, 1:].numpy() * float(b["box_size"])
        mask = cv2.imread(str(s.person_mask_path), cv2.IMREAD_GRAYSCALE) > 127
        x, y = np.round(px).astype(int)
        assert mask[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2].any(), s.sample_id
        patch_mask = cv2.warpAffine(mask.astype(np.uint8) * 255, A, (64, 64)) > 0
        u, v = ((b["joints_2d"][0].numpy() + 0.5) * 64).round().astype(int)
        assert patch_mask[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2].any(), s.sample_id
        # Object keypoints (box corners / ball centre) project inside the crop near the object.
        w = b["object_kpts_weight"].numpy() > 0
        assert np.abs(b["object_kpts_2d"].numpy()[w]).max() < 1.0


def test_rotation_augmentation_is_consistent(tiny, anny):
    """Training crops with rotation: the pelvis through the camera formula is the warped pelvis; the
    global orientation is premultiplied by R_z(−rot); the rotated 3-D joints projected with the local
    camera match the warped 2-D joints as well as they do without rotation (same crop, rot = 0: the
    draws are the same), and far better than unrotated joints."""
    from train.data.camera import cam_from_pelvis, project_local

    rotating = TrainDataset(_cfg(tiny, crop=CropConfig(size=64, rotation_prob=1.0)), OBJECTS, body=anny)
    still = TrainDataset(_cfg(tiny, crop=CropConfig(size=64, rotation_prob=0.0)), OBJECTS, body=anny)

    def local_error(b, joints):
        cam = cam_from_pelvis(
            *(b[k][None].double() for k in ("t_hoi", "box_center", "box_size", "focal", "principal"))
        )
        assert np.allclose(cam[0, 1:].numpy(), b["joints_2d"][0].numpy(), atol=1e-5)
        # These boxes are ~40 px, far from the release's S = 256, so the local camera takes the box as S
        # (true depth); the off-axis approximation remains (up to ~0.07 in these 64×48 renders).
        f, S = b["focal"][None].double(), b["box_size"][None].double()
        return (project_local(joints[None], cam, f, crop_size=S)[0] - b["joints_2d"]).abs().max().item()

    strong = 0
    for epoch in range(3):
        rotating.set_epoch(epoch)
        still.set_epoch(epoch)
        for i in range(len(rotating)):
            b, b0, s = rotating[i], still[i], rotating.pick(i)
            assert torch.equal(b["box_center"], b0["box_center"]) and torch.equal(
                b["box_size"], b0["box_size"]
            )
            Rz = b["pose"][0].double().numpy() @ s.instance.pose[0].T  # R_z(−rot)
            assert np.allclose(Rz[2], [0, 0, 1], atol=1e-5)
            rot = np.degrees(np.arctan2(-Rz[1, 0], Rz[0, 0]))
            err = local_error(b, b["joints_3d"].double())
            err0 = local_error(b0, b0["joints_3d"].double())
            assert err < 1.25 * err0 + 2e-3, (s.sample_id, rot, err, err0)
            if abs(rot) > 10:
                plain = local_error(b, b["joints_3d"].double() @ torch.tensor(Rz))
                assert plain > 2 * err, (s.sample_id, rot, plain, err)
                strong += 1
    assert strong >= 3


def test_crops_are_seeded_by_epoch_and_sample(tiny, anny):
    ds = TrainDataset(_cfg(tiny), OBJECTS, body=anny)
    a, b = ds[2], ds[2]
    assert torch.equal(a["image"], b["image"]) and torch.equal(a["box_center"], b["box_center"])
    ds.set_epoch(1)
    c = ds[2]
    assert not torch.equal(a["box_center"], c["box_center"])
    plain = TrainDataset(_cfg(tiny), OBJECTS, body=anny, train=False)
    box = plain.samples[2].hoi_box
    assert np.allclose(plain[2]["box_center"].numpy(), [(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])


def test_release_normalisation_flag(tiny, anny):
    std = TrainDataset(_cfg(tiny), OBJECTS, body=anny, train=False)[0]["image"]
    rel = TrainDataset(
        _cfg(tiny, crop=CropConfig(size=64, release_normalisation=True)), OBJECTS, body=anny, train=False
    )[0]["image"]
    mean = torch.tensor([0.485, 0.456, 0.406])[:, None, None]
    s = torch.tensor([0.229, 0.224, 0.225])[:, None, None]
    pixels = std * s + mean  # 0–1 values
    assert torch.allclose(rel, (pixels * 255 - mean) / s, atol=1e-3)


def test_official_layout_gives_the_same_targets(tiny, anny):
    ds = TrainDataset(
        _cfg(tiny, real=(), augmented=(f"official-aug:{tiny}",)), OBJECTS, body=anny, train=False
    )
    suite = TrainDataset(_cfg(tiny), OBJECTS, body=anny, train=False)
    assert len(ds) == len(suite) == 6
    by_t = {tuple(np.round(s.instance.t_hoi, 6)): s for s in suite.samples}
    for s in ds.samples:
        twin = by_t[tuple(np.round(s.instance.t_hoi, 6))]
        assert np.allclose(s.instance.pose, twin.instance.pose, atol=1e-6)
        assert np.allclose(s.instance.t_rel, twin.instance.t_rel, atol=1e-6)
    assert ds.describe_mix()["rule"] == "augmented only"
    assert bool(ds[0]["is_augmented"])


# --- mixing -----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ratio", [0.5, 0.2])
def test_augmented_share_matches_aug_ratio(tiny, anny, ratio):
    cfg = _cfg(tiny, augmented=(f"official-aug:{tiny}",), aug_ratio=ratio)
    ds = TrainDataset(cfg, OBJECTS, body=anny)
    assert len(ds) == 6  # an epoch has as many samples as the real list
    draws = [ds.pick(i).role for e in range(400) for i in range(len(ds)) if ds.set_epoch(e) is None]
    n = len(draws)
    share = sum(r == "augmented" for r in draws) / n
    assert abs(share - ratio) < 4 * np.sqrt(ratio * (1 - ratio) / n)  # binomial, 4σ
    picked = {ds.pick(0).sample_id for e in range(200) if ds.set_epoch(e) is None}
    assert len(picked & {s.sample_id for s in ds.aug}) >= 4  # uniformly random augmented samples
    mix = ds.describe_mix()
    assert (
        mix["rule"] == "replace"
        and mix["aug_ratio"] == ratio
        and mix["counts"] == {"real": 6, "augmented": 6}
    )
    json.dumps(mix)  # plain JSON for the log, the run folder and checkpoints
    none = TrainDataset(_cfg(tiny, augmented=(f"official-aug:{tiny}",), aug_ratio=0.0), OBJECTS, body=anny)
    assert all(none.pick(i).role == "real" for i in range(6))


def _fake_samples(views: int, instances: int = 2) -> list[Sample]:
    return [
        Sample(
            "suite:x",
            "augmented",
            f"i{i}",
            v,
            f"i{i}/k{v:02d}",
            Path("."),
            Path("."),
            Path("."),
            None,
            np.eye(3),
            1,
            1,
            1.0,
        )
        for i in range(instances)
        for v in range(views)
    ]


def test_alpha_keeps_the_papers_views(tiny, anny, tmp_path):
    samples = _fake_samples(12)
    for n, views in {
        2: [5, 11],
        3: [3, 7, 11],
        4: [2, 5, 8, 11],
        6: [1, 3, 5, 7, 9, 11],
        12: list(range(12)),
    }.items():
        kept = select_alpha_views(samples, n, where="x")
        assert sorted({s.view for s in kept}) == views and len(kept) == 2 * n
    with pytest.raises(ValueError, match=r"alpha_views=5 .*choose one of \[1, 2, 3, 4, 6, 12\]"):
        select_alpha_views(samples, 5, where="x")
    aug = tmp_path / "augmented"
    shutil.copytree(tiny, aug)  # one folder under both roles is refused
    ds = TrainDataset(_cfg(tiny, augmented=(f"suite:{aug}",), alpha_views=1), OBJECTS, body=anny)
    assert {s.view for s in ds.aug} == {1} and len(ds.aug) == 3 and len(ds.real) == 6  # real views untouched
    assert ds.describe_mix()["alpha_views"] == 1


# --- keypoints --------------------------------------------------------------------------------------------------


def test_default_keypoints_lie_on_the_templates():
    import trimesh

    table = json.loads(KEYPOINTS_FILE.read_text())["objects"]
    assert set(table) == set(OBJECTS)
    for name in OBJECTS:
        tpl = make_default_object(name)
        kp, w = object_keypoints(tpl)
        n = int(w.sum())
        assert kp.shape == (16, 3) and n == len(table[name]["names"]) and (w[n:] == 0).all()
        _, dist, _ = trimesh.proximity.closest_point(tpl.mesh, kp[:n])
        inside = name in ("basketball", "yogaball")  # the ball centre is BEHAVE's single ball keypoint
        if inside:
            assert np.allclose(kp[0], 0, atol=2e-3)  # centred template: the centre is the origin
        else:
            assert dist.max() < 2e-3, (name, dist.max())
        assert np.allclose(np.asarray(table[name]["xyz_centred"]), kp[:n], atol=1e-6)
    box = make_default_object("boxsmall")
    corners = object_keypoints(box)[0][:8]
    assert np.allclose(np.sort(np.abs(corners), axis=0), np.abs(box.vertices).max(0), atol=1e-9)
    # A coarser subdivision moves the vertex mean; the keypoints follow the geometry, not the mean.
    coarse = make_default_object("chair", max_edge=0.2)
    fine = make_default_object("chair")
    shift = object_keypoints(coarse)[0][:12] + coarse.offset - (object_keypoints(fine)[0][:12] + fine.offset)
    assert np.abs(shift).max() < 1e-9


def test_user_meshes_fall_back_to_farthest_points():
    from hoi.objects import ObjectTemplate

    g = np.random.default_rng(0)
    v = g.normal(size=(300, 3))
    tpl = ObjectTemplate("mine", v - v.mean(0), np.zeros((0, 3), np.int64), v.mean(0), source="mesh")
    kp, w = object_keypoints(tpl, fallback=6, seed=3)
    assert w.sum() == 6 and np.array_equal(kp, object_keypoints(tpl, fallback=6, seed=3)[0])
    fps = farthest_point_keypoints(tpl.vertices, 6, seed=1)
    # Greedy FPS: each new point is the vertex farthest from the ones before (brute force).
    for k in range(1, 6):
        d = np.linalg.norm(tpl.vertices[:, None] - fps[None, :k], axis=2).min(1)
        assert np.isclose(np.linalg.norm(fps[:k] - fps[k], axis=1).min(), d.max())


# --- errors -----------------------------------------------------------------------------------------------------


def test_source_errors(tiny, tmp_path, anny):
    with pytest.raises(ValueError, match="unknown kind 'behavee'"):
        parse_source(f"behavee:{tiny}")
    with pytest.raises(ValueError, match="expected 'kind:PATH'"):
        parse_source(str(tiny))
    with pytest.raises(FileNotFoundError, match=r"path .*nowhere does not exist"):
        parse_source(f"suite:{tmp_path / 'nowhere'}")
    with pytest.raises(FileNotFoundError, match="no manifest"):
        load_source(f"suite:{tmp_path}", "real")
    ratios = [s.visible_ratio for s in load_source(f"suite:{tiny}", "real", test_fraction=0.0).samples]
    assert len(ratios) == 6
    with pytest.raises(ValueError, match=r"no samples after filtering; 6 before .*min_visible_ratio"):
        load_source(f"suite:{tiny}", "real", test_fraction=0.0, min_visible_ratio=1.0 + 1e-9)
    with pytest.raises(ValueError, match=r"'test'.*no samples after filtering; 0 before"):
        load_source(f"suite:{tiny}", "real", split="test", test_fraction=0.0)
    with pytest.raises(ValueError, match=r"objects \['basketball'\] are not in the latent space"):
        TrainDataset(_cfg(tiny), [n for n in OBJECTS if n != "basketball"], body=anny)
    with pytest.raises(ValueError, match="needs the smplh body model"):
        load_source(f"behave:{tmp_path}", "real")
    with pytest.raises(ValueError, match="no sources"):
        TrainDataset(DataConfig(), OBJECTS)


def test_split_by_instance(tiny):
    train = load_source(f"suite:{tiny}", "real", test_fraction=0.5, seed=1)
    try:
        test_ids = {
            s.instance_id
            for s in load_source(f"suite:{tiny}", "real", split="test", test_fraction=0.5, seed=1).samples
        }
    except ValueError:
        test_ids = set()
    train_ids = {s.instance_id for s in train.samples}
    assert not train_ids & test_ids and len(train_ids | test_ids) == 3
    assert all(
        len([s for s in train.samples if s.instance_id == k]) == 2 for k in train_ids
    )  # whole instances
    (tiny / "split.json").write_text(json.dumps({"train": ["000001"], "test": ["000000", "000002"]}))
    try:
        assert {s.instance_id for s in load_source(f"suite:{tiny}", "real").samples} == {"000001"}
    finally:
        (tiny / "split.json").unlink()


# --- a real-data source on the BEHAVE fixture -------------------------------------------------------------------


def test_behave_source_on_the_fixture(tmp_path):
    from body_fixtures import write_fake_smplh
    from dataset_fixtures import write_behave_fixture

    from hoi.body import build_body_model
    from hoi.datasets.behave import BehaveDataset

    root = write_behave_fixture(tmp_path / "B", variants={"stackflow"})
    body = build_body_model("smplh", model_dir=write_fake_smplh(tmp_path / "models", 0), gender="male")
    src = load_source(f"behave:{root}", "real", split="test", body=body, min_visible_ratio=0.0)
    # Frame 1 has full masks for all 4 Kinects (StackFLOW's half-res ones, k1's full-res one); frame 2 only k1.
    assert src.before_filter == 5 and len(src.samples) == 5
    assert sorted(s.object_mask_scale for s in src.samples) == [1.0, 1.0, 2.0, 2.0, 2.0]
    anns = {
        (a.frame, a.camera): a for k in range(4) for a in BehaveDataset(root).annotations("test", camera=k)
    }
    for s in src.samples:
        ann = anns[(s.instance_id.split("/")[1], s.view)]
        R, t = s.instance.object_pose()
        R_ref, t_ref = ann.object_in_camera()
        assert np.allclose(R, R_ref, atol=1e-9) and np.allclose(t, t_ref, atol=1e-9)
        assert 0.0 < s.visible_ratio <= 1.0
    k1 = next(s for s in src.samples if s.view == 1)
    assert k1.visible_ratio < 0.95  # the fixture's amodal k1 mask is taller than the visible one
    ds = TrainDataset(
        DataConfig(real=(f"behave:{root}",), crop=CropConfig(size=32), min_visible_ratio=0.0, num_workers=0),
        ["chairwood"],
        split="test",
        body=body,
    )
    b = ds[0]
    assert b["image"].shape == (3, 32, 32) and b["shape"].shape == (10,)
    assert b["object_kpts_weight"].sum() == 8  # user mesh: farthest-point keypoints
    assert ds.describe_mix()["body_model"] == "smplh"


def test_validation_set_skips_sources_without_a_test_split(tiny, anny):
    cfg = _cfg(tiny, augmented=(f"official-aug:{tiny}",), test_fraction=0.5)
    try:
        val = TrainDataset(cfg, OBJECTS, body=anny, split="test")
    except ValueError as err:  # the seeded split put every instance in train
        assert "no test samples in any source" in str(err)
    else:
        assert val.describe_mix()["rule"] == "none (validation)" and not val.aug
        assert {s.role for s in val.real} == {"real"}
    with pytest.raises(ValueError, match="no test samples in any source"):
        TrainDataset(_cfg(tiny, augmented=(f"official-aug:{tiny}",)), OBJECTS, body=anny, split="test")


def test_background_replacement_in_the_dataset(tiny, anny, tmp_path):
    """With the folder's one image (solid colour) and no jitter, every crop pixel away from the
    person ∪ amodal-object mask shows the background colour; the HOI pixels are the render's."""
    folder = tmp_path / "bg"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.full((30, 50, 3), (40, 90, 200), np.uint8))  # BGR
    still = CropConfig(
        size=64, center_jitter=0, scale_jitter=0, rotation_prob=0, colour_scale=(1, 1), background_prob=1.0
    )
    ds = TrainDataset(_cfg(tiny, crop=still, background_dir=folder), OBJECTS, body=anny)
    plain = TrainDataset(_cfg(tiny, crop=still), OBJECTS, body=anny)
    mean = torch.tensor([0.485, 0.456, 0.406])[:, None, None]
    std = torch.tensor([0.229, 0.224, 0.225])[:, None, None]
    for i in range(len(ds)):
        b, s = ds[i], ds.pick(i)
        rgb = ((b["image"] * std + mean) * 255).permute(1, 2, 0).numpy()
        keep = (cv2.imread(str(s.person_mask_path), 0) > 127) | (cv2.imread(str(s.object_mask_path), 0) > 127)
        A = crop_affine(b["box_center"].double().numpy(), float(b["box_size"]), 0.0, 64)
        near = cv2.warpAffine(cv2.dilate(keep.astype(np.uint8), np.ones((3, 3))) * 255, A, (64, 64)) > 0
        inside = cv2.warpAffine(np.ones(keep.shape, np.uint8) * 255, A, (64, 64), flags=cv2.INTER_NEAREST) > 0
        inside = cv2.erode(inside.astype(np.uint8), np.ones((3, 3))) > 0
        bg = inside & ~near
        assert bg.sum() > 50
        assert np.abs(rgb[bg] - [200, 90, 40]).max() < 1.0
        hoi = cv2.warpAffine(cv2.erode(keep.astype(np.uint8), np.ones((3, 3))) * 255, A, (64, 64)) == 255
        assert torch.allclose(b["image"][:, hoi], plain[i]["image"][:, hoi], atol=1e-5)


def test_intercap_source_on_the_fixture(tmp_path):
    from body_fixtures import write_fake_smplx
    from dataset_fixtures import write_intercap_fixture

    from hoi.body import build_body_model

    root = write_intercap_fixture(tmp_path / "I", variants={"stackflow"})
    body = build_body_model("smplx", model_dir=write_fake_smplx(tmp_path / "models", 0))
    with pytest.raises(FileNotFoundError, match="intercap_split.json"):
        load_source(f"intercap:{root}", "real", split="test", body=body)
    (root / "intercap_split.json").write_text(json.dumps({"train": [], "test": ["01_01_0"]}))
    with pytest.raises(ValueError, match="visible-ratio filter"):  # the object lies inside the person box
        load_source(f"intercap:{root}", "real", split="test", body=body)
    src = load_source(f"intercap:{root}", "real", split="test", body=body, min_visible_ratio=0.0)
    # The fixture has StackFLOW's person and half-resolution full masks for camera 1 only.
    assert src.before_filter == 2 and {s.view for s in src.samples} == {1}
    # Visible ratio = 1 − |amodal ∩ person| / |amodal| (docs/method.md §8): the half-resolution amodal box
    # (400, 300)-(520, 420) is (800, 600)-(1040, 840) at full resolution, inside the person box: 0.
    assert all(s.visible_ratio == 0.0 for s in src.samples)
    assert all(s.object_mask_scale == 2.0 and s.instance.body_model == "smplx" for s in src.samples)
    assert any("skipped" in n for n in src.notes)
    with pytest.raises(ValueError, match="no samples after filtering; 0 before"):
        load_source(f"intercap:{root}", "real", split="train", body=body)


def test_cli_source_roles():
    assert sources_from_cli(["suite:out/a"]) == {"real": (), "augmented": ("suite:out/a",)}
    assert sources_from_cli(["behave:/B", "suite:out/a", "official-aug:/B", "wds:out/s"]) == {
        "real": ("behave:/B",),
        "augmented": ("suite:out/a", "official-aug:/B", "wds:out/s"),
    }
    assert sources_from_cli(["real=suite:/x=y", "augmented=suite:out/b"]) == {
        "real": ("suite:/x=y",),
        "augmented": ("suite:out/b",),
    }
    with pytest.raises(ValueError, match="unknown kind 'render'"):
        sources_from_cli(["render:/x"])
    with pytest.raises(ValueError, match="role 'fake'"):
        sources_from_cli(["fake=suite:/x"])


def test_unoccluded_ratio_against_counted_pixels(tmp_path):
    """InterCap's visible ratio from a half-resolution amodal mask and a full-resolution person mask, against
    the pixels counted by hand: a 40×20 amodal box at half resolution is 80×40 = 3,200 pixels at full
    resolution; the person covers its left 30 full-resolution columns, 30×40 = 1,200 pixels."""
    import cv2

    from train.data.sources import _unoccluded_ratio

    full = np.zeros((100, 150), np.uint8)
    full[30:50, 40:80] = 255  # full resolution: rows 60..99, columns 80..159
    person = np.zeros((200, 300), np.uint8)
    person[:, :110] = 255  # columns 0..109: 30 of the object's 80 columns
    cv2.imwrite(str(tmp_path / "full.png"), full)
    cv2.imwrite(str(tmp_path / "person.png"), person)
    assert _unoccluded_ratio(tmp_path / "full.png", tmp_path / "person.png", 2.0) == pytest.approx(
        1 - 1200 / 3200
    )
    with pytest.raises(ValueError, match="does not match"):
        _unoccluded_ratio(tmp_path / "full.png", tmp_path / "person.png", 3.0)
    with pytest.raises(ValueError, match="cannot read mask"):
        _unoccluded_ratio(tmp_path / "nothing.png", tmp_path / "person.png", 2.0)
