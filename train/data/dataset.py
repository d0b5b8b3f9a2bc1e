"""The training data: a mix of real and augmented sources → the training batch (docs/method.md §5.1, §6.1, §6.4).

* :class:`DataConfig`: the sources (``kind:PATH``, see :mod:`train.data.sources`) by role, both mixing rules,
  the crop and its augmentation, the visible-ratio filter, the seed and the worker count.
* Mixing. **Release rule** (``aug_ratio``, docs/method.md §6.4): an epoch has as many samples as the real list;
  for each index, with probability ``aug_ratio`` a uniformly drawn augmented sample replaces the real
  one. **Paper rule** (``alpha_views``, docs/method.md §10): keep ``n`` views per augmented instance, those with
  ``(view + 1) % k == 0`` for ``k = V / n`` (V = views per instance; 2, 3, 4, 6, 12 of 12 give α =
  0.17 … 1). Without real sources the epoch is the augmented list itself; without augmented sources,
  the real list.
* :class:`TrainDataset` gives one sample as the batch dict of the brief (float32 unless noted):
  ``image (3,S,S)``, ``box_size ()``, ``box_center (2,)``, ``focal (2,)``, ``principal (2,)``,
  ``pose (22,3,3)`` camera frame, [0] premultiplied by R_z(−rot); ``shape (D,)``; ``joints_3d (22,3)``
  root-relative, camera orientation, rotated; ``joints_2d (22,2)`` crop-normalised; ``t_hoi (3,)``
  rotation-adjusted camera pelvis; ``R_rel (3,3)``, ``t_rel (3,)``; ``object_label`` int64 (index into
  the LatentSpace's ``object_names``); ``object_kpts_3d (16,3)`` centred template, ``object_kpts_2d
  (16,2)`` crop-normalised, ``object_kpts_weight (16,)``; ``visible_ratio ()``; ``is_augmented`` bool;
  ``sample_id`` str (a list after collation).
* Object keypoints: ``assets/object_keypoints.json`` for the procedural templates; farthest-point
  samples of the centred template (seeded) for any other mesh; padded to 16 with weight 0.

Every random choice comes from generators seeded by (seed, epoch, index, sample id)
(:func:`hoi.instance.sample_seed`): a sample's mix draw and crop do not depend on workers or ranks.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, DistributedSampler

from hoi.body import build_body_model
from hoi.config import Check, Fraction, NonNegativeInt, Seed
from hoi.instance import sample_seed
from hoi.templates import TemplateLibrary
from render.appearance import BackgroundFolder
from train.data.crop import (
    CropConfig,
    box_center_size,
    colour_scale,
    crop_affine,
    draw_jitter,
    hoi_box,
    normalise,
    replace_background,
    rotate_targets,
    to_crop_normalised,
    warp_image,
    warp_points,
)
from train.data.sample import KINDS, Sample, Source
from train.data.shards import read_image  # a file, or a member of a wds: shard
from train.data.sources import load_source

__all__ = [
    "KEYPOINTS_FILE",
    "MAX_KEYPOINTS",
    "DataConfig",
    "TrainDataset",
    "build_loader",
    "check_sources",
    "farthest_point_keypoints",
    "object_keypoints",
    "select_alpha_views",
    "sources_from_cli",
    "worker_init",
]

KEYPOINTS_FILE = Path(__file__).resolve().parents[2] / "assets" / "object_keypoints.json"
MAX_KEYPOINTS = 16


def _alpha_ok(v) -> bool:
    return v is None or v >= 1


def _test_fraction_ok(f) -> bool:
    return 0 <= f < 1


def _keypoints_ok(k) -> bool:
    return 1 <= k <= MAX_KEYPOINTS


@dataclass(frozen=True)
class DataConfig:
    """Training data settings (``data:`` in a train config)."""

    real: tuple[str, ...] = ()  # kind:PATH sources with role 'real' (behave:/data/BEHAVE, suite:out/x …)
    augmented: tuple[str, ...] = ()  # kind:PATH sources with role 'augmented' (suite:out/aug, official-aug:…)
    aug_ratio: Fraction = 0.5  # release rule: P(an augmented sample replaces the indexed real one)
    alpha_views: Annotated[int | None, Check(_alpha_ok, ">= 1 or null")] = None  # paper rule; None: all
    crop: CropConfig = field(default_factory=CropConfig)
    min_visible_ratio: Fraction = 0.3
    background_dir: Path | None = None  # user folder of background images (replacement is off without it)
    test_fraction: Annotated[float, Check(_test_fraction_ok, "in [0, 1)")] = 0.1  # suite w/o split.json
    intercap_split: Path | None = None  # StackFLOW's intercap_split.json (default ROOT/intercap_split.json)
    behave_gender: Literal["male_refit", "fit_betas"] = "male_refit"  # female BEHAVE betas: refit (release)
    behave_refit_cache: Path | None = None  # refit betas cache (default BEHAVE_ROOT/smplh_betas_male.npz)
    fallback_keypoints: Annotated[int, Check(_keypoints_ok, "1..16")] = 8
    seed: Seed = 7
    num_workers: NonNegativeInt = 2


def check_sources(cfg: DataConfig) -> None:
    """Refuse one source given twice, or under both roles (the same kind and resolved folder): it would be
    sampled twice as often, or as real and as augmented at once, without a word. Checked when a run starts
    (a stored config of an older run still evaluates)."""
    seen: dict[tuple[str, Path], str] = {}
    for role in ("real", "augmented"):
        for spec in getattr(cfg, role):
            kind, _, path = spec.partition(":")
            key = (kind, Path(path).expanduser().resolve())
            if key in seen:
                twice = f"twice as {role}" if seen[key] == role else f"as {seen[key]} and as {role}"
                raise ValueError(f"data: {spec} is given {twice}; give each source once")
            seen[key] = role


def sources_from_cli(specs) -> dict[str, tuple[str, ...]]:
    """``--data`` entries → ``{"real": (...), "augmented": (...)}`` for :class:`DataConfig`, in order.

    An entry is ``[real=|augmented=]kind:PATH``. Without a prefix, ``behave``/``intercap`` are real and
    every other kind (``suite``, ``wds``, ``official-aug``: rendered data) augmented, as the shipped
    configs file them; a rendered set alone is then the whole epoch ("augmented only").
    """

    roles: dict[str, list[str]] = {"real": [], "augmented": []}
    for spec in specs:
        role, _, rest = spec.partition("=") if spec.split(":", 1)[0].count("=") else ("", "", spec)
        kind = rest.split(":", 1)[0]
        if role and role not in roles:
            raise ValueError(f"--data {spec!r}: role {role!r} must be 'real' or 'augmented'")
        if kind not in KINDS:
            raise ValueError(f"--data {spec!r}: unknown kind {kind!r}; choose from {list(KINDS)}")
        roles[role or ("real" if kind in ("behave", "intercap") else "augmented")].append(rest)
    return {"real": tuple(roles["real"]), "augmented": tuple(roles["augmented"])}


# --- object keypoints ------------------------------------------------------------------------------------


_KEYPOINT_TABLE: dict | None = None


def _keypoint_table() -> dict:
    global _KEYPOINT_TABLE
    if _KEYPOINT_TABLE is None:
        try:
            data = json.loads(KEYPOINTS_FILE.read_text())
            _KEYPOINT_TABLE = dict(data["objects"])
        except (OSError, json.JSONDecodeError, KeyError) as err:
            raise ValueError(f"{KEYPOINTS_FILE}: unreadable object keypoint table ({err})") from err
    return _KEYPOINT_TABLE


def farthest_point_keypoints(vertices: np.ndarray, k: int, seed: int) -> np.ndarray:
    """(k, 3) greedy farthest-point samples of ``vertices`` (V, 3), first point drawn from ``seed``."""
    v = np.asarray(vertices, dtype=np.float64)
    k = min(k, len(v))
    chosen = [int(np.random.default_rng(seed).integers(len(v)))]
    dist = np.linalg.norm(v - v[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(v - v[chosen[-1]], axis=1))
    return v[chosen]


def object_keypoints(template, *, fallback: int = 8, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(kpts (16, 3) centred-template metres, weight (16,)) for an :class:`hoi.objects.ObjectTemplate`.

    Procedural templates use the table (construction-frame points minus the template's centring offset,
    exact for any subdivision); other meshes take ``fallback`` farthest-point samples.
    """
    table = _keypoint_table()
    if template.source == "procedural" and template.name in table:
        pts = np.asarray(table[template.name]["xyz_construction"], dtype=np.float64) - template.offset
    else:
        pts = farthest_point_keypoints(
            template.vertices, fallback, sample_seed(seed, "keypoints", template.name)
        )
    kp = np.ones((MAX_KEYPOINTS, 3))  # padded with ones, as the release lists are
    w = np.zeros(MAX_KEYPOINTS)
    kp[: len(pts)], w[: len(pts)] = pts, 1.0
    return kp, w


