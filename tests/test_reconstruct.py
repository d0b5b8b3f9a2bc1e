"""``invoke reconstruct`` (train/eval/reconstruct.py) on the reference demo photo, with a tiny untrained model.

No trained weights exist: the model is a tiny StackFLOW whose latent space is fitted on a few instances
with BEHAVE's ``basketball.ply`` as the template, saved as the trainer saves a checkpoint.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import REFERENCE_DEMO, needs_reference_demo

pytestmark = needs_reference_demo

OCC = REFERENCE_DEMO / "occlusion"
IMAGE = OCC / "3_3_basketball_none_026_0.color.jpg"
PERSON = OCC / "3_3_basketball_none_026_0.person_mask.jpg"
PLY = OCC / "basketball.ply"
FAST = ["stages=1", "steps=3"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run folder (config.yaml + checkpoints/last.pt) of a tiny model that knows 'basketball'."""
    from hoi.anchors import AnchorConfig
    from hoi.body import build_body_model
    from hoi.config import save_config
    from hoi.instance import HOIInstance
    from hoi.latent_build import LatentBuildConfig, build_latent_space, save_latent
    from hoi.objects import load_object_mesh, make_default_object
    from hoi.rotations import axis_angle_to_matrix
    from train.fit.checkpoints import CHECKPOINT_FORMAT, save_checkpoint
    from train.fit.losses import LossConfig
    from train.fit.run import TrainRunConfig
    from train.model.network import ModelConfig
    from train.model.stackflow import StackFlow

    root = tmp_path_factory.mktemp("reconstruct")
    body = build_body_model("anny")
    tpl = load_object_mesh(PLY, name="basketball")
    rng = np.random.default_rng(0)
    instances = [
        HOIInstance(
            instance_id=f"i{k}",
            body_model="anny",
            shape=np.zeros(body.shape_dim),
            pose=np.tile(np.eye(3), (22, 1, 1)),
            t_hoi=np.array([0.0, 0.0, 3.0]),
            object_name=("basketball", "keyboard")[k % 2],
            R_rel=axis_angle_to_matrix(torch.tensor(rng.normal(size=3))).numpy().astype(np.float64),
            t_rel=np.array([0.0, -0.1, 0.35]) + 0.05 * rng.normal(size=3),
        )
        for k in range(8)
    ]
    cfg = LatentBuildConfig(k=2, anchors=AnchorConfig(body_per_part=2, object_count=16))
    templates = {"basketball": tpl, "keyboard": make_default_object("keyboard")}
    space, _ = build_latent_space(instances, body, templates, cfg)
    latent = save_latent(space, root / "latent.safetensors")
    torch.manual_seed(0)
    model_cfg = ModelConfig(backbone="resnet18", head_hidden=32, flow_hidden=16, flow_layers=2, flow_blocks=1)
    model = StackFlow.from_config(model_cfg, LossConfig(), latent, "anny").eval()
    run_cfg = TrainRunConfig(model=model_cfg, latent=latent, body="anny")
    run_cfg = replace(run_cfg, data=replace(run_cfg.data, crop=replace(run_cfg.data.crop, size=64)))
    (root / "run" / "checkpoints").mkdir(parents=True)
    save_config(run_cfg, root / "run" / "config.yaml")
    ckpt = root / "run" / "checkpoints" / "last.pt"
    save_checkpoint(ckpt, {"format_version": CHECKPOINT_FORMAT, "model": model.state_dict()})
    return {"checkpoint": ckpt, "root": root, "template": tpl}


