"""Evaluate suite (``invoke bench --suite evaluate``): the post-optimisation's speed, as ratios.

Inputs are synthetic and seeded, written once by :func:`case_prepare`: a StackFLOW with the release's
network sizes (ResNet-50, flows 1024 × 4 × 2; random weights) on the anny body and a latent space of the
main layout (704 body × 64 object anchors, k = 32) fitted on random instances of two procedural objects;
a batch of images (noise: only the timing matters) with GT-derived observations at 512 × 384 — BODY_25
keypoints, a 64 × 64 EPro-PnP-like correspondence grid, person and object masks — and the start of the
optimisation (the GT with the object moved by 5 cm and turned by 10°). Every case runs in its own process:

* ``postopt_paper_b32``: ``s_per_image`` of the paper recipe, 150 steps (one stage, no early stop), batch
  32; ``floor_s`` = 150 forward + backward passes of the body model alone at batch 32, per image;
  ``floor_ratio`` = s_per_image / floor_s (target ≤ 1.5); ``float32_grad_s_per_image``: the same with the flows' backward products in float32 (the default
  ``flow_grad_dtype: auto`` takes bfloat16 on a CPU with native bf16 matmul; ``flow_grad_dtype`` says which);
* ``postopt_paper_b1``: the same at batch 1; ``speedup`` = its s_per_image / b32's (target ≥ 8);
* ``postopt_dense_baseline``: the official code's computation (``reference=true``: the body model's own
  forward from β and the whole mesh skinned every step, as the official code calls SMPL-H with its betas;
  the dense BODY_25 regressor; the flows through their own ``from_noise``) with
  ``offset_form=dense_l1`` (the materialised 3·m·n offsets, decoded through the dense 3·m·n × k PCA matrix as
  the official code does), batch 1, as ``baseline_s``; ``speedup`` =
  baseline_s / b32's s_per_image (target ≥ 20); ``speedup_float32_grad`` the same against float32 gradients;
* ``postopt_paper_sil_b32``: the b32 run with the silhouette at 128² in the last 30 steps;
  ``sil_ratio`` = its s_per_image / b32's (target ≤ 4);
* ``sequence_postopt``: the sequence version (:mod:`train.eval.sequence_postopt`: β free, the whole mesh
  skinned for the smoothing of its vertices, windows of 128 / 64) on a sequence of ``batch`` frames (the
  batch's first image repeated: only the timing matters), ``s_per_image`` per frame and step count as
  above, against the frame-wise release recipe on the same frames and steps (``framewise_s``);
  ``framewise_ratio`` = sequence / frame-wise (target ≤ 1.5).

Protocol: every case runs in one fresh process with one torch thread (``torch.set_num_threads(1)``), after
a 2-step warm-up of each; the cases are interleaved (floor, b32, b32 float32, b1, dense, sil, then again)
``repeats`` times and each keeps its best run, so a load spike hits one run of every case rather than one case. Each
run is timed both as process CPU time (``time.process_time``, the primary figure: it is what a busy,
shared machine distorts least) and wall time; the ratios are given for both (``*_wall``). The start of
every post-optimisation carries the backbone's features (``init["features"]``, computed untimed, as the
inference that gives the start has them), so the times are of the post-optimisation alone. The Mitsuba
renderer (Dr.Jit kernels and Embree builds) runs on one thread too (``dr.set_thread_count(1)``): on this
shared two-core machine its CPU time with two threads grew by ~40 % with the load (idle waits and
contention), while one thread measures its work.

Modes: ``full`` (above); ``medium``: 30 steps, batch 32, ResNet-50, the silhouette at 128² in the last 6
steps (the same 1/5 of the run as 30 of 150); ``quick`` (checks that it runs; figures not comparable):
12 steps, batch 4, ResNet-18, silhouette 64² in the last 3 steps. ``BENCH_DEVICE=cuda`` runs the cases
on the GPU (then wall time is the figure).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.harness import machine_load, run_isolated

__all__ = ["run_evaluate"]

FULL = {
    "steps": 150,
    "batch": 32,
    "sil_steps": 30,
    "sil_res": 128,
    "backbone": "resnet50",
    "crop": 256,
    "repeats": 2,
}
QUICK = {
    "steps": 12,
    "batch": 4,
    "sil_steps": 3,
    "sil_res": 64,
    "backbone": "resnet18",
    "crop": 128,
    "repeats": 2,
}
MEDIUM = {**FULL, "steps": 30, "sil_steps": 6}
WIDTH, HEIGHT = 512, 384
OBJECTS = ("boxmedium", "stool")


def _sizes(mode: bool | str) -> dict:
    """The sizes of a mode: ``quick``, ``medium`` or ``full`` (True = quick, False = full)."""
    mode = {True: "quick", False: "full"}.get(mode, mode)
    return {"quick": QUICK, "medium": MEDIUM, "full": FULL}[mode]


def _device() -> torch.device:
    return torch.device(os.environ.get("BENCH_DEVICE", "cpu"))


def _instances(body, count: int, seed: int = 3):
    from hoi.instance import HOIInstance
    from hoi.rotations import axis_angle_to_matrix

    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        pose = axis_angle_to_matrix(torch.tensor(0.15 * rng.normal(size=(22, 3)))).numpy()
        pose[0] = axis_angle_to_matrix(torch.tensor([np.pi, 0.0, 0.0] + 0.1 * rng.normal(size=3))).numpy()
        out.append(
            HOIInstance(
                instance_id=f"b{i}",
                body_model=body.name,
                shape=0.5 * rng.normal(size=body.shape_dim),
                pose=pose,
                t_hoi=np.array([0.0, 0.1, 3.0]) + 0.1 * rng.normal(size=3),
                object_name=OBJECTS[i % len(OBJECTS)],
                R_rel=axis_angle_to_matrix(torch.tensor(rng.normal(size=3))).numpy(),
                t_rel=np.array([0.0, -0.2, 0.4]) + 0.05 * rng.normal(size=3),
            )
        )
    return out


def _templates() -> dict:
    from hoi.objects import make_default_object

    return {n: make_default_object(n) for n in OBJECTS}


def case_prepare(folder: str, quick: bool) -> dict:
    """Latent space, model weights and one batch (inputs, observations, start) into ``folder``."""
    from hoi.body import build_body_model
    from hoi.latent_build import LatentBuildConfig, build_latent_space, save_latent

    t0 = time.perf_counter()
    torch.manual_seed(0)
    body = build_body_model("anny")
    templates = _templates()
    space, _ = build_latent_space(_instances(body, 80), body, templates, LatentBuildConfig(k=32))
    save_latent(space, Path(folder) / "latent.safetensors")
    model = _model(folder, quick)
    torch.save(model.state_dict(), Path(folder) / "model.pt")
    torch.save(_batch(model, templates, _sizes(quick)["batch"], quick), Path(folder) / "batch.pt")
    return {"prepare_s": time.perf_counter() - t0}


def _model(folder: str, quick: bool):
    from train.fit.losses import LossConfig
    from train.model.network import ModelConfig
    from train.model.stackflow import StackFlow

    cfg = ModelConfig(backbone=_sizes(quick)["backbone"])
    torch.manual_seed(0)
    return StackFlow.from_config(cfg, LossConfig(), Path(folder) / "latent.safetensors", "anny").eval()


def _batch(model, templates, B: int, quick: bool) -> dict:
    """Inputs, observations (as tensors) and the perturbed start for B images."""
    import cv2

    from hoi.body.base import BodyOutput
    from hoi.body.body25 import body25
    from hoi.body.evaluate import evaluate_body
    from hoi.rotations import axis_angle_to_matrix, matrix_to_rot6d
    from train.fit.losses import gt_latent_targets

    rng = np.random.default_rng(5)
    inst = _instances(model.body, B, seed=11)
    K = np.array([[490.0, 0.0, WIDTH / 2], [0.0, 490.0, HEIGHT / 2], [0.0, 0.0, 1.0]])
    f = lambda key: torch.tensor(np.stack([getattr(i, key) for i in inst]), dtype=torch.float32)  # noqa: E731
    pose, shape, R_rel, t_rel, t_hoi = f("pose"), f("shape"), f("R_rel"), f("t_rel"), f("t_hoi")
    labels = torch.tensor([model.object_names.index(i.object_name) for i in inst])
    with torch.no_grad():
        ev = evaluate_body(model.body, pose, shape, model.latent_body_anchor_indices)
        verts, joints = ev.vertices + t_hoi[:, None], ev.joints + t_hoi[:, None]
        kp3 = body25(model.body, BodyOutput(vertices=verts, joints=joints))
        gamma, _ = gt_latent_targets(model.body, model.latent, pose, shape, R_rel, t_rel, labels)
    Kt = torch.tensor(K, dtype=torch.float32)
    proj = lambda p: (p @ Kt.T)[..., :2] / (p @ Kt.T)[..., 2:]  # noqa: E731
    noise = torch.tensor(rng.normal(size=(B, 25, 2)), dtype=torch.float32)
    keypoints = torch.cat([proj(kp3) + noise, torch.ones(B, 25, 1)], dim=-1)
    x3d, x2d, person, obj = [], [], [], []
    for b, i in enumerate(inst):
        tpl = templates[i.object_name]
        R_obj, t_obj = i.object_pose()
        pts = tpl.vertices[rng.integers(0, len(tpl.vertices), 64 * 64)]
        x3d.append(pts)
        cam = pts @ R_obj.T + t_obj
        x2d.append(proj(torch.tensor(cam, dtype=torch.float32)).numpy() + rng.normal(size=(4096, 2)))
        masks = []
        for v in (verts[b].numpy(), tpl.vertices @ R_obj.T + t_obj):
            uv = proj(torch.tensor(v, dtype=torch.float32)).numpy().astype(np.int32)
            m = np.zeros((HEIGHT, WIDTH), np.uint8)
            cv2.fillConvexPoly(m, cv2.convexHull(uv), 1)
            masks.append(m.astype(np.float32))
        person.append(masks[0])
        obj.append(masks[1] * (1 - masks[0]))
    S = _sizes(quick)["crop"]
    turn = axis_angle_to_matrix(torch.tensor([0.0, float(np.deg2rad(10.0)), 0.0])).float()
    return {
        "inputs": {
            "image": torch.randn(B, 3, S, S, generator=torch.Generator().manual_seed(1)),
            "object_label": labels,
            "box_center": torch.tensor([[WIDTH / 2, HEIGHT / 2]] * B),
            "box_size": torch.full((B,), 300.0),
            "focal": torch.tensor([[490.0, 490.0]] * B),
            "principal": torch.tensor([[WIDTH / 2, HEIGHT / 2]] * B),
        },
        "obs": {
            "K": Kt.expand(B, 3, 3).clone(),
            "keypoints": keypoints,
            "x3d": torch.tensor(np.stack(x3d), dtype=torch.float32),
            "x2d": torch.tensor(np.stack(x2d), dtype=torch.float32),
            "w2d": torch.full((B, 4096, 2), 0.015),
            "person_mask": torch.tensor(np.stack(person)),
            "object_mask": torch.tensor(np.stack(obj)),
        },
        "init": {
            "shape": shape,
            "theta": matrix_to_rot6d(pose).reshape(B, 132),
            "gamma": gamma.float(),
            "t_hoi": t_hoi,
            "R_rel": R_rel @ turn,
            "t_rel": t_rel + torch.tensor([0.05, 0.0, 0.0]),
        },
    }


def _load(folder: str, quick: bool, B: int):
    from train.eval.observations import Observations

    dev = _device()
    model = _model(folder, quick)
    model.load_state_dict(torch.load(Path(folder) / "model.pt", weights_only=True))
    data = torch.load(Path(folder) / "batch.pt", weights_only=True)
    cut = lambda d: {k: v[:B].to(dev) for k, v in d.items()}  # noqa: E731
    obs = Observations(**cut(data["obs"]))
    meshes = {n: (t.vertices, t.faces) for n, t in _templates().items()}
    return model.to(dev), cut(data["inputs"]), obs, cut(data["init"]), meshes


def _sync() -> None:
    if _device().type == "cuda":
        torch.cuda.synchronize()


def _timed(fn) -> tuple[float, float]:
    """(CPU seconds of this process, wall seconds) of one call."""
    _sync()
    c0, w0 = time.process_time(), time.perf_counter()
    fn()
    _sync()
    return time.process_time() - c0, time.perf_counter() - w0


def _postopt_case(
    folder: str, quick, batch: int, offset_form: str, silhouette: bool, reference: bool = False,
    grad_dtype: str = "auto",
):  # fmt: skip
    """(run(steps) -> PostOptResult, batch) for one post-optimisation case; the features are precomputed."""
    from dataclasses import replace

    from hoi.body.proxy import body_proxy
    from train.eval.evaluate import postopt_config
    from train.eval.postopt import postoptimise

    z = _sizes(quick)
    if silhouette:  # one renderer thread, as torch has (module docstring); before Mitsuba's first scene
        from render.mitsuba_util import mitsuba_modules

        mitsuba_modules()[1].set_thread_count(1)
    model, inputs, obs, init, meshes = _load(folder, quick, batch)
    with torch.no_grad():  # the inference's part, not the post-optimisation's
        init = {**init, "features": model.net.features(inputs["image"])}
    cfg = postopt_config("paper", silhouette)
    cfg = replace(
        cfg, stages=1, steps=z["steps"], early_stop_rtol=0.0, offset_form=offset_form, reference=reference,
        silhouette_steps=z["sil_steps"], silhouette_resolution=z["sil_res"], flow_grad_dtype=grad_dtype,
    )  # fmt: skip
    # The decimated body is a per-run constant, built once like the evaluator does (train.eval.evaluate).
    proxy = body_proxy(model.body, cfg.silhouette_body_reduction) if silhouette else None

    def run(steps: int | None = None):
        c = cfg if steps is None else replace(cfg, steps=steps, silhouette_steps=min(1, cfg.silhouette_steps))
        return postoptimise(model, inputs, obs, c, init=init, object_meshes=meshes, body_proxy=proxy)

    return run


def _sequence_case(folder: str, quick, sequence: bool):
    """run(steps) for the frame-wise release recipe or the sequence version on ``batch`` frames of one image."""
    from dataclasses import fields, replace

    from train.eval.evaluate import postopt_config
    from train.eval.observations import Observations
    from train.eval.postopt import postoptimise
    from train.eval.sequence_postopt import SequencePostOptConfig, sequence_postoptimise

    z = _sizes(quick)
    model, inputs, obs, init, meshes = _load(folder, quick, z["batch"])
    rep = [0] * z["batch"]
    inputs, init = {k: v[rep] for k, v in inputs.items()}, {k: v[rep] for k, v in init.items()}
    obs = Observations(
        **{f.name: getattr(obs, f.name)[rep] for f in fields(obs) if getattr(obs, f.name) is not None}
    )
    with torch.no_grad():
        init = {**init, "features": model.net.features(inputs["image"])}
    seq_cfg = SequencePostOptConfig(stages=1, steps=z["steps"])
    frame_cfg = replace(postopt_config("release", False), stages=1, steps=z["steps"], early_stop_rtol=0.0)

    def run(steps: int | None = None):
        n = z["steps"] if steps is None else steps
        if sequence:
            return sequence_postoptimise(model, inputs, obs, replace(seq_cfg, steps=n), object_meshes=meshes,
                                         init=init)  # fmt: skip
        return postoptimise(model, inputs, obs, replace(frame_cfg, steps=n), init=init)

    return run


def _floor_case(folder: str, quick):
    """``steps`` forward + backward passes of the body model alone (the mesh and the anchors) at the batch."""
    from hoi.body.evaluate import evaluate_body

    z = _sizes(quick)
    model, _, _, init, _ = _load(folder, quick, z["batch"])
    theta = init["theta"].clone().requires_grad_(True)

    def step():
        ev = evaluate_body(model.body, theta, init["shape"], model.latent_body_anchor_indices)
        (ev.vertices.square().mean() + ev.anchors.square().mean()).backward()

    def run(steps: int | None = None):
        for _ in range(z["steps"] if steps is None else steps):
            step()

    return run


def case_rounds(folder: str, quick, threads: int = 1) -> dict:
    """Every timed case, interleaved ``repeats`` times in this process; the best CPU and wall time of each."""
    torch.set_num_threads(threads)
    z = _sizes(quick)
    B = z["batch"]
    cases = {
        "floor": _floor_case(folder, quick),
        "b32": _postopt_case(folder, quick, B, "factored", False),
        "b32_f32": _postopt_case(folder, quick, B, "factored", False, grad_dtype="float32"),
        "b1": _postopt_case(folder, quick, 1, "factored", False),
        "dense": _postopt_case(folder, quick, 1, "dense_l1", False, reference=True),
        "sil": _postopt_case(folder, quick, B, "factored", True),
        "framewise": _sequence_case(folder, quick, sequence=False),
        "sequence": _sequence_case(folder, quick, sequence=True),
    }
    for run in cases.values():  # warm-up: allocator, lazy imports, the renderer's first scene
        run(2)
    best = {name: [float("inf"), float("inf")] for name in cases}
    last: dict = {}
    for _ in range(z["repeats"]):
        for name, run in cases.items():
            out = []
            cpu, wall = _timed(lambda: out.append(run()))  # noqa: B023
            best[name] = [min(best[name][0], cpu), min(best[name][1], wall)]
            last[name] = out[0]
    batch = {"floor": B, "b32": B, "b32_f32": B, "b1": 1, "dense": 1, "sil": B, "framewise": B, "sequence": B}
    res = {}
    for name in cases:
        entry = {"s_per_image": best[name][0] / batch[name], "wall_s_per_image": best[name][1] / batch[name]}
        entry.update(batch=batch[name], steps=z["steps"])
        if last[name] is not None:
            entry["steps"] = last[name].steps
            entry["silhouette_s_per_image"] = last[name].seconds_silhouette / batch[name]
        res[name] = entry
    return res


def case_prepare_per_frame(folder: str, views: int, repeats: int = 3) -> dict:
    """Seconds per (frame, camera) of ``invoke prepare`` (:func:`render.prepare.render_view` and its two files)
    at BEHAVE's half resolution, 1024 × 768, against one bare pyrender segmentation pass of the same object
    (the unit of work), interleaved view by view, wall time (the GL rasteriser runs its own threads), best of
    ``repeats``. The object: a 1,280-face sphere-like template, 2.5 m away, turned a little per view."""
    from types import SimpleNamespace

    import pyrender
    import trimesh

    from render.prepare import PreparedView, render_view, template_layer, write_view
    from render.raster import RasterRenderer

    tpl = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    tpl.vertices[:, 1] *= 1.6  # not a sphere: the coordinates change with the turn
    layer = template_layer(tpl)
    K = np.array([[979.8, 0.0, 1018.9], [0.0, 979.8, 779.5], [0.0, 0.0, 1.0]])
    anns = []
    for i in range(views):
        R = trimesh.transformations.rotation_matrix(0.2 * i, [0.3, 1.0, 0.1])[:3, :3]
        t = np.array([0.1 * np.sin(i), 0.05, 2.5])
        anns.append(SimpleNamespace(K=K, image_size=(2048, 1536), object_in_camera=lambda R=R, t=t: (R, t)))
    ours, raw = [], []
    with RasterRenderer(width=1024, height=768, shadows=False) as renderer:
        gl = renderer._gl  # the same GL context (as bench.cases_raster's raw passes use it)
        for rep in range(repeats):
            for i, ann in enumerate(anns):
                t0 = time.perf_counter()
                mask, record = render_view(renderer, ann, layer)
                view = PreparedView(
                    ann, Path(folder, f"{rep}_{i}.jpg"), Path(folder, f"{rep}_{i}.pkl"), None, None
                )
                write_view(view, mask, record)
                ours.append((rep, time.perf_counter() - t0))
                R, t = ann.object_in_camera()
                scene = pyrender.Scene(bg_color=(0, 0, 0, 0))
                node = scene.add(
                    pyrender.Mesh.from_trimesh(trimesh.Trimesh(tpl.vertices @ R.T + t, tpl.faces))
                )
                cam = pyrender.IntrinsicsCamera(
                    fx=K[0, 0] / 2, fy=K[1, 1] / 2, cx=K[0, 2] / 2, cy=K[1, 2] / 2
                )
                scene.add(cam, pose=np.diag([1.0, -1.0, -1.0, 1.0]))
                t0 = time.perf_counter()
                gl.render(scene, flags=pyrender.RenderFlags.SEG, seg_node_map={node: (0, 255, 0)})
                raw.append((rep, time.perf_counter() - t0))
    best = lambda rows: min(sum(s for r, s in rows if r == rep) for rep in range(repeats)) / views  # noqa: E731
    ours_s, raw_s = best(ours), best(raw)
    return {
        "ours_s": ours_s,
        "s_per_view": ours_s,
        "raw_pass_s": raw_s,
        "raw_passes": ours_s / raw_s,
        "views": views,
    }


def run_evaluate(quick: bool = False, mode: str | None = None) -> dict:
    """All evaluate cases; returns {case: entry} in the core suite's shape. ``mode`` (quick, medium, full)
    overrides ``quick``."""
    mode = mode or ("quick" if quick else "full")
    z = _sizes(mode)
    B = z["batch"]
    load = machine_load()
    with tempfile.TemporaryDirectory(prefix="bench-evaluate-") as tmp:
        prep = run_isolated("bench.evaluate:case_prepare", tmp, mode)
        r = run_isolated("bench.evaluate:case_rounds", tmp, mode)
        views = run_isolated("bench.evaluate:case_prepare_per_frame", tmp, 8 if mode == "quick" else 48)
    load_after = machine_load()
    floor, b32, b32_f32, b1, dense, sil = (r[k] for k in ("floor", "b32", "b32_f32", "b1", "dense", "sil"))
    framewise, sequence = r["framewise"], r["sequence"]
    from train.eval.postopt import PostOptConfig, flow_grad_dtype

    grad = str(flow_grad_dtype(PostOptConfig(), _device())).removeprefix("torch.")
    ours, ours_w = b32["s_per_image"], b32["wall_s_per_image"]
    note = (
        f"{mode}: {z['steps']} steps, batch {B}, {z['backbone']}, device "
        f"{os.environ.get('BENCH_DEVICE', 'cpu')}, 1 thread, CPU time (wall in *_wall), best of "
        f"{z['repeats']} interleaved; 1-min load {load:.1f} before, {load_after:.1f} after, on "
        f"{os.cpu_count()} CPUs; prepared in {prep['prepare_s']:.0f} s"
    )
    return {
        "postopt_paper_b32": {
            **b32, "ours_s": ours, "floor_s": floor["s_per_image"],
            "floor_ratio": ours / floor["s_per_image"],
            "floor_ratio_wall": ours_w / floor["wall_s_per_image"], "note": note,
            "flow_grad_dtype": grad, "float32_grad_s_per_image": b32_f32["s_per_image"],
        },
        "postopt_paper_b1": {
            **b1, "ours_s": b1["s_per_image"], "speedup": b1["s_per_image"] / ours,
            "speedup_wall": b1["wall_s_per_image"] / ours_w,
        },
        "postopt_dense_baseline": {
            **dense, "baseline_s": dense["s_per_image"], "ours_s": ours,
            "speedup": dense["s_per_image"] / ours, "speedup_wall": dense["wall_s_per_image"] / ours_w,
            "speedup_float32_grad": dense["s_per_image"] / b32_f32["s_per_image"],
        },
        "postopt_paper_sil_b32": {
            **sil, "ours_s": sil["s_per_image"], "sil_ratio": sil["s_per_image"] / ours,
            "sil_ratio_wall": sil["wall_s_per_image"] / ours_w,
            "silhouette_res": z["sil_res"], "silhouette_steps": z["sil_steps"],
        },
        "sequence_postopt": {
            **sequence, "ours_s": sequence["s_per_image"], "framewise_s": framewise["s_per_image"],
            "framewise_ratio": sequence["s_per_image"] / framewise["s_per_image"],
            "framewise_ratio_wall": sequence["wall_s_per_image"] / framewise["wall_s_per_image"],
            "note": "the sequence version against the frame-wise release recipe, the same frames and steps",
        },
        "prepare_per_frame": {
            **views, "note": "invoke prepare, one (frame, camera) at 1024 × 768 with its two files, against one "
            "bare segmentation pass (raw_passes: goal ≤ 2); wall time, best of 3 interleaved",
        },
    }  # fmt: skip


if __name__ == "__main__":
    import json
    import sys

    mode = next((m for m in ("quick", "medium", "full") if f"--{m}" in sys.argv), "full")
    print(json.dumps(run_evaluate(mode=mode), indent=2))
