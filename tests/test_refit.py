"""Female → male SMPL-H beta refit (hoi.body.refit) and its use by the BEHAVE training source.

Truths: the vertex + joint L1 between the two meshes computed directly with the body models; the same
refit with the literal per-step forward pass (the release's algorithm); identities (same model, batch
split, repeated call); a cache that must not call the refit again.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from body_fixtures import write_fake_smplh, write_fake_smplh_female

import hoi.body.refit as refit_module
from hoi.body import build_body_model
from hoi.body.refit import cached_refit, refit_betas
from hoi.rotations import axis_angle_to_matrix


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("models")
    write_fake_smplh(folder, 0)
    write_fake_smplh_female(folder, 0)
    return folder


@pytest.fixture(scope="module")
def bodies(models):
    """(female, male) float64 SMPL-H fixtures."""
    return tuple(
        build_body_model("smplh", model_dir=models, gender=g, dtype=torch.float64) for g in ("female", "male")
    )


def _inputs(batch: int, seed: int = 0, joints: int = 22) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    betas = torch.randn(batch, 10, generator=g, dtype=torch.float64)
    pose = axis_angle_to_matrix(0.3 * torch.randn(batch, joints, 3, generator=g, dtype=torch.float64))
    return betas, pose


def _l1(female, male, betas_f, betas_m, pose) -> torch.Tensor:
    """(B,) mean |Δ| over vertex coordinates + mean |Δ| over joint coordinates, identity root, no transl."""
    local = pose[:, :22].clone()
    local[:, 0] = torch.eye(3, dtype=local.dtype)
    with torch.no_grad():
        a, b = female(local, betas_f), male(local, betas_m)
    return (a.vertices - b.vertices).abs().mean((1, 2)) + (a.joints - b.joints).abs().mean((1, 2))


def test_refit_lowers_the_female_to_male_error(bodies):
    female, male = bodies
    betas, pose = _inputs(3)
    refit = refit_betas(female, male, betas, pose)
    before, after = _l1(female, male, betas, betas, pose), _l1(female, male, betas, refit, pose)
    assert refit.shape == (3, 10) and refit.dtype == torch.float64
    assert (before > 0.05).all()  # the fixture's female really differs from the male
    assert (after < 0.2 * before).all(), (before, after)
    assert (refit - betas).abs().max() > 0.5  # the shape did move


def test_affine_path_matches_the_per_step_forward_pass(bodies):
    female, male = bodies
    betas, pose = _inputs(2, seed=1)
    fast = refit_betas(female, male, betas, pose, steps=15, method="affine")
    slow = refit_betas(female, male, betas, pose, steps=15, method="forward")
    assert torch.allclose(fast, slow, atol=1e-8, rtol=0)
    assert not torch.allclose(fast, betas, atol=0.1)


def test_same_model_returns_the_betas(bodies, models):
    _, male = bodies
    betas, pose = _inputs(3, seed=2)
    assert torch.allclose(refit_betas(male, male, betas, pose), betas, atol=1e-5, rtol=0)
    # Two float32 models built from the same file: equal values, different objects.
    one, other = (build_body_model("smplh", model_dir=models, gender="male") for _ in range(2))
    same = refit_betas(one, other, betas.float(), pose.float())
    assert same.dtype == torch.float32 and torch.allclose(same.double(), betas, atol=1e-5, rtol=0)


def test_deterministic_batch_independent_and_pose_root_ignored(bodies):
    female, male = bodies
    betas, pose = _inputs(3, seed=3, joints=52)  # SMPL-H's 52 joints: the hand rows are ignored
    kw = dict(steps=40)  # shorter than the default: these identities hold at any step count
    once = refit_betas(female, male, betas, pose, **kw)
    assert torch.equal(once, refit_betas(female, male, betas, pose, **kw))
    singles = [refit_betas(female, male, betas[i : i + 1], pose[i : i + 1], **kw) for i in range(3)]
    assert torch.allclose(once, torch.cat(singles), atol=1e-9, rtol=0)
    turned = pose[:, :22].clone()
    turned[:, 0] = axis_angle_to_matrix(torch.tensor([[0.4, -1.0, 0.2]], dtype=torch.float64))
    assert torch.allclose(once, refit_betas(female, male, betas, turned, **kw), atol=1e-9, rtol=0)


def test_float32_models_are_refit_in_float64(models, bodies):
    female64, male64 = bodies
    female = build_body_model("smplh", model_dir=models, gender="female")
    male = build_body_model("smplh", model_dir=models, gender="male")
    betas, pose = _inputs(2, seed=4)
    out = refit_betas(female, male, betas.float(), pose.float())
    assert out.dtype == torch.float32 and male.dtype == torch.float32  # the caller's model is not converted
    ref = refit_betas(female64, male64, betas.float().double(), pose.float().double())
    assert torch.allclose(out.double(), ref, atol=1e-3, rtol=0)  # only the float32 model values differ


def test_bad_arguments(bodies):
    female, male = bodies
    betas, pose = _inputs(2)
    with pytest.raises(ValueError, match=r"betas: expected a \(B, 10\)"):
        refit_betas(female, male, betas[:, :9], pose)
    with pytest.raises(ValueError, match=r"pose: expected \(2, J, 3, 3\)"):
        refit_betas(female, male, betas, pose[:1])
    with pytest.raises(ValueError, match="steps"):
        refit_betas(female, male, betas, pose, steps=-1)
    with pytest.raises(ValueError, match="finite"):
        refit_betas(female, male, betas * float("nan"), pose)


# --- cache -------------------------------------------------------------------------------------------------


@pytest.fixture()
def counted(monkeypatch):
    """Count the rows :func:`cached_refit` hands to ``refit_betas``."""
    calls: list[int] = []
    real = refit_module.refit_betas

    def counting(*args, **kwargs):
        calls.append(int(args[2].shape[0]))
        return real(*args, **kwargs)

    monkeypatch.setattr(refit_module, "refit_betas", counting)
    return calls


def test_cache_refits_each_frame_once(bodies, tmp_path, counted):
    female, male = bodies
    betas, pose = _inputs(5, seed=5)
    keys = [f"seq/t{i:04d}.000" for i in range(5)]
    path = tmp_path / "derived" / "betas_male.npz"
    kw = dict(steps=20)  # the cache does not depend on the step count: keep the test short
    first, info = cached_refit(path, female, male, keys, betas.numpy(), pose.numpy(), batch_size=2, **kw)
    assert counted == [2, 2, 1] and info == {"computed": 5, "cached": 0, "stale": False}
    direct = refit_betas(female, male, betas, pose, **kw).numpy()
    assert np.allclose(first, direct, atol=1e-9) and path.is_file()
    counted.clear()
    again, info = cached_refit(path, female, male, keys[::-1], betas.numpy()[::-1], pose.numpy()[::-1], **kw)
    assert counted == [] and info["computed"] == 0 and np.array_equal(again, first[::-1])
    changed = betas.numpy().copy()
    changed[3] += 0.5  # the fit changed for one frame: only that one is refit
    third, info = cached_refit(path, female, male, keys, changed, pose.numpy(), **kw)
    assert (
        counted == [1] and info["computed"] == 1 and np.array_equal(third[[0, 1, 2, 4]], first[[0, 1, 2, 4]])
    )
    _, info = cached_refit(path, female, male, keys, changed, pose.numpy(), steps=21)
    assert info == {"computed": 5, "cached": 0, "stale": True}  # other settings: the old entries are void


def test_corrupt_cache_names_the_file(bodies, tmp_path):
    female, male = bodies
    betas, pose = _inputs(1)
    path = tmp_path / "betas_male.npz"
    path.write_bytes(b"not an npz file")
    with pytest.raises(ValueError, match=rf"{path}: refit cache is corrupt .*delete the file"):
        cached_refit(path, female, male, ["a"], betas.numpy(), pose.numpy())
    np.save(path.with_suffix(""), np.zeros(3))  # a bare .npy under the cache's name
    path.with_suffix(".npy").replace(path)
    with pytest.raises(ValueError, match=rf"{path}: refit cache is corrupt \(not a readable"):
        cached_refit(path, female, male, ["a"], betas.numpy(), pose.numpy())
    np.savez(path, keys=np.array(["a"]), betas=np.zeros((1, 10)))
    with pytest.raises(ValueError, match=rf"{path}: refit cache is corrupt \(fields \['digests', 'meta'\]"):
        cached_refit(path, female, male, ["a"], betas.numpy(), pose.numpy())
    meta = np.array(json.dumps({"format": refit_module.CACHE_FORMAT}))
    np.savez(path, meta=meta, keys=np.array(["a"]), digests=np.array(["x"]), betas=np.zeros((1, 9)))
    with pytest.raises(ValueError, match=rf"{path}: refit cache is corrupt .*'betas' \(1, 9\)"):
        cached_refit(path, female, male, ["a"], betas.numpy(), pose.numpy())


# --- the BEHAVE training source ----------------------------------------------------------------------------


def _female_behave(tmp_path: Path) -> Path:
    from dataset_fixtures import BEHAVE_SEQUENCE, write_behave_fixture

    root = write_behave_fixture(tmp_path / "B", variants={"stackflow"})
    info_path = root / "sequences" / BEHAVE_SEQUENCE / "info.json"
    info = json.loads(info_path.read_text())
    info["gender"] = "female"  # the fixture's subject, as one of BEHAVE's subjects 6-8
    info_path.write_text(json.dumps(info))
    return root


def test_behave_source_refits_female_subjects(tmp_path, models, bodies, counted):
    from hoi.datasets.behave import BehaveDataset
    from train.data.sources import load_source

    root = _female_behave(tmp_path)
    body = build_body_model("smplh", model_dir=models, gender="male")
    kw = dict(split="test", body=body, min_visible_ratio=0.0)
    src = load_source(f"behave:{root}", "real", **kw)
    anns = {a.frame: a for a in BehaveDataset(root).annotations("test", camera=1)}
    assert counted == [len(anns)]  # one refit per frame, not per camera view
    female, male = bodies
    frames = sorted(anns)
    betas = torch.tensor(np.stack([anns[f].betas for f in frames]))
    pose = torch.tensor(np.stack([anns[f].pose_rotmat for f in frames]))
    expected = dict(zip(frames, refit_betas(female, male, betas, pose).numpy()))
    for s in src.samples:
        frame = s.instance_id.split("/")[1]
        assert np.allclose(s.instance.shape, expected[frame], atol=1e-6)
        assert not np.allclose(s.instance.shape, anns[frame].betas, atol=0.1)
    assert (root / "smplh_betas_male.npz").is_file()
    assert any("refit to the male SMPL-H (2 computed, 0 from" in n for n in src.notes), src.notes
    counted.clear()
    again = load_source(f"behave:{root}", "real", **kw)
    assert counted == [] and any("(0 computed, 2 from" in n for n in again.notes)
    assert all(np.array_equal(a.instance.shape, b.instance.shape) for a, b in zip(src.samples, again.samples))
    raw = load_source(f"behave:{root}", "real", behave_gender="fit_betas", **kw)
    for s in raw.samples:
        assert np.array_equal(s.instance.shape, anns[s.instance_id.split("/")[1]].betas)


def test_behave_refit_needs_the_female_model(tmp_path, models):
    from train.data.sources import load_source

    root = _female_behave(tmp_path)
    female_body = build_body_model("smplh", model_dir=models, gender="female")
    with pytest.raises(ValueError, match=r"the body model is 'female' SMPL-H.*gender='male'"):
        load_source(f"behave:{root}", "real", split="test", body=female_body, min_visible_ratio=0.0)
    male_only = tmp_path / "male_only"
    write_fake_smplh(male_only, 0)
    body = build_body_model("smplh", model_dir=male_only, gender="male")
    with pytest.raises(FileNotFoundError, match=r"female SMPL-H.*SMPLH_FEMALE.*behave_gender: fit_betas"):
        load_source(f"behave:{root}", "real", split="test", body=body, min_visible_ratio=0.0)
    with pytest.raises(ValueError, match="behave_gender is 'per_frame'"):
        load_source(f"behave:{root}", "real", split="test", body=body, behave_gender="per_frame")
    src = load_source(
        f"behave:{root}", "real", split="test", body=body, min_visible_ratio=0.0, behave_gender="fit_betas"
    )
    assert len(src.samples) == 5
