"""``invoke ablate``: the post-optimisation ablation (paper Table 4) plus the silhouette and release rows.

Rows, each one :func:`train.eval.evaluate.evaluate` run on the same samples into ``out/<row>/``:

=================  ==========================================================================
``none``           no post-optimisation (the network mode)
``offset``         paper recipe with ``w_coor=0`` (L_HO-offset, keypoints and posteriors)
``coor``           paper recipe with ``w_offset=0`` (L_2D–3D, keypoints and posteriors)
``both``           the paper recipe as configured (``configs/eval/paper.yaml``)
``both_silhouette`` the paper recipe + the silhouette term in the late stage
``release``        the release recipe (``configs/eval/release.yaml``)
=================  ==========================================================================

Weights are switched off through :func:`train.eval.evaluate.postopt_config` overrides (the YAML keys), and the
caller's ``overrides`` apply to every row (e.g. ``steps=50``). The table (Chamfer cm, mean ± std, SMPL /
object, HOI-aligned and not, all samples and visible ratio > 0.3, and seconds per image) is written as
``ablation.md``, ``ablation.json`` and ``report.html`` / ``report.md`` in ``out``, and returned.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

from hoi.config import PositiveInt
from hoi.datasets.suite import SuiteDataset
from hoi.io.atomic import atomic_write_json, atomic_write_text
from train.eval.checkpoint import load_model
from train.eval.evaluate import (
    EvalConfig,
    ObservationTerm,
    check_observation_files,
    evaluate,
    postopt_config,
    simulation_config,
    suite_root,
    suite_sample_ids,
)
from train.report.page import ReportTable, table_md, write_report

__all__ = ["ROWS", "AblateTask", "ablate", "ablate_main", "ablation_table", "format_ablation", "row_configs"]

# name → (label, recipe, silhouette, overrides of the recipe's YAML)
ROWS: dict[str, tuple[str, str, bool, tuple[str, ...]]] = {
    "none": ("no optimisation", "none", False, ()),
    "offset": ("L_offset only", "paper", False, ("w_coor=0",)),
    "coor": ("L_2D-3D only", "paper", False, ("w_offset=0",)),
    "both": ("both (paper)", "paper", False, ()),
    "both_silhouette": ("both + silhouette", "paper", True, ()),
    "release": ("release recipe", "release", False, ()),
}
_CELLS = (("hoi", "human"), ("hoi", "object"), ("none", "human"), ("none", "object"))


def _cell(block: dict | None, align: str, part: str):
    stats = (block or {}).get(align, {}).get(part, {})
    return (stats["mean"], stats["std"]) if stats.get("n") else None


def ablation_table(results: dict[str, dict], threshold: float = 0.3):
    """A :class:`train.report.page.ReportTable` of the rows' summaries (the last stage of each)."""

    columns = ["row", "visible"] + [
        (("HOI aligned" if a == "hoi" else "w/o aligned"), "SMPL" if p == "human" else "Object")
        for a, p in _CELLS
    ]
    columns.append("s / image")
    rows = []
    for name, summary in results.items():
        stage = "post" if ROWS[name][1] != "none" else "init"
        sec = summary.get("seconds_per_image", {})
        total = sum(v for v in (sec.get("inference"), sec.get("postopt")) if v is not None)
        for subset, visible in (("all", False), (f"visible>{threshold:g}", True)):
            block = summary.get(subset, {}).get(stage)
            rows.append([ROWS[name][0], visible, *(_cell(block, a, p) for a, p in _CELLS), total])
    return ReportTable(
        "Post-optimisation ablation",
        columns,
        rows,
        f"Chamfer distance, cm, mean ± std; visible √ = visible ratio > {threshold:g}; seconds per image = "
        "inference + post-optimisation.",
    )


def format_ablation(table) -> str:
    """The table as Markdown (the printed form)."""

    return table_md(table)


def _check_rows(rows) -> None:
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise ValueError(f"ablate: unknown rows {unknown}; expected some of {list(ROWS)}")


def row_configs(cfg: EvalConfig, overrides=(), rows=tuple(ROWS)) -> dict[str, EvalConfig]:
    """Each row's :class:`train.eval.evaluate.EvalConfig`: ``cfg`` with the row's recipe and its overrides
    after the caller's (a bad override is an error here, before any row runs)."""
    _check_rows(rows)
    out = {}
    for name in rows:
        _, recipe, silhouette, extra = ROWS[name]
        pcfg = postopt_config(recipe, silhouette, [*overrides, *extra]) if recipe != "none" else None
        out[name] = replace(cfg, recipe=recipe, silhouette=silhouette, postopt=pcfg, save_meshes=False)
    return out


