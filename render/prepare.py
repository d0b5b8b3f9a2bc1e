"""``invoke prepare``: what StackFLOW's preprocessing derives for real frames and the releases do not ship
(docs/datasets.md §3.3), rendered here from the ground-truth object fit and the calibration.

For every (frame, camera) of a BEHAVE or InterCap split:

* the **un-occluded (amodal) object mask**, uint8 0/255 JPEG, and the **object-coordinate map**
  ``{u, l, h, w, coor}`` (the centred-template coordinates of the surface the camera sees; an empty dict when
  the object is out of view), both at half resolution with the intrinsics halved (1024 × 768 for BEHAVE,
  960 × 540 for InterCap), in StackFLOW's layout: BEHAVE ``object_coor_maps/<seq>/<frame>/k<c>.mask_full.jpg``
  and ``k<c>.obj_coor.pkl``; InterCap ``object_coor_maps/<sub>/<obj>/Seg_<n>/Frames_Cam<c>/obj_full_mask/
  <frame>.jpg`` and ``obj_coor/<frame>.pkl``;
* the **visible ratio** of docs/method.md §8 where the files it needs are there (BEHAVE: the visible object
  mask over the amodal one; InterCap: 1 − amodal ∩ StackFLOW's person mask over amodal), in the summary file.

The object alone is rasterised once per view (:meth:`render.raster.RasterRenderer.render_amodal`). Each file
is written atomically and a view whose two files exist is not rendered again, so a killed run resumes where
it stopped; ``--shard I/N`` takes every N-th view from the I-th, so N machines share a split. A frame of the
split without its fits is listed in the summary, not fatal. The files go under the dataset root (where the
readers look for them) and nowhere else: ``object_coor_maps/``, with the summary
``object_coor_maps/prepare_<split>[_shard<I>of<N>].json``.
"""

from __future__ import annotations

import pickle
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import cv2
import numpy as np
from tqdm import tqdm

from hoi.config import Check, NonNegativeInt, PositiveInt
from hoi.datasets.behave import BehaveDataset, HOIAnnotation, behave_image_id
from hoi.datasets.intercap import InterCapDataset, intercap_image_id, intercap_split_sequences
from hoi.datasets.masks import amodal_and_visible, find_mask, mask_bbox, read_mask, visible_ratio
from hoi.io.atomic import atomic_write_bytes, atomic_write_json
from hoi.io.paths import input_folder
from hoi.jobs.failures import InstanceFailures
from hoi.jobs.ray_pool import PoolActor, map_on_actors
from hoi.objects import load_object_mesh
from render.raster import RasterRenderer
from render.scene import Camera, MeshLayer

__all__ = [
    "PrepareActor",
    "PrepareTask",
    "PreparedView",
    "ViewPreparer",
    "format_prepare",
    "half_resolution_camera",
    "prepare",
    "prepare_views",
    "render_view",
    "template_layer",
    "write_view",
]

KINDS = ("behave", "intercap")
SUMMARY = "prepare_{split}{shard}.json"


@dataclass(frozen=True)
class PrepareTask:
    """``invoke prepare``: which dataset and split, and which share of its views (:func:`prepare` takes it)."""

    data: str  # behave:ROOT | intercap:ROOT
    split: Literal["train", "test", "all"] = "train"  # BEHAVE's split.json / StackFLOW's intercap_split.json
    # I/N: prepare only every N-th view from the I-th (N machines, one shard each)
    shard: Annotated[tuple[NonNegativeInt, PositiveInt], Check(lambda s: s[0] < s[1], "I < N")] = (0, 1)
    intercap_split: Path | None = None  # InterCap's split file (default ROOT/intercap_split.json)
    limit: PositiveInt | None = None  # prepare at most this many views of the shard (a quick look)
    # local (this process) | ray (views on Ray actors; the root must be a path every node reaches)
    executor: Literal["local", "ray"] = "local"
    # with --executor ray: none starts a local cluster; auto joins this node's; or HOST:PORT
    address: str | None = None


