"""``python -m train.coords.measure``: the pose error of a PnP on correspondence files against a suite set's GT.

::

    python -m train.coords.measure --data suite:DIR [--correspondences PRED] [--out errors.json]

For every view of ``DIR`` whose object is in view and whose EPro-PnP file exists (``PRED/<instance>/k<VV>_
epropnp.pkl``, what ``invoke correspondences --data suite:DIR --out PRED`` writes; without
``--correspondences``, the file beside the view), :func:`train.coords.pnp.solve_pnp` reads a pose from the
file and it is compared with the view's GT object pose:

* ``rotation_deg``: the plain rotation error; ``rotation_sym_deg``: against the nearest pose equivalent under
  the object's rotational symmetries (:mod:`train.coords.symmetry`, read from the set's templates; none for
  a sphere, whose every rotation is right); ``translation_cm``;
* ``coord_error_mm``: the mean 3D distance between the file's ``x3d`` and the rendered object coordinate of
  the visible cells, after the best symmetry (for a sphere, the best rotation: a Kabsch fit);
* ``chance_rotation_sym_deg``: the same rotation error for a uniformly random rotation (seeded), the level of a
  network that has learnt nothing.

Medians per object and over all views (a view where the PnP finds no pose counts in ``failed``) are printed
and, with ``--out``, written as JSON.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hoi.cli import add_flags, exit_status, option_flags, parse_flags
from hoi.datasets.epropnp import read_at_cells, read_epropnp
from hoi.datasets.masks import read_mask
from hoi.datasets.suite import SuiteDataset
from hoi.io.atomic import atomic_write_json
from render.exr import read_exr
from train.coords.pnp import pose_error, solve_pnp
from train.coords.predict import SUITE_FILE
from train.coords.symmetry import Symmetry, symmetric_rotation_error, template_symmetry
from train.data.sample import parse_source

__all__ = [
    "MEASURE_FLAGS",
    "MeasureTask",
    "coordinate_error",
    "equivalent_gt",
    "measure_main",
    "measure_pose_errors",
]

METRICS = ("rotation_deg", "rotation_sym_deg", "translation_cm", "coord_error_mm", "chance_rotation_sym_deg")


@dataclass(frozen=True)
class MeasureTask:
    """``python -m train.coords.measure``: the GT set, the correspondence files, the report."""

    data: str  # suite:DIR: the views and their GT poses
    correspondences: Path | None = (
        None  # PRED/<instance>/k<VV>_epropnp.pkl; default: the files beside the views
    )
    out: Path | None = None  # JSON report (medians per object and over all)
    keep: float = 0.25  # solve_pnp: the cells whose mean weight is within this share of the largest


MEASURE_FLAGS = option_flags(MeasureTask)


def equivalent_gt(x3d: np.ndarray, x_gt: np.ndarray, symmetry: Symmetry) -> np.ndarray:
    """The GT template points ``x_gt`` (N, 3) as the equivalent ``Sᵀ x_gt`` nearest (in mean distance) to the
    predicted ``x3d`` (N, 3): a symmetric object's prediction may be in any of its equivalent frames (a sphere's:
    the best rotation, by a Kabsch fit)."""
    if symmetry.sphere:
        U, _, Vt = np.linalg.svd(x_gt.T @ x3d)  # Q = argmin Σ ‖x3d − Q x_gt‖² over rotations
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        candidates = (x_gt @ (U @ D @ Vt))[None]
    else:
        candidates = np.einsum("gji,nj->gni", symmetry.rotations, x_gt)
    return candidates[np.linalg.norm(candidates - x3d[None], axis=-1).mean(axis=1).argmin()]


def coordinate_error(x3d: np.ndarray, x_gt: np.ndarray, symmetry: Symmetry) -> float:
    """Mean distance (m) between predicted ``x3d`` (N, 3) and GT ``x_gt`` (N, 3) template points, after the
    best of the GT's equivalents (:func:`equivalent_gt`)."""
    return float(np.linalg.norm(equivalent_gt(x3d, x_gt, symmetry) - x3d, axis=-1).mean())


