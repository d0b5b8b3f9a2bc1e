"""StackFLOW's training losses (docs/method.md §6.2), as pure functions of (prediction, target).

Every release-code term is here with the release weight as its default (:class:`LossConfig`, one YAML key
per weight, named as in [rel] ``Model.loss_weights``), plus two options:

* ``offset_loss``: ``release_l1`` = mean |x̂ − x| over the m·n·3 dense offsets (L1 does not factor, so
  the offsets are materialised, ``offset_chunk`` samples at a time); ``paper_l2`` = the paper's squared L2,
  in the exact factored form of :func:`hoi.offsets.offset_loss`, divided by m·n·3 so that it is the mean
  squared offset error and the same weight means the same thing for both;
* ``loss_gamma_expectation``: the paper's λ_exp E[‖γ_k − γ_gt‖₁] over the flow samples (off in [rel]).

:func:`stackflow_terms` evaluates the body model on the mode and the samples (one batched call), decodes
the offsets, solves the closed-form Kabsch (:mod:`hoi.object_pose`) and returns the unweighted terms;
:func:`weigh` applies the weights and the ``trans_begin_epoch`` rule. Gradients flow through the body
model, the Kabsch SVD and the reparameterised flow samples.

Frames: ``pose`` (B, 22, 3, 3) with [0] the global orientation in the camera frame; 3-D joints root-relative
in camera orientation; 2-D targets crop-normalised (``/S − 0.5``); object poses ``R_rel, t_rel`` relative
to the pelvis frame (docs/method.md §1).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Literal

import torch
from torch import Tensor

from hoi.body.base import BodyModel
from hoi.body.evaluate import evaluate_body
from hoi.latent import LatentSpace
from hoi.object_pose import object_pose
from hoi.offsets import offset_loss, stack_anchors
from train.data.camera import RELEASE_CROP_SIZE, pelvis_from_cam, project_local

__all__ = [
    "LossConfig",
    "gt_latent_targets",
    "keypoint_reprojection",
    "l1_mean",
    "l1_sum",
    "mse_sum",
    "object_keypoints_2d",
    "offset_l1",
    "offset_l2",
    "orthonormality_6d",
    "stackflow_terms",
    "weigh",
]


@dataclass(frozen=True)
class LossConfig:
    """Loss weights (defaults = [rel] ``Model.loss_weights``) and the loss options."""

    loss_beta: float = 0.005
    loss_global_orient: float = 0.01
    loss_body_pose: float = 0.05
    loss_pose_6d: float = 0.1
    loss_trans: float = 0.1  # only for epoch > trans_begin_epoch
    loss_joint_3d: float = 0.05
    loss_joint_2d: float = 0.01
    loss_gamma: float = 0.1
    loss_offset: float = 0.01
    object_reproj_loss: float = 0.01
    loss_theta_nll: float = 0.001
    loss_gamma_nll: float = 0.001
    loss_joint_2d_sample: float = 0.01
    loss_pose_6d_samples: float = 0.1
    object_sample_reproj_loss: float = 0.01
    loss_gamma_expectation: float = 0.0  # the paper's λ_exp; [rel] has no such term
    trans_begin_epoch: int = 30
    num_samples: int = 2  # K flow samples per image ([rel] train.num_samples)
    theta_noise: float = 1e-3  # std of the noise added to θ_gt in the NLL
    gamma_noise: float = 1e-2  # std of the noise added to γ_gt in the NLL
    offset_loss: Literal["release_l1", "paper_l2"] = "release_l1"
    # samples per dense-offset chunk of the L1 offset loss; 2 keeps a chunk (~1 MB at 704 × 64) in cache
    offset_chunk: int = 2
    # The 2-D losses' local camera (docs/method.md §5.3): "release" uses the fixed virtual crop of 256 px, whose depth
    # is the true depth × box_size/256 (fine for BEHAVE's ~900 px boxes); "box" uses the crop's own box
    # size, i.e. the true depth, which small renders need (a 60 px box at "release" is 4× too shallow).
    local_camera: Literal["release", "box"] = "release"

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{f.name} must be a finite number ≥ 0, got {v}")
        if self.num_samples < 0:
            raise ValueError(f"num_samples must be ≥ 0, got {self.num_samples}")
        if self.offset_chunk < 1:
            raise ValueError(f"offset_chunk must be ≥ 1, got {self.offset_chunk}")

    def check_samples(self) -> None:
        """Refuse ``num_samples: 0`` while a term on the flow samples has a weight: that term would be dropped
        without a word. Checked when a run starts (a stored config of an older run still evaluates)."""
        on = [k for k in _SAMPLE_TERMS if getattr(self, k) > 0]
        if self.num_samples == 0 and on:
            raise ValueError(
                f"losses.num_samples: 0 but {', '.join(on)} > 0: those terms need flow samples and would be "
                f"dropped; set num_samples ≥ 1, or set {', '.join(on)} to 0 as well"
            )

    def weights(self) -> dict[str, float]:
        """Term name → weight, for every term (the names :func:`stackflow_terms` returns)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name.startswith(_TERM_PREFIXES)}


