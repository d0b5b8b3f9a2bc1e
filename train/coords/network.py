"""The object-coordinate network: EPro-PnP's output layout from a ResNet sized for the CPU (docs/correspondences.md).

``crop (B, 3, S, S)`` → ResNet to stride 32 → a decoder of transposed convolutions (×2 each) that adds the
ResNet's stride-16, 8 and 4 features on the way up (a U-Net's skips: a small crop keeps its detail) and
goes on to 64 × 64 → per cell 3 normalised object coordinates (one triple per object, CDPN's class-specific
channels, read at the sample's label) and 2 weight logits; a global scale per axis from the pooled features.
Per cell:

* ``x3d = noc · half_extent`` metres in the centred template frame;
* ``w2d = sigmoid(logit) · exp(scale)`` per image axis, the inverse scale of a Laplace distribution of the
  cell's reprojection residual, in units of grid cells (× 64 / side for pixels, :func:`pixel_weights`).

The loss (:meth:`CoordsNet.training_losses`) on the visible object's cells: L1 on the coordinates, plus the
Laplace negative log-likelihood ``w·|r| − log w`` of the residual ``r`` of ``x3d`` reprojected with the GT pose
(in cells), which makes the weights mean confidence; by default its gradient stops at the coordinates
(``losses.reprojection_coord_grad``), which the L1 alone trains. Off the object there is nothing to
reproject: the weights there pay ``λ_off · w`` alone, which drives them to 0, as EPro-PnP's weights are off
the object. A symmetric object's targets (and the pose they reproject with) are first resolved over its
symmetry group (:mod:`train.coords.symmetry`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import torch
from torch import Tensor, nn

from hoi.config import NonNegativeFloat, PositiveInt, Range
from hoi.datasets.epropnp import GRID_SIZE
from train.coords.symmetry import resolve_symmetry
from train.model.network import FEATURE_DIMS, Backbone, build_backbone

__all__ = ["CoordsLossConfig", "CoordsModelConfig", "CoordsNet", "pixel_weights", "reprojection_cells"]


@dataclass(frozen=True)
class CoordsModelConfig:
    """Architecture. EPro-PnP-6DoF uses a ResNet-50 at 256 px; the default here is a ResNet-18 for the CPU."""

    backbone: Backbone = "resnet18"
    backbone_weights: Path | None = None  # local torchvision-layout state dict (fc.* ignored); None = random
    head_channels: PositiveInt = 32  # channels of the decoder (its cost at 64 × 64 grows with their square)


@dataclass(frozen=True)
class CoordsLossConfig:
    """Weights of the loss terms (module docstring)."""

    coord: NonNegativeFloat = 1.0  # L1 on the normalised coordinates of the visible cells
    reprojection: NonNegativeFloat = 1.0  # Laplace NLL of the reprojection residual (cells)
    off_object: NonNegativeFloat = 1.0  # λ_off: the cost per unit weight of a cell off the visible object
    # a residual is clamped to this many cells in the NLL, so a wild early prediction does not dominate
    max_residual: Annotated[float, Range(1.0)] = 64.0
    # the share of the NLL's gradient that reaches the coordinates (0: it trains the weights alone). A point
    # moves 8–20 cells per NOC unit on the demo's crops, so at 1 the NLL's pull on the coordinates is 11–23 ×
    # the L1's; it drowns the L1 (which alone holds the depth) and the coordinates stall near the mean
    reprojection_coord_grad: Annotated[float, Range(0.0, 1.0)] = 0.0


def _up(channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose2d(channels, channels, 4, stride=2, padding=1, bias=False),
        nn.BatchNorm2d(channels),
        nn.ReLU(True),
    )


LAYER_CHANNELS = {
    "resnet18": (64, 128, 256, 512),
    "resnet34": (64, 128, 256, 512),
    "resnet50": (256, 512, 1024, 2048),
}


class CoordsNet(nn.Module):
    """The network and its loss; ``object_names`` fixes the order of the per-object coordinate channels and of
    the ``half_extents`` buffer (objects, 3), each object's NOC unit in metres."""

    def __init__(
        self,
        cfg: CoordsModelConfig,
        loss: CoordsLossConfig,
        object_names: list[str],
        input_size: int,
    ):
        super().__init__()
        self.cfg, self.loss_cfg, self.object_names, self.input_size = (
            cfg,
            loss,
            list(object_names),
            input_size,
        )
        net = build_backbone(cfg.backbone, cfg.backbone_weights)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.layers = nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4])  # strides 4, 8, 16, 32
        extra = round(math.log2(GRID_SIZE * 4 / input_size))  # ×2 steps after the stride-4 skip
        if extra < 0 or input_size * 2**extra != GRID_SIZE * 4:
            raise ValueError(
                f"input_size {input_size}: 64 × 4 / input_size must be a power of 2 (64, 128 or 256)"
            )
        h = cfg.head_channels
        self.lateral = nn.ModuleList([nn.Conv2d(c, h, 1) for c in LAYER_CHANNELS[cfg.backbone]])
        self.up = nn.ModuleList([_up(h) for _ in range(3 + extra)])
        self.out = nn.Sequential(
            nn.Conv2d(h, h, 3, padding=1), nn.ReLU(True), nn.Conv2d(h, 3 * len(self.object_names) + 2, 1)
        )
        self.scale = nn.Linear(FEATURE_DIMS[cfg.backbone], 2)
        nn.init.zeros_(self.scale.weight)
        nn.init.zeros_(self.scale.bias)
        # (objects, 3) metres: each object's NOC unit, set from the training templates; it travels with the
        # weights, so a prediction needs no template
        self.register_buffer("half_extents", torch.ones(len(self.object_names), 3))

    def forward(self, image: Tensor, label: Tensor) -> tuple[Tensor, Tensor]:
        """``image`` (B, 3, S, S), ``label`` (B,) → ``noc`` (B, 3, 64, 64) and ``w`` (B, 2, 64, 64) ≥ 0 (cells⁻¹)."""
        features = []
        x = self.stem(image)
        for layer in self.layers:
            x = layer(x)
            features.append(x)
        y = self.lateral[3](features[3])
        for i, up in enumerate(self.up):
            y = up(y)
            if i < 3:  # strides 16, 8, 4: add the ResNet's features of that scale
                y = y + self.lateral[2 - i](features[2 - i])
        y = self.out(y)
        f = features[3]
        B = y.shape[0]
        coords = y[:, :-2].reshape(B, len(self.object_names), 3, GRID_SIZE, GRID_SIZE)
        noc = coords[torch.arange(B, device=y.device), label]
        scale = self.scale(f.mean(dim=(2, 3))).clamp(-10, 10).exp()
        w = torch.sigmoid(y[:, -2:]) * scale[:, :, None, None]
        return noc, w

    def training_losses(
        self, batch: dict, *, epoch: int, generator: torch.Generator | None
    ) -> dict[str, Tensor]:
        """Weighted terms + ``total`` + ``raw/<name>`` (unweighted, detached); the Trainer's contract."""
        noc, w = self(batch["image"], batch["label"])
        terms = coords_terms(noc, w, batch, self.loss_cfg)
        weights = {
            "coord": self.loss_cfg.coord,
            "reprojection": self.loss_cfg.reprojection,
            "off_object": self.loss_cfg.off_object,
        }
        out = {k: weights[k] * v for k, v in terms.items()}
        out["total"] = sum(out.values())
        out.update({f"raw/{k}": v.detach() for k, v in terms.items()})
        return out

    @torch.no_grad()
    def validation_metrics(self, batch: dict) -> dict[str, Tensor]:
        """On the visible cells, against the symmetry-resolved targets: the mean coordinate error (mm), the
        share within 1 cm, and the mean L1 of the normalised coordinates (the training term's unit)."""
        noc, _ = self(batch["image"], batch["label"])
        target, _ = resolve_symmetry(noc, batch)
        on = batch["on"] > 0.5
        diff = (noc - target).permute(0, 2, 3, 1)  # (B, 64, 64, 3) normalised
        err = (diff * batch["half_extent"][:, None, None]).norm(dim=-1)[on]  # metres
        return {
            "coord_error_mm": 1000 * err.mean(),
            "within_1cm": (err < 0.01).float().mean(),
            "coord_l1": diff[on].abs().mean(),
        }