# --- mixing ----------------------------------------------------------------------------------------------


def select_alpha_views(samples: list[Sample], n: int | None, *, where: str) -> list[Sample]:
    """The paper's α: ``n`` views per instance, those with ``(view + 1) % k == 0``, ``k = V / n``.

    V = the views per instance of the source (the largest view index + 1). Raises when n does not
    divide V, naming the valid values.
    """
    if n is None or not samples:
        return samples
    V = max(s.view for s in samples) + 1
    if n > V or V % n:
        valid = [d for d in range(1, V + 1) if V % d == 0]
        raise ValueError(f"data.alpha_views={n} for {where} ({V} views per instance): choose one of {valid}")
    k = V // n
    return [s for s in samples if (s.view + 1) % k == 0]


# --- the dataset ---------------------------------------------------------------------------------------------


def _local_joints(body, samples: list[Sample], chunk: int = 128) -> dict[str, np.ndarray]:
    """body_key → (22, 3) root-relative joints of the shaped, posed body at identity orientation."""
    first: dict[str, Sample] = {}
    for s in samples:
        first.setdefault(s.body_key or s.sample_id, s)
    keys = list(first)
    out: dict[str, np.ndarray] = {}
    for i in range(0, len(keys), chunk):
        batch = [first[k].instance for k in keys[i : i + chunk]]
        pose = np.stack([b.pose for b in batch]).copy()
        pose[:, 0] = np.eye(3)
        shape = np.stack([b.shape for b in batch])
        with torch.no_grad():
            j = body(torch.tensor(pose, dtype=body.dtype), torch.tensor(shape, dtype=body.dtype)).joints
        j = j.double().numpy()
        for k, jj in zip(keys[i : i + chunk], j - j[:, :1], strict=True):
            out[k] = jj
    return out


