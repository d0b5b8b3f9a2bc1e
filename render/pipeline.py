"""``invoke render``: HOI instances → free-viewport views → files, resumable and shardable.

Stages, per instance (Kubric's scene → render → write):

1. **instance**: from the source (synthetic generator, BEHAVE / InterCap annotations, or a dataset
   this suite wrote);
2. **scene**: body and object meshes in the y-up world, appearance (clothes, material, lights,
   floor, background), ``views`` sampled cameras;
3. **render**: the raster (pyrender) or path-traced (Mitsuba) renderer, same output contract; views
   under the visible-ratio threshold are redrawn;
4. **write**: every file into a hidden temporary folder, renamed into place when the instance is
   complete, then one line appended to ``manifest.jsonl``.

Every random choice comes from a generator seeded by (seed, instance id[, view]), so shards, worker
counts and resumes give the same bytes. A re-run skips instances already in the manifest.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from hoi.instance import HOIInstance, sample_seed
from hoi.io.atomic import atomic_write_json, atomic_write_text, fsync_path
from hoi.objects import ObjectTemplate, load_object_mesh, make_default_object
from hoi.rotations import matrix_to_axis_angle
from render.appearance import (
    AppearanceConfig,
    BackgroundFolder,
    body_vertex_colors,
    object_material,
    procedural_background,
    sample_ambient,
    sample_lights,
)
from render.cameras import ViewSamplerConfig, kinect_intrinsics, sample_views
from render.scene import Camera, MeshLayer, RenderOutput, Scene
from render.synthetic import SyntheticConfig

__all__ = ["RenderConfig", "merge_manifests", "render_dataset"]

MANIFEST = "manifest.jsonl"


@dataclass(frozen=True)
class RenderConfig:
    """Everything ``invoke render`` needs; saved as ``config.yaml`` in the output folder."""

    source: Literal["synthetic", "behave", "intercap", "dataset"] = "synthetic"
    out: Path = Path("out/render")
    root: Path | None = None  # dataset root (behave / intercap / dataset sources)
    split: str | None = None  # behave: 'train' / 'test' / None (all)
    body: Literal["anny", "smplh", "smplx"] = "anny"
    body_model_dir: Path | None = None
    gender: Literal["neutral", "male", "female"] | None = None  # None: male SMPL-H, neutral SMPL-X (spec §1)
    instances: int = 8
    views: int = 12  # paper: 12 virtual views per instance
    renderer: Literal["raster", "pathtrace"] = "raster"
    resolution: tuple[int, int] = (512, 384)  # W, H; Kinect aspect (2048×1536 scaled)
    workers: int = 1
    shard: tuple[int, int] = (0, 1)  # I, N
    seed: int = 0
    visibility_filter: bool = True
    min_visible_ratio: float = 0.3
    view_redraws: int = 5
    layout: Literal["suite", "official", "both"] = "suite"
    color_format: Literal["jpg", "png"] = "jpg"
    exr_compression: Literal["zip", "rle", "piz", "none"] = "rle"  # lossless either way
    background_dir: Path | None = None
    floor: bool = True
    pathtrace_spp: int = 64
    contact_sheet: bool = True
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    cameras: ViewSamplerConfig = field(default_factory=ViewSamplerConfig)
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)


# --- per-process state (built once per worker) ---------------------------------------------------------


class _Worker:
    """Body model, source, renderer and templates of one process."""

    def __init__(self, cfg: RenderConfig):
        from render.sources import build_source

        # One thread: float reductions then run in one order, so any worker count gives the same bytes.
        torch.set_num_threads(1)
        self.cfg = cfg
        self.body = _body(cfg)
        self.source = build_source(
            cfg.source,
            body=self.body,
            root=cfg.root,
            count=cfg.instances,
            seed=cfg.seed,
            synthetic_cfg=cfg.synthetic,
            split=cfg.split,
        )
        self.backgrounds = BackgroundFolder(cfg.background_dir) if cfg.background_dir else None
        self.templates: dict[str, ObjectTemplate] = {}
        self.scene_log: list[Scene] | None = None  # benchmarks set a list to record every rendered scene
        # Two helper threads overlap the renderer: one draws the next views, one annotates and writes.
        self.prep = ThreadPoolExecutor(max_workers=1, thread_name_prefix="render-prep")
        self.writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="render-writer")
        W, H = cfg.resolution
        self.K = kinect_intrinsics(W, H)
        if cfg.renderer == "raster":
            from render.raster import RasterRenderer

            self.renderer = RasterRenderer(width=W, height=H)
        else:
            from render.pathtrace import PathTracer

            self.renderer = PathTracer(spp=cfg.pathtrace_spp, seed=cfg.seed % (2**31))

    def template(self, name: str) -> ObjectTemplate:
        if name not in self.templates:
            if self.cfg.source in ("behave", "intercap"):
                ann = self.source.anns[next(k for k, a in self.source.anns.items() if a.object_name == name)]
                self.templates[name] = load_object_mesh(ann.object_template, name=name)
            else:
                self.templates[name] = make_default_object(name)
        return self.templates[name]

    # --- stage 2: scene ----------------------------------------------------------------------------

    def meshes(
        self, inst: HOIInstance
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, ObjectTemplate]:
        """World-frame body vertices (V, 3), body joints (22, 3), BODY_25 keypoints (25, 3), object
        vertices (Vo, 3), and the object template."""
        from hoi.body import body25

        body = self.body
        shape = torch.tensor(inst.shape[None], dtype=body.dtype)  # copies: inst arrays may be read-only
        j0 = body.rest_pelvis(shape)[0].double().numpy()
        with torch.no_grad():
            out = body(
                torch.tensor(inst.pose[None], dtype=body.dtype),
                shape,
                torch.as_tensor((inst.t_hoi - j0)[None], dtype=body.dtype),
            )
            kp25 = body25(body, out)[0].double().numpy()
        tpl = self.template(inst.object_name)
        R_obj, t_obj = inst.object_pose()
        return (
            out.vertices[0].double().numpy(),
            out.joints[0].double().numpy(),
            kp25,
            tpl.vertices @ R_obj.T + t_obj,
            tpl,
        )

    # --- one view's camera and background ------------------------------------------------------------

    def _draw_camera_and_background(
        self, points: np.ndarray, rng: np.random.Generator
    ) -> tuple[Camera, np.ndarray]:
        W, H = self.cfg.resolution
        cam = sample_views(points, 1, self.K, W, H, self.cfg.cameras, rng)[0]
        bg = self.backgrounds.sample(W, H, rng) if self.backgrounds else procedural_background(W, H, rng)
        return cam, bg

    def _draw_view(
        self, key: str, v: int, points: np.ndarray
    ) -> tuple[np.random.Generator, Camera, np.ndarray]:
        """The first draw of view ``v``, and its generator (for redraws)."""
        rng = np.random.default_rng(sample_seed(self.cfg.seed, "view", key, v))
        return (rng, *self._draw_camera_and_background(points, rng))

    # --- one instance: scene → render → write ----------------------------------------------------------

    def run(self, key: str, out_dir: Path) -> dict:
        cfg = self.cfg
        inst, report = self.source.instance(key)
        verts, joints, kp25, obj_verts, tpl = self.meshes(inst)
        rng = np.random.default_rng(sample_seed(cfg.seed, "appearance", key))
        person = MeshLayer(
            "person",
            verts,
            self.body.faces.numpy(),
            vertex_colors=body_vertex_colors(
                self.body.parts.numpy(), rng, vertices=verts, cfg=cfg.appearance
            ),
        )
        color, roughness, metallic = object_material(rng, cfg.appearance)
        obj = MeshLayer(
            "object",
            obj_verts,
            tpl.faces,
            vertex_colors=np.tile(color, (len(obj_verts), 1)),
            template_vertices=tpl.vertices,
            roughness=roughness,
            metallic=metallic,
        )
        centre = np.concatenate([verts, obj_verts]).mean(axis=0)
        lights = sample_lights(rng, centre, cfg.appearance)
        ambient = sample_ambient(rng, cfg.appearance)
        # The frame test and the fill of a view depend only on the convex hull: ~100× fewer points.
        import trimesh

        points = trimesh.convex.convex_hull(np.concatenate([verts, obj_verts])).vertices

        tmp = out_dir / f".{key}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        views, dropped, ratios, pending = [], 0, [], []
        # Each view's first camera and background are drawn ahead, on the prep thread, while the previous
        # view renders. Redraws continue the same generator, so the draws are the same as in sequence.
        ahead = {v: self.prep.submit(self._draw_view, key, v, points) for v in range(min(2, cfg.views))}
        try:
            for v in range(cfg.views):
                vrng, cam, bg = ahead.pop(v).result()
                if v + 2 < cfg.views:
                    ahead[v + 2] = self.prep.submit(self._draw_view, key, v + 2, points)
                for attempt in range(cfg.view_redraws + 1):
                    if attempt:
                        cam, bg = self._draw_camera_and_background(points, vrng)
                    scene = Scene(
                        camera=cam,
                        person=person,
                        object=obj,
                        lights=lights,
                        ambient=ambient,
                        floor_y=0.0 if cfg.floor else None,
                        background=bg,
                    )
                    result = self.renderer.render(scene)
                    if self.scene_log is not None:
                        self.scene_log.append(scene)
                    if not cfg.visibility_filter or result.visible_ratio >= cfg.min_visible_ratio:
                        break
                else:
                    dropped += 1
                    continue
                ratios.append(result.visible_ratio)
                name = f"k{len(views):02d}"
                # Annotation, encoding and writing overlap the next view's rendering (cv2 / OpenEXR release the GIL).
                seed = sample_seed(cfg.seed, "view", key, v)
                args = (tmp, name, cfg, inst, cam, result, joints, kp25, seed)
                pending.append(self.writer.submit(_annotate_and_write, *args))
                views.append(name)
        finally:  # no helper job may outlive this call on this folder (a retry would race with it)
            for job in ahead.values():
                job.cancel()
            wait([*pending, *ahead.values()])
        for job in pending:
            job.result()  # re-raises a failed write before the instance is published
        atomic_write_json(
            tmp / "instance.json", {"instance": inst.to_json(), "gates": report, "views": views}
        )
        # The views' files are flushed by the writer thread; instance.json flushes the folder. One rename
        # publishes it: a reader (or a resume) sees either no instance or a complete one.
        final = out_dir / key
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        fsync_path(out_dir)
        if cfg.layout in ("official", "both"):
            write_official(out_dir, final, inst, views)
        return {
            "instance_id": key,
            "views": len(views),
            "dropped": dropped,
            "object": inst.object_name,
            "interaction": inst.interaction,
            "visible_ratio_mean": float(np.mean(ratios)) if ratios else 0.0,
        }


# --- per-view outputs -------------------------------------------------------------------------------------


def _bbox(mask: np.ndarray) -> list[int] | None:
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())] if len(xs) else None


def view_params(
    inst: HOIInstance, cam: Camera, out: RenderOutput, joints: np.ndarray, kp25: np.ndarray, *, seed: int
) -> dict:
    """``params.json`` of one view: the instance in the camera frame plus 2-D annotations."""
    ci = inst.in_frame(cam.R_wc, cam.t_wc)
    R_obj, t_obj = ci.object_pose()
    j2d, _ = cam.project(joints)
    k2d, _ = cam.project(kp25)
    person_box, object_box = _bbox(out.person_mask), _bbox(out.object_mask_full)
    union = None
    if person_box and object_box:
        union = [
            min(person_box[0], object_box[0]),
            min(person_box[1], object_box[1]),
            max(person_box[2], object_box[2]),
            max(person_box[3], object_box[3]),
        ]
    return {
        "format_version": 1,
        "body_model": inst.body_model,
        "shape": inst.shape.tolist(),
        "pose_rotmat": ci.pose.tolist(),  # (22, 3, 3): [0] global orientation in the camera frame
        "pose_axis_angle": matrix_to_axis_angle(torch.as_tensor(ci.pose)).tolist(),
        "t_hoi": ci.t_hoi.tolist(),  # camera-frame pelvis, metres
        "gender": inst.gender,
        "camera": {
            "K": cam.K.tolist(),
            "R_wc": cam.R_wc.tolist(),
            "t_wc": cam.t_wc.tolist(),
            "width": cam.width,
            "height": cam.height,
        },
        "object": {
            "name": inst.object_name,
            "R": R_obj.tolist(),
            "t": t_obj.tolist(),
            "R_rel": inst.R_rel.tolist(),
            "t_rel": inst.t_rel.tolist(),
        },
        "joints_2d": j2d.tolist(),  # (22, 2) SMPL-order body joints, pixels
        "body25_2d": k2d.tolist(),  # (25, 2) OpenPose BODY_25, pixels
        "boxes": {"person": person_box, "object": object_box, "hoi": union},
        "visible_ratio": out.visible_ratio,
        "instance_id": inst.instance_id,
        "interaction": inst.interaction,
        "seed": seed,
    }


def instance_from_params(params: dict, *, where: str = "params.json") -> HOIInstance:
    """The camera-frame instance stored in a view's ``params.json``."""
    obj = params["object"]
    return HOIInstance.from_json(
        {
            "instance_id": params["instance_id"],
            "body_model": params["body_model"],
            "shape": params["shape"],
            "pose": params["pose_rotmat"],
            "t_hoi": params["t_hoi"],
            "object_name": obj["name"],
            "R_rel": obj["R_rel"],
            "t_rel": obj["t_rel"],
            "gender": params.get("gender", "neutral"),
            "interaction": params.get("interaction", ""),
            "seed": params.get("seed", 0),
        },
        where=where,
    )


