"""Training samples of the object-coordinate network, read from the suite's renders (docs/correspondences.md).

A sample is one rendered view of a ``suite:`` dataset: the colour image, the visible object mask, the
object-coordinate EXR (centred-template xyz of the visible surface, metres) and the view's annotation (K, the
object pose in the camera frame, the amodal object box). :func:`grid_crop` crops EPro-PnP's square (side
1.5 · max side of the amodal box, :func:`hoi.datasets.epropnp.grid_square`) and :func:`grid_targets` reads
the targets on the 64 × 64 grid over it, at the nearest pixel, as the simulated observations read them:

* ``image`` (3, S, S) float32 ImageNet-normalised crop, S = ``input_size``;
* ``noc`` (3, 64, 64) float32 normalised object coordinates ``x3d / half_extent`` (0 off the object);
* ``on`` (64, 64) float32 1 where the cell's pixel is on the visible object;
* ``x2d`` (4096, 2) float32 full-resolution pixels of the cells (row-major, y outer);
* ``K`` (3, 3), ``R`` (3, 3), ``t`` (3,) the camera and the object pose (template → camera, metres);
* ``half_extent`` (3,) metres, ``label`` the object's index in ``object_names``, ``side`` the crop side (px);
* ``symmetry`` (G, 3, 3) the object's rotational symmetries (the identity first, padded with it to the
  largest group of the set) and ``sphere`` (1.0 for a sphere), :mod:`train.coords.symmetry`.

Training draws a box jitter (centre shift and scale, CDPN's dynamic zoom-in) from (seed, epoch, sample id),
so an epoch's samples do not depend on the worker or the order they are read in.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from torch.utils.data import Dataset

from hoi.config import Check, Fraction, NonNegativeInt, Range, Seed
from hoi.datasets.epropnp import GRID_SIZE, epropnp_grid, grid_square, read_at_cells
from hoi.datasets.masks import read_image, read_mask
from hoi.datasets.suite import SuiteDataset, ViewAnnotation
from hoi.instance import sample_seed
from render.exr import read_exr
from train.coords.symmetry import IDENTITY, Symmetry, padded_rotations, template_symmetry
from train.data.crop import crop_affine, normalise, warp_image
from train.data.sample import parse_source, suite_split

__all__ = [
    "CoordsDataConfig",
    "CoordsDataset",
    "grid_crop",
    "grid_targets",
    "half_extent",
    "held_out",
    "jittered_box",
]


@dataclass(frozen=True)
class CoordsDataConfig:
    """Which renders the network learns from, and how a crop is drawn."""

    # suite:DIR sources (captured and augmented renders alike); their split.json, else a seeded split by instance
    sources: tuple[str, ...] = ()
    # held-out instances of a source without split.json (the validation set)
    test_fraction: Annotated[float, Range(0.0, 1.0, open_hi=True)] = 0.1
    # the share of each object's instances in the sources' training splits held out for validation as well,
    # chosen by a seeded coin per instance id over all the sources together (held_out)
    val_fraction: Annotated[float, Range(0.0, 1.0, open_hi=True)] = 0.0
    # crop side in pixels fed to the backbone (EPro-PnP: 256); a multiple of 32, the backbone's stride
    input_size: Annotated[int, Check(lambda s: s >= 64 and s % 32 == 0, "a multiple of 32, ≥ 64")] = 128
    min_visible_ratio: Fraction = 0.1  # views whose object is less visible than this are skipped
    shift: Fraction = 0.1  # training jitter: the box centre moves by U(−shift, shift) · box side per axis
    scale: Annotated[float, Range(0.0, 1.0, open_hi=True)] = 0.15  # training jitter: side × U(1 ∓ scale)
    seed: Seed = 0  # the jitter's and the split's seed
    # auto: each object's rotational symmetries from its template, resolved in the loss (train/coords/symmetry.py);
    # none: every object is taken as asymmetric
    symmetry: Literal["auto", "none"] = "auto"
    asymmetric: tuple[str, ...] = ()  # objects taken as asymmetric whatever their shape (a telling texture)
    num_workers: NonNegativeInt = 0


def half_extent(vertices: np.ndarray) -> np.ndarray:
    """(3,) half the axis-aligned extent of centred template vertices (V, 3): the NOC unit per axis, floored at
    1 mm so a flat object keeps a finite scale."""
    v = np.asarray(vertices, dtype=np.float64)
    return np.maximum((v.max(axis=0) - v.min(axis=0)) / 2, 1e-3)


def jittered_box(box, rng: np.random.Generator | None, shift: float, scale: float) -> tuple[float, ...]:
    """An inclusive xyxy box moved by ``U(−shift, shift)`` · its side and scaled by ``U(1 − scale, 1 + scale)``
    (the same box without ``rng``)."""
    x1, y1, x2, y2 = (float(v) for v in box)
    if rng is None:
        return x1, y1, x2, y2
    w, h = x2 - x1, y2 - y1
    cx, cy = (x1 + x2) / 2 + rng.uniform(-shift, shift) * w, (y1 + y2) / 2 + rng.uniform(-shift, shift) * h
    f = rng.uniform(1 - scale, 1 + scale)
    return cx - f * w / 2, cy - f * h / 2, cx + f * w / 2, cy + f * h / 2


def grid_crop(image: np.ndarray, box, input_size: int) -> dict[str, np.ndarray]:
    """EPro-PnP's square crop of ``image`` (H, W, 3) uint8 RGB around the xyxy ``box``: ``image`` (3, S, S)
    normalised, ``x2d`` (4096, 2) the grid's full-resolution pixels, ``side`` the crop side (px)."""
    x0, y0, side = grid_square(box)
    x2d = epropnp_grid(box)
    A = crop_affine((x0 + side / 2, y0 + side / 2), side, 0.0, input_size)
    return {
        "image": normalise(warp_image(image, A, input_size)),
        "x2d": x2d.astype(np.float32),
        "side": np.float32(side),
    }


