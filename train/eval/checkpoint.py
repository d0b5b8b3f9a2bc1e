"""A trained model for evaluation: the run settings and the network from a training checkpoint.

The run settings are those the checkpoint stores (the trainer stores the run config in every one), so a
checkpoint evaluates as it was trained whatever became of the run's ``config.yaml`` (rewritten by a later
resume, edited, damaged or deleted). Only a checkpoint without a stored config (one written by hand) takes
the ``config.yaml`` next to it or one or two folders above it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from hoi.config import config_from_dict
from hoi.instance import default_gender
from hoi.io.paths import input_file
from train.fit.checkpoints import load_checkpoint
from train.fit.run import TrainRunConfig, load_run_config
from train.model.stackflow import StackFlow
from train.model.weights import load_weights

__all__ = ["check_device", "load_model", "model_only", "run_config"]


def _check_exists(checkpoint: Path) -> None:
    example = "checkpoints/last.pt" if (checkpoint / "checkpoints").is_dir() else "last.pt"
    input_file(checkpoint, "--checkpoint", example=example)


def check_device(device: str, *, here: bool = True) -> torch.device:
    """``--device`` as a :class:`torch.device`: ``cpu``, or ``cuda`` / ``cuda:N`` where torch sees that GPU.
    ``here=False``: the name only (the device is another node's, as with Ray actors)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {device!r}: not a device this suite runs on; give cpu, cuda or cuda:N")
    if not here:
        return dev
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: torch sees no CUDA GPU on this machine; use --device cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
    return dev


def _stored_run_config(checkpoint: Path, stored: Any) -> TrainRunConfig:
    """The run config a checkpoint stores (JSON text, as the trainer writes it)."""
    try:
        data = json.loads(stored) if isinstance(stored, str) else stored
    except json.JSONDecodeError as err:
        raise ValueError(f"{checkpoint}: run_config is not JSON ({err}); the checkpoint is damaged") from err
    if not isinstance(data, dict):
        raise ValueError(f"{checkpoint}: run_config is a {type(data).__name__}, not a mapping of settings")
    return config_from_dict(TrainRunConfig, data, source=f"{checkpoint}: run_config")


def run_config(checkpoint: Path, state: Mapping[str, Any] | None = None) -> TrainRunConfig:
    """The run config of a checkpoint (``state``: the loaded checkpoint, if at hand): the one it stores,
    else the run's ``config.yaml`` next to it or one or two folders above it."""

    checkpoint = Path(checkpoint)
    if state is None:
        _check_exists(checkpoint)
        state = load_checkpoint(checkpoint, mmap=True)  # the stored config only: the weights stay on disk
    if state.get("run_config") is not None:
        return _stored_run_config(checkpoint, state["run_config"])
    candidates = [checkpoint.parent / "config.yaml", checkpoint.parent.parent / "config.yaml",
                  checkpoint.parent.parent.parent / "config.yaml"]  # fmt: skip
    config = next((p for p in candidates if p.is_file()), None)
    if config is None:
        raise FileNotFoundError(
            f"{checkpoint}: it stores no run config, and no run config.yaml found in {[str(p) for p in candidates]}"
        )
    return load_run_config(config)


def load_model(checkpoint: str | Path, device: str = "cpu"):
    """(StackFlow, run config) from a trainer checkpoint, built by the run config it stores
    (:func:`run_config`)."""

    checkpoint = Path(checkpoint)
    check_device(device)
    _check_exists(checkpoint)
    state = load_checkpoint(checkpoint, map_location=device)
    if "model" not in state:
        raise ValueError(f"{checkpoint}: field 'model' (the state dict) is missing")
    cfg = run_config(checkpoint, state)
    model = StackFlow.from_config(
        cfg.model, cfg.losses, latent_file(checkpoint, cfg.latent), cfg.body, cfg.body_model_dir,
        body_gender=default_gender(cfg.body),
    )  # fmt: skip
    load_weights(model, state["model"], source=str(checkpoint))
    return model.to(device).eval(), cfg


def latent_file(checkpoint: Path, latent: Path | None) -> Path | None:
    """The run config's latent file, or the file of that name beside the checkpoint when the stored path is gone
    (a checkpoint moved with its latent file, as ``invoke import-official`` writes them). The weights carry the
    latent space anyway; the file gives the model its shapes before they load."""
    if latent is None or Path(latent).is_file():
        return latent
    beside = checkpoint.parent / Path(latent).name
    return beside if beside.is_file() else latent


def model_only(checkpoint: str, device: str):
    return load_model(checkpoint, device)[0]
