"""Simulated observations calibrated to predicted ones: ``invoke calibrate-observations`` (docs/evaluation.md).

On a rendered *validation* set, it measures the errors of what a user without annotations has, the offline
detector's keypoints and the coordinate network's correspondences (the ``k<view>_epropnp.pkl`` files of
``invoke correspondences``) against the rendered ground truth, and fits the noise model of
:class:`train.eval.observations.SimulationConfig` to them:

* keypoints (:func:`fit_keypoint_noise`): the share of GT joints not detected is ``keypoint_dropout``; the share
  of right/left pairs given the wrong way round is ``keypoint_swap``; the other detections' distance to the GT
  is taken as the radius of a 2D Gaussian, so ``keypoint_noise_px`` = median / √(2 ln 2) (the median of a
  Rayleigh distribution is σ √(2 ln 2));
* correspondences (:func:`fit_coordinate_noise`): a cell whose 3D error is over five times the median is an
  outlier (``outlier_fraction``); the others' error field is read through its autocovariance over the grid,
  ``C(0) = σ_i² + σ_s²`` and ``C(d) = σ_s² exp(−d² / 4ℓ²)`` for a lag of d ≥ 1 cells (the covariance of white
  noise blurred by a Gaussian of ℓ cells, :func:`train.eval.observations.smooth_field`): ``coord_noise_m`` = σ_i,
  ``coord_smooth_m`` = σ_s, ``coord_smooth_cells`` = ℓ; ``weight_range`` is the 10th to 90th percentile of the
  network's weights on the cells it predicts.

The YAML it writes is a ``SimulationConfig`` that ``invoke evaluate --simulation FILE`` reads. The JSON beside it
reports the measured figures and the same figures of observations simulated with the fitted model on the same
views, so the fit can be judged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hoi.body.skeleton import BODY25_LR_PAIRS
from hoi.cli import check_output_file
from hoi.config import PositiveInt, Seed, config_to_dict, save_config
from hoi.datasets.epropnp import GRID_SIZE, read_at_cells, read_epropnp
from hoi.datasets.masks import read_image, read_mask
from hoi.datasets.suite import SuiteDataset
from hoi.instance import sample_seed
from hoi.io.atomic import atomic_write_json
from render.exr import read_exr
from train.coords.measure import equivalent_gt
from train.coords.symmetry import Symmetry, template_symmetry
from train.eval.keypoints import DETECTED_JOINTS, LazyBody25Detector, keypoint_errors
from train.eval.observations import SimulationConfig, simulate_grid, simulate_keypoints

__all__ = [
    "CalibrateTask",
    "calibrate_observations",
    "coordinate_stats",
    "fit_coordinate_noise",
    "fit_keypoint_noise",
    "swapped_pairs",
]

OUTLIER_FACTOR = 5.0  # a cell whose error exceeds this × the median error is an outlier
MAX_LAG = 8  # cells of lag the autocovariance is fitted over
RAYLEIGH_MEDIAN = math.sqrt(2 * math.log(2))  # median of the radius of a unit 2D Gaussian


# --- keypoints ---------------------------------------------------------------------------------------------


def swapped_pairs(detected: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(swapped, usable), each (N, 11) bool over :data:`BODY25_LR_PAIRS`: a pair is usable where both joints have
    a GT and both were detected, and swapped where the detections lie nearer the other side's GT (summed over
    the two) than their own. detected (N, 25, 3), gt (N, 25, 2) pixels (NaN: unknown)."""
    right, left = np.array(BODY25_LR_PAIRS).T
    xy, found = detected[..., :2], detected[..., 2] > 0
    known = np.isfinite(gt).all(axis=2)
    usable = known[:, right] & known[:, left] & found[:, right] & found[:, left]
    g = np.nan_to_num(gt)
    own = np.linalg.norm(xy[:, right] - g[:, right], axis=2) + np.linalg.norm(
        xy[:, left] - g[:, left], axis=2
    )
    other = np.linalg.norm(xy[:, right] - g[:, left], axis=2) + np.linalg.norm(
        xy[:, left] - g[:, right], axis=2
    )
    return usable & (other < own), usable


