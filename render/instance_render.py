"""One instance at a time: source → scene → render → write (:class:`InstanceRenderer`).

The same renderer runs in this process, in each worker of a spawn pool (:func:`init_worker`,
:func:`run_one`) or on a Ray actor (:class:`RenderActor`, :func:`render_on_ray`); each instance's
randomness comes from (seed, instance id[, view]), so where it runs changes no byte. Files go into a
hidden temporary folder that is renamed into place when the instance is complete.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
import trimesh

from hoi.body import body25, build_body_model
from hoi.datasets.suite import (
    INSTANCE_FILE,
    VIEW_KINDS,
    ViewAnnotation,
    inside,
    instance_record,
    official_folder,
    params_from_json,
    params_to_json,
    union_box,
    validate_instance_id,
    view_file,
    view_index,
    view_name,
)
from hoi.instance import HOIInstance, default_gender, pose_body, sample_seed
from hoi.io.atomic import atomic_path, flush_folder, fsync_path
from hoi.jobs.ray_pool import PoolActor, map_on_actors
from hoi.objects import ObjectTemplate
from render.appearance import (
    BackgroundFolder,
    body_vertex_colors,
    object_material,
    procedural_background,
    sample_ambient,
    sample_lights,
)
from render.cameras import kinect_intrinsics, sample_views
from render.config import RenderConfig
from render.exr import write_exr
from render.images import write_image, write_mask
from render.instance_sources import build_source
from render.renderers import make_renderer
from render.rig import rig_camera
from render.scene import Camera, MeshLayer, RenderOutput, Scene


@dataclass(frozen=True)
class _Look:
    """An instance's posed meshes and appearance, shared by all its views."""

    person: MeshLayer
    object: MeshLayer
    lights: tuple
    ambient: tuple
    joints: np.ndarray  # (22, 3) world
    kp25: np.ndarray  # (25, 3) world
    hull: np.ndarray  # (P, 3) convex-hull vertices of body ∪ object, for framing


@dataclass
class _View:
    """One kept view: its annotation (params.json) and, for the official layout, its images."""

    name: str
    params: dict
    images: tuple | None = None  # (color, person mask, amodal object mask), kept only for --layout official


