"""The release's network checkpoint (``latest_checkpoint.pth``, docs/official.md) in this suite's layout.

The release saves three state dicts (docs/method.md §5–§6.3):

* ``backbone``: ``nn.Sequential(*resnet50.children()[:-1], Conv2d(2048, C, 1))``, so its keys are the
  children's indices: ``0`` conv1, ``1`` bn1, ``4``–``7`` layer1–4, ``9`` the 1×1 conv (2 relu, 3 maxpool and
  8 avgpool hold no weights);
* ``header`` (FCHeader): ``layers.0`` and ``layers.2`` (Linear C → H → 13) and the ``init_cam`` buffer (1, 3);
* ``stackflow``: ``smpl_flow.flow`` and ``offset_flow.flow`` (nflows ConditionalGlow of the ProHMR fork),
  ``smpl_pose_embedding`` (Linear 132 → C) and ``object_embedding`` (Embedding 20 × C).

:func:`suite_state` renames them to :class:`train.model.network.StackFlowNet`'s keys and
:func:`architecture` reads the sizes a :class:`~train.model.network.ModelConfig` needs from their shapes.
Nothing is computed: the arithmetic of both layouts is the same (tests/test_import_official.py evaluates the
release's equations directly on the same weights).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass

from torch import Tensor

from train.model.network import RELEASE_INIT_CAM, ModelConfig

__all__ = [
    "OFFICIAL_PARTS",
    "OfficialCheckpointError",
    "OfficialNet",
    "architecture",
    "official_name",
    "suite_name",
    "suite_state",
]

OFFICIAL_PARTS = ("backbone", "header", "stackflow")

# nflows: Flow._transform is a CompositeTransform, its ModuleList is _transforms.
_GLOW = "flow._transform._transforms."
# (release key prefix, StackFlowNet key prefix), one row per module; the backbone rows are the children of
# resnet50 up to its pooling (2 relu, 3 maxpool, 8 avgpool hold no weights) and then the 1×1 conv.
PREFIXES: tuple[tuple[str, str], ...] = (
    ("backbone.0.", "backbone.conv1."),
    ("backbone.1.", "backbone.bn1."),
    ("backbone.4.", "backbone.layer1."),
    ("backbone.5.", "backbone.layer2."),
    ("backbone.6.", "backbone.layer3."),
    ("backbone.7.", "backbone.layer4."),
    ("backbone.9.", "feature_conv."),
    ("header.layers.0.", "head_mlp.0."),
    ("header.layers.2.", "head_mlp.2."),
    ("header.init_cam", "cam_init"),
    ("stackflow.smpl_flow." + _GLOW, "pose_flow.layers."),
    ("stackflow.offset_flow." + _GLOW, "offset_flow.layers."),
    ("stackflow.smpl_pose_embedding.", "pose_embedding."),
    ("stackflow.object_embedding.", "object_embedding."),
)
# Release entries with no counterpart: the base distributions' constants (N(0, I) is fixed here).
DROPPED = tuple(
    f"stackflow.{f}.flow.{part}."
    for f in ("smpl_flow", "offset_flow")
    for part in ("_distribution", "_embedding_net")
)


class OfficialCheckpointError(ValueError):
    """A release checkpoint that is not in the layout this importer knows; the message names the file."""


@dataclass(frozen=True)
class OfficialNet:
    """The release network as :class:`StackFlowNet` weights: ``state`` in its keys (``shape_init`` aside, which
    the release does not have: its β are the head's output, i.e. ``shape_init`` = 0) and its ``config``."""

    state: dict[str, Tensor]
    config: ModelConfig
    latent_dim: int
    num_objects: int


def _renamed(key: str, table: tuple[tuple[str, str], ...]) -> str | None:
    for old, new in table:
        if key.startswith(old):
            return new + key[len(old) :]
    return None


def suite_name(official: str) -> str | None:
    """The :class:`StackFlowNet` key of a release key (``part.key``); None when it has none."""
    return _renamed(official, PREFIXES)


def official_name(suite: str) -> str:
    """The release key (``part.key``) of a :class:`StackFlowNet` key, for messages; the key itself if none."""
    return _renamed(suite, tuple((new, old) for old, new in PREFIXES)) or suite


def suite_state(checkpoint: Mapping, source: str) -> dict[str, Tensor]:
    """The three release state dicts of ``checkpoint`` renamed to :class:`StackFlowNet` keys.

    A key the table does not know is refused, named as the release names it (``part.key``).
    """
    out: dict[str, Tensor] = {}
    unknown = []
    for name in OFFICIAL_PARTS:
        part = checkpoint.get(name)
        if not isinstance(part, Mapping) or not all(isinstance(v, Tensor) for v in part.values()):
            have = sorted(k for k in checkpoint if isinstance(k, str))
            raise OfficialCheckpointError(
                f"{source}: field {name!r} is missing or not a state dict (the file has {have}); a StackFLOW "
                f"release checkpoint holds {list(OFFICIAL_PARTS)}"
            )
        if part and all(k.startswith("module.") for k in part):  # saved from inside DataParallel
            part = {k[len("module.") :]: v for k, v in part.items()}
        for key, value in part.items():
            full = f"{name}.{key}"
            ours = suite_name(full)
            if ours is not None:
                out[ours] = value.reshape(-1) if ours == "cam_init" else value
            elif not full.startswith(DROPPED):
                unknown.append(full)
    if unknown:
        raise OfficialCheckpointError(
            f"{source}: {len(unknown)} unexpected key(s) for a ResNet-50 StackFLOW release checkpoint "
            f"({', '.join(unknown[:4])}{', …' if len(unknown) > 4 else ''})"
        )
    return out


def _shape(state: Mapping[str, Tensor], key: str, source: str, ndim: int) -> tuple[int, ...]:
    if key not in state or state[key].ndim != ndim:
        got = "missing" if key not in state else f"of shape {tuple(state[key].shape)}"
        raise OfficialCheckpointError(f"{source}: weight {key!r} (suite name) is {got}; expected {ndim}-d")
    return tuple(state[key].shape)


def _flow_sizes(state: Mapping[str, Tensor], flow: str, source: str) -> tuple[int, int, int, int]:
    """(features D, hidden H, layers, blocks per layer) of one renamed flow."""
    layers = {int(m.group(1)) for k in state if (m := re.match(rf"{flow}\.layers\.(\d+)\.", k))}
    if not layers or len(layers) % 3 or layers != set(range(len(layers))):
        raise OfficialCheckpointError(
            f"{source}: the {flow} has transforms {sorted(layers)}; expected 3 per Glow step "
            "(ActNorm, LULinear, AdditiveCoupling)"
        )
    features = _shape(state, f"{flow}.layers.0.log_scale", source, 1)[0]
    hidden = _shape(state, f"{flow}.layers.2.transform_net.initial_layer.weight", source, 2)[0]
    blocks = {
        int(m.group(1))
        for k in state
        if (m := re.match(rf"{flow}\.layers\.2\.transform_net\.blocks\.(\d+)\.", k))
    }
    return features, hidden, len(layers) // 3, len(blocks)


def architecture(state: Mapping[str, Tensor], source: str) -> OfficialNet:
    """The :class:`ModelConfig` the renamed ``state`` (:func:`suite_state`) fits, read from its shapes.

    The camera the head's output is added to is the checkpoint's own ``init_cam`` (BEHAVE's [0, 0.75, 2], or
    InterCap's); the flows keep the fork's dropout and batch norm (docs/method.md §5.4).
    """
    feature = _shape(state, "feature_conv.weight", source, 4)
    if feature[:2] != (2048, 2048):
        raise OfficialCheckpointError(
            f"{source}: backbone.9.weight has shape {feature}; the release's ResNet-50 feature is 2048-d"
        )
    head_hidden = _shape(state, "head_mlp.0.weight", source, 2)[0]
    pose_d, hidden, layers, blocks = _flow_sizes(state, "pose_flow", source)
    latent_d, hidden_o, layers_o, blocks_o = _flow_sizes(state, "offset_flow", source)
    if (hidden, layers, blocks) != (hidden_o, layers_o, blocks_o) or pose_d != 132:
        raise OfficialCheckpointError(
            f"{source}: the pose flow (D {pose_d}, hidden {hidden}, {layers} layers × {blocks} blocks) and the "
            f"offset flow (D {latent_d}, hidden {hidden_o}, {layers_o} × {blocks_o}) are not the release's pair "
            "(pose D 132, both the same size)"
        )
    num_objects = _shape(state, "object_embedding.weight", source, 2)[0]
    cam = tuple(float(v) for v in state["cam_init"].tolist()) if "cam_init" in state else RELEASE_INIT_CAM
    if len(cam) != 3:
        raise OfficialCheckpointError(
            f"{source}: header.init_cam has {len(cam)} values, expected 3 (s, tx, ty)"
        )
    config = ModelConfig(
        backbone="resnet50",
        feature_conv=True,
        head_hidden=head_hidden,
        flow_hidden=hidden,
        flow_layers=layers,
        flow_blocks=blocks,
        num_objects=num_objects,
        init_cam=cam,
        init_cam_release=cam == RELEASE_INIT_CAM,
    )
    return OfficialNet(state=dict(state), config=config, latent_dim=latent_d, num_objects=num_objects)