def fit_keypoint_noise(detected: np.ndarray, gt: np.ndarray, joints: np.ndarray | None = None) -> dict:
    """``{"keypoint_noise_px", "keypoint_dropout", "keypoint_swap"}`` fitted to detections (N, 25, 3) of GT
    (N, 25, 2) pixels (module docstring), over ``joints`` (25,) bool (default: the detector's, which never gives
    the small toes)."""
    detected, gt = np.asarray(detected, np.float64), np.asarray(gt, np.float64)
    joints = DETECTED_JOINTS if joints is None else np.asarray(joints, bool)
    known = np.isfinite(gt).all(axis=2) & joints
    found = detected[..., 2] > 0
    if not known.any():
        raise ValueError("fit_keypoint_noise: no joint has a ground truth to measure against")
    swapped, usable = swapped_pairs(detected, gt)
    in_swap = np.zeros_like(known)
    right, left = np.array(BODY25_LR_PAIRS).T
    in_swap[:, right] |= swapped
    in_swap[:, left] |= swapped
    inlier = known & found & ~in_swap
    radius = np.linalg.norm(detected[..., :2] - np.nan_to_num(gt), axis=2)[inlier]
    return {
        "keypoint_noise_px": float(np.median(radius) / RAYLEIGH_MEDIAN) if radius.size else 0.0,
        "keypoint_dropout": float((known & ~found).sum() / known.sum()),
        "keypoint_swap": float(swapped.sum() / usable.sum()) if usable.any() else 0.0,
    }


# --- correspondences ---------------------------------------------------------------------------------------


def coordinate_stats(errors: list[np.ndarray]) -> dict:
    """Median and 90th percentile (mm) of the error norms of the valid cells of (64, 64, 3) error grids (NaN
    where a cell has no prediction or no GT), the share of outliers, and the cell count."""
    norms = np.concatenate([np.linalg.norm(e, axis=2)[np.isfinite(e).all(axis=2)] for e in errors])
    if norms.size == 0:
        return {"cells": 0, "median_mm": None, "p90_mm": None, "outlier_fraction": None}
    median = float(np.median(norms))
    return {
        "cells": int(norms.size),
        "median_mm": 1000 * median,
        "p90_mm": 1000 * float(np.percentile(norms, 90)),
        "outlier_fraction": float((norms > OUTLIER_FACTOR * median).mean()),
    }


def _autocovariance(errors: list[np.ndarray], threshold: float) -> np.ndarray:
    """(MAX_LAG + 1,) mean product e(x)·e(x + d)/3 over the inlier cell pairs d cells apart along rows and
    columns, per axis (m²)."""
    sums, counts = np.zeros(MAX_LAG + 1), np.zeros(MAX_LAG + 1)
    for e in errors:
        ok = np.isfinite(e).all(axis=2)
        ok &= np.linalg.norm(np.nan_to_num(e), axis=2) <= threshold
        v = np.where(ok[..., None], np.nan_to_num(e), 0.0)
        for d in range(MAX_LAG + 1):
            for a, b, pa, pb in (
                (v[:, : GRID_SIZE - d], v[:, d:], ok[:, : GRID_SIZE - d], ok[:, d:]),
                (v[: GRID_SIZE - d], v[d:], ok[: GRID_SIZE - d], ok[d:]),
            ):
                both = pa & pb
                sums[d] += (a * b).sum(axis=2)[both].sum()
                counts[d] += 3 * both.sum()
    return sums / np.maximum(counts, 1)


def fit_coordinate_noise(errors: list[np.ndarray], weights: np.ndarray | None = None) -> dict:
    """``{"coord_noise_m", "coord_smooth_m", "coord_smooth_cells", "outlier_fraction"[, "weight_range"]}``
    fitted to (64, 64, 3) error grids (metres, NaN where invalid; module docstring), and to the network's
    weights (M,) on its cells when given."""
    stats = coordinate_stats(errors)
    if not stats["cells"]:
        raise ValueError("fit_coordinate_noise: no cell has both a prediction and a ground truth")
    C = _autocovariance(errors, OUTLIER_FACTOR * stats["median_mm"] / 1000)
    lags = np.arange(1, MAX_LAG + 1)
    good = C[1:] > 0.02 * C[0]  # the lags the smooth part still shows through
    if good.sum() >= 2:
        slope, intercept = np.polyfit(lags[good] ** 2, np.log(C[1:][good]), 1)
        smooth_var = min(float(np.exp(intercept)), float(C[0]))
        cells = float(np.clip(np.sqrt(-1 / (4 * slope)) if slope < 0 else 4 * MAX_LAG, 0.5, 4 * MAX_LAG))
    else:  # no correlation beyond a cell: white noise
        smooth_var, cells = 0.0, 1.0
    out = {
        "coord_noise_m": float(np.sqrt(max(C[0] - smooth_var, 0.0))),
        "coord_smooth_m": float(np.sqrt(smooth_var)),
        "coord_smooth_cells": cells,
        "outlier_fraction": stats["outlier_fraction"],
    }
    if weights is not None and len(weights):
        out["weight_range"] = tuple(float(np.percentile(weights, q)) for q in (10, 90))
    return out