def _view_errors(ds: SuiteDataset, key: str, view: int, path: Path, symmetry: Symmetry, task, rng) -> dict:
    ann = ds.view(key, view)
    pred = read_epropnp(path)
    R_gt, t_gt = ann.instance.object_pose()
    on, _ = read_at_cells(read_mask(ds.view_path(key, view, "object_mask")).astype(bool), pred.x2d)
    x_gt, _ = read_at_cells(read_exr(ds.view_path(key, view, "object_coords")), pred.x2d)
    row = {
        "object": ann.instance.object_name,
        "coord_error_mm": 1000 * coordinate_error(pred.x3d[on], x_gt[on], symmetry) if on.any() else None,
        "chance_rotation_sym_deg": symmetric_rotation_error(Rotation.random(random_state=rng).as_matrix(), R_gt, symmetry),
    }  # fmt: skip
    solved = solve_pnp(pred.x3d, pred.x2d, pred.w2d, ann.K, keep=task.keep)
    if solved is None:
        return {**row, "failed": True}
    rot, trans = pose_error(*solved, R_gt, t_gt)
    sym = symmetric_rotation_error(solved[0], R_gt, symmetry)
    return {**row, "failed": False, "rotation_deg": rot, "rotation_sym_deg": sym, "translation_cm": trans}


def _summary(rows: list[dict]) -> dict:
    out: dict = {"views": len(rows), "failed": sum(r["failed"] for r in rows)}
    for m in METRICS:
        values = [r[m] for r in rows if r.get(m) is not None]
        out[m] = float(np.median(values)) if values else None
    return out


def measure_pose_errors(task: MeasureTask) -> dict:
    """``{"objects": {name: summary}, "all": summary, "views": [per-view rows]}`` (module docstring)."""
    ds = SuiteDataset(parse_source(task.data)[1])
    templates, symmetries = ds.templates(), {}
    rng = np.random.default_rng(0)
    rows = []
    for key in ds.instance_ids():
        for view in ds.views(key):
            ann = ds.view(key, view)
            beside = ds.view_path(key, view, "params").parent
            folder = task.correspondences / key if task.correspondences is not None else beside
            path = folder / SUITE_FILE.format(view=view)
            if ann.object_box is None or not path.is_file():
                continue
            name = ann.instance.object_name
            if name not in symmetries:
                t = templates.get(name)
                symmetries[name] = template_symmetry(t.vertices, t.faces)
            rows.append(
                {
                    "view": f"{key}/k{view:02d}",
                    **_view_errors(ds, key, view, path, symmetries[name], task, rng),
                }
            )
    if not rows:
        raise ValueError(
            f"{task.data}: no view has a correspondence file (looked in {task.correspondences or 'the views'})"
        )
    names = sorted({r["object"] for r in rows})
    objects = {n: _summary([r for r in rows if r["object"] == n]) for n in names}
    return {"objects": objects, "all": _summary(rows), "views": rows}  # fmt: skip


def _table(report: dict) -> str:
    def cell(v):
        return "—" if v is None else f"{v:.1f}"

    titles = ("rot°", "rot° sym", "trans cm", "coord mm", "chance°")  # METRICS, in order
    lines = [f"{'object':12s} {'views':>5s} {'failed':>6s} " + "  ".join(f"{t:>8s}" for t in titles)]
    for name, s in [*report["objects"].items(), ("all", report["all"])]:
        values = "  ".join(f"{cell(s[m]):>8}" for m in METRICS)
        lines.append(f"{name:12s} {s['views']:5d} {s['failed']:6d} {values}")
    return "\n".join(lines)


def measure_main(task: MeasureTask) -> dict:
    """Measure, print the table, write ``--out``."""
    report = measure_pose_errors(task)
    print(_table(report))
    if task.out is not None:
        atomic_write_json(task.out, report)
    return report


def main(argv=None) -> int:
    parser = add_flags(
        argparse.ArgumentParser(prog="python -m train.coords.measure", description=__doc__.split("\n")[0]),
        MEASURE_FLAGS,
    )
    args = parse_flags(parser, argv)
    return exit_status(lambda: measure_main(MEASURE_FLAGS.from_namespace(args)), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
