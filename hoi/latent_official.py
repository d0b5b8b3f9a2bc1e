"""The release's PCA pickle (``<dataset>_pca_models_n32_64_d32.pkl``, docs/method.md §3) as a :class:`LatentSpace`.

The pickle maps each object name to ``{'mean': (3·m·n,), 'components': (k, 3·m·n), 'smpl_anchor_indices': 22 ×
32 list, 'object_anchor_indices': list of n}``: a PCA over dense offsets ``x = D y`` (layout [body anchor i][object
anchor j][xyz]). Every row of it lies in the range of ``D``, because the mean and sklearn's components are
combinations of offset vectors. So each is written exactly in anchor space as ``a = G⁺ Dᵀ c``
(:func:`hoi.offsets.gram_power`), with ``D a = c``: decoding ``D (ȳ + Σ γ_k a_k)`` gives the release's
``μ + Cᵀ γ`` and encoding ``a_kᵀ G (y − ȳ)`` its ``C (x − μ)``. ``ȳ`` is the mean's minimum-norm anchors, so it
differs from a fitted mean anchor set by a common translation, which no offset sees.

The file (about 350 MB for BEHAVE's 20 objects) is unpickled from disk through the restricted unpickler and each
object's arrays are dropped once converted, so it is held once.
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping, Sequence
from pathlib import Path

import numpy as np
import torch

from hoi.io.safe_pickle import safe_load_pickle
from hoi.latent import LatentSpace
from hoi.objects import ObjectTemplate
from hoi.offsets import difference_adjoint, gram_power, materialise_offsets

__all__ = ["OFFICIAL_PCA_FIELDS", "OfficialPCAError", "latent_from_official_pca", "read_official_pca"]

OFFICIAL_PCA_FIELDS = ("mean", "components", "smpl_anchor_indices", "object_anchor_indices")
RANGE_TOLERANCE = 1e-3  # relative distance of a row from D's range; float32 rounding is ~1e-7


class OfficialPCAError(ValueError):
    """A PCA pickle that is not the release's layout, or does not fit the dataset; names the file and field."""


def read_official_pca(path: str | Path) -> dict[str, dict]:
    """The pickle at ``path`` through the restricted unpickler, checked to be ``{name: {four fields}}``."""
    path = Path(path)
    data = safe_load_pickle(path)
    if not isinstance(data, dict) or not data:
        raise OfficialPCAError(f"{path}: expected a dict object name → PCA fields, got {type(data).__name__}")
    for name, entry in data.items():
        if not isinstance(entry, dict):
            raise OfficialPCAError(f"{path}: field {name!r} is a {type(entry).__name__}, expected a dict")
        missing = [f for f in OFFICIAL_PCA_FIELDS if f not in entry]
        if missing:
            raise OfficialPCAError(f"{path}: object {name!r} lacks field(s) {missing}")
    return data


