"""``invoke import-official``: the released StackFLOW network and PCA pickle as one suite checkpoint (docs/official.md).

Stages: the dataset (its object order and centred templates) → the release checkpoint, renamed and sized
(:mod:`train.model.official`) → the PCA pickle in anchor space (:mod:`hoi.latent_official`) → the model built and
loaded strictly → the latent file and the checkpoint written, each atomically. The checkpoint is what the trainer
writes (``format_version``, ``model``, ``run_config``), so ``evaluate``, ``reconstruct`` and ``ablate`` take it
as any other; its run config sets what the release weights need: the ResNet-50 sizes read from the weights, the
checkpoint's own ``init_cam``, and ``release_normalisation`` (the release normalises 0–255 values).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from hoi.body import build_body_model
from hoi.cli import check_output_file
from hoi.config import config_to_dict
from hoi.datasets.behave import BEHAVE_OBJECTS, BehaveDataset
from hoi.datasets.intercap import INTERCAP_OBJECTS, InterCapDataset
from hoi.instance import default_gender
from hoi.latent import LatentSpace
from hoi.latent_official import latent_from_official_pca, read_official_pca
from hoi.objects import ObjectTemplate, load_object_mesh
from train.data.crop import CropConfig
from train.data.dataset import DataConfig
from train.data.sample import parse_source
from train.fit.checkpoints import CHECKPOINT_FORMAT, save_checkpoint
from train.fit.losses import LossConfig
from train.fit.run import TrainRunConfig
from train.model.network import StackFlowNet
from train.model.official import (
    OfficialCheckpointError,
    OfficialNet,
    architecture,
    official_name,
    suite_state,
)
from train.model.stackflow import StackFlow
from train.model.weights import load_error, mismatch

__all__ = ["ImportOfficialTask", "import_official"]


@dataclass(frozen=True)
class ImportOfficialTask:
    """``invoke import-official``: the release's two files, the dataset they belong to, and where to write."""

    checkpoint: Path  # the release's latest_checkpoint.pth (state dicts backbone, header, stackflow)
    pca: Path  # the release's <dataset>_pca_models_n32_64_d32.pkl (the latent space the weights decode with)
    data: str  # behave:ROOT or intercap:ROOT: the dataset's object order and templates (BEHAVE-Ext: behave:)
    out: Path  # the suite checkpoint (.pt); its latent space goes beside it, <stem>.latent.safetensors
    body_model_dir: Path | None = None  # SMPL-H (BEHAVE) or SMPL-X (InterCap) model files


@dataclass(frozen=True)
class _Dataset:
    names: tuple[str, ...]  # label order: the release's object-embedding rows
    templates: dict[str, ObjectTemplate]
    body: str


def _dataset(spec: str) -> _Dataset:
    kind, root = parse_source(spec)
    if kind == "behave":
        ds, names, body = BehaveDataset(root), BEHAVE_OBJECTS, "smplh"
    elif kind == "intercap":
        ds, names, body = InterCapDataset(root), tuple(INTERCAP_OBJECTS.values()), "smplx"
    else:
        raise ValueError(
            f"--data {spec}: the release weights are BEHAVE's or InterCap's; give behave:ROOT or intercap:ROOT"
        )
    templates = {name: load_object_mesh(ds.object_template_path(name), name=name) for name in names}
    return _Dataset(tuple(names), templates, body)


def _read_checkpoint(path: Path) -> OfficialNet:
    if not path.is_file():
        raise FileNotFoundError(f"--checkpoint {path} does not exist")
    try:
        # mmap: the optimiser state (two more copies of the weights) stays on disk; zip-format files only.
        raw = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except RuntimeError:
        raw = None
    except Exception as err:  # torch raises several types for foreign or corrupt files
        raise OfficialCheckpointError(f"{path}: not a readable torch file ({load_error(err)})") from err
    if raw is None:
        try:
            raw = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:
            raise OfficialCheckpointError(f"{path}: not a readable torch file ({load_error(err)})") from err
    if not isinstance(raw, dict):
        raise OfficialCheckpointError(
            f"{path}: holds a {type(raw).__name__}, not the release's dict of state dicts"
        )
    return architecture(suite_state(raw, str(path)), str(path))


