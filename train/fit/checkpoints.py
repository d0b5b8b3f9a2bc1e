"""Checkpoints: what one holds, writing it whole, reading it back, and the RNG states that make a resume exact.

A checkpoint is a ``torch.save``'d dict that loads with ``weights_only=True`` (tensors, lists, numbers,
strings): the loop's :class:`Position`, the model, optimiser and grad-scaler states, every rank's RNG states
(torch CPU and CUDA, numpy's legacy global, python's, the loss generator) and, as JSON, the trainer config,
the run config and the data mix. Every rank takes part in a write (the RNG states are gathered); rank 0
writes. With as many processes as the checkpoint's writer, a resume restores each rank's RNGs, so the
steps after it are those of an uninterrupted run (see :mod:`train.fit.trainer`); with another number it
reseeds them from (seed, rank, step) and says so.
"""

from __future__ import annotations

import json
import random
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from hoi.instance import sample_seed
from hoi.io.atomic import atomic_path
from hoi.io.bounds import read_json
from train.fit.distributed import Processes, gather_from_ranks
from train.fit.run_dir import RunDir
from train.model.weights import load_error, load_weights

__all__ = [
    "CHECKPOINT_FORMAT",
    "Position",
    "RunRecord",
    "TrainingObjects",
    "checkpoint_state",
    "load_checkpoint",
    "resume",
    "rng_state",
    "save_checkpoint",
    "seed_process",
    "set_rng_state",
    "write_checkpoint",
]

CHECKPOINT_FORMAT = 1


@dataclass(frozen=True)
class Position:
    """Where the loop stands, as a checkpoint records it."""

    epoch: int  # the epoch in progress (0-based); == epochs completed at an epoch boundary
    batch_in_epoch: int  # batches of ``epoch`` already consumed
    global_step: int
    base_lr: float  # the lr before any drop; on resume the checkpoint's wins over the config's
    best: float | None  # best value of the best metric so far


@dataclass(frozen=True)
class TrainingObjects:
    """What a checkpoint saves the state of and a resume loads back into, in place."""

    model: nn.Module
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    loss_generator: torch.Generator


@dataclass(frozen=True)
class RunRecord:
    """What every checkpoint of a run repeats: its configs and data mix (as JSON), and the best metric's name."""

    trainer_config: Mapping[str, Any]  # config_to_dict(TrainerConfig)
    run_config: Mapping[str, Any]
    mix: Mapping[str, Any] | None
    best_metric: str


# --- files ------------------------------------------------------------------------------------------------


def save_checkpoint(path: str | Path, state: Mapping[str, Any]) -> None:
    """``torch.save`` to a temporary file in the same folder, fsync, ``os.replace``: never half-written."""
    with atomic_path(path) as tmp:
        torch.save(dict(state), tmp)


def load_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu", *, mmap: bool = False
) -> dict[str, Any]:
    """Load a trainer checkpoint with ``weights_only=True``; errors name the file. ``mmap``: tensors are
    mapped from the file, not read, until used (for a caller that needs only the small fields)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as err:  # torch raises several types for truncated or foreign files
        raise ValueError(f"checkpoint {path} is not a readable torch file ({load_error(err)})") from err
    if not isinstance(state, dict) or "format_version" not in state:
        raise ValueError(f"checkpoint {path} is not a trainer checkpoint (no format_version)")
    if state["format_version"] != CHECKPOINT_FORMAT:
        raise ValueError(
            f"checkpoint {path} has format {state['format_version']}, this trainer reads {CHECKPOINT_FORMAT}"
        )
    return state


# --- RNG states -------------------------------------------------------------------------------------------


def rng_state(loss_generator: torch.Generator) -> dict[str, Any]:
    """Every RNG of this process, as tensors, lists and numbers (loadable with weights_only=True)."""
    # The legacy global numpy RNG is saved because libraries (and user datasets) may draw from it.
    name, keys, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002
    version, py_state, py_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {
            "name": name,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "gauss": float(gauss),
        },
        "python": {"version": version, "state": list(py_state), "gauss": py_gauss},
        "loss_generator": loss_generator.get_state(),
    }


def set_rng_state(state: Mapping[str, Any], loss_generator: torch.Generator) -> None:
    """Restore what :func:`rng_state` captured (CUDA states only where CUDA is available)."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state(  # noqa: NPY002
        (n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"])
    )
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    loss_generator.set_state(state["loss_generator"])