class TrainDataset(torch.utils.data.Dataset):
    """The mixed training (or validation) set, one batch-dict per index (module docstring).

    ``object_names``: the LatentSpace's names, in label order. ``body``: the body model of every
    source's instances (None: anny when they are anny). ``split="test"`` gives the real test samples
    (or the augmented ones without real sources), no mixing and no jitter.
    """

    def __init__(
        self,
        cfg: DataConfig,
        object_names,
        *,
        split: Literal["train", "test"] = "train",
        body=None,
        train: bool | None = None,
        epoch: int = 0,
    ):

        # cv2's thread pool does not survive fork: a DataLoader worker forked after the parent ran a
        # parallel cv2 call deadlocks in warpAffine. The loader's parallelism is its worker processes.
        cv2.setNumThreads(1)
        self.cfg, self.split, self.epoch = cfg, split, int(epoch)
        self.train = split == "train" if train is None else bool(train)
        self.object_names = tuple(object_names)
        if not cfg.real and not cfg.augmented:
            raise ValueError("data: no sources; set data.real and/or data.augmented (kind:PATH entries)")
        kw = dict(
            split=split,
            min_visible_ratio=cfg.min_visible_ratio,
            seed=cfg.seed,
            test_fraction=cfg.test_fraction,
            body=body,
            intercap_split=cfg.intercap_split,
            behave_gender=cfg.behave_gender,
            refit_cache=cfg.behave_refit_cache,
        )
        # A validation set needs only one non-empty source (augmented data usually has no test split).
        kw["allow_empty"] = split == "test"
        self.sources: list[Source] = [load_source(s, "real", **kw) for s in cfg.real]
        self.sources += [load_source(s, "augmented", **kw) for s in cfg.augmented]
        for src in self.sources:
            if src.role == "augmented" and split == "train":
                src.samples = select_alpha_views(src.samples, cfg.alpha_views, where=f"source {src.spec!r}")
        self.real = [s for src in self.sources if src.role == "real" for s in src.samples]
        self.aug = [s for src in self.sources if src.role == "augmented" for s in src.samples]
        if split == "test":
            self.real, self.aug = (self.real, []) if self.real else (self.aug, [])
            self.rule = "none (validation)"
            if not self.real:
                counts = {src.spec: src.before_filter for src in self.sources}
                raise ValueError(
                    f"data: no test samples in any source (before the visible-ratio filter: {counts}); "
                    "set data.test_fraction > 0 for suite sources, or add a source with a test split"
                )
        else:
            self.rule = (
                "replace" if self.real and self.aug else ("real only" if self.real else "augmented only")
            )
        self._check_labels()
        body = self._body(body)
        self.body_model = body.name  # the model itself is not kept: workers and pickles stay light
        self.shape_dim = int(self.samples[0].instance.shape.shape[0])
        self.joints = _local_joints(body, self.samples)
        # source spec → its template library (None: procedural objects); read by the Chamfer metrics too
        self.template_libraries = {src.spec: src.templates for src in self.sources}
        self._keypoints: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self._backgrounds = None
        if cfg.background_dir is not None:
            self._backgrounds = BackgroundFolder(cfg.background_dir)

    @property
    def samples(self) -> list[Sample]:
        return self.real + self.aug

    def _check_labels(self) -> None:
        names = set(self.object_names)
        for src in self.sources:
            missing = sorted({s.instance.object_name for s in src.samples} - names)
            if missing:
                raise ValueError(
                    f"data source {src.spec!r}: objects {missing} are not in the latent space's object_names "
                    f"{list(self.object_names)}; fit the latent space on these objects (invoke pca)"
                )
        models = {(s.instance.body_model, s.instance.shape.shape[0]) for s in self.samples}
        if len(models) > 1:
            raise ValueError(
                f"data: the sources mix body models / shape sizes {sorted(models)}; use one body"
            )

    def _body(self, body):
        model = self.samples[0].instance.body_model
        if body is None:
            if model != "anny":
                raise ValueError(
                    f"data: the sources hold {model} bodies; pass the {model} body model (body=)"
                )
            body = build_body_model("anny")
        if body.name != model:
            raise ValueError(f"data: the sources hold {model} bodies, but the body model is {body.name!r}")
        return body

    # --- mixing ------------------------------------------------------------------------------------------

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.real) if self.real else len(self.aug)

    def pick(self, index: int) -> Sample:
        """The sample behind ``index`` this epoch (the release's replacement rule)."""
        if not self.real:
            return self.aug[index]
        if self.aug and self.cfg.aug_ratio > 0:
            rng = np.random.default_rng(sample_seed(self.cfg.seed, "mix", self.epoch, index))
            if rng.random() < self.cfg.aug_ratio:
                return self.aug[int(rng.integers(len(self.aug)))]
        return self.real[index]

    def describe_mix(self) -> dict:
        """The mix, for the log, the run folder and checkpoints (plain JSON types)."""
        expected = self.cfg.aug_ratio if self.rule == "replace" else float(self.rule == "augmented only")
        return {
            "split": self.split,
            "rule": self.rule,
            "aug_ratio": self.cfg.aug_ratio,
            "alpha_views": self.cfg.alpha_views,
            "min_visible_ratio": self.cfg.min_visible_ratio,
            "epoch_length": len(self),
            "expected_augmented_share": expected,
            "counts": {"real": len(self.real), "augmented": len(self.aug)},
            "sources": [src.describe() for src in self.sources],
            "object_names": list(self.object_names),
            "body_model": self.body_model,
            "shape_dim": self.shape_dim,
            "crop_size": self.cfg.crop.size,
            "release_normalisation": self.cfg.crop.release_normalisation,
        }

    # --- one sample --------------------------------------------------------------------------------------------

    def keypoints(self, sample: Sample) -> tuple[np.ndarray, np.ndarray]:
        key = (sample.source, sample.instance.object_name)
        if key not in self._keypoints:
            lib = self.template_libraries.get(sample.source)
            if lib is None:
                lib = self.template_libraries[sample.source] = TemplateLibrary()
            tpl = lib.get(sample.instance.object_name)
            self._keypoints[key] = object_keypoints(
                tpl, fallback=self.cfg.fallback_keypoints, seed=self.cfg.seed
            )
        return self._keypoints[key]

    def _read(self, sample: Sample) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:

        bgr = read_image(sample.image_path, cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{sample.image_path}: cannot read the image (sample {sample.sample_id})")
        if bgr.shape[:2] != (sample.height, sample.width):
            raise ValueError(
                f"{sample.image_path}: image is {bgr.shape[1]}x{bgr.shape[0]}, annotation says "
                f"{sample.width}x{sample.height} (sample {sample.sample_id})"
            )
        person = full = None
        if sample.hoi_box is None or self._backgrounds is not None:
            person = read_image(sample.person_mask_path, cv2.IMREAD_GRAYSCALE)
            full = read_image(sample.object_mask_path, cv2.IMREAD_GRAYSCALE)
            if person is None or full is None:
                bad = sample.person_mask_path if person is None else sample.object_mask_path
                raise ValueError(f"{bad}: cannot read the mask (sample {sample.sample_id})")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), person, full

    def __getitem__(self, index: int) -> dict:

        cfg, S = self.cfg.crop, self.cfg.crop.size
        sample = self.pick(int(index))
        rng = np.random.default_rng(
            sample_seed(self.cfg.seed, "crop", self.epoch, int(index), sample.sample_id)
        )
        image, person, full = self._read(sample)
        if sample.hoi_box is not None:
            box = sample.hoi_box
        else:
            box = hoi_box(person, full, object_scale=sample.object_mask_scale)
        center, size = box_center_size(box, cfg.padding)
        crop, colour = draw_jitter(center, size, cfg, rng, train=self.train)
        swap, pick = (
            rng.random(),
            rng.random(),
        )  # drawn always, so the stream is the same with or without a folder
        if self.train and self._backgrounds is not None and swap < cfg.background_prob:
            if full.shape != person.shape:  # half-resolution amodal mask
                full = cv2.resize(full, person.shape[::-1], interpolation=cv2.INTER_NEAREST)
            bg = self._backgrounds.load(int(pick * len(self._backgrounds)))
            image = replace_background(image, (person > 127) | (full > 127), bg)
        A = crop_affine(crop.center, crop.size, crop.rot_deg, S)
        patch = colour_scale(warp_image(image, A, S), colour)
        x = normalise(patch, release=cfg.release_normalisation)

        inst, K = sample.instance, sample.K
        rel_cam = self.joints[sample.body_key or sample.sample_id] @ inst.pose[0].T  # camera orientation
        joints_cam = rel_cam + inst.t_hoi
        j2d = to_crop_normalised(warp_points(_project(K, joints_cam), A), S)
        R0, rel_rot, t_hoi = rotate_targets(inst.pose[0], rel_cam, inst.t_hoi, K, crop)
        pose = inst.pose.copy()
        pose[0] = R0
        kp3d, kpw = self.keypoints(sample)
        R_obj, t_obj = inst.object_pose()
        kp2d = to_crop_normalised(warp_points(_project(K, kp3d @ R_obj.T + t_obj), A), S)
        kp2d[kpw == 0] = 0.0
        f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        return {
            "image": torch.from_numpy(x),
            "box_size": f32(crop.size),
            "box_center": f32(crop.center),
            "focal": f32([K[0, 0], K[1, 1]]),
            "principal": f32([K[0, 2], K[1, 2]]),
            "pose": f32(pose),
            "shape": f32(inst.shape),
            "joints_3d": f32(rel_rot),
            "joints_2d": f32(j2d),
            "t_hoi": f32(t_hoi),
            "R_rel": f32(inst.R_rel),
            "t_rel": f32(inst.t_rel),
            "object_label": torch.tensor(self.object_names.index(inst.object_name), dtype=torch.int64),
            "object_kpts_3d": f32(kp3d),
            "object_kpts_2d": f32(kp2d),
            "object_kpts_weight": f32(kpw),
            "visible_ratio": f32(sample.visible_ratio),
            "is_augmented": torch.tensor(sample.role == "augmented"),
            "sample_id": sample.sample_id,
        }