def grid_targets(
    visible: np.ndarray, coords: np.ndarray, x2d: np.ndarray, extent: np.ndarray
) -> dict[str, np.ndarray]:
    """The targets at the grid cells ``x2d`` (4096, 2) pixels, read at the nearest pixel: ``noc`` (3, 64, 64)
    = ``coords`` (H, W, 3) template metres / ``extent`` (3,), 0 off the object, and ``on`` (64, 64) where
    ``visible`` (H, W) holds."""
    on, _ = read_at_cells(visible.astype(bool), x2d)
    xyz, _ = read_at_cells(coords, x2d)
    noc = np.where(on[:, None], xyz / extent, 0.0)
    return {
        "noc": noc.reshape(GRID_SIZE, GRID_SIZE, 3).transpose(2, 0, 1).astype(np.float32),
        "on": on.reshape(GRID_SIZE, GRID_SIZE).astype(np.float32),
    }


def held_out(objects: dict[str, str], fraction: float, seed: int) -> set[str]:
    """The validation instances among ``objects`` (instance id → object name): per object, the
    ``round(fraction · n)`` of its n instances (one at least, while it keeps one to train on) whose seeded
    coin is smallest. Per object, so a rare object is not left with a third of its few instances gone;
    the dataset draws it over the union of its sources, so the augmented renders of a held-out captured
    instance (the same id) are held out with it."""
    if fraction <= 0:
        return set()
    by_object: dict[str, list[str]] = {}
    for key, name in objects.items():
        by_object.setdefault(name, []).append(key)
    held: set[str] = set()
    for keys in by_object.values():
        n = min(max(round(fraction * len(keys)), 1), len(keys) - 1)
        held.update(sorted(keys, key=lambda k: sample_seed(seed, "coords-val", k))[:n])
    return held


_SYMMETRY_CACHE: dict[tuple, Symmetry] = {}


