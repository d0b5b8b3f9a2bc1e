"""Re-fit shape coefficients from one body model to another, and a per-frame file cache of the results.

StackFLOW's release trains BEHAVE with the **male** SMPL-H for every subject (docs/method.md §1). The
female subjects' (6, 7, 8) fitted betas belong to the female model, so the release re-fits them: male
betas start from the female ones and Adam (lr 0.1, 100 steps) minimises, per body,

    mean |V_target(x) − V_source(β)| + mean |J_target(x) − J_source(β)|

(means over the V×3 vertex and 22×3 joint coordinates, metres) with the frame's body pose, identity global
orientation and zero translation: the SMPL canonical body frame of :mod:`hoi.body.base`. The result is
StackFLOW's ``smplh_betas_male`` (StackFLOW: scripts/preprocess_annotations.py, ``fit_smplh_male``).

Batches. The per-body losses are **summed**: a body's gradient is its own loss's and Adam updates each
coordinate on its own, so bodies never interact and a batch of N equals N single refits. The release takes
the batch mean instead (the same up to Adam's eps) and its joint term reads smplx's 73 SMPL-H joints (52 +
21 vertex-based ones); here it is the 22 body joints of the hoi body API, the vertex-based ones being
vertices the first term already holds.

Fast path (``method="affine"``, the default for SMPL / SMPL-H / SMPL-X). With the pose fixed, linear blend
skinning is affine in β: the rest mesh and rest joints are linear in β, the joint rotations do not depend
on it, so the posed vertices and joints are ``a + M (x − β)``. The target is evaluated 1 + S times (at β
and β + e_k) to get ``a`` and ``M``, and Adam runs on that map with the loss's closed-form gradient
``Mᵀ (w · sign(residual))`` (w: the 1/3V and 1/66 weights of the means): the same loss and trajectory for
1 + S forward passes instead of a forward and backward pass per step. The result is checked against one
real forward pass (a backend not affine in its shape raises). ``method="forward"`` poses the target at every
step (any backend). Both run in float64 (see :func:`refit_betas`: in float32 the result depends on the
batch, Adam on an L1 loss amplifies rounding noise).

Cache (:func:`cached_refit`): one ``.npz`` (no pickle) of refit shapes keyed by a frame id, each stored
with a digest of its input shape and pose and, for the whole file, fingerprints of both models and the
settings. A frame is refit once; a changed input, model or setting is refit again.
"""

from __future__ import annotations

import copy
import hashlib
import json
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from hoi.body.base import BodyModel
from hoi.body.skeleton import NUM_BODY_JOINTS
from hoi.io.atomic import atomic_path

__all__ = ["CACHE_FORMAT", "cached_refit", "float64_model", "model_fingerprint", "refit_betas"]

Method = Literal["auto", "affine", "forward"]
CACHE_FORMAT = "hoi.refit_betas/1"
_AFFINE_MODELS = ("smpl", "smplh", "smplx")
_AFFINE_TOLERANCE = 1e-4  # metres: the affine map against a real forward pass at the refit shape


def refit_betas(
    source: BodyModel,
    target: BodyModel,
    betas: Tensor,
    pose: Tensor,
    *,
    steps: int = 100,
    lr: float = 0.1,
    method: Method = "auto",
) -> Tensor:
    """Shapes of ``target`` that reproduce ``source``'s bodies (see the module docstring).

    Args:
        source, target: body models with the same ``shape_dim`` and vertex count (e.g. female and male
            SMPL-H). Models that are not float64 are copied to float64 for the fit (see Returns).
        betas: (B, S) source shapes; also the starting point of the target shapes.
        pose: (B, J, 3, 3) rotation matrices, J ≥ 22 (22 body joints or SMPL-H's 52); only joints 1..21 are
            used: the global orientation is replaced by the identity and the translation is zero.
        steps, lr: Adam iterations and learning rate (release: 100, 0.1; Adam's default moments and eps).
        method: ``'affine'``, ``'forward'``, or ``'auto'`` (affine for the SMPL family, else forward).
    Returns:
        (B, S) target shapes, detached, in the dtype of ``betas`` on the target's device. Computed in
        float64: Adam at lr 0.1 on an L1 loss amplifies rounding noise about 10^5-fold over 100 steps, so
        in float32 the result would depend on the batch (±0.01 in β); in float64 it is deterministic and
        equal, to ~1e-12, for a batch and its single rows, and for both methods. ``steps=0``, or ``source``
        equal to ``target``, returns ``betas``.
    Raises:
        ValueError: mismatched models or a wrong shape or value in the arguments.
        RuntimeError: ``method='affine'`` on a backend whose body is not affine in its shape.
    """
    out_dtype = betas.dtype if isinstance(betas, Tensor) else torch.float64
    source, target = _float64_pair(source, target)
    betas, local_pose = _check_inputs(source, target, betas, pose, steps, lr, method)
    with torch.no_grad():
        goal = source(local_pose.to(source.device), betas.to(source.device))
        goal_v, goal_j = goal.vertices.to(target.device), goal.joints.to(target.device)
    if method == "auto":
        method = "affine" if target.name in _AFFINE_MODELS else "forward"
    if method == "affine":
        jac_t, base = _affine_map(target, local_pose, betas)
        offset = base - torch.cat([goal_v.flatten(1), goal_j.flatten(1)], dim=1)
        weight = _coordinate_weights(goal_v.shape[1], goal_j.shape[1], betas)

        def gradient(x: Tensor) -> Tensor:  # d/dx of sum_b mean|r_b|, r = offset + M (x - β)
            residual = offset + ((x - betas)[:, None, :] @ jac_t)[:, 0]
            return (jac_t @ (weight * torch.sign(residual))[..., None])[..., 0]

    else:

        def gradient(x: Tensor) -> Tensor:
            with torch.enable_grad():
                x = x.clone().requires_grad_(True)
                out = target(local_pose, x)
                loss = _per_body_l1(out.vertices - goal_v, out.joints - goal_j).sum()
                return torch.autograd.grad(loss, x)[0]

    shape = _adam(gradient, betas, steps, lr)
    if method == "affine" and steps > 0:
        _check_affine(target, local_pose, shape, base + ((shape - betas)[:, None, :] @ jac_t)[:, 0])
    return shape.to(out_dtype)


