"""Sequence pieces (hoi/sequence.py): the optimisation windows, the smoothing function against hand-computed
values, and the forward-window alignment of the sequence metric against known transforms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from hoi.metrics import hoi_chamfer, sequence_hoi_chamfer
from hoi.procrustes import similarity_procrustes
from hoi.sequence import forward_window_alignment, smoothness, window_spans


@pytest.mark.parametrize("n_frames", [1, 63, 64, 127, 128, 129, 191, 192, 200, 256, 300, 1000])
def test_windows_cover_every_frame_with_half_overlap(n_frames):
    spans = window_spans(n_frames, size=128, stride=64)
    cover = np.zeros(n_frames, dtype=int)
    for start, stop in spans:
        assert 0 <= start < stop <= n_frames and stop - start <= 128
        cover[start:stop] += 1
    assert cover.min() >= 1, "a frame lies in no window"
    # every frame after the first stride lies in two windows, except at the very end where the last
    # window is cut short: there, frames past the previous window's stop lie in one.
    assert np.all(cover[:64] == 1)
    previous_stop = spans[-2][1] if len(spans) > 1 else 0
    assert np.all(cover[64:previous_stop] == 2)
    assert np.all(cover[max(previous_stop, 64) :] == 1)
    assert [s for s, _ in spans] == list(range(0, 64 * len(spans), 64))
    assert spans[-1][1] == n_frames and (len(spans) == 1 or spans[-2][1] < n_frames)


def test_windows_of_known_lengths():
    assert window_spans(200) == [(0, 128), (64, 192), (128, 200)]
    assert window_spans(128) == [(0, 128)]
    assert window_spans(129) == [(0, 128), (64, 129)]
    with pytest.raises(ValueError, match="at least one frame"):
        window_spans(0)
    with pytest.raises(ValueError, match="stride"):
        window_spans(10, size=4, stride=5)


def test_smoothness_against_a_hand_computed_value():
    # x_t = t² for t = 0..7: first differences 1, 3, …, 13 (mean square 455 / 7 = 65); the k-th second
    # difference x_{t−k} + x_{t+k} − 2 x_t = 2k² everywhere (squares 4, 64, 324).
    x = torch.arange(8, dtype=torch.float64).square()[:, None]
    expected = 100 * 65 + 4 + 0.5 * 64 + 0.25 * 324
    assert smoothness(x).item() == pytest.approx(expected, rel=1e-12)
    # the mean runs over elements: two identical columns cost the same as one
    assert smoothness(x.repeat(1, 2)).item() == pytest.approx(expected, rel=1e-12)


def test_smoothness_of_constant_and_linear_sequences():
    constant = torch.ones(10, 4, 3, dtype=torch.float64)
    assert smoothness(constant).item() == 0.0
    linear = torch.arange(10, dtype=torch.float64)[:, None, None] * torch.tensor([0.5, 0.0, -1.0]).double()
    # only the velocity term: mean over 9 frames × 3 elements of (0.25, 0, 1)
    assert smoothness(linear).item() == pytest.approx(100 * (0.25 + 0 + 1) / 3, rel=1e-12)
    assert smoothness(torch.randn(1, 5)).item() == 0.0


def test_smoothness_gradient_matches_finite_differences():
    x = torch.randn(9, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: smoothness(v, velocity_weight=3.0), (x,))


def _sequence(n_frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A moving human-like and object-like point set: (T, 40, 3) and (T, 20, 3), metres."""
    rng = np.random.default_rng(seed)
    human = rng.normal(scale=[0.2, 0.5, 0.15], size=(40, 3))
    obj = rng.normal(scale=0.1, size=(20, 3)) + [0.4, 0.0, 0.1]
    path = np.cumsum(rng.normal(scale=0.02, size=(n_frames, 3)), axis=0) + [0.0, 0.0, 3.0]
    return human[None] + path[:, None], obj[None] + path[:, None] + 0.01 * np.arange(n_frames)[:, None, None]


def _similarity(points: np.ndarray, scale: float, angle: float, shift) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return scale * points @ R.T + np.asarray(shift)


