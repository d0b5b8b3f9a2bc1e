"""``invoke train-coords``: train (or resume) the object-coordinate network in a run folder.

The run folder is the trainer's (:class:`train.fit.trainer.Trainer`: ``config.yaml``, ``log.jsonl``,
``checkpoints/last.pt`` and ``best.pt``, exact resume after a kill), so ``invoke train``'s conventions hold:
``--config`` YAML ← ``--set`` overrides ← ``--data``; ``--resume`` continues the run and refuses changed
settings. The object order of the coordinate channels is fixed when the run starts (``objects``: the sources'
object names, sorted, unless given) and stored with the run.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from hoi.config import ConfigError, config_from_dict, load_config
from hoi.datasets.suite import SuiteDataset
from train.coords.data import CoordsDataConfig, CoordsDataset
from train.coords.network import CoordsLossConfig, CoordsModelConfig, CoordsNet
from train.data.sample import parse_source
from train.fit.checkpoints import load_checkpoint
from train.fit.run import check_resume_settings
from train.fit.run_dir import RunDir
from train.fit.trainer import FitResult, Trainer, TrainerConfig
from train.model.weights import load_weights

__all__ = ["CoordsRunConfig", "CoordsTrainTask", "build_coords_run", "load_coords_model", "train_coords_main"]

DEFAULT_COORDS_RUN = Path("out/coords")


def _trainer_defaults() -> TrainerConfig:
    # a few thousand small crops: validation every epoch on at most 20 batches, the best by coordinate error
    return TrainerConfig(
        lr=1e-3, max_epochs=30, drop_lr_at=24, val_batches=20, val_metric_samples=256,
        best_metric="val/metric/coord_error_mm",
    )  # fmt: skip


@dataclass(frozen=True)
class CoordsRunConfig:
    """Everything one coordinate-network run reads (``RUN/config.yaml`` holds it in full)."""

    data: CoordsDataConfig = field(default_factory=CoordsDataConfig)
    model: CoordsModelConfig = field(default_factory=CoordsModelConfig)
    losses: CoordsLossConfig = field(default_factory=CoordsLossConfig)
    trainer: TrainerConfig = field(default_factory=_trainer_defaults)
    objects: tuple[str, ...] = ()  # the coordinate channels' object order; () = the sources' objects, sorted
    out: Path | None = None  # run folder; --out wins


@dataclass(frozen=True)
class CoordsTrainTask:
    """``invoke train-coords``: the run config, the renders, the run folder, and ``--set`` overrides."""

    config: Path | None = None  # YAML run config (configs/coords/cpu.yaml)
    data: tuple[
        str, ...
    ] = ()  # a suite:DIR of renders (captured or augmented), replacing the config's sources
    out: Path | None = None  # run folder (default: the config's out, else out/coords)
    resume: bool = False  # continue the run in --out exactly where it stopped
    overrides: tuple[
        str, ...
    ] = ()  # key=value override of any CoordsRunConfig field (e.g. trainer.max_epochs=3)


def load_coords_config(
    config_path: str | Path | None, overrides: Sequence[str] = (), data: Sequence[str] = ()
) -> CoordsRunConfig:
    """The run config: defaults ← YAML ← overrides ← ``--data``; the sources are checked to exist."""
    cfg = load_config(CoordsRunConfig, config_path, overrides)
    if data:
        cfg = replace(cfg, data=replace(cfg.data, sources=tuple(data)))
    if not cfg.data.sources:
        raise ConfigError("data.sources: no renders to learn from; give --data suite:DIR (one or more)")
    for spec in cfg.data.sources:
        try:
            kind, _ = parse_source(spec)
        except ValueError as err:
            raise ConfigError(f"--data {err}") from err
        if kind != "suite":
            raise ConfigError(f"--data {spec!r}: the coordinate network learns from suite: renders only")
    return cfg


def source_objects(sources: Sequence[str]) -> tuple[str, ...]:
    """The object names of the sources' instances, sorted."""
    names = set()
    for spec in sources:
        ds = SuiteDataset(parse_source(spec)[1])
        names.update(ds.instance(key).object_name for key in ds.instance_ids())
    return tuple(sorted(names))


