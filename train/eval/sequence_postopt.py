"""Sequence post-optimisation (docs/method.md §7.3; the release's ``optimization_sequence.py``, its README
"+ sequence smooth" rows): the release recipe's variables, β included, for every frame of one camera's
sequence, fitted jointly with a smoothing penalty over overlapping windows.

Per step, every frame's body, object and terms are evaluated in one batch; the loss is the sum over the
windows (:func:`hoi.sequence.window_spans`, 128 frames, stride 64) of the window's summed data terms (2D–3D
correspondences 10, keypoints 1, both posteriors 1) and of :func:`hoi.sequence.smoothness` × 100 on each of
β, the 21 body rotation matrices, R_rel, t_rel, the global orientation's 6D, t_hoi, the body's vertices and
the object's, every weight divided by 1 + 10·it in stage it. One Adam step per step takes every window at
once; the release steps one window at a time with one shared Adam, whose momentum keeps moving the frames a
window leaves out. Frames in two windows count in both, as in the release.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from hoi.config import NonNegativeFloat, PositiveFloat, PositiveInt, check_config
from hoi.sequence import smoothness, window_spans
from train.eval.observations import Observations
from train.eval.postopt import (
    TERMS,
    PostOptConfig,
    PostOptResult,
    Problem,
    check_finite,
    final_params,
    frozen_network,
    stage_weights,
)

__all__ = ["SMOOTHED", "SequencePostOptConfig", "sequence_postoptimise", "smoothing_terms"]

# What the smoothing penalty runs over, each with weight w_smooth (docs/method.md §7.3).
SMOOTHED = (
    "shape",
    "body_rotmats",
    "R_rel",
    "t_rel",
    "global_6d",
    "t_hoi",
    "body_vertices",
    "object_vertices",
)


@dataclass(frozen=True)
class SequencePostOptConfig:
    """The sequence version's schedule and weights; the defaults are the release's BEHAVE-Ext values
    (InterCap: lr 5e-3, 200 steps per stage)."""

    lr: PositiveFloat = 2e-3
    stages: PositiveInt = 2
    steps: PositiveInt = 100  # per stage
    decay: NonNegativeFloat = 10.0  # stage weight = w / (1 + decay · it)
    window: PositiveInt = 128  # frames per window
    stride: PositiveInt = 64  # frames between window starts
    w_coor: NonNegativeFloat = 10.0  # on the raw w2d, as the release recipe
    w_keypoints: NonNegativeFloat = 1.0
    w_theta_post: NonNegativeFloat = 1.0
    w_gamma_post: NonNegativeFloat = 1.0
    w_smooth: NonNegativeFloat = 100.0  # each entry of SMOOTHED
    smooth_velocity: NonNegativeFloat = 100.0  # the first-difference weight inside the smoothing function
    smooth_reach: PositiveInt = 3  # second differences at spans 1 … reach, weighted 0.5^(k−1)

    def frame_config(self) -> PostOptConfig:
        """The per-frame part as a release-recipe :class:`PostOptConfig` with β free."""
        return PostOptConfig(
            recipe="release", lr=self.lr, stages=self.stages, steps=self.steps, decay=self.decay, w_offset=0.0,
            w_coor=self.w_coor, w_keypoints=self.w_keypoints, w_theta_post=self.w_theta_post,
            w_gamma_post=self.w_gamma_post, coor_weighting="raw", free_shape=True,
        )  # fmt: skip


def smoothing_terms(problem: Problem, g: dict[str, Tensor], object_vertices: Tensor) -> dict[str, Tensor]:
    """The sequences (T, ...) that :data:`SMOOTHED` names, from the current variables and geometry ``g``
    (``problem.geometry(full=True)``); object_vertices (V, 3) is the centred template in its own frame."""
    v = problem.vars
    placed = torch.einsum("tij,vj->tvi", g["R_obj"], object_vertices) + g["t_obj"][:, None]
    return {
        "shape": v["shape"],
        "body_rotmats": g["pose"][:, 1:],
        "R_rel": g["R_rel"],
        "t_rel": g["t_rel"],
        "global_6d": v["pose6d"][:, :6],
        "t_hoi": g["t_hoi"],
        "body_vertices": g["vertices"],
        "object_vertices": placed,
    }


def _window_loss(
    data: Tensor,
    smoothed: dict[str, Tensor],
    spans: list[tuple[int, int]],
    cfg: SequencePostOptConfig,
    f: float,
) -> tuple[Tensor, dict[str, float]]:
    """Σ over windows of the summed per-frame data (T,) and of w_smooth · f · smoothness of each sequence."""
    total = data.new_zeros(())
    parts = dict.fromkeys(smoothed, 0.0)
    for start, stop in spans:
        total = total + data[start:stop].sum()
        for name, x in smoothed.items():
            s = smoothness(x[start:stop], cfg.smooth_velocity, cfg.smooth_reach)
            total = total + cfg.w_smooth * f * s
            parts[name] += float(s.detach())
    return total, parts


def sequence_postoptimise(
    model,
    batch: dict,
    obs: Observations,
    cfg: SequencePostOptConfig,
    *,
    object_meshes: dict[str, tuple[np.ndarray, np.ndarray]],
    init: dict[str, Tensor] | None = None,
) -> PostOptResult:
    """Optimise one sequence of T frames of one camera, in frame order.

    Args:
        model: a :class:`train.model.stackflow.StackFlow`.
        batch: the network input of the T frames (``image`` (T, 3, H, W), ``object_label`` (T,), one object).
        obs: the observations of the same frames.
        object_meshes: name → (centred template vertices (V, 3), faces); the sequence's object must be there.
        init: the start, as :func:`train.eval.postopt.postoptimise` takes it (None: the network mode of every
            frame, ``model.predict(batch)``).
    Returns:
        :class:`PostOptResult` with the per-frame ``params`` (``shape`` optimised too) and, per step, every
        term's mean over frames and every smoothing penalty summed over windows (``smooth_<name>``).
    """
    check_config(cfg, source="sequence_postopt")
    labels = batch["object_label"]
    if len(set(labels.tolist())) != 1:
        raise ValueError(f"a sequence holds one object; object_label has {sorted(set(labels.tolist()))}")
    name = model.object_names[int(labels[0])]
    if name not in object_meshes:
        raise KeyError(f"sequence_postopt: no mesh for object {name!r}; have {sorted(object_meshes)}")
    t_start = time.perf_counter()
    frame_cfg = cfg.frame_config()
    with frozen_network(model):
        if init is None:
            init = model.predict(batch)
        problem = Problem(model, batch, init, obs, frame_cfg)
        template = torch.as_tensor(np.asarray(object_meshes[name][0]), dtype=torch.float32)
        result = _run_sequence(problem, template.to(problem.c.device), cfg, frame_cfg)
    result.seconds = time.perf_counter() - t_start
    return result


def _run_sequence(
    problem: Problem, template: Tensor, cfg: SequencePostOptConfig, frame_cfg: PostOptConfig
) -> PostOptResult:
    spans = window_spans(problem.B, cfg.window, cfg.stride)
    opt = torch.optim.Adam(problem.parameters(), lr=cfg.lr, betas=(0.9, 0.999))
    history: list[dict[str, float]] = []
    ran: set[str] = set()
    for stage in range(cfg.stages):
        w = stage_weights(frame_cfg, stage)
        f = 1.0 / (1.0 + cfg.decay * stage)
        for step in range(cfg.steps):
            t_step = time.perf_counter()
            g = problem.geometry(full=True)
            terms = problem.terms(g)
            data = sum(w[k] * v for k, v in terms.items())
            total, parts = _window_loss(data, smoothing_terms(problem, g, template), spans, cfg, f)
            check_finite(total, terms, f"sequence_postopt: stage {stage} step {step}")
            ran.update(k for k in terms if w[k] > 0)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            rec = {k: float(v.detach().mean()) for k, v in terms.items()}
            rec.update({f"smooth_{k}": v for k, v in parts.items()})
            rec.update(
                total=float(total.detach()), stage=stage, step=step, seconds=time.perf_counter() - t_step
            )
            history.append(rec)
    terms_ran = tuple(t for t in TERMS if t in ran)
    return PostOptResult(params=final_params(problem), history=history, steps=len(history), terms=terms_ran)
