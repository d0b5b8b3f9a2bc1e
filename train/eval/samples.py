"""What one evaluation sample is, and the settings of an evaluation: :class:`EvalConfig`, :class:`EvalSample`,
the network input cropped from a full image (:func:`crop_input`), the real observation files by term."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from train.data.crop import box_center_size, crop_affine, normalise, warp_image
from train.eval.observations import Observations, SimulationConfig
from train.eval.postopt import PostOptConfig

__all__ = [
    "OBSERVATION_FILES",
    "EvalConfig",
    "EvalSample",
    "ObservationTerm",
    "crop_input",
    "file_terms",
    "used_terms",
]

# The real observation files beside each view of a suite dataset, by the term they feed.
ObservationTerm = Literal["keypoints", "correspondences"]
OBSERVATION_FILES: dict[str, str] = {
    "keypoints": "k{view:02d}_keypoints.json",  # OpenPose BODY_25
    "correspondences": "k{view:02d}_epropnp.pkl",  # EPro-PnP {x3d, x2d, w2d}
}


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings. ``postopt`` None = ``configs/eval/<recipe>.yaml`` (with ``silhouette`` applied)."""

    recipe: Literal["paper", "release", "none"] = "paper"
    silhouette: bool = False
    # simulated (from the rendered GT) | real (files) | predicted (suite sets: the detector's keypoints, the
    # coordinate network's correspondences beside each view, simulated masks)
    observations: Literal["simulated", "real", "predicted"] = "simulated"
    without: tuple[ObservationTerm, ...] = ()  # observations not used (simulated or real)
    # keypoints: files (OpenPose; simulated ones for simulated observations), or the offline detector's
    keypoints: Literal["files", "detect"] = "files"
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    postopt: PostOptConfig | None = None
    batch_size: int = 8
    limit: int | None = None
    crop_size: int = 256  # the network's input side (the training crop.size)
    crop_padding: float = 1.2
    release_normalisation: bool = False
    chamfer_samples: int = 10_000
    chamfer_seed: int = 7
    visible_threshold: float = 0.3
    device: str = "cpu"
    save_meshes: bool = True  # OUT/meshes/<sample>.npz for the report's overlays (~0.16 MB each with anny)
    # a real test set's split file: InterCap's (it has no default), BEHAVE-Ext's keyframe pickle
    split_file: str | None = None
    body_model_dir: str | None = None  # BEHAVE-Ext: the SMPL-H files its ground truth is posed with

    def __post_init__(self) -> None:
        if self.recipe not in ("paper", "release", "none"):
            raise ValueError(f"eval.recipe must be paper, release or none, got {self.recipe!r}")
        if self.observations not in ("simulated", "real", "predicted"):
            raise ValueError(
                f"eval.observations must be simulated, real or predicted, got {self.observations!r}"
            )
        if self.keypoints not in ("files", "detect"):
            raise ValueError(f"eval.keypoints must be files or detect, got {self.keypoints!r}")
        if self.observations == "predicted" and self.keypoints != "detect":
            raise ValueError(
                "eval.observations predicted takes the detector's keypoints: eval.keypoints detect"
            )
        unknown = sorted(set(self.without) - set(OBSERVATION_FILES))
        if unknown:
            raise ValueError(f"eval.without: unknown {unknown}; choose from {list(OBSERVATION_FILES)}")
        if self.batch_size < 1 or (self.limit is not None and self.limit < 1):
            raise ValueError("eval.batch_size and eval.limit must be ≥ 1")


@dataclass(frozen=True, eq=False)
class EvalSample:
    """One image to evaluate: network input (unbatched tensors), observations, GT meshes (camera frame)."""

    sample_id: str
    object_name: str
    inputs: dict
    observations: Observations
    gt_human: np.ndarray  # (Vh, 3)
    gt_object: np.ndarray  # (Vo, 3)
    object_vertices: np.ndarray  # (Vo, 3) centred template
    object_faces: np.ndarray  # (Fo, 3)
    visible_ratio: float
    instance: object = None  # the GT HOIInstance, camera frame (None for real images)
    image_path: str | None = None  # the full input image (the report draws overlays on it)
    gt_human_faces: np.ndarray | None = None  # the GT meshes' own faces where they differ (None: the model's)
    gt_object_faces: np.ndarray | None = None
    # detected keypoints beside the GT (train.eval.keypoints.detector_record): a suite set with keypoints: detect
    keypoint_detector: dict | None = None


def used_terms(cfg: EvalConfig) -> list[str]:
    """The observation terms the evaluation fits (none in the network mode, none ``cfg.without`` names)."""
    return [] if cfg.recipe == "none" else [t for t in OBSERVATION_FILES if t not in cfg.without]


def file_terms(cfg: EvalConfig) -> list[str]:
    """The used terms whose observations are read from files (keypoints not, when they are detected)."""
    return [t for t in used_terms(cfg) if not (t == "keypoints" and cfg.keypoints == "detect")]


def crop_input(image: np.ndarray, box, K: np.ndarray, cfg: EvalConfig) -> dict:

    center, size = box_center_size(box, cfg.crop_padding)
    A = crop_affine(center, size, 0.0, cfg.crop_size)
    x = normalise(warp_image(image, A, cfg.crop_size), release=cfg.release_normalisation)
    f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
    return {
        "image": torch.from_numpy(x),
        "box_size": f32(size),
        "box_center": f32(center),
        "focal": f32([K[0, 0], K[1, 1]]),
        "principal": f32([K[0, 2], K[1, 2]]),
    }