_TERM_PREFIXES = ("loss_", "object_")
# The terms computed on the K = num_samples flow samples.
_SAMPLE_TERMS = ("loss_joint_2d_sample", "loss_pose_6d_samples", "object_sample_reproj_loss")

# --- elementary terms ---------------------------------------------------------------------------------


def mse_sum(pred: Tensor, target: Tensor) -> Tensor:
    """Σ (pred − target)² / B ("sum/b"): (B, ...) → scalar."""
    return (pred - target).square().sum() / pred.shape[0]


def l1_sum(pred: Tensor, target: Tensor) -> Tensor:
    """Σ |pred − target| / B: (B, ...) → scalar."""
    return (pred - target).abs().sum() / pred.shape[0]


def l1_mean(pred: Tensor, target: Tensor) -> Tensor:
    """mean |pred − target| over all elements → scalar."""
    return (pred - target).abs().mean()


def orthonormality_6d(rot6d: Tensor) -> Tensor:
    """Mean (AᵀA − I₂)² with A (3 × 2) = the two 3-vectors of each rot6d as columns: (..., 6) → scalar."""
    a = rot6d.reshape(*rot6d.shape[:-1], 2, 3)
    gram = a @ a.transpose(-1, -2)  # (..., 2, 2) = AᵀA
    eye = torch.eye(2, dtype=gram.dtype, device=gram.device)
    return (gram - eye).square().mean()


def offset_l1(y_hat: Tensor, y: Tensor, m: int, *, chunk: int = 2) -> Tensor:
    """Release offset loss: mean |d̂_ij − d_ij| over the B·m·n·3 dense offsets.

    y_hat, y: (B, m + n, 3) anchors whose offsets ``o_j − h_i`` are the decoded and the GT offsets. The
    offsets are linear in the anchors, so the residual of offset ij is ``r_o_j − r_h_i`` with ``r = ŷ − y``:
    an (m, n) broadcast of two small tensors, ``chunk`` samples at a time (peak O(chunk·m·n) memory). The
    gradient ``sign(r_o_j − r_h_i)`` summed over i (resp. −Σ_j) is reduced in the same pass, so the backward
    keeps only a (B, m + n, 3) tensor instead of the dense residual.
    """
    B, mn = y.shape[0], m * (y.shape[1] - m) * 3
    return _OffsetL1Sum.apply(y_hat - y, m, chunk) / (B * mn)


