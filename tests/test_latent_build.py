"""Latent space built from HOI instances on the anny body: a PCA + Kabsch round trip (docs/method.md §15.1)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from hoi.anchors import AnchorConfig
from hoi.body import build_body_model
from hoi.instance import HOIInstance
from hoi.latent import LatentSpace
from hoi.latent_build import LatentBuildConfig, anchors_of, build_latent_space
from hoi.object_pose import object_pose_from_anchors
from hoi.objects import make_default_object
from hoi.rotations import axis_angle_to_matrix


@pytest.fixture(scope="module")
def body():
    return build_body_model("anny")


def _instances(body, n: int, obj: str, seed: int) -> list[HOIInstance]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pose = axis_angle_to_matrix(torch.as_tensor(rng.normal(scale=0.2, size=(22, 3)))).numpy()
        R = axis_angle_to_matrix(torch.as_tensor(rng.normal(scale=0.5, size=3))).numpy()
        out.append(
            HOIInstance(
                f"{i:04d}",
                "anny",
                body.default_shape(1)[0].double().numpy(),
                pose,
                np.zeros(3),
                obj,
                R,
                rng.normal(scale=0.3, size=3) + [0, 0, 0.4],
            )
        )
    return out


def test_build_round_trip_recovers_object_pose(body, tmp_path):
    templates = {n: make_default_object(n) for n in ("boxsmall", "basketball")}
    insts = _instances(body, 12, "boxsmall", 0) + _instances(body, 6, "basketball", 1)
    cfg = LatentBuildConfig(k=11, anchors=AnchorConfig(body_per_part=4, object_count=16))
    space, report = build_latent_space(insts, body, templates, cfg)
    assert space.object_names == ("basketball", "boxsmall") and space.m == 88 and space.n == 16
    assert report["boxsmall"]["k"] == 11 and report["basketball"]["k"] == 5  # capped at N − 1, zero-padded
    np.testing.assert_array_equal(space.components[0, 5:].numpy(), 0.0)
    path = tmp_path / "latent.safetensors"
    space.save(path)
    space = LatentSpace.load(path)
    # k ≥ N − 1: every training instance is reproduced exactly, so Kabsch on the decode returns its pose.
    box = [i for i in insts if i.object_name == "boxsmall"]
    label = torch.full((len(box),), space.label("boxsmall"))
    q = space.object_anchors[label]
    h, o = anchors_of(body, box, space.body_anchor_indices.numpy(), q[0].numpy())
    y_hat = space.decode(space.encode(h, o, label), label)
    R, t = object_pose_from_anchors(h, y_hat, q)
    np.testing.assert_allclose(R.numpy(), np.stack([i.R_rel for i in box]), atol=1e-6)
    np.testing.assert_allclose(t.numpy(), np.stack([i.t_rel for i in box]), atol=1e-6)
    # Body anchors are the requested parts, in the pelvis frame.
    parts = body.parts.numpy()[space.body_anchor_indices.numpy()]
    np.testing.assert_array_equal(parts, np.repeat(np.arange(22), 4))


def test_build_rejects_bad_input(body):
    templates = {"boxsmall": make_default_object("boxsmall")}
    with pytest.raises(KeyError, match="no template for object"):
        build_latent_space(_instances(body, 3, "chair", 0), body, templates)
    with pytest.raises(ValueError, match="no instances"):
        build_latent_space([], body, templates)


def test_adding_an_object_leaves_the_others_unchanged(body):
    names = ("basketball", "boxsmall", "chair")
    templates = {n: make_default_object(n) for n in names}
    cfg = LatentBuildConfig(k=4, anchors=AnchorConfig(body_per_part=2, object_count=12))
    box, chair = _instances(body, 8, "boxsmall", 0), _instances(body, 7, "chair", 1)
    ball = _instances(body, 6, "basketball", 2)  # sorts first: it used to shift every other object's draw
    a, _ = build_latent_space(box + chair, body, templates, cfg)
    b, _ = build_latent_space(ball + box + chair, body, templates, cfg)
    assert b.object_names == names and a.object_names == names[1:]
    np.testing.assert_array_equal(a.body_anchor_indices.numpy(), b.body_anchor_indices.numpy())
    for name in ("boxsmall", "chair"):
        i, j = a.label(name), b.label(name)
        np.testing.assert_array_equal(a.object_anchor_indices[i].numpy(), b.object_anchor_indices[j].numpy())
        for key in ("mean", "components", "explained_variance"):
            np.testing.assert_array_equal(getattr(a, key)[i].numpy(), getattr(b, key)[j].numpy())
    # The two objects' draws differ from each other (independent streams, not one stream restarted).
    assert not np.array_equal(a.object_anchor_indices[0].numpy(), a.object_anchor_indices[1].numpy())


def test_metadata_is_the_whole_config_and_saving_is_atomic(body, tmp_path, monkeypatch):
    from hoi.config import config_from_dict
    from hoi.latent_build import save_latent

    cfg = LatentBuildConfig(
        k=3, max_instances=5, anchors=AnchorConfig(body_per_part=2, num_parts=22, object_count=8)
    )
    space, report = build_latent_space(_instances(body, 9, "boxsmall", 0), body, {"boxsmall": make_default_object("boxsmall")}, cfg)  # fmt: skip
    assert report["boxsmall"]["instances"] == 5  # the cap applies
    path = save_latent(space, tmp_path / "sub" / "latent.safetensors")
    back = LatentSpace.load(path)
    assert config_from_dict(LatentBuildConfig, back.meta["build"]) == cfg  # num_parts, max_instances kept
    with pytest.raises(IsADirectoryError, match="is a folder"):
        save_latent(space, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub"]
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["latent.safetensors"]
    # A write that fails half-way leaves the old file intact and no temporary file behind.
    import safetensors.torch

    def half_write(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(safetensors.torch, "save_file", half_write)
    with pytest.raises(OSError, match="disk full"):
        save_latent(space, path)
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["latent.safetensors"]
    assert LatentSpace.load(path).object_names == space.object_names
