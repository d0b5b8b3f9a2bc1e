"""``invoke correspondences``: a trained coordinate network's 2D–3D correspondences, in EPro-PnP's layout.

For each image and object box, :func:`predict_correspondences` gives ``{x3d (4096, 3), x2d (4096, 2),
w2d (4096, 2)}`` float32 as StackFLOW's EPro-PnP pickles hold them (docs/method.md §9.3): x3d metres in the
centred template, x2d full-resolution pixels of the 64 × 64 grid over the square crop (side 1.5 · max side of
the box), w2d ≥ 0 per pixel. :func:`correspondences_main` writes them:

* ``--data suite:DIR``: every view, in the GT amodal object box, to ``k<VV>_epropnp.pkl`` beside the view
  (where ``evaluate --observations real`` reads them), or under ``--out`` in the same layout;
* ``--images DIR --boxes FILE``: the photos a JSON file names, ``{"<image path relative to DIR>": {"box":
  [x1, y1, x2, y2], "object": NAME}}``, to ``<out>/<image stem>.object_coor.<NAME>.pkl`` (the official demo's
  naming, a ``.color`` before the extension dropped as there; ``reconstruct --correspondences`` reads it).

Every file is checked and written atomically; the files of a run are planned (and their folders checked to
lie inside the output) before the first is written.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from hoi.datasets.epropnp import write_epropnp
from hoi.datasets.masks import read_image
from hoi.datasets.suite import SuiteDataset, inside
from hoi.io.bounds import read_json
from hoi.io.paths import input_file
from train.coords.data import grid_crop
from train.coords.network import CoordsNet, pixel_weights
from train.coords.run import load_coords_model
from train.data.sample import parse_source

__all__ = ["CorrespondencesTask", "correspondences_main", "predict_correspondences"]

SUITE_FILE = "k{view:02d}_epropnp.pkl"  # beside each view: what evaluate --observations real reads


@dataclass(frozen=True)
class CorrespondencesTask:
    """``invoke correspondences``: the network, the images (a suite set, or photos and their boxes), the output."""

    checkpoint: Path  # a train-coords run folder (its best.pt, else last.pt) or checkpoint file
    data: str | None = None  # suite:DIR: every view in its GT object box
    images: Path | None = None  # a folder of photos (with --boxes)
    boxes: Path | None = (
        None  # JSON {"<photo relative to --images>": {"box": [x1, y1, x2, y2], "object": NAME}}
    )
    out: Path | None = None  # output folder (suite: default beside each view; photos: required)
    batch_size: int = 16
    device: str = "cpu"


@torch.no_grad()
def predict_correspondences(
    model: CoordsNet, images: list[np.ndarray], boxes: list, objects: list[str]
) -> list[dict[str, np.ndarray]]:
    """One batch: ``images`` (H, W, 3) uint8 RGB, inclusive xyxy ``boxes`` and object names →
    ``[{x3d, x2d, w2d}]`` float32 in the official layout."""
    crops = [grid_crop(im, box, model.input_size) for im, box in zip(images, boxes, strict=True)]
    device = next(model.parameters()).device
    x = torch.from_numpy(np.stack([c["image"] for c in crops])).to(device)
    label = torch.tensor([model.object_names.index(o) for o in objects], device=device)
    noc, w = model(x, label)
    side = torch.tensor([float(c["side"]) for c in crops], device=device)
    w2d = pixel_weights(w.permute(0, 2, 3, 1).reshape(len(crops), -1, 2), side)
    x3d = noc.permute(0, 2, 3, 1).reshape(len(crops), -1, 3) * model.half_extents[label][:, None]
    return [
        {"x3d": x3d[i].cpu().numpy().astype(np.float32), "x2d": crops[i]["x2d"], "w2d": w2d[i].cpu().numpy().astype(np.float32)}
        for i in range(len(crops))
    ]  # fmt: skip


def _suite_jobs(spec: str, out: Path | None, names: list[str]) -> Iterator[tuple]:
    ds = SuiteDataset(parse_source(spec)[1])
    for key in ds.instance_ids():
        for view in ds.views(key):
            ann = ds.view(key, view)
            name = ann.instance.object_name
            if ann.object_box is None:
                continue  # the object is out of view: no grid to place
            if name not in names:
                raise ValueError(f"{spec}: {key}: object {name!r} is not one the network knows ({names})")
            beside = ds.view_path(key, view, "params").parent
            target = (out / key if out is not None else beside) / SUITE_FILE.format(view=view)
            if out is not None:
                inside(out, target, what="correspondence file")
            yield ds.view_path(key, view, "color"), ann.object_box, name, target


def _photo_jobs(images: Path, boxes: Path, out: Path, names: list[str]) -> Iterator[tuple]:
    spec = read_json(input_file(boxes, "--boxes"))
    if not isinstance(spec, dict) or not spec:
        raise ValueError(
            f"{boxes}: expected a JSON object {{photo: {{box, object}}}} with at least one photo"
        )
    for rel, entry in spec.items():
        where = f"{boxes}: {rel!r}"
        box, name = (entry.get("box"), entry.get("object")) if isinstance(entry, dict) else (None, None)
        if not (isinstance(box, list) and len(box) == 4 and all(isinstance(v, (int, float)) for v in box)):
            raise ValueError(f"{where}: field 'box' must be [x1, y1, x2, y2] pixels")
        if not box[2] > box[0] or not box[3] > box[1]:
            raise ValueError(f"{where}: field 'box' needs x2 > x1 and y2 > y1, got {box}")
        if name not in names:
            raise ValueError(f"{where}: field 'object' {name!r} is not one the network knows ({names})")
        photo = images / rel
        inside(images, photo, what="photo")
        stem = Path(rel).with_suffix("")
        stem = (
            stem.with_suffix("") if stem.suffix == ".color" else stem
        )  # X.color.jpg → X.object_coor.<obj>.pkl
        target = out / f"{stem}.object_coor.{name}.pkl"
        inside(out, target, what="correspondence file")
        yield photo, tuple(box), name, target


def correspondences_main(task: CorrespondencesTask) -> list[Path]:
    """Write the correspondence files ``task`` names; returns them in order (module docstring)."""
    if (task.data is None) == (task.images is None):
        raise ValueError("correspondences: give --data suite:DIR, or --images DIR with --boxes FILE")
    model, cfg = load_coords_model(task.checkpoint, task.device)
    names = list(cfg.objects)
    if task.data is not None:
        jobs = list(_suite_jobs(task.data, task.out, names))
    else:
        if task.boxes is None or task.out is None:
            raise ValueError("correspondences --images: also give --boxes FILE and --out DIR")
        jobs = list(_photo_jobs(task.images, task.boxes, task.out, names))
    written = []
    for start in tqdm(
        range(0, len(jobs), task.batch_size), desc="correspondences", unit="batch", leave=False
    ):
        chunk = jobs[start : start + task.batch_size]
        images = [read_image(job[0]) for job in chunk]
        preds = predict_correspondences(model, images, [j[1] for j in chunk], [j[2] for j in chunk])
        for job, pred in zip(chunk, preds, strict=True):
            job[3].parent.mkdir(parents=True, exist_ok=True)
            write_epropnp(job[3], **pred)
            written.append(job[3])
    return written