def build_coords_run(cfg: CoordsRunConfig) -> tuple[CoordsNet, CoordsDataset, CoordsDataset | None]:
    """(network, train set, validation set or None); the network is initialised from ``trainer.seed``."""
    torch.manual_seed(cfg.trainer.seed)
    model = CoordsNet(cfg.model, cfg.losses, list(cfg.objects), cfg.data.input_size)
    train_set = CoordsDataset(cfg.data, model.object_names, "train")
    missing = [n for n in model.object_names if n not in train_set.extents]
    if missing:
        raise ConfigError(f"objects: {missing} have no training views in {list(cfg.data.sources)}")
    model.half_extents.copy_(torch.as_tensor(np.stack([train_set.extents[n] for n in model.object_names])))
    val_set = None
    if cfg.trainer.val_every:
        try:
            val_set = CoordsDataset(cfg.data, model.object_names, "test")
        except ValueError as err:  # no held-out views (every source's split.json trains on all of it)
            warnings.warn(f"no validation set ({err}); training without validation", stacklevel=2)
    return model, train_set, val_set


def train_coords_main(
    config_path: str | Path | None,
    data: Sequence[str] = (),
    out: str | Path | None = None,
    resume: bool = False,
    overrides: Sequence[str] = (),
    *,
    argv: Sequence[str] | None = None,
) -> FitResult:
    """Train (or ``resume``) one coordinate-network run; without ``config_path``, a resume reads
    ``RUN/config.yaml``. A resume is refused, before anything is written, where no checkpoint is."""
    if resume and out is not None:
        RunDir(out).check(resume=True)
        if config_path is None:
            config_path = RunDir(out).config
    cfg = load_coords_config(config_path, overrides, data)
    run = Path(out) if out is not None else (cfg.out or DEFAULT_COORDS_RUN)
    if resume and out is None:
        RunDir(run).check(resume=True)
    cfg = replace(cfg, out=run, objects=cfg.objects or source_objects(cfg.data.sources))
    if resume:
        check_resume_settings(cfg, RunDir(run).last_checkpoint)
    model, train_set, val_set = build_coords_run(cfg)
    mix = {"train": {"views": len(train_set), "sources": list(cfg.data.sources)},
           "val": {"views": len(val_set)} if val_set is not None else None}  # fmt: skip
    trainer = Trainer(
        model, cfg.trainer, train_set, val_set=val_set, run_dir=run, run_config=cfg, mix=mix,
        argv=list(argv) if argv is not None else None, num_workers=cfg.data.num_workers,
    )  # fmt: skip
    result = trainer.fit(resume=resume)
    err = result.last_validation.get("val/metric/coord_error_mm")
    shown = f"; validation coordinate error {err:.1f} mm" if err is not None else ""
    print(f"stopped ({result.stopped_by}) after {result.epoch} epochs, {result.global_step} steps{shown}")
    print(f"run folder: {run}")
    return result


def load_coords_model(checkpoint: str | Path, device: str = "cpu") -> tuple[CoordsNet, CoordsRunConfig]:
    """(network in eval mode, its run config) from a ``train-coords`` checkpoint (a run folder means its
    ``checkpoints/best.pt``, else ``last.pt``)."""
    path = Path(checkpoint)
    if path.is_dir():
        run = RunDir(path)
        path = run.best_checkpoint if run.best_checkpoint.is_file() else run.last_checkpoint
    state = load_checkpoint(path, map_location=device)
    stored = state.get("run_config")
    if stored is None or "model" not in state:
        raise ValueError(f"{path}: not a train-coords checkpoint (no run_config or model)")
    cfg = config_from_dict(CoordsRunConfig, json.loads(stored) if isinstance(stored, str) else stored,
                           source=f"{path}: run_config")  # fmt: skip
    if not cfg.objects:
        raise ValueError(f"{path}: run_config.objects is empty; the channels' object order is unknown")
    model = CoordsNet(cfg.model, cfg.losses, list(cfg.objects), cfg.data.input_size)
    load_weights(model, state["model"], source=str(path))
    return model.to(device).eval(), cfg
