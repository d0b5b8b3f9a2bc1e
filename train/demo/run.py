"""``invoke demo``: the main job end to end on the embedded stand-in for BEHAVE.

The paper trains on real captures (BEHAVE: four fixed Kinects) plus free-viewport renders of the same
instances. The demo rebuilds that structure from synthetic instances only:

* **captured** sets: the fixed 4-camera rig (:mod:`render.rig`), path-traced, so these images look unlike
  the raster augmentation, as real photos do. Train instances have ids ``0 … n_train-1`` and seed
  ``train_seed``; test instances ids from ``test_first_instance`` on and seed ``test_seed`` (no id, no
  per-instance seed and no camera draw in common);
* **augmented** set: free-viewport raster renders (``--source dataset``) of the captured TRAIN folder only.

Stages (:data:`STAGES`), each skipped when its marker ``OUT/stages/<name>.json`` exists, and each resumable
inside (the renderer skips finished instances, the trainer resumes from ``last.pt``, the evaluator from
``samples.jsonl``), so a re-run after a kill continues where it stopped:

1. ``render_train``, ``render_test``, ``render_augmented``;
2. ``latent``: the latent spaces from the captured train instances (ids recorded in ``OUT/latent.json``);
3. ``train``: two models, same steps, captured only vs captured + augmented (the release's per-sample
   replacement, ``aug_ratio``), side by side on one thread each (:mod:`hoi.jobs.processes`: bit-reproducible);
4. ``evaluate``: both models on the captured test set with simulated observations, per recipe
   (:data:`RECIPES`), the runs again on single-threaded workers;
5. ``report``: ``OUT/report.html`` (the evaluator's report, summary on top) and ``OUT/results.json``.

``OUT/demo_config.json`` records the settings; a re-run with other settings stops, naming the keys.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from tqdm.auto import tqdm

from hoi.body import build_body_model
from hoi.cli import add_flags, exit_status, option_flags, parse_flags
from hoi.config import (
    Check,
    ConfigError,
    NonNegativeInt,
    PositiveInt,
    Seed,
    config_to_dict,
    flag_overrides,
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
from train.eval.checkpoint import load_model
from train.eval.evaluate import EvalConfig, evaluate, postopt_config
from train.eval.report import eval_tables, overlays_and_meshes, report_samples
from train.eval.results import SAMPLES_FILE, read_rows
from train.fit.run import train_main
from train.fit.run_dir import RunDir
from train.report.page import ReportTable, curves_from_jsonl, pick_best_median_worst, write_report

__all__ = [
    "COMPARISONS",
    "DEMO_FLAGS",
    "RECIPES",
    "STAGES",
    "DemoConfig",
    "DemoTask",
    "demo_config",
    "demo_paths",
    "load_demo_config",
    "run_demo",
]

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "demo"

# name -> (evaluator recipe, silhouette, post-optimisation overrides). Keypoints (L_J) stay on in every
# optimised recipe; "offset only" drops L_coor, "2D–3D only" drops L_HO-offset (the paper's Table 4).
RECIPES: dict[str, tuple[str, bool, tuple[str, ...]]] = {
    "none": ("none", False, ()),
    "offset_only": ("paper", False, ("w_coor=0",)),
    "2d3d_only": ("paper", False, ("w_offset=0",)),
    "paper": ("paper", False, ()),
    "paper_silhouette": ("paper", True, ()),
    "release": ("release", False, ()),
}
MODELS = ("captured", "augmented")  # captured only (baseline) vs captured + augmented (ours)
# The recipes each model is evaluated with: the baseline model needs the paper recipe (Table 5) and the
# network mode (the same comparison before post-optimisation).
MODEL_RECIPES = {"captured": ("none", "paper"), "augmented": tuple(RECIPES)}
# name -> (metric part, (baseline model, recipe), (ours model, recipe)); lower is better.
COMPARISONS: dict[str, tuple[str, tuple[str, str], tuple[str, str]]] = {
    "postopt_vs_none_smpl": ("human", ("augmented", "none"), ("augmented", "paper")),
    "postopt_vs_none_object": ("object", ("augmented", "none"), ("augmented", "paper")),
    "both_vs_offset_only": ("object", ("augmented", "offset_only"), ("augmented", "paper")),
    "both_vs_2d3d_only": ("object", ("augmented", "2d3d_only"), ("augmented", "paper")),
    "augmented_vs_real_only_smpl": ("human", ("captured", "paper"), ("augmented", "paper")),
    "augmented_vs_real_only_object": ("object", ("captured", "paper"), ("augmented", "paper")),
    "silhouette_vs_paper_object": ("object", ("augmented", "paper"), ("augmented", "paper_silhouette")),
    # Beyond the list: Table 5 at the network mode, before the post-optimisation pulls both models
    # towards what the observations say.
    "augmented_vs_real_only_smpl_mode": ("human", ("captured", "none"), ("augmented", "none")),
    "augmented_vs_real_only_object_mode": ("object", ("captured", "none"), ("augmented", "none")),
}
STAGES = (
    "render_train",
    "render_test",
    "render_augmented",
    "latent",
    "train",
    "evaluate",
    "report",
)


def _side_ok(r) -> bool:
    return len(r) == 2 and all(16 <= int(x) <= 4096 for x in r)


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo (``configs/demo/full.yaml``, ``configs/demo/quick.yaml``)."""

    out: Path = Path("runs/demo")
    body: str = "anny"
    # captured sets: the fixed rig, path-traced
    train_instances: PositiveInt = 40
    test_instances: PositiveInt = 16
    train_seed: Seed = 1
    test_seed: Seed = 2
    test_first_instance: NonNegativeInt = 500_000  # test ids start here; train ids are 0 … n_train-1
    # objects of both captured sets (render.synthetic); few, so each gets enough train instances
    objects: tuple[str, ...] = ("boxsmall", "basketball", "chair")
    # every (interaction, object) pair equally often in each captured set (render.synthetic ``balanced``):
    # drawn at random, 12 test instances held 4 lift_overhead and no sit, against 4 and 8 of 40 in training
    balanced: bool = True
    resolution: Annotated[tuple[int, int], Check(_side_ok, "two sides in 16..4096")] = (512, 384)
    pathtrace_spp: PositiveInt = 16
    # augmented set: free-viewport raster renders of the captured train instances
    aug_views: PositiveInt = 12
    aug_seed: Seed = 3
    render_workers: PositiveInt = 2
    latent_k: PositiveInt = 32
    # training: the same steps for both models (the base run config, then these, then train_overrides)
    train_config: Path = CONFIG_DIR / "train.yaml"
    train_steps: PositiveInt = 900
    aug_ratio: float = 0.5
    train_overrides: tuple[str, ...] = ()
    # evaluation on the captured test set
    eval_limit: PositiveInt | None = None  # test views per recipe; None = all
    eval_batch: PositiveInt = 64
    postopt_steps: PositiveInt = 150  # per stage, every optimised recipe
    # chosen on a validation set (setup_note; configs/demo/full.yaml)
    postopt_overrides: tuple[str, ...] = ("lr=0.05", "w_offset=100", "w_keypoints=3", "w_silhouette=100")
    chamfer_samples: PositiveInt = 5000
    progress: bool = True


