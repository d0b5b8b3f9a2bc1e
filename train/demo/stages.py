"""The demo's stages, top to bottom: render the captured and augmented sets, fit the latent spaces, train
both models (and the object-coordinate network), predict the test set's correspondences, evaluate every
recipe, write the report. Each takes the :class:`train.demo.config.DemoConfig`
and returns the record of what it did (``OUT/stages/<name>.json``).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from tqdm.auto import tqdm

from hoi.body import build_body_model
from hoi.config import (
    load_config,
)
from hoi.datasets.suite import SuiteDataset
from hoi.instance import default_gender
from hoi.io.atomic import atomic_write_json
from hoi.io.bounds import read_json
from hoi.jobs.processes import run_jobs
from hoi.latent_build import LatentBuildConfig, build_latent_space, save_latent
from render.config import RenderConfig
from render.pipeline import render_dataset
from train.coords.measure import MeasureTask, measure_pose_errors
from train.coords.predict import CorrespondencesTask, correspondences_main
from train.coords.run import train_coords_main
from train.demo.config import MODEL_RECIPES, MODELS, RECIPES, DemoConfig, demo_paths, eval_folder
from train.demo.findings import comparisons, finding_lines, paired_cell, setup_note, with_paired_differences
from train.eval.checkpoint import load_model
from train.eval.evaluate import EvalConfig, evaluate, postopt_config
from train.eval.report import detector_table, eval_tables, overlays_and_meshes, report_samples
from train.eval.results import SAMPLES_FILE, read_rows
from train.fit.run import train_main
from train.fit.run_dir import RunDir
from train.report.page import ReportTable, curves_from_jsonl, pick_best_median_worst, write_report

__all__ = [
    "RECIPE_COST",
    "evaluate_one",
    "recipe_postopt_config",
    "say",
    "stage_correspondences",
    "stage_evaluate",
    "stage_latent",
    "stage_render_augmented",
    "stage_render_test",
    "stage_render_train",
    "stage_report",
    "stage_train",
    "train_coords_one",
    "train_data_specs",
    "train_instance_ids",
    "train_one",
]


def say(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# --- stage 1: data ----------------------------------------------------------------------------------------


def render_config(cfg: DemoConfig, which: str):
    """The RenderConfig of ``which`` = captured_train | captured_test | augmented."""

    p = demo_paths(cfg)
    common = [
        f"out={p[which]}",
        f"body={cfg.body}",
        f"workers={cfg.render_workers}",
        f"resolution={list(cfg.resolution)}",
    ]
    if which == "augmented":  # free viewport, raster, 12 views of the captured TRAIN instances only
        # Every train instance: render's `instances` caps a dataset source when set.
        over = ["source=dataset", f"root={p['captured_train']}", "renderer=raster", f"views={cfg.aug_views}",
                f"seed={cfg.aug_seed}", "cameras.mode=free", f"instances={cfg.train_instances}"]  # fmt: skip
    else:
        test = which == "captured_test"
        over = ["source=synthetic", "renderer=pathtrace", f"pathtrace_spp={cfg.pathtrace_spp}", "views=4",
                "cameras.mode=rig", f"seed={cfg.test_seed if test else cfg.train_seed}",
                f"instances={cfg.test_instances if test else cfg.train_instances}",
                f"first_instance={cfg.test_first_instance if test else 0}",
                f"synthetic.objects={list(cfg.objects)}", f"synthetic.balanced={str(cfg.balanced).lower()}"]  # fmt: skip
    return load_config(RenderConfig, None, [*common, *over])


def _render(cfg: DemoConfig, which: str, split: str) -> dict:
    """Render (or resume) one set, then its ``split.json``: every instance in ``split``, so the trainer's
    and the latent fit's split of it is the demo's, not a seeded coin."""

    rcfg = render_config(cfg, which)
    summary = render_dataset(rcfg, progress=cfg.progress)
    ids = SuiteDataset(rcfg.out).instance_ids()
    atomic_write_json(Path(rcfg.out) / "split.json", {"train": ids if split == "train" else [],
                                                      "test": ids if split == "test" else []})  # fmt: skip
    if summary.get("warning"):
        say(f"{which}: {summary['warning']}")
    keep = ("instances", "views", "dropped_views", "seconds", "images_per_s", "objects")
    return {k: summary[k] for k in keep if k in summary} | {"instance_ids": ids, "seed": rcfg.seed}


def stage_render_train(cfg: DemoConfig) -> dict:
    return _render(cfg, "captured_train", "train")


def stage_render_test(cfg: DemoConfig) -> dict:
    return _render(cfg, "captured_test", "test")


def stage_render_augmented(cfg: DemoConfig) -> dict:
    return _render(cfg, "augmented", "train")


# --- stage 2: latent spaces -----------------------------------------------------------------------------


def train_instance_ids(folder: str | Path) -> list[str]:
    """The ``train`` ids of a demo set's ``split.json`` (finished instances only)."""

    folder = Path(folder)
    split = read_json(folder / "split.json")
    done = set(SuiteDataset(folder).instance_ids())
    return sorted(k for k in split["train"] if k in done)


