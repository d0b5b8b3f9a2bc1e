"""Build a :class:`~hoi.latent.LatentSpace` from HOI instances (the official ``extract_pca.py`` step).

Per object category: the body anchors of every instance's body in the pelvis frame (identity global
orientation, pelvis at the origin), the object anchors under ``(R_rel, t_rel)``, then the exact
factored PCA. Instances are capped per object (30,000 in [rel], after a seeded shuffle); instances with
non-finite anchors are dropped (the official code swaps in a random other instance instead).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import torch

from hoi.anchors import AnchorConfig, sample_body_anchors, sample_object_anchors
from hoi.body.base import BodyModel
from hoi.config import PositiveInt, Range, config_to_dict
from hoi.datasets.suite import SuiteDataset
from hoi.instance import HOIInstance, sample_seed
from hoi.io.bounds import MAX_LATENT_K
from hoi.latent import LatentSpace, OffsetPCA, fit_offset_pca
from hoi.objects import ObjectTemplate

__all__ = [
    "LatentBuildConfig",
    "LatentTaskConfig",
    "anchors_of",
    "build_latent_space",
    "latent_from_dataset",
    "object_anchor_seed",
    "save_latent",
]


K_RANGE = Range(
    1, MAX_LATENT_K, note="the data supports at most its number of training instances per object minus one"
)


@dataclass(frozen=True)
class LatentBuildConfig:
    """k latent dimensions (32 in [rel]), the anchor layout, and the per-object instance cap."""

    # Capped before anything is allocated: the components are zero-padded up to k whatever the data holds.
    k: Annotated[int, K_RANGE] = 32  # latent dimensions
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    max_instances: PositiveInt = 30_000
    batch: PositiveInt = 64


def anchors_of(
    body: BodyModel, instances: list[HOIInstance], body_idx: np.ndarray, q: np.ndarray, *, batch: int = 64
) -> tuple[torch.Tensor, torch.Tensor]:
    """Body anchors h (N, m, 3) in the pelvis frame and object anchors o (N, n, 3), float64.

    ``q`` (n, 3) are the object anchors in the centred template.
    """
    hs, os_ = [], []
    idx = torch.as_tensor(body_idx, dtype=torch.long)
    q_t = torch.as_tensor(q, dtype=torch.float64)
    for s in range(0, len(instances), batch):
        chunk = instances[s : s + batch]
        pose = torch.as_tensor(np.stack([i.pose for i in chunk]), dtype=body.dtype).clone()
        pose[:, 0] = torch.eye(3, dtype=body.dtype)
        shape = torch.as_tensor(np.stack([i.shape for i in chunk]), dtype=body.dtype)
        with torch.no_grad():
            out = body(pose, shape)
        h = (out.vertices[:, idx] - out.joints[:, :1]).double()
        R = torch.as_tensor(np.stack([i.R_rel for i in chunk]))
        t = torch.as_tensor(np.stack([i.t_rel for i in chunk]))
        hs.append(h)
        os_.append(torch.einsum("bij,nj->bni", R, q_t) + t[:, None])
    return torch.cat(hs), torch.cat(os_)


def build_latent_space(
    instances: Iterable[HOIInstance],
    body: BodyModel,
    templates: dict[str, ObjectTemplate],
    cfg: LatentBuildConfig = LatentBuildConfig(),
) -> tuple[LatentSpace, dict]:
    """One latent space per object category present in ``instances``; returns it and a fit report."""
    K_RANGE.validate(cfg.k, "build.k")  # a config built in code skips load_config's range check
    by_object: dict[str, list[HOIInstance]] = {}
    for inst in instances:
        if inst.body_model != body.name:
            raise ValueError(
                f"instance {inst.instance_id}: body model {inst.body_model!r}, expected {body.name!r}"
            )
        by_object.setdefault(inst.object_name, []).append(inst)
    if not by_object:
        raise ValueError("no instances to fit a latent space on")
    missing = sorted(set(by_object) - set(templates))
    if missing:
        raise KeyError(f"no template for object(s) {missing}; have {sorted(templates)}")
    a = cfg.anchors
    body_idx = sample_body_anchors(
        body.parts.cpu().numpy(), a.body_per_part, np.random.default_rng(a.seed), a.num_parts
    )
    names = tuple(sorted(by_object))
    means, comps, variances, obj_idx, obj_pts, report = [], [], [], [], [], {}
    for name in names:
        tpl = templates[name]
        # Each object's own stream: adding an object to a dataset leaves the others' anchors unchanged.
        rng = np.random.default_rng(object_anchor_seed(a.seed, name))
        idx = sample_object_anchors(tpl, a.object_count, rng, method=a.object_method, radius=a.object_radius)
        insts = by_object[name]
        order = np.random.default_rng([a.seed, len(insts)]).permutation(len(insts))[: cfg.max_instances]
        h, o = anchors_of(body, [insts[i] for i in order], body_idx, tpl.vertices[idx], batch=cfg.batch)
        ok = torch.isfinite(h).all(dim=(1, 2)) & torch.isfinite(o).all(dim=(1, 2))
        h, o = h[ok], o[ok]
        k = min(cfg.k, len(h) - 1)
        if k >= 1:
            pca = fit_offset_pca(h, o, k)
        else:  # one instance: its anchors as the mean, no components (as [rel] does for empty objects)
            mean = torch.cat([h[0], o[0]])
            pca = OffsetPCA(mean, mean.new_zeros(0, *mean.shape), mean.new_zeros(0))
        pad = cfg.k - k  # too few instances: zero components
        means.append(pca.mean)
        comps.append(torch.cat([pca.components, pca.components.new_zeros(pad, *pca.components.shape[1:])]))
        variances.append(torch.cat([pca.explained_variance, pca.explained_variance.new_zeros(pad)]))
        obj_idx.append(torch.as_tensor(idx))
        obj_pts.append(torch.as_tensor(tpl.vertices[idx]))
        report[name] = {
            "instances": len(h),
            "k": k,
            "explained_variance": pca.explained_variance.sum().item(),
        }
    space = LatentSpace(
        object_names=names,
        body_anchor_indices=torch.as_tensor(body_idx),
        object_anchor_indices=torch.stack(obj_idx),
        object_anchors=torch.stack(obj_pts),
        mean=torch.stack(means),
        components=torch.stack(comps),
        explained_variance=torch.stack(variances),
        body_model=body.name,
        # The whole build config (hoi.config: config_from_dict(LatentBuildConfig, meta["build"]) rebuilds it).
        meta={
            "build": config_to_dict(cfg),
            "object_anchor_seed": "sample_seed(anchors.seed, 'object', name)",
        },
    )
    space.validate()
    return space, report


def object_anchor_seed(seed: int, name: str) -> int:
    """The seed of object ``name``'s anchor draw: from (anchor seed, name) only."""
    return sample_seed(seed, "object", name)


