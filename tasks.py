"""Tasks of the suite (``invoke --list``; ``./run TASK`` prepares the machine first).

Each task reads top to bottom as its stages; the work itself lives in ``hoi/``, ``render/``,
``train/`` and ``bench/``.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass, field
from pathlib import Path

import invoke

from hoi.latent_build import LatentBuildConfig

# Long flags only: invoke's automatic short flags gave `render` a `-h` (for --shard) that shadowed help.
task = functools.partial(invoke.task, auto_shortflags=False)

ROOT = Path(__file__).resolve().parent


@task(
    help={
        "slow": "also run tests marked slow (skipped by default)",
        "k": "only tests matching this pytest -k expression",
        "lint": "run ruff (lint + format check) first (default: yes)",
    }
)
def test(c, slow=False, k="", lint=True):
    """Lint with ruff, then run the test suite (pytest)."""
    if lint:
        c.run("ruff check .", pty=False)
        c.run("ruff format --check .", pty=False)
    args = ["pytest", "-q"]
    if slow:
        args += ["-m", "''"]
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


@task(
    help={
        "suite": "core (offsets / latent space / Kabsch) or render",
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
    elif suite == "render":
        from bench.render import run_render

        results = run_render(quick=quick)
    else:
        raise SystemExit(f"unknown suite {suite!r}; choose from: core, render")
    path = Path(out) / f"{suite}.json"
    write_results(results, path)
    print_table(f"bench --suite {suite}" + (" (quick)" if quick else ""), results)
    print(f"\nwrote {path}")


def _overrides(**flags) -> list[str]:
    """CLI flags → config overrides (only the flags the user gave)."""
    out = []
    for key, value in flags.items():
        if value is None:
            continue
        if key in ("resolution", "shard"):
            sep = "/" if key == "shard" else ","
            parts = str(value).replace("x", ",").split(sep)
            value = "[" + ",".join(p.strip() for p in parts) + "]"
        out.append(f"{key}={value}")
    return out


@task(
    help={
        "source": "synthetic (embedded default) | behave | intercap | dataset (re-render a suite dataset)",
        "out": "output folder",
        "root": "dataset root for behave / intercap / dataset",
        "body": "anny (default) | smplh | smplx",
        "body_model_dir": "folder with the SMPL-H / SMPL-X .npz model files",
        "instances": "number of instances (synthetic) or at most this many annotated frames",
        "views": "views per instance (default 12)",
        "renderer": "raster (pyrender, default) | pathtrace (Mitsuba)",
        "resolution": "W,H (default 512,384)",
        "workers": "worker processes",
        "shard": "I/N: render only shard I of N (then `invoke merge --out DIR`)",
        "seed": "global seed",
        "config": "YAML config file (configs/render.yaml); flags override it",
        "set_": "extra key=value overrides, comma-separated (e.g. cameras.fill=[0.5,0.7])",
        "layout": "suite | official | both (StackFLOW's rendered_images/ layout as well)",
        "background_dir": "folder of background images (default: procedural backgrounds)",
    }
)
def render(
    c,
    source=None,
    out=None,
    root=None,
    body=None,
    body_model_dir=None,
    instances=None,
    views=None,
    renderer=None,
    resolution=None,
    workers=None,
    shard=None,
    seed=None,
    config=None,
    set_="",
    layout=None,
    background_dir=None,
):
    """Render a free-viewport augmented HOI dataset (resumable: a re-run continues where it stopped)."""
    from hoi.config import load_config
    from render.pipeline import RenderConfig, render_dataset

    flags = _overrides(
        source=source,
        out=out,
        root=root,
        body=body,
        body_model_dir=body_model_dir,
        instances=instances,
        views=views,
        renderer=renderer,
        resolution=resolution,
        workers=workers,
        shard=shard,
        seed=seed,
        layout=layout,
        background_dir=background_dir,
    )
    extra = [s for s in set_.split(",") if s] if set_ else []
    cfg = load_config(RenderConfig, config, flags + extra)
    summary = render_dataset(cfg)
    _print_summary("render", summary)


def _print_summary(title: str, summary: dict) -> None:
    print(f"\n== {title} summary ==")
    for key, value in summary.items():
        if isinstance(value, float):
            value = f"{value:.3g}"
        print(f"  {key:<16} {value}")


@task(help={"out": "folder whose manifest.shard*.jsonl files are joined into manifest.jsonl"})
def merge(c, out):
    """Join shard manifests written by `invoke render --shard I/N`."""
    from render.pipeline import merge_manifests

    print(f"wrote {merge_manifests(out)}")


@dataclass(frozen=True)
class LatentTaskConfig:
    """``invoke latent``: which dataset, which body model, which templates, and the build settings."""

    dataset: Path = Path("out/render")
    out: Path = Path("out/latent.safetensors")
    body: str = "anny"
    body_model_dir: Path | None = None
    templates: Path | None = None  # folder of <name>.ply; default: the procedural templates
    build: LatentBuildConfig = field(default_factory=LatentBuildConfig)


@task(
    help={
        "dataset": "a dataset written by `invoke render` (its instance.json files)",
        "out": "output .safetensors file",
        "k": "latent dimensions (default 32)",
        "templates": "folder of <object>.ply templates (default: the procedural templates)",
        "config": "YAML config (hoi fields of LatentTaskConfig)",
        "set_": "extra key=value overrides, comma-separated (e.g. build.anchors.object_count=32)",
    }
)
def latent(c, dataset=None, out=None, k=None, templates=None, config=None, set_=""):
    """Fit the per-object HO-offset latent space (exact factored PCA) on a rendered dataset's instances."""
    import json

    from hoi.body import build_body_model
    from hoi.config import load_config
    from hoi.instance import HOIInstance
    from hoi.latent_build import build_latent_space
    from hoi.objects import load_object_mesh, make_default_object

    flags = _overrides(dataset=dataset, out=out, templates=templates)
    if k is not None:
        flags.append(f"build.k={k}")
    cfg = load_config(LatentTaskConfig, config, flags + ([s for s in set_.split(",") if s] if set_ else []))
    files = sorted(Path(cfg.dataset).glob("*/instance.json"))
    if not files:
        raise SystemExit(f"{cfg.dataset}: no */instance.json files (render a dataset first)")
    insts = [HOIInstance.from_json(json.loads(f.read_text())["instance"], where=str(f)) for f in files]
    names = sorted({i.object_name for i in insts})
    if cfg.templates:
        tpls = {n: load_object_mesh(Path(cfg.templates) / f"{n}.ply", name=n) for n in names}
    else:
        tpls = {n: make_default_object(n) for n in names}
    body = build_body_model(
        cfg.body, model_dir=cfg.body_model_dir, gender="male" if cfg.body == "smplh" else "neutral"
    )
    space, report = build_latent_space(insts, body, tpls, cfg.build)
    space.save(cfg.out)
    for name, r in report.items():
        print(
            f"  {name:<12} instances {r['instances']:>6}  k {r['k']:>3}  variance {r['explained_variance']:.4g} m²"
        )
    print(f"wrote {cfg.out} ({len(space.object_names)} objects, {space.m} × {space.n} anchors)")


@task(help={"out": "output folder (default out/demo)", "quick": "fewer, smaller views"})
def demo(c, out="out/demo", quick=False):
    """The main job on the embedded default: render a small synthetic HOI dataset with its contact sheet."""
    from hoi.config import load_config
    from render.pipeline import RenderConfig, render_dataset

    sizes = ["instances=4", "views=4", "resolution=[256,192]"] if quick else ["instances=16", "views=12"]
    cfg = load_config(RenderConfig, ROOT / "configs" / "render.yaml", [f"out={out}", *sizes])
    summary = render_dataset(cfg)
    _print_summary("demo", summary)
    latent(c, dataset=out, out=f"{out}/latent.safetensors")
    print(f"\nLook at {summary.get('contact_sheet')} for sample views with their masks.")
