"""Shared fixtures of the evaluator tests: a tiny rendered set, its latent space and a tiny StackFLOW.

The network is untrained (random backbone, small flows): its mode is arbitrary, so the tests start the
post-optimisation from the GT perturbed by a known amount instead, and keep the posterior terms (which pull
towards that arbitrary mode) off unless a test is about them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

TINY_RENDER = ["instances=2", "views=2", "resolution=[192,144]", "contact_sheet=false"]


def make_tiny_setup(root: Path) -> dict:
    from hoi.anchors import AnchorConfig
    from hoi.body import build_body_model
    from hoi.config import load_config
    from hoi.datasets.suite import SuiteDataset
    from hoi.latent_build import LatentBuildConfig, latent_from_dataset, save_latent
    from render.config import RenderConfig
    from render.pipeline import render_dataset
    from train.fit.losses import LossConfig
    from train.model.network import ModelConfig
    from train.model.stackflow import StackFlow

    data = root / "data"
    render_dataset(load_config(RenderConfig, None, [f"out={data}", *TINY_RENDER]), progress=False)
    body = build_body_model("anny")
    cfg = LatentBuildConfig(k=2, anchors=AnchorConfig(body_per_part=2, object_count=16))
    space, _ = latent_from_dataset(data, body, cfg)
    latent = save_latent(space, root / "latent.safetensors")
    torch.manual_seed(0)
    model_cfg = ModelConfig(backbone="resnet18", head_hidden=32, flow_hidden=16, flow_layers=2, flow_blocks=1)
    model = StackFlow.from_config(model_cfg, LossConfig(), latent, "anny").eval()
    return {
        "data": data,
        "dataset": SuiteDataset(data),
        "model": model,
        "latent": latent,
        "model_cfg": model_cfg,
    }


def perturbed_init(samples, model, *, object_shift=(0.05, 0.0, 0.0), object_rot_deg=10.0,
                   body_shift=(0.03, -0.02, 0.0)) -> dict:  # fmt: skip
    """GT (camera frame) of the samples' views with the object moved by ``object_shift`` (pelvis frame,
    metres) and turned by ``object_rot_deg`` about its y axis, and the body moved by ``body_shift``; γ is the
    GT's encoding, so the decoded offsets are the GT offsets."""
    from hoi.rotations import axis_angle_to_matrix, matrix_to_rot6d
    from train.fit.losses import gt_latent_targets

    inst = [s.instance for s in samples]
    f = lambda key: torch.tensor(np.stack([getattr(i, key) for i in inst]), dtype=torch.float32)  # noqa: E731
    pose, shape, R_rel, t_rel, t_hoi = f("pose"), f("shape"), f("R_rel"), f("t_rel"), f("t_hoi")
    labels = torch.tensor([model.object_names.index(i.object_name) for i in inst])
    gamma, _ = gt_latent_targets(model.body, model.latent, pose, shape, R_rel, t_rel, labels)
    turn = axis_angle_to_matrix(torch.tensor([0.0, float(np.deg2rad(object_rot_deg)), 0.0])).float()
    return {
        "gt": {"pose": pose, "shape": shape, "R_rel": R_rel, "t_rel": t_rel, "t_hoi": t_hoi},
        "init": {
            "shape": shape,
            "theta": matrix_to_rot6d(pose).reshape(len(inst), 132),
            "gamma": gamma.float(),
            "t_hoi": t_hoi + torch.tensor(body_shift),
            "R_rel": R_rel @ turn,
            "t_rel": t_rel + torch.tensor(object_shift),
        },
        "labels": labels,
    }


def tiny_run_config(setup: dict, crop_size: int = 64):
    """The run config a tiny run of ``setup``'s model would have (the crop at ``crop_size``)."""
    from dataclasses import replace

    from train.fit.run import TrainRunConfig

    cfg = TrainRunConfig(model=setup["model_cfg"], latent=setup["latent"], body="anny")
    return replace(cfg, data=replace(cfg.data, crop=replace(cfg.data.crop, size=crop_size)))