def stage_latent(cfg: DemoConfig) -> dict:
    """Fit the per-object latent spaces on the captured TRAIN instances; record the ids used."""

    p = demo_paths(cfg)
    ds = SuiteDataset(p["captured_train"])
    ids = train_instance_ids(p["captured_train"])
    instances = [ds.instance(k) for k in ids]
    body = build_body_model(cfg.body, gender=default_gender(cfg.body))
    templates = ds.templates().subset(i.object_name for i in instances)
    space, report = build_latent_space(instances, body, templates, LatentBuildConfig(k=cfg.latent_k))
    save_latent(space, p["latent"])
    record = {"source": str(p["captured_train"]), "instance_ids": ids, "report": report}
    atomic_write_json(p["latent_record"], record)
    return {"instances": len(ids), "objects": list(space.object_names), "report": report}


# --- stage 3: training ----------------------------------------------------------------------------------


def train_data_specs(cfg: DemoConfig, name: str) -> list[str]:
    """The trainer's ``--data`` of model ``name``: the captured train set, plus the augmented set for ours."""
    p = demo_paths(cfg)
    data = [f"real=suite:{p['captured_train']}"]
    if name == "augmented":
        data.append(f"augmented=suite:{p['augmented']}")
    return data


def train_one(cfg: DemoConfig, name: str) -> dict:
    """Train (or resume) model ``name``; run in a single-threaded worker by :func:`stage_train`."""

    p = demo_paths(cfg)
    run = p["runs"] / name
    data = train_data_specs(cfg, name)
    overrides = [
        f"latent={p['latent']}",
        f"body={cfg.body}",
        f"trainer.max_steps={cfg.train_steps}",
        "trainer.max_epochs=100000",  # the step count decides, equal for both models
        f"data.aug_ratio={cfg.aug_ratio}",
        "trainer.progress=false",  # two trainers side by side: the stage shows one bar for both
        *cfg.train_overrides,
    ]
    resume = RunDir(run).last_checkpoint.is_file()
    if resume:
        say(f"train {name}: resuming from {RunDir(run).last_checkpoint}")
    elif run.exists():  # killed before its first checkpoint: nothing to continue, start it again
        shutil.rmtree(run)
    result = train_main(cfg.train_config, data=data, out=run, resume=resume, overrides=overrides)
    return {
        "run": str(run),
        "steps": result.global_step,
        "epochs": result.epoch,
        "stopped_by": result.stopped_by,
        "last_losses": result.last_losses,
        "data": data,
    }


def _logged_step(log: Path) -> int:
    """The last step a trainer's ``log.jsonl`` records (0 before its first line)."""
    try:
        with open(log, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 65536))
            lines = f.read().splitlines()
    except FileNotFoundError:
        return 0
    for line in reversed(lines):
        try:
            return int(json.loads(line).get("step", 0))
        except ValueError:  # a line being written, or the tail's cut first line
            continue
    return 0


def _run_with_bar(
    jobs: dict, cfg: DemoConfig, total: int, unit: str, desc: str, done: Callable, *, workers: int = 2
) -> dict:
    """:func:`hoi.jobs.processes.run_jobs` under one progress bar of ``total`` ``unit``; ``done(finished_names)``
    says how many are done so far (the workers show no bars of their own)."""

    bar = tqdm(total=total, unit=unit, desc=desc, dynamic_ncols=True, leave=False, disable=not cfg.progress)
    try:
        return run_jobs(jobs, workers=workers, poll=lambda finished: bar.update(done(finished) - bar.n))
    finally:
        bar.close()


