"""The model object the trainer drives: the network, the body model and the latent space (docs/method.md §5–§6).

``StackFlow.training_losses(batch, epoch=, generator=)`` returns the weighted loss terms by name, ``total``
and the unweighted values under ``raw/``; ``forward`` is the same call, so DDP's gradient hooks run.
``StackFlow.predict(batch)`` returns the mode in the camera frame. The latent space (body and object
anchors, per-object means and components, anchor space, float64) is held as buffers, so it moves with the
module and is saved with it; the body model is a submodule whose buffers are left out of the state dict (it
is rebuilt from the model files, and the SMPL family's buffers are large).

Numerics: the backbone may run under autocast; the head, the flows and every geometric term (body model,
offsets, the float64 Kabsch) run in float32 with autocast off, since fp16 flows and SVDs are fragile.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from hoi.body import build_body_model
from hoi.body.base import BodyModel
from hoi.body.evaluate import evaluate_body
from hoi.latent import LatentSpace, LatentSpaceFormatError
from hoi.object_pose import object_in_camera, object_pose
from hoi.rotations import matrix_to_rot6d
from train.data.camera import pelvis_from_cam
from train.fit.losses import LossConfig, gt_latent_targets, stackflow_terms, weigh
from train.model.flows import shared_factors
from train.model.network import ModelConfig, StackFlowNet

__all__ = ["StackFlow"]

_LATENT_BUFFERS = ("body_anchor_indices", "object_anchor_indices", "object_anchors", "mean", "components")


class StackFlow(nn.Module):
    """Network + body model + latent space + loss config.

    Args:
        net: the :class:`StackFlowNet` (its ``shape_dim`` must be the body's, ``latent_dim`` the latent k).
        body: the body model the latent space's anchors index.
        latent: the per-object HO-offset latent space; object labels index ``latent.object_names``.
        loss_cfg: loss weights and options.
    """

    def __init__(self, net: StackFlowNet, body: BodyModel, latent: LatentSpace, loss_cfg: LossConfig) -> None:
        super().__init__()
        if net.shape_dim != body.shape_dim:
            raise ValueError(
                f"net shape_dim {net.shape_dim} != body {body.name!r} shape_dim {body.shape_dim}"
            )
        if net.latent_dim != latent.k:
            raise ValueError(f"net latent_dim {net.latent_dim} != latent space k = {latent.k}")
        if net.object_embedding.num_embeddings < len(latent.object_names):
            raise ValueError(
                f"object embedding has {net.object_embedding.num_embeddings} rows, the latent space "
                f"{len(latent.object_names)} objects"
            )
        if int(latent.body_anchor_indices.max()) >= body.num_vertices:
            raise ValueError(
                f"latent space body anchors index vertex {int(latent.body_anchor_indices.max())}, the "
                f"{body.name!r} body has {body.num_vertices} vertices (built for body {latent.body_model!r}?)"
            )
        self.net = net
        self.body = body.requires_grad_(False)
        self.loss_cfg = loss_cfg
        self.object_names = tuple(latent.object_names)
        self._latent_info = (latent.body_model, dict(latent.meta))
        for key in _LATENT_BUFFERS:
            self.register_buffer(f"latent_{key}", getattr(latent, key).clone())
        self.register_buffer("latent_explained_variance", latent.explained_variance.clone())
        self.register_state_dict_post_hook(_drop_body_keys)
        self.register_load_state_dict_post_hook(_ignore_missing_body_keys)

    @property
    def latent(self) -> LatentSpace:
        """The latent space on the module's device (a view of the buffers)."""
        return LatentSpace(
            object_names=self.object_names,
            body_anchor_indices=self.latent_body_anchor_indices,
            object_anchor_indices=self.latent_object_anchor_indices,
            object_anchors=self.latent_object_anchors,
            mean=self.latent_mean,
            components=self.latent_components,
            explained_variance=self.latent_explained_variance,
            body_model=self._latent_info[0],
            meta=self._latent_info[1],
        )

    # --- builder ----------------------------------------------------------------------------------------

    @classmethod
    def from_config(
        cls,
        model_cfg: ModelConfig,
        loss_cfg: LossConfig,
        latent_path: str | Path,
        body_name: str = "anny",
        body_model_dir: str | Path | None = None,
        *,
        body_gender: str = "neutral",
    ) -> StackFlow:
        """Build from configs and a latent-space file (``invoke pca`` / ``invoke latent`` writes one)."""
        latent_path = Path(latent_path)
        if not latent_path.is_file():
            raise LatentSpaceFormatError(
                f"latent space file {latent_path} does not exist: build it from the training instances "
                f"first (invoke pca --data … --out {latent_path})"
            )
        latent = LatentSpace.load(latent_path)
        if latent.body_model and latent.body_model != body_name:
            raise ValueError(
                f"{latent_path}: the latent space was built on body {latent.body_model!r}, the config asks "
                f"for {body_name!r}"
            )
        body = build_body_model(body_name, model_dir=body_model_dir, gender=body_gender)
        net = StackFlowNet(
            model_cfg,
            shape_dim=body.shape_dim,
            latent_dim=latent.k,
            num_objects=len(latent.object_names),
            shape_init=body.default_shape(1)[0].float(),
        )
        return cls(net, body, latent, loss_cfg)

    # --- training ---------------------------------------------------------------------------------------

    def forward(
        self, batch: dict, *, epoch: int = 0, generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        """Same as :meth:`training_losses` (DDP needs the call to go through ``forward``)."""
        return self.training_losses(batch, epoch=epoch, generator=generator)

    def training_losses(
        self, batch: dict, *, epoch: int, generator: torch.Generator | None
    ) -> dict[str, Tensor]:
        """Weighted terms by name + ``total`` (scalar) + ``raw/<name>`` (unweighted, detached)."""
        cfg = self.loss_cfg
        c = self.net.features(batch["image"])
        # One L, U per LU layer for the flows' three calls (NLL, mode, samples) of this step.
        with _no_autocast(c), shared_factors(self.net):
            c = c.float()
            pred, target = self._outputs(c, batch, generator=generator, num_samples=cfg.num_samples)
            terms = stackflow_terms(pred, target, body=self.body, latent=self.latent, cfg=cfg)
            return weigh(terms, cfg, epoch=epoch)

    def _outputs(self, c: Tensor, batch: dict, *, generator, num_samples: int) -> tuple[dict, dict]:
        """The net's predictions for the loss (mode, samples, NLLs) and the batch with the latent GT."""
        net, cfg = self.net, self.loss_cfg
        labels = batch["object_label"]
        shape, cam = net.head(c)
        pose_gt = batch["pose"].float()
        gamma_gt, anchors_gt = gt_latent_targets(
            self.body, self.latent, pose_gt, batch["shape"].float(), batch["R_rel"], batch["t_rel"], labels
        )
        gamma_gt, anchors_gt = gamma_gt.float(), anchors_gt.float()
        theta_gt = matrix_to_rot6d(pose_gt).reshape(-1, 132)
        cond_shape = shape if net.shape_embedding is not None else None
        # NLL first: the flows' first training-mode forward initialises ActNorm from the data.
        theta_nll, gamma_nll = net.nll(
            c,
            theta_gt,
            gamma_gt,
            labels,
            generator=generator,
            theta_noise=cfg.theta_noise,
            gamma_noise=cfg.gamma_noise,
            shape=cond_shape,
        )
        theta, gamma = net.mode(c, labels, cond_shape)
        pred = {"shape": shape, "cam": cam, "theta": theta, "gamma": gamma}
        pred.update(theta_nll=theta_nll, gamma_nll=gamma_nll)
        if num_samples > 0:
            pred["theta_samples"], pred["gamma_samples"] = net.sample(
                c, labels, num_samples, generator=generator, shape=cond_shape
            )
        return pred, {**batch, "gamma": gamma_gt, "anchors": anchors_gt}

    # --- inference --------------------------------------------------------------------------------------

    @torch.no_grad()
    def predict(self, batch: dict) -> dict[str, Tensor]:
        """The mode (no post-optimisation), camera frame, metres.

        Returns ``shape`` (B, S), ``cam`` (B, 3), ``theta`` (B, 132), ``gamma`` (B, k), ``pose`` (B, 22, 3, 3)
        ([0] = R_hoi), ``t_hoi`` (B, 3) camera pelvis, ``R_rel`` (B, 3, 3), ``t_rel`` (B, 3) (pelvis frame),
        ``R_obj`` (B, 3, 3), ``t_obj`` (B, 3) (object template → camera), ``vertices`` (B, V, 3) and
        ``joints`` (B, 22, 3) camera frame. The object mesh is ``R_obj T + t_obj`` for the centred template T.
        Call ``eval()`` first for a deterministic mode (dropout, batch norm).
        """
        c = self.net.features(batch["image"])
        with _no_autocast(c):
            c = c.float()
            labels = batch["object_label"]
            shape, cam = self.net.head(c)
            cond_shape = shape if self.net.shape_embedding is not None else None
            theta, gamma = self.net.mode(c, labels, cond_shape)
            ev = evaluate_body(self.body, theta, shape, self.latent_body_anchor_indices)
            R_rel, t_rel = object_pose(self.latent, gamma, labels, ev.anchors)
            t_hoi = pelvis_from_cam(
                cam, batch["box_center"], batch["box_size"], batch["focal"], batch["principal"]
            )
            R_obj, t_obj = object_in_camera(ev.rotmats[:, 0], t_hoi, R_rel, t_rel)
            return {
                "shape": shape,
                "cam": cam,
                "theta": theta,
                "gamma": gamma,
                "pose": ev.rotmats,
                "t_hoi": t_hoi,
                "R_rel": R_rel,
                "t_rel": t_rel,
                "R_obj": R_obj,
                "t_obj": t_obj,
                "vertices": ev.vertices + t_hoi[:, None],
                "joints": ev.joints + t_hoi[:, None],
            }


def _no_autocast(like: Tensor):
    return torch.autocast(device_type=like.device.type, enabled=False)


def _drop_body_keys(module, state_dict, prefix, local_metadata):
    for key in [k for k in state_dict if k.startswith(prefix + "body.")]:
        del state_dict[key]


def _ignore_missing_body_keys(module, incompatible_keys):
    missing = incompatible_keys.missing_keys
    missing[:] = [k for k in missing if not k.startswith("body.") and ".body." not in k]
