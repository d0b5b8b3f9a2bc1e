"""``invoke reconstruct``: the official demo for one real photo (docs/method.md §11).

One image, one object category, and what is known about the photo:

1. keypoints: an OpenPose BODY_25 JSON, or (none given, or ``"detect"``) the offline MediaPipe detector
   (:mod:`train.eval.keypoints`), restricted to the person-mask box when there is a mask; the detection is saved as
   ``keypoints.json`` in OpenPose format;
2. the crop: the demos' integer crop (:func:`train.data.crop.demo_box`, side ``int(1.2 · max(w, h))``) of the
   person mask's box (united with the object mask's when given), or of the keypoints' box without masks;
3. inference (the network mode + the closed-form object pose), then the post-optimisation
   (:func:`train.eval.postopt.postoptimise`, ``recipe`` paper | release | none) against the observations there
   are: the keypoints, EPro-PnP correspondences (``correspondences``, a pickle read by the restricted
   unpickler), and the masks (the silhouette term, ``silhouette=True``, needs both);
4. outputs in ``out``: ``human.ply/.glb``, ``object.ply/.glb`` (camera frame, metres), ``overlay.png``
   (the reconstruction over the input image, the input's size), ``result.json`` (object pose, pelvis,
   body parameters, timings) and ``report.html`` / ``report.md`` (the overlay with a side view, the meshes
   in an offline 3D view).

The object template: ``template`` (a PLY/OBJ, e.g. BEHAVE's ``basketball_f1000.ply``), else the procedural
stand-in of that name (:data:`hoi.objects.DEFAULT_OBJECTS`). Either way it must be the mesh the model's
latent space was built on: its anchor vertices must match the latent space's object anchors.

Camera: ``intrinsics`` (fx, fy, cx, cy) in pixels, else BEHAVE's Kinect intrinsics (the demo photos'),
scaled to the image size. Every input is read and checked before anything is written.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch

from hoi.datasets.masks import find_mask, mask_bbox, read_image, read_mask
from hoi.io.atomic import atomic_write_bytes, atomic_write_json
from hoi.io.paths import input_file
from hoi.objects import DEFAULT_OBJECTS, load_object_mesh, make_default_object
from train.data.crop import crop_affine, demo_box, normalise, warp_image
from train.eval.checkpoint import load_model
from train.eval.evaluate import postopt_config
from train.eval.keypoints import detect_body25, write_openpose_json
from train.eval.observations import real_observations
from train.eval.postopt import postoptimise
from train.report.page import encode_png, overlay_meshes, overlay_panel, write_report

__all__ = [
    "BEHAVE_INTRINSICS",
    "ReconstructTask",
    "camera_matrix",
    "default_intrinsics",
    "format_result",
    "reconstruct_main",
    "resolve_template",
]

# The demos' fixed Kinect Azure intrinsics at 2048 × 1536 (fx, fy, cx, cy), as docs/datasets.md states them.
BEHAVE_INTRINSICS = (979.7844, 979.840, 1018.952, 779.486)
BEHAVE_SIZE = (2048, 1536)
CROP_PADDING = 1.2  # the demos' box side factor (docs/method.md §5.1)
# Smaller photos hold too little of a person to crop, detect keypoints on, or fit.
MIN_IMAGE_SIDE = 32
HUMAN_RGB = (0.55, 0.7, 0.95)
OBJECT_RGB = (0.95, 0.6, 0.3)


def default_intrinsics(width: int, height: int) -> np.ndarray:
    """BEHAVE's intrinsics scaled to a ``width`` × ``height`` image: K (3, 3) pixels."""
    fx, fy, cx, cy = BEHAVE_INTRINSICS
    sx, sy = width / BEHAVE_SIZE[0], height / BEHAVE_SIZE[1]
    return np.array([[fx * sx, 0.0, cx * sx], [0.0, fy * sy, cy * sy], [0.0, 0.0, 1.0]])


