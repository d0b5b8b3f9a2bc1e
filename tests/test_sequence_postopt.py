"""Sequence post-optimisation (train/eval/sequence_postopt.py) on a tiny rendered set: without smoothing and
with one window it is the frame-wise release recipe with β free; with smoothing it pulls a jittered start
together; β receives a gradient; bad sequences are refused."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest
import torch
from eval_fixtures import make_tiny_setup, perturbed_init

from hoi.sequence import smoothness
from train.eval.evaluate import EvalConfig, _collate, suite_samples
from train.eval.observations import Observations, SimulationConfig
from train.eval.postopt import postoptimise
from train.eval.sequence_postopt import SequencePostOptConfig, sequence_postoptimise

N_FRAMES = 12


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    """One view repeated as a 12-frame sequence, started from its GT with per-frame jitter."""
    s = make_tiny_setup(tmp_path_factory.mktemp("sequence"))
    sim = SimulationConfig(seed=1, keypoint_noise_px=0.0, coord_noise_m=0.001, outlier_fraction=0.0)
    samples = list(suite_samples(s["dataset"], s["model"].body, s["model"].object_names, EvalConfig(
        crop_size=64, simulation=sim)))[:1]  # fmt: skip
    batch, obs = _collate(samples, "cpu")
    rep = [0] * N_FRAMES
    s["batch"] = {k: v[rep] if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    s["obs"] = Observations(**{f.name: None if getattr(obs, f.name) is None else getattr(obs, f.name)[rep]
                               for f in fields(obs)})  # fmt: skip
    start = perturbed_init(samples, s["model"])["init"]
    jitter = torch.from_numpy(np.random.default_rng(0).normal(scale=0.02, size=(N_FRAMES, 3))).float()
    init = {k: v[rep] for k, v in start.items()}
    init["t_rel"] = init["t_rel"] + jitter
    init["t_hoi"] = init["t_hoi"] - 0.5 * jitter
    s["init"] = init
    s["meshes"] = {samples[0].instance.object_name: (samples[0].object_vertices, samples[0].object_faces)}
    return s


QUICK = dict(stages=2, steps=15, lr=0.005, w_theta_post=0.0, w_gamma_post=0.0)


def test_without_smoothing_it_is_the_framewise_release_recipe(seq):
    cfg = SequencePostOptConfig(**QUICK, w_smooth=0.0, window=64)
    res = sequence_postoptimise(seq["model"], seq["batch"], seq["obs"], cfg, object_meshes=seq["meshes"],
                                init=seq["init"])  # fmt: skip
    # The frame-wise run takes the batch mean where the sequence takes the window's sum: Adam's steps do
    # not depend on that scale (up to its ε), so the two runs take the same path.
    frame_cfg = replace(cfg.frame_config(), early_stop_patience=10_000)
    ref = postoptimise(seq["model"], seq["batch"], seq["obs"], frame_cfg, init=seq["init"])
    assert res.steps == ref.steps == 30
    for key in ("t_hoi", "t_rel", "R_rel", "shape", "vertices"):
        torch.testing.assert_close(res.params[key], ref.params[key], atol=2e-5, rtol=0)
    assert res.terms == ("keypoints", "coor")


def test_smoothing_pulls_a_jittered_start_together(seq):
    runs = {}
    for w_smooth in (0.0, 100.0):
        cfg = SequencePostOptConfig(**QUICK, w_smooth=w_smooth, window=8, stride=4)
        runs[w_smooth] = sequence_postoptimise(seq["model"], seq["batch"], seq["obs"], cfg,
                                               object_meshes=seq["meshes"], init=seq["init"])  # fmt: skip
    before = smoothness(seq["init"]["t_rel"]).item()
    plain = smoothness(runs[0.0].params["t_rel"]).item()
    smooth = smoothness(runs[100.0].params["t_rel"]).item()
    assert smooth < 0.5 * plain and smooth < 0.2 * before, (before, plain, smooth)
    hist = runs[100.0].history
    assert hist[-1]["smooth_t_rel"] < 0.2 * hist[0]["smooth_t_rel"]
    assert {f"smooth_{k}" for k in ("shape", "body_vertices", "object_vertices")} <= set(hist[0])


def test_the_shape_is_a_variable(seq):
    cfg = SequencePostOptConfig(stages=1, steps=5, lr=0.01, window=8, stride=4)
    res = sequence_postoptimise(seq["model"], seq["batch"], seq["obs"], cfg, object_meshes=seq["meshes"],
                                init=seq["init"])  # fmt: skip
    moved = (res.params["shape"] - seq["init"]["shape"]).abs().amax(dim=1)
    assert (moved > 1e-4).all(), moved


def test_bad_sequences_are_refused(seq):
    cfg = SequencePostOptConfig(stages=1, steps=1)
    batch = dict(seq["batch"], object_label=seq["batch"]["object_label"].clone())
    batch["object_label"][0] = (batch["object_label"][0] + 1) % len(seq["model"].object_names)
    with pytest.raises(ValueError, match="one object"):
        sequence_postoptimise(
            seq["model"], batch, seq["obs"], cfg, object_meshes=seq["meshes"], init=seq["init"]
        )
    with pytest.raises(KeyError, match="no mesh for object"):
        sequence_postoptimise(seq["model"], seq["batch"], seq["obs"], cfg, object_meshes={}, init=seq["init"])