class _OffsetL1Sum(torch.autograd.Function):
    """Σ_b Σ_ij |r_o_j − r_h_i|₁ for r (B, m + n, 3); its gradient is computed in the forward pass."""

    @staticmethod
    def forward(ctx, r: Tensor, m: int, chunk: int) -> Tensor:
        h, o = r[:, :m], r[:, m:]
        total = r.new_zeros(())
        grad = torch.empty_like(r)
        for s in range(0, r.shape[0], chunk):
            d = o[s : s + chunk, None] - h[s : s + chunk, :, None]  # (c, m, n, 3)
            total += d.abs().sum()
            d.sign_()  # ∂|d|/∂d, 0 at 0 as torch's abs
            torch.sum(d, dim=1, out=grad[s : s + chunk, m:])
            torch.sum(d, dim=2, out=grad[s : s + chunk, :m])
        grad[:, :m].neg_()
        ctx.save_for_backward(grad)
        return total

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):
        (grad,) = ctx.saved_tensors
        return grad * grad_out, None, None


def offset_l2(y_hat: Tensor, y: Tensor, m: int) -> Tensor:
    """Paper offset loss in factored form, ``Σ_ij ‖d̂_ij − d_ij‖²`` / (B·m·n·3), O(m + n) per sample."""
    B, n = y.shape[0], y.shape[1] - m
    return offset_loss(y, y_hat, m).sum() / (B * m * n * 3)


def keypoint_reprojection(points_2d: Tensor, target_2d: Tensor, weights: Tensor) -> Tensor:
    """Σ w_k |p_k − p̂_k|₁ / (2 Σ w_k): each weight counts for both coordinates.

    points_2d, target_2d (B, N, 2), weights (B, N) → scalar (0 when every weight is 0).
    """
    num = (weights[..., None] * (points_2d - target_2d).abs()).sum()
    return num / (2.0 * weights.sum()).clamp_min(1e-9)


# --- body, latent and object geometry -------------------------------------------------------------------


def gt_latent_targets(
    body: BodyModel,
    latent: LatentSpace,
    pose: Tensor,
    shape: Tensor,
    R_rel: Tensor,
    t_rel: Tensor,
    labels: Tensor,
) -> tuple[Tensor, Tensor]:
    """GT latent γ_gt (B, k) and GT anchors y_gt (B, m + n, 3) (docs/method.md §6.2 ``loss_gamma``).

    h from the GT body (identity orientation, pelvis at the origin), ``o = R_rel q + t_rel`` with q the
    centred-template object anchors, ``γ = encode(h, o)``; ``D y_gt`` are the exact GT offsets.
    """
    with torch.no_grad():
        h = evaluate_body(body, pose, shape, latent.body_anchor_indices, mesh=False).anchors
        q = latent.object_anchors[labels].to(h.dtype)
        o = torch.einsum("bij,bnj->bni", R_rel.to(h.dtype), q) + t_rel.to(h.dtype)[:, None]
        return latent.encode(h, o, labels), stack_anchors(h, o)


def object_keypoints_2d(
    R_glob: Tensor,
    R_rel: Tensor,
    t_rel: Tensor,
    kpts_3d: Tensor,
    cam: Tensor,
    focal: Tensor,
    *,
    crop_size: float | Tensor = RELEASE_CROP_SIZE,
) -> Tensor:
    """Object keypoints (B, N, 3) in the centred template → crop-normalised 2-D (B, N, 2).

    The keypoints go to the pelvis frame (``R_rel q + t_rel``), are turned by the global orientation R_glob
    (B, 3, 3) into camera orientation and projected with the local camera of ``cam`` (B, 3).
    """
    p = torch.einsum("bij,bnj->bni", R_rel, kpts_3d) + t_rel[:, None]
    return project_local(torch.einsum("bij,bnj->bni", R_glob, p), cam, focal, crop_size=crop_size)


def _latent_in(latent: LatentSpace, dtype: torch.dtype) -> LatentSpace:
    """``latent`` with its float64 mean, components and object anchors cast to ``dtype`` once.

    Every decode gathers its labels' rows and casts them (B rows of k·(m + n)·3 float64 each, K·B for the
    samples); casting the O objects' rows once per step instead reads less and gives the same values (a cast
    is elementwise, so gather-then-cast = cast-then-gather).
    """
    if latent.components.dtype == dtype:
        return latent
    return dataclasses.replace(
        latent,
        mean=latent.mean.to(dtype),
        components=latent.components.to(dtype),
        object_anchors=latent.object_anchors.to(dtype),
    )