def resolve_template(model, object_name: str, template: str | Path | None = None, *, tol: float = 1e-3):
    """The centred :class:`hoi.objects.ObjectTemplate` of ``object_name`` for ``model``.

    ``template`` (a mesh file) or the procedural object of that name; checked against the latent space:
    its vertices at the latent's object-anchor indices must be the latent's anchors (within ``tol`` m).
    Raises KeyError for a name the model does not know, ValueError for a template that does not match.
    """

    names = list(model.object_names)
    if object_name not in names:
        raise KeyError(
            f"--object {object_name!r}: not an object of this model's latent space; it has {names}"
        )
    if template is not None:
        path = input_file(template, "--template")
        tpl = load_object_mesh(path, name=object_name)
        source = str(path)
    elif object_name in DEFAULT_OBJECTS:
        tpl, source = make_default_object(object_name), "the procedural stand-in"
    else:
        raise ValueError(f"--object {object_name!r}: no built-in template; give its mesh with --template PLY")
    label = names.index(object_name)
    idx = model.latent_object_anchor_indices[label].cpu().numpy()
    anchors = model.latent_object_anchors[label].double().cpu().numpy()
    if idx.max() >= len(tpl.vertices):
        raise ValueError(
            f"template {source} has {len(tpl.vertices)} vertices, the latent space indexes vertex "
            f"{idx.max()} "
            f"of {object_name!r}: not the mesh the latent space was built on (give it with --template)"
        )
    err = float(np.abs(tpl.vertices[idx] - anchors).max())
    if err > tol:
        raise ValueError(
            f"template {source} does not match the latent space's {object_name!r} anchors (max error "
            f"{err * 100:.1f} cm): give the mesh the latent space was built on with --template"
        )
    return tpl


def _read_inputs(image, person_mask, object_mask, keypoints, correspondences):
    """Decode the image and check every input file exists before the (slow) model load."""

    image = input_file(image, "--image")
    try:
        rgb = read_image(image)
    except ValueError as err:
        raise ValueError(f"--image {image}: not an image (cannot decode it as JPEG/PNG)") from err
    if min(rgb.shape[:2]) < MIN_IMAGE_SIDE:
        raise ValueError(
            f"--image {image}: {rgb.shape[1]} x {rgb.shape[0]} pixels; a photo needs at least "
            f"{MIN_IMAGE_SIDE} on each side"
        )
    if correspondences is not None:
        input_file(correspondences, "--correspondences")
    for flag, p in (("--person-mask", person_mask), ("--object-mask", object_mask)):
        if p is not None and find_mask(p) is None:
            raise FileNotFoundError(f"{flag} {p}: mask not found (tried .png, .jpg and the path as given)")
    if keypoints not in (None, "detect"):
        input_file(keypoints, "--keypoints")
    return rgb


def camera_matrix(
    intrinsics: tuple[float, float, float, float] | None, width: int, height: int
) -> np.ndarray:
    """K (3, 3) pixels from ``--intrinsics`` (fx, fy, cx, cy), else :func:`default_intrinsics`."""
    if intrinsics is None:
        return default_intrinsics(width, height)
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise ValueError(
            f"--intrinsics {fx:g},{fy:g},{cx:g},{cy:g}: the focal lengths fx, fy must be > 0 and every value "
            "finite (pixels)"
        )
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _detect(rgb: np.ndarray, person_mask, image) -> np.ndarray:

    box = mask_bbox(read_mask(person_mask)) if person_mask is not None else None
    kp = detect_body25(np.ascontiguousarray(rgb[:, :, ::-1]), box=box)
    if not (kp[:, 2] > 0).any():
        raise ValueError(f"--image {image}: the keypoint detector found no person (give --keypoints JSON)")
    return kp


def _crop_box(obs, image) -> tuple[float, float, float, float]:
    """xyxy box to crop: the masks' union, else the keypoints' box."""

    masks = [m[0].numpy() > 0.5 for m in (obs.person_mask, obs.object_mask) if m is not None]
    if masks:
        union = np.logical_or.reduce(masks)
        if not union.any():
            raise ValueError(f"{image}: the masks are empty, so there is no box to crop")
        return mask_bbox(union)
    kp = obs.keypoints[0].numpy() if obs.keypoints is not None else np.zeros((0, 3))
    seen = kp[kp[:, 2] > 0]
    if len(seen) < 2:
        raise ValueError(f"{image}: no masks and fewer than 2 keypoints: nothing to crop around")
    return (*seen[:, :2].min(axis=0), *seen[:, :2].max(axis=0))