def load_demo_config(quick: bool = False, overrides=(), path: str | Path | None = None) -> DemoConfig:
    """``configs/demo/quick.yaml`` or ``full.yaml`` (or ``path``), then ``key=value`` overrides."""
    path = path if path is not None else CONFIG_DIR / ("quick.yaml" if quick else "full.yaml")
    return load_config(DemoConfig, path, overrides)


def demo_paths(cfg: DemoConfig) -> dict[str, Path]:
    """Every folder and file the stages write, under ``cfg.out``."""
    out = Path(cfg.out)
    return {
        "out": out,
        "stages": out / "stages",
        "captured_train": out / "data" / "captured_train",
        "captured_test": out / "data" / "captured_test",
        "augmented": out / "data" / "augmented",
        "latent": out / "latent.safetensors",
        "latent_record": out / "latent.json",
        "runs": out / "train",
        "eval": out / "eval",
        "report": out / "report.html",
        "results": out / "results.json",
    }


def _say(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# --- stage 1: data ----------------------------------------------------------------------------------------


def _render_config(cfg: DemoConfig, which: str):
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

    rcfg = _render_config(cfg, which)
    summary = render_dataset(rcfg, progress=cfg.progress)
    ids = SuiteDataset(rcfg.out).instance_ids()
    atomic_write_json(Path(rcfg.out) / "split.json", {"train": ids if split == "train" else [],
                                                      "test": ids if split == "test" else []})  # fmt: skip
    if summary.get("warning"):
        _say(f"{which}: {summary['warning']}")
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
        _say(f"train {name}: resuming from {RunDir(run).last_checkpoint}")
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


def _run_with_bar(jobs: dict, cfg: DemoConfig, total: int, unit: str, desc: str, done: Callable) -> dict:
    """:func:`hoi.jobs.processes.run_jobs` under one progress bar of ``total`` ``unit``; ``done(finished_names)``
    says how many are done so far (the workers show no bars of their own)."""

    bar = tqdm(total=total, unit=unit, desc=desc, dynamic_ncols=True, leave=False, disable=not cfg.progress)
    try:
        return run_jobs(jobs, poll=lambda finished: bar.update(done(finished) - bar.n))
    finally:
        bar.close()


def _job_records(jobs: dict) -> dict:
    """:func:`hoi.jobs.processes.run_jobs`' records, flattened: the result plus its worker's cost."""
    return {k: {**v["result"], "worker": {n: v[n] for n in ("seconds", "cpu_s", "peak_rss_mb", "threads")}}
            for k, v in jobs.items()}  # fmt: skip


def stage_train(cfg: DemoConfig) -> dict:
    """Both models side by side, each on one core with one thread (:mod:`hoi.jobs.processes`: same bytes every
    run, and more steps per second than one process with two threads); one progress bar for both."""

    logs = [RunDir(demo_paths(cfg)["runs"] / name).log for name in MODELS]
    jobs = _run_with_bar(
        {name: (train_one, (cfg, name)) for name in MODELS}, cfg, len(MODELS) * cfg.train_steps, "step",
        "train both models", lambda _finished: sum(_logged_step(log) for log in logs),
    )  # fmt: skip
    for name, job in jobs.items():
        _say(
            f"train {name}: {job['result']['steps']} steps in {job['seconds']:.0f} s on {job['threads']} thread"
        )
    return _job_records(jobs)


# --- stage 4: evaluation --------------------------------------------------------------------------------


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
    ecfg = EvalConfig(
        recipe=recipe, silhouette=silhouette, observations="simulated", postopt=recipe_postopt_config(cfg, recipe_name),
        batch_size=cfg.eval_batch, limit=cfg.eval_limit, crop_size=crop.size, crop_padding=crop.padding,
        release_normalisation=crop.release_normalisation, chamfer_samples=cfg.chamfer_samples,
    )  # fmt: skip
    summary = evaluate(model, p["captured_test"], ecfg, out=p["eval"] / name / recipe_name)
    return {
        "samples": summary["samples"],
        "human_cm": _metric(summary, "human"),
        "object_cm": _metric(summary, "object"),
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
    """Each model on the captured test set, simulated observations, one folder per (model, recipe): the
    runs on single-threaded processes (:mod:`hoi.jobs.processes`), two at a time, longest first."""
    runs = sorted(
        ((n, r) for n in MODELS for r in MODEL_RECIPES[n]), key=lambda nr: -RECIPE_COST.get(nr[1], 1.0)
    )
    jobs = _run_with_bar(
        {f"{n}/{r}": (evaluate_one, (cfg, n, r)) for n, r in runs}, cfg, len(runs), "run", "evaluate", len
    )
    for key, job in jobs.items():
        _say(f"evaluate {key}: {job['result']['samples']} views in {job['seconds']:.0f} s")
    records = _job_records(jobs)  # model-major again, as the report's table lists them
    return {f"{n}/{r}": {**records[f"{n}/{r}"], "seconds": records[f"{n}/{r}"]["worker"]["seconds"]}
            for n in MODELS for r in MODEL_RECIPES[n]}  # fmt: skip


# --- stage 5: report ------------------------------------------------------------------------------------


def comparisons(evaluations: dict) -> list[dict]:
    """The issue's comparisons from the ``evaluate`` stage's record; ``holds`` = ours < baseline."""
    rows = []
    for name, (part, base, ours) in COMPARISONS.items():
        b = evaluations.get("/".join(base), {}).get(f"{part}_cm")
        o = evaluations.get("/".join(ours), {}).get(f"{part}_cm")
        holds = b is not None and o is not None and o < b
        rows.append({"name": name, "metric": f"{part} Chamfer, HOI aligned, cm ({'/'.join(ours)} vs "
                     f"{'/'.join(base)})", "baseline": b, "ours": o, "holds": bool(holds)})  # fmt: skip
    return rows


def paired_difference(base_rows: dict, ours_rows: dict, part: str) -> dict | None:
    """Per test view, ours − baseline of the HOI-aligned ``part`` Chamfer (cm) at each run's reported stage
    (after post-optimisation, else the network mode): ``{"mean", "se", "n", "ours_better"}`` over the views
    both runs hold with finite values (``se`` None for one view), or None without any. The means of a
    comparison can differ by less than the views' spread; this says by how many standard errors."""

    def value(row: dict) -> float:
        return float((row.get("post") or row["init"])["hoi"][part])

    keys = sorted(set(base_rows) & set(ours_rows))
    d = [x for x in (value(ours_rows[k]) - value(base_rows[k]) for k in keys) if math.isfinite(x)]
    if not d:
        return None
    mean = sum(d) / len(d)
    se = math.sqrt(sum((x - mean) ** 2 for x in d) / (len(d) - 1) / len(d)) if len(d) > 1 else None
    return {"mean": mean, "se": se, "n": len(d), "ours_better": sum(x < 0 for x in d) / len(d)}


def with_paired_differences(comp: list[dict], eval_dir: Path) -> list[dict]:
    """Each comparison with its ``paired`` difference (:func:`paired_difference`) from the runs' rows."""

    out = []
    for c in comp:
        part, base, ours = COMPARISONS[c["name"]]
        rows = [read_rows(eval_dir / model / recipe / SAMPLES_FILE) for model, recipe in (base, ours)]
        out.append({**c, "paired": paired_difference(*rows, part)})
    return out


def setup_note(cfg: DemoConfig) -> str:
    """How the evaluation settings were chosen (README "The demo")."""
    return (
        f"Post-optimisation: configs/eval/<recipe>.yaml (the paper's weights) with steps={cfg.postopt_steps} per "
        f"stage and {', '.join(cfg.postopt_overrides) or 'nothing'} on top, for every optimised recipe (the "
        "ablations switch terms off from the same weights; the release recipe keeps its own). The paper runs "
        "2 × 300 steps at lr 0.01 with λ_HO-offset 1 and λ_J 0.1; the demo's schedule, learning rate and the "
        "offset, keypoint and silhouette weights were chosen on a balanced validation set rendered with its own "
        "seed and ids (seed 4, ids from 400000) with the demo's two models, never on this test set."
    )


def finding_lines(comp: list[dict]) -> list[str]:
    """One sentence per comparison: the two means, the change in per cent, and whether it holds."""
    out = []
    for c in comp:
        b, o = c["baseline"], c["ours"]
        if b is None or o is None:
            out.append(f"{c['name']}: not measured ({c['metric']}).")
            continue
        change = 100.0 * (o - b) / b if b else float("nan")
        verdict = "holds" if c["holds"] else "does NOT hold"
        pd = c.get("paired")
        paired = (f"; per view {_paired_cell(pd)} cm (mean ± standard error over {pd['n']} views, "
                  f"ours lower in {100 * pd['ours_better']:.0f} %)") if pd else ""  # fmt: skip
        out.append(f"{c['name']} {verdict}: {b:.2f} → {o:.2f} cm ({change:+.1f} %{paired}), {c['metric']}.")
    return out


def _paired_cell(pd: dict | None) -> str:
    if not pd:
        return "–"
    return f"{pd['mean']:+.2f} ± {pd['se']:.2f}" if pd["se"] is not None else f"{pd['mean']:+.2f}"


def stage_report(cfg: DemoConfig, records: dict) -> dict:

    p = demo_paths(cfg)
    evaluations = records.get("evaluate", {})
    comp = with_paired_differences(comparisons(evaluations), p["eval"])
    table = ReportTable(
        title="Findings (mean HOI-aligned Chamfer on the captured test set, cm; lower is better)",
        columns=("comparison", "baseline", "ours", "holds", "ours − baseline per view (± s.e.)"),
        rows=[(c["name"], c["baseline"], c["ours"], c["holds"], _paired_cell(c.get("paired"))) for c in comp],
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
    ours = p["eval"] / "augmented" / "paper"
    rows = list(read_rows(ours / SAMPLES_FILE).values()) if (ours / SAMPLES_FILE).is_file() else []
    samples = report_samples(rows)
    picks = pick_best_median_worst(samples) if samples else []
    overlays, meshes = overlays_and_meshes(ours, picks)
    tables = [table, recipes, *([eval_tables(rows, model="augmented / paper")] if rows else [])]
    html, md = write_report(p["out"], title="StackFLOW demo", tables=tables, samples=samples, curves=curves,
                            overlays=overlays, meshes=meshes or None, notes=notes)  # fmt: skip
    return {"report": str(html), "report_md": str(md), "comparisons": comp}


# --- the run ----------------------------------------------------------------------------------------------


def _peak_rss_mb() -> float:
    """Largest resident set of this process or any finished child (Linux: ru_maxrss in KiB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children: a load-independent cost."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _check_settings(cfg: DemoConfig, path: Path) -> None:
    """A folder started with other settings is not continued (its stages would mix two configs)."""
    want = json.loads(json.dumps(config_to_dict(cfg), default=str))
    want.pop("progress", None)
    if path.is_file():
        have = read_json(path)
        diff = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
        if diff:
            raise ConfigError(
                f"{path}: {cfg.out} holds a demo run with other settings ({', '.join(diff)}); "
                "use another out= or delete the folder"
            )
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, want)


STAGE_FUNCTIONS: dict[str, Callable[[DemoConfig], dict]] = {
    "render_train": stage_render_train,
    "render_test": stage_render_test,
    "render_augmented": stage_render_augmented,
    "latent": stage_latent,
    "train": stage_train,
    "evaluate": stage_evaluate,
}


def run_demo(cfg: DemoConfig, *, stages: tuple[str, ...] = STAGES) -> dict:
    """Run (or resume) the demo's ``stages`` (all by default, in order); returns ``results.json``'s content
    (with the stages' records) when the report stage ran, else the stages' records."""
    unknown = set(stages) - set(STAGES)
    if unknown:
        raise ValueError(f"stages: unknown {sorted(unknown)}; choose from {list(STAGES)}")
    p = demo_paths(cfg)
    _check_settings(cfg, p["out"] / "demo_config.json")
    p["stages"].mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    records: dict = {}
    timings: dict = {}
    markers: dict = {}  # each stage's marker record, as on disk
    for i, name in enumerate(STAGES):
        marker = p["stages"] / f"{name}.json"
        if marker.is_file():
            rec = markers[name] = read_json(marker)
            records[name], timings[name] = rec["result"], rec["seconds"]
            if name in stages:
                _say(f"stage {i + 1}/{len(STAGES)} {name}: done already ({rec['seconds']:.0f} s), skipped")
            continue
        if name not in stages:
            continue
        _say(f"stage {i + 1}/{len(STAGES)} {name} …")
        t0, c0 = time.perf_counter(), _cpu_s()
        if name == "report":
            result = stage_report(cfg, records)
        else:
            result = STAGE_FUNCTIONS[name](cfg)
        seconds, cpu = time.perf_counter() - t0, _cpu_s() - c0
        records[name], timings[name] = result, seconds
        rec = markers[name] = {
            "result": result,
            "seconds": seconds,
            "cpu_s": cpu,
            "peak_rss_mb": _peak_rss_mb(),
        }
        atomic_write_json(marker, rec)
        load = os.getloadavg()[0]
        _say(
            f"stage {name}: {seconds:.1f} s wall, {cpu:.1f} s CPU, load {load:.1f}, peak RSS {_peak_rss_mb():.0f} MB"
        )
    if "report" not in records:
        return {"stages": records, "stage_seconds": timings}
    results = {
        "comparisons": records["report"]["comparisons"],
        "wall_s": sum(timings.values()),  # every stage's own time, over resumed runs too
        "peak_rss_mb": max([_peak_rss_mb()] + [markers[n]["peak_rss_mb"] for n in timings]),
        "stage_seconds": timings,
        "stage_cpu_s": {n: markers[n].get("cpu_s") for n in timings},
        "this_run_s": time.perf_counter() - t_start,
    }
    atomic_write_json(p["results"], results)
    _print_table(results)
    return results


def _print_table(results: dict) -> None:
    print(f"{'comparison':34s} {'baseline':>9s} {'ours':>9s}  holds  ours − baseline per view (± s.e.)")
    for c in results["comparisons"]:
        fmt = lambda x: "–" if x is None else f"{x:9.2f}"  # noqa: E731
        print(
            f"{c['name']:34s} {fmt(c['baseline']):>9s} {fmt(c['ours']):>9s}  {'yes' if c['holds'] else 'NO ':5s}"
            f"  {_paired_cell(c.get('paired'))}"
        )
    print(f"wall {results['wall_s']:.0f} s, peak RSS {results['peak_rss_mb']:.0f} MB")


@dataclass(frozen=True)
class DemoTask:
    """``invoke demo`` / ``python -m train.demo``: the sizes, the output folder, ``--set`` overrides of the
    DemoConfig (:func:`demo_config`)."""

    # the smoke-test sizes (configs/demo/quick.yaml, about a minute): every stage runs, every file is written
    quick: bool = False
    out: Path | None = None  # output folder (default runs/demo, or runs/demo-quick with --quick)
    overrides: tuple[str, ...] = ()  # key=value override of any DemoConfig field (configs/demo/full.yaml)


DEMO_FLAGS = option_flags(DemoTask, set_target="overrides")


def demo_config(task: DemoTask) -> DemoConfig:
    """The sizes file, then the overrides, then ``--out``."""
    out = flag_overrides(DemoConfig, {"out": task.out}) if task.out is not None else []
    return load_demo_config(task.quick, [*task.overrides, *out])


def main(argv=None) -> int:
    """``python -m train.demo``, with the flags of ``invoke demo``."""
    parser = add_flags(
        argparse.ArgumentParser(prog="python -m train.demo", description=__doc__.split("\n")[0]), DEMO_FLAGS
    )
    args = parse_flags(parser, argv)
    return exit_status(lambda: run_demo(demo_config(DEMO_FLAGS.from_namespace(args))), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
