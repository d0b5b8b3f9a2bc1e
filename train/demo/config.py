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
    "load_demo_config",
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
    "release": ("release", False, ()),
}


MODELS = ("captured", "augmented")  # captured only (baseline) vs captured + augmented (ours)


# The recipes each model is evaluated with: the baseline model needs the paper recipe (Table 5) and the
# network mode (the same comparison before post-optimisation).
MODEL_RECIPES = {"captured": ("none", "paper"), "augmented": tuple(RECIPES)}


STAGES = (
    "render_train",
    "render_test",
    "render_augmented",
    "latent",
    "train",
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
        "runs": out / "train",
        "coords": out / "coords",  # the coordinate network's run folder
        "coords_errors": out / "coords_errors.json",  # its pose error on the captured test set
        "eval": out / "eval",
        "report": out / "report.html",
        "results": out / "results.json",
    }


def eval_folder(cfg: DemoConfig, model: str, recipe: str) -> Path:
    """``OUT/eval/<model>/<recipe>``: one (model, recipe) evaluation."""
    return demo_paths(cfg)["eval"] / model / recipe


def stage_outputs(cfg: DemoConfig, name: str) -> list[Path]:
    """The files stage ``name`` leaves when it has finished: its marker is trusted only while they are all
    there (a deleted output makes the stage run again, resuming from whatever is left of it)."""
    p = demo_paths(cfg)
    return {
        "render_train": [p["captured_train"] / "manifest.jsonl"],
        "render_test": [p["captured_test"] / "manifest.jsonl"],
        "render_augmented": [p["augmented"] / "manifest.jsonl"],
        "latent": [p["latent"], p["latent_record"]],
        "train": [p["runs"] / model / "checkpoints" / "last.pt" for model in MODELS]
        + ([p["coords"] / "checkpoints" / "last.pt"] if cfg.observations == "predicted" else []),
        "correspondences": [p["coords_errors"]] if cfg.observations == "predicted" else [],
        "evaluate": [
            eval_folder(cfg, m, r) / "summary.json" for m, recipes in MODEL_RECIPES.items() for r in recipes
        ],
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
    overrides: tuple[str, ...] = ()  # key=value override of any DemoConfig field (configs/demo/full.yaml)


DEMO_FLAGS = option_flags(DemoTask, set_target="overrides")


def demo_config(task: DemoTask) -> DemoConfig:
    """The sizes file, then the overrides, then ``--out``."""
    out = flag_overrides(DemoConfig, {"out": task.out}) if task.out is not None else []
    return load_demo_config(task.quick, [*task.overrides, *out])