def save_run_checkpoint(path: Path, model, run_cfg) -> Path:
    """``path`` written as the trainer writes every checkpoint: the weights with an optimiser, the RNG
    states, the trainer and run configs (stored as JSON) and a position."""
    from hoi.config import config_to_dict
    from train.fit.checkpoints import (
        Position,
        RunRecord,
        TrainingObjects,
        checkpoint_state,
        rng_state,
        save_checkpoint,
    )
    from train.fit.trainer import TrainerConfig

    objects = TrainingObjects(
        model, torch.optim.AdamW(model.parameters()), torch.amp.GradScaler("cuda", enabled=False),
        torch.Generator(),
    )  # fmt: skip
    record = RunRecord(config_to_dict(TrainerConfig()), config_to_dict(run_cfg), None, "val/total")
    rngs = [rng_state(objects.loss_generator)]
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(
        path, checkpoint_state(Position(0, 0, 0, 1e-4, None), objects, record, rngs=rngs, world_size=1)
    )
    return path


def behave_setup(tmp_path: Path) -> dict:
    """A BEHAVE root with StackFLOW's derived files for its first frame, its person fit meshes rewritten as the
    fake male SMPL-H posed by the fits (world frame), a latent space on its frames and a tiny SMPL-H model."""
    from body_fixtures import write_fake_smplh
    from dataset_fixtures import write_behave_fixture

    from hoi.body import build_body_model
    from hoi.datasets.behave import BehaveDataset

    root = write_behave_fixture(tmp_path / "B", variants={"stackflow"})
    models = write_fake_smplh(tmp_path / "models", 0).parent.parent
    body = build_body_model("smplh", model_dir=models, gender="male")
    ds = BehaveDataset(root)
    meshes = [
        (ann, ds.person_fit_mesh_path(ann.sequence, ann.frame)) for ann in ds.annotations("test", camera=0)
    ]
    return _real_setup(tmp_path, f"behave:{root}", root, models, body, meshes, "chairwood", gender="male")


def intercap_setup(tmp_path: Path) -> dict:
    """An InterCap root with StackFLOW's derived files for camera 1 (OpenPose for the first frame only), its
    test split file, its person meshes (``_second.ply``) rewritten as the fake neutral SMPL-X posed by the fits
    (world frame), person masks that cover the object's top 100 rows (of its 240 at full resolution), camera 1's second
    frame brighter than its first (a network input tells them apart), a latent
    space on its frames and a tiny SMPL-X model."""
    import cv2
    from body_fixtures import write_fake_smplx
    from dataset_fixtures import INTERCAP_FRAMES, INTERCAP_SEQUENCE, INTERCAP_SIZE, write_intercap_fixture

    from hoi.body import build_body_model
    from hoi.datasets.intercap import InterCapDataset

    root = write_intercap_fixture(tmp_path / "I", variants={"stackflow"})
    (root / "intercap_split.json").write_text(json.dumps({"train": [], "test": [INTERCAP_SEQUENCE]}))
    models = write_fake_smplx(tmp_path / "models", 0).parent.parent
    body = build_body_model("smplx", model_dir=models)
    ds = InterCapDataset(root)
    person = np.zeros(INTERCAP_SIZE[::-1], np.uint8)
    person[200:700, 760:1160] = 255  # the amodal object is rows 600..839, columns 800..1039
    for i, frame in enumerate(INTERCAP_FRAMES):
        assert cv2.imwrite(str(ds.person_mask_path(INTERCAP_SEQUENCE, 1, frame)), person)
        image = ds.image_path(INTERCAP_SEQUENCE, 1, frame)  # the fixture's frames look alike: tell them apart
        assert cv2.imwrite(
            str(image), np.clip(cv2.imread(str(image)).astype(int) + 30 * i, 0, 255).astype(np.uint8)
        )
    meshes = [(ann, ds.mesh_paths(ann.sequence, ann.frame)[0]) for ann in ds.annotations([INTERCAP_SEQUENCE])]
    return _real_setup(
        tmp_path, f"intercap:{root}", root, models, body, meshes, "suitcase1", gender="neutral"
    )


