"""Core suite (``invoke bench --suite core``): factored offsets / latent space vs the dense reference.

Inputs are synthetic anchors at 704 × 64 (a mean layout plus 64 low-rank factors plus noise, float32
like the official data), written once to ``.npy`` files and loaded by each isolated case, so that
peak-memory figures count only the method being measured.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from bench.harness import best_run, machine_load, measure, run_isolated

M, N = 704, 64
K = 32


def make_anchors(count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """h (count, 704, 3), o (count, 64, 3) float32 with a decaying spectrum."""
    rng = np.random.default_rng(seed)
    p = 3 * (M + N)
    base = rng.normal(scale=0.3, size=p)
    basis = np.linalg.qr(rng.normal(size=(p, 64)))[0]
    scales = 0.2 * 0.9 ** np.arange(64)
    y = np.empty((count, p), dtype=np.float32)
    for s in range(0, count, 5000):
        c = min(5000, count - s)
        y[s : s + c] = base + (rng.normal(size=(c, 64)) * scales) @ basis.T + 1e-3 * rng.normal(size=(c, p))
    y = y.reshape(count, M + N, 3)
    return np.ascontiguousarray(y[:, :M]), np.ascontiguousarray(y[:, M:])


def _load(folder: str) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.from_numpy(np.load(f"{folder}/h.npy")), torch.from_numpy(np.load(f"{folder}/o.npy"))


# --- isolated cases (each runs in its own process) -------------------------------------------------------


def case_pca_factored(folder: str, repeats: int = 3) -> dict:
    from hoi.latent import fit_offset_pca

    h, o = _load(folder)
    fit_offset_pca(h[:64, :40], o[:64, :8], 4)  # warm-up: load LAPACK kernels outside the measurement
    secs, peak, pca = measure(lambda: fit_offset_pca(h, o, K), repeats=repeats)
    np.save(f"{folder}/ours_var.npy", pca.explained_variance.numpy())
    return {"s": secs, "peak_mb": peak}


def case_pca_dense(folder: str, repeats: int = 1) -> dict:
    from hoi.dense_reference import fit_dense_pca

    h, o = _load(folder)
    fit_dense_pca(h[:64, :40], o[:64, :8], 4, svd_solver="auto")  # warm-up, as for ours
    # sklearn's default solver ('auto' → randomised at this size), as the official extract_pca.py.
    secs, peak, pca = measure(lambda: fit_dense_pca(h, o, K, svd_solver="auto"), repeats=repeats)
    np.save(f"{folder}/dense_var.npy", pca.explained_variance)
    return {"s": secs, "peak_mb": peak}


def _fitted_space(count: int = 2000):
    from hoi.dense_reference import DensePCA
    from hoi.latent import LatentSpace, fit_offset_pca
    from hoi.offsets import materialise_offsets

    h, o = (torch.from_numpy(a) for a in make_anchors(count, seed=1))
    pca = fit_offset_pca(h, o, K)
    space = LatentSpace(
        object_names=("obj",),
        body_anchor_indices=torch.arange(M),
        object_anchor_indices=torch.arange(N)[None],
        object_anchors=o[:1].double(),
        mean=pca.mean[None],
        components=pca.components[None],
        explained_variance=pca.explained_variance[None],
        body_model="synthetic",
        meta={},
    )
    # The dense reference of encode/decode is the explicit (32, 135168) component matrix of the same
    # fit: this case times the two algebras; fit accuracy is pca_fit's max_rel_err and the tests'.
    dense = DensePCA(
        mean=materialise_offsets(pca.mean, M).reshape(-1).numpy(),
        components=materialise_offsets(pca.components, M).reshape(K, -1).numpy(),
        explained_variance=pca.explained_variance.numpy(),
    )
    return space, dense, h.double(), o.double()


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def cases_small(batch: int = 32, repeats: int = 20) -> dict:
    """encode_decode, offset_loss and kabsch at batch 32 (in one process; no memory figures)."""
    from hoi.object_pose import object_pose_from_anchors, object_pose_from_offsets
    from hoi.offsets import materialise_offsets, offset_loss, offset_loss_dense, stack_anchors

    space, dense, h, o = _fitted_space()
    hb, ob = h[:batch], o[:batch]
    labels = torch.zeros(batch, dtype=torch.long)
    out = {}

    # encode + decode (to something usable: anchors for ours, dense offsets for the reference)
    def ours_ed():
        return space.decode(space.encode(hb, ob, labels), labels)

    def dense_ed():
        return dense.decode(dense.encode(materialise_offsets(stack_anchors(hb, ob), M)), M, N)

    t_o, _, y_hat = measure(ours_ed, repeats=repeats)
    t_d, _, d_hat = measure(dense_ed, repeats=repeats)
    out["encode_decode"] = {
        "ours_s": t_o,
        "baseline_s": t_d,
        "speedup": t_d / t_o,
        "max_rel_err": _rel(materialise_offsets(y_hat, M), d_hat),
    }

    # offset loss + gradient
    y = stack_anchors(hb, ob)
    y_pred = (
        y + 0.01 * torch.randn(y.shape, generator=torch.Generator().manual_seed(0), dtype=y.dtype)
    ).requires_grad_()

    def loss_grad(fn):
        def run():
            y_pred.grad = None
            loss = fn(y, y_pred, M).sum()
            loss.backward()
            return loss.detach(), y_pred.grad.clone()

        return run

    t_o, _, (l_o, g_o) = measure(loss_grad(offset_loss), repeats=repeats)
    t_d, _, (l_d, g_d) = measure(loss_grad(offset_loss_dense), repeats=max(3, repeats // 4))
    out["offset_loss"] = {
        "ours_s": t_o,
        "baseline_s": t_d,
        "speedup": t_d / t_o,
        "max_rel_err": max(_rel(l_o, l_d), _rel(g_o, g_d)),
    }

    # Kabsch from a decode: n pairs (factored) vs m·n pairs (dense offsets)
    q = ob - ob.mean(dim=1, keepdim=True)
    t_o, _, (R_o, tr_o) = measure(lambda: object_pose_from_anchors(hb, y_hat, q), repeats=repeats)
    t_d, _, (R_d, tr_d) = measure(lambda: object_pose_from_offsets(hb, d_hat, q), repeats=repeats)
    out["kabsch"] = {
        "ours_s": t_o,
        "baseline_s": t_d,
        "speedup": t_d / t_o,
        "max_rel_err": max(_rel(R_o, R_d), _rel(tr_o, tr_d)),
    }
    return out


def run_core(
    *,
    quick: bool = False,
    instances: int = 5000,
    instances_large: int = 30000,
    repeats: int = 20,
    fit_repeats: int = 3,
) -> dict:
    """All core cases; returns {case: entry}. ``quick``: 600 / 2,000 instances and 3 repeats.

    ``pca_fit`` is the best of ``fit_repeats`` fresh processes per method, run alternately (ours, dense,
    ours, …) so that both see the same machine load; the 1-minute load average around it is recorded.
    """
    if quick:
        instances, instances_large, repeats = 600, 2000, 3
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-core-") as tmp:
        h, o = make_anchors(instances, seed=0)
        np.save(f"{tmp}/h.npy", h)
        np.save(f"{tmp}/o.npy", o)
        load_before = machine_load()
        runs: dict[str, list[dict]] = {"ours": [], "dense": []}
        for _ in range(fit_repeats):
            runs["ours"].append(run_isolated("bench.core:case_pca_factored", tmp))
            runs["dense"].append(run_isolated("bench.core:case_pca_dense", tmp))
        ours, dense = best_run(runs["ours"]), best_run(runs["dense"])
        v_o, v_d = np.load(f"{tmp}/ours_var.npy"), np.load(f"{tmp}/dense_var.npy")
        results["pca_fit"] = {
            "ours_s": ours["s"],
            "baseline_s": dense["s"],
            "speedup": dense["s"] / ours["s"],
            "ours_peak_mb": ours["peak_mb"],
            "baseline_peak_mb": dense["peak_mb"],
            "memory_ratio": dense["peak_mb"] / max(ours["peak_mb"], 1e-3),
            "max_rel_err": float(np.max(np.abs(v_o - v_d) / v_d)),
            "instances": instances,
            "repeats": fit_repeats,
            "ours_s_runs": [r["s"] for r in runs["ours"]],
            "baseline_s_runs": [r["s"] for r in runs["dense"]],
            "ours_peak_mb_runs": [r["peak_mb"] for r in runs["ours"]],
            "baseline_peak_mb_runs": [r["peak_mb"] for r in runs["dense"]],
            "load_1min_before": load_before,
            "load_1min_after": machine_load(),
            "cpus": os.cpu_count(),
        }
        del h, o
        big = Path(tmp) / "big"
        big.mkdir()
        h, o = make_anchors(instances_large, seed=2)
        np.save(big / "h.npy", h)
        np.save(big / "o.npy", o)
        del h, o
        large = run_isolated("bench.core:case_pca_factored", str(big), 2)
        results["pca_fit_30k"] = {
            "ours_s": large["s"],
            "ours_peak_mb": large["peak_mb"],
            "instances": instances_large,
        }
    results.update(run_isolated("bench.core:cases_small", 32, repeats))
    return results