class CoordsDataset(Dataset):
    """Every view of the ``split`` instances of the suite sources, whose object is visible enough.

    ``object_names`` fixes the label order (the network's coordinate channels); an object outside it is an
    error naming the source. ``__getitem__`` returns the module docstring's arrays as tensors: ``K``,
    ``R``, ``t``, ``half_extent`` and ``label``.
    """

    def __init__(self, cfg: CoordsDataConfig, object_names: list[str], split: Literal["train", "test"]):
        self.cfg, self.object_names, self.split = cfg, list(object_names), split
        self.train = split == "train"
        self.epoch = 0
        self._sets: list[SuiteDataset] = []
        # (source index, instance id, view, its annotation): read once here, not again every epoch
        self.items: list[tuple[int, str, int, ViewAnnotation]] = []
        self.extents: dict[str, np.ndarray] = {}
        self.symmetries: dict[str, Symmetry] = {}
        sets = [self._open(spec) for spec in cfg.sources]
        # held out over the union of the sources: an instance id held out of one is held out of all
        trained = {k: ds.instance(k).object_name for ds, train, _ in sets for k in train}
        self._held = held_out(trained, cfg.val_fraction, cfg.seed)
        for spec, (ds, train, test) in zip(cfg.sources, sets, strict=True):
            self._add_source(spec, ds, train - self._held if self.train else test | (train & self._held))
        if not self.items:
            raise ValueError(
                f"coords data ({split}): no views in {list(cfg.sources)} after the split and the visible-ratio "
                f"filter (data.min_visible_ratio {cfg.min_visible_ratio})"
            )
        order = max(s.order for s in self.symmetries.values())
        self._symmetry = {n: padded_rotations(s, order) for n, s in self.symmetries.items()}

    def _open(self, spec: str) -> tuple[SuiteDataset, set[str], set[str]]:
        """(the source, its training instance ids, its test ids): its split.json, else the seeded split."""
        kind, path = parse_source(spec)
        if kind != "suite":
            raise ValueError(
                f"data.sources: {spec!r}: the coordinate network learns from suite: renders only"
            )
        ds, cfg = SuiteDataset(path), self.cfg
        train, _ = suite_split(Path(path), ds.instance_ids(), "train", cfg.seed, cfg.test_fraction)
        test, _ = suite_split(Path(path), ds.instance_ids(), "test", cfg.seed, cfg.test_fraction)
        return ds, train, test

    def _add_source(self, spec: str, ds: SuiteDataset, chosen: set[str]) -> None:
        templates = ds.templates()
        index = len(self._sets)
        self._sets.append(ds)
        for key in ds.instance_ids():
            if key not in chosen:
                continue
            name = ds.instance(key).object_name
            if name not in self.object_names:
                raise ValueError(
                    f"{spec}: {key}: object {name!r} is not in the network's {self.object_names}"
                )
            if name not in self.extents:
                template = templates.get(name)
                self.extents[name] = half_extent(template.vertices)
                self.symmetries[name] = self._template_symmetry(name, template)
            for view in ds.views(key):
                ann = ds.view(key, view)
                if ann.object_box is not None and ann.visible_ratio >= self.cfg.min_visible_ratio:
                    self.items.append((index, key, view, ann))

    def _template_symmetry(self, name: str, template) -> Symmetry:
        if self.cfg.symmetry == "none" or name in self.cfg.asymmetric:
            return IDENTITY
        key = (name, template.vertices.tobytes(), np.asarray(template.faces).tobytes())
        if key not in _SYMMETRY_CACHE:  # the train and validation sets read the same templates
            _SYMMETRY_CACHE[key] = template_symmetry(template.vertices, template.faces)
        return _SYMMETRY_CACHE[key]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def sample_id(self, i: int) -> str:
        """``<source position>/<instance>/kVV``: the seed of a view's jitter does not depend on where the
        source lies on disk, so the same renders in another folder train the same network."""
        index, key, view, _ = self.items[i]
        return f"{index}/{key}/k{view:02d}"

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        index, key, view, ann = self.items[i]
        ds, cfg = self._sets[index], self.cfg
        rng = (
            np.random.default_rng(sample_seed(cfg.seed, "coords", self.epoch, self.sample_id(i)))
            if self.train
            else None
        )
        box = jittered_box(ann.object_box, rng, cfg.shift, cfg.scale)
        name = ann.instance.object_name
        arrays = grid_crop(read_image(ds.view_path(key, view, "color")), box, cfg.input_size)
        visible = read_mask(ds.view_path(key, view, "object_mask"))
        coords = read_exr(ds.view_path(key, view, "object_coords"))
        arrays.update(grid_targets(visible, coords, arrays["x2d"], self.extents[name]))
        R, t = ann.instance.object_pose()
        arrays.update(K=ann.K, R=R, t=t, half_extent=self.extents[name])
        arrays.update(symmetry=self._symmetry[name], sphere=float(self.symmetries[name].sphere))
        out = {k: torch.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in arrays.items()}
        out["label"] = torch.tensor(self.object_names.index(name))
        return out