def _annotate_and_write(
    folder: Path,
    name: str,
    cfg: RenderConfig,
    inst: HOIInstance,
    cam: Camera,
    out: RenderOutput,
    joints: np.ndarray,
    kp25: np.ndarray,
    seed: int,
) -> None:
    """:func:`view_params` then :func:`write_view`: both run on the writer thread."""
    write_view(folder, name, out, view_params(inst, cam, out, joints, kp25, seed=seed), cfg)


def write_view(folder: Path, name: str, out: RenderOutput, params: dict, cfg: RenderConfig) -> None:
    """One view's files into the instance's temporary folder, each flushed to disk before returning."""
    from render.exr import write_exr
    from render.images import write_image, write_mask

    paths = {
        "color": folder / f"{name}_color.{cfg.color_format}",
        "person": folder / f"{name}_person_mask.png",
        "object": folder / f"{name}_object_mask.png",
        "object_full": folder / f"{name}_object_mask_full.png",
        "depth": folder / f"{name}_depth.exr",
        "coords": folder / f"{name}_object_coords.exr",
        "params": folder / f"{name}_params.json",
    }
    # Written in place (the folder is private and published by one rename) and flushed below, so the
    # folder is flushed once (by instance.json) rather than once per file.
    kw = {"atomic": False, "fsync": False}
    write_image(paths["color"], out.color, **kw)
    write_mask(paths["person"], out.person_mask, **kw)
    write_mask(paths["object"], out.object_mask, **kw)
    write_mask(paths["object_full"], out.object_mask_full, **kw)
    exr = {"compression": cfg.exr_compression, **kw}
    write_exr(paths["depth"], out.depth.astype(np.float32), **exr)
    write_exr(paths["coords"], out.object_coords.astype(np.float32), **exr)
    # Compact: the indenting encoder is pure Python and costs ~10x the C one, per view.
    paths["params"].write_text(json.dumps(params, allow_nan=False) + "\n")
    for path in paths.values():
        fsync_path(path)