def _project(K: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points → (N, 2) pixels."""
    uvw = np.asarray(points) @ K.T
    return uvw[:, :2] / uvw[:, 2:3]


# --- the loader ------------------------------------------------------------------------------------------------


def worker_init(_: int) -> None:
    """DataLoader ``worker_init_fn``: one torch and one cv2 thread per worker process."""

    torch.set_num_threads(1)  # the workers share the cores with the train step
    cv2.setNumThreads(1)


def build_loader(
    cfg: DataConfig,
    object_names=None,
    *,
    batch_size: int = 32,
    split: Literal["train", "test"] = "train",
    body=None,
    rank: int = 0,
    world_size: int = 1,
    epoch: int = 0,
    dataset: TrainDataset | None = None,
    drop_last: bool | None = None,
    timeout: float = 0,
) -> torch.utils.data.DataLoader:
    """A DataLoader over a :class:`TrainDataset` (built here unless ``dataset`` is given) with
    ``cfg.num_workers`` processes and a :class:`DistributedSampler` order seeded by (seed, epoch).

    Each rank sees a disjoint share of the epoch. Call again (or ``loader.dataset.set_epoch`` and
    ``loader.sampler.set_epoch``) for the next epoch.
    """

    if dataset is None:
        if object_names is None:
            raise ValueError("build_loader: pass object_names (the latent space's) or a dataset")
        dataset = TrainDataset(cfg, object_names, split=split, body=body, epoch=epoch)
    dataset.set_epoch(epoch)
    train = split == "train"
    sampler = DistributedSampler(
        dataset,
        num_replicas=world_size,
        rank=rank,
        shuffle=train,
        seed=cfg.seed,
        drop_last=train if drop_last is None else drop_last,
    )
    sampler.set_epoch(epoch)
    g = torch.Generator().manual_seed(sample_seed(cfg.seed, "workers", epoch, rank) % 2**63)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=cfg.num_workers,
        drop_last=train if drop_last is None else drop_last,
        worker_init_fn=worker_init if cfg.num_workers else None,
        generator=g,
        persistent_workers=False,
        timeout=timeout if cfg.num_workers else 0,  # > 0: a stalled worker raises instead of hanging
    )