def _real_setup(tmp_path, spec, root, models, body, meshes, object_name, *, gender) -> dict:
    """The person fit meshes ``meshes`` ((annotation, path) pairs) rewritten as ``body`` posed by the fits, a latent
    space (k = 2) on the test frames and each with its object moved by 3 cm, and a tiny model."""
    from dataset_fixtures import write_ply

    from hoi.instance import instance_from_annotation, pose_body
    from train.data.sources import frame_instances

    faces = body.faces.cpu().numpy()
    for ann, path in meshes:
        world = instance_from_annotation(ann, body, ann.frame, source=ann.dataset)
        write_ply(path, pose_body(body, world).vertices, faces)
    frames = frame_instances(spec, "test", body=body)
    templates = frames.templates.subset([object_name])
    latent, tiny, model = _tiny_model(
        tmp_path, list(frames.instances.values()), templates, body, models, gender
    )
    return dict(root=root, models=models, body=body, frames=frames, latent=latent, tiny=tiny, model=model)


def _tiny_model(tmp_path, insts, templates, body, models, gender):
    """(latent file, model config, model): a latent space (k = 2) on the instances ``insts`` and each with its
    object moved by 3 cm, and a tiny StackFLOW on it."""
    from hoi.anchors import AnchorConfig
    from hoi.instance import HOIInstance
    from hoi.latent_build import LatentBuildConfig, build_latent_space, save_latent
    from train.fit.losses import LossConfig
    from train.model.network import ModelConfig
    from train.model.stackflow import StackFlow

    # the frames, and each with its object moved by 3 cm: k = 2 (the flows need two latent dimensions)
    insts = insts + [
        HOIInstance(**{**i.__dict__, "t_rel": i.t_rel + 0.03, "instance_id": i.instance_id + "b"})
        for i in insts
    ]
    build = LatentBuildConfig(k=2, anchors=AnchorConfig(body_per_part=2, object_count=8))
    space, _ = build_latent_space(insts, body, templates, build)
    latent = save_latent(space, tmp_path / "latent.safetensors")
    torch.manual_seed(0)
    tiny = ModelConfig(backbone="resnet18", head_hidden=32, flow_hidden=16, flow_layers=2, flow_blocks=1)
    model = StackFlow.from_config(tiny, LossConfig(), latent, body.name, models, body_gender=gender).eval()
    return latent, tiny, model


def behave_ext_setup(tmp_path: Path) -> dict:
    """A BEHAVE-Ext root (``write_behave_ext_fixture``), the fake male and female SMPL-H of one seed (one
    topology), a latent space on its keyframes posed with the male body (camera frame; each keyframe once) and
    a tiny male SMPL-H model."""
    from body_fixtures import write_fake_smplh, write_fake_smplh_female
    from dataset_fixtures import write_behave_ext_fixture

    from hoi.body import build_body_model
    from hoi.datasets.behave_ext import BehaveExtDataset
    from hoi.instance import instance_from_annotation
    from hoi.templates import TemplateLibrary

    root = write_behave_ext_fixture(tmp_path / "E")
    models = tmp_path / "models"
    write_fake_smplh(models, 0)
    write_fake_smplh_female(models, 0)
    body = build_body_model("smplh", model_dir=models, gender="male")
    ds = BehaveExtDataset(root)
    anns, _ = ds.keyframe_annotations(ds.keyframes())
    first = {}
    for ann in anns:  # one camera of each keyframe
        first.setdefault((ann.sequence, ann.frame), ann)
    insts = [
        instance_from_annotation(a, body, a.img_id, source=a.dataset).in_frame(a.R_wc, a.t_wc)
        for a in first.values()
    ]
    library = TemplateLibrary(procedural_fallback=False)
    for ann in first.values():
        library.add_mesh(ann.object_name, ann.object_template)
    templates = library.subset(sorted({a.object_name for a in first.values()}))
    latent, tiny, model = _tiny_model(tmp_path, insts, templates, body, models, "male")
    return dict(root=root, models=models, body=body, latent=latent, tiny=tiny, model=model)


def assert_at_sampling_floor(rows: list[dict], samples, faces, cfg) -> None:
    """Each evaluated row (``samples.jsonl``) scores its sample's sampling floor (to 0.1 mm): the Chamfer of
    its GT meshes against themselves, HOI-aligned and not, for the human and the object."""
    import pytest

    from train.eval.evaluate import _chamfer

    for r, s in zip(rows, samples, strict=True):
        floor = _chamfer(s.gt_human, s.gt_object, s, faces, cfg)
        for align in ("hoi", "none"):
            for part in ("human", "object"):
                assert r["init"][align][part] == pytest.approx(floor[align][part], abs=0.01), (r, floor)