def write_official(out_dir: Path, folder: Path, inst: HOIInstance, views: list[str]) -> None:
    """Mirror into StackFLOW's augmented layout (spec §10): rendered_images/<seq>/<frame>/<avatar>/k??_*.

    ``smplh_params.pose`` is 24×3 axis-angle (22 joints + 2 zero hand joints) and ``transl`` follows
    smplx semantics in the render camera. For a non-SMPL-H body, ``betas`` holds that model's shape
    vector and ``body_model`` says which.
    """
    import cv2

    seq = (
        f"Synthetic_{inst.object_name}_{inst.interaction or 'none'}"
        if inst.source == "synthetic"
        else inst.instance_id.rsplit("_", 2)[0]
    )
    frame = f"t{int(inst.instance_id) % 10000:04d}.000" if inst.instance_id.isdigit() else "t0000.000"
    target = out_dir / "rendered_images" / seq / frame / inst.body_model
    target.mkdir(parents=True, exist_ok=True)
    for name in views:
        params = json.loads((folder / f"{name}_params.json").read_text())
        pose = np.zeros((24, 3))
        pose[:22] = np.asarray(params["pose_axis_angle"])
        obj = params["object"]
        # pelvis = J0 + transl, so transl = t_hoi − J0; J0 is in instance.json of the suite layout.
        official = {
            "smplh_params": {
                "betas": params["shape"],
                "pose": pose.reshape(-1).tolist(),
                "transl": params["t_hoi"],
            },
            "object_RT": {"R": obj["R"], "T": obj["t"]},
            "body_model": params["body_model"],
            "transl_is_pelvis": True,
        }
        atomic_write_json(target / f"{name}_params.json", official)
        color = cv2.imread(str(next(folder.glob(f"{name}_color.*"))))
        cv2.imwrite(str(target / f".{name}_hoi_color.tmp.jpg"), color)
        os.replace(target / f".{name}_hoi_color.tmp.jpg", target / f"{name}_hoi_color.jpg")
        for src, dst in (("person_mask", "person_mask"), ("object_mask_full", "object_mask")):
            m = cv2.imread(str(folder / f"{name}_{src}.png"), cv2.IMREAD_GRAYSCALE)
            cv2.imwrite(str(target / f".{name}_{dst}.tmp.jpg"), m)
            os.replace(target / f".{name}_{dst}.tmp.jpg", target / f"{name}_{dst}.jpg")