class InstanceRenderer:
    """Renders instances of one config: body model, source, renderer and templates of one process.

    ``render(key, out_dir)`` writes one instance (all its views) into ``out_dir`` and returns its
    manifest entry; benches and tests drive it directly. ``scene_log`` (a list) records every scene.
    """

    def __init__(self, cfg: RenderConfig, *, source=None, body=None):

        # One thread: float reductions then run in one order, so any worker count gives the same bytes.
        torch.set_num_threads(1)
        if cfg.cameras.mode == "rig" and cfg.views > len(cfg.cameras.rig.azimuths_deg):
            n = len(cfg.cameras.rig.azimuths_deg)
            raise ValueError(f"views: {cfg.views}, but cameras.mode=rig has {n} cameras; set --views {n}")
        self.cfg = cfg
        self.body = body if body is not None else _body(cfg)
        self.source = source if source is not None else build_render_source(cfg, self.body)
        self.templates = self.source.templates()  # hoi.templates.TemplateLibrary: one resolution rule
        self.backgrounds = BackgroundFolder(cfg.background_dir) if cfg.background_dir else None
        self.scene_log: list[Scene] | None = None
        # Two helper threads overlap the renderer: one draws the next views, one annotates and writes.
        self.prep = ThreadPoolExecutor(max_workers=1, thread_name_prefix="render-prep")
        self.writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="render-writer")
        W, H = cfg.resolution
        self.K = kinect_intrinsics(W, H)
        self.renderer = make_renderer(
            cfg.renderer, width=W, height=H, spp=cfg.pathtrace_spp, seed=cfg.seed % 2**31
        )

    def template(self, name: str) -> ObjectTemplate:
        return self.templates.get(name)

    # --- stage 1: posed meshes and appearance -------------------------------------------------------

    def meshes(
        self, inst: HOIInstance
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, ObjectTemplate]:
        """World-frame body vertices (V, 3), body joints (22, 3), BODY_25 keypoints (25, 3), object
        vertices (Vo, 3), and the object template."""

        posed = pose_body(self.body, inst)
        with torch.no_grad():
            kp25 = body25(self.body, posed.output)[0].double().numpy()
        tpl = self.template(inst.object_name)
        R_obj, t_obj = inst.object_pose()
        return posed.vertices, posed.joints, kp25, tpl.vertices @ R_obj.T + t_obj, tpl

    def appearance(self, key: str, inst: HOIInstance) -> _Look:
        """Posed meshes, clothing and object colours, lights: drawn from (seed, "appearance", key)."""

        cfg = self.cfg
        verts, joints, kp25, obj_verts, tpl = self.meshes(inst)
        rng = np.random.default_rng(sample_seed(cfg.seed, "appearance", key))
        colors = body_vertex_colors(self.body.parts.numpy(), rng, vertices=verts, cfg=cfg.appearance)
        person = MeshLayer("person", verts, self.body.faces.numpy(), vertex_colors=colors)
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
        both = np.concatenate([verts, obj_verts])
        lights = sample_lights(rng, both.mean(axis=0), cfg.appearance)
        ambient = sample_ambient(rng, cfg.appearance)
        # The frame test and the fill of a view depend only on the convex hull: ~100× fewer points.
        hull = trimesh.convex.convex_hull(both).vertices
        return _Look(person, obj, lights, ambient, joints, kp25, hull)

    # --- stage 2: views, with redraws ------------------------------------------------------------------

    def _draw_camera_and_background(
        self, points: np.ndarray, rng: np.random.Generator, view: int = 0
    ) -> tuple[Camera, np.ndarray]:
        W, H = self.cfg.resolution
        if self.cfg.cameras.mode == "rig":  # fixed cameras (render/rig.py): nothing drawn, never redrawn
            cam = rig_camera(points, view, self.K, W, H, self.cfg.cameras.rig)
        else:
            cam = sample_views(points, 1, self.K, W, H, self.cfg.cameras, rng)[0]
        bg = self.backgrounds.sample(W, H, rng) if self.backgrounds else procedural_background(W, H, rng)
        return cam, bg

    def _draw_view(
        self, key: str, v: int, points: np.ndarray
    ) -> tuple[int, np.random.Generator, Camera, np.ndarray]:
        """The seed of view ``v``, its generator (for redraws) and its first draw."""
        seed = view_seed(self.cfg.seed, key, v)
        rng = np.random.default_rng(seed)
        return (seed, rng, *self._draw_camera_and_background(points, rng, v))

    def _render(self, scene: Scene, seed: int) -> RenderOutput:
        # A sampling renderer (the path tracer) samples with the view's recorded seed, mod 2³¹ (Mitsuba's
        # range); the raster renderer ignores it (render.scene.Renderer).
        result = self.renderer.render(scene, seed=seed % (2**31))
        if self.scene_log is not None:
            self.scene_log.append(scene)
        return result

    def views(
        self, key: str, inst: HOIInstance, look: _Look, tmp: Path
    ) -> tuple[list[_View], int, list[float]]:
        """Render ``cfg.views`` views into ``tmp``; a view whose visible ratio stays under
        ``min_visible_ratio`` after ``view_redraws`` redraws is dropped. Returns (kept, dropped, ratios)."""
        cfg = self.cfg
        keep_images = cfg.layout in ("official", "both")
        rig = cfg.cameras.mode == "rig"  # a fixed rig keeps its views; the ratio is recorded
        kept: list[_View] = []
        dropped, ratios, pending = 0, [], []
        # Each view's first camera and background are drawn ahead, on the prep thread, while the previous
        # view renders. Redraws continue the same generator, so the draws are the same as in sequence.
        ahead = {v: self.prep.submit(self._draw_view, key, v, look.hull) for v in range(min(2, cfg.views))}
        try:
            for v in range(cfg.views):
                seed, vrng, cam, bg = ahead.pop(v).result()
                if v + 2 < cfg.views:
                    ahead[v + 2] = self.prep.submit(self._draw_view, key, v + 2, look.hull)
                for attempt in range(1 if rig else cfg.view_redraws + 1):
                    if attempt:
                        cam, bg = self._draw_camera_and_background(look.hull, vrng)
                    scene = Scene(
                        camera=cam,
                        person=look.person,
                        object=look.object,
                        lights=look.lights,
                        ambient=look.ambient,
                        floor_y=0.0 if cfg.floor else None,
                        background=bg,
                    )
                    result = self._render(scene, seed)
                    if rig or not cfg.visibility_filter or result.visible_ratio >= cfg.min_visible_ratio:
                        break
                else:
                    dropped += 1
                    continue
                ratios.append(result.visible_ratio)
                view = _View(view_name(len(kept)), {})
                if keep_images:
                    view.images = (result.color, result.person_mask, result.object_mask_full)
                # Annotation, encoding and writing overlap the next view's rendering (cv2 / OpenEXR release
                # the GIL).
                args = (tmp, view.name, cfg, inst, cam, result, look.joints, look.kp25, seed)
                pending.append(self.writer.submit(_annotate_and_write, *args))
                kept.append(view)
        finally:  # no helper job may outlive this call on this folder (a retry would race with it)
            for job in ahead.values():
                job.cancel()
            wait([*pending, *ahead.values()])
        for view, job in zip(kept, pending, strict=True):
            view.params = job.result()  # re-raises a failed write before the instance is published
        return kept, dropped, ratios

    # --- stage 3: publish ---------------------------------------------------------------------------------

    def publish(
        self, out_dir: Path, key: str, tmp: Path, inst: HOIInstance, report: dict, kept: list[_View]
    ) -> None:
        """``instance.json`` into ``tmp``, then one rename makes ``out_dir/key`` appear complete."""
        record = instance_record(inst, report, [v.name for v in kept])
        # Written in place like the views' files (the folder is private), then the folder is flushed as a
        # whole. One rename publishes it: a reader (or a resume) sees either no instance or a complete one.
        (tmp / INSTANCE_FILE).write_bytes((json.dumps(record, indent=2, allow_nan=False) + "\n").encode())
        flush_folder(tmp)
        final = inside(out_dir, out_dir / key, what=f"instance folder of {key!r}")
        if final.is_symlink() or final.is_file():
            final.unlink()
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        fsync_path(out_dir)
        if self.cfg.layout in ("official", "both"):
            write_official(out_dir, inst, kept)

    def render(self, key: str, out_dir: str | Path) -> dict:
        """Render instance ``key`` into ``out_dir``; returns its manifest entry (``views`` may be 0: then
        nothing is published)."""
        out_dir = Path(out_dir)
        key = validate_instance_id(key, where=f"source {self.cfg.source}")
        inst, report = self.source.instance(key)
        if inst.instance_id != key:
            raise ValueError(
                f"source {self.cfg.source}: instance {key!r} carries instance_id {inst.instance_id!r}"
            )
        look = self.appearance(key, inst)
        tmp = inside(out_dir, out_dir / f".{key}.tmp", what="temporary folder")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        try:
            kept, dropped, ratios = self.views(key, inst, look, tmp)
            if kept:
                self.publish(out_dir, key, tmp, inst, report, kept)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)  # after publishing it is gone already
        return {
            "instance_id": key,
            "views": len(kept),
            "dropped": dropped,
            "object": inst.object_name,
            "interaction": inst.interaction,
            "visible_ratio_mean": float(np.mean(ratios)) if ratios else 0.0,
        }