def reprojection_cells(noc: Tensor, batch: dict) -> Tensor:
    """(B, 4096, 2) residual, in grid cells, of each cell's ``x3d = noc · half_extent`` projected with the GT
    pose (``R``, ``t``, ``K``) against the cell's pixel ``x2d``."""
    B = noc.shape[0]
    x3d = noc.permute(0, 2, 3, 1).reshape(B, -1, 3) * batch["half_extent"][:, None]
    cam = x3d @ batch["R"].transpose(1, 2) + batch["t"][:, None]
    uvw = cam @ batch["K"].transpose(1, 2)
    uv = uvw[..., :2] / uvw[..., 2:].clamp_min(1e-3)
    return (uv - batch["x2d"]) * (GRID_SIZE / batch["side"])[:, None, None]


def coords_terms(noc: Tensor, w: Tensor, batch: dict, cfg: CoordsLossConfig) -> dict[str, Tensor]:
    """The unweighted terms (scalars) of ``noc`` (B, 3, 64, 64) and ``w`` (B, 2, 64, 64): ``coord``,
    ``reprojection`` (Laplace NLL, per visible cell and axis) and ``off_object`` (mean weight of the other
    cells × 1). A symmetric object's targets and pose are resolved first (:func:`resolve_symmetry`)."""
    B = noc.shape[0]
    target, R = resolve_symmetry(noc, batch)
    on = batch["on"].reshape(B, -1) > 0.5
    n_on = on.sum().clamp_min(1)
    coord = ((noc - target).abs().sum(dim=1).reshape(B, -1) * on).sum() / (3 * n_on)
    share = cfg.reprojection_coord_grad
    # the NLL's value is the same whatever the share; only its gradient into the coordinates is scaled
    seen = noc.detach() + share * (noc - noc.detach()) if share < 1 else noc
    r = reprojection_cells(seen, {**batch, "R": R}).abs().clamp(max=cfg.max_residual)
    w_cells = w.permute(0, 2, 3, 1).reshape(B, -1, 2)
    nll = (w_cells * r - torch.log(w_cells.clamp_min(1e-6))).sum(dim=-1)
    reprojection = (nll * on).sum() / (2 * n_on)
    off = ~on
    off_object = (w_cells.sum(dim=-1) * off).sum() / (2 * off.sum().clamp_min(1))
    return {"coord": coord, "reprojection": reprojection, "off_object": off_object}


def pixel_weights(w: Tensor, side: Tensor) -> Tensor:
    """Cell-unit weights (B, …, 2) → per full-resolution pixel (the official ``w2d``'s unit): × 64 / side."""
    return w * (GRID_SIZE / side).reshape(-1, *([1] * (w.dim() - 1)))
