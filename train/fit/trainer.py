"""The training loop (docs/method.md §6.3): AdamW, gradient clipping, one learning-rate drop, exact resume, DDP.

The trainer drives any ``nn.Module`` with ``training_losses(batch, *, epoch, generator) -> dict[str, Tensor]``
(weighted scalar terms by name plus ``"total"``; ``"raw/…"`` entries are logged, not summed). An optional
``validation_metrics(batch) -> dict[str, Tensor]`` (per-sample ``(B,)`` or scalar values, e.g. Chamfer
without post-optimisation) is averaged over ``val_metric_samples`` validation samples.

:meth:`Trainer.fit` reads as its stages: build (device, process group, optimiser, the run folder's check) →
resume → the run folder's files (only now: a refused resume leaves the folder untouched) → loop over epochs
(set the lr → steps: forward, non-finite check, backward, clip, update → after-step hooks: log, mid-epoch
checkpoint) → at each epoch's end: checkpoint → validate → best. Checkpoints are written
before validation, so a failing validation leaves them. Its collaborators, one idea each:
:mod:`train.fit.distributed` (processes, DDP, collectives), :mod:`train.fit.checkpoints` (what a
checkpoint holds, RNG states, resume), :mod:`train.fit.logs` (log.jsonl, TensorBoard, progress bar) and
:mod:`train.fit.validation` (the validation pass, the best rule, the Chamfer metric).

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
import math
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm.auto import tqdm

from hoi.config import config_to_dict
from hoi.instance import sample_seed
from train.fit.batches import count_samples, to_device
from train.fit.checkpoints import Position, RunRecord, TrainingObjects, resume, seed_process, write_checkpoint
from train.fit.distributed import (
    Processes,
    broadcast_from_rank0,
    end_processes,
    loss_module,
    mean_over_ranks,
    raise_with_rank0,
    start_processes,
)
from train.fit.logs import (
    RunLog,
    StepTimer,
    progress_bar,
    show_step,
    start_line,
    start_record,
    train_record,
    val_record,
)
from train.fit.run_dir import RunDir
from train.fit.validation import improves, metric_function, validate, write_best_record

__all__ = [
    "EpochBatchSampler",
    "FitResult",
    "Trainer",
    "TrainerConfig",
    "build_optimizer",
]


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
    # the same drop from this (0-based) global step on, mid-epoch too; for runs sized in steps (max_steps)
    drop_lr_at_step: int | None = None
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
        for key in ("drop_lr_at", "drop_lr_at_step"):
            if getattr(self, key) is not None and getattr(self, key) < 0:
                raise ValueError(f"{key} must be ≥ 0 or null, got {getattr(self, key)}")
        if not 0.0 < self.lr_drop_factor <= 1.0:
            raise ValueError(f"lr_drop_factor must be in (0, 1], got {self.lr_drop_factor}")

    def lr_at(self, epoch: int, base_lr: float | None = None, step: int = 0) -> float:
        """The learning rate of a (0-based) epoch and global step: base, then × lr_drop_factor once either
        ``drop_lr_at`` (epochs) or ``drop_lr_at_step`` (steps) is reached."""
        base = self.lr if base_lr is None else base_lr
        dropped = (self.drop_lr_at is not None and epoch >= self.drop_lr_at) or (
            self.drop_lr_at_step is not None and step >= self.drop_lr_at_step
        )
        return base * (self.lr_drop_factor if dropped else 1.0)

    def total_steps(self, batches_per_epoch: int) -> int:
        """The run's steps in all: ``max_epochs`` epochs, or ``max_steps`` if sooner."""
        total = self.max_epochs * batches_per_epoch
        return total if self.max_steps is None else min(total, self.max_steps)


@dataclass(frozen=True)
class FitResult:
    """Where a :meth:`Trainer.fit` call stopped."""

    global_step: int
    epoch: int  # epochs completed
    last_losses: dict[str, float]  # the last step's terms (averaged over ranks)
    last_validation: dict[str, float]  # the last validation record ({} if none ran)
    best: float | None  # best value of best_metric so far
    stopped_by: Literal["max_epochs", "max_steps"]


