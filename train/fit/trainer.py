"""The training loop (docs/method.md §6.3): AdamW, gradient clipping, one learning-rate drop, exact resume, DDP.

The trainer drives any ``nn.Module`` with ``training_losses(batch, *, epoch, generator) -> dict[str, Tensor]``
(weighted scalar terms by name plus ``"total"``; ``"raw/…"`` entries are logged, not summed). An optional
``validation_metrics(batch) -> dict[str, Tensor]`` (per-sample ``(B,)`` or scalar values, e.g. Chamfer
without post-optimisation) is averaged over ``val_metric_samples`` validation samples.

:meth:`Trainer.fit` reads as its stages: build (device, process group, optimiser, run folder) → resume →
loop over epochs (set the lr → steps: forward, non-finite check, backward, clip, update → log → checkpoint
→ validate → best). Checkpoints are written before validation, so a failing validation leaves them.

Determinism and resume: the data order of each epoch comes from (seed, epoch)
(:class:`EpochBatchSampler`), DataLoader workers get their seeds from a generator seeded the same way,
and every RNG (torch CPU and CUDA, numpy, python, the loss generator) is saved per rank in the
checkpoint. A resume mid-epoch skips the consumed batches without loading them. At a fixed seed on the
CPU the steps after a resume give the same losses, bit for bit, as an uninterrupted run (for StackFlow
with one intra-op thread, ``OMP_NUM_THREADS=1``: with two, some multi-threaded CPU kernels already differ
in the last bits between two fresh runs). Augmentations are resumable exactly when the Dataset draws them
from (seed, epoch, index) (it may define ``set_epoch(epoch)``), not from a worker's running RNG.

Distributed: under ``torchrun --nproc-per-node N`` the model is wrapped in DDP (gloo on the CPU, NCCL on
GPUs), each rank reads its slice of the epoch's order, and only rank 0 writes. ``batch_size`` is per rank.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import random
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm.auto import tqdm

from hoi.config import config_from_dict, config_to_dict
from hoi.instance import sample_seed
from hoi.io.atomic import atomic_path, atomic_write_json
from hoi.io.bounds import read_json
from train.fit.run_dir import RunDir

__all__ = [
    "CHECKPOINT_FORMAT",
    "EpochBatchSampler",
    "FitResult",
    "Trainer",
    "TrainerConfig",
    "build_optimizer",
    "load_checkpoint",
    "save_checkpoint",
    "trainer_config_from_checkpoint",
]

CHECKPOINT_FORMAT = 1


@dataclass(frozen=True)
class TrainerConfig:
    """Optimisation, logging and checkpointing; the defaults are the release's (docs/method.md §6.3)."""

    lr: float = 1e-4  # AdamW
    weight_decay: float = 1e-4
    # torch's fused AdamW kernel (CPU and CUDA): one pass over each tensor instead of ~8, 3.4× faster than the
    # per-tensor loop on StackFlow's 12.6 M CPU parameters; the same update up to the last bits. false = the loop.
    fused_adamw: bool = True
    grad_clip: float = 10.0  # max global L2 norm of the gradients; 0 turns clipping off
    batch_size: int = 32  # per process: under DDP the global batch is batch_size × world size
    drop_last: bool = True
    max_epochs: int = 200
    drop_lr_at: int | None = 180  # lr × lr_drop_factor from this (0-based) epoch on, once; null = never
    lr_drop_factor: float = 0.1
    seed: int = (
        7  # the base seed: model init, data order, per-rank RNGs and the loss generator derive from it
    )
    max_steps: int | None = None  # stop (with a checkpoint) after this many steps in total; smoke runs
    log_every: int = 1  # steps between log.jsonl lines and TensorBoard scalars
    val_every: int = 1  # epochs between validation passes; 0 = never
    val_batches: int = 101  # the release evaluates ≤ 101 test batches after each epoch
    val_metric_samples: int = 256  # samples passed to model.validation_metrics (Chamfer w/o optimisation)
    best_metric: str = "val/total"  # a key of the validation record; best.pt keeps its best value
    best_mode: Literal["min", "max"] = "min"
    checkpoint_every: int = 1  # epochs between checkpoints/last.pt writes (the last epoch always writes)
    checkpoint_every_steps: int = 0  # also write last.pt every this many steps, mid-epoch; 0 = off
    tensorboard: bool = False  # TensorBoard scalars in RUN/tb via tensorboardX
    progress: bool = True  # a tqdm bar with images/s and the ETA (rank 0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = False  # CUDA only: autocast the forward (amp_dtype); float16 also scales the loss
    amp_dtype: Literal["bfloat16", "float16"] = "bfloat16"
    find_unused_parameters: bool = False  # DDP: set when some parameters get no gradient in a step

    def __post_init__(self) -> None:
        positive = ("lr", "batch_size", "max_epochs", "log_every", "checkpoint_every")
        for key in positive:
            if getattr(self, key) <= 0:
                raise ValueError(f"{key} must be > 0, got {getattr(self, key)}")
        nonneg = ("weight_decay", "grad_clip", "val_every", "val_batches", "val_metric_samples")
        for key in (*nonneg, "checkpoint_every_steps"):
            if getattr(self, key) < 0:
                raise ValueError(f"{key} must be ≥ 0, got {getattr(self, key)}")
        if self.max_steps is not None and self.max_steps <= 0:
            raise ValueError(f"max_steps must be > 0 or null, got {self.max_steps}")
        if self.drop_lr_at is not None and self.drop_lr_at < 0:
            raise ValueError(f"drop_lr_at must be ≥ 0 or null, got {self.drop_lr_at}")
        if not 0.0 < self.lr_drop_factor <= 1.0:
            raise ValueError(f"lr_drop_factor must be in (0, 1], got {self.lr_drop_factor}")

    def lr_at(self, epoch: int, base_lr: float | None = None) -> float:
        """The learning rate of a (0-based) epoch: base, then × lr_drop_factor from ``drop_lr_at`` on."""
        base = self.lr if base_lr is None else base_lr
        dropped = self.drop_lr_at is not None and epoch >= self.drop_lr_at
        return base * (self.lr_drop_factor if dropped else 1.0)


