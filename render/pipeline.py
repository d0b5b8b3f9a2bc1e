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
counts and resumes give the same bytes. A re-run skips instances already in the manifest; ``run.json``
records the settings that decide the bytes (:func:`fingerprint`), and a resume with other settings
stops, naming the keys. An instance whose views were all dropped is not recorded as done.

The file layout is :mod:`hoi.datasets.suite` (names, manifest, ``instance.json``, ``params.json``), the
object meshes are :mod:`hoi.templates` (stored with the dataset). Instance ids are checked to be plain
names, and every path deleted or replaced is checked to lie inside ``--out``.
:class:`InstanceRenderer` renders one instance at a time (benches and tests drive it directly).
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
from typing import Annotated, Literal

import numpy as np
import torch

from hoi.config import Check, Fraction, ImageSide, NonNegativeInt, PositiveInt, Range, Seed
from hoi.datasets.suite import (
    FORMAT_VERSION,
    INSTANCE_FILE,
    MANIFEST,
    VIEW_KINDS,
    ViewAnnotation,
    append_manifest,
    inside,
    instance_record,
    manifest_text,
    official_folder,
    params_from_json,
    params_to_json,
    shard_manifest_name,
    union_box,
    validate_instance_id,
    view_file,
    view_index,
    view_name,
)
from hoi.datasets.suite import read_manifest as suite_read_manifest
from hoi.instance import HOIInstance, default_gender, pose_body, sample_seed
from hoi.io.atomic import atomic_path, atomic_write_json, atomic_write_text, flush_folder, fsync_path
from hoi.io.bounds import read_json
from hoi.objects import ObjectTemplate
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
from render.rig import rig_camera
from render.scene import Camera, MeshLayer, RenderOutput, Scene, make_renderer
from render.synthetic import SyntheticConfig

__all__ = [
    "InstanceRenderer",
    "MergeTask",
    "RenderConfig",
    "fingerprint",
    "merge_manifests",
    "render_dataset",
    "render_instance",
]


@dataclass(frozen=True)
class RenderConfig:
    """Everything ``invoke render`` needs; saved as ``config.yaml`` in the output folder."""

    # synthetic: the embedded generator; dataset: re-render a dataset this suite wrote (--root)
    source: Literal["synthetic", "behave", "intercap", "dataset"] = "synthetic"
    out: Path = Path("out/render")  # output folder
    root: Path | None = None  # dataset root (behave / intercap / dataset sources)
    split: str | None = None  # behave: 'train' / 'test' / None (all)
    body: Literal["anny", "smplh", "smplx"] = "anny"
    body_model_dir: Path | None = None  # folder with the SMPL-H / SMPL-X .npz model files
    gender: Literal["neutral", "male", "female"] | None = None  # None: male SMPL-H, neutral SMPL-X (spec §1)
    # synthetic: this many (None = 8); dataset / behave / intercap: at most this many (None = all of them)
    instances: PositiveInt | None = None
    first_instance: NonNegativeInt = 0  # synthetic: ids start here (a disjoint set: --set first_instance=N)
    views: Annotated[int, Range(1, 100)] = 12  # paper: 12 virtual views per instance; named k00..k99
    renderer: Literal["raster", "pathtrace"] = "raster"
    resolution: tuple[ImageSide, ImageSide] = (512, 384)  # W, H; Kinect aspect (2048×1536 scaled)
    workers: Annotated[int, Range(1, 256)] = 1  # worker processes
    # I/N: render only shard I of N (then `invoke merge --out DIR`)
    shard: Annotated[tuple[NonNegativeInt, PositiveInt], Check(lambda s: s[0] < s[1], "I < N")] = (0, 1)
    seed: Seed = 0  # global seed; per-instance seeds derive from (seed, instance id)
    visibility_filter: bool = True  # redraw views where too little of the object is visible
    min_visible_ratio: Fraction = 0.3  # visible / amodal object mask area below which a view is redrawn
    view_redraws: Annotated[int, Range(0, 100)] = 5  # redraws per view before it is dropped
    # official: StackFLOW's rendered_images/ layout; webdataset: tar shards (render/webdataset_io.py)
    layout: Literal["suite", "official", "both", "webdataset"] = "suite"
    shard_size: PositiveInt = 256  # layout=webdataset: instances per tar shard
    executor: Literal["local", "ray"] = "local"  # ray: instances as Ray tasks (render/ray_executor.py)
    ray_address: str | None = None  # executor=ray: None a local cluster, 'auto' this node's, or HOST:PORT
    color_format: Literal["jpg", "png"] = "jpg"
    exr_compression: Literal["zip", "rle", "piz", "none"] = "rle"  # lossless either way
    background_dir: Path | None = None  # folder of background images; default: procedural backgrounds
    floor: bool = True  # draw a floor plane under the person
    pathtrace_spp: Annotated[int, Range(1, 65536)] = 64  # samples per pixel (pathtrace renderer)
    contact_sheet: bool = True  # write contact_sheet.png: sample views with their masks
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    cameras: ViewSamplerConfig = field(default_factory=ViewSamplerConfig)
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)


