"""The StackFLOW network (docs/method.md §5): ResNet features, the β/camera head and the two stacked conditional flows.

``image (B, 3, S, S)`` → backbone (torchvision ResNet up to global pooling) → 1×1 conv → feature
``c (B, C)``. The head maps ``c`` to the body shape and the crop camera ``(s, tx, ty)``; the pose flow models
``p(θ | c)`` over the 132-d 6D pose (22 joints × rows-convention rot6d, joint-major, [0] = global orientation
in the camera frame); the offset flow models ``p(γ | c + W_θ θ + E[obj])`` over the k-d HO-offset latent.

Two deviations from the release code, both switchable:

* ``init_cam``: the release adds the head output to ``[0, 0.75, 2]`` read as (s, tx, ty), so training
  starts at s ≈ 0 (z ≈ ∞). The default here starts at a camera that frames a typical HOI (see
  :data:`DEFAULT_INIT_CAM`); ``init_cam_release=True`` restores the quirk for loading official weights.
* shape: ``β = β_default + o[:shape_dim]``. β_default is zero for the SMPL family (identical to the release)
  and anny's mean phenotype (0.5 each) for anny, whose phenotypes live in [0, 1] and would otherwise start at
  a male baby.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
import torchvision
from torch import Tensor, nn

from train.model.flows import ConditionalGlow
from train.model.weights import load_error, mismatch

__all__ = [
    "DEFAULT_INIT_CAM",
    "RELEASE_INIT_CAM",
    "BackboneWeightsError",
    "ModelConfig",
    "StackFlowNet",
    "build_backbone",
]

Backbone = Literal["resnet18", "resnet34", "resnet50"]
FEATURE_DIMS: dict[str, int] = {"resnet18": 512, "resnet34": 512, "resnet50": 2048}
POSE_DIM = 22 * 6  # 132: 22 joints × rows-convention 6D

# s is the crop camera's scale: the pelvis depth is z = fx / (box_size · s) (docs/method.md §5.3). A box of
# box_size pixels at depth z spans box_size · z / fx metres, so s = 1 / (metric side of the padded HOI box):
# it does not depend on the focal length or the distance. A BEHAVE-like crop (a standing person with an
# object, HOI box about 1.85 m high, padded by 1.2) gives s = 1 / (1.2 · 1.85 m) ≈ 0.45; with a Kinect
# fx ≈ 980 px at z ≈ 2.7 m that box is ≈ 800 px wide. The pelvis starts at the crop centre, tx = ty = 0.
DEFAULT_INIT_CAM: tuple[float, float, float] = (0.45, 0.0, 0.0)
RELEASE_INIT_CAM: tuple[float, float, float] = (0.0, 0.75, 2.0)  # [rel] BEHAVE's init_cam_translation


@dataclass(frozen=True)
class ModelConfig:
    """Network architecture (docs/method.md §5); the defaults are the release's ResNet-50 model ([rel])."""

    backbone: Backbone = "resnet50"
    backbone_weights: Path | None = None  # local torchvision-layout state dict (fc.* ignored); None = random
    feature_conv: bool = True  # [rel] 1×1 conv C→C after pooling ([exp] had none)
    head_hidden: int = 2048  # [rel] 2048, [exp] 1024
    flow_hidden: int = 1024
    flow_layers: int = 4
    flow_blocks: int = 2
    flow_dropout: float = 0.5
    flow_batch_norm: bool = True
    num_objects: int | None = None  # object-embedding rows; None = the latent space's object count ([rel] 20)
    init_cam: tuple[float, float, float] = DEFAULT_INIT_CAM  # (s, tx, ty) the head's output is added to
    init_cam_release: bool = False  # use [rel]'s [0, 0.75, 2] instead of init_cam
    condition_on_shape: bool = False  # [exp]: add Linear(shape_dim → C)(β) to the offset-flow context

    def __post_init__(self) -> None:
        for key in ("head_hidden", "flow_hidden", "flow_layers", "flow_blocks"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key} must be ≥ 1, got {getattr(self, key)}")
        if not 0.0 <= self.flow_dropout < 1.0:
            raise ValueError(f"flow_dropout must be in [0, 1), got {self.flow_dropout}")
        if self.num_objects is not None and self.num_objects < 1:
            raise ValueError(f"num_objects must be ≥ 1 or null, got {self.num_objects}")

    @property
    def feature_dim(self) -> int:
        return FEATURE_DIMS[self.backbone]

    @property
    def camera_init(self) -> tuple[float, float, float]:
        return RELEASE_INIT_CAM if self.init_cam_release else tuple(self.init_cam)


