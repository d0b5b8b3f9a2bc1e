"""Tasks of the suite (``invoke --list``; ``./run TASK`` prepares the machine first).

Each task is a short wrapper over the module that does the work (in ``hoi/``, ``render/``, ``train/`` and
``bench/``). Its flags are the fields of a typed dataclass in that module, help included, and errors are
one line naming the file, key or flag (:mod:`hoi.cli`: ``config_task``); ``lint`` and ``format`` take no
flags. The tasks with a module entry point (``train``, ``pca``: ``python -m
train.cli``; ``demo``: ``python -m train.demo``) take their flags from there, so both take the same ones.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from bench.harness import SUITES, print_table, run_suite, write_results
from hoi.body import build_body_model
from hoi.cli import as_kwargs, check_output_file, config_task, option_flags, task
from hoi.instance import default_gender
from hoi.latent_build import LatentTaskConfig, latent_from_dataset, save_latent
from render.config import RenderConfig
from render.pipeline import render_dataset
from render.prepare import PrepareTask, format_prepare, prepare
from render.run_folder import MergeTask, merge_manifests
from render.webdataset_io import ConvertTask
from render.webdataset_io import convert as convert_dataset
from train.cli import PCA_FLAGS, TRAIN_FLAGS, run_train
from train.coords.predict import CorrespondencesTask, correspondences_main
from train.coords.run import CoordsTrainTask, train_coords_main
from train.demo.config import DEMO_FLAGS, DemoTask, demo_config
from train.demo.run import run_demo
from train.eval.ablate import AblateTask, ablate_main
from train.eval.calibrate import CalibrateTask, calibrate_observations, format_calibration
from train.eval.evaluate import EvaluateTask, evaluate_main
from train.eval.import_official import ImportOfficialTask, format_import, import_official
from train.eval.keypoints import KeypointsTask, detect_folder
from train.eval.reconstruct import ReconstructTask, format_result, reconstruct_main
from train.eval.results import format_summary
from train.fit.pca import PcaConfig, format_table, run_pca
from train.fit.run import TrainTask

# --- plain tasks: the checks and the benchmarks --------------------------------------------------------------


@dataclass(frozen=True)
class TestTask:
    """``invoke test``: which tests, and whether ruff runs first."""

    slow: bool = False  # also run tests marked slow (skipped by default)
    fast: bool = False  # skip the end-to-end tests (marked e2e: the quick demo, the README's quick starts)
    k: str | None = None  # only tests matching this pytest -k expression
    lint: bool = True  # run ruff (lint + format check) first


@config_task(option_flags(TestTask))
def test(c, opts: TestTask):
    """Lint with ruff, then run the test suite (pytest)."""
    if opts.lint:
        lint(c)
    skip = [m for m, on in (("slow", not opts.slow), ("e2e", opts.fast)) if on]
    args = ["pytest", "-q", "-m", repr(" and ".join(f"not {m}" for m in skip)) if skip else "''"]
    if opts.k:
        args += ["-k", repr(opts.k)]
    c.run(" ".join(args), pty=False)


@task
def lint(c):
    """ruff check + ruff format --check."""
    c.run("ruff check .", pty=False)
    c.run("ruff format --check .", pty=False)


@task(name="format")
def format_(c):
    """Apply ruff's fixes and formatting."""
    c.run("ruff check --fix .")
    c.run("ruff format .")


@dataclass(frozen=True)
class BenchTask:
    """``invoke bench``: one suite, at full or smoke-test sizes."""

    suite: Literal[SUITES] = "core"
    quick: bool = False  # small sizes, to check that the benchmark runs (figures not comparable)
    out: Path = Path("bench/results")  # results folder


@config_task(option_flags(BenchTask))
def bench(c, opts: BenchTask):
    """Benchmarks as ratios against a baseline in the same run; prints a table, writes SUITE.json."""
    results = run_suite(opts.suite, quick=opts.quick)
    path = opts.out / f"{opts.suite}.json"
    write_results(results, path)
    print_table(f"bench --suite {opts.suite}" + (" (quick)" if opts.quick else ""), results)
    print(f"\nwrote {path}")


# --- data: render, merge, convert ---------------------------------------------------------------------------


def _print_summary(title: str, summary: dict) -> None:
    print(f"\n== {title} summary ==")
    for key, value in summary.items():
        if isinstance(value, float):
            value = f"{value:.3g}"
        print(f"  {key:<16} {value}")


@config_task(RenderConfig)
def render(c, cfg: RenderConfig):
    """Render a free-viewport augmented HOI dataset (resumable: a re-run continues where it stopped).

    Every top-level RenderConfig field is a flag; nested settings (synthetic.*, cameras.*, appearance.*)
    take --set, e.g. --set cameras.fill=[0.5,0.7] --set appearance.bald_prob=0.
    """
    _print_summary("render", render_dataset(cfg))


@config_task(option_flags(PrepareTask), name="prepare")
def prepare_task(c, opts: PrepareTask):
    """Render the amodal object masks and coordinate maps StackFLOW derives for real BEHAVE / InterCap frames."""
    print(format_prepare(prepare(opts)))


@config_task(option_flags(MergeTask))
def merge(c, opts: MergeTask):
    """Join shard manifests written by `invoke render --shard I/N`."""
    print(f"wrote {merge_manifests(**as_kwargs(opts))}")