# --- fingerprint: the settings that decide a run folder's bytes -------------------------------------------

RUN_FILE = "run.json"
# Settings that change no instance's bytes: where it goes, how fast, how much, and the preview.
_NOT_FINGERPRINTED = ("out", "workers", "shard", "instances", "first_instance", "contact_sheet")
_NOT_FINGERPRINTED += ("executor", "ray_address")  # where it runs changes no byte either


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def fingerprint(cfg: RenderConfig) -> dict:
    """The flat ``{key: value}`` of every setting that decides the bytes of a run folder's instances.

    The source root is recorded resolved, so the same folder reached by another path is the same run.
    """
    from hoi.config import config_to_dict

    flat = _flat(config_to_dict(cfg))
    for key in _NOT_FINGERPRINTED:
        flat.pop(key, None)
    for key in ("root", "background_dir", "body_model_dir"):  # the same folder by another spelling
        if flat.get(key) is not None:
            flat[key] = str(Path(flat[key]).resolve())
    if flat.get("layout") != "webdataset":  # shard_size changes no byte of a folder run (nor older runs')
        flat.pop("shard_size", None)
    if flat.get("cameras.mode") == "free":  # rig keys change no byte of a free-viewport run (nor older runs')
        flat = {k: v for k, v in flat.items() if k != "cameras.mode" and not k.startswith("cameras.rig.")}
    flat["format_version"] = FORMAT_VERSION
    return dict(sorted(flat.items()))


def _check_resume(out: Path, cfg: RenderConfig, suffix: str, has_instances: bool) -> dict:
    """The recorded fingerprint must match ``cfg``; a folder of an older version falls back to its
    ``config.yaml``. Raises ValueError naming the keys that differ."""
    import yaml

    from hoi.config import config_from_dict

    want = fingerprint(cfg)
    path = out / RUN_FILE
    if not has_instances:  # nothing rendered yet: these settings become the run's
        return want
    if path.is_file():
        try:
            have = read_json(path)["fingerprint"]
            if not isinstance(have, dict):  # not an assert: python -O must refuse it too
                raise TypeError(f"'fingerprint' is a {type(have).__name__}, not an object")
        except Exception as err:
            raise ValueError(
                f"{path}: unreadable run fingerprint ({err}); delete it to adopt this run"
            ) from None
        where = path
    elif (out / f"config{suffix}.yaml").is_file():
        where = out / f"config{suffix}.yaml"
        try:
            old = config_from_dict(
                RenderConfig, yaml.safe_load(where.read_text(encoding="utf-8")), source=str(where)
            )
        except Exception as err:
            raise ValueError(
                f"{where}: cannot read the earlier run's config ({err}); render into a new --out"
            ) from None
        have = {k: v for k, v in fingerprint(old).items() if k != "format_version"}
        want = {k: v for k, v in want.items() if k != "format_version"}
    else:
        return want
    diff = sorted(k for k in set(have) | set(want) if have.get(k, "<unset>") != want.get(k, "<unset>"))
    if diff:
        shown = ", ".join(
            f"{k} ({have.get(k, '<unset>')!r} there, {want.get(k, '<unset>')!r} now)" for k in diff[:8]
        )
        raise ValueError(
            f"{where}: --out {out} holds a run with other settings: {shown}; "
            "render into a new --out, or use the same settings to resume"
        )
    return fingerprint(cfg)