def float64_model(body: BodyModel) -> BodyModel:
    """``body`` itself if it is float64, else a float64 copy (the caller's model is left as it is)."""
    return body if body.dtype == torch.float64 else copy.deepcopy(body).to(torch.float64)


def _float64_pair(source: BodyModel, target: BodyModel) -> tuple[BodyModel, BodyModel]:
    """Both models in float64; one copy when they are the same model."""
    source64 = float64_model(source)
    return source64, source64 if target is source else float64_model(target)


def _check_inputs(source, target, betas, pose, steps, lr, method) -> tuple[Tensor, Tensor]:
    """(betas (B, S), pose (B, 22, 3, 3) with identity [0]) in the target's dtype and device, checked."""
    if method not in ("auto", "affine", "forward"):
        raise ValueError(f"method: expected 'auto', 'affine' or 'forward', got {method!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps: expected an integer >= 0, got {steps!r}")
    if not lr > 0:
        raise ValueError(f"lr: expected a positive learning rate, got {lr!r}")
    if source.shape_dim != target.shape_dim or source.num_vertices != target.num_vertices:
        raise ValueError(
            f"source and target: expected body models with the same shape_dim and vertex count, got "
            f"{source.name} ({source.shape_dim}, {source.num_vertices}) and {target.name} "
            f"({target.shape_dim}, {target.num_vertices})"
        )
    if (
        not isinstance(betas, Tensor)
        or betas.ndim != 2
        or betas.shape[1] != target.shape_dim
        or not len(betas)
    ):
        got = tuple(betas.shape) if isinstance(betas, Tensor) else type(betas).__name__
        raise ValueError(f"betas: expected a (B, {target.shape_dim}) tensor, got {got}")
    if not isinstance(pose, Tensor) or pose.ndim != 4 or pose.shape[1] < NUM_BODY_JOINTS:
        got = tuple(pose.shape) if isinstance(pose, Tensor) else type(pose).__name__
        raise ValueError(f"pose: expected (B, J >= {NUM_BODY_JOINTS}, 3, 3) rotation matrices, got {got}")
    if pose.shape[0] != betas.shape[0] or tuple(pose.shape[2:]) != (3, 3):
        raise ValueError(
            f"pose: expected ({betas.shape[0]}, J, 3, 3) to match betas {tuple(betas.shape)}, "
            f"got {tuple(pose.shape)}"
        )
    for name, value in (("betas", betas), ("pose", pose)):
        if not value.is_floating_point() or not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name}: expected finite floating-point values")
    betas = betas.detach().to(target.device, target.dtype)
    local = pose.detach()[:, :NUM_BODY_JOINTS].to(target.device, target.dtype).clone()
    local[:, 0] = torch.eye(3, dtype=target.dtype, device=target.device)  # identity global orientation
    return betas, local


def _per_body_l1(dv: Tensor, dj: Tensor) -> Tensor:
    """(B,) mean |Δ| over the vertex coordinates plus mean |Δ| over the joint coordinates."""
    return dv.abs().flatten(1).mean(1) + dj.abs().flatten(1).mean(1)


