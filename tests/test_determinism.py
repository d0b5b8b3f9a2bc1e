"""Renders are bit-exact: the same config gives the same bytes, colour included, while the CPU is loaded.

The raster renderer once bound the point lights to the shader's light slots in the iteration order of
pyrender's address-hashed node sets, so the order (hence the float summation order of the lights, hence
the last bit of some pixels) changed with the heap layout, which changes with thread timing under load.
The dataset test renders scenes with three point lights (six possible orders) on 24 views with one and
with two workers under load, and compares every file, colour included; on the old code it failed in 1 of
3 runs (a one-level flip is rare per view). The heap-layout test makes the same bug fail every time
(9 of 9 runs on the old code): it shifts the heap between re-renders of one scene with eight lights.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from hoi.config import load_config
from render.config import RenderConfig
from render.pipeline import render_dataset
from render.raster import RasterRenderer
from render.scene import Camera, Light, MeshLayer, Scene, look_at

SETTINGS = [
    "instances=3",
    "views=8",
    "resolution=[256,192]",
    "seed=5",
    "contact_sheet=false",
    "appearance.n_point_lights=[3,3]",
]


def _files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.name.startswith("config")
    }


@pytest.fixture
def busy_cpu():
    """A helper process spinning on one core for the duration of the test."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_renders_under_load_are_byte_identical(busy_cpu, tmp_path):
    runs = []
    for name, workers in (("a", 1), ("b", 2)):
        out = tmp_path / name
        cfg = load_config(RenderConfig, None, [f"out={out}", f"workers={workers}", *SETTINGS])
        summary = render_dataset(cfg, progress=False)
        assert busy_cpu.poll() is None, "the load helper died: the test would not be under load"
        runs.append(_files(out))
    a, b = runs
    colour = [k for k in a if k.endswith("_color.jpg")]
    assert len(colour) == summary["views"] >= 24
    assert a.keys() == b.keys()
    assert [k for k in colour if a[k] != b[k]] == []
    assert [k for k in a if a[k] != b[k]] == []


class _Blob:
    """Node-sized garbage: allocating a few of these moves where pyrender's next nodes land in memory."""

    def __init__(self, k: int):
        self.k = k


def test_raster_colour_does_not_depend_on_the_heap_layout():
    """One scene with 4 directional and 4 point lights, rendered again after shifting the heap each time.

    Address-hashed node sets gave the lights a different shader order for different heap layouts; at this
    size a different order changes a few pixels by one level in practically every render.
    """
    W, H = 640, 480
    K = np.array([[560.0, 0.0, 319.5], [0.0, 560.0, 239.5], [0.0, 0.0, 1.0]])
    R, t = look_at(np.array([0.4, 1.6, 2.6]), np.array([0.0, 0.4, 0.0]))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    person = MeshLayer(
        "person", ball.vertices + [0.0, 0.8, 0.0], ball.faces, np.full((len(ball.vertices), 3), 0.6)
    )
    box = trimesh.creation.box((0.5, 0.4, 0.5))
    obj = MeshLayer("object", box.vertices + [0.5, 0.2, 0.3], box.faces, np.full((8, 3), 0.4), box.vertices)
    rng = np.random.default_rng(0)
    lights = tuple(
        Light(
            "directional",
            tuple(rng.uniform(0.5, 1.0, 3)),
            float(rng.uniform(0.3, 1.0)),
            direction=(x, -1.0, z),
        )
        for x, z in rng.uniform(-1, 1, (4, 2))
    ) + tuple(
        Light("point", tuple(rng.uniform(0.5, 1.0, 3)), float(rng.uniform(5, 20)), position=(x, 2.0, z))
        for x, z in rng.uniform(-2, 2, (4, 2))
    )
    scene = Scene(Camera(K, R, t, W, H), person, obj, lights, floor_y=0.0, ambient=(0.1, 0.1, 0.1))
    keep = []
    with RasterRenderer(width=W, height=H) as renderer:
        first = renderer.render(scene).color
        changed = []
        for k in range(10):
            keep.append([_Blob(k) for _ in range(k + 1)])
            changed.append(int((renderer.render(scene).color != first).any(-1).sum()))
    assert changed == [0] * 10, f"pixels changed per re-render: {changed}"


def test_path_tracer_renders_on_one_drjit_thread(monkeypatch):
    """The mechanism of the path tracer's determinism: every Mitsuba render of a view runs on one Dr.Jit
    thread (several threads accumulate a pixel's samples with atomic adds in a varying order), and the
    caller's thread count is restored afterwards."""
    from test_pathtrace import _scene

    from render.mitsuba_util import mitsuba_modules
    from render.pathtrace import PathTracer

    mi, dr = mitsuba_modules()
    seen = []
    real = mi.render

    def spy(*args, **kwargs):
        seen.append(dr.thread_count())
        return real(*args, **kwargs)

    monkeypatch.setattr(mi, "render", spy)
    before = dr.thread_count()
    dr.set_thread_count(2)
    try:
        PathTracer(spp=2, max_depth=2, seed=3).render(_scene())
        assert seen and set(seen) == {1}
        assert dr.thread_count() == 2
    finally:
        dr.set_thread_count(before)