# --- data order and loaders -------------------------------------------------------------------------------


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


@dataclass(frozen=True)
class _Loaders:
    """A run's DataLoaders: the data module's choices (workers, their init, collate) and orders from the seed."""

    train_set: Dataset
    val_set: Dataset | None
    collate_fn: Callable | None
    num_workers: int
    worker_init_fn: Callable[[int], None] | None
    config: TrainerConfig  # batch_size (per rank), drop_last, seed
    procs: Processes

    def train(self, epoch: int, skip: int) -> tuple[DataLoader, int]:
        """(the rest of ``epoch`` for this rank, after its first ``skip`` batches; its batches in all)."""
        cfg = self.config
        if hasattr(self.train_set, "set_epoch"):  # per-sample augmentation seeds from (seed, epoch, index)
            self.train_set.set_epoch(epoch)
        rank, world_size = self.procs.rank, self.procs.world_size
        sampler = EpochBatchSampler(
            len(self.train_set),
            cfg.batch_size,
            seed=cfg.seed,
            epoch=epoch,
            rank=rank,
            world_size=world_size,
            drop_last=cfg.drop_last,
            skip=skip,
        )
        batches = sampler.batches_per_epoch()
        if batches == 0:
            raise ValueError(
                f"the training set has {len(self.train_set)} samples: not one batch of {cfg.batch_size} "
                f"per process ({world_size} processes, drop_last={cfg.drop_last})"
            )
        # Worker seeds come from this generator, not from the global RNG (which the checkpoint restores).
        g = torch.Generator().manual_seed(sample_seed(cfg.seed, "workers", epoch, rank, skip))
        return self._loader(self.train_set, sampler, g, pin_memory=self.procs.device.type == "cuda"), batches

    def val(self, epoch: int) -> DataLoader:
        """The validation set in a fixed order (every sample, none dropped), this rank's slice."""
        cfg = self.config
        sampler = EpochBatchSampler(
            len(self.val_set),
            cfg.batch_size,
            seed=cfg.seed,
            epoch=0,
            rank=self.procs.rank,
            world_size=self.procs.world_size,
            shuffle=False,
            drop_last=False,
        )
        g = torch.Generator().manual_seed(sample_seed(cfg.seed, "val-workers", epoch))
        return self._loader(self.val_set, sampler, g)

    def _loader(
        self, dataset: Dataset, sampler: EpochBatchSampler, g: torch.Generator, *, pin_memory: bool = False
    ) -> DataLoader:
        return DataLoader(
            dataset,
            batch_sampler=sampler,
            num_workers=self.num_workers,
            worker_init_fn=self.worker_init_fn,
            collate_fn=self.collate_fn,
            pin_memory=pin_memory,
            generator=g,
            persistent_workers=False,
        )


# --- optimisation -----------------------------------------------------------------------------------------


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


# --- build ------------------------------------------------------------------------------------------------


def _mixed_precision(
    cfg: TrainerConfig, device: torch.device
) -> tuple[bool, torch.dtype, torch.amp.GradScaler]:
    """(autocast on?, its dtype, the grad scaler): CUDA only; the scaler is on only for float16."""
    amp = cfg.amp and device.type == "cuda"
    if cfg.amp and not amp:  # stacklevel: the caller of Trainer.fit (_mixed_precision ← _build ← fit)
        warnings.warn("trainer.amp is CUDA only; training in float32 on the CPU", stacklevel=4)
    amp_dtype = torch.bfloat16 if cfg.amp_dtype == "bfloat16" else torch.float16
    return amp, amp_dtype, torch.amp.GradScaler("cuda", enabled=amp and amp_dtype == torch.float16)


def _check_run_dir(run_dir: RunDir | None, procs: Processes, *, resume: bool) -> None:
    """Rank 0 checks that the run folder allows this start (:meth:`RunDir.check`), writing nothing;
    if it does not, every rank raises."""
    error: BaseException | None = None
    if procs.is_main and run_dir is not None:
        try:
            run_dir.check(resume=resume)
        except OSError as err:
            error = err
    raise_with_rank0(error, procs, doing="start in the run folder")