# --- the run ---------------------------------------------------------------------------------------------------


_WORKER: _Worker | None = None


def _init_worker(cfg: RenderConfig) -> None:
    global _WORKER
    _WORKER = _Worker(cfg)


def _run_one(args: tuple[str, str]) -> dict:
    key, out_dir = args
    return _WORKER.run(key, Path(out_dir))


def read_manifest(path: Path) -> list[dict]:
    """Manifest entries; a torn last line (a kill mid-append) is dropped."""
    if not path.is_file():
        return []
    entries = []
    lines = path.read_text().splitlines()
    for n, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:
            if n != len(lines) - 1:
                raise ValueError(f"{path}:{n + 1}: corrupt manifest line") from None
    return entries


def _append(path: Path, entry: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(entry, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def render_dataset(cfg: RenderConfig, *, progress: bool = True) -> dict:
    """Render (or resume) the dataset; returns the summary."""
    from hoi.config import save_config

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    # Shards share the folder: each keeps its own config and manifest, and touches only its own keys.
    suffix = "" if cfg.shard[1] == 1 else f".shard{cfg.shard[0]:03d}-of-{cfg.shard[1]:03d}"
    save_config(cfg, out / f"config{suffix}.yaml")
    manifest = out / (MANIFEST if not suffix else f"manifest{suffix}.jsonl")
    finished = read_manifest(manifest)
    done = {e["instance_id"] for e in finished}
    if manifest.is_file():  # rewrite without a torn line before appending
        atomic_write_text(manifest, "".join(json.dumps(e, sort_keys=True) + "\n" for e in finished))

    from render.sources import iter_shard

    t0 = time.perf_counter()
    worker = _Worker(cfg) if cfg.workers <= 1 else None
    keys = (worker.source if worker else _probe_source(cfg)).keys()
    # A killed run's unfinished `.{key}.tmp` is cleared by run() when it redoes that key; other shards'
    # temporary folders are theirs, maybe in progress.
    todo = [k for k in iter_shard(keys, cfg.shard) if k not in done]
    results: list[dict] = []
    from tqdm import tqdm

    bar = tqdm(total=len(todo), unit="inst", disable=not progress, desc=f"render {cfg.source}")
    images = 0

    def record(entry: dict) -> None:
        nonlocal images
        _append(manifest, entry)
        results.append(entry)
        images += entry["views"]
        bar.update(1)
        bar.set_postfix(img_s=f"{images / max(time.perf_counter() - t0, 1e-9):.2f}")

    if worker is not None:
        for key in todo:
            record(worker.run(key, out))
    elif todo:
        ctx = mp.get_context("spawn")  # EGL contexts do not survive fork
        with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg,)) as pool:
            for entry in pool.imap_unordered(_run_one, [(k, str(out)) for k in todo]):
                record(entry)
    bar.close()
    # Canonical order, so any worker count or resume gives the same manifest bytes.
    entries = sorted(read_manifest(manifest), key=lambda e: e["instance_id"])
    atomic_write_text(manifest, "".join(json.dumps(e, sort_keys=True) + "\n" for e in entries))
    elapsed = time.perf_counter() - t0
    summary = {
        "out": str(out),
        "instances": len(entries),
        "new_instances": len(results),
        "skipped": len(done),
        "views": sum(e["views"] for e in entries),
        "dropped_views": sum(e["dropped"] for e in entries),
        "seconds": elapsed,
        "images_per_s": images / elapsed if elapsed > 0 else 0.0,
        "objects": _counts(entries, "object"),
        "interactions": _counts(entries, "interaction"),
    }
    if cfg.contact_sheet and entries:
        summary["contact_sheet"] = str(write_contact_sheet(out, entries))
    return summary