# --- the full set ----------------------------------------------------------------------------------------


def stackflow_terms(
    pred: dict[str, Tensor],
    target: dict[str, Tensor],
    *,
    body: BodyModel,
    latent: LatentSpace,
    cfg: LossConfig,
) -> dict[str, Tensor]:
    """Unweighted terms (scalars) by their [rel] names.

    pred: ``shape`` (B, S), ``cam`` (B, 3), ``theta`` (B, 132) mode, ``gamma`` (B, k) mode; optionally
    ``theta_samples`` (K, B, 132), ``gamma_samples`` (K, B, k) and the per-sample ``theta_nll``,
    ``gamma_nll`` (B,). target: the training batch (``pose``, ``shape``, ``joints_3d``, ``joints_2d``,
    ``t_hoi``, ``box_center``, ``box_size``, ``focal``, ``principal``, ``object_label``, ``object_kpts_3d``,
    ``object_kpts_2d``, ``object_kpts_weight``) plus ``gamma`` (B, k) and ``anchors`` (B, m + n, 3) from
    :func:`gt_latent_targets`. Terms whose weight is 0 are skipped, except the translation term.
    """
    w = cfg.weights()
    shape, cam, theta, gamma = pred["shape"], pred["cam"], pred["theta"], pred["gamma"]
    latent = _latent_in(latent, gamma.dtype)
    B = theta.shape[0]
    labels = target["object_label"]
    focal = target["focal"]
    crop = target["box_size"] if cfg.local_camera == "box" else RELEASE_CROP_SIZE
    samples = "theta_samples" in pred and pred["theta_samples"].shape[0] > 0
    K = pred["theta_samples"].shape[0] if samples else 0
    terms: dict[str, Tensor] = {}

    if "theta_nll" in pred:
        terms["loss_theta_nll"] = pred["theta_nll"].mean()
        terms["loss_gamma_nll"] = pred["gamma_nll"].mean()

    # One body evaluation for the mode and the K samples (β̂ shared: its shape part is computed once),
    # skinning only the anchors.
    thetas = (
        theta if not samples else torch.cat([theta[None], pred["theta_samples"]]).reshape((K + 1) * B, -1)
    )
    shape_index = torch.arange(B, device=shape.device).repeat(K + 1)
    ev = evaluate_body(body, thetas, shape, latent.body_anchor_indices, mesh=False, shape_index=shape_index)
    R = ev.rotmats.reshape(K + 1, B, 22, 3, 3)
    joints = ev.joints.reshape(K + 1, B, 22, 3)
    h = ev.anchors.reshape(K + 1, B, -1, 3)

    terms["loss_beta"] = mse_sum(shape, target["shape"])
    terms["loss_global_orient"] = mse_sum(R[0, :, 0], target["pose"][:, 0])
    terms["loss_body_pose"] = mse_sum(R[0, :, 1:], target["pose"][:, 1:])
    terms["loss_pose_6d"] = orthonormality_6d(theta.reshape(B, 22, 6))
    t_hoi = pelvis_from_cam(cam, target["box_center"], target["box_size"], focal, target["principal"])
    terms["loss_trans"] = l1_mean(t_hoi, target["t_hoi"])
    terms["loss_joint_3d"] = l1_sum(joints[0], target["joints_3d"])
    terms["loss_joint_2d"] = l1_sum(project_local(joints[0], cam, focal, crop_size=crop), target["joints_2d"])
    terms["loss_gamma"] = l1_mean(gamma, target["gamma"])

    # the mode's decoded anchors, shared by the offset loss and its object pose
    y_hat = latent.decode(gamma, labels) if w["loss_offset"] > 0 or w["object_reproj_loss"] > 0 else None
    if w["loss_offset"] > 0:
        if cfg.offset_loss == "release_l1":
            terms["loss_offset"] = offset_l1(y_hat, target["anchors"], latent.m, chunk=cfg.offset_chunk)
        else:
            terms["loss_offset"] = offset_l2(y_hat, target["anchors"], latent.m)

    kp3, kp2, kpw = target["object_kpts_3d"], target["object_kpts_2d"], target["object_kpts_weight"]
    if w["object_reproj_loss"] > 0:
        R_rel, t_rel = object_pose(latent, gamma, labels, h[0], y_hat=y_hat)
        terms["object_reproj_loss"] = keypoint_reprojection(
            object_keypoints_2d(R[0, :, 0], R_rel, t_rel, kp3, cam, focal, crop_size=crop), kp2, kpw
        )

    if samples:
        terms |= _sample_terms(pred, target, R[1:], joints[1:], h[1:], latent=latent, cfg=cfg, crop=crop)
    return terms