def view_seed(seed: int, key: str, view: int) -> int:
    """The seed of view ``view`` of instance ``key``: its cameras, background and path-tracer samples."""
    return sample_seed(seed, "view", key, view)


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) inclusive pixel box of a (H, W) bool mask, None when empty."""
    ys, xs = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))  # ~5x cheaper than nonzero
    return (int(xs[0]), int(ys[0]), int(xs[-1]), int(ys[-1])) if len(xs) else None


def view_annotation(
    inst: HOIInstance, cam: Camera, out: RenderOutput, joints: np.ndarray, kp25: np.ndarray, *, seed: int
) -> ViewAnnotation:
    """The :class:`~hoi.datasets.suite.ViewAnnotation` of one rendered view (world-frame joints in)."""
    person_box, object_box = _bbox(out.person_mask), _bbox(out.object_mask_full)
    return ViewAnnotation(
        instance=inst.in_frame(cam.R_wc, cam.t_wc),
        K=cam.K,
        R_wc=cam.R_wc,
        t_wc=cam.t_wc,
        width=cam.width,
        height=cam.height,
        joints_2d=cam.project(joints)[0],
        body25_2d=cam.project(kp25)[0],
        person_box=person_box,
        object_box=object_box,
        hoi_box=union_box(person_box, object_box),
        visible_ratio=out.visible_ratio,
        seed=seed,
    )


def view_params(
    inst: HOIInstance, cam: Camera, out: RenderOutput, joints: np.ndarray, kp25: np.ndarray, *, seed: int
) -> dict:
    """``params.json`` of one view (:func:`hoi.datasets.suite.params_to_json`)."""
    return params_to_json(view_annotation(inst, cam, out, joints, kp25, seed=seed))


def instance_from_params(params: dict, *, where: str = "params.json") -> HOIInstance:
    """The camera-frame instance stored in a view's ``params.json``."""
    return params_from_json(params, where=where).instance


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
) -> dict:
    """:func:`view_params` then :func:`write_view` (both on the writer thread); returns the params."""
    params = view_params(inst, cam, out, joints, kp25, seed=seed)
    write_view(folder, name, out, params, cfg)
    return params


