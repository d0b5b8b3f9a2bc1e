"""What the post-optimisation fits against: 2D keypoints, 2D–3D object correspondences, masks (docs/method.md §7, §9).

:class:`Observations` holds one batch of them as tensors:

* ``keypoints`` (B, 25, 3): OpenPose BODY_25 ``(x, y, confidence)`` in full-resolution pixels; confidence 0
  = not seen (StackFLOW's convention for a missing detection);
* ``x2d`` (B, N, 2) full-resolution pixels, ``x3d`` (B, N, 3) metres in the centred object template,
  ``w2d`` (B, N, 2) ≥ 0 per-axis weights: EPro-PnP's coordinate map (N = 64·64, row-major, y outer), or None;
* ``person_mask``, ``object_mask`` (B, H, W) float {0, 1} full-resolution, or None (the visible object);
* ``K`` (B, 3, 3) pixels.

Two ways to fill it:

* **real** inputs, read as they are (:func:`real_observations`): an OpenPose JSON, an EPro-PnP pickle
  through the restricted unpickler, the masks. Clear errors name the file and the field;
* **simulated** ones for rendered test sets (:func:`simulated_observations`, :class:`SimulationConfig`),
  each part with a switch, every draw from ``sample_seed(seed, "observations", sample_id)``:
  GT BODY_25 with pixel noise, dropouts and confidences; an EPro-PnP-like grid sampled from the rendered
  object-coordinate map with noise, outliers and weights (weight 0 off the visible object); masks with
  flipped boundary pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from hoi.body.skeleton import BODY25_LR_PAIRS
from hoi.datasets.epropnp import GRID_SIZE, epropnp_grid, read_at_cells, read_epropnp
from hoi.datasets.masks import read_image, read_mask
from hoi.datasets.openpose import read_openpose
from hoi.instance import sample_seed
from hoi.io.paths import input_file
from render.exr import read_exr

__all__ = [
    "GRID_SIZE",
    "Observations",
    "SimulationConfig",
    "epropnp_grid",
    "real_observations",
    "simulated_observations",
]


@dataclass(frozen=True, eq=False)
class Observations:
    """One batch of observations (module docstring for shapes and frames). Any part may be None."""

    K: Tensor
    keypoints: Tensor | None = None
    x2d: Tensor | None = None
    x3d: Tensor | None = None
    w2d: Tensor | None = None
    person_mask: Tensor | None = None
    object_mask: Tensor | None = None

    def __post_init__(self) -> None:
        B = self.K.shape[0]
        expect = {"K": (3, 3), "keypoints": (25, 3), "x2d": (None, 2), "x3d": (None, 3), "w2d": (None, 2)}
        for name, tail in expect.items():
            v = getattr(self, name)
            if v is None:
                continue
            if (
                v.ndim != 3
                or v.shape[0] != B
                or any(t is not None and t != s for t, s in zip(tail, v.shape[1:]))
            ):
                raise ValueError(f"Observations.{name}: expected ({B}, {tail}), got {tuple(v.shape)}")
        for name in ("K", "keypoints", "x2d", "x3d", "w2d"):
            v = getattr(self, name)
            if v is not None and not torch.isfinite(v).all():
                raise ValueError(f"Observations.{name}: holds NaN or inf; every value must be finite")
        corr = [self.x2d is None, self.x3d is None, self.w2d is None]
        if any(corr) and not all(corr):
            raise ValueError("Observations: x2d, x3d and w2d come together (all or none)")
        if self.x2d is not None and not (self.x2d.shape[1] == self.x3d.shape[1] == self.w2d.shape[1]):
            raise ValueError("Observations: x2d, x3d, w2d must have the same N")
        for name in ("person_mask", "object_mask"):
            v = getattr(self, name)
            if v is not None and (v.ndim != 3 or v.shape[0] != B):
                raise ValueError(f"Observations.{name}: expected ({B}, H, W), got {tuple(v.shape)}")

    def __len__(self) -> int:
        return int(self.K.shape[0])

    def to(self, device) -> Observations:
        return replace(
            self, **{f.name: _map(getattr(self, f.name), lambda t: t.to(device)) for f in fields(self)}
        )

    def select(self, index) -> Observations:
        """A sub-batch (index: slice, list or LongTensor)."""
        return replace(
            self, **{f.name: _map(getattr(self, f.name), lambda t: t[index]) for f in fields(self)}
        )

    @staticmethod
    def stack(items: list[Observations]) -> Observations:
        """Concatenate along the batch; a part must be present in all or none, masks of one size."""
        if not items:
            raise ValueError("Observations.stack: nothing to stack")
        out = {}
        for f in fields(Observations):
            vals = [getattr(o, f.name) for o in items]
            if all(v is None for v in vals):
                out[f.name] = None
                continue
            if any(v is None for v in vals):
                raise ValueError(f"Observations.stack: {f.name} is present for some samples only")
            shapes = {tuple(v.shape[1:]) for v in vals}
            if len(shapes) > 1:
                raise ValueError(f"Observations.stack: {f.name} has several sizes {sorted(shapes)}")
            out[f.name] = torch.cat(vals)
        return Observations(**out)


def _map(v, fn):
    return None if v is None else fn(v)


def _t(a) -> Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float32))


# --- real inputs ---------------------------------------------------------------------------------------


def real_observations(
    K: np.ndarray,
    *,
    keypoints: str | Path | np.ndarray | None = None,
    correspondences: str | Path | None = None,
    person_mask: str | Path | np.ndarray | None = None,
    object_mask: str | Path | np.ndarray | None = None,
    image: str | Path | None = None,
    image_size: tuple[int, int] | None = None,
    allow_no_person: bool = False,
) -> Observations:
    """One real image's observations (B = 1), read as the files are.

    Args:
        K: (3, 3) full-resolution intrinsics.
        keypoints: OpenPose 1.3 JSON (``people[0].pose_keypoints_2d``), or BODY_25 (25, 3) ``(x, y,
            confidence)`` pixels as a detector gives them. A file with no people is an error (it usually means
            the wrong file) unless ``allow_no_person`` (then zeros: no keypoint term).
        correspondences: an EPro-PnP pickle ``{x3d, x2d, w2d}``, read through the allowlist unpickler
            (anything but plain arrays and dicts is refused, naming the file).
        person_mask, object_mask: 8-bit mask files (> 127 = foreground), or (H, W) bool arrays (a mask derived
            from others); the object mask is the visible one.
        image: the colour image; it must decode, and it fixes the size the masks must have.
        image_size: (width, height) when no image is given.
    Raises:
        FileNotFoundError naming the path for a missing file; ValueError naming the file and field.
    """
    if image is not None:
        try:
            arr = read_image(image)
        except ValueError as err:
            raise ValueError(f"{image}: not an image (cannot decode it as JPEG/PNG)") from err
        image_size = (arr.shape[1], arr.shape[0])
    out: dict[str, Tensor] = {"K": _t(K)[None]}
    if out["K"].shape != (1, 3, 3):
        raise ValueError(f"K: expected (3, 3), got {np.shape(K)}")
    if not (np.isfinite(K).all() and K[0][0] > 0 and K[1][1] > 0):
        raise ValueError(
            f"K: the focal lengths must be > 0 and every entry finite, got {np.asarray(K).tolist()}"
        )
    if isinstance(keypoints, np.ndarray):
        kp = np.asarray(keypoints, dtype=np.float64)
        if kp.shape != (25, 3):
            raise ValueError(f"keypoints: expected BODY_25 (25, 3), got {kp.shape}")
        if not np.isfinite(kp).all():
            raise ValueError("keypoints: non-finite values in the detected BODY_25 (25, 3)")
        out["keypoints"] = _t(kp)[None]
    elif keypoints is not None:
        path = input_file(keypoints, "keypoints:")
        kp = read_openpose(path)
        if not allow_no_person and not (kp[:, 2] > 0).any():
            raise ValueError(f"{path}: field 'people' holds no person (no BODY_25 keypoint detected)")
        out["keypoints"] = _t(kp)[None]
    if correspondences is not None:
        path = input_file(correspondences, "correspondences:")
        e = read_epropnp(path)
        out.update(x2d=_t(e.x2d)[None], x3d=_t(e.x3d)[None], w2d=_t(e.w2d)[None])
    for name, p in (("person_mask", person_mask), ("object_mask", object_mask)):
        if p is None:
            continue
        derived = isinstance(p, np.ndarray)
        m = np.asarray(p, dtype=bool) if derived else read_mask(p)  # FileNotFoundError naming the paths tried
        if image_size is not None and (m.shape[1], m.shape[0]) != tuple(image_size):
            where = f"the derived {name}" if derived else f"{p}: {name}"
            raise ValueError(
                f"{where} is {m.shape[1]}x{m.shape[0]}, the image is {image_size[0]}x{image_size[1]}"
            )
        out[name] = torch.from_numpy(m.astype(np.float32))[None]
    return Observations(**out)


# --- simulated inputs ----------------------------------------------------------------------------------


def _prob(p) -> bool:
    return 0.0 <= p <= 1.0


def _nonneg(x) -> bool:
    return x >= 0


@dataclass(frozen=True)
class SimulationConfig:
    """Simulated observations for rendered test sets; each part has a switch (``observations:`` in YAML).

    Keypoints: GT BODY_25 + N(0, keypoint_noise_px²) per axis; each joint dropped (confidence 0) with
    ``keypoint_dropout``; kept ones get a confidence U(confidence_range) (OpenPose's demo range); each right/left
    pair swapped with ``keypoint_swap``.
    Grid: 64 × 64 grid over the square crop of side 1.5 · max side of the amodal object box (docs/method.md §9.3);
    x3d = the rendered object-coordinate map at the nearest pixel + N(0, coord_noise_m²); a fraction
    ``outlier_fraction`` of the on-object cells gets a uniform point of the template's box instead, and
    the others a smooth error field of RMS ``coord_smooth_m`` (:func:`smooth_field`);
    w2d = U(weight_range) per axis on the visible object, 0 off it (and outside the image).
    Masks: boundary pixels (within ``mask_boundary_px`` of the edge) flipped with ``mask_flip``.
    """

    seed: int = 0
    keypoints: bool = True
    keypoint_noise_px: float = 2.0
    keypoint_dropout: float = 0.1
    # P(a right/left joint pair is given swapped), a detector's left/right confusion (0: no draw is made)
    keypoint_swap: float = 0.0
    confidence_range: tuple[float, float] = (0.25, 0.95)
    grid: bool = True
    coord_noise_m: float = 0.005
    outlier_fraction: float = 0.05
    # Spatially correlated coordinate error: a smooth random field over the grid (white noise blurred by a
    # Gaussian of ``coord_smooth_cells`` cells, with an expected RMS of ``coord_smooth_m`` per axis). A CNN's
    # coordinate map errs in smooth patches, which a PnP does not average away as it does i.i.d. noise.
    coord_smooth_m: float = 0.0
    coord_smooth_cells: float = 8.0
    weight_range: tuple[float, float] = (0.005, 0.05)  # ≈ the demo pickles' on-object w2d scale
    masks: bool = True
    mask_boundary_px: int = 1
    mask_flip: float = 0.3

    def __post_init__(self) -> None:
        for key in ("keypoint_dropout", "keypoint_swap", "outlier_fraction", "mask_flip"):
            if not _prob(getattr(self, key)):
                raise ValueError(f"observations.{key} must be in [0, 1], got {getattr(self, key)}")
        if not self.coord_smooth_cells > 0:
            raise ValueError(f"observations.coord_smooth_cells must be > 0, got {self.coord_smooth_cells}")
        for key in ("keypoint_noise_px", "coord_noise_m", "coord_smooth_m", "mask_boundary_px"):
            if not _nonneg(getattr(self, key)):
                raise ValueError(f"observations.{key} must be ≥ 0, got {getattr(self, key)}")
        for key in ("confidence_range", "weight_range"):
            lo, hi = getattr(self, key)
            if not 0 <= lo <= hi:
                raise ValueError(f"observations.{key} must be (lo, hi) with 0 ≤ lo ≤ hi, got {(lo, hi)}")


def simulate_keypoints(body25_2d: np.ndarray, cfg: SimulationConfig, rng: np.random.Generator) -> np.ndarray:
    """(25, 2) GT pixels (NaN = unknown) → (25, 3) noisy ``(x, y, confidence)``."""
    xy = np.asarray(body25_2d, dtype=np.float64) + rng.normal(0.0, cfg.keypoint_noise_px, (25, 2))
    conf = rng.uniform(*cfg.confidence_range, 25)
    conf[rng.random(25) < cfg.keypoint_dropout] = 0.0
    if cfg.keypoint_swap > 0:  # drawn only when on: a config without swaps draws what it always drew
        right, left = np.array(BODY25_LR_PAIRS).T
        known = np.isfinite(xy).all(axis=1)
        swap = (rng.random(len(right)) < cfg.keypoint_swap) & known[right] & known[left]
        xy[right[swap]], xy[left[swap]] = xy[left[swap]], xy[right[swap]].copy()
    bad = ~np.isfinite(xy).all(axis=1)
    conf[bad] = 0.0
    xy[bad] = 0.0
    return np.concatenate([xy, conf[:, None]], axis=1)


def simulate_grid(
    coords: np.ndarray,
    visible: np.ndarray,
    object_box,
    template_vertices: np.ndarray,
    cfg: SimulationConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EPro-PnP-like ``x2d (N, 2), x3d (N, 3), w2d (N, 2)`` from a rendered coordinate map.

    coords (H, W, 3) centred-template xyz of the visible surface; visible (H, W) bool object mask;
    object_box the amodal xyxy box. Cells are read at the nearest pixel (:func:`hoi.datasets.epropnp.read_at_cells`).
    """
    x2d = epropnp_grid(object_box)
    on, _ = read_at_cells(visible.astype(bool), x2d)
    x3d = np.zeros((len(x2d), 3))
    x3d[on] = read_at_cells(coords, x2d)[0][on] + rng.normal(0.0, cfg.coord_noise_m, (int(on.sum()), 3))
    outlier = on & (rng.random(len(x2d)) < cfg.outlier_fraction)
    lo, hi = template_vertices.min(axis=0), template_vertices.max(axis=0)
    x3d[outlier] = rng.uniform(lo, hi, (int(outlier.sum()), 3))
    w2d = rng.uniform(*cfg.weight_range, (len(x2d), 2)) * on[:, None]
    if cfg.coord_smooth_m > 0:  # drawn last: the draws above do not change with it
        field = smooth_field(rng, GRID_SIZE, cfg.coord_smooth_cells, cfg.coord_smooth_m).reshape(-1, 3)
        good = on & ~outlier
        x3d[good] += field[good]
    return x2d, x3d, w2d


def smooth_field(rng: np.random.Generator, size: int, cells: float, rms: float) -> np.ndarray:
    """(size, size, 3) white noise blurred by a Gaussian of σ = ``cells`` grid cells, with an expected RMS of
    ``rms`` on each axis at every cell (its mean over the grid included: a smooth error is partly a constant
    offset). The noise is drawn on a grid padded by 3σ and cropped, so the edges are not reflections, and
    scaled by the kernel's own gain, not by the draw's, so one draw's RMS varies as a random field's does."""

    pad = int(np.ceil(3 * cells))
    kernel = cv2.getGaussianKernel(2 * pad + 1, cells, cv2.CV_64F)
    gain = float(np.sum(kernel**2))  # std of unit white noise after the separable blur: √((Σk²)²)
    noise = rng.normal(0.0, 1.0, (size + 2 * pad, size + 2 * pad, 3))
    field = cv2.sepFilter2D(noise, cv2.CV_64F, kernel, kernel, borderType=cv2.BORDER_CONSTANT)
    return field[pad : pad + size, pad : pad + size] * (rms / gain)


def simulate_mask(mask: np.ndarray, cfg: SimulationConfig, rng: np.random.Generator) -> np.ndarray:
    """(H, W) bool → the same with pixels near the boundary flipped at random."""

    if cfg.mask_boundary_px == 0 or cfg.mask_flip == 0:
        return mask.copy()
    k = np.ones((2 * cfg.mask_boundary_px + 1,) * 2, np.uint8)
    m8 = mask.astype(np.uint8)
    band = (cv2.dilate(m8, k) != cv2.erode(m8, k)).astype(bool)
    flip = band & (rng.random(mask.shape) < cfg.mask_flip)
    return mask ^ flip


def simulated_observations(
    dataset, key: str, view: int, cfg: SimulationConfig, template_vertices=None, *, keypoints=None
) -> Observations:
    """Simulated observations (B = 1) of one rendered view of a :class:`hoi.datasets.suite.SuiteDataset`.

    Parts switched off are None. The draws come from ``sample_seed(cfg.seed, "observations", key, view)``,
    so a sample's observations do not depend on the order or the batch it is evaluated in. ``keypoints``:
    BODY_25 (25, 3) ``(x, y, confidence)`` pixels of a detector, the keypoint part instead of the simulated
    one (when ``cfg.keypoints``); the grid and the masks are drawn as without it.
    """

    ann = dataset.view(key, view)
    rng = np.random.default_rng(sample_seed(cfg.seed, "observations", key, int(view)))
    # Separate streams per part: switching one part off leaves the others' draws unchanged.
    rk, rg, rm = (np.random.default_rng(s) for s in rng.bit_generator.seed_seq.spawn(3))
    out: dict[str, Tensor] = {"K": _t(ann.K)[None]}
    if cfg.keypoints:
        kp = simulate_keypoints(ann.body25_2d, cfg, rk) if keypoints is None else np.asarray(keypoints)
        out["keypoints"] = _t(kp)[None]
    visible = read_mask(dataset.view_path(key, view, "object_mask"))
    if cfg.grid:
        if ann.object_box is None:
            raise ValueError(f"{dataset.root}/{key} view {view}: empty amodal object mask, no grid to sample")
        coords = read_exr(dataset.view_path(key, view, "object_coords"))
        if coords.shape[:2] != visible.shape:
            raise ValueError(
                f"{dataset.view_path(key, view, 'object_coords')}: map is {coords.shape[:2]}, mask {visible.shape}"
            )
        if template_vertices is None:
            template_vertices = dataset.templates().get(ann.instance.object_name).vertices
        x2d, x3d, w2d = simulate_grid(coords, visible, ann.object_box, np.asarray(template_vertices), cfg, rg)
        out.update(x2d=_t(x2d)[None], x3d=_t(x3d)[None], w2d=_t(w2d)[None])
    if cfg.masks:
        person = read_mask(dataset.view_path(key, view, "person_mask"))
        out["person_mask"] = _t(simulate_mask(person, cfg, rm))[None]
        out["object_mask"] = _t(simulate_mask(visible, cfg, rm))[None]
    return Observations(**out)