def ablate(model, data, cfg, out: str | Path, *, overrides=(), rows=tuple(ROWS)) -> dict[str, dict]:
    """Run the ``rows`` (names of :data:`ROWS`) with the base :class:`train.eval.evaluate.EvalConfig` ``cfg``
    on ``data`` (a suite dataset); write the table files into ``out``; returns {row: summary}."""

    out = Path(out)
    row_cfgs = row_configs(cfg, overrides, rows)  # every row's settings are checked before the first runs
    if any(c.recipe != "none" for c in row_cfgs.values()):  # and the observations the optimised rows read
        dataset = data if isinstance(data, SuiteDataset) else SuiteDataset(data)
        check_observation_files(dataset, suite_sample_ids(dataset, cfg.limit), cfg)
    results = {name: evaluate(model, data, row_cfg, out=out / name) for name, row_cfg in row_cfgs.items()}
    table = ablation_table(results, cfg.visible_threshold)
    text = format_ablation(table)
    atomic_write_text(out / "ablation.md", text)
    atomic_write_json(
        out / "ablation.json",
        {"rows": {n: {"label": ROWS[n][0], "summary": s} for n, s in results.items()},
         "overrides": list(overrides)},
    )  # fmt: skip
    write_report(out, title="Post-optimisation ablation", tables=[table], samples=[])
    return results


@dataclass(frozen=True)
class AblateTask:
    """``invoke ablate``: which checkpoint on which test set, and where (:func:`ablate_main` takes the same
    names)."""

    checkpoint: Path  # a training checkpoint (RUN_DIR/checkpoints/best.pt or last.pt)
    data: str  # the test set: suite:DIR (a dataset written by `invoke render`)
    limit: PositiveInt | None = None  # evaluate at most this many samples per row
    out: Path | None = None  # output folder (default RUN_DIR/eval/ablation)
    # simulated | real (files beside each view) | predicted (the detector's keypoints, the coordinate network's
    # correspondence files, simulated masks): as invoke evaluate's
    observations: Literal["simulated", "real", "predicted"] = "simulated"
    without: tuple[ObservationTerm, ...] = ()  # an observation to do without: keypoints | correspondences
    # keypoints: files (OpenPose JSON, or simulated) | detect (the offline detector, inside the GT box)
    keypoints: Literal["files", "detect"] = "files"
    device: str = "cpu"  # cpu | cuda
    # key=value override applied to every row's post-optimisation YAML; observations.KEY=VALUE sets the simulation
    overrides: tuple[str, ...] = ()
    # the simulated observations' settings (a SimulationConfig YAML, e.g. from `invoke calibrate-observations`)
    simulation: Path | None = None


def ablate_main(
    checkpoint: str | Path,
    data: str | Path,
    limit: int | None = None,
    out: str | Path | None = None,
    *,
    observations: str = "simulated",
    without=(),
    overrides=(),
    rows=tuple(ROWS),
    device: str = "cpu",
    keypoints: str = "files",
    simulation: str | Path | None = None,
) -> dict[str, dict]:
    """``invoke ablate``: load the checkpoint and run :func:`ablate` on a suite dataset (``suite:PATH`` or
    PATH); ``out`` defaults to ``<run>/eval/ablation``. Prints the table."""

    path = suite_root(data, "ablate")
    simulation, overrides = simulation_config(overrides, simulation)
    row_configs(EvalConfig(), overrides, rows)  # the overrides, before the model is loaded
    if observations == "predicted":  # as invoke evaluate: the detector's keypoints are part of it
        keypoints = "detect"
    model, run_cfg = load_model(checkpoint, device)
    crop = run_cfg.data.crop
    cfg = EvalConfig(
        recipe="none", observations=observations, without=tuple(without), limit=limit, crop_size=crop.size,
        crop_padding=crop.padding, release_normalisation=crop.release_normalisation, device=device,
        keypoints=keypoints, simulation=simulation,
    )  # fmt: skip
    if out is None:
        out = Path(checkpoint).resolve().parent.parent / "eval" / "ablation"
    results = ablate(model, path, cfg, out, overrides=overrides, rows=rows)
    print(format_ablation(ablation_table(results, cfg.visible_threshold)))
    return results