def _network_input(rgb, box, K, label: int, run_cfg) -> dict:

    crop = run_cfg.data.crop
    (cx, cy), side = demo_box(box, CROP_PADDING)
    A = crop_affine(np.array([cx, cy], dtype=np.float64), float(side), 0.0, crop.size)
    x = normalise(warp_image(rgb, A, crop.size), release=crop.release_normalisation)
    f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))[None]  # noqa: E731
    return {
        "image": torch.from_numpy(x)[None],
        "box_size": f32(float(side)),
        "box_center": f32([cx, cy]),
        "focal": f32([K[0, 0], K[1, 1]]),
        "principal": f32([K[0, 2], K[1, 2]]),
        "object_label": torch.tensor([label]),
    }


def _observations(K, rgb, image, keypoints, correspondences, person_mask, object_mask):
    """(:class:`train.eval.observations.Observations` (B = 1), the detected (25, 3) keypoints or None)."""

    height, width = rgb.shape[:2]
    detected = _detect(rgb, person_mask, image) if keypoints in (None, "detect") else None
    # real_observations reads every file (keypoints, pickle, masks) and checks the sizes; detected
    # keypoints are put in as an array afterwards.
    obs = real_observations(
        K,
        keypoints=None if detected is not None else keypoints,
        correspondences=correspondences,
        person_mask=person_mask,
        object_mask=object_mask,
        image_size=(width, height),
    )
    if detected is not None:
        obs = replace(obs, keypoints=torch.as_tensor(detected, dtype=torch.float32)[None])
    return obs, detected


@dataclass(frozen=True)
class ReconstructTask:
    """``invoke reconstruct``: one photo, its object, what else is known about the photo, and the recipe."""

    checkpoint: Path  # a training checkpoint (RUN_DIR/checkpoints/best.pt or last.pt)
    image: Path  # the photo (JPEG/PNG)
    object_: str  # the object category, one of the model's latent space
    # the object's mesh (PLY/OBJ) the latent space was built on (default: the procedural one)
    template: Path | None = None
    # person mask (8-bit, > 127 = person); crops the photo and feeds the silhouette term
    person_mask: Path | None = None
    object_mask: Path | None = None  # visible-object mask (8-bit)
    keypoints: str | None = None  # OpenPose BODY_25 JSON, or 'detect' (the default: run the offline detector)
    correspondences: Path | None = None  # EPro-PnP pickle {x3d, x2d, w2d} of the object
    out: Path | None = None  # output folder (default out/reconstruct/<image stem>)
    recipe: Literal["paper", "release", "none"] = "paper"  # post-optimisation
    silhouette: bool = False  # add the silhouette term (needs both masks)
    # fx,fy,cx,cy in pixels (default: BEHAVE's Kinect intrinsics scaled to the image)
    intrinsics: tuple[float, float, float, float] | None = None
    device: str = "cpu"  # cpu | cuda
    # key=value override of the recipe's post-optimisation YAML (configs/eval/)
    overrides: tuple[str, ...] = ()