def _indices(value, source: str, field: str) -> np.ndarray:
    try:
        out = np.asarray(value, dtype=np.int64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise OfficialPCAError(f"{source}: field {field!r} is not a list of vertex indices ({err})") from None
    if out.size == 0 or out.min() < 0:
        raise OfficialPCAError(f"{source}: field {field!r} is empty or holds a negative index")
    return out


def _anchor_space(rows: np.ndarray, m: int, n: int, source: str, field: str) -> torch.Tensor:
    """Dense offset rows (R, 3·m·n) → anchor-space rows (R, m + n, 3) with ``D a = row``, float64."""
    dense = torch.from_numpy(np.asarray(rows, dtype=np.float64)).reshape(-1, m, n, 3)
    anchors = gram_power(difference_adjoint(dense), m, -1.0)
    scale = dense.flatten(1).norm(dim=1)
    miss = (materialise_offsets(anchors, m) - dense).flatten(1).norm(dim=1)
    bad = miss > RANGE_TOLERANCE * scale.clamp_min(1e-12)
    if bool(bad.any()):
        row = int(bad.nonzero()[0, 0])
        raise OfficialPCAError(
            f"{source}: field {field!r} row {row} is not an offset vector o_j − h_i (relative residual "
            f"{float(miss[row] / scale[row]):.2g}); not a StackFLOW PCA of {m} × {n} anchors?"
        )
    return anchors


def _object_space(
    entry: Mapping, template: ObjectTemplate, m: int, source: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(object anchor indices (n,), mean (m + n, 3), components (k, m + n, 3)) of one object's entry."""
    idx = _indices(entry["object_anchor_indices"], source, "object_anchor_indices")
    if idx.max() >= len(template.vertices):
        raise OfficialPCAError(
            f"{source}: field 'object_anchor_indices' indexes vertex {int(idx.max())}, the template has "
            f"{len(template.vertices)}; the pickle was built on another mesh of this object"
        )
    n = idx.size
    mean, comps = np.asarray(entry["mean"]), np.asarray(entry["components"])
    if mean.shape != (3 * m * n,) or comps.ndim != 2 or comps.shape[1] != 3 * m * n:
        raise OfficialPCAError(
            f"{source}: fields 'mean' {mean.shape} and 'components' {comps.shape} do not fit {m} body × {n} "
            f"object anchors: expected ({3 * m * n},) and (k, {3 * m * n})"
        )
    return (
        torch.from_numpy(idx),
        _anchor_space(mean[None], m, n, source, "mean")[0],
        _anchor_space(comps, m, n, source, "components"),
    )


def latent_from_official_pca(
    pca: MutableMapping[str, dict],
    object_names: Sequence[str],
    templates: Mapping[str, ObjectTemplate],
    body_model: str,
    *,
    source: str,
) -> LatentSpace:
    """The latent space of a release PCA pickle, objects in ``object_names`` order (the dataset's label order).

    ``pca``: :func:`read_official_pca`'s dict; each object's entry is removed from it once converted.
    ``templates``: the dataset's centred templates (the anchors index their vertices). ``source`` names the file.
    """
    unknown, absent = sorted(set(pca) - set(object_names)), sorted(set(object_names) - set(pca))
    if unknown or absent:
        raise OfficialPCAError(
            f"{source}: the pickle's objects are not the dataset's: {len(unknown)} unknown ({unknown[:4]}), "
            f"{len(absent)} absent ({absent[:4]}); is it the PCA of another dataset?"
        )
    body_idx = _indices(pca[object_names[0]]["smpl_anchor_indices"], source, "smpl_anchor_indices")
    m = body_idx.size
    obj_idx, means, comps = [], [], []
    for name in object_names:
        entry = pca.pop(name)
        where = f"{source}: object {name!r}"
        if not np.array_equal(_indices(entry["smpl_anchor_indices"], where, "smpl_anchor_indices"), body_idx):
            raise OfficialPCAError(f"{where}: field 'smpl_anchor_indices' differs from {object_names[0]!r}'s")
        idx, mean, comp = _object_space(entry, templates[name], m, where)
        obj_idx.append(idx)
        means.append(mean)
        comps.append(comp)
        del entry
    ks, ns = {c.shape[0] for c in comps}, {i.numel() for i in obj_idx}
    if len(ks) != 1 or len(ns) != 1:
        raise OfficialPCAError(
            f"{source}: objects differ in k {sorted(ks)} or object anchor count {sorted(ns)}"
        )
    space = LatentSpace(
        object_names=tuple(object_names),
        body_anchor_indices=torch.from_numpy(body_idx),
        object_anchor_indices=torch.stack(obj_idx),
        object_anchors=torch.stack(
            [
                torch.as_tensor(templates[n].vertices[i.numpy()], dtype=torch.float64)
                for n, i in zip(object_names, obj_idx)
            ]
        ),
        mean=torch.stack(means),
        components=torch.stack(comps),
        explained_variance=torch.zeros(len(object_names), ks.pop(), dtype=torch.float64),  # not in the pickle
        body_model=body_model,
        meta={
            "imported_from": str(source),
            "explained_variance": "unknown (the release pickle does not store it)",
        },
    )
    space.validate(source=source)
    return space
