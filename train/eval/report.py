"""The evaluation report: ``report.html`` / ``report.md`` in an evaluation folder.

Built from what :func:`train.eval.evaluate.evaluate` leaves in the folder, without the model:

* ``samples.jsonl`` (per-sample Chamfer, cm, ``init`` = network mode and ``post`` = optimised, each
  ``hoi`` aligned and ``none``) → the README-style table (mode / optim × all / visible > 0.3), the
  per-object table and the error histograms of :mod:`train.report.page`;
* ``summary.json`` → the notes (recipe, sample count, seconds per image);
* ``meshes/<sample>.npz`` (the final stage's meshes, K and the input image path) → overlays of the best,
  median and worst samples by the HOI-aligned object error (reconstruction over the input image, plus a
  side view), and those three samples' meshes as PLY / GLB with the offline three.js view;
* the run's ``log.jsonl`` (``run_dir``; by default the folder two above the evaluation folder, the layout
  ``RUN_DIR/eval/<recipe>`` of ``invoke evaluate``) → loss curves per term.

The report's rows use the last stage present (``post`` after a post-optimisation, else ``init``) and the
evaluator's visibility rule (ratio > threshold, as ``summary.json``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hoi.datasets.masks import read_image
from hoi.io.bounds import read_json
from train.eval.keypoints import VISIBLE_BINS
from train.eval.results import MESH_DIR, SAMPLES_FILE, SUMMARY_FILE, mesh_file, read_rows
from train.report.page import (
    ReportTable,
    curves_from_jsonl,
    overlay_panel,
    pick_best_median_worst,
    readme_table,
    write_report,
)

__all__ = ["detector_table", "eval_tables", "overlays_and_meshes", "report_samples", "write_eval_report"]

HUMAN_RGB = (0.55, 0.7, 0.95)
OBJECT_RGB = (0.95, 0.6, 0.3)
_PARTS = {
    "body_cm_aligned": ("hoi", "human"),
    "object_cm_aligned": ("hoi", "object"),
    "body_cm": ("none", "human"),
    "object_cm": ("none", "object"),
}


def report_samples(rows: list[dict], stage: str | None = None) -> list[dict]:
    """Evaluator rows → :mod:`train.report.page`'s per-sample records (``body_cm_aligned`` … in cm) of ``stage``
    (``init`` | ``post``; None = ``post`` where present, else ``init``)."""
    out = []
    for r in rows:
        st = stage or ("post" if "post" in r else "init")
        if st not in r:
            continue
        rec = {"sample_id": r["sample_id"], "object": r["object"], "visible_ratio": r["visible_ratio"]}
        rec.update({k: r[st][a][p] for k, (a, p) in _PARTS.items()})
        out.append(rec)
    return out


def eval_tables(rows: list[dict], *, model: str = "StackFLOW", threshold: float = 0.3) -> ReportTable:
    """The README-style table: one row per (visible filter, stage) with mean ± std cm of each metric."""

    table_rows = []
    for visible in (False, True):
        subset = [r for r in rows if not visible or float(r["visible_ratio"]) > threshold]
        for stage, optim in (("init", False), ("post", True)):
            if any(stage in r for r in subset):
                table_rows.append((model, visible, optim, report_samples(subset, stage)))
    caption = (
        f"Chamfer distance, cm, mean ± std over {len(rows)} samples; "
        f"visible √ = visible ratio > {threshold:g}; "
        "optim × = network mode, √ = after post-optimisation."
    )
    return readme_table("Reconstruction error", table_rows, caption)


def _load_rows(path: Path) -> list[dict]:

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no per-sample results (run `invoke evaluate` first)")
    return list(read_rows(path).values())


def overlays_and_meshes(eval_dir: Path, picks, max_side: int = 768) -> tuple[list[dict], dict]:
    """Overlay panels and meshes of the picked samples ([(label, report record)], e.g.
    :func:`train.report.page.pick_best_median_worst`) whose ``eval_dir/meshes/*.npz`` exist."""

    mesh_dir = eval_dir / MESH_DIR
    faces_path = mesh_dir / "body_faces.npy"
    overlays, meshes = [], {}
    if not faces_path.is_file():
        return overlays, meshes
    body_faces = np.load(faces_path)
    for label, rec in picks:
        path = mesh_file(mesh_dir, rec["sample_id"])
        if not path.is_file():
            continue
        with np.load(path) as z:
            human, obj, obj_faces, K, image_path = (
                z["human"], z["object"], z["object_faces"], z["K"], str(z["image"]),
            )  # fmt: skip
        mesh_list = [(human, body_faces, HUMAN_RGB), (obj, obj_faces, OBJECT_RGB)]
        if image_path and Path(image_path).is_file():
            image = read_image(image_path)
        else:  # no input image recorded: the overlay goes on grey, at the principal point's doubled size
            image = np.full((int(2 * K[1, 2]), int(2 * K[0, 2]), 3), 128, np.uint8)
        # Big photos are drawn at most max_side px high (the overlay is for looking at, not measuring).
        scale = min(1.0, max_side / image.shape[0])
        if scale < 1.0:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            # cv2.resize maps pixel centres x → (x + 0.5)·scale − 0.5.
            K = np.array([[scale, 0, 0.5 * (scale - 1)], [0, scale, 0.5 * (scale - 1)], [0, 0, 1.0]]) @ K
        caption = f"{label}: {rec['sample_id']} ({rec['object']}), object {rec['object_cm_aligned']:.2f} cm"
        overlays.append({"label": caption, "image": overlay_panel(image, K, mesh_list)})
        meshes[f"{label}_human"] = mesh_list[0]
        meshes[f"{label}_object"] = mesh_list[1]
    return overlays, meshes


def detector_table(report: dict) -> ReportTable:
    """The detected keypoints' error against the GT BODY_25 (``summary.json``'s ``keypoint_detector``): all
    images, then by the object's visible ratio; pixels, and relative to the person box's long side."""

    def row(name: str, stats: dict) -> list:
        def pct(v):
            return None if v is None else 100 * v

        return [name, stats["samples"], stats["joints"], stats.get("median_px"), stats.get("p90_px"),
                pct(stats.get("median_rel")), pct(stats.get("p90_rel")), pct(stats.get("miss_rate"))]  # fmt: skip

    bins = report.get("by_visible_ratio", {})
    rows = [row("all", report)] + [row(f"visible {n}", bins[n]) for n in VISIBLE_BINS if n in bins]
    columns = ["images", "count", "joints", ("px", "median"), ("px", "p90"), ("% of person box", "median"),
               ("% of person box", "p90"), "missed %"]  # fmt: skip
    caption = "The offline detector (--keypoints detect) inside the GT box, against the annotated BODY_25."
    return ReportTable("Keypoint detector", columns, rows, caption)


def write_eval_report(eval_dir: str | Path, *, run_dir: str | Path | None = None) -> tuple[Path, Path]:
    """Write ``eval_dir/report.html`` and ``report.md`` (module docstring); returns their paths."""

    eval_dir = Path(eval_dir)
    rows = _load_rows(eval_dir / SAMPLES_FILE)
    if not rows:
        raise ValueError(f"{eval_dir / SAMPLES_FILE}: holds no sample")
    summary_path = eval_dir / SUMMARY_FILE
    summary = read_json(summary_path) if summary_path.is_file() else {}
    threshold = next(
        (float(k.split(">")[1]) for k in summary if isinstance(k, str) and k.startswith("visible>")), 0.3
    )
    run = Path(run_dir) if run_dir is not None else eval_dir.resolve().parent.parent
    model_name = run.name if run_dir is not None else "StackFLOW"
    samples = report_samples(rows)
    picks = pick_best_median_worst(samples) if samples else []
    overlays, meshes = overlays_and_meshes(eval_dir, picks)
    log = run / "log.jsonl"
    curves = curves_from_jsonl(log) if log.is_file() else None
    recipe = summary.get("recipe", "?") + (" + silhouette" if summary.get("silhouette") else "")
    sec = summary.get("seconds_per_image", {})
    notes = [
        f"Recipe: {recipe}. Samples: {len(rows)}. Histograms and the per-object table use the final stage.",
        "Seconds per image: " + ", ".join(f"{k} {v:.3g}" for k, v in sec.items() if v is not None),
    ]
    if picks:
        notes.append("Best / median / worst by the HOI-aligned object Chamfer distance.")
    tables = [eval_tables(rows, model=model_name, threshold=threshold)]
    if "keypoint_detector" in summary:
        tables.append(detector_table(summary["keypoint_detector"]))
    return write_report(
        eval_dir,
        title=f"Evaluation: {eval_dir.name}",
        tables=tables,
        samples=samples,
        curves=curves,
        overlays=overlays,
        meshes=meshes or None,
        notes=notes,
    )