def _check_templates_unchanged(out: Path, templates) -> None:
    """A resume must render with the meshes the run started with (a source's scan may have changed)."""
    from hoi.templates import TEMPLATES_FILE, TemplateLibrary

    if not (out / TEMPLATES_FILE).is_file():
        return
    old = TemplateLibrary.load(out).records
    for name, rec in templates.records.items():
        if name in old and (old[name].kind, old[name].sha256) != (rec.kind, rec.sha256):
            raise ValueError(
                f"{out / TEMPLATES_FILE}: template {name!r} differs from the one this run started with "
                f"({old[name].path or old[name].kind} vs {rec.path or rec.kind}); render into a new --out"
            )


def _check_paths(cfg: RenderConfig) -> Path:
    """``--out`` must name a folder that is neither the source root nor inside it (nor holds it)."""
    if str(cfg.out).strip() in ("", "."):
        raise ValueError(f"out: {str(cfg.out)!r} is not an output folder; name one (e.g. --out out/render)")
    out = Path(cfg.out).resolve()
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {cfg.out} exists and is not a folder")
    if cfg.root is not None and cfg.source != "synthetic":
        root = Path(cfg.root).resolve()
        if out == root or out.is_relative_to(root):
            raise ValueError(
                f"out: {cfg.out} is inside (or is) --root {cfg.root}; choose a folder outside it"
            )
        if root.is_relative_to(out):
            raise ValueError(
                f"out: {cfg.out} holds --root {cfg.root}; choose a folder that does not contain it"
            )
    return out


# --- per-process state (built once per worker) ---------------------------------------------------------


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
        from render.instance_sources import build_source

        # One thread: float reductions then run in one order, so any worker count gives the same bytes.
        torch.set_num_threads(1)
        if cfg.cameras.mode == "rig" and cfg.views > len(cfg.cameras.rig.azimuths_deg):
            n = len(cfg.cameras.rig.azimuths_deg)
            raise ValueError(f"views: {cfg.views}, but cameras.mode=rig has {n} cameras; set --views {n}")
        self.cfg = cfg
        self.body = body if body is not None else _body(cfg)
        self.source = source if source is not None else _build_source(cfg, self.body, build_source)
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
        from hoi.body import body25

        posed = pose_body(self.body, inst)
        with torch.no_grad():
            kp25 = body25(self.body, posed.output)[0].double().numpy()
        tpl = self.template(inst.object_name)
        R_obj, t_obj = inst.object_pose()
        return posed.vertices, posed.joints, kp25, tpl.vertices @ R_obj.T + t_obj, tpl

    def appearance(self, key: str, inst: HOIInstance) -> _Look:
        """Posed meshes, clothing and object colours, lights: drawn from (seed, "appearance", key)."""
        import trimesh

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


def render_instance(cfg: RenderConfig, key: str, out_dir: str | Path | None = None) -> dict:
    """Render one instance of ``cfg``'s source into ``out_dir`` (default ``cfg.out``); its manifest entry.

    Builds an :class:`InstanceRenderer`; to render many, build one and call ``render`` repeatedly.
    """
    return InstanceRenderer(cfg).render(key, cfg.out if out_dir is None else out_dir)


# --- per-view outputs -------------------------------------------------------------------------------------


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
    from render.exr import write_exr
    from render.images import write_image, write_mask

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
    """Mirror into StackFLOW's augmented layout (spec §10): rendered_images/<seq>/<frame>/<avatar>/k??_*,
    from the views held in memory.

    ``smplh_params.pose`` is 24×3 axis-angle (22 joints + 2 zero hand joints) and ``transl`` is the
    camera-frame pelvis (``transl_is_pelvis``). For a non-SMPL-H body, ``betas`` holds that model's shape
    vector and ``body_model`` says which. The folder names come from :func:`official_folder` (plain names)
    and the target is checked to lie inside ``out_dir``.
    """
    from render.images import write_image, write_mask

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