def seed_process(seed: int) -> None:
    """Seed this process's global RNGs: torch, numpy's legacy global and python's."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - the legacy global RNG, for code that uses it
    random.seed(seed)


# --- write and resume -------------------------------------------------------------------------------------


def checkpoint_state(
    position: Position, objects: TrainingObjects, record: RunRecord, *, rngs: list[Any], world_size: int
) -> dict[str, Any]:
    """The checkpoint dict; ``rngs`` holds one :func:`rng_state` per rank."""
    return {
        "format_version": CHECKPOINT_FORMAT,
        "epoch": position.epoch,
        "batch_in_epoch": position.batch_in_epoch,
        "global_step": position.global_step,
        "world_size": world_size,
        "model": objects.model.state_dict(),
        "optimizer": objects.optimizer.state_dict(),
        "scaler": objects.scaler.state_dict() if objects.scaler.is_enabled() else {},
        "base_lr": position.base_lr,
        "best": {"metric": record.best_metric, "value": position.best},
        "rng": rngs,  # one entry per rank
        "trainer_config": json.dumps(record.trainer_config),
        "run_config": json.dumps(record.run_config, default=str),
        "mix": json.dumps(record.mix, default=str),
    }


def write_checkpoint(
    path: Path, position: Position, objects: TrainingObjects, record: RunRecord, procs: Processes
) -> None:
    """Save a checkpoint at ``path``; every rank calls this (the RNG states are gathered), rank 0 writes."""
    rngs = gather_from_ranks(rng_state(objects.loss_generator), procs)
    state = checkpoint_state(position, objects, record, rngs=rngs, world_size=procs.world_size)
    if procs.is_main:
        save_checkpoint(path, state)


# What a resume reads from a checkpoint (an evaluation needs only "model").
_RESUME_KEYS = ("model", "optimizer", "scaler", "epoch", "batch_in_epoch", "global_step", "base_lr", "best",
                "rng")  # fmt: skip


def resume(run_dir: RunDir, objects: TrainingObjects, procs: Processes, *, lr: float, seed: int) -> Position:
    """Load the run's last.pt into ``objects`` and this rank's RNGs; the position to continue from. It
    writes nothing, so a checkpoint that does not fit is refused before the run folder is touched.

    ``lr`` is the config's (a differing one warns: the checkpoint's is kept); best.json wins over the
    checkpoint's best value, since a validation after the last checkpoint may have improved it. Warnings
    point at the caller of ``Trainer.fit`` (stacklevel: resume ← Trainer._resume ← fit).
    """
    path, best_record = run_dir.last_checkpoint, run_dir.best_record
    state = load_checkpoint(path)  # on the CPU: RNG states must stay CPU tensors; the rest is copied
    missing = [key for key in _RESUME_KEYS if key not in state]
    if missing:
        raise ValueError(f"checkpoint {path}: {missing[0]!r} is missing, so the run cannot continue from it")
    load_weights(
        objects.model, state["model"], source=f"checkpoint {path}",
        advice="resume with the model settings it was trained with, or start a new run with another --out",
    )  # fmt: skip
    try:  # restores lr and weight decay, not the config's
        objects.optimizer.load_state_dict(state["optimizer"])
    except (ValueError, KeyError) as err:
        raise ValueError(f"checkpoint {path}: the optimiser state does not fit the model ({err})") from err
    if state["scaler"] and objects.scaler.is_enabled():
        objects.scaler.load_state_dict(state["scaler"])
    epoch, batch_in_epoch = int(state["epoch"]), int(state["batch_in_epoch"])
    global_step, base_lr = int(state["global_step"]), float(state["base_lr"])
    if base_lr != lr and procs.is_main:
        warnings.warn(
            f"trainer.lr={lr:g} differs from the checkpoint's {base_lr:g}; the checkpoint's "
            "learning rate (and optimiser state) is kept, so the run continues exactly",
            stacklevel=4,
        )
    best = state["best"]["value"]
    if best_record.is_file():
        best = read_json(best_record).get("value", best)
    if len(state["rng"]) == procs.world_size:
        set_rng_state(state["rng"][procs.rank], objects.loss_generator)
    else:
        warnings.warn(
            f"checkpoint {path} was written by {len(state['rng'])} processes, this run has "
            f"{procs.world_size}: the RNGs are reseeded, so the run continues but not bit for bit",
            stacklevel=4,
        )
        seed_process(sample_seed(seed, "rank", procs.rank, global_step))
        objects.loss_generator.manual_seed(sample_seed(seed, "loss", procs.rank, global_step))
    return Position(epoch, batch_in_epoch, global_step, base_lr, best)