def _probe_source(cfg: RenderConfig):
    from render.sources import build_source

    body = _body(cfg)
    return build_source(
        cfg.source,
        body=body,
        root=cfg.root,
        count=cfg.instances,
        seed=cfg.seed,
        synthetic_cfg=cfg.synthetic,
        split=cfg.split,
    )


def _body(cfg: RenderConfig):
    """The configured body model (StackFLOW's defaults: male SMPL-H, neutral SMPL-X)."""
    from hoi.body import build_body_model

    gender = cfg.gender or {"smplh": "male"}.get(cfg.body, "neutral")
    return build_body_model(cfg.body, model_dir=cfg.body_model_dir, gender=gender)


def _counts(entries: list[dict], key: str) -> dict:
    out: dict = {}
    for e in entries:
        out[e.get(key, "")] = out.get(e.get(key, ""), 0) + 1
    return dict(sorted(out.items()))


def write_contact_sheet(out: Path, entries: list[dict], *, max_instances: int = 8) -> Path:
    """``contact_sheet.png``: colour, mask overlay and depth of the first view of some instances."""
    import cv2

    from render.images import contact_sheet, mask_overlay, write_image

    tiles, labels = [], []
    for e in entries[:max_instances]:
        folder = out / e["instance_id"]
        color_path = next(iter(sorted(folder.glob("k00_color.*"))), None)
        if color_path is None:
            continue
        color = cv2.cvtColor(cv2.imread(str(color_path)), cv2.COLOR_BGR2RGB)
        pm = cv2.imread(str(folder / "k00_person_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
        om = cv2.imread(str(folder / "k00_object_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
        full = cv2.imread(str(folder / "k00_object_mask_full.png"), cv2.IMREAD_GRAYSCALE) > 127
        tiles += [color, mask_overlay(color, pm, om), full]
        labels += [
            f"{e['instance_id']} {e.get('interaction', '')}",
            f"masks {e.get('object', '')}",
            "amodal object",
        ]
    sheet = contact_sheet(tiles, columns=6, tile_size=(256, 192), labels=labels)
    path = out / "contact_sheet.png"
    write_image(path, sheet)
    return path


def merge_manifests(out: str | Path) -> Path:
    """Join the shard manifests of ``out`` into ``manifest.jsonl`` (sorted by id; duplicates must agree)."""
    out = Path(out)
    merged: dict[str, dict] = {}
    for shard in sorted(out.glob("manifest.shard*-of-*.jsonl")):
        for e in read_manifest(shard):
            if e["instance_id"] in merged and merged[e["instance_id"]] != e:
                raise ValueError(f"{shard}: instance {e['instance_id']} differs from another shard's entry")
            merged[e["instance_id"]] = e
    if not merged:
        raise FileNotFoundError(f"{out}: no shard manifests (manifest.shardIII-of-NNN.jsonl) to merge")
    for e in read_manifest(out / MANIFEST):
        merged.setdefault(e["instance_id"], e)
    path = out / MANIFEST
    atomic_write_text(path, "".join(json.dumps(merged[k], sort_keys=True) + "\n" for k in sorted(merged)))
    return path