# --- the run ---------------------------------------------------------------------------------------------------


_WORKER: InstanceRenderer | None = None


def _init_worker(cfg: RenderConfig) -> None:
    global _WORKER
    _WORKER = InstanceRenderer(cfg)


def _run_one(args: tuple[str, str]) -> dict:
    key, out_dir = args
    return _WORKER.render(key, Path(out_dir))


def read_manifest(path: Path) -> list[dict]:
    """Manifest entries (:func:`hoi.datasets.suite.read_manifest`); a torn last line is dropped."""
    return suite_read_manifest(path)


def render_dataset(cfg: RenderConfig, *, progress: bool = True) -> dict:
    """Render (or resume) the dataset; returns the summary.

    Everything is checked (paths, source, shard, backgrounds, a resume's settings) before the output
    folder or its ``config.yaml`` is written.
    """
    if cfg.layout == "webdataset":  # tar shards: its own driver around the same renderer and executors
        from render.webdataset_io import render_webdataset

        return render_webdataset(cfg, progress=progress)
    out = _check_paths(cfg)
    t0 = time.perf_counter()
    worker = InstanceRenderer(cfg) if cfg.workers <= 1 and cfg.executor == "local" else None
    manifest, done, todo = _prepare_run(cfg, out, worker)

    results: list[dict] = []
    from tqdm import tqdm

    bar = tqdm(total=len(todo), unit="inst", disable=not progress, desc=f"render {cfg.source}")
    images = 0

    def record(entry: dict) -> None:
        nonlocal images
        results.append(entry)
        if entry["views"] > 0:  # an instance without views is not done
            append_manifest(manifest, entry)
        images += entry["views"]
        bar.update(1)
        bar.set_postfix(img_s=f"{images / max(time.perf_counter() - t0, 1e-9):.2f}")

    failed = _dispatch(cfg, worker, todo, out, record, progress=progress)
    bar.close()
    # Canonical order, so any worker count or resume gives the same manifest bytes.
    entries = sorted(read_manifest(manifest), key=lambda e: e["instance_id"])
    atomic_write_text(manifest, manifest_text(entries))
    summary = _summary(cfg, out, entries, results, len(done), images, time.perf_counter() - t0)
    if cfg.executor == "ray" and todo and failed:  # the others are recorded; name the failed keys
        from render.ray_executor import InstanceFailures

        raise InstanceFailures(failed, {**summary, "failed": failed})
    return summary


def _prepare_run(
    cfg: RenderConfig, out: Path, worker: InstanceRenderer | None
) -> tuple[Path, set[str], list[str]]:
    """Check the source, shard, backgrounds and a resume's settings, then write the run's files.

    Returns the shard's manifest path, the keys already done and the keys still to render.
    """
    from hoi.config import save_config
    from render.instance_sources import iter_shard

    source = worker.source if worker else _probe_source(cfg)
    if worker is None and cfg.background_dir:
        BackgroundFolder(cfg.background_dir)  # checked here, not first in the worker processes
    keys = [validate_instance_id(k, where=f"source {cfg.source}") for k in source.keys()]
    todo_all = list(iter_shard(keys, cfg.shard))
    # Shards share the folder: each keeps its own config and manifest, and touches only its own keys.
    suffix = "" if cfg.shard[1] == 1 else f".shard{cfg.shard[0]:03d}-of-{cfg.shard[1]:03d}"
    manifest = out / shard_manifest_name(cfg.shard)
    finished = read_manifest(manifest)
    started = bool(finished) or any(out.glob("*/" + INSTANCE_FILE))
    run_fp = _check_resume(out, cfg, suffix, started)

    templates = source.templates()
    if cfg.source != "synthetic":  # resolve the dataset's meshes now: a missing one fails before any write
        templates.subset(_source_object_names(source))
    if started:
        _check_templates_unchanged(out, templates)

    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / f"config{suffix}.yaml")
    atomic_write_json(out / RUN_FILE, {"fingerprint": run_fp})
    templates.save(out)  # the meshes travel with the dataset (hoi.templates)
    done = {e["instance_id"] for e in finished if e.get("views", 1) > 0}
    finished = [e for e in finished if e["instance_id"] in done]
    if manifest.is_file():  # rewrite without a torn line (or an old zero-view entry) before appending
        atomic_write_text(manifest, manifest_text(finished))

    # A killed run's unfinished `.{key}.tmp` is cleared when that key is redone; other shards' temporary
    # folders are theirs, maybe in progress.
    return manifest, done, [k for k in todo_all if k not in done]