@dataclass(frozen=True)
class FitResult:
    """Where a :meth:`Trainer.fit` call stopped."""

    global_step: int
    epoch: int  # epochs completed
    last_losses: dict[str, float]  # the last step's terms (averaged over ranks)
    last_validation: dict[str, float]  # the last validation record ({} if none ran)
    best: float | None  # best value of best_metric so far
    stopped_by: Literal["max_epochs", "max_steps"]


# --- data order ------------------------------------------------------------------------------------------


class EpochBatchSampler(Sampler[list[int]]):
    """One rank's batches of one epoch; the order depends only on (seed, epoch), so a resume can skip.

    Like ``DistributedSampler``: the epoch's permutation is cut to a multiple of ``world_size`` (with
    ``drop_last``) or padded by wrapping around (without), and rank ``r`` takes every ``world_size``-th
    index from ``r``. ``skip`` drops that many leading batches (those a resumed run already consumed).
    """

    def __init__(
        self,
        size: int,
        batch_size: int,
        *,
        seed: int,
        epoch: int,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        drop_last: bool = True,
        skip: int = 0,
    ):
        if size <= 0:
            raise ValueError("the dataset is empty: nothing to sample")
        self.size, self.batch_size, self.seed, self.epoch = size, batch_size, seed, epoch
        self.rank, self.world_size, self.shuffle, self.drop_last, self.skip = (
            rank,
            world_size,
            shuffle,
            drop_last,
            skip,
        )

    def _indices(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(sample_seed(self.seed, "order", self.epoch))
            order = torch.randperm(self.size, generator=g).tolist()
        else:
            order = list(range(self.size))
        if self.drop_last:
            order = order[: (self.size // self.world_size) * self.world_size]
        elif self.size % self.world_size:
            pad = self.world_size - self.size % self.world_size
            order += (order * math.ceil(pad / self.size))[:pad]
        return order[self.rank :: self.world_size]

    def _batches(self) -> list[list[int]]:
        mine = self._indices()
        batches = [mine[i : i + self.batch_size] for i in range(0, len(mine), self.batch_size)]
        if self.drop_last and batches and len(batches[-1]) < self.batch_size:
            batches.pop()
        return batches

    def batches_per_epoch(self) -> int:
        return len(self._batches())

    def __iter__(self) -> Iterator[list[int]]:
        yield from self._batches()[self.skip :]

    def __len__(self) -> int:
        return max(self.batches_per_epoch() - self.skip, 0)


# --- checkpoints ------------------------------------------------------------------------------------------


def save_checkpoint(path: str | Path, state: Mapping[str, Any]) -> None:
    """``torch.save`` to a temporary file in the same folder, fsync, ``os.replace``: never half-written."""
    with atomic_path(path) as tmp:
        torch.save(dict(state), tmp)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a trainer checkpoint with ``weights_only=True``; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises several types for truncated or foreign files
        raise ValueError(f"checkpoint {path} is not a readable torch file ({err})") from err
    if not isinstance(state, dict) or "format_version" not in state:
        raise ValueError(f"checkpoint {path} is not a trainer checkpoint (no format_version)")
    if state["format_version"] != CHECKPOINT_FORMAT:
        raise ValueError(
            f"checkpoint {path} has format {state['format_version']}, this trainer reads {CHECKPOINT_FORMAT}"
        )
    return state


def _rng_state(loss_generator: torch.Generator) -> dict[str, Any]:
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


def _set_rng_state(state: Mapping[str, Any], loss_generator: torch.Generator) -> None:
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


def _seed_process(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - the legacy global RNG, for code that uses it
    random.seed(seed)


# --- helpers ------------------------------------------------------------------------------------------------


class _LossModule(nn.Module):
    """Routes ``training_losses`` through ``forward`` so that DDP's gradient hooks see the call."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: Any, epoch: int, generator: torch.Generator | None) -> dict[str, Tensor]:
        return self.model.training_losses(batch, epoch=epoch, generator=generator)


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)) and batch and isinstance(batch[0], Tensor):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch


def _batch_size(batch: Any) -> int:
    if isinstance(batch, Tensor):
        return int(batch.shape[0])
    if isinstance(batch, Mapping):
        for v in batch.values():
            if isinstance(v, Tensor) and v.ndim > 0:
                return int(v.shape[0])
            if isinstance(v, (list, tuple)):
                return len(v)
    if isinstance(batch, (list, tuple)) and batch:
        return _batch_size(batch[0])
    raise TypeError(f"cannot tell the batch size of a {type(batch).__name__}")


def _resolve_device(kind: str, local_rank: int) -> torch.device:
    if kind == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("trainer.device=cuda, but torch sees no CUDA device; use device=cpu or auto")
    if kind == "cuda" or (kind == "auto" and torch.cuda.is_available()):
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def _format_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    return f"{h}:{rem // 60:02d}:{rem % 60:02d}"


def build_optimizer(params: list[nn.Parameter], config: TrainerConfig) -> torch.optim.AdamW:
    """The trainer's AdamW over ``params`` (lr, weight decay and kernel from ``config``).

    The fused kernel is used where torch has one for every parameter (floating point, CPU or CUDA). A resume
    restores the checkpoint's choice with its param groups (``load_state_dict``), so a run continues with the
    kernel it started with.
    """
    fused = config.fused_adamw and all(
        p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params
    )
    return torch.optim.AdamW(
        params, lr=config.lr, weight_decay=config.weight_decay, fused=True if fused else None
    )


def _clip_gradients(params: list[nn.Parameter], max_norm: float) -> Tensor:
    """The global L2 norm of the gradients (a scalar tensor), after scaling them to ≤ ``max_norm`` (0 = off).

    The same arithmetic as ``clip_grad_norm_``, except that the gradients are left untouched when its factor
    ``min(max_norm / (norm + 1e-6), 1)`` is 1 (most steps): the ×1 pass over every gradient is skipped. That
    choice reads the norm on the host, a sync the trainer pays anyway to log it.
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    total = torch.nn.utils.get_total_norm(grads)
    if max_norm > 0 and bool(max_norm / (total + 1e-6) < 1.0):
        torch.nn.utils.clip_grads_with_norm_(params, max_norm, total)
    return total


# --- the trainer ------------------------------------------------------------------------------------------


class Trainer:
    """Train ``model`` on ``train_set``; see the module docstring for the stages and the guarantees.

    ``run_dir`` (a folder or :class:`RunDir`) receives the log, checkpoints and metadata; ``None`` keeps
    nothing on disk (benchmarks). ``run_config`` is the full run config (a dataclass or a mapping) stored in
    config.yaml and in every checkpoint; ``mix`` is the data module's description of the mix (mix.json and
    every checkpoint). ``argv`` is the command line to record (default ``sys.argv``). ``num_workers`` and
    ``worker_init_fn`` go to the DataLoaders (the data module owns them: ``data.num_workers``).
    ``metrics_fn(model, batch)`` computes validation metrics (default: ``model.validation_metrics`` if any).
    """

    def __init__(
        self,
        model: nn.Module,
        config: TrainerConfig,
        train_set: Dataset,
        *,
        val_set: Dataset | None = None,
        collate_fn: Callable | None = None,
        run_dir: RunDir | str | Path | None = None,
        run_config: Any = None,
        mix: Mapping[str, Any] | None = None,
        argv: list[str] | None = None,
        num_workers: int = 0,
        worker_init_fn: Callable[[int], None] | None = None,
        metrics_fn: Callable[[nn.Module, Any], Mapping[str, Tensor]] | None = None,
    ):
        if not callable(getattr(model, "training_losses", None)):
            raise TypeError(
                f"{type(model).__name__} has no training_losses(batch, *, epoch, generator) method"
            )
        self.model = model
        self.config = config
        self.train_set, self.val_set, self.collate_fn = train_set, val_set, collate_fn
        self.run_dir = RunDir(run_dir) if isinstance(run_dir, (str, Path)) else run_dir
        self.run_config = (
            config_to_dict(run_config) if run_config is not None else {"trainer": config_to_dict(config)}
        )
        self.mix = dict(mix) if mix is not None else None
        self.argv = argv
        self.num_workers, self.worker_init_fn = num_workers, worker_init_fn
        self.metrics_fn = metrics_fn
        # progress state (what a checkpoint restores)
        self.epoch = 0  # the epoch in progress (0-based); == epochs completed at an epoch boundary
        self.batch_in_epoch = 0  # batches of self.epoch already consumed
        self.global_step = 0
        self.base_lr = config.lr
        self.best: float | None = None
        self.last_losses: dict[str, float] = {}
        self.last_validation: dict[str, float] = {}
        self._built = False
        self._sync_after_step = False  # DDP, fresh start: rank 0's parameters after the first step
        # step timing for images/s and the ETA (reset by the loop; _batches_per_epoch set per epoch's loader)
        self._train_seconds, self._steps_timed, self._tick = 0.0, 0, time.perf_counter()
        self._batches_per_epoch = 0

    # --- stage 1: build ----------------------------------------------------------------------------------

    def _build(self, resume: bool) -> None:
        cfg = self.config
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self._own_group = False
        if self.world_size > 1 and not dist.is_initialized():
            local_rank = int(os.environ.get("LOCAL_RANK", "0"))
            self.device = _resolve_device(cfg.device, local_rank)
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
            self._own_group = True
        else:
            self.device = _resolve_device(cfg.device, int(os.environ.get("LOCAL_RANK", "0")))
        self.distributed = dist.is_initialized() and dist.get_world_size() > 1
        self.rank = dist.get_rank() if self.distributed else 0
        self.world_size = dist.get_world_size() if self.distributed else 1
        self.is_main = self.rank == 0

        self.amp = cfg.amp and self.device.type == "cuda"
        if cfg.amp and not self.amp:
            warnings.warn("trainer.amp is CUDA only; training in float32 on the CPU", stacklevel=3)
        self.amp_dtype = torch.bfloat16 if cfg.amp_dtype == "bfloat16" else torch.float16
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp and self.amp_dtype == torch.float16)

        self.model.to(self.device)
        self.loss_module: nn.Module = _LossModule(self.model)
        if self.distributed:
            self.loss_module = nn.parallel.DistributedDataParallel(
                self.loss_module,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=cfg.find_unused_parameters,
            )
        self._params = [p for p in self.model.parameters() if p.requires_grad]  # built once, not per step
        self.optimizer = build_optimizer(self._params, cfg)
        # Every rank draws different dropout / flow samples, from one base seed (model init used the base
        # seed itself, identical on all ranks, before the trainer was built).
        _seed_process(sample_seed(cfg.seed, "rank", self.rank))
        self.loss_generator = torch.Generator(device=self.device)
        self.loss_generator.manual_seed(sample_seed(cfg.seed, "loss", self.rank))

        self._log_file = None
        self._tb = None
        error: BaseException | None = None
        if self.is_main and self.run_dir is not None:
            try:
                self.run_dir.prepare(config=self.run_config, mix=self.mix, argv=self.argv, resume=resume)
            except (OSError, ValueError) as err:
                error = err
        if self.distributed:  # the other ranks must stop too, not wait for rank 0 in the first collective
            flag = [repr(error) if error is not None else None]
            dist.broadcast_object_list(flag, src=0)
            if flag[0] is not None and error is None:
                raise RuntimeError(f"rank 0 could not prepare the run folder: {flag[0]}")
        if error is not None:
            raise error
        self._built = True

    def _open_writers(self) -> None:
        if not (self.is_main and self.run_dir is not None):
            return
        self.run_dir.truncate_log(self.global_step)
        self._log_file = open(self.run_dir.log, "a", buffering=1)  # closed in fit()
        if self.config.tensorboard:
            try:  # tensorboardX, not tensorboard: that one pins a protobuf that mediapipe rejects
                from tensorboardX import SummaryWriter
            except ImportError as err:
                raise ImportError(
                    "trainer.tensorboard=true needs tensorboardX: pip install tensorboardX "
                    "(or set trainer.tensorboard=false)"
                ) from err
            self._tb = SummaryWriter(str(self.run_dir.tb), purge_step=self.global_step or None)

    def _close_writers(self) -> None:
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    # --- stage 2: resume ---------------------------------------------------------------------------------

    def _checkpoint_state(self) -> dict[str, Any]:
        rng = _rng_state(self.loss_generator)
        if self.distributed:
            gathered: list[Any] = [None] * self.world_size
            dist.all_gather_object(gathered, rng)
            rngs = gathered
        else:
            rngs = [rng]
        return {
            "format_version": CHECKPOINT_FORMAT,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "global_step": self.global_step,
            "world_size": self.world_size,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else {},
            "base_lr": self.base_lr,
            "best": {"metric": self.config.best_metric, "value": self.best},
            "rng": rngs,  # one entry per rank
            "trainer_config": json.dumps(config_to_dict(self.config)),
            "run_config": json.dumps(self.run_config, default=str),
            "mix": json.dumps(self.mix, default=str),
        }

    def _write_checkpoint(self, *, best: bool = False) -> None:
        """Save last.pt (and best.pt); every rank calls this (the RNG states are gathered), rank 0 writes."""
        if self.run_dir is None:
            return
        state = self._checkpoint_state()
        if self.is_main:
            save_checkpoint(self.run_dir.best_checkpoint if best else self.run_dir.last_checkpoint, state)

    def _resume(self) -> None:
        path = self.run_dir.last_checkpoint if self.run_dir is not None else None
        if path is None:
            raise ValueError("resume needs a run folder (run_dir)")
        state = load_checkpoint(path)  # on the CPU: RNG states must stay CPU tensors; the rest is copied
        try:
            self.model.load_state_dict(state["model"])
        except RuntimeError as err:
            raise ValueError(f"checkpoint {path}: the model does not fit it ({err})") from err
        self.optimizer.load_state_dict(state["optimizer"])  # restores lr and weight decay, not the config's
        if state["scaler"] and self.scaler.is_enabled():
            self.scaler.load_state_dict(state["scaler"])
        self.epoch, self.batch_in_epoch = int(state["epoch"]), int(state["batch_in_epoch"])
        self.global_step, self.base_lr = int(state["global_step"]), float(state["base_lr"])
        if self.base_lr != self.config.lr and self.is_main:
            warnings.warn(
                f"trainer.lr={self.config.lr:g} differs from the checkpoint's {self.base_lr:g}; the checkpoint's "
                "learning rate (and optimiser state) is kept, so the run continues exactly",
                stacklevel=3,
            )
        self.best = state["best"]["value"]
        record = self.run_dir.best_record
        if record.is_file():  # validation after the last checkpoint may have found a better value
            self.best = read_json(record).get("value", self.best)
        if len(state["rng"]) == self.world_size:
            _set_rng_state(state["rng"][self.rank], self.loss_generator)
        else:
            warnings.warn(
                f"checkpoint {path} was written by {len(state['rng'])} processes, this run has "
                f"{self.world_size}: the RNGs are reseeded, so the run continues but not bit for bit",
                stacklevel=3,
            )
            _seed_process(sample_seed(self.config.seed, "rank", self.rank, self.global_step))
            self.loss_generator.manual_seed(
                sample_seed(self.config.seed, "loss", self.rank, self.global_step)
            )

    # --- stage 3: the loop -------------------------------------------------------------------------------

    def fit(self, *, resume: bool = False) -> FitResult:
        """Train until ``max_epochs`` (or ``max_steps``); with ``resume``, continue from RUN/checkpoints/last.pt."""
        if self._built:
            raise RuntimeError("a Trainer runs fit() once; build a new one to continue (fit(resume=True))")
        self._build(resume)
        try:
            if resume:
                self._resume()
            self._open_writers()
            self._log_start(resume)
            stopped_by = self._loop()
        finally:
            self._close_writers()
            if self._own_group:
                dist.destroy_process_group()
        return FitResult(
            global_step=self.global_step,
            epoch=self.epoch,
            last_losses=dict(self.last_losses),
            last_validation=dict(self.last_validation),
            best=self.best,
            stopped_by=stopped_by,
        )

    def _loop(self) -> Literal["max_epochs", "max_steps"]:
        cfg = self.config
        self._sync_after_step = self.global_step == 0 and self.distributed
        self._train_seconds, self._steps_timed = 0.0, 0
        while self.epoch < cfg.max_epochs:
            if cfg.max_steps is not None and self.global_step >= cfg.max_steps:
                return "max_steps"
            for group in self.optimizer.param_groups:
                group["lr"] = cfg.lr_at(self.epoch, self.base_lr)
            self.model.train()
            finished = self._train_epoch()
            if not finished:  # max_steps reached mid-epoch
                self._write_checkpoint()
                return "max_steps"
            self.epoch, self.batch_in_epoch = self.epoch + 1, 0
            last_epoch = self.epoch == cfg.max_epochs or self.global_step == cfg.max_steps
            if self.epoch % cfg.checkpoint_every == 0 or last_epoch:
                self._write_checkpoint()
            if self.val_set is not None and cfg.val_every and (self.epoch % cfg.val_every == 0 or last_epoch):
                self._validate_and_keep_best()
        return "max_epochs"

    def _train_loader(self) -> DataLoader:
        cfg = self.config
        if hasattr(self.train_set, "set_epoch"):  # per-sample augmentation seeds from (seed, epoch, index)
            self.train_set.set_epoch(self.epoch)
        sampler = EpochBatchSampler(
            len(self.train_set),
            cfg.batch_size,
            seed=cfg.seed,
            epoch=self.epoch,
            rank=self.rank,
            world_size=self.world_size,
            drop_last=cfg.drop_last,
            skip=self.batch_in_epoch,
        )
        self._batches_per_epoch = sampler.batches_per_epoch()
        if self._batches_per_epoch == 0:
            raise ValueError(
                f"the training set has {len(self.train_set)} samples: not one batch of {cfg.batch_size} "
                f"per process ({self.world_size} processes, drop_last={cfg.drop_last})"
            )
        # Worker seeds come from this generator, not from the global RNG (which the checkpoint restores).
        g = torch.Generator().manual_seed(
            sample_seed(cfg.seed, "workers", self.epoch, self.rank, self.batch_in_epoch)
        )
        return DataLoader(
            self.train_set,
            batch_sampler=sampler,
            num_workers=self.num_workers,
            worker_init_fn=self.worker_init_fn,
            collate_fn=self.collate_fn,
            pin_memory=self.device.type == "cuda",
            generator=g,
            persistent_workers=False,
        )

    def _train_epoch(self) -> bool:
        """Run the rest of ``self.epoch``; False if ``max_steps`` stopped it early."""
        cfg = self.config
        loader = self._train_loader()
        bar = self._progress_bar(len(loader))
        try:
            self._tick = time.perf_counter()
            for batch in loader:
                self._train_step(batch, bar)
                if cfg.checkpoint_every_steps and self.global_step % cfg.checkpoint_every_steps == 0:
                    self._write_checkpoint()
                if cfg.max_steps is not None and self.global_step >= cfg.max_steps:
                    return self.batch_in_epoch >= self._batches_per_epoch
        finally:
            if bar is not None:
                bar.close()
        return True

    def _train_step(self, batch: Any, bar) -> None:
        """One step and its bookkeeping (counters, images/s and ETA, the log line): what a loop iteration costs
        once the batch is loaded (``bench.train`` times this)."""
        losses = self._step(batch)
        self.global_step += 1
        self.batch_in_epoch += 1
        now = time.perf_counter()
        self._train_seconds += now - self._tick  # since the last step: includes waiting for the loader
        self._tick = now
        self._after_step(losses, _batch_size(batch), bar)

    def _step(self, batch: Any) -> dict[str, float]:
        """One optimisation step; returns the terms (averaged over ranks). Raises on a non-finite loss."""
        cfg = self.config
        batch = _to_device(batch, self.device)
        autocast = (
            torch.autocast(device_type="cuda", dtype=self.amp_dtype) if self.amp else contextlib.nullcontext()
        )
        with autocast:
            losses = self.loss_module(batch, self.epoch, self.loss_generator)
        if "total" not in losses:
            raise KeyError(f"training_losses returned no 'total' term (got {sorted(losses)})")
        values = self._reduce_terms(losses)
        self._check_finite(values)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(losses["total"]).backward()
        self.scaler.unscale_(self.optimizer)
        grad_norm = float(_clip_gradients(self._params, cfg.grad_clip))
        if not math.isfinite(grad_norm) and not self.scaler.is_enabled():
            raise FloatingPointError(
                f"non-finite gradient at step {self.global_step + 1} (epoch {self.epoch}, batch "
                f"{self.batch_in_epoch}): first in {self._first_bad_grad()}; {self._checkpoint_note()}"
            )
        self.scaler.step(self.optimizer)
        self.scaler.update()
        if self._sync_after_step:
            self._broadcast_from_rank0()
            self._sync_after_step = False
        values["grad_norm"] = grad_norm
        return values

    def _reduce_terms(self, losses: Mapping[str, Tensor]) -> dict[str, float]:
        """Detach every scalar term to a float, averaged over ranks (one collective for all terms)."""
        names = [k for k, v in losses.items() if isinstance(v, Tensor) and v.numel() == 1]
        vec = torch.stack([losses[k].detach().float().reshape(()) for k in names])
        if self.distributed:
            dist.all_reduce(vec)
            vec /= self.world_size
        return dict(zip(names, vec.tolist()))

    def _check_finite(self, values: Mapping[str, float]) -> None:
        bad = [k for k, v in values.items() if not math.isfinite(v)]
        if not bad:
            return
        named = [k for k in bad if k != "total"] or bad  # the term that broke, not only the sum
        terms = ", ".join(f"{k}={v:.6g}" for k, v in values.items())
        raise FloatingPointError(
            f"non-finite loss at step {self.global_step + 1} (epoch {self.epoch}, batch {self.batch_in_epoch}): "
            f"term {named[0]!r} = {values[named[0]]}"
            + (f" (also non-finite: {named[1:]})" if len(named) > 1 else "")
            + f"; all terms: {terms}; {self._checkpoint_note()}"
        )

    def _checkpoint_note(self) -> str:
        if self.run_dir is not None and self.run_dir.last_checkpoint.is_file():
            return f"the last good checkpoint is kept: {self.run_dir.last_checkpoint}"
        return "no checkpoint was written before this step"

    def _first_bad_grad(self) -> str:
        for name, p in self.model.named_parameters():
            if p.grad is not None and not torch.isfinite(p.grad).all():
                return name
        return "(no parameter: the norm itself overflowed)"

    def _broadcast_from_rank0(self) -> None:
        # Data-dependent initialisations (ActNorm) ran on each rank's own first batch; make rank 0's the
        # replicas' common start. Gradients were averaged, so the optimiser states already agree.
        with torch.no_grad():
            for t in [*self.model.parameters(), *self.model.buffers()]:
                dist.broadcast(t.data, src=0)

    # --- logging -------------------------------------------------------------------------------------------

    def _log_start(self, resume: bool) -> None:
        """Echo the run (device, processes, mix) in the log and on the console."""
        if not self.is_main:
            return
        record = {
            "kind": "resume" if resume else "start",
            "step": self.global_step,
            "epoch": self.epoch,
            "batch": self.batch_in_epoch,
            "device": str(self.device),
            "world_size": self.world_size,
            "amp": self.amp,
            "mix": self.mix,
            "time": time.time(),
        }
        self._write_record(record, prefix="run")
        mix = ""
        if self.mix:
            train = self.mix.get("train", self.mix)
            counts = train.get("counts") if isinstance(train, Mapping) else None
            mix = f"; data {train.get('rule', '?')} {counts}" if counts else ""
        where = f" into {self.run_dir.root}" if self.run_dir is not None else ""
        print(
            f"{'resuming' if resume else 'training'}{where} at epoch {self.epoch}, step {self.global_step} "
            f"on {self.device} × {self.world_size}{mix}",
            flush=True,
        )

    def _progress_bar(self, total: int):
        if not (self.config.progress and self.is_main):
            return None

        return tqdm(
            total=self._batches_per_epoch,
            initial=self._batches_per_epoch - total,
            desc=f"epoch {self.epoch + 1}/{self.config.max_epochs}",
            unit="step",
            dynamic_ncols=True,
            leave=False,
        )

    def _after_step(self, values: dict[str, float], batch_size: int, bar) -> None:
        cfg = self.config
        self.last_losses = values
        self._steps_timed += 1
        step_s = self._train_seconds / self._steps_timed
        images_per_s = batch_size * self.world_size / step_s
        total_steps = cfg.max_epochs * self._batches_per_epoch
        if cfg.max_steps is not None:
            total_steps = min(total_steps, cfg.max_steps)
        eta = (total_steps - self.global_step) * step_s
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{values['total']:.4g}", img_s=f"{images_per_s:.1f}", eta=_format_eta(eta))
        if self.global_step % cfg.log_every:
            return
        record = {
            "kind": "train",
            "step": self.global_step,
            "epoch": self.epoch,
            "batch": self.batch_in_epoch,
            "lr": self.optimizer.param_groups[0]["lr"],
            "losses": {k: v for k, v in values.items() if k != "grad_norm"},
            "grad_norm": values["grad_norm"],
            "images_per_s": images_per_s,
            "eta_s": eta,
            "time": time.time(),
        }
        self._write_record(record, prefix="train")

    def _write_record(self, record: dict[str, Any], *, prefix: str) -> None:
        if self._log_file is not None:
            self._log_file.write(json.dumps(record, allow_nan=True) + "\n")
        if self._tb is not None:
            scalars = {**record.get("losses", {}), **record.get("metrics", {})}
            for key in ("lr", "grad_norm", "images_per_s"):
                if key in record:
                    scalars[key] = record[key]
            for k, v in scalars.items():
                self._tb.add_scalar(f"{prefix}/{k}", v, self.global_step)

    # --- validation and best ------------------------------------------------------------------------------

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Mean loss terms over ≤ val_batches batches and model.validation_metrics over ≤ val_metric_samples.

        Deterministic: a fixed order and a loss generator seeded from (seed, epoch); all ranks take part
        (each its slice, sums reduced at the end); the model's train/eval mode is restored.
        """
        cfg = self.config
        was_training = self.model.training
        self.model.eval()
        sampler = EpochBatchSampler(
            len(self.val_set),
            cfg.batch_size,
            seed=cfg.seed,
            epoch=0,
            rank=self.rank,
            world_size=self.world_size,
            shuffle=False,
            drop_last=False,
        )
        loader = DataLoader(
            self.val_set,
            batch_sampler=sampler,
            num_workers=self.num_workers,
            worker_init_fn=self.worker_init_fn,
            collate_fn=self.collate_fn,
            generator=torch.Generator().manual_seed(sample_seed(cfg.seed, "val-workers", self.epoch)),
        )
        gen = torch.Generator(device=self.device).manual_seed(
            sample_seed(cfg.seed, "val", self.epoch, self.rank)
        )
        metric_fn = getattr(self.model, "validation_metrics", None)
        if self.metrics_fn is not None:
            metric_fn = functools.partial(self.metrics_fn, self.model)
        sums: dict[str, float] = {}
        counts: dict[str, float] = {}
        max_batches = math.ceil(cfg.val_batches / self.world_size)
        metric_budget = math.ceil(cfg.val_metric_samples / self.world_size)
        # The loss weights of the epoch just trained: at an epoch boundary self.epoch already counts it, and
        # an epoch-dependent weight (loss_trans after trans_begin_epoch) must switch on in step with training.
        loss_epoch = self.epoch - 1 if self.epoch > 0 and self.batch_in_epoch == 0 else self.epoch
        for i, batch in enumerate(loader):
            if i >= max_batches:
                break
            batch = _to_device(batch, self.device)
            n = _batch_size(batch)
            losses = self.model.training_losses(batch, epoch=loss_epoch, generator=gen)
            for k, v in losses.items():
                if isinstance(v, Tensor) and v.numel() == 1:
                    sums[k] = sums.get(k, 0.0) + float(v) * n
                    counts[k] = counts.get(k, 0.0) + n
            if callable(metric_fn) and metric_budget > 0:
                for k, v in metric_fn(batch).items():
                    v = v.detach().float().reshape(-1)
                    if v.numel() == 1:  # a batch mean
                        sums[f"metric/{k}"] = sums.get(f"metric/{k}", 0.0) + float(v) * n
                        counts[f"metric/{k}"] = counts.get(f"metric/{k}", 0.0) + n
                    else:
                        take = v[:metric_budget]
                        sums[f"metric/{k}"] = sums.get(f"metric/{k}", 0.0) + float(take.sum())
                        counts[f"metric/{k}"] = counts.get(f"metric/{k}", 0.0) + take.numel()
                metric_budget -= n
        names = sorted(sums)
        if self.distributed:  # every rank must hold the same keys: the model is the same on all
            vec = torch.tensor([[sums[k], counts[k]] for k in names], dtype=torch.float64, device=self.device)
            dist.all_reduce(vec)
            sums = {k: float(vec[j, 0]) for j, k in enumerate(names)}
            counts = {k: float(vec[j, 1]) for j, k in enumerate(names)}
        self.model.train(was_training)
        # loss terms as val/<term> (val/total, …), metrics as val/metric/<name>
        return {f"val/{k}": sums[k] / counts[k] for k in names if counts[k]}

    def _validate_and_keep_best(self) -> None:
        cfg = self.config
        record = self.validate()
        self.last_validation = record
        self._write_record(
            {
                "kind": "val",
                "step": self.global_step,
                "epoch": self.epoch,
                "metrics": record,
                "time": time.time(),
            },
            prefix="val",
        )
        if cfg.best_metric not in record:
            raise KeyError(
                f"trainer.best_metric={cfg.best_metric!r} is not in the validation record; it has {sorted(record)}"
            )
        value = record[cfg.best_metric]
        better = self.best is None or (value < self.best if cfg.best_mode == "min" else value > self.best)
        if better and math.isfinite(value):
            self.best = value
            self._write_checkpoint(best=True)
            if self.is_main and self.run_dir is not None:
                atomic_write_json(
                    self.run_dir.best_record,
                    {
                        "metric": cfg.best_metric,
                        "value": value,
                        "epoch": self.epoch,
                        "step": self.global_step,
                    },
                )


def trainer_config_from_checkpoint(state: Mapping[str, Any]) -> TrainerConfig:
    """The :class:`TrainerConfig` a checkpoint was written with."""
    return config_from_dict(TrainerConfig, json.loads(state["trainer_config"]), source="checkpoint")
