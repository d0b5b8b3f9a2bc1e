"""Train suite (``invoke bench --suite train``): the train step, the loader and inference, at the CPU config.

Inputs: a small synthetic set rendered once into a temporary folder (anny body, procedural objects) and
the latent space fitted on it (:func:`train.fit.pca.run_pca`); every case then runs in its own process with
``configs/train/cpu_small.yaml`` (ResNet-18, 128 px crops, batch 16, small flows).

* ``train_step``: one iteration of :class:`train.fit.trainer.Trainer`'s loop once the batch is loaded
  (``Trainer._train_step``: StackFlow losses, backward, clipping, AdamW, the counters and the log.jsonl line)
  = ``ours_s``, against the raw backbone (the same torchvision ResNet, same batch and resolution: forward, a
  scalar of the features, backward, and the trainer's AdamW, :func:`train.fit.trainer.build_optimizer`, so both
  sides use the same kernel) = ``baseline_s``; ``overhead = ours_s / baseline_s − 1`` (target ≤ 0.30).
  ``backbone_fb_s`` is the backbone's forward + backward alone (no optimiser; ``overhead_vs_fb``).
  ``model_s`` is the model's own step without the trainer (losses, backward, AdamW), so
  ``trainer_overhead = ours_s / model_s − 1`` is the trainer's share. Protocol: one thread, CPU time of the
  process (``time.process_time``), the four interleaved, best of N (3 quick, 5 full), so that other load
  on the machine barely moves the ratio; ``*_wall_s`` / ``overhead_wall`` are the medians of a wall-clock
  pass at the default thread count, and ``images_per_s`` (what the loader must sustain) comes from it. The
  batch is the config's 16 in both sizes (quick renders 16 images, full 32).
* ``loader``: ``images_per_s`` of the training DataLoader (``data.num_workers`` processes, worker start-up
  included) on 512×384 renders, and ``ratio`` = that over what ``train_step`` consumes (its wall-clock
  ``images_per_s``; target ≥ 2).
* ``fwd``: ``s_per_image`` of ``StackFlow.predict`` (the mode, no post-optimisation), eval mode, no grad.
* ``coords_step``: the object-coordinate network's trainer iteration (``configs/coords/cpu.yaml``: losses,
  backward, clipping, AdamW, counters, log line) on one batch of the same renders, against its raw backbone
  (the same ResNet at the same batch and crop size, forward + backward + AdamW), with ``train_step``'s
  protocol; ``overhead = ours_s / baseline_s − 1`` (target ≤ 0.30).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from bench.harness import run_isolated

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "train" / "cpu_small.yaml"
COORDS_CONFIG = CONFIG.parents[1] / "coords" / "cpu.yaml"
OBJECTS = "synthetic.objects=[backpack,chair]"

__all__ = ["run_train"]


def case_prepare(folder: str, quick: bool) -> dict:
    """Render the bench set into ``folder/set`` and fit its latent space (``folder/latent.safetensors``)."""
    from hoi.config import load_config
    from render.config import RenderConfig
    from render.pipeline import render_dataset
    from train.fit.pca import PcaConfig, run_pca

    # quick: 16 renders, one batch of the config's 16 (a smaller batch would weigh the flows' and losses' fixed
    # per-op cost more than training does)
    sizes = ["instances=4", "views=4"] if quick else ["instances=8", "views=4"]
    cfg = load_config(
        RenderConfig,
        None,
        # two objects, so each has several instances: pca refuses an object with one (its k would be 0)
        [f"out={folder}/set", *sizes, "resolution=[512,384]", "contact_sheet=false", "seed=11", OBJECTS],
    )
    t0 = time.perf_counter()
    render_dataset(cfg, progress=False)
    run_pca(PcaConfig(data=f"suite:{folder}/set", out=Path(folder) / "latent.safetensors", test_fraction=0.0))
    return {"prepare_s": time.perf_counter() - t0}


def _run_config(folder: str, *extra: str):
    from train.fit.run import load_run_config

    return load_run_config(
        CONFIG,
        [f"latent={folder}/latent.safetensors", "data.test_fraction=0.0", *extra],
        [f"suite:{folder}/set"],
    )


def _model_and_batch(folder: str):
    from torch.utils.data import default_collate

    from train.fit.run import build_run

    cfg = _run_config(folder)
    model, train_set, _, _ = build_run(cfg)
    n = min(cfg.trainer.batch_size, len(train_set))
    batch = default_collate([train_set[i] for i in range(n)])
    return cfg, model, train_set, batch


def _step_cases(folder: str):
    """The timed functions of ``case_train_step`` on one batch: ours (the trainer's loop iteration), the
    baseline (raw backbone forward + backward + the same AdamW), the model alone, and the backbone's forward +
    backward alone; with the trainer (to close its writers), the batch's images and the run config."""
    import torch
    import torchvision

    from train.fit.trainer import Trainer, build_optimizer

    cfg, model, train_set, batch = _model_and_batch(folder)
    trainer = Trainer(model, cfg.trainer, train_set, run_dir=Path(folder) / "run", run_config=cfg)
    trainer._build(resume=False)  # the stages up to the loop: device, optimiser, generators
    trainer._start_writing(resume=False)  # run folder and log.jsonl: each step writes its line (log_every 1)
    trainer._train_loader()  # the epoch's sampler (batches per epoch, for the ETA); no worker starts
    trainer.model.train()

    backbone = getattr(torchvision.models, cfg.model.backbone)(weights=None)
    backbone.fc = torch.nn.Identity()
    opt = build_optimizer(list(backbone.parameters()), cfg.trainer)  # the trainer's AdamW kernel
    image = batch["image"]

    def backbone_fb() -> None:
        backbone.zero_grad(set_to_none=True)
        backbone(image).square().mean().backward()

    def baseline() -> None:
        backbone_fb()
        opt.step()

    def ours() -> None:  # the loop's iteration after the loader: step, counters, log line
        trainer._train_step(batch, None)

    # The model alone (losses, backward, AdamW; no trainer): splits the overhead into model and trainer.
    model_opt = build_optimizer([p for p in model.parameters() if p.requires_grad], cfg.trainer)
    gen = torch.Generator().manual_seed(0)

    def model_only() -> None:
        model_opt.zero_grad(set_to_none=True)
        model.training_losses(batch, epoch=0, generator=gen)["total"].backward()
        model_opt.step()

    ours()  # warm-up: ActNorm's data-dependent initialisation, allocator, kernels
    baseline()
    model_only()
    fns = {"ours": ours, "baseline": baseline, "model": model_only, "backbone_fb": backbone_fb}
    return fns, trainer, image, cfg


def _coords_cases(folder: str):
    """``case_coords_step``'s timed functions: the coordinate network's trainer iteration and its raw backbone
    (forward + backward + the same AdamW) on one batch; with the trainer and the batch's images."""
    import torch
    import torchvision

    from train.coords.run import build_coords_run, load_coords_config, source_objects
    from train.fit.trainer import Trainer, build_optimizer

    # batch 16, as train_step's (the quick set has 16 views); no validation pass is timed
    sets = ["trainer.log_every=1", "trainer.batch_size=16", "trainer.val_every=0"]
    cfg = load_coords_config(COORDS_CONFIG, sets, [f"suite:{folder}/set"])
    cfg = replace(cfg, objects=source_objects(cfg.data.sources), data=replace(cfg.data, test_fraction=0.0))
    model, train_set, _ = build_coords_run(cfg)
    n = min(cfg.trainer.batch_size, len(train_set))
    batch = {k: torch.stack([train_set[i][k] for i in range(n)]) for k in train_set[0]}
    trainer = Trainer(model, cfg.trainer, train_set, run_dir=Path(folder) / "coords_run", run_config=cfg)
    trainer._build(resume=False)
    trainer._start_writing(resume=False)
    trainer._train_loader()
    trainer.model.train()
    backbone = getattr(torchvision.models, cfg.model.backbone)(weights=None)
    backbone.fc = torch.nn.Identity()
    opt = build_optimizer(list(backbone.parameters()), cfg.trainer)
    image = batch["image"]

    def baseline() -> None:
        backbone.zero_grad(set_to_none=True)
        backbone(image).square().mean().backward()
        opt.step()

    def ours() -> None:
        trainer._train_step(batch, None)

    ours()  # warm-up
    baseline()
    return {"ours": ours, "baseline": baseline}, trainer, image, cfg


def case_coords_step(folder: str, quick: bool) -> dict:
    import torch

    fns, trainer, image, cfg = _coords_cases(folder)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # train_step's protocol: one thread, CPU time, interleaved, best of N
    try:
        cpu = _interleaved(fns, 3 if quick else 5, time.process_time)
    finally:
        torch.set_num_threads(threads)
    trainer._close_writers()
    o, b = min(cpu["ours"]), min(cpu["baseline"])
    return {
        "ours_s": o,
        "baseline_s": b,
        "overhead": o / b - 1.0,
        "protocol": "1 thread, time.process_time, interleaved, best of N",
        "batch": int(image.shape[0]),
        "resolution": int(image.shape[-1]),
        "backbone": cfg.model.backbone,
        "head_channels": cfg.model.head_channels,
        "ours_runs": cpu["ours"],
        "baseline_runs": cpu["baseline"],
    }


def case_train_step(folder: str, quick: bool) -> dict:
    import torch

    fns, trainer, image, cfg = _step_cases(folder)
    threads = torch.get_num_threads()
    # The fair comparison: one thread, CPU time of this process (time.process_time), the three interleaved,
    # best of N. One thread and CPU time make the ratio insensitive to what else runs on the machine (other
    # processes only steal wall time); interleaving exposes all three to the same cache and allocator state;
    # the minimum is the least disturbed run.
    torch.set_num_threads(1)
    try:
        cpu = _interleaved(fns, 3 if quick else 5, time.process_time)
    finally:
        torch.set_num_threads(threads)
    # Wall clock at the default thread count, for the throughput the loader must sustain (median).
    wall = _interleaved({k: fns[k] for k in ("ours", "baseline")}, 2 if quick else 3, time.perf_counter)
    trainer._close_writers()
    o, b, m, fb = (min(cpu[k]) for k in ("ours", "baseline", "model", "backbone_fb"))
    ow, bw = (statistics.median(wall[k]) for k in ("ours", "baseline"))
    return {
        "ours_s": o,
        "baseline_s": b,
        "overhead": o / b - 1.0,
        "model_s": m,
        "trainer_overhead": o / m - 1.0,
        "backbone_fb_s": fb,
        "overhead_vs_fb": o / fb - 1.0,
        "adamw_fused": bool(trainer.optimizer.param_groups[0]["fused"]),
        "protocol": "1 thread, time.process_time, interleaved, best of N",
        "batch": int(image.shape[0]),
        "resolution": int(image.shape[-1]),
        "backbone": cfg.model.backbone,
        "ours_runs": cpu["ours"],
        "baseline_runs": cpu["baseline"],
        "model_runs": cpu["model"],
        "backbone_fb_runs": cpu["backbone_fb"],
        "ours_wall_s": ow,
        "baseline_wall_s": bw,
        "overhead_wall": ow / bw - 1.0,
        "images_per_s": image.shape[0] / ow,
        "ours_wall_runs": wall["ours"],
        "baseline_wall_runs": wall["baseline"],
        "threads": threads,
    }


def _interleaved(fns: dict, repeats: int, clock) -> dict[str, list[float]]:
    """``repeats`` rounds, each timing every function once in turn with ``clock``: {name: [seconds]}."""
    runs: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = clock()
            fn()
            runs[name].append(clock() - t0)
    return runs


def case_loader(folder: str, quick: bool) -> dict:
    import torch
    from torch.utils.data import DataLoader

    from train.data.dataset import worker_init
    from train.fit.run import build_run

    cfg = _run_config(folder)
    _, train_set, _, _ = build_run(cfg)
    n, b = len(train_set), cfg.trainer.batch_size
    count = 4 if quick else 16
    # batches of the config's size cycling over the set, so that a small set still gives a steady state
    batches = [[(j * b + i) % n for i in range(b)] for j in range(count)]
    workers = cfg.data.num_workers
    loader = DataLoader(
        train_set,
        batch_sampler=batches,
        num_workers=workers,
        worker_init_fn=worker_init if workers else None,
        generator=torch.Generator().manual_seed(0),
    )
    # Timed from the iterator's creation: the workers' start-up counts (a lower bound on the steady state;
    # timing from the first batch would credit the batches the other workers prefetched meanwhile).
    t0 = time.perf_counter()
    images = sum(batch["image"].shape[0] for batch in loader)
    seconds = time.perf_counter() - t0
    return {"images_per_s": images / seconds, "num_workers": workers, "batch": b, "images": images}


def case_fwd(folder: str, quick: bool) -> dict:
    import torch

    _, model, _, batch = _model_and_batch(folder)
    model.eval()
    with torch.no_grad():
        model.predict(batch)  # warm-up
        runs = []
        for _ in range(2 if quick else 5):
            t0 = time.perf_counter()
            model.predict(batch)
            runs.append(time.perf_counter() - t0)
    n = int(batch["image"].shape[0])
    return {"s_per_image": statistics.median(runs) / n, "batch": n, "runs": runs}


def run_train(quick: bool = False) -> dict:
    """All train cases; returns {case: entry} in the core suite's shape."""
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        prep = run_isolated("bench.train:case_prepare", tmp, quick)
        step = run_isolated("bench.train:case_train_step", tmp, quick)
        loader = run_isolated("bench.train:case_loader", tmp, quick)
        fwd = run_isolated("bench.train:case_fwd", tmp, quick)
        coords = run_isolated("bench.train:case_coords_step", tmp, quick)
    consumed = step["images_per_s"]  # wall clock at the default thread count
    loader["consumed_images_per_s"] = consumed
    loader["ratio"] = loader["images_per_s"] / consumed
    step["note"] = (
        "cpu_small.yaml; baseline = the raw backbone's forward + backward + the trainer's AdamW at the same batch and "
        "resolution; overhead from one-thread CPU time (best of N, interleaved), overhead_wall from the "
        f"median wall clock at {step['threads']} threads; set prepared in {prep['prepare_s']:.0f} s"
    )
    coords["note"] = "configs/coords/cpu.yaml; baseline = the raw backbone at the same batch and crop size"
    return {"train_step": step, "loader": loader, "fwd": fwd, "coords_step": coords}


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run_train(quick="--quick" in sys.argv), indent=2))