def _coordinate_weights(num_vertices: int, num_joints: int, like: Tensor) -> Tensor:
    """(N,) weight of each stacked coordinate (vertices then joints) in :func:`_per_body_l1`."""
    v = torch.full((num_vertices * 3,), 1.0 / (num_vertices * 3), dtype=like.dtype, device=like.device)
    j = torch.full((num_joints * 3,), 1.0 / (num_joints * 3), dtype=like.dtype, device=like.device)
    return torch.cat([v, j])


@torch.no_grad()
def _affine_map(target: BodyModel, pose: Tensor, betas: Tensor) -> tuple[Tensor, Tensor]:
    """``Mᵀ`` (B, S, N) and ``a`` (B, N) of the body ``a + M (x − β)`` (N = 3V + 3·22 stacked vertex and
    joint coordinates), from the target at β and at β + e_k: exact for a body affine in its shape. Stored
    transposed: both products per Adam step then read it contiguously (they are memory-bound)."""

    def stacked(shape: Tensor) -> Tensor:
        out = target(pose, shape)
        return torch.cat([out.vertices.flatten(1), out.joints.flatten(1)], dim=1)

    base = stacked(betas)
    eye = torch.eye(betas.shape[1], dtype=betas.dtype, device=betas.device)
    jac_t = torch.stack([stacked(betas + eye[k]) - base for k in range(betas.shape[1])], dim=1)
    return jac_t, base


def _adam(gradient, start: Tensor, steps: int, lr: float) -> Tensor:
    """Adam (torch's, default moments and eps) from ``start`` (B, S), fed ``gradient(x)`` (B, S)."""
    x = torch.nn.Parameter(start.clone())
    optimizer = torch.optim.Adam([x], lr=lr)
    for _ in range(steps):
        x.grad = gradient(x.detach())
        optimizer.step()
    return x.detach()


@torch.no_grad()
def _check_affine(target: BodyModel, pose: Tensor, shape: Tensor, predicted: Tensor) -> None:
    """Raise if the affine map's body ``predicted`` (B, N) differs from a real forward pass at ``shape``."""
    out = target(pose, shape)
    real = torch.cat([out.vertices.flatten(1), out.joints.flatten(1)], dim=1)
    error = float((real - predicted).abs().max())
    if error > _AFFINE_TOLERANCE:
        raise RuntimeError(
            f"refit_betas: the {target.name} body is not affine in its shape (the affine map is off by "
            f"{error:.3g} m at the refit shape); use method='forward'"
        )


# --- cache ------------------------------------------------------------------------------------------------


def model_fingerprint(body: BodyModel) -> str:
    """sha256 of a body model's name, buffers and parameters (names, dtypes, shapes, values)."""
    digest = hashlib.sha256(body.name.encode())
    tensors = dict(body.named_buffers())
    tensors.update(dict(body.named_parameters()))
    for name in sorted(tensors):
        value = tensors[name].detach().cpu()
        value = (value.float() if value.dtype == torch.bfloat16 else value).contiguous().reshape(-1)
        digest.update(f"{name}|{value.dtype}|{tuple(value.shape)}".encode())
        digest.update(memoryview(value.numpy()).cast("B"))  # no copy of the (large) buffer
    return digest.hexdigest()


def _input_digest(betas: np.ndarray, pose: np.ndarray) -> str:
    """Digest of one frame's input (betas (S,), pose (22, 3, 3)); rounded so that ulp noise does not count."""
    digest = hashlib.sha256()
    for value in (betas, pose):
        digest.update((np.round(np.asarray(value, dtype=np.float64), 9) + 0.0).tobytes())  # + 0.0: no -0.0
    return digest.hexdigest()


def _cache_meta(source: BodyModel, target: BodyModel, steps: int, lr: float, method: str) -> dict:
    return {
        "format": CACHE_FORMAT,
        "source": model_fingerprint(source),
        "target": model_fingerprint(target),
        "steps": int(steps),
        "lr": float(lr),
        "method": method,
    }


def _read_cache(path: Path, shape_dim: int) -> tuple[dict, dict[str, tuple[str, np.ndarray]]]:
    """(meta, {key: (digest, betas (S,))}) of a cache file; ValueError naming the file if it is corrupt."""

    def corrupt(why: str) -> ValueError:
        return ValueError(f"{path}: refit cache is corrupt ({why}); delete the file to recompute it")

    fields = ("meta", "keys", "digests", "betas")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in fields if k in data.files}
    except (OSError, EOFError, ValueError, TypeError, zipfile.BadZipFile, AttributeError) as err:
        raise corrupt(f"not a readable pickle-free .npz: {err}") from err
    missing = sorted(set(fields) - set(arrays))
    if missing:
        raise corrupt(f"fields {missing} are missing")
    meta, keys, digests, betas = (arrays[k] for k in fields)
    try:
        meta = json.loads(str(meta.item()))
    except (ValueError, TypeError) as err:
        raise corrupt(f"field 'meta' is not a JSON string: {err}") from err
    n = len(keys) if keys.ndim == 1 else -1
    if not isinstance(meta, dict) or keys.dtype.kind != "U" or digests.dtype.kind != "U" or n < 0:
        raise corrupt("fields 'meta', 'keys', 'digests' must be a JSON object and two string lists")
    if digests.shape != (n,) or betas.shape != (n, shape_dim) or betas.dtype.kind != "f":
        raise corrupt(f"fields 'digests' {digests.shape} and 'betas' {betas.shape} do not match {n} keys")
    if not np.isfinite(betas).all() or len(set(keys.tolist())) != n:
        raise corrupt("field 'betas' holds NaN/inf or field 'keys' has duplicates")
    return meta, {k: (d, b) for k, d, b in zip(keys.tolist(), digests.tolist(), betas)}