def _prepare_run_dir(
    run_dir: RunDir | None,
    procs: Processes,
    *,
    config: Mapping[str, Any],
    mix: Mapping[str, Any] | None,
    argv: list[str] | None,
    resume: bool,
) -> None:
    """Rank 0 prepares the run folder (:meth:`RunDir.prepare`); if that fails, every rank raises."""
    error: BaseException | None = None
    if procs.is_main and run_dir is not None:
        try:
            run_dir.prepare(config=config, mix=mix, argv=argv, resume=resume)
        except (OSError, ValueError) as err:
            error = err
    raise_with_rank0(error, procs, doing="prepare the run folder")


# --- non-finite steps -------------------------------------------------------------------------------------


def _non_finite_terms(values: Mapping[str, float]) -> str | None:
    """``None`` if every term is finite; else the term that broke (not only the sum) and all the terms."""
    bad = [k for k, v in values.items() if not math.isfinite(v)]
    if not bad:
        return None
    named = [k for k in bad if k != "total"] or bad
    terms = ", ".join(f"{k}={v:.6g}" for k, v in values.items())
    return (
        f"term {named[0]!r} = {values[named[0]]}"
        + (f" (also non-finite: {named[1:]})" if len(named) > 1 else "")
        + f"; all terms: {terms}"
    )


def _first_non_finite_grad(model: nn.Module) -> str:
    for name, p in model.named_parameters():
        if p.grad is not None and not torch.isfinite(p.grad).all():
            return name
    return "(no parameter: the norm itself overflowed)"