@config_task(option_flags(ConvertTask))
def convert(c, opts: ConvertTask):
    """Convert a rendered dataset between the folder layout and WebDataset tar shards (either direction)."""
    print(f"wrote {convert_dataset(**as_kwargs(opts))}")


# --- the latent space and training --------------------------------------------------------------------------


@config_task(LatentTaskConfig, extra={"k": "build.k"})
def latent(c, cfg: LatentTaskConfig):
    """Fit the per-object HO-offset latent space (exact factored PCA) on a rendered dataset's instances."""
    out = check_output_file(Path(cfg.out), key="out", suffix=".safetensors")
    body = build_body_model(cfg.body, model_dir=cfg.body_model_dir, gender=default_gender(cfg.body))
    space, report = latent_from_dataset(cfg.dataset, body, cfg.build)
    save_latent(space, out)
    for name, r in report.items():
        print(
            f"  {name:<12} instances {r['instances']:>6}  k {r['k']:>3}  variance {r['explained_variance']:.4g} m²"
        )
    print(f"wrote {out} ({len(space.object_names)} objects, {space.m} × {space.n} anchors)")


@config_task(PCA_FLAGS)
def pca(c, cfg: PcaConfig):
    """Latent spaces from a source's training instances, with the held-out reconstruction error per object."""
    print(format_table(run_pca(cfg)))


@config_task(TRAIN_FLAGS)
def train(c, opts: TrainTask):
    """Train StackFLOW on a mix of real and augmented sources (resumable; torchrun for DDP)."""
    run_train(opts, sys.argv)


@config_task(option_flags(CoordsTrainTask, set_target="overrides"), name="train-coords")
def train_coords(c, opts: CoordsTrainTask):
    """Train the object-coordinate network (EPro-PnP's 2D–3D correspondences) on the suite's renders (resumable)."""
    train_coords_main(opts.config, opts.data, opts.out, opts.resume, opts.overrides, argv=sys.argv)


@config_task(option_flags(CorrespondencesTask))
def correspondences(c, opts: CorrespondencesTask):
    """2D–3D correspondences of a trained coordinate network, as EPro-PnP pickles {x3d, x2d, w2d}."""
    written = correspondences_main(opts)
    where = opts.out or f"beside the views of {opts.data}"
    print(f"wrote {len(written)} correspondence files ({where})")


# --- evaluation ---------------------------------------------------------------------------------------------


@config_task(option_flags(EvaluateTask, set_target="overrides"))
def evaluate(c, opts: EvaluateTask):
    """Evaluate a checkpoint: inference, post-optimisation, Chamfer (cm) per sample and summary tables."""
    summary = evaluate_main(**as_kwargs(opts))
    sil = " + silhouette" if opts.silhouette else ""
    print(f"\n== evaluate: {summary['samples']} samples, recipe {opts.recipe}{sil} ==")
    print(format_summary(summary))


@config_task(option_flags(ReconstructTask, set_target="overrides"))
def reconstruct(c, opts: ReconstructTask):
    """Reconstruct one photo: keypoints (given or detected), crop, inference, post-optimisation; writes the
    meshes (PLY, GLB), overlay.png, result.json and report.html."""
    out = opts.out or Path("out") / "reconstruct" / opts.image.stem
    result = reconstruct_main(
        opts.checkpoint, opts.image, opts.object_, person_mask=opts.person_mask, object_mask=opts.object_mask,
        keypoints=opts.keypoints, correspondences=opts.correspondences, out=out, recipe=opts.recipe,
        silhouette=opts.silhouette, template=opts.template, intrinsics=opts.intrinsics,
        overrides=opts.overrides, device=opts.device,
    )  # fmt: skip
    print(format_result(result))
    print(f"wrote {out}/report.html")


@config_task(option_flags(AblateTask, set_target="overrides"))
def ablate(c, opts: AblateTask):
    """Post-optimisation ablation (paper Table 4 rows + silhouette + release): ablation.md/.json, report.html."""
    ablate_main(**as_kwargs(opts))


@config_task(option_flags(ImportOfficialTask), name="import-official")
def import_official_task(c, opts: ImportOfficialTask):
    """The released StackFLOW checkpoint and PCA pickle as one suite checkpoint (evaluate, reconstruct, ablate)."""
    print(format_import(import_official(opts)))


@config_task(option_flags(CalibrateTask), name="calibrate-observations")
def calibrate_observations_task(c, opts: CalibrateTask):
    """Fit the simulated observations' noise to the detector's keypoints and the coordinate network's
    correspondences on a rendered validation set; writes a SimulationConfig YAML for evaluate --simulation."""
    _, report = calibrate_observations(opts)
    print(format_calibration(report, opts.out))


@config_task(option_flags(KeypointsTask))
def keypoints(c, opts: KeypointsTask):
    """Detect OpenPose BODY_25 keypoints offline (mediapipe's bundled pose model) and write OpenPose JSON."""
    written = detect_folder(**as_kwargs(opts))
    print(f"wrote {len(written)} keypoint files to {opts.out}")


# --- the main job -------------------------------------------------------------------------------------------


@config_task(DEMO_FLAGS)
def demo(c, opts: DemoTask):
    """The main job, end to end on the embedded world: render captured (rig, path-traced), augmented and
    validation sets, fit the latent space, train two models (--seeds N: N seeds each), tune the
    post-optimisation on the validation set, render the test set, evaluate every (seed, model, recipe), write
    runs/demo/report.html and results.json with 95 % intervals (resumable)."""
    run_demo(demo_config(opts))