def write_view(folder: Path, name: str, out: RenderOutput, params: dict, cfg: RenderConfig) -> None:
    """One view's files into the instance's temporary folder (flushed to disk with the whole folder by
    :func:`flush_folder` before it is published)."""

    v = view_index(name)
    paths = {kind: folder / view_file(v, kind, color_format=cfg.color_format) for kind in VIEW_KINDS}
    # Written in place and not flushed here: the folder is private until one rename publishes it, and
    # publish() flushes it as a whole first (one journal commit per instance rather than 7 per view).
    kw = {"atomic": False, "fsync": False}
    write_image(paths["color"], out.color, **kw)
    write_mask(paths["person_mask"], out.person_mask, **kw)
    write_mask(paths["object_mask"], out.object_mask, **kw)
    write_mask(paths["object_mask_full"], out.object_mask_full, **kw)
    exr = {"compression": cfg.exr_compression, **kw}
    # np.asarray: the renderers return float32 already, so no copy is made.
    write_exr(paths["depth"], np.asarray(out.depth, dtype=np.float32), **exr)
    write_exr(paths["object_coords"], np.asarray(out.object_coords, dtype=np.float32), **exr)
    # Compact: the indenting encoder is pure Python and costs ~10x the C one, per view.
    paths["params"].write_text(json.dumps(params, allow_nan=False) + "\n")


def write_official(out_dir: Path, inst: HOIInstance, views: list[_View]) -> None:
    """Mirror into StackFLOW's augmented layout (docs/method.md §10): rendered_images/<seq>/<frame>/<avatar>/k??_*,
    from the views held in memory.

    ``smplh_params.pose`` is 24×3 axis-angle (22 joints + 2 zero hand joints) and ``transl`` is the
    camera-frame pelvis (``transl_is_pelvis``). For a non-SMPL-H body, ``betas`` holds that model's shape
    vector and ``body_model`` says which. The folder names come from :func:`official_folder` (plain names)
    and the target is checked to lie inside ``out_dir``.
    """

    target = inside(
        out_dir, out_dir.joinpath("rendered_images", *official_folder(inst)), what="official folder"
    )
    target.mkdir(parents=True, exist_ok=True)
    written = []
    for view in views:
        params = view.params
        pose = np.zeros((24, 3))
        pose[:22] = np.asarray(params["pose_axis_angle"])
        obj = params["object"]
        official = {
            "smplh_params": {
                "betas": params["shape"],
                "pose": pose.reshape(-1).tolist(),
                "transl": params["t_hoi"],
            },
            "object_RT": {"R": obj["R"], "T": obj["t"]},
            "body_model": params["body_model"],
            "object_name": obj["name"],
            "transl_is_pelvis": True,
        }
        paths = [target / f"{view.name}_{kind}" for kind in _OFFICIAL_FILES]
        # Each file replaced atomically, and all flushed at once below, before the manifest records the
        # instance (a crash before then only means the instance is rendered again).
        with atomic_path(paths[0], fsync=False) as tmp:
            tmp.write_bytes((json.dumps(official, indent=2, allow_nan=False) + "\n").encode())
        color, person, amodal = view.images
        write_image(paths[1], color, fsync=False)
        write_mask(paths[2], person, fsync=False)
        write_mask(paths[3], amodal, fsync=False)
        written += paths
    flush_folder(target, written)


