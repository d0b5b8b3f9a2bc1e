"""The demo's settings (:class:`DemoConfig`, ``configs/demo/*.yaml``), its recipes and stages, its output
paths, and the flags of ``invoke demo`` / ``python -m train.demo`` (:class:`DemoTask`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from hoi.cli import option_flags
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
from hoi.io.atomic import atomic_write_json
from hoi.io.bounds import read_json

__all__ = [
    "CONFIG_DIR",
    "COORDS_CONFIG",
    "DEMO_FLAGS",
    "MODELS",
    "MODEL_RECIPES",
    "RECIPES",
    "STAGES",
    "DemoConfig",
    "DemoTask",
    "check_settings",
    "demo_config",
    "demo_paths",
    "eval_folder",
    "evaluation_runs",
    "load_demo_config",
    "parse_grid",
    "run_folder",
    "seed_name",
]

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "demo"
COORDS_CONFIG = (
    CONFIG_DIR.parent / "coords" / "demo.yaml"
)  # the object-coordinate network on the demo's renders


# name -> (evaluator recipe, silhouette, post-optimisation overrides). Keypoints (L_J) stay on in every
# optimised recipe; "offset only" drops L_coor, "2D–3D only" drops L_HO-offset (the paper's Table 4).
RECIPES: dict[str, tuple[str, bool, tuple[str, ...]]] = {
    "none": ("none", False, ()),
    "offset_only": ("paper", False, ("w_coor=0",)),
    "2d3d_only": ("paper", False, ("w_offset=0",)),
    "paper": ("paper", False, ()),
    "paper_silhouette": ("paper", True, ()),
    # the regime a mask term is for: no 2D–3D correspondences, only keypoints, the offset prior and the mask
    "offset_only_silhouette": ("paper", True, ("w_coor=0",)),
    "release": ("release", False, ()),
}


MODELS = ("captured", "augmented")  # captured only (baseline) vs captured + augmented (ours)


# The recipes each model is evaluated with: the baseline model needs the paper recipe (Table 5) and the
# network mode (the same comparison before post-optimisation).
MODEL_RECIPES = {"captured": ("none", "paper"), "augmented": tuple(RECIPES)}


# The test set is rendered only after the tuning stage has chosen the post-optimisation weights on the
# validation set: while tuning there is no test set to look at.
STAGES = (
    "render_train",
    "render_augmented",
    "render_validation",
    "latent",
    "train",
    "tune",
    "render_test",
    "correspondences",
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
    test_instances: PositiveInt = 24
    train_seed: Seed = 1
    test_seed: Seed = 2
    test_first_instance: NonNegativeInt = 500_000  # test ids start here; train ids are 0 … n_train-1
    # the validation set the tune stage chooses the post-optimisation weights on: own seed, own ids
    val_instances: PositiveInt = 16
    val_seed: Seed = 4
    val_first_instance: NonNegativeInt = 400_000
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
    # the learning rate × lr_drop_factor (configs/demo/train.yaml) from this fraction of train_steps on
    lr_drop_at: Annotated[float, Check(lambda x: 0.0 < x <= 1.0, "in (0, 1]")] = 0.8
    aug_ratio: float = 0.5
    # training seeds per model: seed k (0 … seeds-1) sets the trainer's and the data order's seed to
    # sample_seed(model_seed, k); every seed of both models is evaluated with every recipe
    seeds: PositiveInt = 1
    model_seed: Seed = 7
    train_overrides: tuple[str, ...] = ()
    # evaluation on the captured test set
    eval_limit: PositiveInt | None = None  # test views per recipe; None = all
    eval_batch: PositiveInt = 64
    postopt_steps: PositiveInt = 150  # per stage, every optimised recipe
    # the fixed part of the paper recipe's weights, under the tune stage's choice (configs/demo/full.yaml)
    postopt_overrides: tuple[str, ...] = ("lr=0.05", "w_keypoints=3")
    # the tune stage's grids, "key=v1,v2,…" each: every combination of tune_grid with the paper recipe, on both
    # models (seed 0) on the validation set; then tune_silhouette_grid with the silhouette recipe on ours
    tune_grid: tuple[str, ...] = ("w_coor=0.1,0.3,1", "w_offset=30,100")
    tune_silhouette_grid: tuple[str, ...] = ("w_silhouette=30,100,300",)
    # the findings' bootstrap (train.eval.intervals): resamples of test instances and seeds
    bootstrap_samples: PositiveInt = 10_000
    chamfer_samples: PositiveInt = 5000
    # what the post-optimisation fits: predicted (the detector's keypoints and the coordinate network's
    # correspondences, its network trained beside the two models, with simulated masks) | simulated (rendered GT)
    observations: Literal["predicted", "simulated"] = "predicted"
    coords_config: Path = COORDS_CONFIG  # train-coords config of the coordinate network
    coords_overrides: tuple[str, ...] = ()  # key=value on top of it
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
        "validation": out / "data" / "validation",
        "runs": out / "train",
        "tune": out / "tune",  # one evaluation folder per grid point
        "tune_record": out / "tune.json",  # the grid, the validation set, the scores and the chosen weights
        "coords": out / "coords",  # the coordinate network's run folder
        "coords_errors": out / "coords_errors.json",  # its pose error on the captured test set
        "eval": out / "eval",
        "report": out / "report.html",
        "results": out / "results.json",
    }


def seed_name(k: int) -> str:
    """The folder of training seed ``k`` (0-based) under ``OUT/train`` and ``OUT/eval``."""
    return f"seed{k}"


def run_folder(cfg: DemoConfig, model: str, seed: int = 0) -> Path:
    """``OUT/train/seed<k>/<model>``: one trainer run."""
    return demo_paths(cfg)["runs"] / seed_name(seed) / model


def eval_folder(cfg: DemoConfig, model: str, recipe: str, seed: int = 0) -> Path:
    """``OUT/eval/seed<k>/<model>/<recipe>``: one (seed, model, recipe) evaluation."""
    return demo_paths(cfg)["eval"] / seed_name(seed) / model / recipe


def evaluation_runs(cfg: DemoConfig) -> list[tuple[int, str, str]]:
    """Every (seed, model, recipe) the evaluate stage runs."""
    return [(k, m, r) for k in range(cfg.seeds) for m in MODELS for r in MODEL_RECIPES[m]]


def parse_grid(grid: tuple[str, ...]) -> list[tuple[str, ...]]:
    """``("a=1,2", "b=3")`` → ``[("a=1", "b=3"), ("a=2", "b=3")]``: every combination, first key slowest."""
    points: list[tuple[str, ...]] = [()]
    for item in grid:
        key, sep, values = item.partition("=")
        if not sep or not key or not values:
            raise ConfigError(f"tune grid: {item!r} is not key=v1,v2,…")
        points = [(*pt, f"{key}={v.strip()}") for pt in points for v in values.split(",")]
    return points


def stage_outputs(cfg: DemoConfig, name: str) -> list[Path]:
    """The files stage ``name`` leaves when it has finished: its marker is trusted only while they are all
    there (a deleted output makes the stage run again, resuming from whatever is left of it)."""
    p = demo_paths(cfg)
    return {
        "render_train": [p["captured_train"] / "manifest.jsonl"],
        "render_test": [p["captured_test"] / "manifest.jsonl"],
        "render_augmented": [p["augmented"] / "manifest.jsonl"],
        "latent": [p["latent"], p["latent_record"]],
        "render_validation": [p["validation"] / "manifest.jsonl"],
        "train": [run_folder(cfg, m, k) / "checkpoints" / "last.pt" for k in range(cfg.seeds) for m in MODELS]
        + ([p["coords"] / "checkpoints" / "last.pt"] if cfg.observations == "predicted" else []),
        "tune": [p["tune_record"]],
        "correspondences": [p["coords_errors"]] if cfg.observations == "predicted" else [],
        "evaluate": [eval_folder(cfg, m, r, k) / "summary.json" for k, m, r in evaluation_runs(cfg)],
        "report": [p["report"], p["results"]],
    }[name]


def check_settings(cfg: DemoConfig, path: Path) -> None:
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


@dataclass(frozen=True)
class DemoTask:
    """``invoke demo`` / ``python -m train.demo``: the sizes, the output folder, ``--set`` overrides of the
    DemoConfig (:func:`demo_config`)."""

    # the smoke-test sizes (configs/demo/quick.yaml, about a minute): every stage runs, every file is written
    quick: bool = False
    out: Path | None = None  # output folder (default runs/demo, or runs/demo-quick with --quick)
    # training seeds per model (default: the sizes file's, 1); the findings' intervals resample them
    seeds: int | None = None
    overrides: tuple[str, ...] = ()  # key=value override of any DemoConfig field (configs/demo/full.yaml)


DEMO_FLAGS = option_flags(DemoTask, set_target="overrides")


def demo_config(task: DemoTask) -> DemoConfig:
    """The sizes file, then the overrides, then ``--out``."""
    flags = {k: v for k, v in (("out", task.out), ("seeds", task.seeds)) if v is not None}
    return load_demo_config(task.quick, [*task.overrides, *flag_overrides(DemoConfig, flags)])