class BackboneWeightsError(ValueError):
    """A ``backbone_weights`` file is missing or does not fit the chosen backbone."""


def build_backbone(name: Backbone, weights: Path | None = None) -> nn.Module:
    """torchvision ResNet up to and including global average pooling: image (B, 3, S, S) → (B, C).

    Random initialisation (no weights can be downloaded); ``weights`` loads a local state dict in
    torchvision's key layout (``conv1.weight``, ``layer1.0.bn1.running_mean``, …; ``fc.*`` keys are ignored
    because the classifier is removed).
    """
    if name not in FEATURE_DIMS:
        raise ValueError(f"backbone: expected one of {sorted(FEATURE_DIMS)}, got {name!r}")
    net = getattr(torchvision.models, name)(weights=None)
    net.fc = nn.Identity()
    if weights is not None:
        load_backbone_weights(net, Path(weights), name)
    return net


def load_backbone_weights(net: nn.Module, path: Path, name: str) -> None:
    """Load a state dict into ``net`` strictly, raising :class:`BackboneWeightsError` naming the keys."""
    if not path.is_file():
        raise BackboneWeightsError(f"backbone_weights: {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for foreign or corrupt files
        raise BackboneWeightsError(
            f"backbone_weights: {path} is not a readable torch state dict ({load_error(err)})"
        ) from err
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise BackboneWeightsError(
            f"backbone_weights: {path} must hold a flat dict of tensors (a state dict)"
        )
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    wrong = mismatch(net.state_dict(), state, shown=8)
    if wrong:
        raise BackboneWeightsError(
            f"backbone_weights: {path} does not fit torchvision {name} (fc.* ignored); {wrong}"
        )
    net.load_state_dict(state, strict=True)


class StackFlowNet(nn.Module):
    """Backbone, head and the two conditional Glow flows (docs/method.md §5.2–5.4).

    Args:
        cfg: the architecture.
        shape_dim: length of the body shape vector (10 betas, or anny's 6 phenotypes).
        latent_dim: k, the HO-offset latent dimension.
        num_objects: rows of the object embedding (``cfg.num_objects`` wins when set).
        shape_init: (shape_dim,) the shape the head's output is added to (the body's default shape).
    """

    def __init__(
        self,
        cfg: ModelConfig,
        *,
        shape_dim: int,
        latent_dim: int,
        num_objects: int,
        shape_init: Tensor | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.shape_dim = shape_dim
        self.latent_dim = latent_dim
        C = cfg.feature_dim
        self.backbone = build_backbone(cfg.backbone, cfg.backbone_weights)
        # [rel] applies a Conv2d(C, C, 1) to the pooled (B, C, 1, 1) map; kept a conv for its state-dict layout.
        self.feature_conv = nn.Conv2d(C, C, kernel_size=1) if cfg.feature_conv else None
        self.head_mlp = nn.Sequential(
            nn.Linear(C, cfg.head_hidden), nn.ReLU(), nn.Linear(cfg.head_hidden, shape_dim + 3)
        )
        nn.init.xavier_uniform_(self.head_mlp[2].weight, gain=0.02)
        init = (
            torch.zeros(shape_dim) if shape_init is None else torch.as_tensor(shape_init, dtype=torch.float32)
        )
        if init.shape != (shape_dim,):
            raise ValueError(f"shape_init must be ({shape_dim},), got {tuple(init.shape)}")
        self.register_buffer("shape_init", init.float().clone())
        self.register_buffer("cam_init", torch.tensor(cfg.camera_init, dtype=torch.float32))
        flow_kw = dict(
            hidden_features=cfg.flow_hidden,
            num_layers=cfg.flow_layers,
            num_blocks_per_layer=cfg.flow_blocks,
            dropout=cfg.flow_dropout,
            batch_norm=cfg.flow_batch_norm,
        )
        self.pose_flow = ConditionalGlow(POSE_DIM, C, **flow_kw)
        self.offset_flow = ConditionalGlow(latent_dim, C, **flow_kw)
        self.pose_embedding = nn.Linear(POSE_DIM, C)  # W_θ, b_θ
        self.object_embedding = nn.Embedding(cfg.num_objects or num_objects, C)  # E
        self.shape_embedding = nn.Linear(shape_dim, C) if cfg.condition_on_shape else None

    # --- the deterministic part -----------------------------------------------------------------------

    def features(self, image: Tensor) -> Tensor:
        """image (B, 3, S, S) normalised → feature c (B, C)."""
        f = self.backbone(image)
        if self.feature_conv is not None:
            f = self.feature_conv(f[:, :, None, None]).flatten(1)
        return f

    def head(self, c: Tensor) -> tuple[Tensor, Tensor]:
        """c (B, C) → shape (B, shape_dim), cam (B, 3) = (s, tx, ty) of the crop camera (docs/method.md §5.3)."""
        o = self.head_mlp(c)
        return self.shape_init + o[:, : self.shape_dim], self.cam_init + o[:, self.shape_dim :]

    def offset_context(self, c: Tensor, theta: Tensor, labels: Tensor, shape: Tensor | None = None) -> Tensor:
        """``c + W_θ θ + b_θ + E[obj]`` (+ ``W_β β`` with ``condition_on_shape``).

        c (..., C), theta (..., 132), labels (...,) int64, shape (..., shape_dim) → (..., C).
        """
        ctx = c + self.pose_embedding(theta) + self.object_embedding(labels)
        if self.shape_embedding is not None:
            if shape is None:
                raise ValueError("condition_on_shape is on: offset_context needs the shape")
            ctx = ctx + self.shape_embedding(shape)
        return ctx

    # --- the flows --------------------------------------------------------------------------------------

    def mode(self, c: Tensor, labels: Tensor, shape: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """θ* = f_θ(0 | c) (B, 132) and γ* = f_γ(0 | c + W θ* + E[obj]) (B, k): the joint mode."""
        theta = self.pose_flow.mode(c)
        gamma = self.offset_flow.mode(self.offset_context(c, theta, labels, shape))
        return theta, gamma

    def sample(
        self,
        c: Tensor,
        labels: Tensor,
        num_samples: int,
        *,
        generator: torch.Generator | None,
        shape: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """K reparameterised samples: θ_k = f_θ(z_k | c), γ_k = f_γ(z'_k | c + W θ_k + E[obj]).

        Returns theta (K, B, 132), gamma (K, B, k); differentiable in the net's parameters.
        """
        K, B = num_samples, c.shape[0]
        cK = c.unsqueeze(0).expand(K, *c.shape).reshape(K * B, -1)
        lK = labels.unsqueeze(0).expand(K, B).reshape(K * B)
        sK = None if shape is None else shape.unsqueeze(0).expand(K, *shape.shape).reshape(K * B, -1)
        z = randn((K * B, POSE_DIM), generator, c)
        theta = self.pose_flow.from_noise(z, c, repeats=K)  # = from_noise(z, cK), c's projection once
        z2 = randn((K * B, self.latent_dim), generator, c)
        gamma = self.offset_flow.from_noise(z2, self.offset_context(cK, theta, lK, sK))
        return theta.reshape(K, B, POSE_DIM), gamma.reshape(K, B, self.latent_dim)

    def nll(
        self,
        c: Tensor,
        theta_gt: Tensor,
        gamma_gt: Tensor,
        labels: Tensor,
        *,
        generator: torch.Generator | None,
        theta_noise: float = 1e-3,
        gamma_noise: float = 1e-2,
        shape: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Per-sample −log p(θ_gt + ε | c) and −log p(γ_gt + ε' | c + W(θ_gt + ε) + E) (B,), (B,).

        ε ~ N(0, theta_noise²), ε' ~ N(0, gamma_noise²) as in [rel] (dequantisation of exact targets).
        Call this before :meth:`mode` in a training step: it is the flows' first training-mode forward,
        which initialises ActNorm from data.
        """
        theta = theta_gt + theta_noise * randn(theta_gt.shape, generator, theta_gt)
        gamma = gamma_gt + gamma_noise * randn(gamma_gt.shape, generator, gamma_gt)
        nll_theta = -self.pose_flow.log_prob(theta, c)
        nll_gamma = -self.offset_flow.log_prob(gamma, self.offset_context(c, theta, labels, shape))
        return nll_theta, nll_gamma


def randn(shape, generator: torch.Generator | None, like: Tensor) -> Tensor:
    """Standard normal draws of ``shape`` from ``generator`` (on its own device), as ``like``'s device/dtype."""
    device = generator.device if generator is not None else like.device
    z = torch.randn(tuple(shape), generator=generator, device=device, dtype=torch.float32)
    return z.to(device=like.device, dtype=like.dtype)