def _load_net(net: StackFlowNet, official: OfficialNet, source: Path) -> None:
    """Strict load; what does not fit is listed in the release's key names."""
    state = {**official.state, "shape_init": net.shape_init}
    own = net.state_dict()
    wrong = mismatch(
        {official_name(k): v for k, v in own.items()},
        {official_name(k): v for k, v in state.items()},
        shown=6,
    )
    if wrong:
        raise OfficialCheckpointError(f"{source}: does not fit the StackFLOW network it describes: {wrong}")
    net.load_state_dict(state, strict=True)


def _run_config(
    official: OfficialNet, task: ImportOfficialTask, latent_path: Path, body: str
) -> TrainRunConfig:
    data = DataConfig(crop=CropConfig(release_normalisation=True))
    return replace(
        TrainRunConfig(),
        data=data,
        model=official.config,
        losses=LossConfig(),
        latent=latent_path.resolve(),
        body=body,
        body_model_dir=None if task.body_model_dir is None else Path(task.body_model_dir).resolve(),
    )


def import_official(task: ImportOfficialTask) -> dict:
    """Write ``task.out`` and its latent file; returns what was imported (for the summary)."""
    out = check_output_file(Path(task.out), key="out", suffix=".pt")
    latent_path = out.with_name(out.stem + ".latent.safetensors")
    dataset = _dataset(task.data)
    official = _read_checkpoint(Path(task.checkpoint))
    space: LatentSpace = latent_from_official_pca(
        read_official_pca(task.pca), dataset.names, dataset.templates, dataset.body, source=str(task.pca)
    )
    if space.k != official.latent_dim:
        raise OfficialCheckpointError(
            f"{task.pca}: k = {space.k} latent dimensions, the checkpoint's offset flow has {official.latent_dim}"
        )
    if official.num_objects < len(space.object_names):
        raise OfficialCheckpointError(
            f"{task.checkpoint}: stackflow.object_embedding has {official.num_objects} rows, the dataset "
            f"{len(space.object_names)} objects"
        )
    body = build_body_model(dataset.body, model_dir=task.body_model_dir, gender=default_gender(dataset.body))
    net = StackFlowNet(
        official.config, shape_dim=body.shape_dim, latent_dim=space.k, num_objects=official.num_objects,
        shape_init=torch.zeros(body.shape_dim),
    )  # fmt: skip
    _load_net(net, official, Path(task.checkpoint))
    model = StackFlow(net, body, space, LossConfig())
    cfg = _run_config(official, task, latent_path, dataset.body)
    space.save(latent_path)
    save_checkpoint(
        out,
        {
            "format_version": CHECKPOINT_FORMAT,
            "model": model.state_dict(),
            "run_config": json.dumps(config_to_dict(cfg), default=str),
            "imported_from": {"checkpoint": str(task.checkpoint), "pca": str(task.pca), "data": task.data},
        },
    )
    return {
        "out": str(out), "latent": str(latent_path), "objects": len(space.object_names), "k": space.k,
        "anchors": f"{space.m} × {space.n}", "init_cam": list(official.config.camera_init), "body": dataset.body,
    }  # fmt: skip


def format_import(result: dict) -> str:
    """The one-screen summary of an import."""
    return "\n".join(
        [
            f"wrote {result['out']}",
            f"  latent space {result['latent']}: {result['objects']} objects, k {result['k']}, anchors {result['anchors']}",
            f"  body {result['body']}, init_cam (s, tx, ty) {result['init_cam']}, release normalisation on",
            "  evaluate with: invoke evaluate --checkpoint " + result["out"] + " --data <dataset>:ROOT",
        ]
    )