def _job_records(jobs: dict) -> dict:
    """:func:`hoi.jobs.processes.run_jobs`' records, flattened: the result plus its worker's cost."""
    return {k: {**v["result"], "worker": {n: v[n] for n in ("seconds", "cpu_s", "peak_rss_mb", "threads")}}
            for k, v in jobs.items()}  # fmt: skip


def train_coords_one(cfg: DemoConfig) -> dict:
    """Train (or resume) the object-coordinate network on the captured train set and the augmented set (the
    predicted observations' correspondences); run in a single-threaded worker beside the two models."""

    p = demo_paths(cfg)
    run = p["coords"]
    data = [f"suite:{p['captured_train']}", f"suite:{p['augmented']}"]
    resume = RunDir(run).last_checkpoint.is_file()
    if not resume and run.exists():  # killed before its first checkpoint
        shutil.rmtree(run)
    overrides = ["trainer.progress=false", *cfg.coords_overrides]
    result = train_coords_main(cfg.coords_config, data=data, out=run, resume=resume, overrides=overrides)
    return {"run": str(run), "steps": result.global_step, "epochs": result.epoch, "data": data,
            "last_losses": result.last_losses}  # fmt: skip


def stage_train(cfg: DemoConfig) -> dict:
    """Both models side by side, each on one core with one thread (:mod:`hoi.jobs.processes`: same bytes every
    run, and more steps per second than one process with two threads), and with predicted observations the
    coordinate network as a third job; one progress bar for the two models."""

    logs = [RunDir(demo_paths(cfg)["runs"] / name).log for name in MODELS]
    jobs = {name: (train_one, (cfg, name)) for name in MODELS}
    if cfg.observations == "predicted":
        jobs["coords"] = (train_coords_one, (cfg,))
    jobs = _run_with_bar(
        jobs, cfg, len(MODELS) * cfg.train_steps, "step", "train both models",
        lambda _finished: sum(_logged_step(log) for log in logs), workers=len(jobs),
    )  # fmt: skip
    for name, job in jobs.items():
        say(
            f"train {name}: {job['result']['steps']} steps in {job['seconds']:.0f} s on {job['threads']} thread"
        )
    return _job_records(jobs)


# --- stage 4: the predicted correspondences -----------------------------------------------------------------


def stage_correspondences(cfg: DemoConfig) -> dict:
    """With predicted observations: the coordinate network's correspondences beside every captured test view
    (where the evaluator reads them), and their PnP pose error against the GT (``OUT/coords_errors.json``)."""
    if cfg.observations != "predicted":
        return {"skipped": "observations: simulated"}
    p = demo_paths(cfg)
    written = correspondences_main(
        CorrespondencesTask(checkpoint=p["coords"], data=f"suite:{p['captured_test']}")
    )
    errors = measure_pose_errors(MeasureTask(data=f"suite:{p['captured_test']}"))
    atomic_write_json(p["coords_errors"], errors)
    say(f"correspondences: {len(written)} test views; PnP on them, medians: {pose_error_line(errors['all'])}")
    return {"views": len(written), "objects": errors["objects"], "all": errors["all"]}


def pose_error_line(summary: dict) -> str:
    """A measure summary (:func:`train.coords.measure.measure_pose_errors`) in one line."""

    def deg(v):
        return "–" if v is None else f"{v:.1f}°"

    return (f"rotation {deg(summary.get('rotation_sym_deg'))} modulo symmetry (chance "
            f"{deg(summary.get('chance_rotation_sym_deg'))}), translation {summary['translation_cm']:.1f} cm, "
            f"coordinates {summary['coord_error_mm']:.1f} mm")  # fmt: skip


# --- stage 5: evaluation --------------------------------------------------------------------------------


def _metric(summary: dict, part: str) -> float | None:
    """Mean HOI-aligned Chamfer (cm) of ``part`` over all test views: the optimised result, else the mode."""
    table = summary["all"]
    stage = table.get("post") or table["init"]
    return stage["hoi"][part]["mean"]


