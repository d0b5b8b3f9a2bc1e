"""Tasks of the suite (``invoke --list``; ``./run TASK`` prepares the machine first).

Each task reads top to bottom as its stages; the work itself lives in ``hoi/``, ``render/``,
``train/`` and ``bench/``.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import invoke

from hoi.latent_build import LatentBuildConfig

# Long flags only: invoke's automatic short flags gave `render` a `-h` (for --shard) that shadowed help.
_invoke_task = functools.partial(invoke.task, auto_shortflags=False)

ROOT = Path(__file__).resolve().parent
DEBUG_ENV = "STACKFLOW_DEBUG"
DEBUG_HELP = f"on an error, show the Python traceback (also: {DEBUG_ENV}=1)"

# Errors a user can fix from the message alone; anything else is a bug and says so.
_USER_ERRORS = (ValueError, OSError, RuntimeError)


def error_line(err: BaseException) -> str:
    """``error: <file or key>: <what is wrong>; <what to do>`` on one line."""
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        text = f"{err.filename}: {err.strerror}"
    elif isinstance(err, SystemExit):
        text = str(err.code)
    elif isinstance(err, KeyboardInterrupt):
        text = "interrupted; rerun the same command to resume where it stopped"
    elif isinstance(err, MemoryError):
        text = "out of memory; use smaller sizes (resolution, instances, workers)"
    elif isinstance(err, KeyError) and err.args and isinstance(err.args[0], str) and " " in err.args[0]:
        text = err.args[0]  # a KeyError raised with a message (``KeyError("file: instance 'x' ...")``)
    elif isinstance(err, _USER_ERRORS) and str(err):
        text = str(err)
    else:
        text = f"internal error ({type(err).__name__}: {err}); rerun with --debug and report the traceback"
    return "error: " + " ".join(text.split())


def _debugging(flag: bool) -> bool:
    return bool(flag) or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0", "false", "no")


def reports_errors(body: Callable) -> Callable:
    """Give a task body the suite's error style and a ``--debug`` flag.

    Any exception becomes one line on stderr (:func:`error_line`) and exit status 2; with ``--debug`` (or
    ``STACKFLOW_DEBUG=1``) it propagates with its traceback. A failed shell command (``c.run``) keeps
    invoke's own report.
    """
    sig = inspect.signature(body)

    @functools.wraps(body)
    def wrapper(c, *args, debug=False, **kwargs):
        try:
            return body(c, *args, **kwargs)
        except (invoke.Exit, invoke.UnexpectedExit):
            raise
        except SystemExit as err:
            if err.code in (None, 0) or isinstance(err.code, int) or _debugging(debug):
                raise
            raise invoke.Exit(error_line(err), code=2) from None
        except BaseException as err:
            if _debugging(debug):
                raise
            code = 130 if isinstance(err, KeyboardInterrupt) else 2
            raise invoke.Exit(error_line(err), code=code) from None

    debug_param = inspect.Parameter("debug", inspect.Parameter.KEYWORD_ONLY, default=False)
    wrapper.__signature__ = sig.replace(parameters=[*sig.parameters.values(), debug_param])
    return wrapper


def task(*args, help=None, **kwargs):
    """``invoke.task`` with long flags only, the suite's error style and ``--debug`` (see :func:`reports_errors`)."""
    if len(args) == 1 and callable(args[0]) and not kwargs and help is None:
        return _invoke_task(reports_errors(args[0]), help={"debug": DEBUG_HELP})
    return lambda body: _invoke_task(
        reports_errors(body), *args, help={**(help or {}), "debug": DEBUG_HELP}, **kwargs
    )


SET_HELP = (
    "key=value override of any config field, YAML value (e.g. cameras.fill=[0.5,0.7]); repeatable, "
    "or comma-separated (commas inside [] stay)"
)