def reconstruct_main(
    checkpoint: str | Path,
    image: str | Path,
    object_name: str,
    person_mask: str | Path | None = None,
    object_mask: str | Path | None = None,
    keypoints: str | Path | None = None,
    correspondences: str | Path | None = None,
    out: str | Path = "reconstruction",
    recipe: str = "paper",
    silhouette: bool = False,
    *,
    template: str | Path | None = None,
    intrinsics: tuple[float, float, float, float] | None = None,
    overrides=(),
    device: str = "cpu",
) -> dict:
    """Reconstruct one photo (module docstring); returns ``result.json``'s content."""

    if recipe not in ("paper", "release", "none"):
        raise ValueError(f"--recipe must be paper, release or none, got {recipe!r}")
    if silhouette and (person_mask is None or object_mask is None or recipe == "none"):
        raise ValueError("--silhouette needs --person-mask and --object-mask and a recipe other than none")
    rgb = _read_inputs(image, person_mask, object_mask, keypoints, correspondences)
    height, width = rgb.shape[:2]
    K = camera_matrix(intrinsics, width, height)
    pcfg = postopt_config(recipe, silhouette, overrides) if recipe != "none" else None
    model, run_cfg = load_model(checkpoint, device)
    tpl = resolve_template(model, object_name, template)
    obs, detected = _observations(K, rgb, image, keypoints, correspondences, person_mask, object_mask)
    label = list(model.object_names).index(object_name)
    batch = {
        k: v.to(device) for k, v in _network_input(rgb, _crop_box(obs, image), K, label, run_cfg).items()
    }
    obs = obs.to(device)

    t0 = time.perf_counter()
    params = model.predict(batch)
    seconds = {"inference": time.perf_counter() - t0, "postopt": 0.0, "silhouette": 0.0}
    steps, terms = 0, ()
    if pcfg is not None:
        res = postoptimise(
            model, batch, obs, pcfg, init=params, object_meshes={object_name: (tpl.vertices, tpl.faces)}
        )
        params, steps, terms = res.params, res.steps, res.terms
        seconds.update(postopt=res.seconds, silhouette=res.seconds_silhouette)
    human = params["vertices"][0].double().cpu().numpy()
    R_obj = params["R_obj"][0].double().cpu().numpy()
    t_obj = params["t_obj"][0].double().cpu().numpy()
    obj = tpl.vertices @ R_obj.T + t_obj
    if not (np.isfinite(human).all() and np.isfinite(obj).all()):
        raise FloatingPointError(f"{image}: the reconstruction is not finite (recipe {recipe})")
    result = {
        "image": str(image),
        "object": object_name,
        "recipe": recipe,
        "silhouette": bool(silhouette),
        "keypoints": "detected (keypoints.json)" if detected is not None else str(keypoints),
        "correspondences": str(correspondences) if correspondences is not None else None,
        "K": K.tolist(),
        "R_obj": R_obj.tolist(),
        "t_obj": t_obj.tolist(),
        "t_hoi": params["t_hoi"][0].double().cpu().tolist(),
        "shape": params["shape"][0].double().cpu().tolist(),
        "pose": params["pose"][0].double().cpu().tolist(),
        "postopt_steps": steps,
        "postopt_terms": list(terms),
        "seconds": seconds,
    }
    meshes = {
        "human": (human, model.body.faces.cpu().numpy(), HUMAN_RGB),
        "object": (obj, tpl.faces, OBJECT_RGB),
    }
    _write_outputs(Path(out), rgb, K, meshes, result, detected)
    return result


def _write_outputs(out: Path, rgb, K, meshes: dict, result: dict, detected) -> None:
    """``keypoints.json`` (when detected), ``overlay.png``, ``result.json`` and the report page in ``out``;
    meshes: name → (vertices (V, 3) camera frame, faces, RGB)."""

    out.mkdir(parents=True, exist_ok=True)
    if detected is not None:
        write_openpose_json(out / "keypoints.json", detected)
    atomic_write_bytes(out / "overlay.png", encode_png(overlay_meshes(rgb, K, list(meshes.values()))))
    atomic_write_json(out / "result.json", result)
    panel = overlay_panel(*_small(rgb, K), list(meshes.values()))
    label = f"{result['object']}, recipe {result['recipe']}" + (
        " + silhouette" if result["silhouette"] else ""
    )
    write_report(
        out,
        title=f"Reconstruction: {Path(result['image']).name} ({result['object']})",
        tables=[],
        samples=[],
        overlays=[{"label": label, "image": panel}],
        meshes=meshes,
        notes=[
            f"Object {result['object']} at t = ({', '.join(f'{v:.3f}' for v in result['t_obj'])}) m, "
            "camera frame.",
            "Seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in result["seconds"].items()),
        ],
    )


def _small(rgb: np.ndarray, K: np.ndarray, max_side: int = 768) -> tuple[np.ndarray, np.ndarray]:
    """The image at most ``max_side`` px high for the report (and K to match)."""

    s = min(1.0, max_side / rgb.shape[0])
    if s == 1.0:
        return rgb, K
    # cv2.resize maps pixel centres x → (x + 0.5)·s − 0.5, so K scales about the corner, not the centre.
    S = np.array([[s, 0.0, 0.5 * (s - 1)], [0.0, s, 0.5 * (s - 1)], [0.0, 0.0, 1.0]])
    return cv2.resize(rgb, None, fx=s, fy=s, interpolation=cv2.INTER_AREA), S @ K


def format_result(result: dict) -> str:
    """A short printed summary of ``result.json``."""
    t = ", ".join(f"{v:.3f}" for v in result["t_obj"])
    sec = ", ".join(f"{k} {v:.2f} s" for k, v in result["seconds"].items())
    terms = ", ".join(result.get("postopt_terms") or []) or "none"
    return f"{result['object']}: t_obj = ({t}) m; {result['postopt_steps']} post-opt steps (terms: {terms}); {sec}"