def _write_cache(path: Path, meta: dict, entries: dict[str, tuple[str, np.ndarray]], shape_dim: int) -> None:
    keys = sorted(entries)
    betas = np.array([entries[k][1] for k in keys], dtype=np.float64).reshape(len(keys), shape_dim)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        np.savez(
            tmp,
            meta=np.array(json.dumps(meta, sort_keys=True)),
            keys=np.array(keys, dtype=str),
            digests=np.array([entries[k][0] for k in keys], dtype=str),
            betas=betas,
        )


def cached_refit(
    path: str | Path,
    source: BodyModel,
    target: BodyModel,
    keys: Sequence[str],
    betas: np.ndarray,
    pose: np.ndarray,
    *,
    steps: int = 100,
    lr: float = 0.1,
    method: Method = "auto",
    batch_size: int = 128,
    flush_every: int = 64,
) -> tuple[np.ndarray, dict]:
    """:func:`refit_betas` for N frames, each computed once and kept in the cache file ``path``.

    Args:
        path: the ``.npz`` cache; created (atomically, folder included) when missing.
        keys: (N,) distinct frame ids (e.g. ``"Date03_Sub06_chairwood_sit/t0003.000"``).
        betas: (N, S) source shapes; pose: (N, J ≥ 22, 3, 3) rotation matrices (see :func:`refit_betas`).
        batch_size: frames per :func:`refit_betas` call; flush_every: batches between cache writes (an
            interrupted run keeps what was flushed).
    Returns:
        ((N, S) float64 refit shapes in ``keys`` order, ``{"computed": n, "cached": n, "stale": bool}``).
        A frame is recomputed when its input digest changed; the whole file is (``stale``) when it was
        written for other models, steps, lr or method.
    Raises:
        ValueError: a corrupt cache file (the message names it) or bad arguments.
    """
    path = Path(path)
    keys = [str(k) for k in keys]
    betas, pose = np.asarray(betas, dtype=np.float64), np.asarray(pose, dtype=np.float64)
    if len(set(keys)) != len(keys) or betas.shape[:1] != (len(keys),) or pose.shape[:1] != (len(keys),):
        raise ValueError(
            f"cached_refit: expected N distinct keys and N rows of betas and pose, got {len(keys)} keys "
            f"({len(set(keys))} distinct), betas {betas.shape}, pose {pose.shape}"
        )
    if batch_size < 1 or flush_every < 1:
        raise ValueError(
            f"cached_refit: batch_size and flush_every must be >= 1, got {batch_size}, {flush_every}"
        )
    meta = _cache_meta(source, target, steps, lr, method)
    source, target = _float64_pair(source, target)  # converted once, not per batch
    entries: dict[str, tuple[str, np.ndarray]] = {}
    stale = False
    if path.is_file():
        old_meta, entries = _read_cache(path, target.shape_dim)
        stale = old_meta != meta
        entries = {} if stale else entries
    digests = [_input_digest(b, p[:NUM_BODY_JOINTS]) for b, p in zip(betas, pose)]
    todo = [i for i, (k, d) in enumerate(zip(keys, digests)) if k not in entries or entries[k][0] != d]
    for n, first in enumerate(range(0, len(todo), batch_size), start=1):
        rows = todo[first : first + batch_size]
        out = refit_betas(
            source,
            target,
            torch.as_tensor(betas[rows], dtype=target.dtype, device=target.device),
            torch.as_tensor(pose[rows], dtype=target.dtype, device=target.device),
            steps=steps,
            lr=lr,
            method=method,
        )
        for i, row in zip(rows, out.cpu().double().numpy()):
            entries[keys[i]] = (digests[i], row)
        if n % flush_every == 0:
            _write_cache(path, meta, entries, target.shape_dim)
    if todo or stale or not path.is_file():
        _write_cache(path, meta, entries, target.shape_dim)
    result = np.array([entries[k][1] for k in keys], dtype=np.float64).reshape(len(keys), target.shape_dim)
    return result, {"computed": len(todo), "cached": len(keys) - len(todo), "stale": stale}