def config_task(cls: type, *, help=None, extra: dict[str, tuple[str, str]] | None = None, name=None):
    """A task whose flags are ``cls``'s top-level fields, plus ``--config``, ``--set`` and ``--debug``.

    Each field is a flag (``body_model_dir`` → ``--body-model-dir``) with help derived from its type,
    range, default and source comment (:func:`hoi.config.field_help`); a new field is a new flag. Nested
    sections are set with ``--set section.key=value``. ``extra`` maps more flags to a dotted key and their
    help (``{"k": ("build.k", "latent dimensions")}``). The body is called as ``body(c, cfg)``.
    """
    from hoi.config import field_help, flag_overrides, load_config, split_overrides

    extra = extra or {}
    fields = field_help(cls)
    helps = {**fields, **{k: h for k, (_, h) in extra.items()}, **(help or {})}
    helps |= {"config": f"YAML config file ({cls.__name__}); flags override it", "set_": SET_HELP}
    P = inspect.Parameter
    params = [P("c", P.POSITIONAL_OR_KEYWORD)]
    params += [P(k, P.KEYWORD_ONLY, default=None) for k in [*fields, *extra, "config"]]
    params.append(P("set_", P.KEYWORD_ONLY, default=None))

    def decorate(body: Callable) -> invoke.Task:
        def run(c, **flags):
            unknown = sorted(set(flags) - {p.name for p in params})
            if unknown:
                raise TypeError(f"{body.__name__}() got unknown flag(s) {unknown}")
            config, sets = flags.pop("config", None), flags.pop("set_", None) or []
            sets = split_overrides([sets] if isinstance(sets, str) else sets)
            given = {k: v for k, v in flags.items() if k in fields}
            dotted = [f"{extra[k][0]}={v}" for k, v in flags.items() if k in extra and v is not None]
            cfg = load_config(cls, config, [*flag_overrides(cls, given), *dotted, *sets])
            return body(c, cfg)

        run.__signature__ = inspect.Signature(params)
        functools.update_wrapper(run, body, assigned=("__module__", "__name__", "__qualname__", "__doc__"))
        return task(help=helps, iterable=["set_"], name=name)(run)

    return decorate


@task(
    help={
        "slow": "also run tests marked slow (skipped by default)",
        "fast": "skip the end-to-end smoke test (`invoke demo --quick`, marked e2e) for quick loops",
        "k": "only tests matching this pytest -k expression",
        "lint": "run ruff (lint + format check) first (default: yes)",
    }
)
def test(c, slow=False, fast=False, k="", lint=True):
    """Lint with ruff, then run the test suite (pytest)."""
    if lint:
        c.run("ruff check .", pty=False)
        c.run("ruff format --check .", pty=False)
    args = ["pytest", "-q"]
    skip = [] if slow else ["slow"]
    if fast:
        skip.append("e2e")
    args += ["-m", repr(" and ".join(f"not {m}" for m in skip))] if skip else ["-m", "''"]
    if k:
        args += ["-k", repr(k)]
    c.run(" ".join(args), pty=False)


@task
def lint(c):
    """ruff check + ruff format --check."""
    c.run("ruff check .")
    c.run("ruff format --check .")


@task(name="format")
def format_(c):
    """Apply ruff's fixes and formatting."""
    c.run("ruff check --fix .")
    c.run("ruff format .")


BENCH_SUITES = {
    "render": ("bench.render", "run_render"),
    "train": ("bench.train", "run_train"),
    "body": ("bench.body", "run_body"),
    "evaluate": ("bench.evaluate", "run_evaluate"),
}


@task(
    help={
        "suite": "core (offsets / latent space / Kabsch), render, train, body or evaluate",
        "quick": "small sizes, to check that the benchmark runs (figures not comparable)",
        "out": "results folder (default bench/results)",
    }
)
def bench(c, suite="core", quick=False, out="bench/results"):
    """Benchmarks as ratios against a baseline in the same run; prints a table, writes SUITE.json."""
    sys.path.insert(0, str(ROOT))
    from bench.harness import print_table, write_results

    if suite == "core":
        from bench.core import run_core

        sizes = dict(instances=600, instances_large=2000, repeats=3) if quick else {}
        results = run_core(**sizes)
    elif suite in BENCH_SUITES:
        module, function = BENCH_SUITES[suite]
        results = getattr(importlib.import_module(module), function)(quick=quick)
    else:
        raise ValueError(f"--suite: unknown suite {suite!r}; choose from: core, {', '.join(BENCH_SUITES)}")
    path = Path(out) / f"{suite}.json"
    write_results(results, path)
    print_table(f"bench --suite {suite}" + (" (quick)" if quick else ""), results)
    print(f"\nwrote {path}")