def test_reconstruct_demo_photo(run, tmp_path):
    import cv2
    import trimesh

    from train.eval.reconstruct import reconstruct_main

    out = tmp_path / "out"
    result = reconstruct_main(
        run["checkpoint"], IMAGE, "basketball", person_mask=PERSON, keypoints=None, out=out,
        template=PLY, overrides=FAST,
    )  # fmt: skip
    names = ["human.ply", "human.glb", "object.ply", "object.glb", "overlay.png", "result.json",
             "report.html", "report.md", "keypoints.json"]  # fmt: skip
    for name in names:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert result["postopt_steps"] == 3 and result["keypoints"].startswith("detected")
    # The detector found the person: keypoints inside the person mask's box (929, 511, 1216, 1309) ± 10 %.
    kp = np.asarray(json.loads((out / "keypoints.json").read_text())["people"][0]["pose_keypoints_2d"])
    kp = kp.reshape(25, 3)
    seen = kp[kp[:, 2] > 0]
    assert len(seen) >= 10
    assert (seen[:, 0] > 900).all() and (seen[:, 0] < 1250).all() and (seen[:, 1] > 430).all()
    # The meshes: finite, and the object PLY is the template under the reported pose (a known transform).
    human = trimesh.load(out / "human.ply", process=False)
    obj = trimesh.load(out / "object.ply", process=False)
    assert np.isfinite(human.vertices).all() and np.isfinite(obj.vertices).all()
    R, t = np.asarray(result["R_obj"]), np.asarray(result["t_obj"])
    np.testing.assert_allclose(obj.vertices, run["template"].vertices @ R.T + t, atol=1e-5)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    overlay = cv2.imread(str(out / "overlay.png"))
    assert overlay.shape == (1536, 2048, 3)
    photo = cv2.imread(str(IMAGE))
    assert (overlay != photo).any()  # something was drawn
    # The page: the overlay embedded, the 3D view inlined, nothing fetched.
    page = (out / "report.html").read_text()
    assert (
        "data:image/png;base64," in page
        and "THREE.WebGLRenderer" in page
        and not re.search(r"(src|href)=.https?:", page)
    )


def test_reconstruct_with_keypoints_correspondences_masks(run, tmp_path):
    """The multi-object photo's keyboard: OpenPose JSON, the EPro-PnP pickle, both masks, the silhouette;
    the keyboard's template is the procedural stand-in (the BEHAVE mesh is not shipped)."""
    from train.eval.reconstruct import reconstruct_main

    multi = REFERENCE_DEMO / "multi_objects"
    stem = "3_4_keyboard_typing_026_3"
    out = tmp_path / "kb"
    overrides = [*FAST, "silhouette_resolution=32", "silhouette_spp=1", "silhouette_steps=1"]
    result = reconstruct_main(
        run["checkpoint"], multi / f"{stem}.color.jpg", "keyboard",
        person_mask=multi / f"{stem}.person_mask.jpg",
        object_mask=multi / f"{stem}.object_mask.keyboard.jpg",
        keypoints=multi / f"{stem}.color_keypoints.json",
        correspondences=multi / f"{stem}.object_coor.keyboard.pkl",
        out=out, silhouette=True, overrides=overrides,
    )  # fmt: skip
    assert result["silhouette"] and result["seconds"]["silhouette"] > 0 and result["postopt_steps"] == 3
    assert not (out / "keypoints.json").exists()  # given, not detected
    assert np.isfinite(result["t_obj"]).all() and (out / "object.glb").is_file()


def _raises(run, tmp_path, exc, match, **kw):
    from train.eval.reconstruct import reconstruct_main

    args = dict(person_mask=PERSON, keypoints=None, template=PLY, overrides=FAST)
    args.update(kw)
    image = args.pop("image", IMAGE)
    obj = args.pop("object_name", "basketball")
    out = tmp_path / "bad"
    with pytest.raises(exc, match=match):
        reconstruct_main(run["checkpoint"], image, obj, out=out, **args)
    assert not out.exists()  # nothing half-written


def test_bad_inputs(run, tmp_path):
    from train.eval.keypoints import write_openpose_json

    _raises(run, tmp_path, FileNotFoundError, "mask not found", person_mask=OCC / "missing_mask.jpg")
    empty = tmp_path / "nobody_keypoints.json"
    write_openpose_json(empty, np.zeros((25, 3)))
    _raises(run, tmp_path, ValueError, "holds no person", keypoints=empty)
    _raises(run, tmp_path, KeyError, "not an object of this model", object_name="chairwood")
    text = tmp_path / "photo.jpg"
    text.write_text("not a JPEG")
    _raises(run, tmp_path, ValueError, "not an image", image=text)
    # The procedural ball is not the mesh the latent space was built on.
    _raises(run, tmp_path, ValueError, "does not match", template=None)
    _raises(run, tmp_path, ValueError, "--silhouette needs", silhouette=True)