_OFFICIAL_FILES = ("params.json", "hoi_color.jpg", "person_mask.jpg", "object_mask.jpg")


_WORKER: InstanceRenderer | None = None  # per-process state of a spawn pool's worker (init_worker)


def init_worker(cfg: RenderConfig) -> None:
    global _WORKER
    _WORKER = InstanceRenderer(cfg)


def run_one(args: tuple[str, str]) -> dict:
    key, out_dir = args
    return _WORKER.render(key, Path(out_dir))


def source_object_names(source) -> list[str]:
    """Object names a real-data source will use, known without building its instances."""
    if hasattr(source, "anns"):
        return sorted({a.object_name for a in source.anns.values()})
    if hasattr(source, "dataset"):
        return sorted(
            {
                source.dataset.entries[k].get("object") or source.dataset.instance(k).object_name
                for k in source.keys()
            }
        )
    return []


def build_render_source(cfg: RenderConfig, body):
    """The instance source ``cfg`` names, on ``body``."""
    return build_source(
        cfg.source,
        body=body,
        root=cfg.root,
        count=cfg.instances,
        seed=cfg.seed,
        synthetic_cfg=cfg.synthetic,
        split=cfg.split,
        first=cfg.first_instance,
    )


def probe_source(cfg: RenderConfig):

    return build_render_source(cfg, _body(cfg))


def _body(cfg: RenderConfig):
    """The configured body model (StackFLOW's defaults: male SMPL-H, neutral SMPL-X)."""

    return build_body_model(
        cfg.body, model_dir=cfg.body_model_dir, gender=default_gender(cfg.body, cfg.gender)
    )


class RenderActor(PoolActor):
    """One :class:`InstanceRenderer` per actor process."""

    def __init__(self, cfg: RenderConfig):
        super().__init__(partial(InstanceRenderer, cfg))


def render_on_ray(
    cfg,
    keys: list[str],
    out_dir: Path,
    on_entry: Callable[[dict], None],
    *,
    progress: bool = True,
) -> dict[str, str]:
    """Render ``keys`` into ``out_dir`` on Ray actors; ``on_entry`` (the driver's recorder) gets each
    finished instance's manifest entry once. ``cfg.workers`` actors (1: one per cluster CPU). Returns
    ``{key: error}`` of the failed instances."""
    jobs = [(key, "render", (key, Path(out_dir))) for key in keys]
    return map_on_actors(
        RenderActor, (cfg,), jobs, lambda _key, entry: on_entry(entry),
        address=cfg.ray_address, workers=cfg.workers if cfg.workers > 1 else None, progress=progress,
    )  # fmt: skip


def render_keys(
    cfg: RenderConfig,
    worker: InstanceRenderer | None,
    keys: list[str],
    out_dir: Path,
    on_entry: Callable[[dict], None],
    *,
    progress: bool = True,
) -> dict[str, str]:
    """Render ``keys`` into ``out_dir`` with ``worker`` in this process, else in a spawn pool of
    ``cfg.workers`` processes or on Ray (``cfg.executor``); ``on_entry`` gets each manifest entry once.
    Returns ``{key: error}`` of the instances that failed on Ray (a local failure raises)."""
    if worker is not None:
        for key in keys:
            on_entry(worker.render(key, out_dir))
    elif keys and cfg.executor == "ray":
        return render_on_ray(cfg, keys, out_dir, on_entry, progress=progress)
    elif keys:
        ctx = mp.get_context("spawn")  # EGL contexts do not survive fork
        with ctx.Pool(cfg.workers, initializer=init_worker, initargs=(cfg,)) as pool:
            for entry in pool.imap_unordered(run_one, [(k, str(out_dir)) for k in keys]):
                on_entry(entry)
    return {}