def _print_summary(title: str, summary: dict) -> None:
    print(f"\n== {title} summary ==")
    for key, value in summary.items():
        if isinstance(value, float):
            value = f"{value:.3g}"
        print(f"  {key:<16} {value}")


try:
    from render.config import RenderConfig
except Exception as _render_import_error:
    _RENDER_IMPORT_ERROR: Exception | None = _render_import_error

    @dataclass(frozen=True)
    class RenderConfig:  # type: ignore[no-redef]
        """Placeholder: the render package failed to import."""
else:
    _RENDER_IMPORT_ERROR = None


@config_task(RenderConfig)
def render(c, cfg: RenderConfig):
    """Render a free-viewport augmented HOI dataset (resumable: a re-run continues where it stopped).

    Every top-level RenderConfig field is a flag; nested settings (synthetic.*, cameras.*, appearance.*)
    take --set, e.g. --set cameras.fill=[0.5,0.7] --set appearance.bald_prob=0.
    """
    if _RENDER_IMPORT_ERROR is not None:
        raise RuntimeError(f"render: the render package failed to import ({_RENDER_IMPORT_ERROR})")
    from render.pipeline import render_dataset

    _print_summary("render", render_dataset(cfg))


@task(
    help={
        "src": "a folder dataset (manifest.jsonl) or a WebDataset folder (index.json)",
        "out": "the converted dataset (a new folder)",
        "shard_size": "instances per tar shard when converting to WebDataset (default 256)",
    }
)
def convert(c, src, out, shard_size=256):
    """Convert a rendered dataset between the folder layout and WebDataset tar shards (either direction)."""
    from render.webdataset_io import convert as convert_dataset

    print(f"wrote {convert_dataset(src, out, shard_size=int(shard_size))}")


@task(help={"out": "folder whose manifest.shard*.jsonl files are joined into manifest.jsonl"})
def merge(c, out):
    """Join shard manifests written by `invoke render --shard I/N`."""
    from render.run_folder import merge_manifests

    if not str(out).strip():
        raise ValueError("--out: an empty path is not allowed; give the rendered folder")
    print(f"wrote {merge_manifests(out)}")


@dataclass(frozen=True)
class LatentTaskConfig:
    """``invoke latent``: which dataset, which body model, and the build settings.

    The object templates are the ones recorded with the dataset (``templates.json``; procedural ones for
    datasets written before it existed), so the latent space indexes the same meshes the renders used.
    """

    dataset: Path = Path(
        "out/render"
    )  # a dataset written by `invoke render` (its manifest and instance.json files)
    out: Path = Path("out/latent.safetensors")  # output .safetensors file
    body: str = "anny"  # anny | smplh | smplx
    body_model_dir: Path | None = None  # folder with the SMPL-H / SMPL-X .npz model files
    build: LatentBuildConfig = field(default_factory=LatentBuildConfig)


def check_output_file(path: Path, *, key: str, suffix: str) -> Path:
    """Refuse an output file path that is a folder or has the wrong suffix (before any work is done)."""
    if path.is_dir():
        raise ValueError(f"{key}: {path} is a folder; give a file name such as {path / ('x' + suffix)}")
    if path.suffix != suffix:
        raise ValueError(f"{key}: {path} does not end in {suffix}; give a {suffix} file name")
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"{key}: {parent} is a file, so {path} cannot be written; choose another path")
    return path


@config_task(LatentTaskConfig, extra={"k": ("build.k", "latent dimensions (default 32)")})
def latent(c, cfg: LatentTaskConfig):
    """Fit the per-object HO-offset latent space (exact factored PCA) on a rendered dataset's instances."""
    from hoi.body import build_body_model
    from hoi.instance import default_gender
    from hoi.latent_build import latent_from_dataset, save_latent

    out = check_output_file(Path(cfg.out), key="out", suffix=".safetensors")
    body = build_body_model(cfg.body, model_dir=cfg.body_model_dir, gender=default_gender(cfg.body))
    space, report = latent_from_dataset(cfg.dataset, body, cfg.build)
    save_latent(space, out)
    for name, r in report.items():
        print(
            f"  {name:<12} instances {r['instances']:>6}  k {r['k']:>3}  variance {r['explained_variance']:.4g} m²"
        )
    print(f"wrote {out} ({len(space.object_names)} objects, {space.m} × {space.n} anchors)")


