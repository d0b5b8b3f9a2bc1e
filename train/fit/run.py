"""One training run: its config (:class:`TrainRunConfig`), the model and data it builds, and the fit.

A run config is read from YAML, then ``key=value`` overrides with dotted keys (``trainer.lr=3e-4``,
``model.backbone=resnet18``, ``data.crop.size=128``). An unknown key fails at once, naming the file and the
key. ``--data`` replaces the config's sources: each entry is ``kind:PATH`` or ``ROLE=kind:PATH`` (ROLE
``real`` or ``augmented``); without a role, ``behave``/``intercap`` are real and the rendered kinds
(``suite``, ``wds``, ``official-aug``) augmented (:func:`train.data.dataset.sources_from_cli`).
"""

from __future__ import annotations

import json
import os
import shlex
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from hoi.config import ConfigError, config_to_dict, flat_dict, load_config
from hoi.instance import default_gender
from train.data.dataset import DataConfig, TrainDataset, check_sources, sources_from_cli, worker_init
from train.fit.checkpoints import load_checkpoint
from train.fit.losses import LossConfig
from train.fit.run_dir import RunDir
from train.fit.trainer import FitResult, Trainer, TrainerConfig
from train.fit.validation import chamfer_metrics
from train.model.network import ModelConfig
from train.model.stackflow import StackFlow

__all__ = [
    "DEFAULT_RUNS",
    "RESUME_MAY_CHANGE",
    "TrainRunConfig",
    "TrainTask",
    "after_interrupt",
    "build_run",
    "check_resume_settings",
    "load_run_config",
    "parse_data_specs",
    "run_folder",
    "train_main",
]

DEFAULT_RUNS = Path("out/train")  # RUN = out/train/<config name> unless --out or out= says otherwise


@dataclass(frozen=True)
class TrainRunConfig:
    """Everything one training run reads (the file ``RUN/config.yaml`` holds it in full)."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    losses: LossConfig = field(default_factory=LossConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    latent: Path | None = None  # latent-space file (invoke pca / invoke latent); required
    body: str = "anny"  # anny | smpl | smplh | smplx (the latent space must be built on the same body)
    body_model_dir: Path | None = None  # SMPL-family model files
    out: Path | None = None  # run folder; --out wins


def parse_data_specs(specs: Sequence[str]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``[ROLE=]kind:PATH`` entries → (real, augmented) source lists, by the data module's rule
    (:func:`train.data.dataset.sources_from_cli`); a bad role or kind is a :class:`ConfigError`."""

    try:
        roles = sources_from_cli(specs)
    except ValueError as err:
        raise ConfigError(str(err)) from err
    return roles["real"], roles["augmented"]


def load_run_config(
    config_path: str | Path | None, overrides: Sequence[str] = (), data: Sequence[str] = ()
) -> TrainRunConfig:
    """The run config: defaults ← YAML ← overrides ← ``--data``."""
    cfg = load_config(TrainRunConfig, config_path, overrides)
    if data:
        real, aug = parse_data_specs(data)
        cfg = replace(cfg, data=replace(cfg.data, real=real, augmented=aug))
    return cfg


def _rank() -> int:
    return int(os.environ.get("RANK", "0"))


def build_run(cfg: TrainRunConfig):
    """(model, train set, validation set or None, mix) for a run config. The model is initialised from
    ``trainer.seed`` (identical on every rank)."""

    if cfg.latent is None:
        raise ConfigError(
            "latent: no latent-space file; set latent=FILE in the config or as an override "
            "(build one with: invoke pca --data SPEC --out FILE)"
        )
    torch.manual_seed(cfg.trainer.seed)
    model = StackFlow.from_config(
        cfg.model,
        cfg.losses,
        cfg.latent,
        cfg.body,
        cfg.body_model_dir,
        body_gender=default_gender(cfg.body),
    )
    train_set = TrainDataset(cfg.data, model.object_names, split="train", body=model.body)
    if not cfg.trainer.val_every:
        return model, train_set, None, {"train": train_set.describe_mix(), "val": None}
    try:
        val_set = TrainDataset(cfg.data, model.object_names, split="test", body=model.body)
    except ValueError as err:  # e.g. a source whose test split is empty after filtering
        if _rank() == 0:
            warnings.warn(f"no validation set ({err}); training without validation", stacklevel=2)
        val_set = None
    mix = {"train": train_set.describe_mix(), "val": val_set.describe_mix() if val_set is not None else None}
    return model, train_set, val_set, mix