# --- one validation set ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CalibrateTask:
    """``invoke calibrate-observations``: a validation set with the network's correspondences, and the file."""

    data: str  # suite:DIR: a validation set (never the test set) with invoke correspondences' files beside it
    out: Path  # the fitted SimulationConfig (.yaml); the report goes beside it as <stem>.json
    limit: PositiveInt | None = None  # measure at most this many views
    seed: Seed = 0  # the simulation seed the YAML carries


def _grid_errors(
    x3d: np.ndarray, x2d: np.ndarray, valid: np.ndarray, coords: np.ndarray, symmetry: Symmetry
) -> np.ndarray:
    """(64, 64, 3) predicted − GT coordinates (metres) on the grid, NaN off ``valid`` (N,) cells; the GT taken in
    the equivalent frame of the object's symmetries nearest the prediction (the network may answer in any)."""
    gt, _ = read_at_cells(coords, x2d)
    err = np.full((len(x2d), 3), np.nan)
    if valid.any():
        err[valid] = x3d[valid] - equivalent_gt(x3d[valid], gt[valid], symmetry)
    return err.reshape(GRID_SIZE, GRID_SIZE, 3)


def _view_truth(ds: SuiteDataset, key: str, view: int) -> tuple:
    """(annotation, coordinate map (H, W, 3) metres, visible object mask (H, W) bool) of one view."""
    coords = read_exr(ds.view_path(key, view, "object_coords"))[..., :3]
    return ds.view(key, view), coords, read_mask(ds.view_path(key, view, "object_mask"))


def _measure_view(ds: SuiteDataset, key: str, view: int, detector, symmetry: Symmetry) -> dict:
    """What the detector and the network give on one view: keypoints (25, 3), grid errors (64, 64, 3)."""
    ann, coords, visible = _view_truth(ds, key, view)
    path = ds.view_path(key, view, "params").parent / f"k{view:02d}_epropnp.pkl"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such file; write the coordinate network's correspondences first "
            f"(invoke correspondences --checkpoint COORDS_RUN --data suite:{ds.root})"
        )
    pred = read_epropnp(path)
    on, _ = read_at_cells(visible, pred.x2d)
    valid = on & (pred.w2d.sum(axis=1) > 0)
    return {
        "gt": ann.body25_2d,
        "keypoints": detector(read_image(ds.view_path(key, view, "color"))[:, :, ::-1], box=ann.hoi_box),
        "errors": _grid_errors(pred.x3d, pred.x2d, valid, coords, symmetry),
        "weights": pred.w2d[valid].reshape(-1),
    }


def _simulate_view(
    ds: SuiteDataset, key: str, view: int, tpl, symmetry: Symmetry, cfg: SimulationConfig
) -> dict:
    """What the simulation with ``cfg`` gives on the same view, in the same form as :func:`_measure_view`."""
    ann, coords, visible = _view_truth(ds, key, view)
    seeds = np.random.SeedSequence(sample_seed(cfg.seed, "calibration", key, view)).spawn(2)
    rk, rg = (np.random.default_rng(s) for s in seeds)  # one stream each: a grid setting moves no keypoint
    x2d, x3d, w2d = simulate_grid(coords, visible, ann.object_box, tpl.vertices, cfg, rg)
    return {
        "gt": ann.body25_2d,
        "keypoints": simulate_keypoints(ann.body25_2d, cfg, rk),
        "errors": _grid_errors(x3d, x2d, w2d.sum(axis=1) > 0, coords, symmetry),
    }


def _figures(views: list[dict]) -> dict:
    """The keypoint and correspondence figures of measured or simulated views."""
    return {
        "keypoints": _keypoint_figures(
            np.stack([v["keypoints"] for v in views]), np.stack([v["gt"] for v in views])
        ),
        "correspondences": coordinate_stats([v["errors"] for v in views]),
    }