def _pca_config():
    from train.fit.pca import PcaConfig

    return PcaConfig


@config_task(_pca_config(), extra={"k": ("build.k", "latent dimensions (default 32)")})
def pca(c, cfg):
    """Latent spaces from a source's training instances, with the held-out reconstruction error per object."""
    from train.fit.pca import format_table, run_pca

    print(format_table(run_pca(cfg)))


@task(
    help={
        "config": "YAML train config (configs/train/NAME.yaml: behave, behave_aug, intercap, cpu_small, cpu_tiny)",
        "data": "a source [real=|augmented=]kind:PATH (behave:, intercap:, suite:, official-aug:); repeatable",
        "out": "run folder (default: the config's out, else out/train/<config name>)",
        "resume": "continue the run in --out exactly where it stopped",
        "set_": "key=value override of any TrainRunConfig field (e.g. trainer.max_epochs=3); repeatable",
    },
    iterable=["data", "set_"],
)
def train(c, config=None, data=None, out=None, resume=False, set_=None):
    """Train StackFLOW on a mix of real and augmented sources (resumable; torchrun for DDP)."""
    from hoi.config import split_overrides
    from train.fit.run import train_main

    sets = split_overrides(set_ or [])
    train_main(config, data or [], out, resume, sets, argv=sys.argv)


@task(
    help={
        "checkpoint": "a training checkpoint (RUN_DIR/checkpoints/best.pt or last.pt)",
        "data": "the test set: suite:DIR (a dataset written by `invoke render`)",
        "recipe": "post-optimisation: paper (docs/method.md §7.2) | release (docs/method.md §7.1) | none (network mode only)",
        "silhouette": "add the Mitsuba silhouette term in the late stage",
        "observations": "simulated (from the rendered ground truth, seeded) | real (files beside the images)",
        "limit": "evaluate at most this many samples",
        "out": "output folder (default RUN_DIR/eval/<recipe>[_sil])",
        "device": "cpu | cuda",
        "set_": "key=value override of the recipe's post-optimisation YAML (configs/eval/); repeatable",
        "batch_size": "samples per batch (default 8); with --executor ray, one batch is one Ray task",
        "executor": "local (this process) | ray (batches on Ray actors, one model per worker)",
        "address": "with --executor ray: none starts a local cluster; auto joins this node's; or HOST:PORT",
    },
    iterable=["set_"],
)
def evaluate(
    c,
    checkpoint,
    data,
    recipe="paper",
    silhouette=False,
    observations="simulated",
    limit=None,
    out=None,
    device="cpu",
    set_=None,
    batch_size=8,
    executor="local",
    address=None,
):
    """Evaluate a checkpoint: inference, post-optimisation, Chamfer (cm) per sample and summary tables."""
    from hoi.config import split_overrides
    from train.eval.evaluate import evaluate_main
    from train.eval.results import format_summary

    summary = evaluate_main(
        checkpoint,
        data,
        recipe=recipe,
        silhouette=silhouette,
        observations=observations,
        limit=int(limit) if limit is not None else None,
        out=out,
        overrides=split_overrides(set_ or []),
        device=device,
        batch_size=int(batch_size),
        executor=executor,
        address=address,
    )
    print(
        f"\n== evaluate: {summary['samples']} samples, recipe {recipe}{' + silhouette' if silhouette else ''} =="
    )
    print(format_summary(summary))


