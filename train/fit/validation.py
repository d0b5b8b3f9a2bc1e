"""The validation pass, the best-checkpoint rule, and the release's validation metric (Chamfer, docs/method.md §8).

A pass averages the model's loss terms over ≤ ``val_batches`` batches and its metrics (``metrics_fn`` or
``model.validation_metrics``) over ≤ ``val_metric_samples`` samples, both split over the ranks. It is
deterministic: the trainer feeds a fixed order and a loss generator seeded from (seed, epoch, rank); sums
are reduced across ranks once, at the end. Its record is keyed ``val/<term>`` (``val/total``, …) and
``val/metric/<name>``; best.pt and best.json keep the best value of ``best_metric``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from hoi.instance import sample_seed
from hoi.io.atomic import atomic_write_json
from hoi.metrics import hoi_chamfer
from hoi.object_pose import object_in_camera
from hoi.objects import make_default_object
from train.fit.batches import count_samples, to_device
from train.fit.checkpoints import Position
from train.fit.distributed import Processes, sum_over_ranks

__all__ = [
    "chamfer_metrics",
    "improves",
    "loss_epoch",
    "metric_function",
    "validate",
    "write_best_record",
]

MetricFn = Callable[[Any], Mapping[str, Tensor]]  # batch → {name: (B,) per-sample values or a scalar}


def loss_epoch(epoch: int, batch_in_epoch: int) -> int:
    """The epoch whose loss weights a validation uses: the one just trained.

    At an epoch boundary ``epoch`` already counts it, and an epoch-dependent weight (loss_trans after
    trans_begin_epoch) must switch on in step with training.
    """
    return epoch - 1 if epoch > 0 and batch_in_epoch == 0 else epoch


def metric_function(
    model: nn.Module, metrics_fn: Callable[[nn.Module, Any], Mapping[str, Tensor]] | None
) -> MetricFn | None:
    """``metrics_fn`` bound to ``model``, else ``model.validation_metrics`` (if any)."""
    if metrics_fn is not None:
        return functools.partial(metrics_fn, model)
    return getattr(model, "validation_metrics", None)


def _accumulate(sums: dict[str, float], counts: dict[str, float], key: str, total: float, n: float) -> None:
    sums[key] = sums.get(key, 0.0) + total
    counts[key] = counts.get(key, 0.0) + n


@torch.no_grad()
def validate(
    model: nn.Module,
    loader: Iterable[Any],
    *,
    seed: int,
    epoch: int,
    batch_in_epoch: int,
    metric_fn: MetricFn | None,
    val_batches: int,
    val_metric_samples: int,
    procs: Processes,
) -> dict[str, float]:
    """Mean loss terms over ≤ ``val_batches`` batches of ``loader`` (this rank's slice), ``metric_fn`` over
    ≤ ``val_metric_samples`` samples, both across all ranks (every rank must call this).

    ``epoch`` and ``batch_in_epoch`` are the trainer's position: they seed the loss generator (with
    ``seed`` and the rank) and pick the loss weights (:func:`loss_epoch`). The model runs in eval mode; its
    train/eval mode is restored afterwards.
    """
    was_training = model.training
    model.eval()
    generator = torch.Generator(device=procs.device).manual_seed(sample_seed(seed, "val", epoch, procs.rank))
    weights_epoch = loss_epoch(epoch, batch_in_epoch)
    sums: dict[str, float] = {}
    counts: dict[str, float] = {}
    max_batches = math.ceil(val_batches / procs.world_size)
    metric_budget = math.ceil(val_metric_samples / procs.world_size)
    for i, batch in enumerate(loader):
        if i >= max_batches:
            break
        batch = to_device(batch, procs.device)
        n = count_samples(batch)
        losses = model.training_losses(batch, epoch=weights_epoch, generator=generator)
        for k, v in losses.items():
            if isinstance(v, Tensor) and v.numel() == 1:
                _accumulate(sums, counts, k, float(v) * n, n)
        if callable(metric_fn) and metric_budget > 0:
            for k, v in metric_fn(batch).items():
                v = v.detach().float().reshape(-1)
                if v.numel() == 1:  # a batch mean
                    _accumulate(sums, counts, f"metric/{k}", float(v) * n, n)
                else:
                    take = v[:metric_budget]
                    _accumulate(sums, counts, f"metric/{k}", float(take.sum()), take.numel())
            metric_budget -= n
    names = sorted(sums)
    sums, counts = sum_over_ranks(sums, counts, procs)  # every rank holds the same keys: the same model
    model.train(was_training)
    return {f"val/{k}": sums[k] / counts[k] for k in names if counts[k]}


# --- best -------------------------------------------------------------------------------------------------


def improves(
    record: Mapping[str, float], *, metric: str, mode: Literal["min", "max"], best: float | None
) -> bool:
    """Whether ``record[metric]`` is finite and beats ``best`` (any finite value beats ``None``)."""
    if metric not in record:
        raise KeyError(
            f"trainer.best_metric={metric!r} is not in the validation record; it has {sorted(record)}"
        )
    value = record[metric]
    better = best is None or (value < best if mode == "min" else value > best)
    return better and math.isfinite(value)


def write_best_record(path: Path, metric: str, position: Position) -> None:
    """best.json: the value best.pt holds (``position.best``), and when it was reached."""
    record = {"metric": metric, "value": position.best, "epoch": position.epoch, "step": position.global_step}
    atomic_write_json(path, record)


# --- the release's metric ---------------------------------------------------------------------------------


def chamfer_metrics(dataset, *, samples: int = 2000, seed: int = 7):
    """``metrics_fn(model, batch)`` for the trainer: per-sample Chamfer distances (cm, HOI-aligned, docs/method.md §8)
    of the mode without post-optimisation against the batch's GT, on ``samples`` surface points per mesh.

    ``dataset`` supplies the object meshes (its sources' template libraries; procedural ones otherwise).
    The metrics are ``(B,)`` tensors: ``chamfer_human_cm`` and ``chamfer_object_cm``.
    """
    libraries = [lib for lib in getattr(dataset, "template_libraries", {}).values() if lib is not None]
    cache: dict = {}

    def template(name: str):
        if name not in cache:
            for lib in libraries:
                try:
                    cache[name] = lib.get(name) if hasattr(lib, "get") else lib[name]
                    break
                except (KeyError, ValueError):
                    continue
            else:
                cache[name] = make_default_object(name)
        return cache[name]

    @torch.no_grad()
    def metrics(model, batch) -> dict[str, torch.Tensor]:
        pred = model.predict(batch)
        body = model.body
        pose, shape, t_hoi = batch["pose"].float(), batch["shape"].float(), batch["t_hoi"].float()
        gt_h = body(pose, shape, t_hoi - body.rest_pelvis(shape)).vertices
        R_gt, t_gt = object_in_camera(pose[:, 0], t_hoi, batch["R_rel"].float(), batch["t_rel"].float())
        faces = body.faces.cpu().numpy()
        human, obj = [], []
        for i, label in enumerate(batch["object_label"].tolist()):
            tpl = template(model.object_names[label])
            v = torch.as_tensor(tpl.vertices, dtype=torch.float32, device=R_gt.device)
            rec_o = v @ pred["R_obj"][i].T + pred["t_obj"][i]
            gt_o = v @ R_gt[i].T + t_gt[i]
            cd = hoi_chamfer(
                pred["vertices"][i].double().cpu().numpy(),
                rec_o.double().cpu().numpy(),
                gt_h[i].double().cpu().numpy(),
                gt_o.double().cpu().numpy(),
                faces,
                np.asarray(tpl.faces),
                samples=samples,
                seed=seed,
            )
            human.append(cd.human_cm)
            obj.append(cd.object_cm)
        return {"chamfer_human_cm": torch.tensor(human), "chamfer_object_cm": torch.tensor(obj)}

    return metrics