def recipe_postopt_config(cfg: DemoConfig, recipe_name: str):
    """The :class:`train.eval.postopt.PostOptConfig` of one of :data:`RECIPES` (None for ``none``): the recipe's
    YAML, then the demo's steps and (for the paper recipe and its ablations) ``postopt_overrides``, then the
    recipe's own switches, so that an ablation's ``w_offset=0`` survives the demo's weights. The release
    recipe keeps its own weights: the demo's were chosen for the paper recipe's terms."""

    recipe, silhouette, extra = RECIPES[recipe_name]
    if recipe == "none":
        return None
    tuned = cfg.postopt_overrides if recipe == "paper" else ()
    return postopt_config(recipe, silhouette, [f"steps={cfg.postopt_steps}", *tuned, *extra])


def evaluate_one(cfg: DemoConfig, name: str, recipe_name: str) -> dict:
    """Model ``name`` on the captured test set with one recipe, into ``OUT/eval/<name>/<recipe>`` (resumable
    from its ``samples.jsonl``); run in a single-threaded worker by :func:`stage_evaluate`."""

    p = demo_paths(cfg)
    model, run_cfg = load_model(p["runs"] / name / "checkpoints" / "last.pt")
    test_objects = {e.get("object") for e in SuiteDataset(p["captured_test"]).entries.values()}
    if test_objects - set(model.object_names):
        raise ValueError(
            f"{p['captured_test']}: test objects {sorted(test_objects - set(model.object_names))} have no "
            f"training instance (the latent space has {list(model.object_names)}); raise train_instances"
        )
    crop = run_cfg.data.crop
    recipe, silhouette, _ = RECIPES[recipe_name]
    predicted = cfg.observations == "predicted"
    ecfg = EvalConfig(
        recipe=recipe, silhouette=silhouette, observations=cfg.observations,
        keypoints="detect" if predicted else "files", postopt=recipe_postopt_config(cfg, recipe_name),
        batch_size=cfg.eval_batch, limit=cfg.eval_limit, crop_size=crop.size, crop_padding=crop.padding,
        release_normalisation=crop.release_normalisation, chamfer_samples=cfg.chamfer_samples,
    )  # fmt: skip
    summary = evaluate(model, p["captured_test"], ecfg, out=eval_folder(cfg, name, recipe_name))
    return {
        "samples": summary["samples"],
        "human_cm": _metric(summary, "human"),
        "object_cm": _metric(summary, "object"),
        **({"keypoint_detector": summary["keypoint_detector"]} if "keypoint_detector" in summary else {}),
    }


# Relative cost of a recipe's evaluation, to hand the longest runs out first (the silhouette's late stage
# costs about 4× the paper recipe; the network mode almost nothing).
RECIPE_COST = {
    "paper_silhouette": 4.0,
    "release": 1.5,
    "paper": 1.0,
    "offset_only": 1.0,
    "2d3d_only": 1.0,
    "none": 0.1,
}


def stage_evaluate(cfg: DemoConfig) -> dict:
    """Each model on the captured test set, with the observations ``cfg.observations`` names, one folder per
    (model, recipe): the runs on single-threaded processes (:mod:`hoi.jobs.processes`), two at a time, longest
    first."""
    runs = sorted(
        ((n, r) for n in MODELS for r in MODEL_RECIPES[n]), key=lambda nr: -RECIPE_COST.get(nr[1], 1.0)
    )
    jobs = _run_with_bar(
        {f"{n}/{r}": (evaluate_one, (cfg, n, r)) for n, r in runs}, cfg, len(runs), "run", "evaluate", len
    )
    for key, job in jobs.items():
        say(f"evaluate {key}: {job['result']['samples']} views in {job['seconds']:.0f} s")
    records = _job_records(jobs)  # model-major again, as the report's table lists them
    return {f"{n}/{r}": {**records[f"{n}/{r}"], "seconds": records[f"{n}/{r}"]["worker"]["seconds"]}
            for n in MODELS for r in MODEL_RECIPES[n]}  # fmt: skip


# --- stage 6: report ------------------------------------------------------------------------------------