@task(
    help={
        "checkpoint": "a training checkpoint (RUN_DIR/checkpoints/best.pt or last.pt)",
        "image": "the photo (JPEG/PNG)",
        "object_": "the object category, one of the model's latent space",
        "template": "the object's mesh (PLY/OBJ) the latent space was built on (default: the procedural one)",
        "person_mask": "person mask (8-bit, > 127 = person); crops the photo and feeds the silhouette term",
        "object_mask": "visible-object mask (8-bit)",
        "keypoints": "OpenPose BODY_25 JSON, or 'detect' (the default: run the offline detector)",
        "correspondences": "EPro-PnP pickle {x3d, x2d, w2d} of the object",
        "out": "output folder (default out/reconstruct/<image stem>)",
        "recipe": "post-optimisation: paper | release | none",
        "silhouette": "add the silhouette term (needs both masks)",
        "intrinsics": "fx,fy,cx,cy in pixels (default: BEHAVE's Kinect intrinsics scaled to the image)",
        "device": "cpu | cuda",
        "set_": "key=value override of the recipe's post-optimisation YAML (configs/eval/); repeatable",
    },
    iterable=["set_"],
)
def reconstruct(
    c,
    checkpoint,
    image,
    object_,
    template=None,
    person_mask=None,
    object_mask=None,
    keypoints=None,
    correspondences=None,
    out=None,
    recipe="paper",
    silhouette=False,
    intrinsics=None,
    device="cpu",
    set_=None,
):
    """Reconstruct one photo: keypoints (given or detected), crop, inference, post-optimisation; writes the
    meshes (PLY, GLB), overlay.png, result.json and report.html."""
    from hoi.config import split_overrides
    from train.eval.reconstruct import format_result, reconstruct_main

    if intrinsics is not None:
        intrinsics = tuple(float(v) for v in str(intrinsics).split(","))
        if len(intrinsics) != 4:
            raise ValueError(f"--intrinsics: expected fx,fy,cx,cy, got {len(intrinsics)} numbers")
    out = out or str(Path("out") / "reconstruct" / Path(image).stem)
    result = reconstruct_main(
        checkpoint, image, object_, person_mask=person_mask, object_mask=object_mask, keypoints=keypoints,
        correspondences=correspondences, out=out, recipe=recipe, silhouette=silhouette, template=template,
        intrinsics=intrinsics, overrides=split_overrides(set_ or []), device=device,
    )  # fmt: skip
    print(format_result(result))
    print(f"wrote {out}/report.html")


@task(
    help={
        "checkpoint": "a training checkpoint (RUN_DIR/checkpoints/best.pt or last.pt)",
        "data": "the test set: suite:DIR (a dataset written by `invoke render`)",
        "limit": "evaluate at most this many samples per row",
        "out": "output folder (default RUN_DIR/eval/ablation)",
        "observations": "simulated | real",
        "device": "cpu | cuda",
        "set_": "key=value override applied to every row's post-optimisation YAML; repeatable",
    },
    iterable=["set_"],
)
def ablate(c, checkpoint, data, limit=None, out=None, observations="simulated", device="cpu", set_=None):
    """Post-optimisation ablation (paper Table 4 rows + silhouette + release): ablation.md/.json, report.html."""
    from hoi.config import split_overrides
    from train.eval.ablate import ablate_main

    ablate_main(
        checkpoint, data, int(limit) if limit is not None else None, out, observations=observations,
        overrides=split_overrides(set_ or []), device=device,
    )  # fmt: skip


@task(
    help={
        "images": "folder of photos (*.jpg, *.png)",
        "out": "folder for the OpenPose-format <stem>_keypoints.json files",
        "pattern": "glob of the photos inside --images (default *.jpg)",
    }
)
def keypoints(c, images, out, pattern="*.jpg"):
    """Detect OpenPose BODY_25 keypoints offline (mediapipe's bundled pose model) and write OpenPose JSON."""
    from train.eval.keypoints import detect_folder

    written = detect_folder(images, out, pattern=pattern)
    print(f"wrote {len(written)} keypoint files to {out}")


@task(
    help={
        "quick": "the smoke-test sizes (configs/demo/quick.yaml, about a minute): every stage runs, every file is written",
        "out": "output folder (default runs/demo, or runs/demo-quick with --quick)",
        "set_": "key=value override of any DemoConfig field (configs/demo/full.yaml); repeatable",
    },
    iterable=["set_"],
)
def demo(c, quick=False, out=None, set_=None):
    """The main job, end to end on the embedded world: render captured (rig, path-traced) and augmented sets,
    fit the latent space, train two models, evaluate every recipe, write runs/demo/report.html (resumable)."""
    from hoi.config import split_overrides
    from train.demo.run import load_demo_config, run_demo

    overrides = split_overrides(set_ or [])
    if out is not None:
        overrides.append(f"out={out}")
    run_demo(load_demo_config(quick, overrides))
