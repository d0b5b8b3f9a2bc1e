"""The processes of a run: the device, the process group under torchrun, DDP, and the trainer's collectives.

Under ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1) each process joins a group (gloo on the CPU,
NCCL on GPUs) unless the caller already made one, and the model's losses run through DDP. On one process
every helper here is the identity, so the trainer calls them unconditionally.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

__all__ = [
    "Processes",
    "broadcast_from_rank0",
    "end_processes",
    "gather_from_ranks",
    "loss_module",
    "mean_over_ranks",
    "raise_with_rank0",
    "resolve_device",
    "start_processes",
    "sum_over_ranks",
]


@dataclass(frozen=True)
class Processes:
    """This process's place in the run."""

    device: torch.device
    rank: int
    world_size: int
    distributed: bool  # a group of more than one rank: the collectives run
    own_group: bool  # this process initialised the group, so it destroys it at the end

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes (log, checkpoints, run folder)."""
        return self.rank == 0


def resolve_device(kind: str, local_rank: int) -> torch.device:
    """``trainer.device`` (auto | cpu | cuda) → this process's device; CUDA makes it the current device."""
    if kind == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("trainer.device=cuda, but torch sees no CUDA device; use device=cpu or auto")
    if kind == "cuda" or (kind == "auto" and torch.cuda.is_available()):
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def start_processes(device_kind: str) -> Processes:
    """The device, and the process group torchrun's ``WORLD_SIZE`` / ``LOCAL_RANK`` ask for (joined here
    unless the caller already initialised one)."""
    own_group = int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized()
    device = resolve_device(device_kind, int(os.environ.get("LOCAL_RANK", "0")))
    if own_group:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    distributed = dist.is_initialized() and dist.get_world_size() > 1
    return Processes(
        device=device,
        rank=dist.get_rank() if distributed else 0,
        world_size=dist.get_world_size() if distributed else 1,
        distributed=distributed,
        own_group=own_group,
    )


def end_processes(procs: Processes) -> None:
    """Destroy the process group if :func:`start_processes` made it (a caller's group is the caller's)."""
    if procs.own_group:
        dist.destroy_process_group()


class _LossModule(nn.Module):
    """Routes ``training_losses`` through ``forward`` so that DDP's gradient hooks see the call."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: Any, epoch: int, generator: torch.Generator | None) -> dict[str, Tensor]:
        return self.model.training_losses(batch, epoch=epoch, generator=generator)


def loss_module(model: nn.Module, procs: Processes, *, find_unused_parameters: bool) -> nn.Module:
    """``module(batch, epoch, generator)`` = ``model.training_losses(…)``, in DDP when distributed."""
    module: nn.Module = _LossModule(model)
    if not procs.distributed:
        return module
    return nn.parallel.DistributedDataParallel(
        module,
        device_ids=[procs.device.index] if procs.device.type == "cuda" else None,
        find_unused_parameters=find_unused_parameters,
    )


def broadcast_from_rank0(module: nn.Module) -> None:
    """Overwrite every rank's parameters and buffers with rank 0's, in place."""
    with torch.no_grad():
        for t in [*module.parameters(), *module.buffers()]:
            dist.broadcast(t.data, src=0)


def mean_over_ranks(terms: Mapping[str, Tensor], procs: Processes) -> dict[str, float]:
    """Every scalar (one-element) term, detached to a float and averaged over ranks (one collective for all)."""
    names = [k for k, v in terms.items() if isinstance(v, Tensor) and v.numel() == 1]
    vec = torch.stack([terms[k].detach().float().reshape(()) for k in names])
    if procs.distributed:
        dist.all_reduce(vec)
        vec /= procs.world_size
    return dict(zip(names, vec.tolist()))


def sum_over_ranks(
    sums: dict[str, float], counts: dict[str, float], procs: Processes
) -> tuple[dict[str, float], dict[str, float]]:
    """(sums, counts) summed over ranks, in float64 (one collective); every rank must hold the same keys."""
    if not procs.distributed:
        return sums, counts
    names = sorted(sums)
    vec = torch.tensor([[sums[k], counts[k]] for k in names], dtype=torch.float64, device=procs.device)
    dist.all_reduce(vec)
    return (
        {k: float(vec[j, 0]) for j, k in enumerate(names)},
        {k: float(vec[j, 1]) for j, k in enumerate(names)},
    )


def gather_from_ranks(obj: Any, procs: Processes) -> list[Any]:
    """``[obj of rank 0, obj of rank 1, …]`` on every rank (picklable objects)."""
    if not procs.distributed:
        return [obj]
    gathered: list[Any] = [None] * procs.world_size
    dist.all_gather_object(gathered, obj)
    return gathered


def raise_with_rank0(error: BaseException | None, procs: Processes, *, doing: str) -> None:
    """Raise on every rank if rank 0 failed at ``doing`` (``error`` there; ``None`` on the other ranks):
    the others must stop too, not wait for rank 0 in the next collective."""
    if procs.distributed:
        flag = [repr(error) if error is not None else None]
        dist.broadcast_object_list(flag, src=0)
        if flag[0] is not None and error is None:
            raise RuntimeError(f"rank 0 could not {doing}: {flag[0]}")
    if error is not None:
        raise error