def _sample_terms(
    pred: dict[str, Tensor],
    target: dict[str, Tensor],
    R: Tensor,
    joints: Tensor,
    h: Tensor,
    *,
    latent: LatentSpace,
    cfg: LossConfig,
    crop: float | Tensor,
) -> dict[str, Tensor]:
    """The terms on the K flow samples (θ_k, γ_k), sharing the mode's β̂ and camera.

    R (K, B, 22, 3, 3), joints (K, B, 22, 3) root-relative in camera orientation and h (K, B, m, 3)
    pelvis-frame body anchors of the sampled bodies; ``crop`` the local camera's S (a number or (B,)).
    """
    w = cfg.weights()
    K, B = joints.shape[:2]
    rep = lambda x: x.repeat(K, *([1] * (x.dim() - 1)))  # noqa: E731  (K·B, ...) sample-major
    cam_k, focal_k = rep(pred["cam"]), rep(target["focal"])
    crop_k = rep(crop) if isinstance(crop, Tensor) else crop
    terms = {
        "loss_joint_2d_sample": l1_mean(
            project_local(joints.reshape(K * B, 22, 3), cam_k, focal_k, crop_size=crop_k),
            rep(target["joints_2d"]),
        ),
        "loss_pose_6d_samples": orthonormality_6d(pred["theta_samples"].reshape(K, B, 22, 6)),
    }
    gamma_k = pred["gamma_samples"].reshape(K * B, -1)
    if w["object_sample_reproj_loss"] > 0:
        labels = rep(target["object_label"])
        R_rel, t_rel = object_pose(latent, gamma_k, labels, h.reshape(K * B, -1, 3))
        pts = object_keypoints_2d(
            R[:, :, 0].reshape(K * B, 3, 3),
            R_rel,
            t_rel,
            rep(target["object_kpts_3d"]),
            cam_k,
            focal_k,
            crop_size=crop_k,
        )
        terms["object_sample_reproj_loss"] = keypoint_reprojection(
            pts, rep(target["object_kpts_2d"]), rep(target["object_kpts_weight"])
        )
    if w["loss_gamma_expectation"] > 0:
        terms["loss_gamma_expectation"] = l1_mean(gamma_k, rep(target["gamma"]))
    return terms


def weigh(terms: dict[str, Tensor], cfg: LossConfig, *, epoch: int) -> dict[str, Tensor]:
    """Weighted terms by name, ``total`` (their sum) and the unweighted values under ``raw/<name>``.

    ``loss_trans`` counts only for ``epoch > trans_begin_epoch`` (its weighted value is 0 before, not
    part of the graph). A trainer checks the non-``raw/`` keys for finiteness and names the bad one.
    """
    weights = cfg.weights()
    out: dict[str, Tensor] = {}
    total = None
    for name, value in terms.items():
        wt = weights[name]
        if name == "loss_trans" and epoch <= cfg.trans_begin_epoch:
            wt = 0.0
        if wt == 0.0:
            out[name] = torch.zeros_like(value.detach())  # not 0·value: that is NaN for an infinite value
        else:
            out[name] = wt * value
            total = out[name] if total is None else total + out[name]
        out[f"raw/{name}"] = value.detach()
    out["total"] = total if total is not None else torch.zeros_like(next(iter(terms.values())))
    return out