def latent_from_dataset(
    dataset_dir: str | Path, body: BodyModel, build_cfg: LatentBuildConfig = LatentBuildConfig()
) -> tuple[LatentSpace, dict]:
    """The latent space of a dataset written by ``invoke render``: its finished instances (manifest) and
    the templates recorded with it (:meth:`hoi.datasets.suite.SuiteDataset.templates`)."""

    ds = SuiteDataset(dataset_dir)
    keys = ds.instance_ids()
    if not keys:
        raise ValueError(
            f"{Path(dataset_dir) / 'manifest.jsonl'}: no finished instances to fit a latent space on"
        )
    instances = [ds.instance(k) for k in keys]
    templates = ds.templates().subset(i.object_name for i in instances)
    return build_latent_space(instances, body, templates, build_cfg)


@dataclass(frozen=True)
class LatentTaskConfig:
    """``invoke latent``: which dataset, which body model, and the build settings.

    The object templates are the ones recorded with the dataset (``templates.json``; procedural ones for
    datasets written before it existed), so the latent space indexes the same meshes the renders used.
    """

    # a dataset written by `invoke render` (its manifest and instance.json files)
    dataset: Path = Path("out/render")
    out: Path = Path("out/latent.safetensors")  # output .safetensors file
    body: str = "anny"  # anny | smplh | smplx
    body_model_dir: Path | None = None  # folder with the SMPL-H / SMPL-X .npz model files
    build: LatentBuildConfig = field(default_factory=LatentBuildConfig)


def save_latent(space: LatentSpace, path: str | Path) -> Path:
    """Write ``space`` to ``path`` atomically (flushed, then renamed; a failure leaves no temporary file)."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; name the .safetensors file to write")
    space.save(path)  # LatentSpace.save is itself atomic
    return path
