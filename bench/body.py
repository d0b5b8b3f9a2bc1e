"""Body suite: the body model on the training step's anchors only vs the full mesh.

One StackFlow training step poses 24 bodies (batch 8, the mode + 2 samples sharing the shape β̂) and its
losses read only the 22 joints and the 704 body anchors. ``anchors_704`` times a forward + backward
(gradients w.r.t. pose and shape, as in training) of anny, float32:

- ``baseline_s``: the full 13,718-vertex mesh for the 24 bodies, shape repeated, indexed afterwards (what
  the training step did before);
- ``ours_s``: ``vertex_ids`` = the 704 anchors and ``shape_index`` (the 8 distinct shapes' blend shapes
  and rest skeletons computed once), as ``train.fit.losses.stackflow_terms`` now calls it;
- ``subset_only_s``: ``vertex_ids`` alone, the shape repeated (what ``shape_index`` adds).

All run in one fresh process with one intra-op thread, interleaved (full, subset, shared, full, …) so
that all see the same machine load; each figure is the best of its repeats. Wall-clock (``*_s``) and the
process's CPU time (``*_cpu_s``) are both recorded: on a loaded machine the CPU time is the steadier
ratio (it does not count time spent waiting for a core).

Run: ``python -m bench.body [--quick]`` (writes ``bench/results/body.json``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from bench.harness import machine_load, print_table, run_isolated, write_results

BATCH, SAMPLES, ANCHORS_PER_PART = 8, 2, 32


def case_anchor_subset(repeats: int = 10, threads: int = 1) -> dict:
    """Subset vs full forward + backward of anny at 24 bodies and 704 anchors (one process)."""
    import time

    import numpy as np
    import roma
    import torch

    from hoi.anchors import sample_body_anchors
    from hoi.body.anny_body import AnnyBody

    torch.set_num_threads(threads)
    body = AnnyBody(dtype=torch.float32)
    ids = torch.from_numpy(
        sample_body_anchors(body.parts.numpy(), ANCHORS_PER_PART, np.random.default_rng(7))
    )
    g = torch.Generator().manual_seed(0)
    bodies = BATCH * (SAMPLES + 1)
    rotvec = 0.5 * torch.randn(bodies, 22, 3, generator=g)
    distinct = torch.rand(BATCH, body.shape_dim, generator=g)
    shape_index = torch.arange(BATCH).repeat(SAMPLES + 1)

    def step(vertex_ids, shared=False):
        r = rotvec.clone().requires_grad_(True)
        s = distinct.clone().requires_grad_(True)
        kwargs = {"shape_index": shape_index} if shared else {}
        out = body(roma.rotvec_to_rotmat(r), s if shared else s[shape_index], vertex_ids=vertex_ids, **kwargs)
        vertices = out.vertices if vertex_ids is not None else out.vertices[:, ids]
        (vertices.square().sum() + out.joints.square().sum()).backward()
        return vertices.detach(), out.joints.detach(), r.grad, s.grad

    variants = {"full": (None, False), "subset": (ids, False), "shared": (ids, True)}
    wall: dict[str, list[float]] = {k: [] for k in variants}
    cpu: dict[str, list[float]] = {k: [] for k in variants}
    outputs = {}
    for _ in range(2):  # warm-up: first-call allocations and kernel loading
        for vertex_ids, shared in variants.values():
            step(vertex_ids, shared)
    for _ in range(repeats):
        for name, (vertex_ids, shared) in variants.items():
            w0, c0 = time.perf_counter(), time.process_time()
            outputs[name] = step(vertex_ids, shared)
            wall[name].append(time.perf_counter() - w0)
            cpu[name].append(time.process_time() - c0)
    rel = lambda a, b: float((a - b).abs().max() / b.abs().max())  # noqa: E731
    best = {k: min(v) for k, v in wall.items()}
    best_cpu = {k: min(v) for k, v in cpu.items()}
    got, sub, ref = outputs["shared"], outputs["subset"], outputs["full"]
    return {
        "ours_s": best["shared"],
        "baseline_s": best["full"],
        "speedup": best["full"] / best["shared"],
        "ours_cpu_s": best_cpu["shared"],
        "baseline_cpu_s": best_cpu["full"],
        "cpu_speedup": best_cpu["full"] / best_cpu["shared"],
        "subset_only_s": best["subset"],
        "subset_only_cpu_s": best_cpu["subset"],
        "subset_only_cpu_speedup": best_cpu["full"] / best_cpu["subset"],
        # float32: the subset sums fewer terms in another order than the full mesh's path
        "max_rel_err": max(rel(a, b) for out in (got, sub) for a, b in zip(out, ref)),
        "ours_s_runs": wall["shared"],
        "baseline_s_runs": wall["full"],
        "subset_only_s_runs": wall["subset"],
        "ours_cpu_s_runs": cpu["shared"],
        "baseline_cpu_s_runs": cpu["full"],
        "bodies": bodies,
        "anchors": int(ids.numel()),
        "vertices": body.num_vertices,
        "repeats": repeats,
        "torch_threads": torch.get_num_threads(),
    }


def run_body(quick: bool = False) -> dict:
    """All body cases; returns {case: entry} in the core suite's shape."""
    load_before = machine_load()
    entry = run_isolated("bench.body:case_anchor_subset", 3 if quick else 15)
    entry.update(load_1min_before=load_before, load_1min_after=machine_load(), cpus=os.cpu_count())
    return {"anchors_704": entry}


if __name__ == "__main__":
    quick = "--quick" in sys.argv[1:]
    results = run_body(quick=quick)
    path = Path(__file__).resolve().parent / "results" / "body.json"
    write_results(results, path)
    print_table("bench body" + (" (quick)" if quick else ""), results)
    print(f"\nwrote {path}")