def _checkpoint_note(run_dir: RunDir | None) -> str:
    """What a failing step says about the checkpoint it leaves."""
    if run_dir is not None and run_dir.last_checkpoint.is_file():
        return f"the last good checkpoint is kept: {run_dir.last_checkpoint}"
    return "no checkpoint was written before this step"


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
        self.run_log = RunLog()  # rank 0 opens it (_open_writers)
        self._timer = StepTimer()  # for images/s and the ETA; reset by the loop
        self._batches_per_epoch = 0  # set by each epoch's loader

    # --- stage 1: build -----------------------------------------------------------------------------------

    def _build(self, resume: bool) -> None:
        """Processes and device, mixed precision, the (DDP-wrapped) losses, AdamW, the RNGs, and the check
        that the run folder allows this start (it is written after a resume has loaded, in :meth:`fit`)."""
        cfg = self.config
        self.procs: Processes = start_processes(cfg.device)
        device = self.procs.device
        self.amp, self.amp_dtype, self.scaler = _mixed_precision(cfg, device)
        self.model.to(device)
        self.loss_module = loss_module(
            self.model, self.procs, find_unused_parameters=cfg.find_unused_parameters
        )
        self._params = [p for p in self.model.parameters() if p.requires_grad]  # built once, not per step
        self.optimizer = build_optimizer(self._params, cfg)
        # Every rank draws different dropout / flow samples, from one base seed (model init used the base
        # seed itself, identical on all ranks, before the trainer was built).
        seed_process(sample_seed(cfg.seed, "rank", self.procs.rank))
        self.loss_generator = torch.Generator(device=device)
        self.loss_generator.manual_seed(sample_seed(cfg.seed, "loss", self.procs.rank))
        self._loaders = _Loaders(
            self.train_set,
            self.val_set,
            collate_fn=self.collate_fn,
            num_workers=self.num_workers,
            worker_init_fn=self.worker_init_fn,
            config=cfg,
            procs=self.procs,
        )
        _check_run_dir(self.run_dir, self.procs, resume=resume)
        self._built = True

    def _start_writing(self, resume: bool) -> None:
        """The run folder's files, then the log. Only once the checkpoint has loaded: a refused resume
        leaves the folder as it was (config.yaml included, which the evaluator falls back to)."""
        _prepare_run_dir(
            self.run_dir, self.procs, config=self.run_config, mix=self.mix, argv=self.argv, resume=resume
        )
        self._open_writers()

    def _open_writers(self) -> None:
        if self.procs.is_main and self.run_dir is not None:
            self.run_log.open(self.run_dir, self.global_step, tensorboard=self.config.tensorboard)

    def _close_writers(self) -> None:
        self.run_log.close()

    # --- stage 2: resume ----------------------------------------------------------------------------------

    def _resume(self) -> None:
        if self.run_dir is None:
            raise ValueError("resume needs a run folder (run_dir)")
        at = resume(self.run_dir, self._objects(), self.procs, lr=self.config.lr, seed=self.config.seed)
        self.epoch, self.batch_in_epoch, self.global_step = at.epoch, at.batch_in_epoch, at.global_step
        self.base_lr, self.best = at.base_lr, at.best

    def _position(self) -> Position:
        return Position(self.epoch, self.batch_in_epoch, self.global_step, self.base_lr, self.best)

    def _objects(self) -> TrainingObjects:
        return TrainingObjects(self.model, self.optimizer, self.scaler, self.loss_generator)

    # --- stage 3: the loop --------------------------------------------------------------------------------

    def fit(self, *, resume: bool = False) -> FitResult:
        """Train until ``max_epochs`` (or ``max_steps``); with ``resume``, continue from RUN/checkpoints/last.pt."""
        if self._built:
            raise RuntimeError("a Trainer runs fit() once; build a new one to continue (fit(resume=True))")
        self._build(resume)
        try:
            if resume:
                self._resume()
            self._start_writing(resume)
            if self.procs.is_main:
                self._log_start(resume)
            stopped_by = self._loop()
        finally:
            self._close_writers()
            end_processes(self.procs)
        return FitResult(
            global_step=self.global_step,
            epoch=self.epoch,
            last_losses=dict(self.last_losses),
            last_validation=dict(self.last_validation),
            best=self.best,
            stopped_by=stopped_by,
        )

    def _log_start(self, resume: bool) -> None:
        """Echo the run (device, processes, mix) in the log and on the console."""
        at, run_root = self._position(), self.run_dir.root if self.run_dir is not None else None
        self._log(start_record(at, self.procs, resume=resume, amp=self.amp, mix=self.mix), prefix="run")
        print(start_line(at, self.procs, resume=resume, mix=self.mix, run_root=run_root), flush=True)

    def _loop(self) -> Literal["max_epochs", "max_steps"]:
        cfg = self.config
        self._sync_after_step = self.global_step == 0 and self.procs.distributed
        self._timer = StepTimer()
        while self.epoch < cfg.max_epochs:
            if cfg.max_steps is not None and self.global_step >= cfg.max_steps:
                return "max_steps"
            self._set_lr()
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
        loader, self._batches_per_epoch = self._loaders.train(self.epoch, skip=self.batch_in_epoch)
        return loader

    def _train_epoch(self) -> bool:
        """Run the rest of ``self.epoch``; False if ``max_steps`` stopped it early."""
        cfg = self.config
        loader = self._train_loader()
        show = cfg.progress and self.procs.is_main
        bar = progress_bar(self._batches_per_epoch, len(loader), self.epoch, cfg.max_epochs) if show else None
        try:
            self._timer.restart()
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

    def _set_lr(self) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = self.config.lr_at(self.epoch, self.base_lr, self.global_step)

    def _train_step(self, batch: Any, bar: tqdm | None) -> None:
        """One step and its bookkeeping (counters, images/s and ETA, the log line):
        what a loop iteration costs once the batch is loaded (``bench.train`` times this)."""
        if self.config.drop_lr_at_step is not None:
            self._set_lr()
        losses = self._step(batch)
        self.global_step += 1
        self.batch_in_epoch += 1
        self._timer.lap()  # since the last step: includes waiting for the loader
        self._after_step(losses, count_samples(batch), bar)

    def _step(self, batch: Any) -> dict[str, float]:
        """One optimisation step; returns the terms (averaged over ranks). Raises on a non-finite loss."""
        batch = to_device(batch, self.procs.device)
        autocast = (
            torch.autocast(device_type="cuda", dtype=self.amp_dtype) if self.amp else contextlib.nullcontext()
        )
        with autocast:
            losses = self.loss_module(batch, self.epoch, self.loss_generator)
        if "total" not in losses:
            raise KeyError(f"training_losses returned no 'total' term (got {sorted(losses)})")
        values = mean_over_ranks(losses, self.procs)
        bad = _non_finite_terms(values)
        if bad is not None:
            raise self._non_finite("loss", bad)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(losses["total"]).backward()
        self.scaler.unscale_(self.optimizer)
        grad_norm = float(_clip_gradients(self._params, self.config.grad_clip))
        if not math.isfinite(grad_norm) and not self.scaler.is_enabled():  # float16's scaler skips the step
            raise self._non_finite("gradient", f"first in {_first_non_finite_grad(self.model)}")
        self.scaler.step(self.optimizer)
        self.scaler.update()
        if self._sync_after_step:
            # Data-dependent initialisations (ActNorm) ran on each rank's own first batch; make rank 0's the
            # replicas' common start. Gradients were averaged, so the optimiser states already agree.
            broadcast_from_rank0(self.model)
            self._sync_after_step = False
        values["grad_norm"] = grad_norm
        return values

    def _non_finite(self, what: str, detail: str) -> FloatingPointError:
        """The error of a step that broke: which step, what broke, and the checkpoint it leaves."""
        where = f"step {self.global_step + 1} (epoch {self.epoch}, batch {self.batch_in_epoch})"
        return FloatingPointError(f"non-finite {what} at {where}: {detail}; {_checkpoint_note(self.run_dir)}")

    # --- stage 4: after-step hooks, checkpoints, validation -----------------------------------------------

    def _after_step(self, values: dict[str, float], n: int, bar: tqdm | None) -> None:
        """The progress bar's step (loss, images/s, ETA) and, every ``log_every`` steps, the log line."""
        cfg = self.config
        self.last_losses = values
        step_s = self._timer.step_s()
        images_per_s = n * self.procs.world_size / step_s
        eta = (cfg.total_steps(self._batches_per_epoch) - self.global_step) * step_s
        if bar is not None:
            show_step(bar, loss=values["total"], images_per_s=images_per_s, eta_s=eta)
        if self.global_step % cfg.log_every == 0:
            lr = self.optimizer.param_groups[0]["lr"]
            record = train_record(
                self._position(), lr=lr, values=values, images_per_s=images_per_s, eta_s=eta
            )
            self._log(record, "train")

    def _log(self, record: dict[str, Any], prefix: str) -> None:
        self.run_log.write(record, prefix=prefix, step=self.global_step)

    def _write_checkpoint(self, *, best: bool = False) -> None:
        """Save last.pt (or best.pt); every rank calls this (the RNG states are gathered), rank 0 writes."""
        if self.run_dir is None:
            return
        record = RunRecord(config_to_dict(self.config), self.run_config, self.mix, self.config.best_metric)
        path = self.run_dir.best_checkpoint if best else self.run_dir.last_checkpoint
        write_checkpoint(path, self._position(), self._objects(), record, self.procs)

    def validate(self) -> dict[str, float]:
        """Mean loss terms over ≤ val_batches batches and validation metrics over ≤ val_metric_samples
        samples (:func:`train.fit.validation.validate`); every rank must call this."""
        cfg = self.config
        return validate(
            self.model,
            self._loaders.val(self.epoch),
            seed=cfg.seed,
            epoch=self.epoch,
            batch_in_epoch=self.batch_in_epoch,
            metric_fn=metric_function(self.model, self.metrics_fn),
            val_batches=cfg.val_batches,
            val_metric_samples=cfg.val_metric_samples,
            procs=self.procs,
        )

    def _validate_and_keep_best(self) -> None:
        cfg = self.config
        record = self.validate()
        self.last_validation = record
        self._log(val_record(step=self.global_step, epoch=self.epoch, metrics=record), "val")
        if improves(record, metric=cfg.best_metric, mode=cfg.best_mode, best=self.best):
            self.best = record[cfg.best_metric]
            self._write_checkpoint(best=True)
            if self.procs.is_main and self.run_dir is not None:
                write_best_record(self.run_dir.best_record, cfg.best_metric, self._position())