def _dispatch(cfg: RenderConfig, worker, todo: list[str], out: Path, record, *, progress: bool) -> list:
    """Render ``todo`` in this process, on Ray or in a spawn pool; returns Ray's failed keys (else ``[]``)."""
    failed: list = []
    if worker is not None:
        for key in todo:
            record(worker.render(key, out))
    elif todo and cfg.executor == "ray":
        from render.ray_executor import render_on_ray

        failed = render_on_ray(cfg, todo, out, record, progress=progress)
    elif todo:
        ctx = mp.get_context("spawn")  # EGL contexts do not survive fork
        with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg,)) as pool:
            for entry in pool.imap_unordered(_run_one, [(k, str(out)) for k in todo]):
                record(entry)
    return failed


def _summary(
    cfg: RenderConfig, out: Path, entries, results, skipped: int, images: int, elapsed: float
) -> dict:
    empty = sorted(r["instance_id"] for r in results if r["views"] == 0)
    summary = {
        "out": str(out),
        "instances": len(entries),
        "new_instances": len(results) - len(empty),
        "skipped": skipped,
        "views": sum(e["views"] for e in entries),
        "dropped_views": sum(e["dropped"] for e in entries)
        + sum(r["dropped"] for r in results if r["views"] == 0),
        "instances_without_views": empty,
        "seconds": elapsed,
        "images_per_s": images / elapsed if elapsed > 0 else 0.0,
        "objects": _counts(entries, "object"),
        "interactions": _counts(entries, "interaction"),
    }
    if summary["dropped_views"]:
        summary["dropped_because"] = (
            f"visible object ratio below min_visible_ratio={cfg.min_visible_ratio} after "
            f"{cfg.view_redraws} redraws (lower min_visible_ratio or raise view_redraws, "
            "or set visibility_filter=false)"
        )
    if empty:
        summary["warning"] = (
            f"{len(empty)} instance(s) have no view and were not recorded as done: {', '.join(empty[:10])}"
            f"{' …' if len(empty) > 10 else ''}; {summary['dropped_because']}"
        )
    if cfg.contact_sheet and entries:
        summary["contact_sheet"] = str(write_contact_sheet(out, entries))
    return summary


def _source_object_names(source) -> list[str]:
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


def _build_source(cfg: RenderConfig, body, build_source):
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


def _probe_source(cfg: RenderConfig):
    from render.instance_sources import build_source

    return _build_source(cfg, _body(cfg), build_source)


def _body(cfg: RenderConfig):
    """The configured body model (StackFLOW's defaults: male SMPL-H, neutral SMPL-X)."""
    from hoi.body import build_body_model

    return build_body_model(
        cfg.body, model_dir=cfg.body_model_dir, gender=default_gender(cfg.body, cfg.gender)
    )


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
        folder = out / validate_instance_id(e["instance_id"], where=str(out / MANIFEST))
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
    atomic_write_text(path, manifest_text(list(merged.values())))
    return path


@dataclass(frozen=True)
class MergeTask:
    """``invoke merge``: the rendered folder whose shard manifests are joined (:func:`merge_manifests`)."""

    out: Path  # folder whose manifest.shard*.jsonl files are joined into manifest.jsonl