def _keypoint_figures(detected: np.ndarray, gt: np.ndarray) -> dict:
    e = keypoint_errors(detected, gt, joints=DETECTED_JOINTS)
    swapped, usable = swapped_pairs(detected, gt)
    return {
        "median_px": e["median_px"], "p90_px": e["p90_px"], "miss_rate": e["miss_rate"],
        "swap_rate": float(swapped.sum() / usable.sum()) if usable.any() else None,
    }  # fmt: skip


def calibrate_observations(task: CalibrateTask, *, progress=print) -> tuple[SimulationConfig, dict]:
    """Measure the detector and the network on ``task.data``, fit the simulation to them, write the YAML and the
    report (module docstring); returns the fitted config and the report."""
    out = check_output_file(Path(task.out), key="out", suffix=".yaml")
    kind, _, root = task.data.partition(":")
    if kind != "suite" or not root:
        raise ValueError(f"--data {task.data}: calibrate-observations measures on a rendered set, suite:DIR")
    ds = SuiteDataset(root)
    ids = [(k, v) for k in ds.instance_ids() for v in ds.views(k)][: task.limit]
    templates, detector, symmetries = ds.templates(), LazyBody25Detector(), {}
    for name in {ds.view(k, v).instance.object_name for k, v in ids}:
        tpl = templates.get(name)
        symmetries[name] = template_symmetry(tpl.vertices, tpl.faces)
    name_of = {(k, v): ds.view(k, v).instance.object_name for k, v in ids}
    views = []
    for i, (key, view) in enumerate(ids):
        views.append(_measure_view(ds, key, view, detector, symmetries[name_of[key, view]]))
        if progress and (i + 1) % 16 == 0:
            progress(f"  measured {i + 1} / {len(ids)} views")
    stack = lambda name: np.stack([v[name] for v in views])  # noqa: E731
    fitted = fit_keypoint_noise(stack("keypoints"), stack("gt"))
    fitted |= fit_coordinate_noise(
        [v["errors"] for v in views], np.concatenate([v["weights"] for v in views])
    )
    cfg = replace(SimulationConfig(seed=task.seed), **fitted)
    simulated = [
        _simulate_view(ds, k, v, templates.get(name_of[k, v]), symmetries[name_of[k, v]], cfg) for k, v in ids
    ]
    report = {
        "data": str(Path(root).resolve()), "views": len(ids), "fitted": config_to_dict(cfg),
        "measured": _figures(views), "simulated_with_fit": _figures(simulated),
    }  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out)
    atomic_write_json(out.with_suffix(".json"), report)
    return cfg, report


def format_calibration(report: dict, out: Path) -> str:
    """The one-screen summary: measured against simulated with the fit."""
    m, s = report["measured"], report["simulated_with_fit"]
    f = report["fitted"]

    def kp(d):
        return f"median {d['median_px']:.1f} px, p90 {d['p90_px']:.1f} px, missed {100 * d['miss_rate']:.1f} %, swapped {100 * (d['swap_rate'] or 0):.1f} %"

    def co(d):
        return f"median {d['median_mm']:.1f} mm, p90 {d['p90_mm']:.1f} mm, outliers {100 * d['outlier_fraction']:.1f} %"

    return "\n".join([
        f"== calibrate-observations: {report['views']} views of {report['data']} ==",
        f"keypoints        measured: {kp(m['keypoints'])}",
        f"                 simulated: {kp(s['keypoints'])}",
        f"correspondences  measured: {co(m['correspondences'])}",
        f"                 simulated: {co(s['correspondences'])}",
        f"fitted: keypoint_noise_px {f['keypoint_noise_px']:.2f}, keypoint_dropout {f['keypoint_dropout']:.3f}, "
        f"keypoint_swap {f['keypoint_swap']:.3f}, coord_noise_m {f['coord_noise_m']:.4f}, coord_smooth_m "
        f"{f['coord_smooth_m']:.4f}, coord_smooth_cells {f['coord_smooth_cells']:.1f}, outlier_fraction "
        f"{f['outlier_fraction']:.3f}",
        f"wrote {out} and {out.with_suffix('.json')}; evaluate with: invoke evaluate --simulation {out} …",
    ])  # fmt: skip
