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
from hoi.instance import default_gender, sample_seed
from hoi.io.atomic import atomic_write_json
from hoi.io.bounds import read_json
from hoi.jobs.processes import run_jobs
from hoi.latent_build import LatentBuildConfig, build_latent_space, save_latent
from render.config import RenderConfig
from render.pipeline import render_dataset
from train.coords.measure import MeasureTask, measure_pose_errors
from train.coords.predict import CorrespondencesTask, correspondences_main
from train.coords.run import train_coords_main
from train.demo.config import (
    MODELS,
    RECIPES,
    DemoConfig,
    demo_paths,
    eval_folder,
    evaluation_runs,
    parse_grid,
    run_folder,
    seed_name,
)
from train.demo.findings import comparisons, finding_lines, interval_cell, setup_note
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
    "stage_render_validation",
    "stage_report",
    "stage_train",
    "stage_tune",
    "train_coords_one",
    "train_data_specs",
    "train_instance_ids",
    "train_one",
]


def say(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# --- stage 1: data ----------------------------------------------------------------------------------------


def render_config(cfg: DemoConfig, which: str):
    """The RenderConfig of ``which`` = captured_train | validation | captured_test | augmented."""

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
        seed, instances, first = {
            "captured_train": (cfg.train_seed, cfg.train_instances, 0),
            "validation": (cfg.val_seed, cfg.val_instances, cfg.val_first_instance),
            "captured_test": (cfg.test_seed, cfg.test_instances, cfg.test_first_instance),
        }[which]
        over = ["source=synthetic", "renderer=pathtrace", f"pathtrace_spp={cfg.pathtrace_spp}", "views=4",
                "cameras.mode=rig", f"seed={seed}", f"instances={instances}", f"first_instance={first}",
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


def stage_render_validation(cfg: DemoConfig) -> dict:
    return _render(cfg, "validation", "test")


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


def model_seed(cfg: DemoConfig, k: int) -> int:
    """Training seed ``k``'s trainer and data-order seed."""
    return sample_seed(cfg.model_seed, "demo-train", k) % 2**32  # the trainer takes 32-bit seeds


def train_one(cfg: DemoConfig, name: str, seed: int = 0) -> dict:
    """Train (or resume) model ``name`` with training seed ``seed`` (0-based); run in a single-threaded
    worker by :func:`stage_train`."""

    p = demo_paths(cfg)
    run = run_folder(cfg, name, seed)
    data = train_data_specs(cfg, name)
    overrides = [
        f"latent={p['latent']}",
        f"body={cfg.body}",
        f"trainer.max_steps={cfg.train_steps}",
        "trainer.max_epochs=100000",  # the step count decides, equal for both models
        f"trainer.drop_lr_at_step={round(cfg.lr_drop_at * cfg.train_steps)}",
        f"trainer.seed={model_seed(cfg, seed)}",
        f"data.seed={model_seed(cfg, seed)}",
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
        "seed": model_seed(cfg, seed),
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

    runs = [(k, name) for k in range(cfg.seeds) for name in MODELS]
    logs = [RunDir(run_folder(cfg, name, k)).log for k, name in runs]
    jobs = {}
    if cfg.observations == "predicted":  # the longest job first
        jobs["coords"] = (train_coords_one, (cfg,))
    jobs |= {f"{seed_name(k)}/{name}": (train_one, (cfg, name, k)) for k, name in runs}
    # One more process than cores: the third job of the one-seed demo shares them rather than waiting.
    workers = min(len(jobs), (os.cpu_count() or 2) + 1)
    jobs = _run_with_bar(
        jobs, cfg, len(runs) * cfg.train_steps, "step", f"train {len(runs)} models",
        lambda _finished: sum(_logged_step(log) for log in logs), workers=workers,
    )  # fmt: skip
    for name, job in jobs.items():
        say(
            f"train {name}: {job['result']['steps']} steps in {job['seconds']:.0f} s on {job['threads']} thread"
        )
    return _job_records(jobs)


# --- stage 4: tuning on the validation set -------------------------------------------------------------


TUNE_CRITERION = "mean over both models (seed 0) of the validation views' mean human + object Chamfer, cm"


def _tune_jobs(
    cfg: DemoConfig, tag: str, points: list[tuple[str, ...]], models, recipe: str, base=()
) -> dict:
    """Evaluation jobs of each grid point (on top of ``base``) on the validation set, into
    ``OUT/tune/<tag><i>/<model>/<recipe>``."""
    p = demo_paths(cfg)
    return {f"{tag}{i}/{m}": (evaluate_one, (cfg, m, recipe, 0, p["validation"], p["tune"] / f"{tag}{i}" / m /
                                             recipe, (*base, *pt)))
            for i, pt in enumerate(points) for m in models}  # fmt: skip


def _scored(jobs: dict, tag: str, points, models, score) -> list[dict]:
    """Each grid point's per-model means and its ``score`` (lower is better)."""
    out = []
    for i, pt in enumerate(points):
        per = {m: {k: jobs[f"{tag}{i}/{m}"]["result"][k] for k in ("human_cm", "object_cm")} for m in models}
        out.append({"overrides": list(pt), "models": per, "score": score(per)})
    return out


def stage_tune(cfg: DemoConfig) -> dict:
    """Choose the paper recipe's weights on the validation set (``OUT/tune.json``): every point of
    ``tune_grid`` with the paper recipe on both models of seed 0, scored by :data:`TUNE_CRITERION`; then, on
    top of the winner, every point of ``tune_silhouette_grid`` with the silhouette recipe on ours, scored by
    its object error. The test set is not rendered yet (:data:`STAGES`): nothing here can look at it."""
    p = demo_paths(cfg)
    val = p["validation"]
    if cfg.observations == "predicted":  # the network's correspondences beside the validation views
        correspondences_main(CorrespondencesTask(checkpoint=p["coords"], data=f"suite:{val}"))
    points, sil_points = parse_grid(cfg.tune_grid), parse_grid(cfg.tune_silhouette_grid)
    jobs = _tune_jobs(cfg, "p", points, MODELS, "paper")
    jobs = _run_with_bar(jobs, cfg, len(jobs), "run", "tune: paper recipe", len)
    scored = _scored(jobs, "p", points, MODELS,
                     lambda per: sum(v["human_cm"] + v["object_cm"] for v in per.values()) / len(per))  # fmt: skip
    chosen = min(scored, key=lambda s: s["score"])["overrides"]
    say(
        f"tune: {', '.join(chosen)} (score {min(s['score'] for s in scored):.2f} cm over {len(points)} points)"
    )
    sil_jobs = _tune_jobs(cfg, "s", sil_points, ("augmented",), "paper_silhouette", chosen)
    sil_jobs = _run_with_bar(sil_jobs, cfg, len(sil_jobs), "run", "tune: silhouette", len)
    sil_scored = _scored(sil_jobs, "s", sil_points, ("augmented",), lambda per: per["augmented"]["object_cm"])
    sil_chosen = min(sil_scored, key=lambda s: s["score"])["overrides"]
    ids = SuiteDataset(val).instance_ids()
    record = {
        "validation": {"root": str(val), "seed": cfg.val_seed, "first_instance": cfg.val_first_instance,
                       "instance_ids": ids, "views": jobs[f"p0/{MODELS[0]}"]["result"]["samples"]},
        "model_seed": model_seed(cfg, 0),
        "base": list(cfg.postopt_overrides),
        "criterion": TUNE_CRITERION,
        "grid": list(cfg.tune_grid),
        "points": scored,
        "chosen": chosen,
        "silhouette": {"grid": list(cfg.tune_silhouette_grid), "criterion": "ours' validation object Chamfer, cm",
                       "points": sil_scored, "chosen": sil_chosen},
    }  # fmt: skip
    atomic_write_json(p["tune_record"], record)
    return {"chosen": chosen, "silhouette_chosen": sil_chosen, "validation_instances": len(ids)}


def tuned_overrides(cfg: DemoConfig) -> tuple[str, ...]:
    """The tune stage's choice (``OUT/tune.json``): the paper recipe's weights, then the silhouette's."""
    record = read_json(demo_paths(cfg)["tune_record"])
    return (*record["chosen"], *record["silhouette"]["chosen"])


# --- stage 5: the predicted correspondences -------------------------------------------------------------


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


# --- stage 6: evaluation --------------------------------------------------------------------------------


def _metric(summary: dict, part: str) -> float | None:
    """Mean HOI-aligned Chamfer (cm) of ``part`` over all test views: the optimised result, else the mode."""
    table = summary["all"]
    stage = table.get("post") or table["init"]
    return stage["hoi"][part]["mean"]


def recipe_postopt_config(cfg: DemoConfig, recipe_name: str, tuned: tuple[str, ...] = ()):
    """The :class:`train.eval.postopt.PostOptConfig` of one of :data:`RECIPES` (None for ``none``): the recipe's
    YAML, then the demo's steps and (for the paper recipe and its ablations) ``postopt_overrides`` and the
    tune stage's ``tuned`` weights, then the recipe's own switches, so that an ablation's ``w_offset=0``
    survives the demo's weights. The release recipe keeps its own weights: the demo's were chosen for the
    paper recipe's terms."""

    recipe, silhouette, extra = RECIPES[recipe_name]
    if recipe == "none":
        return None
    chosen = (*cfg.postopt_overrides, *tuned) if recipe == "paper" else ()
    return postopt_config(recipe, silhouette, [f"steps={cfg.postopt_steps}", *chosen, *extra])


def evaluate_one(
    cfg: DemoConfig,
    name: str,
    recipe_name: str,
    seed: int = 0,
    data: Path | None = None,
    out: Path | None = None,
    tuned: tuple[str, ...] | None = None,
) -> dict:
    """Model ``name`` of training seed ``seed`` with one recipe on ``data`` (the captured test set), into
    ``out`` (``OUT/eval/seed<k>/<name>/<recipe>``; resumable from its ``samples.jsonl``), with the ``tuned``
    weights (the tune stage's choice); run in a single-threaded worker by :func:`stage_evaluate` and
    :func:`stage_tune`."""

    p = demo_paths(cfg)
    data = p["captured_test"] if data is None else Path(data)
    out = eval_folder(cfg, name, recipe_name, seed) if out is None else out
    tuned = tuned_overrides(cfg) if tuned is None else tuned
    model, run_cfg = load_model(run_folder(cfg, name, seed) / "checkpoints" / "last.pt")
    test_objects = {e.get("object") for e in SuiteDataset(data).entries.values()}
    if test_objects - set(model.object_names):
        raise ValueError(
            f"{data}: objects {sorted(test_objects - set(model.object_names))} have no training instance "
            f"(the latent space has {list(model.object_names)}); raise train_instances"
        )
    crop = run_cfg.data.crop
    recipe, silhouette, _ = RECIPES[recipe_name]
    predicted = cfg.observations == "predicted"
    ecfg = EvalConfig(
        recipe=recipe, silhouette=silhouette, observations=cfg.observations,
        keypoints="detect" if predicted else "files", postopt=recipe_postopt_config(cfg, recipe_name, tuned),
        batch_size=cfg.eval_batch, limit=cfg.eval_limit, crop_size=crop.size, crop_padding=crop.padding,
        release_normalisation=crop.release_normalisation, chamfer_samples=cfg.chamfer_samples,
    )  # fmt: skip
    summary = evaluate(model, data, ecfg, out=out)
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
    "offset_only_silhouette": 4.0,
    "release": 1.5,
    "paper": 1.0,
    "offset_only": 1.0,
    "2d3d_only": 1.0,
    "none": 0.1,
}


def _run_key(seed: int, model: str, recipe: str) -> str:
    return f"{seed_name(seed)}/{model}/{recipe}"


def stage_evaluate(cfg: DemoConfig) -> dict:
    """Every (seed, model, recipe) on the captured test set, with the observations ``cfg.observations``
    names and the tune stage's weights, one folder each: the runs on single-threaded processes
    (:mod:`hoi.jobs.processes`), two at a time, longest first."""
    runs = evaluation_runs(cfg)
    order = sorted(runs, key=lambda r: -RECIPE_COST.get(r[2], 1.0))
    jobs = _run_with_bar(
        {_run_key(*r): (evaluate_one, (cfg, r[1], r[2], r[0])) for r in order}, cfg, len(runs), "run",
        "evaluate", len,
    )  # fmt: skip
    for key, job in jobs.items():
        say(f"evaluate {key}: {job['result']['samples']} views in {job['seconds']:.0f} s")
    records = _job_records(jobs)
    return {_run_key(*r): {**records[_run_key(*r)], "seconds": records[_run_key(*r)]["worker"]["seconds"]}
            for r in runs}  # fmt: skip


# --- stage 7: report ------------------------------------------------------------------------------------


def observation_errors(records: dict) -> dict:
    """What the predicted observations' errors were: the detector's (one evaluation's, ours with the paper
    recipe: every run detects the same images) and the coordinate network's PnP pose error; {} when simulated."""
    out = {}
    detector = records.get("evaluate", {}).get(_run_key(0, "augmented", "paper"), {}).get("keypoint_detector")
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


def tune_table(tune: dict) -> ReportTable:
    """The tune stage's grid on the validation set, the chosen point marked."""
    rows = []
    for group, points, chosen in (("paper", tune["points"], tune["chosen"]),
                                  ("silhouette", tune["silhouette"]["points"], tune["silhouette"]["chosen"])):  # fmt: skip
        for pt in points:
            per = " · ".join(f"{m} {v['human_cm']:.2f}/{v['object_cm']:.2f}" for m, v in pt["models"].items())
            rows.append((group, ", ".join(pt["overrides"]), per, pt["score"], pt["overrides"] == chosen))
    return ReportTable(
        title=f"Tune stage: {tune['validation']['views']} validation views (seed {tune['validation']['seed']})",
        columns=("grid", "point", "SMPL/object cm per model", "score", "chosen"),
        rows=rows,
        caption=f"Paper points: {tune['criterion']}. Silhouette points: {tune['silhouette']['criterion']}.",
    )


def findings_table(comp: list[dict]) -> ReportTable:
    return ReportTable(
        title="Findings (mean HOI-aligned Chamfer on the captured test set, cm; lower is better)",
        columns=("comparison", "baseline", "ours", "ours − baseline [95 % interval]", "status",
                 "instances × seeds"),
        rows=[(c["name"], c["baseline"], c["ours"], interval_cell(c), c["status"],
               f"{c['n_instances']} × {c['n_seeds']}") for c in comp],
        caption="The interval resamples test instances (all views of one together) and training seeds; a "
                "finding holds when it lies below 0, is reversed when it lies above, else is not established.",
    )  # fmt: skip


def stage_report(cfg: DemoConfig, records: dict) -> dict:

    p = demo_paths(cfg)
    evaluations = records.get("evaluate", {})
    comp = comparisons(cfg)
    tune = read_json(p["tune_record"]) if p["tune_record"].is_file() else None
    recipes = ReportTable(
        title="Every (seed, model, recipe)",
        columns=("seed", "model", "recipe", "views", "SMPL", "Object", "s"),
        rows=[(*k.split("/"), v["samples"], v["human_cm"], v["object_cm"], v["seconds"])
              for k, v in evaluations.items()],
    )  # fmt: skip
    held = sum(c["holds"] for c in comp)
    notes = [
        f"{held} of {len(comp)} comparisons hold. Captured train: {records['render_train']['instances']} "
        f"instances × 4 rig views (path-traced); test: {records['render_test']['instances']} unseen instances "
        f"(seed {cfg.test_seed}, ids from {cfg.test_first_instance}); augmented: "
        f"{records['render_augmented']['views']} raster views of the train instances. Both models trained "
        f"{cfg.train_steps} steps (learning rate × 0.1 from step {round(cfg.lr_drop_at * cfg.train_steps)}), "
        f"{cfg.seeds} seed{'s' if cfg.seeds > 1 else ''} each.",
        *finding_lines(comp),
        setup_note(cfg, tune),
    ]
    logs = {
        f"{m} {seed_name(k)}": run_folder(cfg, m, k) / "log.jsonl" for k in range(cfg.seeds) for m in MODELS
    }
    curves = {name: curves_from_jsonl(log) for name, log in logs.items() if log.is_file()} or None
    # The histograms, per-object table and overlays: our model (seed 0) with the paper recipe, as the
    # evaluator's own report shows them (best / median / worst by the HOI-aligned object error).
    ours = eval_folder(cfg, "augmented", "paper", 0)
    rows = list(read_rows(ours / SAMPLES_FILE).values()) if (ours / SAMPLES_FILE).is_file() else []
    samples = report_samples(rows)
    picks = pick_best_median_worst(samples) if samples else []
    overlays, meshes = overlays_and_meshes(ours, picks)
    tables = [
        findings_table(comp),
        recipes,
        *([tune_table(tune)] if tune else []),
        *observation_tables(records),
        *([eval_tables(rows, model="augmented / paper, seed 0")] if rows else []),
    ]
    html, md = write_report(p["out"], title="StackFLOW demo", tables=tables, samples=samples, curves=curves,
                            overlays=overlays, meshes=meshes or None, notes=notes)  # fmt: skip
    return {"report": str(html), "report_md": str(md), "comparisons": comp,
            "observations": {"kind": cfg.observations, **observation_errors(records)}}  # fmt: skip