@dataclass(frozen=True)
class TrainTask:
    """``invoke train`` / ``python -m train.cli train``: the run config, the data, the run folder, and
    ``--set`` overrides of the run config."""

    # YAML train config (configs/train/NAME.yaml: behave, behave_aug, intercap, cpu_small, cpu_tiny)
    config: Path | None = None
    # a source [real=|augmented=]kind:PATH (behave:, intercap:, suite:, wds:, official-aug:), not the config's
    data: tuple[str, ...] = ()
    out: Path | None = None  # run folder (default: the config's out, else out/train/<config name>)
    resume: bool = False  # continue the run in --out exactly where it stopped
    # key=value override of any TrainRunConfig field (e.g. trainer.max_epochs=3)
    overrides: tuple[str, ...] = ()


def run_folder(config_path: str | Path | None, out: str | Path | None, cfg: TrainRunConfig) -> Path:
    """The run folder: ``out``, else the config's ``out``, else ``out/train/<config name>``."""
    if out is not None:
        return Path(out)
    if cfg.out is not None:
        return cfg.out
    return DEFAULT_RUNS / (Path(config_path).stem if config_path is not None else "default")


def after_interrupt(task: TrainTask, argv: Sequence[str]) -> str:
    """What to run after ``task`` (run as ``argv``) was interrupted: once a checkpoint is written, the same
    command with ``--resume`` (the same command again is refused: the folder holds a run); before the first
    checkpoint, the same command (the folder holds no run yet, and a fresh start reuses it)."""
    command = shlex.join(argv)
    try:
        run = (
            Path(task.out)
            if task.out is not None
            else run_folder(task.config, None, load_run_config(task.config, task.overrides, task.data))
        )
    except (ConfigError, OSError, ValueError):  # the config changed since the start: no folder to name
        return f"rerun the same command, plus --resume if the run folder holds checkpoints/last.pt: {command}"
    last = RunDir(run).last_checkpoint
    if not last.is_file():
        return f"no checkpoint was written yet; rerun the same command to start {run} again: {command}"
    if task.resume:
        return f"rerun the same command to continue from {last}: {command}"
    return f"continue from {last} with the same command plus --resume: {command} --resume"


# What a resume may change: how much longer the run goes on, how it logs, validates and checkpoints, and
# where and how fast it runs (a differing trainer.lr warns, and the checkpoint's lr and AdamW kernel are kept). Every other setting is
# the run's own, and a resume continues exactly only with the values its checkpoint records.
RESUME_MAY_CHANGE = (
    *("out", "data.num_workers", "trainer.lr", "trainer.max_epochs", "trainer.max_steps"),
    *("trainer.log_every", "trainer.val_every", "trainer.val_batches", "trainer.val_metric_samples"),
    *("trainer.checkpoint_every", "trainer.checkpoint_every_steps", "trainer.tensorboard"),
    *("trainer.progress", "trainer.device", "trainer.find_unused_parameters", "trainer.fused_adamw"),
)


# Keys holding a path, or kind:PATH sources: compared resolved (the same file by another spelling is the same).
_PATH_KEYS = (
    "latent",
    "body_model_dir",
    "data.background_dir",
    "data.intercap_split",
    "data.behave_refit_cache",
)


def _spelled_alike(flat: dict) -> dict:
    def resolved(path: str) -> str:
        return str(Path(path).expanduser().resolve())

    out = dict(flat)
    for key in _PATH_KEYS:
        if isinstance(out.get(key), str):
            out[key] = resolved(out[key])
    for key in ("data.real", "data.augmented"):
        if isinstance(out.get(key), list):
            out[key] = [
                f"{k}:{resolved(p)}" if sep else s for s in out[key] for k, sep, p in [s.partition(":")]
            ]
    return out