def observation_errors(records: dict) -> dict:
    """What the predicted observations' errors were: the detector's (one evaluation's, ours with the paper
    recipe: every run detects the same images) and the coordinate network's PnP pose error; {} when simulated."""
    out = {}
    detector = records.get("evaluate", {}).get("augmented/paper", {}).get("keypoint_detector")
    if detector:
        out["keypoint_detector"] = detector
    corr = records.get("correspondences", {})
    if "all" in corr:
        out["correspondences"] = {"objects": corr["objects"], "all": corr["all"]}
    return out


def observation_tables(records: dict) -> list[ReportTable]:
    """The predicted observations' errors on the captured test set, as report tables (none when simulated)."""
    errors, tables = observation_errors(records), []
    if "keypoint_detector" in errors:
        tables.append(detector_table(errors["keypoint_detector"]))
    if "correspondences" in errors:
        c = errors["correspondences"]
        rows = [(name, s["views"], s.get("rotation_sym_deg"), s.get("chance_rotation_sym_deg"), s["translation_cm"],
                 s["coord_error_mm"]) for name, s in [*c["objects"].items(), ("all", c["all"])]]  # fmt: skip
        tables.append(ReportTable(
            title="Coordinate network: PnP on its correspondences against the GT pose (medians)",
            columns=("object", "views", "rotation ° (modulo symmetry)", "chance °", "translation cm",
                     "coordinates mm"), rows=rows,
            caption="A sphere's rotation is any (–); chance: a uniformly random rotation.",
        ))  # fmt: skip
    return tables


def stage_report(cfg: DemoConfig, records: dict) -> dict:

    p = demo_paths(cfg)
    evaluations = records.get("evaluate", {})
    comp = with_paired_differences(comparisons(evaluations), p["eval"])
    table = ReportTable(
        title="Findings (mean HOI-aligned Chamfer on the captured test set, cm; lower is better)",
        columns=("comparison", "baseline", "ours", "holds", "ours − baseline per view (± s.e.)"),
        rows=[(c["name"], c["baseline"], c["ours"], c["holds"], paired_cell(c.get("paired"))) for c in comp],
    )
    recipes = ReportTable(
        title="Every (model, recipe)",
        columns=("model", "recipe", "views", "SMPL", "Object", "s"),
        rows=[
            (*k.split("/"), v["samples"], v["human_cm"], v["object_cm"], v["seconds"])
            for k, v in evaluations.items()
        ],
    )
    held = sum(c["holds"] for c in comp)
    notes = [
        f"{held} of {len(comp)} comparisons hold. Captured train: {records['render_train']['instances']} "
        f"instances × 4 rig views (path-traced); test: {records['render_test']['instances']} unseen instances "
        f"(seed {cfg.test_seed}, ids from {cfg.test_first_instance}); augmented: "
        f"{records['render_augmented']['views']} raster views of the train instances. Both models trained "
        f"{cfg.train_steps} steps.",
        *finding_lines(comp),
        setup_note(cfg),
    ]
    logs = {name: p["runs"] / name / "log.jsonl" for name in MODELS}
    curves = {name: curves_from_jsonl(log) for name, log in logs.items() if log.is_file()} or None
    # The histograms, per-object table and overlays: our model with the paper recipe, as the evaluator's
    # own report shows them (best / median / worst by the HOI-aligned object error).
    ours = eval_folder(cfg, "augmented", "paper")
    rows = list(read_rows(ours / SAMPLES_FILE).values()) if (ours / SAMPLES_FILE).is_file() else []
    samples = report_samples(rows)
    picks = pick_best_median_worst(samples) if samples else []
    overlays, meshes = overlays_and_meshes(ours, picks)
    tables = [
        table,
        recipes,
        *observation_tables(records),
        *([eval_tables(rows, model="augmented / paper")] if rows else []),
    ]
    html, md = write_report(p["out"], title="StackFLOW demo", tables=tables, samples=samples, curves=curves,
                            overlays=overlays, meshes=meshes or None, notes=notes)  # fmt: skip
    return {"report": str(html), "report_md": str(md), "comparisons": comp,
            "observations": {"kind": cfg.observations, **observation_errors(records)}}  # fmt: skip
