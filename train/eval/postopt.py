"""Post-optimisation of a StackFLOW prediction against image observations (docs/method.md §7), batched over images.

Two recipes, chosen by :attr:`PostOptConfig.recipe`:

* ``paper`` (docs/method.md §7.2, [exp] ``joint_optimize_hoi.py``): variables z_θ (132), z_γ (k), the camera pelvis
  ``t_hoi``, ``R_rel`` (6D) and ``t_rel``; θ = f_θ(z_θ | c) and γ = f_γ(z_γ | c + Wθ + E). Terms:
  ``offset`` L_HO-offset between the actual anchors of the current body + object and the decoded anchors of
  γ, in the factored form (:func:`hoi.offsets.offset_loss`; no 3·m·n tensor), reported as the RMS offset
  error in metres so its scale is that of [exp]'s L1 mean (``offset_form: dense_l1`` = [exp]'s own mean
  L1 over the materialised 3·m·n offsets, for comparison and benchmarks); ``keypoints`` confidence-weighted L1 in pixels
  of the BODY_25 keypoints projected with the full K; ``coor`` the 2D–3D correspondence L1 in pixels with
  the adaptive weight (:func:`coor_weights`); ``theta_post`` mean z_θ², ``gamma_post`` mean z_γ². Weights
  are divided by ``1 + decay·it`` in stage ``it`` (decay 1 = [exp]).
* ``release`` (docs/method.md §7.1, [rel] ``optimization.py``): explicit 6D body pose and global orientation,
  ``t_hoi``, ``R_rel`` (6D), ``t_rel``; the posterior terms take z through the *inverse* flows
  (z_θ = f_θ⁻¹(θ | c), z_γ = f_γ⁻¹(PCA-encode(current offsets) | …)); raw w2d; decay 10; Adam 4e-2, 2×150.

Option ``silhouette``: the differentiable Mitsuba silhouette (:mod:`render.silhouette`) of the current
human and object meshes against the person and (visible) object masks, mean squared error over the two
channels, in the last ``silhouette_steps`` steps. The masks and the camera are cropped to the masks' HOI
box (K adjusted), so a ``silhouette_resolution``² render covers the region of interest. The body is drawn
as a decimated proxy of its mesh (``silhouette_body_reduction``: at 128² the outline is the same, and the
per-step cost falls with the triangles). Its gradient reaches the body (through the vertices) and the object
pose.

Option ``multi_object`` (docs/method.md §11): the batch is one image with one element per object; one shared human
(element 0's variables broadcast to every element) and one (R_rel, t_rel) per element.

The network is in eval mode, its features are computed once (or taken from ``init["features"]``) and
detached, and its parameters are frozen for the duration (restored afterwards). Per-run constants are
built once: the latent mean and components of the batch's objects, the frozen flows with each coupling's
context term (:class:`train.model.frozen_flow.FrozenFlow`), the body's rest state, and the vertex subset (body
anchors + the BODY_25 regressor's vertices) that every step but the silhouette ones skins, in the pelvis
frame, instead of the full mesh. Early stop: a stage ends when the total loss changed by less than
``early_stop_rtol`` (relative) over ``early_stop_patience`` steps; the silhouette window is always run.
The test is on the batch's total, so once a stage stops early a sample's result depends on its batch
mates (each sample's terms and gradients are otherwise its own).
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Annotated, Literal

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from hoi.body.base import BodyOutput
from hoi.body.body25 import body25, body25_vertex_ids, sparse_keypoint_weights
from hoi.body.evaluate import evaluate_body
from hoi.body.proxy import body_proxy
from hoi.config import NonNegativeFloat, NonNegativeInt, PositiveFloat, PositiveInt, Range, check_config
from hoi.datasets.masks import mask_bbox
from hoi.object_pose import object_in_camera
from hoi.offsets import materialise_offsets, offset_loss, stack_anchors
from hoi.rotations import matrix_to_rot6d, rot6d_to_matrix
from render.silhouette import IntegratorName, SilhouetteConfig, SilhouetteRenderer
from train.eval.observations import Observations
from train.model.frozen_flow import FrozenFlow

__all__ = [
    "TERMS",
    "PostOptConfig",
    "PostOptResult",
    "coor_weights",
    "crop_camera",
    "flow_grad_dtype",
    "lambda_coor_exp",
    "postoptimise",
]

Recipe = Literal["paper", "release"]
CoorWeighting = Literal["normalised", "exp_clamped", "exp", "raw"]
VARIABLES = ("z_theta", "z_gamma", "pose6d", "t_hoi", "R_rel", "t_rel", "shape")


@dataclass(frozen=True)
class PostOptConfig:
    """Every weight, learning rate, step count and stage of the post-optimisation (``configs/eval/*.yaml``).

    The defaults are the ``paper`` recipe; ``configs/eval/release.yaml`` holds the release values.
    """

    recipe: Recipe = "paper"
    lr: PositiveFloat = 0.01  # [exp] Adam lr; [rel] 4e-2
    stages: PositiveInt = 2
    steps: PositiveInt = 300  # per stage; [rel] 150
    decay: NonNegativeFloat = 1.0  # stage weight = w / (1 + decay · it): [exp] 1, [rel] 10
    w_offset: NonNegativeFloat = (
        1.0  # λ_HO-offset (paper recipe only: the release has no explicit offset term)
    )
    offset_form: Literal["factored", "dense_l1"] = "factored"  # dense_l1: [exp]'s materialised 3·m·n L1
    w_keypoints: NonNegativeFloat = 0.1  # λ_J
    w_coor: NonNegativeFloat = 1.0  # [exp] 1 (× λ_coor); [rel] 10 on raw w2d
    w_theta_post: NonNegativeFloat = 0.1  # [paper] λ^θ_post ([exp] had 1)
    w_gamma_post: NonNegativeFloat = 1.0  # [paper] λ^γ_post ([exp] had 0.1)
    coor_weighting: CoorWeighting = "normalised"
    lambda_k1: float = 15.0  # λ_coor = exp((Σw − k1) / k2), docs/method.md §7.2
    lambda_k2: PositiveFloat = 10.0
    lambda_max: PositiveFloat = 10.0  # exp_clamped: λ_coor ≤ this
    fixed: tuple[str, ...] = ()  # variables kept at their initial value (ablations, tests)
    early_stop_rtol: NonNegativeFloat = 1e-4
    early_stop_patience: PositiveInt = 20
    silhouette: bool = False
    w_silhouette: NonNegativeFloat = 10.0
    silhouette_resolution: PositiveInt = 128
    silhouette_spp: PositiveInt = 4  # primal samples per pixel
    silhouette_spp_grad: PositiveInt = (
        1  # the gradient pass's (edge sampling: cosine ≥ 0.999 vs 64 spp, tested)
    )
    # emission_projective: our one-ray integrator, the same image and gradient as Mitsuba's own (tested)
    silhouette_integrator: IntegratorName = "emission_projective"
    silhouette_steps: NonNegativeInt = 30  # the last N steps of the last stage (all of it if shorter)
    silhouette_padding: PositiveFloat = 1.1  # crop side = padding · max side of the masks' HOI box
    # The body the silhouette renders: decimated by this fraction of its faces (hoi.body.proxy; 0 = the
    # full mesh). At 128² the outlines agree to well under a pixel, and each step's acceleration-structure
    # build, linear in the triangles, is the bulk of the term's cost. 0.85: anny's 27,420 faces → 4,112.
    silhouette_body_reduction: Annotated[float, Range(0.0, 1.0, open_hi=True)] = 0.85
    multi_object: bool = False
    # β a variable too (the release's sequence version, docs/method.md §7.3; release recipe only): the body's
    # shape part is then recomputed every step instead of once.
    free_shape: bool = False
    # dtype of the flows' backward weight products (Wᵀ g of the 1024² residual layers); every forward value and
    # the loss stay float32. bfloat16 (float32 accumulation) is 3.5x faster per product on CPUs with native
    # bf16 matmul (AMX / AVX512-BF16) and moves a 150-step result by < 1 mm (tests/test_postopt.py); auto =
    # bfloat16 on such a CPU, float32 elsewhere (emulated bf16 is slower) and on CUDA.
    flow_grad_dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    # The official code's computation, for benchmarks and checks: the body model's own forward from β and
    # the whole mesh skinned every step (as the official code calls SMPL-H with its betas), the dense
    # BODY_25 regressor, the flows through their own from_noise, and with offset_form dense_l1 the offsets
    # decoded as the official code does, x̂ = Cᵀγ + μ through the 3·m·n × k PCA matrix (about 17 MB per
    # sample, for B = 1 benchmarks). Same results up to float rounding (tested).
    reference: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        # The ranges are the fields' types (checked as a config is read); the variable names need the list.
        bad = set(self.fixed) - set(VARIABLES)
        if bad:
            raise ValueError(f"postopt.fixed: unknown variables {sorted(bad)}; expected some of {VARIABLES}")
        if self.free_shape and (self.recipe != "release" or self.multi_object):
            raise ValueError(
                "postopt.free_shape: the shape is a variable in the release recipe only, one human per sample"
            )


@dataclass
class PostOptResult:
    """Optimised parameters (the keys of :meth:`train.model.stackflow.StackFlow.predict`), per-step term means,
    steps run and timings (seconds for the whole batch)."""

    params: dict[str, Tensor]
    history: list[dict[str, float]] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0
    seconds_silhouette: float = 0.0  # time the silhouette term added, forward + backward
    terms: tuple[str, ...] = ()  # the terms that ran with a weight > 0, in TERMS order


# --- the flows' gradient dtype ---------------------------------------------------------------------------


def native_bf16_matmul() -> bool:
    """Whether this CPU multiplies bfloat16 matrices natively (AMX-BF16 or AVX512-BF16, Linux cpuinfo)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            flags = next((line for line in f if line.startswith("flags")), "").split()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def flow_grad_dtype(cfg: PostOptConfig, device: torch.device) -> torch.dtype:
    """The dtype of the flows' backward products for ``cfg.flow_grad_dtype`` on ``device``."""
    if cfg.flow_grad_dtype == "bfloat16":
        return torch.bfloat16
    if cfg.flow_grad_dtype == "auto" and device.type == "cpu" and native_bf16_matmul():
        return torch.bfloat16
    return torch.float32


# --- the adaptive 2D–3D weight ------------------------------------------------------------------------


def lambda_coor_exp(w2d: Tensor, k1: float = 15.0, k2: float = 10.0) -> Tensor:
    """[exp]'s λ_coor = exp((Σ w2d − k1) / k2) per sample: w2d (B, N, 2) → (B,)."""
    return torch.exp((w2d.sum(dim=(1, 2)) - k1) / k2)


def coor_weights(w2d: Tensor, cfg: PostOptConfig) -> Tensor:
    """Effective per-axis weights (B, N, 2) of the 2D–3D term.

    * ``exp``: ``λ_coor · w2d`` as in [exp]. On the released EPro-PnP outputs Σw2d ≈ 60–135, so λ_coor is
      10²–10⁵ (docs/method.md §7.2): the term then swamps every other one and Adam's first steps throw the object.
    * ``exp_clamped``: the same with λ_coor ≤ ``lambda_max``.
    * ``normalised`` (default): ``w2d / mean(w2d)`` per sample, so the term is the w2d-weighted mean pixel
      error, whatever EPro-PnP's global scale. This keeps what the weights say (which cells to trust,
      relative to each other) and drops the one thing that explodes (their absolute scale), so the term's
      weight means the same on real and simulated correspondences. The effective mean weight is 1.
    * ``raw``: w2d as given ([rel]).
    """
    if cfg.coor_weighting == "raw":
        return w2d
    if cfg.coor_weighting == "normalised":
        return w2d / w2d.mean(dim=(1, 2), keepdim=True).clamp_min(1e-12)
    lam = lambda_coor_exp(w2d, cfg.lambda_k1, cfg.lambda_k2)
    if cfg.coor_weighting == "exp_clamped":
        lam = lam.clamp(max=cfg.lambda_max)
    return lam[:, None, None] * w2d


# --- geometry ---------------------------------------------------------------------------------------------


MIN_DEPTH = 1e-2  # metres: the projection's depth clamp, so a point behind the camera stays finite


def _dehomogenise(uvw: Tensor) -> Tensor:
    """(…, 3) K-projected points → (…, 2) pixels; depth clamped at ``MIN_DEPTH``."""
    return uvw[..., :2] / uvw[..., 2:3].clamp_min(MIN_DEPTH)


@dataclass(frozen=True)
class _Points:
    """A batch's weighted 2D–3D correspondences in the layouts the fused term reads (:func:`_nonzero_first`):
    x3d (B, n, 3) and, point index last, x3d_t (B, 3, n), x2d_t (B, 2, n), w_t (B, 2, n); ``count`` is
    the grid's N, which the term's mean divides by."""

    x3d: Tensor
    x3d_t: Tensor
    x2d_t: Tensor
    w_t: Tensor
    count: int


class _WeightedReprojectionL1(torch.autograd.Function):
    """The 2D–3D term per sample, ``Σ w ⊙ |π(KR x + Kt) − x2d| / (2 N)`` over points and both axes, as one
    forward and one backward pass.

    Autograd's chain (the projection, the depth division, the residual, its weighted absolute value and the
    mean) keeps five (B, N, ·) intermediates and runs a backward kernel for each; this keeps the pixels, the
    inverse depths and the weighted signs, and gives the 12 projection parameters their gradient with one
    (B, 3, n) × (B, n, 3) product. The points run along the last axis, so ``KR x + Kt`` is one
    (B, 3, 3) × (B, 3, n) product (a (B, n, 3) × (3, 3) one is five times slower on a CPU, and three
    broadcast multiply-adds over (B, 3, n) rows 2.5 to 20 times slower, measured), and every elementwise
    pass is contiguous. Equal to the autograd form up to float rounding (tests/test_postopt.py).
    """

    @staticmethod
    def forward(ctx, KR: Tensor, Kt: Tensor, pts: _Points) -> Tensor:
        uvw = torch.baddbmm(Kt[:, :, None], KR, pts.x3d_t)  # (B, 3, n)
        depth = uvw[:, 2:3]
        inv = depth.clamp_min(MIN_DEPTH).reciprocal_()
        uv = uvw[:, :2] * inv
        r = uv - pts.x2d_t
        signed = pts.w_t * torch.sign(r)
        ctx.save_for_backward(uv, inv, depth > MIN_DEPTH, signed)  # the mask as clamp_min's gradient
        ctx.pts = pts
        return (signed * r).sum(dim=(1, 2)) / (2 * pts.count)  # w · sign(r) · r = w |r|, exactly

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):
        uv, inv, live, signed = ctx.saved_tensors
        pts = ctx.pts
        s = signed * (grad / (2 * pts.count))[:, None, None]  # ∂/∂uv (B, 2, n)
        g_z = (s * uv).sum(dim=1, keepdim=True).mul_(inv).neg_().masked_fill_(~live, 0.0)
        g = torch.cat([s * inv, g_z], dim=1)  # ∂/∂uvw (B, 3, n)
        return torch.bmm(g, pts.x3d), g.sum(dim=2), None


def _nonzero_first(x3d: Tensor, x2d: Tensor, w: Tensor) -> _Points:
    """The correspondences with a weight, first and in order, cut to the largest such count in the batch
    (the rest are zero-weight padding): EPro-PnP's 64 × 64 grid mostly lies off the object, where w2d = 0."""
    keep = (w != 0).any(dim=-1)  # (B, N)
    count, n = x3d.shape[1], int(keep.sum(dim=1).max())
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :n]
    take = lambda t: torch.gather(t, 1, order[..., None].expand(-1, -1, t.shape[-1]))  # noqa: E731
    x3d, x2d, w = take(x3d), take(x2d), take(w)
    last = lambda t: t.transpose(1, 2).contiguous()  # noqa: E731
    return _Points(x3d, last(x3d), last(x2d), last(w), count)


def _project(points: Tensor, K: Tensor) -> Tensor:
    """(B, N, 3) camera → (B, N, 2) pixels (:func:`_dehomogenise`)."""
    return _dehomogenise(points @ K.transpose(-1, -2))


def crop_camera(box, K: np.ndarray, resolution: int, padding: float) -> tuple[np.ndarray, np.ndarray]:
    """Square crop around an xyxy box: (K' (3, 3) of the crop, A (2, 3) affine image px → crop px).

    Side ``s = padding · max(w, h)`` with ``w = x2 − x1 + 1`` (the box is inclusive, its pixels span
    ``[x1 − 0.5, x2 + 0.5]``); the crop covers ``[x0, x0 + s]``, centred on the box, in OpenCV pixel
    coordinates (pixel centres at integers, in the image and in the crop), so crop pixel j has its centre
    at ``x0 + (j + 0.5) s / R``.
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    s = padding * max(x2 - x1 + 1, y2 - y1 + 1)
    x0, y0 = (x1 + x2) / 2 - s / 2, (y1 + y2) / 2 - s / 2
    a = resolution / s
    A = np.array([[a, 0.0, -x0 * a - 0.5], [0.0, a, -y0 * a - 0.5]])
    Kc = np.asarray(K, dtype=np.float64).copy()
    Kc[0] = a * Kc[0]
    Kc[1] = a * Kc[1]
    Kc[0, 2] += A[0, 2]
    Kc[1, 2] += A[1, 2]
    return Kc, A


def _mask_targets(obs: Observations, cfg: PostOptConfig) -> tuple[Tensor, Tensor]:
    """(B, 3, 3) crop intrinsics and (B, 2, R, R) cropped (person, object) masks for the silhouette term."""

    if obs.person_mask is None or obs.object_mask is None:
        raise ValueError("postopt.silhouette needs person_mask and object_mask observations; one is missing")
    R = cfg.silhouette_resolution
    Ks, targets = [], []
    for b in range(len(obs)):
        person = obs.person_mask[b].cpu().numpy()
        obj = obs.object_mask[b].cpu().numpy()
        union = (person > 0.5) | (obj > 0.5)
        if not union.any():
            raise ValueError(f"postopt.silhouette: sample {b} has empty person and object masks")
        box = mask_bbox(union)
        Kc, _ = crop_camera(box, obs.K[b].cpu().numpy(), R, cfg.silhouette_padding)
        # Warp bilinearly at f·R (f ≥ crop side / R), then area-average down: the target is the covered
        # fraction of each crop pixel, as the box-filtered render is.
        f = max(1, int(np.ceil(cfg.silhouette_padding * (max(box[2] - box[0], box[3] - box[1]) + 1) / R)))
        _, Af = crop_camera(box, obs.K[b].cpu().numpy(), R * f, cfg.silhouette_padding)
        warp = [
            cv2.resize(
                cv2.warpAffine(m.astype(np.float32), Af, (R * f, R * f)), (R, R), interpolation=cv2.INTER_AREA
            )
            for m in (person, obj)
        ]
        Ks.append(Kc)
        targets.append(np.stack(warp))
    dev = obs.K.device
    return torch.as_tensor(np.stack(Ks), dtype=torch.float32, device=dev), torch.as_tensor(
        np.stack(targets), dtype=torch.float32, device=dev
    )


# --- the optimisation -------------------------------------------------------------------------------------


class Problem:
    """The variables of one recipe and the forward pass from them to the geometry the terms need."""

    def __init__(self, model, batch: dict, init: dict, obs: Observations, cfg: PostOptConfig) -> None:
        self.model, self.cfg, self.obs = model, cfg, obs
        net = model.net
        self.labels = batch["object_label"]
        if "features" in init:  # the network's c from the prediction that gave the start: no second pass
            self.c = init["features"].detach().float()
        else:
            with torch.no_grad():
                self.c = net.features(batch["image"]).float().detach()
        self.shape = init["shape"].detach().float()
        self.B = self.shape.shape[0]
        theta0 = (
            init["theta"].detach().float()
            if "theta" in init
            else matrix_to_rot6d(init["pose"]).reshape(self.B, 132)
        )
        self.n_body = 1 if cfg.multi_object else self.B
        if cfg.multi_object:  # docs/method.md §11: element 0's betas and pose are every element's (one human)
            self.shape = self.shape[:1].repeat(self.B, 1)
            theta0 = theta0[:1].repeat(self.B, 1)
        self.q = model.latent_object_anchors[self.labels].float()
        # Constant during the run (the shape is fixed, the network frozen): gathered once per batch.
        self.m = model.latent.m
        anchors = model.latent_body_anchor_indices
        # The BODY_25 vertex keypoints from the fewest vertices that hold 99 % of each regressor row (anny's
        # rows spread over 5,927 vertices; these 301 move the keypoints by < 1 mm, hoi.body.body25).
        dense = model.body.keypoint_weights
        self.kp_weights = dense if cfg.reference else sparse_keypoint_weights(dense)
        self.kp_ids = body25_vertex_ids(model.body, keypoint_weights=self.kp_weights)
        # Non-silhouette steps skin only the anchors and the vertices BODY_25 reads, not the whole mesh;
        # silhouette steps add the ones the silhouette draws (set_silhouette_vertices).
        self.vertex_ids = torch.cat([anchors.to(self.kp_ids), self.kp_ids])
        self.vertex_ids_silhouette: Tensor | None = None
        # β is fixed for the run: the body's shape part (blend shapes, rest skeleton) is computed once
        # (except with reference, which recomputes it every step as the official code does).
        self.rest = None if cfg.free_shape else model.body.rest_state(self.shape)
        self.latent_mean, self.latent_comps = model.latent._gather(self.labels, torch.float32)
        if cfg.reference and cfg.offset_form == "dense_l1" and cfg.recipe == "paper" and cfg.w_offset > 0:
            # The official decoder: μ (B, 3mn) and C (B, k, 3mn) as dense arrays (docs/method.md §3).
            B, k = self.latent_comps.shape[:2]
            self.dense_mean = materialise_offsets(self.latent_mean, self.m).reshape(B, -1)
            self.dense_comps = materialise_offsets(self.latent_comps, self.m).reshape(B, k, -1)
        self.coor_w = coor_weights(obs.w2d, cfg) if obs.x2d is not None and cfg.w_coor > 0 else None
        if self.coor_w is not None and not cfg.reference:
            self.coor_points = _nonzero_first(obs.x3d, obs.x2d, self.coor_w)
        self.shape_ctx = self.shape if net.shape_embedding is not None else None
        v: dict[str, Tensor] = {}
        with torch.no_grad():
            if cfg.recipe == "paper":
                z_theta, _ = net.pose_flow.to_noise(theta0[: self.n_body], self.c[: self.n_body])
                v["z_theta"] = z_theta
                if "gamma" in init:
                    gamma0 = init["gamma"].detach().float()
                else:  # the offsets of the initial body and object
                    h = evaluate_body(model.body, theta0, self.rest, model.latent_body_anchor_indices).anchors
                    o = (
                        torch.einsum("bij,bnj->bni", init["R_rel"].float(), self.q)
                        + init["t_rel"].float()[:, None]
                    )
                    gamma0 = model.latent.encode(h.double(), o.double(), self.labels).float()
                ctx = net.offset_context(
                    self.c, self._expand(theta0[: self.n_body]), self.labels, self.shape_ctx
                )
                v["z_gamma"], _ = net.offset_flow.to_noise(gamma0, ctx)
                fast = not cfg.reference
                gd = flow_grad_dtype(cfg, self.c.device)
                gd = None if gd == torch.float32 else gd  # float32: the flows' own dtype
                self.pose_flow = FrozenFlow(net.pose_flow, self.c[: self.n_body], fast=fast, grad_dtype=gd)
                self.offset_flow = FrozenFlow(
                    net.offset_flow, self._offset_context_constant(), net.pose_embedding.weight, fast=fast,
                    grad_dtype=gd,
                )  # fmt: skip
                self.pose_flow.check(v["z_theta"], self.c[: self.n_body])
                self.offset_flow.check(v["z_gamma"], ctx, self._expand(theta0[: self.n_body]))
            else:
                v["pose6d"] = theta0[: self.n_body].clone()
            if cfg.free_shape:
                v["shape"] = self.shape.clone()
            v["t_hoi"] = init["t_hoi"].detach().float()[: self.n_body].clone()
            v["R_rel"] = matrix_to_rot6d(init["R_rel"].detach().float()).clone()
            v["t_rel"] = init["t_rel"].detach().float().clone()
        self.vars = {k: t.requires_grad_(k not in cfg.fixed) for k, t in v.items()}

    def _shape_state(self) -> Tensor:
        """What evaluate_body takes for the shape: the variable β, or the rest state computed once."""
        return self.vars["shape"] if self.cfg.free_shape else self.rest

    def _offset_context_constant(self) -> Tensor:
        """(B, C) the θ-independent part of the offset flow's context, ``c + b_θ + E[obj] (+ W_β β)``."""
        net = self.model.net
        zero = self.c.new_zeros(self.B, net.pose_embedding.weight.shape[1])
        return net.offset_context(self.c, zero, self.labels, self.shape_ctx)

    def _expand(self, t: Tensor) -> Tensor:
        return t.expand(self.B, *t.shape[1:]) if t.shape[0] != self.B else t

    def parameters(self) -> list[Tensor]:
        return [t for t in self.vars.values() if t.requires_grad]

    def set_silhouette_vertices(self, ids: Tensor) -> None:
        """(S,) full-mesh vertex ids that ``geometry(full=False, silhouette=True)`` also skins."""
        self.vertex_ids_silhouette = torch.cat([self.vertex_ids, ids.to(self.vertex_ids)])

    def geometry(self, full: bool = True, silhouette: bool = False) -> dict[str, Tensor]:
        """The current body, object and offsets (camera frame, metres).

        ``full=False`` skins only the anchors and the BODY_25 vertices (``kp_vertices``; no ``vertices``):
        everything but the silhouette and the final output reads nothing else. With ``silhouette`` it also
        skins the vertices of :meth:`set_silhouette_vertices`, as ``silhouette_vertices`` (B, S, 3), or
        the whole mesh (``vertices``) when none were set.
        """
        model, v = self.model, self.vars
        if self.cfg.recipe == "paper":
            theta = self._expand(self.pose_flow.from_noise(v["z_theta"]))
            gamma = self.offset_flow.from_noise(v["z_gamma"], theta)
        else:
            theta, gamma = self._expand(v["pose6d"]), None
        t_hoi = self._expand(v["t_hoi"])
        full = full or (silhouette and self.vertex_ids_silhouette is None)
        if full or self.cfg.reference:
            # reference: from β every step, as the official code calls its body model
            shape = self.shape if self.cfg.reference and not self.cfg.free_shape else self._shape_state()
            ev = evaluate_body(model.body, theta, shape, model.latent_body_anchor_indices)
            body_anchors, vertices, kp_vertices = ev.anchors, ev.vertices + t_hoi[:, None], None
            silhouette_vertices = None
        else:
            ids = self.vertex_ids_silhouette if silhouette else self.vertex_ids
            ev = evaluate_body(model.body, theta, self._shape_state(), ids, mesh=False, pelvis_frame=True)
            body_anchors, vertices = ev.anchors[:, : self.m], None
            # evaluate_body gives R0ᵀ (v − J0) (row form v @ R0); back to camera axes for the keypoints.
            skinned = ev.anchors[:, self.m :] @ ev.rotmats[:, 0].transpose(1, 2) + t_hoi[:, None]
            n_kp = len(self.kp_ids)
            kp_vertices = skinned[:, :n_kp]
            silhouette_vertices = skinned[:, n_kp:] if silhouette else None
        R_rel = rot6d_to_matrix(v["R_rel"])
        t_rel = v["t_rel"]
        o = torch.einsum("bij,bnj->bni", R_rel, self.q) + t_rel[:, None]
        R_obj, t_obj = object_in_camera(ev.rotmats[:, 0], t_hoi, R_rel, t_rel)
        g = {
            "theta": theta,
            "gamma": gamma,
            "pose": ev.rotmats,
            "anchors": stack_anchors(body_anchors, o),
            "vertices": vertices,
            "kp_vertices": kp_vertices,
            "silhouette_vertices": silhouette_vertices,
            "joints": ev.joints + t_hoi[:, None],
            "t_hoi": t_hoi,
            "R_rel": R_rel,
            "t_rel": t_rel,
            "R_obj": R_obj,
            "t_obj": t_obj,
        }
        return g

    def terms(self, g: dict[str, Tensor]) -> dict[str, Tensor]:
        """Unweighted per-sample terms (B,) of the recipe."""
        model, net, obs, cfg = self.model, self.model.net, self.obs, self.cfg
        zero = g["t_hoi"].new_zeros(self.B)
        out: dict[str, Tensor] = {}
        if obs.keypoints is not None and cfg.w_keypoints > 0:
            if g["kp_vertices"] is not None:
                out_kp = BodyOutput(vertices=g["kp_vertices"], joints=g["joints"])
                kp = body25(model.body, out_kp, vertex_ids=self.kp_ids, keypoint_weights=self.kp_weights)
            else:
                out_kp = BodyOutput(vertices=g["vertices"], joints=g["joints"])
                kp = body25(model.body, out_kp, keypoint_weights=self.kp_weights)
            conf = obs.keypoints[..., 2:]
            out["keypoints"] = (conf * (_project(kp, obs.K) - obs.keypoints[..., :2]).abs()).mean(dim=(1, 2))
        if obs.x2d is not None and cfg.w_coor > 0:
            # K (R x + t) as (K R) x + K t: one product over the N points instead of two, and no N × 3 sum.
            KR, Kt = obs.K @ g["R_obj"], (obs.K @ g["t_obj"][..., None])[..., 0]
            if cfg.reference:  # the autograd form, over the whole grid
                uv = _dehomogenise(torch.baddbmm(Kt[:, None], obs.x3d, KR.transpose(1, 2)))
                out["coor"] = (self.coor_w * (uv - obs.x2d).abs()).mean(dim=(1, 2))
            else:
                out["coor"] = _WeightedReprojectionL1.apply(KR, Kt, self.coor_points)
        m = model.latent.m
        if cfg.recipe == "paper":
            if cfg.w_offset > 0 and cfg.offset_form == "dense_l1" and cfg.reference:
                # [exp]: the actual offsets against Cᵀγ + μ, both dense (B, 3mn), mean |Δ| (benchmarks).
                x_hat = torch.baddbmm(self.dense_mean[:, None], g["gamma"][:, None], self.dense_comps)[:, 0]
                d = materialise_offsets(g["anchors"], m).reshape(self.B, -1) - x_hat.to(g["anchors"].dtype)
                out["offset"] = d.abs().mean(dim=1)
            elif cfg.w_offset > 0:
                y_hat = self.latent_mean + torch.einsum("bk,bkac->bac", g["gamma"], self.latent_comps)
                y_hat = y_hat.to(g["anchors"].dtype)
                if cfg.offset_form == "dense_l1":  # all m·n offsets, decoded in anchor space, mean |Δ|
                    d = materialise_offsets(g["anchors"], m) - materialise_offsets(y_hat, m)
                    out["offset"] = d.abs().mean(dim=(1, 2, 3))
                else:
                    sq = offset_loss(g["anchors"], y_hat, m)
                    out["offset"] = torch.sqrt(sq.clamp_min(0) / (m * model.latent.n) + 1e-12)
            out["theta_post"] = self._expand(self.vars["z_theta"]).square().mean(dim=1)
            out["gamma_post"] = self.vars["z_gamma"].square().mean(dim=1)
        else:
            if cfg.w_theta_post > 0:
                z, _ = net.pose_flow.to_noise(g["theta"], self.c)
                out["theta_post"] = z.square().mean(dim=1)
            if cfg.w_gamma_post > 0:
                h, o = g["anchors"][:, :m], g["anchors"][:, m:]
                gamma = model.latent.encode(h, o, self.labels).float()
                ctx = net.offset_context(self.c, g["theta"], self.labels, self.shape_ctx)
                z, _ = net.offset_flow.to_noise(gamma, ctx)
                out["gamma_post"] = z.square().mean(dim=1)
        return {k: (v if v is not None else zero) for k, v in out.items()}


class _Silhouette:
    """The silhouette term: one renderer per object (the object's faces fix its Mitsuba scene).

    The loss goes through :meth:`render.silhouette.SilhouetteRenderer.mse`, which runs each element's
    gradient pass while its scene is still built (one acceleration-structure build per element and
    step instead of two), with ``silhouette_spp_grad`` silhouette-edge samples per pixel (default 1;
    the primal keeps ``silhouette_spp``) and the ``silhouette_integrator`` (default the one-ray
    ``emission_projective``): measured in docs/benchmarks.md.
    The body is drawn as its decimated proxy (``silhouette_body_reduction``, :mod:`hoi.body.proxy`), whose
    vertices are fixed linear combinations of the skinned mesh's, so the gradient reaches the body as before.
    """

    def __init__(
        self, model, obs: Observations, labels: Tensor, object_meshes: dict, cfg: PostOptConfig, proxy=None
    ):

        self.K, self.target = _mask_targets(obs, cfg)
        res = cfg.silhouette_resolution
        sil_cfg = SilhouetteConfig(
            width=res,
            height=res,
            spp=cfg.silhouette_spp,
            seed=cfg.seed,
            spp_grad=cfg.silhouette_spp_grad,
            integrator=cfg.silhouette_integrator,
        )
        # Reduction 0 gives the identity proxy (the full mesh), so every path below reads one proxy.
        self.proxy = proxy if proxy is not None else body_proxy(model.body, cfg.silhouette_body_reduction)
        self.vertex_ids = torch.as_tensor(self.proxy.support)  # the full-mesh vertices it reads
        body_faces = self.proxy.faces
        self.groups: dict[int, tuple[Tensor, object, Tensor]] = {}
        for lab in sorted(set(labels.tolist())):
            name = model.object_names[lab]
            if name not in object_meshes:
                raise KeyError(
                    f"postopt.silhouette: no mesh for object {name!r}; have {sorted(object_meshes)}"
                )
            verts, faces = object_meshes[name]
            idx = torch.nonzero(labels == lab).flatten()
            renderer = SilhouetteRenderer(body_faces, np.asarray(faces), sil_cfg)
            self.groups[lab] = (idx, renderer, torch.as_tensor(np.asarray(verts), dtype=torch.float32))
        self.seconds = 0.0

    def __call__(self, g: dict[str, Tensor], step: int) -> tuple[Tensor, Tensor]:
        """Per-sample mean squared mask error (B,) and the rendered masks (B, 2, R, R)."""
        t0 = time.perf_counter()
        if g.get("silhouette_vertices") is not None:  # the vertices at self.vertex_ids
            body = self.proxy.apply(g["silhouette_vertices"], support=True)
        else:
            body = self.proxy.apply(g["vertices"])
        B, dev = body.shape[0], body.device
        losses: list[Tensor | None] = [None] * B
        images: list[Tensor | None] = [None] * B
        eye, zero = torch.eye(3, device=dev), torch.zeros(3, device=dev)
        for idx, renderer, T in self.groups.values():
            T = T.to(dev)
            vo = torch.einsum("bij,vj->bvi", g["R_obj"][idx], T) + g["t_obj"][idx, None]
            loss, img = renderer.mse(
                body[idx].float(), vo.float(), self.K[idx], eye, zero, self.target[idx],
                seed=step % (2**31),
            )  # fmt: skip
            for k, i in enumerate(idx.tolist()):
                losses[i], images[i] = loss[k], img[k]
        self.seconds += time.perf_counter() - t0
        return torch.stack(losses), torch.stack(images)


# Every term of the recipes (the keys of stage_weights and of Problem.terms, and "silhouette").
TERMS = ("offset", "keypoints", "coor", "theta_post", "gamma_post", "silhouette")


def stage_weights(cfg: PostOptConfig, stage: int) -> dict[str, float]:
    f = 1.0 / (1.0 + cfg.decay * stage)
    return {
        "offset": cfg.w_offset * f,
        "keypoints": cfg.w_keypoints * f,
        "coor": cfg.w_coor * f,
        "theta_post": cfg.w_theta_post * f,
        "gamma_post": cfg.w_gamma_post * f,
        "silhouette": cfg.w_silhouette * f,
    }


def postoptimise(
    model,
    batch: dict,
    obs: Observations,
    cfg: PostOptConfig,
    *,
    init: dict[str, Tensor] | None = None,
    object_meshes: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    body_proxy=None,
) -> PostOptResult:
    """Optimise one batch.

    Args:
        model: a :class:`train.model.stackflow.StackFlow` (or anything with ``net``, ``body``, ``latent`` and the
            ``latent_*`` buffers).
        batch: the network input (``image``, ``object_label``; see :meth:`StackFlow.predict`).
        obs: the observations of the same B images (:mod:`train.eval.observations`).
        init: the start (``shape``, ``theta`` (B, 132) or ``pose``, ``t_hoi``, ``R_rel``, ``t_rel``,
            optionally ``gamma`` and ``features``, the backbone's c (B, C) for ``batch["image"]``, which
            saves a second backbone pass); None = the network mode (``model.predict(batch)``).
        object_meshes: name → (centred template vertices (V, 3), faces (F, 3)); needed by ``silhouette``.
        body_proxy: the :class:`hoi.body.proxy.MeshProxy` the silhouette draws the body with (a per-run
            constant a caller can build once for many batches); None = built from
            ``silhouette_body_reduction`` (about 1 s for anny).
    Returns:
        :class:`PostOptResult`; ``params`` has the keys of ``predict`` (detached).
    """
    check_config(cfg, source="postopt")  # a config built in code gets the checks a YAML file gets
    if len(obs) != batch["object_label"].shape[0]:
        raise ValueError(f"observations hold {len(obs)} samples, the batch {batch['object_label'].shape[0]}")
    t_start = time.perf_counter()
    with frozen_network(model):
        if init is None:
            init = model.predict(batch)
        problem = Problem(model, batch, init, obs, cfg)
        sil = None
        if cfg.silhouette:
            sil = _Silhouette(model, obs, problem.labels, object_meshes or {}, cfg, body_proxy)
            problem.set_silhouette_vertices(sil.vertex_ids)
        result = _run(problem, sil, cfg)
    result.seconds = time.perf_counter() - t_start
    result.seconds_silhouette = _silhouette_seconds(result.history, sil)
    return result


@contextmanager
def frozen_network(model):
    """The network in eval mode with its parameters frozen for the duration; both restored afterwards."""
    was_training = model.training
    flags = [p.requires_grad for p in model.parameters()]
    model.eval()
    model.requires_grad_(False)
    try:
        yield model
    finally:
        for p, flag in zip(model.parameters(), flags):
            p.requires_grad_(flag)
        model.train(was_training)


def _silhouette_seconds(history: list[dict], sil: _Silhouette | None) -> float:
    """Time the silhouette term added, forward + backward: its steps' time minus that of as many plain
    steps (median), or the forward renders alone when every step had the term."""
    if sil is None:
        return 0.0
    with_sil = [h["seconds"] for h in history if "silhouette" in h]
    plain = [h["seconds"] for h in history if "silhouette" not in h]
    if not plain:
        return sil.seconds
    return max(sil.seconds, sum(with_sil) - len(with_sil) * float(np.median(plain)))


def _run(problem: Problem, sil: _Silhouette | None, cfg: PostOptConfig) -> PostOptResult:
    params = problem.parameters()
    opt = torch.optim.Adam(params, lr=cfg.lr, betas=(0.9, 0.999)) if params else None
    history: list[dict[str, float]] = []
    ran: set[str] = set()
    total_steps = 0
    for stage in range(cfg.stages):
        w = stage_weights(cfg, stage)
        last = stage == cfg.stages - 1
        sil_start = max(0, cfg.steps - cfg.silhouette_steps) if (sil is not None and last) else cfg.steps
        recent: list[float] = []
        step = 0
        while step < cfg.steps and opt is not None:
            t_step = time.perf_counter()
            g = problem.geometry(full=False, silhouette=step >= sil_start)
            terms = problem.terms(g)
            if step >= sil_start:
                terms["silhouette"], _ = sil(g, total_steps)
            total = sum(w[k] * v for k, v in terms.items()).mean()
            ran.update(k for k in terms if w[k] > 0)
            check_finite(total, terms, f"postopt: stage {stage} step {step}")
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            rec = {k: float(v.detach().mean()) for k, v in terms.items()}
            rec.update(total=float(total.detach()), stage=stage, step=step)
            rec["seconds"] = time.perf_counter() - t_step
            history.append(rec)
            total_steps += 1
            step += 1
            recent.append(rec["total"])
            if step < sil_start and _converged(recent, cfg):
                if sil_start >= cfg.steps:
                    break
                step, recent = sil_start, []  # skip to the silhouette window
    terms = tuple(t for t in TERMS if t in ran)
    return PostOptResult(params=final_params(problem), history=history, steps=total_steps, terms=terms)


def check_finite(total: Tensor, terms: dict[str, Tensor], where: str) -> None:
    """Raise, naming the terms, when the loss is not finite."""
    if not torch.isfinite(total):
        bad = [k for k, v in terms.items() if not torch.isfinite(v).all()]
        raise FloatingPointError(f"{where}: non-finite loss (terms {bad})")


def final_params(problem: Problem) -> dict[str, Tensor]:
    """The optimised parameters with the keys of ``StackFlow.predict`` (detached), from the whole mesh."""
    with torch.no_grad():
        g = problem.geometry()
    out = {
        k: v.detach()
        for k, v in g.items()
        if k not in ("anchors", "kp_vertices", "silhouette_vertices") and v is not None
    }
    out["shape"] = problem.vars["shape"].detach() if problem.cfg.free_shape else problem.shape
    return out


def _converged(recent: list[float], cfg: PostOptConfig) -> bool:
    n = cfg.early_stop_patience
    if len(recent) <= n:
        return False
    old, new = recent[-n - 1], recent[-1]
    return abs(old - new) <= cfg.early_stop_rtol * max(abs(old), 1e-12) or not math.isfinite(new)