def test_a_constant_error_is_aligned_away_by_any_window():
    gt_h, gt_o = _sequence(25, seed=0)
    rec_h, rec_o = (
        _similarity(gt_h, 1.1, 0.3, [0.2, -0.1, 0.5]),
        _similarity(gt_o, 1.1, 0.3, [0.2, -0.1, 0.5]),
    )
    for window in (1, 10, 25):
        h, o = forward_window_alignment(rec_h, rec_o, gt_h, gt_o, window)
        np.testing.assert_allclose(h, gt_h, atol=1e-9)
        np.testing.assert_allclose(o, gt_o, atol=1e-9)


def test_jitter_between_frames_survives_the_ten_frame_window_only():
    gt_h, gt_o = _sequence(30, seed=1)
    jitter = np.random.default_rng(2).normal(scale=0.03, size=(30, 1, 3))
    rec_h, rec_o = gt_h + jitter, gt_o + jitter
    h1, o1 = forward_window_alignment(rec_h, rec_o, gt_h, gt_o, 1)
    np.testing.assert_allclose(h1, gt_h, atol=1e-9)
    np.testing.assert_allclose(o1, gt_o, atol=1e-9)
    h10, o10 = forward_window_alignment(rec_h, rec_o, gt_h, gt_o, 10)
    for aligned, gt in ((h10, gt_h), (o10, gt_o)):
        residual = np.linalg.norm(aligned - gt, axis=-1).mean()
        assert residual > 0.01, residual


def test_each_frame_gets_the_transform_that_is_optimal_over_its_window():
    # Independent check of optimality: the fitted similarity beats small perturbations of itself on the
    # window's summed squared error, and the frame's output is that similarity applied to that frame.
    gt_h, gt_o = _sequence(12, seed=3)
    rng = np.random.default_rng(4)
    rec_h = gt_h + rng.normal(scale=0.02, size=gt_h.shape)
    rec_o = gt_o + rng.normal(scale=0.02, size=gt_o.shape)
    window, i = 5, 4
    h, o = forward_window_alignment(rec_h, rec_o, gt_h, gt_o, window)
    src = np.concatenate([rec_h, rec_o], axis=1)[i : i + window].reshape(-1, 3)
    dst = np.concatenate([gt_h, gt_o], axis=1)[i : i + window].reshape(-1, 3)
    s, R, t = (
        v[0].numpy() for v in similarity_procrustes(torch.from_numpy(src)[None], torch.from_numpy(dst)[None])
    )
    np.testing.assert_allclose(
        np.concatenate([h[i], o[i]]), s * np.concatenate([rec_h[i], rec_o[i]]) @ R.T + t
    )

    def cost(s_, R_, t_):
        return np.square(s_ * src @ R_.T + t_ - dst).sum()

    best = cost(s, R, t)
    for _ in range(50):
        w = rng.normal(scale=1e-3, size=3)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        R_p = R @ (np.eye(3) + K + K @ K / 2)
        assert cost(s * (1 + rng.normal(scale=1e-3)), R_p, t + rng.normal(scale=1e-3, size=3)) > best


def test_the_one_frame_window_is_the_frame_metric():
    human, obj = trimesh.creation.icosphere(subdivisions=1), trimesh.creation.box()
    n_frames = 3
    shifts = np.random.default_rng(5).normal(scale=0.05, size=(n_frames, 1, 3))
    gt_h = np.repeat(np.asarray(human.vertices)[None], n_frames, 0)
    gt_o = np.repeat(np.asarray(obj.vertices)[None] * 0.3 + 1.0, n_frames, 0) + shifts
    rec_h, rec_o = gt_h * 1.05 + shifts, gt_o + 0.02
    framewise = [
        hoi_chamfer(rec_h[i], rec_o[i], gt_h[i], gt_o[i], human.faces, obj.faces, samples=2000)
        for i in range(n_frames)
    ]
    seq = sequence_hoi_chamfer(rec_h, rec_o, gt_h, gt_o, human.faces, obj.faces, window=1, samples=2000)
    for a, b in zip(framewise, seq, strict=True):
        assert b.human_cm == pytest.approx(a.human_cm, rel=1e-6)
        assert b.object_cm == pytest.approx(a.object_cm, rel=1e-6)
        assert b.alignment == "window 1"
    wide = sequence_hoi_chamfer(rec_h, rec_o, gt_h, gt_o, human.faces, obj.faces, window=3, samples=2000)
    # the window is cut at the end of the sequence: the last frame's window is that frame alone
    assert wide[-1].object_cm == pytest.approx(seq[-1].object_cm, rel=1e-6)
    assert wide[0].object_cm != pytest.approx(seq[0].object_cm, rel=1e-3)