def check_resume_settings(cfg: TrainRunConfig, last: Path) -> None:
    """Refuse a resume whose run config differs from the one ``last`` (the run's last.pt) stores in any
    key but :data:`RESUME_MAY_CHANGE`, naming the keys, before anything is built or written."""
    stored = load_checkpoint(last, mmap=True).get("run_config")  # the config only: the weights stay on disk
    if stored is None:  # a checkpoint written without one (by hand): nothing to compare
        return
    try:
        before = flat_dict(json.loads(stored) if isinstance(stored, str) else stored)
    except (TypeError, ValueError, AttributeError) as err:
        raise ValueError(f"checkpoint {last}: run_config is not a JSON object ({err})") from err
    now = flat_dict(json.loads(json.dumps(config_to_dict(cfg), default=str)))
    before, now = _spelled_alike(before), _spelled_alike(now)
    # Keys on both sides only: a key this version added is not in an older checkpoint's config.
    differ = sorted(
        k for k in before.keys() & now.keys() if k not in RESUME_MAY_CHANGE and before[k] != now[k]
    )
    if differ:
        shown = ", ".join(f"{k} ({before.get(k)!r} → {now.get(k)!r})" for k in differ[:4])
        more = f" and {len(differ) - 4} more" if len(differ) > 4 else ""
        raise ValueError(
            f"--resume: {shown}{more} {'differs' if len(differ) == 1 else 'differ'} from the run's settings "
            f"that {last} records; resume with "
            "them (without --config and --set, the run's config.yaml), or start a new run in another --out"
        )


def train_main(
    config_path: str | Path | None,
    data: Sequence[str] = (),
    out: str | Path | None = None,
    resume: bool = False,
    overrides: Sequence[str] = (),
    *,
    argv: Sequence[str] | None = None,
) -> FitResult:
    """Train (or ``resume``) one run; the run folder is :func:`run_folder`'s. Resuming without
    ``config_path`` reads ``RUN/config.yaml``; a resume is refused, before anything is built or written,
    in a folder without ``checkpoints/last.pt``."""
    if resume and out is not None:
        # Before its config.yaml is read: a folder without a checkpoint says that there is nothing to
        # resume, not that a file is missing. Every rank reads last.pt on a resume, so every rank checks.
        RunDir(out).check(resume=True)
        if config_path is None:
            config_path = RunDir(out).config
    cfg = load_run_config(config_path, overrides, data)
    check_sources(cfg.data)  # settings that would drop part of the method without a word
    cfg.losses.check_samples()
    run = run_folder(config_path, out, cfg)
    if resume and out is None:
        RunDir(run).check(resume=True)  # before the model and the data are built
    cfg = replace(cfg, out=run)
    if resume:
        check_resume_settings(cfg, RunDir(run).last_checkpoint)

    model, train_set, val_set, mix = build_run(cfg)
    trainer = Trainer(
        model,
        cfg.trainer,
        train_set,
        val_set=val_set,
        run_dir=run,
        run_config=cfg,
        mix=mix,
        argv=list(argv) if argv is not None else None,
        num_workers=cfg.data.num_workers,
        worker_init_fn=worker_init if cfg.data.num_workers else None,
        metrics_fn=chamfer_metrics(val_set)
        if val_set is not None and cfg.trainer.val_metric_samples
        else None,
    )
    result = trainer.fit(resume=resume)
    if _rank() == 0:
        shown = {k: v for k, v in result.last_validation.items() if k == "val/total" or "/metric/" in k}
        val = ", ".join(f"{k}={v:.4g}" for k, v in sorted(shown.items()))
        loss = result.last_losses.get("total")  # none when a resume found the run already finished
        print(
            f"stopped ({result.stopped_by}) after {result.epoch} epochs, {result.global_step} steps"
            + (f"; loss {loss:.4g}" if loss is not None else "")
            + (f"; {val}" if val else "")
        )
        print(f"run folder: {run}")
    return result