def test_path_traced_colour_under_load_is_byte_identical(busy_cpu, tmp_path):
    """The demo's training view 000006/k00 (512×384, 16 spp, the captured rig): with Dr.Jit's default
    threads and another process loading the CPU its colour came out in one of two versions (113 pixels a few
    levels apart; 1 run in 3 measured). Three renders under load must give the same bytes."""
    from train.demo.config import load_demo_config
    from train.demo.stages import render_config

    cfg = load_demo_config()
    digests = set()
    for i in range(3):
        rc = replace(render_config(cfg, "captured_train"), out=tmp_path / f"r{i}", first_instance=6,
                     instances=1, workers=1, contact_sheet=False)  # fmt: skip
        render_dataset(rc, progress=False)
        assert busy_cpu.poll() is None, "the load helper died: the test would not be under load"
        digests.add((tmp_path / f"r{i}" / "000006" / "k00_color.jpg").read_bytes())
    assert len(digests) == 1


def test_silhouette_loss_and_gradients_are_the_same_bytes_under_load(busy_cpu):
    """The differentiable silhouette (render.silhouette) gives byte-identical losses, images and vertex
    gradients from run to run with a busy process beside it, and its Mitsuba calls run on one Dr.Jit thread
    (the process's count restored)."""
    import numpy as np
    import torch
    import trimesh

    from render.mitsuba_util import mitsuba_modules
    from render.silhouette import SilhouetteConfig, SilhouetteRenderer

    mi, dr = mitsuba_modules()
    person = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    box = trimesh.creation.box((0.3, 0.3, 0.3))
    vp = torch.tensor(np.asarray(person.vertices)[None] + [0.0, 0.0, 3.0], dtype=torch.float32)
    vo = torch.tensor(np.asarray(box.vertices)[None] + [0.35, 0.1, 2.6], dtype=torch.float32)
    K = torch.tensor([[120.0, 0.0, 47.5], [0.0, 120.0, 47.5], [0.0, 0.0, 1.0]])
    target = torch.zeros(1, 2, 96, 96)
    target[:, 0, 30:70, 25:65] = 1.0
    cfg = SilhouetteConfig(width=96, height=96, spp=8, spp_grad=2, integrator="prb_projective")
    before = dr.thread_count()
    dr.set_thread_count(2)
    seen = []
    real = mi.render

    def spy(*args, **kwargs):
        seen.append(dr.thread_count())
        return real(*args, **kwargs)

    try:
        runs = []
        for _ in range(3):
            a, b = vp.clone().requires_grad_(True), vo.clone().requires_grad_(True)
            renderer = SilhouetteRenderer(person.faces, box.faces, cfg)
            mi.render = spy
            try:
                loss, img = renderer.mse(a, b, K, torch.eye(3), torch.zeros(3), target, seed=5)
                loss.sum().backward()
            finally:
                mi.render = real
            runs.append((loss.detach().numpy().tobytes(), img.numpy().tobytes(), a.grad.numpy().tobytes(),
                         b.grad.numpy().tobytes()))  # fmt: skip
        assert dr.thread_count() == 2 and seen and set(seen) == {1}
    finally:
        dr.set_thread_count(before)
    assert runs[0] == runs[1] == runs[2]
    assert np.abs(np.frombuffer(runs[0][2], np.float32)).max() > 0  # a real gradient, not all zeros


def _digest_weights(checkpoint: Path) -> bytes:
    import hashlib

    import torch

    from train.fit.checkpoints import load_checkpoint

    state = load_checkpoint(checkpoint)["model"]
    h = hashlib.sha256()
    for name in sorted(state):
        h.update(
            name.encode() + state[name].detach().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
        )
    return h.digest()


# ~30 s on a free 2-core machine: renders a tiny set and trains it three times
def test_mixed_training_on_single_threaded_workers_is_the_same_bytes_under_load(busy_cpu, tmp_path):
    """StackFLOW trained on a real + augmented mix (the demo's augmented model) on hoi.jobs.processes' one-thread
    processes, two side by side with a busy process beside them, gives bit-identical weights; so does a
    third run alone. (With two intra-op threads the demo's augmented model once parted at step 555.)"""
    from conftest import render_tiny_training_set

    from hoi.jobs.processes import run_jobs
    from train.fit.checkpoints import load_checkpoint
    from train.fit.run import train_main

    data, latent = render_tiny_training_set(tmp_path, views=3)
    config = Path(__file__).parent.parent / "configs" / "train" / "cpu_tiny.yaml"
    shutil.copytree(data, tmp_path / "augmented")  # one folder under both roles is refused
    sources = [f"real=suite:{data}", f"augmented=suite:{tmp_path / 'augmented'}"]
    overrides = [
        f"latent={latent}",
        "data.test_fraction=0.0",
        "data.aug_ratio=0.5",
        "trainer.max_steps=6",
        "trainer.max_epochs=100",
        "trainer.drop_lr_at=null",
        "trainer.val_every=0",
    ]
    job = lambda name: (train_main, (config, sources, tmp_path / name, False, overrides))  # noqa: E731
    runs = run_jobs({"a": job("a"), "b": job("b")})
    assert busy_cpu.poll() is None, "the load helper died: the test would not be under load"
    runs |= run_jobs({"c": job("c")})
    assert {r["threads"] for r in runs.values()} == {1}
    assert {r["result"].global_step for r in runs.values()} == {6}
    mix = json.loads(load_checkpoint(tmp_path / "a" / "checkpoints" / "last.pt")["mix"])
    assert mix["train"]["rule"] == "replace", mix  # really the real + augmented mix
    assert len({_digest_weights(tmp_path / n / "checkpoints" / "last.pt") for n in "abc"}) == 1