@dataclass(frozen=True)
class PreparedView:
    """One (frame, camera) to prepare: its annotation and where its files go and come from."""

    ann: HOIAnnotation
    mask: Path  # the amodal mask this writes
    coor: Path  # the coordinate map this writes
    visible: Path | None  # BEHAVE's visible object mask (the ratio's numerator), if the dataset has one
    person: Path | None  # InterCap: StackFLOW's person mask (the ratio's occluder)


def half_resolution_camera(ann: HOIAnnotation) -> Camera:
    """The camera of StackFLOW's half-resolution renders, seen from the object: the intrinsics halved, as its
    preprocessing halves them, the image sides halved, and as "world" the centred template's frame, so that
    the world → camera transform is the object's pose in the camera."""
    K = np.asarray(ann.K, dtype=np.float64).copy()
    K[:2] /= 2.0
    width, height = (int(s) // 2 for s in ann.image_size)
    R, t = ann.object_in_camera()
    return Camera(K, R, t, width, height)


def template_layer(template) -> MeshLayer:
    """The centred template (``vertices``, ``faces``) as the object layer of :func:`render_view`, in its own
    frame: one layer serves every view of the object, so the renderer uploads its mesh once."""
    vertices = np.asarray(template.vertices, dtype=np.float64)
    return MeshLayer("object", vertices, np.asarray(template.faces), template_vertices=vertices)


def render_view(renderer: RasterRenderer, ann: HOIAnnotation, layer: MeshLayer) -> tuple[np.ndarray, dict]:
    """(amodal mask (h, w) bool, coordinate-map record) of one view at half resolution; ``layer``: the
    :func:`template_layer` of the object the fit poses. The record's box is StackFLOW's: top row u, left column
    l, and h, w the extent between the first and last rows and columns (so the last ones fall outside); an
    empty dict when no pixel shows the object."""
    mask, coords = renderer.render_amodal(half_resolution_camera(ann), layer)
    if not mask.any():
        return mask, {}
    l, u, x2, y2 = mask_bbox(mask)
    h, w = y2 - u, x2 - l
    return mask, {"u": u, "l": l, "h": h, "w": w, "coor": np.ascontiguousarray(coords[u : u + h, l : l + w])}


def prepare_views(
    kind: str, root: Path, split: str, split_file=None
) -> tuple[list[PreparedView], dict[str, str]]:
    """Every (frame, camera) of the split with both fits, in dataset order, and what is not prepared: image
    ids without their fits, sequences (BEHAVE) or sequence_camera (InterCap) without images → why."""
    if kind == "behave":
        return _behave_views(BehaveDataset(root), split)
    if kind == "intercap":
        return _intercap_views(InterCapDataset(root), split, split_file)
    raise ValueError(f"--data: prepare reads behave:ROOT or intercap:ROOT, not {kind}:")


def _behave_views(ds: BehaveDataset, split: str) -> tuple[list[PreparedView], dict[str, str]]:
    names = ds.sequences() if split == "all" else ds.split()[split]
    views, missing = [], {}
    for sequence in names:
        if not ds.sequence_dir(sequence).is_dir():
            missing[sequence] = f"the sequence listed in split.json ({split}) is not under sequences/"
            continue
        kinects = ds.sequence_info(sequence).kinects
        fitted = {
            (a.frame, a.camera): a for k in kinects for a in ds.annotations(None, k, sequences=[sequence])
        }
        for frame in ds.frames(sequence):
            for k in kinects:
                ann = fitted.get((frame, k))
                if ann is None:
                    missing[behave_image_id(sequence, frame, k)] = "no person or object fit"
                    continue
                views.append(PreparedView(
                    ann, ds.full_mask_half_path(sequence, frame, k), ds.coor_map_path(sequence, frame, k),
                    find_mask(ds.object_mask_path(sequence, frame, k)), None,
                ))  # fmt: skip
    return views, missing


def _intercap_views(ds: InterCapDataset, split: str, split_file) -> tuple[list[PreparedView], dict[str, str]]:
    spec = f"intercap:{ds.root}"
    if split == "all":
        names = ds.sequences()
    else:
        names = intercap_split_sequences(spec, ds.root, split, split_file, setting="--intercap-split")[1]
    views, missing = [], {}
    for sequence in names:
        for c in range(1, 7):
            if not ds.image_dir(sequence, c).is_dir():
                missing[f"{sequence}_{c}"] = f"no images at {ds.image_dir(sequence, c)}"
                continue
            fitted = {a.frame: a for a in ds.annotations([sequence], camera=c)}
            for frame in ds.frames(sequence, c):
                ann = fitted.get(frame)
                if ann is None:
                    missing[intercap_image_id(sequence, c, frame)] = "no SMPL-X or object fit for this frame"
                    continue
                views.append(PreparedView(
                    ann, ds.full_mask_path(sequence, c, frame), ds.coor_map_path(sequence, c, frame), None,
                    ds.person_mask_path(sequence, c, frame),
                ))  # fmt: skip
    return views, missing


class ViewPreparer:
    """Renders and writes views: one rasteriser per image size and each template loaded once, for the life of
    a process (the local loop's, or a Ray actor's)."""

    def __init__(self) -> None:
        self.renderers: dict[tuple[int, int], RasterRenderer] = {}
        self.layers: dict[Path, MeshLayer] = {}

    def view(self, view: PreparedView) -> None:
        """Render ``view`` and write its two files."""
        ann = view.ann
        if ann.object_template not in self.layers:
            self.layers[ann.object_template] = template_layer(load_object_mesh(ann.object_template))
        cam = half_resolution_camera(ann)
        if (cam.width, cam.height) not in self.renderers:
            self.renderers[cam.width, cam.height] = RasterRenderer(
                width=cam.width, height=cam.height, shadows=False
            )
        mask, record = render_view(
            self.renderers[cam.width, cam.height], ann, self.layers[ann.object_template]
        )
        write_view(view, mask, record)

    def close(self) -> None:
        for renderer in self.renderers.values():
            renderer.close()
        self.renderers = {}


class PrepareActor(PoolActor):
    """One :class:`ViewPreparer` per Ray actor process (the name ``ps`` and ``ray status`` show)."""

    def __init__(self):
        super().__init__(ViewPreparer)


def prepare(task: PrepareTask, *, progress: bool = True) -> dict:
    """Render and write the views of ``task``'s shard that are not there yet, here or on Ray actors (each
    writes its views' files into the root, which every node must reach); returns and writes the summary."""
    kind, sep, rest = task.data.partition(":")
    if not sep or kind not in KINDS:
        raise ValueError(f"--data {task.data}: prepare reads behave:ROOT or intercap:ROOT")
    root = input_folder(rest, "--data").resolve()
    views, missing = prepare_views(kind, root, task.split, task.intercap_split)
    if not views and not missing:
        raise ValueError(f"--data {task.data}: the {task.split} split has no frame to prepare")
    index, count = task.shard
    mine = views[index::count][: task.limit]
    todo = [v for v in mine if not (v.mask.is_file() and v.coor.is_file())]
    start = time.perf_counter()
    if task.executor == "ray":
        failed = _prepare_on_ray(todo, task.address, progress)
    else:
        failed = _prepare_here(todo, f"prepare {kind} {task.split}", progress)
    ratios, ratio_errors = {}, {}
    for v in mine:
        if v.ann.img_id not in failed:
            try:
                ratios[v.ann.img_id] = _visible_ratio(v)
            except (OSError, ValueError) as err:  # an unreadable or mis-sized mask: no ratio, and why
                ratios[v.ann.img_id], ratio_errors[v.ann.img_id] = None, f"{type(err).__name__}: {err}"
    shard = "" if count == 1 else f"_shard{index}of{count}"
    summary = {
        "data": f"{kind}:{root}", "split": task.split, "shard": [index, count], "views": len(mine),
        "rendered": len(todo) - len(failed), "already_there": len(mine) - len(todo),
        "seconds": time.perf_counter() - start, "missing": {"count": len(missing), "views": missing},
        "visible_ratio": ratios, "visible_ratio_errors": ratio_errors,
    }  # fmt: skip
    if failed:
        summary["failed"] = failed
    (root / "object_coor_maps").mkdir(exist_ok=True)
    atomic_write_json(root / "object_coor_maps" / SUMMARY.format(split=task.split, shard=shard), summary)
    if failed:
        raise InstanceFailures(failed, summary, unit="view", done="prepared")
    return summary


def _prepare_here(todo: list[PreparedView], label: str, progress: bool) -> dict[str, str]:
    """The views in this process; a view that fails is reported by its image id and the others go on."""
    preparer, failed = ViewPreparer(), {}
    try:
        for view in tqdm(todo, unit="view", disable=not progress, desc=label):
            try:
                preparer.view(view)
            except (OSError, ValueError, RuntimeError) as err:  # a broken template or file: that view only
                failed[view.ann.img_id] = f"{type(err).__name__}: {err}"
    finally:
        preparer.close()
    return failed


def _prepare_on_ray(todo: list[PreparedView], address: str | None, progress: bool) -> dict[str, str]:
    """The views on Ray actors, one call each; the failed ones by image id with their errors."""
    bar = tqdm(total=len(todo), unit="view", disable=not progress, desc="prepare on ray")
    jobs = [(v.ann.img_id, "view", (v,)) for v in todo]
    failed = map_on_actors(
        PrepareActor, (), jobs, lambda key, _: bar.update(1), address=address, progress=progress
    )
    bar.close()
    return failed


def write_view(view: PreparedView, mask: np.ndarray, record: dict) -> None:
    """The coordinate map, then the mask, each atomically: a view is done when both are there. A mask that is
    there without its map came with the dataset (this writes the map first), and is kept."""
    view.coor.parent.mkdir(parents=True, exist_ok=True)
    view.mask.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(view.coor, pickle.dumps(record, protocol=4))
    if view.mask.is_file():
        return
    ok, jpeg = cv2.imencode(".jpg", mask.astype(np.uint8) * 255, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise RuntimeError(f"{view.mask}: OpenCV could not encode the mask")
    atomic_write_bytes(view.mask, jpeg.tobytes())


def _visible_ratio(view: PreparedView) -> float | None:
    """docs/method.md §8's visible ratio of a prepared view, or None where the mask it needs is absent."""
    if view.visible is not None:
        shown = read_mask(view.visible)
        amodal, visible = amodal_and_visible(
            read_mask(view.mask), 2.0, shown.shape, visible=shown, source=view.mask
        )
    elif view.person is not None and view.person.is_file():
        person = read_mask(view.person)
        amodal, visible = amodal_and_visible(
            read_mask(view.mask), 2.0, person.shape, person=person, source=view.mask
        )
    else:
        return None
    return visible_ratio(visible, amodal)


def format_prepare(summary: dict) -> str:
    """The one-screen summary of a :func:`prepare` run."""
    ratios = [r for r in summary["visible_ratio"].values() if r is not None]
    lines = [
        f"== prepare {summary['data']} ({summary['split']}, shard {summary['shard'][0]}/{summary['shard'][1]}) ==",
        f"views {summary['views']}: rendered {summary['rendered']}, already there {summary['already_there']}, "
        f"{summary['seconds']:.1f} s",
    ]
    if ratios:
        lines.append(
            f"visible ratio: {len(ratios)} views, median {np.median(ratios):.2f}, "
            f"{sum(r > 0.3 for r in ratios)} above 0.3"
        )
    missing = summary["missing"]
    if missing["count"]:
        first = next(iter(missing["views"].items()))
        lines.append(
            f"not prepared: {missing['count']} without their fits (listed in the summary file), e.g. {first[0]}: {first[1]}"
        )
    return "\n".join(lines)
