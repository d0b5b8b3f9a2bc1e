"""Training data sources named ``kind:PATH``: one list of samples each, in the camera frame, filtered.

Kinds:

* ``suite:DIR``: a dataset written by ``invoke render`` (:class:`hoi.datasets.suite.SuiteDataset`).
  ``DIR/split.json`` (``{"train": [ids], "test": [ids]}``) is used when present; otherwise each instance
  goes to ``test`` with probability ``test_fraction`` from a seed of (seed, instance id), so every
  view of an instance lands on the same side.
* ``official-aug:DIR``: StackFLOW's ``rendered_images/`` layout (:class:`OfficialAugDataset`); training
  data only (its ``test`` split is empty).
* ``behave:ROOT``: real BEHAVE frames, all Kinects, official ``split.json`` split; the male SMPL-H body
  for every subject (docs/method.md §1). ``behave_gender`` (``data.behave_gender``) says what the female subjects
  (6, 7, 8) get: ``male_refit`` (default, the release's protocol: StackFLOW's ``smplh_betas_male``) their
  fitted female betas re-fitted to the male model (:mod:`hoi.body.refit`; needs ``SMPLH_FEMALE.npz``
  next to the male model file), once per frame and cached in ``refit_cache`` (default
  ``ROOT/smplh_betas_male.npz``); ``fit_betas`` the fitted betas unchanged on the male model (the
  behaviour before the switch; female shapes come out wrong). The world translation is the fit's in
  both, as in the release. The full object mask is ``k<c>.obj_rend_full`` (full resolution) or
  StackFLOW's half-resolution ``object_coor_maps/…/k<c>.mask_full.jpg``.
* ``wds:PATH_OR_PATTERN``: WebDataset shards of a suite dataset (:mod:`train.data.wds`): the same
  samples, ids and split as the folder it came from; read by random access or streamed.
* ``intercap:ROOT``: real InterCap frames, six cameras, neutral SMPL-X, split from
  ``intercap_split`` (default ``ROOT/intercap_split.json``, StackFLOW's file: the split cannot be
  re-derived, docs/datasets.md §2.6); full masks ``object_coor_maps/…/obj_full_mask/<frame>.jpg`` (half res).

A :class:`Sample` is one (source, instance, view) with its image and mask paths and the instance in
the camera frame. Samples below ``min_visible_ratio`` are dropped; a source left empty raises an error
that names the source, its count before filtering and the setting to change.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from hoi.body.refit import cached_refit
from hoi.body.smplx_body import SMPLXBody, resolve_model_file
from hoi.datasets.behave import BehaveDataset
from hoi.datasets.intercap import InterCapDataset, intercap_split_sequences
from hoi.datasets.masks import amodal_and_visible, find_mask, read_mask, visible_ratio
from hoi.datasets.suite import OfficialAugDataset, SuiteDataset
from hoi.instance import HOIInstance, instance_from_annotation
from hoi.templates import TemplateLibrary
from train.data.sample import KINDS, Role, Sample, Source, parse_source, suite_split, view_sample
from train.data.shards import wds_samples

__all__ = [
    "BEHAVE_GENDERS",
    "BEHAVE_REFIT_CACHE",
    "KINDS",
    "FrameInstances",
    "Sample",
    "Source",
    "frame_instances",
    "load_source",
    "parse_source",
    "suite_split",
    "view_sample",
]

BehaveGender = Literal["male_refit", "fit_betas"]
BEHAVE_GENDERS: tuple[str, ...] = ("male_refit", "fit_betas")
BEHAVE_REFIT_CACHE = "smplh_betas_male.npz"
"""Default refit cache, under the BEHAVE root (next to StackFLOW's derived ``openpose/``, ``epro_pnp/``)."""


def load_source(
    spec: str,
    role: Role,
    *,
    split: Literal["train", "test"] = "train",
    min_visible_ratio: float = 0.3,
    seed: int = 0,
    test_fraction: float = 0.1,
    body=None,
    intercap_split: Path | None = None,
    allow_empty: bool = False,
    behave_gender: BehaveGender = "male_refit",
    refit_cache: Path | None = None,
) -> Source:
    """Read, split and filter one source. ``body`` is the body model (needed by behave / intercap, and
    by official-aug files with smplx ``transl``). ``allow_empty``: return an empty source instead of
    raising (validation sets, where e.g. augmented data has no test split). ``behave_gender`` and
    ``refit_cache``: the female BEHAVE subjects' betas (module docstring); other kinds ignore them."""
    if role not in ("real", "augmented"):
        raise ValueError(f"data source {spec!r}: role {role!r} must be 'real' or 'augmented'")
    if split not in ("train", "test"):
        raise ValueError(f"data source {spec!r}: split {split!r} must be 'train' or 'test'")
    kind, path = parse_source(spec)
    if kind == "suite":
        samples, templates, notes = _suite(spec, path, role, split, seed, test_fraction)
    elif kind == "official-aug":
        samples, templates, notes = _official(spec, path, role, split, body)
    elif kind == "behave":
        samples, templates, notes = _behave(spec, path, role, split, body, behave_gender, refit_cache)
    elif kind == "wds":
        samples, templates, notes = wds_samples(spec, str(path), role, split, seed, test_fraction)
    else:
        samples, templates, notes = _intercap(spec, path, role, split, body, intercap_split)
    before = len(samples)
    kept = [s for s in samples if s.visible_ratio >= min_visible_ratio]
    if not kept and not allow_empty:
        why = (
            "it has no samples at all"
            if before == 0
            else f"all {before} have visible_ratio < {min_visible_ratio}"
        )
        raise ValueError(
            f"data source {spec!r} ({role}, split {split!r}): no samples after filtering; {before} before "
            f"the visible-ratio filter ({why}). Lower data.min_visible_ratio, check the split "
            f"(data.test_fraction / split.json), or drop the source."
        )
    return Source(spec, kind, path, role, split, kept, before, templates, notes)


# --- suite ---------------------------------------------------------------------------------------------


def _suite(spec, path, role, split, seed, test_fraction):

    ds = SuiteDataset(path)
    ids = ds.instance_ids()
    chosen, note = suite_split(path, ids, split, seed, test_fraction)
    samples = []
    for key in ids:
        if key not in chosen:
            continue
        for v in ds.views(key):
            samples.append(
                view_sample(
                    spec,
                    role,
                    key,
                    v,
                    ds.view(key, v),
                    sample_id=f"{path.name}/{key}/k{v:02d}",
                    image=ds.view_path(key, v, "color"),
                    person_mask=ds.view_path(key, v, "person_mask"),
                    object_mask=ds.view_path(key, v, "object_mask_full"),
                )
            )
    try:
        templates = ds.templates()
    except FileNotFoundError:
        templates = None
    return samples, templates, [note]


# --- official augmented layout ----------------------------------------------------------------------------


def _official(spec, path, role, split, body):

    ds = OfficialAugDataset(path, body=body)
    samples = []
    if split == "train":  # augmented data is training data only
        for key, v in ds.items():
            person, obj = ds.mask_paths(key, v)
            samples.append(
                view_sample(
                    spec,
                    role,
                    key,
                    v,
                    ds.view(key, v),
                    sample_id=f"{key}/k{v:02d}",
                    image=ds.image_path(key, v),
                    person_mask=person,
                    object_mask=obj,
                )
            )
    return samples, None, ["official augmented layout: visible ratio estimated from the masks"]


# --- real datasets --------------------------------------------------------------------------------------------


def _need_body(spec: str, body, name: str):
    if body is None:
        raise ValueError(
            f"data source {spec!r}: needs the {name} body model (pass body=, e.g. "
            f"build_body_model('{name}', model_dir=...)); the pelvis J0 depends on the shape"
        )
    if body.name != name:
        raise ValueError(f"data source {spec!r}: expects a {name} body model, got {body.name!r}")


def _mask(path: Path) -> np.ndarray:
    """(H, W) bool mask (:func:`hoi.datasets.masks.read_mask`); a missing or broken file is a ValueError."""

    try:
        return read_mask(path)
    except (FileNotFoundError, ValueError) as err:
        raise ValueError(f"cannot read mask {path}: {err}") from None


def _visible_ratio(visible: Path | None, full: Path, full_scale: float) -> float:
    """|visible object mask| / |amodal mask| at the visible mask's (full) resolution; 1 without a visible mask."""
    if visible is None:
        return 1.0
    vis = _mask(visible)
    amodal, shown = amodal_and_visible(_mask(full), full_scale, vis.shape, visible=vis, source=full)
    return visible_ratio(shown, amodal)


def _unoccluded_ratio(full: Path, person: Path, full_scale: float) -> float:
    """1 − |amodal object ∩ person| / |amodal object|, at the person mask's full resolution: StackFLOW's visible
    ratio where a dataset has no visible object mask (InterCap, BEHAVE-Ext; docs/method.md §8)."""
    per = _mask(person)
    amodal, shown = amodal_and_visible(_mask(full), full_scale, per.shape, person=per, source=full)
    return visible_ratio(shown, amodal)


def _camera_sample(spec, role, ann, body, sample_id, person, full, scale, visible, templates, *,
                   occluder: Path | None = None):  # fmt: skip

    inst = instance_from_annotation(ann, body, sample_id.replace("/", "_"), source=ann.dataset)
    inst = inst.in_frame(ann.R_wc, ann.t_wc)
    if ann.object_name not in templates:
        templates[ann.object_name] = ann.object_template
    return Sample(
        source=spec,
        role=role,
        instance_id=f"{ann.sequence}/{ann.frame}",
        view=int(ann.camera),
        sample_id=sample_id,
        image_path=Path(ann.image_path),
        person_mask_path=person,
        object_mask_path=full,
        instance=inst,
        K=np.asarray(ann.K, dtype=np.float64),
        width=int(ann.image_size[0]),
        height=int(ann.image_size[1]),
        visible_ratio=(
            _unoccluded_ratio(full, occluder, scale)
            if visible is None and occluder is not None
            else _visible_ratio(visible, full, scale)
        ),
        object_mask_scale=scale,
        body_key=f"{spec}|{ann.sequence}/{ann.frame}",
    )


def _mesh_templates(paths: dict[str, Path]):

    lib = TemplateLibrary(procedural_fallback=False)
    for name, p in paths.items():
        lib.add_mesh(name, p)
    return lib


def _behave(spec, path, role, split, body, behave_gender, refit_cache):

    _need_body(spec, body, "smplh")
    if behave_gender not in BEHAVE_GENDERS:
        raise ValueError(
            f"data source {spec!r}: data.behave_gender is {behave_gender!r}; "
            f"expected one of {list(BEHAVE_GENDERS)}"
        )
    ds = BehaveDataset(path)
    found, skipped = [], 0
    for k in range(4):
        for ann in ds.annotations(split=split, camera=k, on_missing="skip"):
            person = find_mask(ds.person_mask_path(ann.sequence, ann.frame, k))
            full, scale = find_mask(ds.object_full_mask_path(ann.sequence, ann.frame, k)), 1.0
            if full is None:
                half = ds.full_mask_half_path(ann.sequence, ann.frame, k)
                full, scale = (half, 2.0) if half.is_file() else (None, 1.0)
            if person is None or full is None or ann.image_path is None or not ann.image_path.is_file():
                skipped += 1
                continue
            found.append(
                (ann, person, full, scale, find_mask(ds.object_mask_path(ann.sequence, ann.frame, k)))
            )
    notes = [f"official split.json ({split}), Kinects 0-3, male SMPL-H"]
    refit = {}
    if behave_gender == "male_refit":
        cache = Path(refit_cache) if refit_cache is not None else path / BEHAVE_REFIT_CACHE
        refit, note = _female_refit(spec, [f[0] for f in found], body, cache)
        notes += [note] if note else []
    elif any(f[0].gender == "female" for f in found):
        notes.append(
            "female subjects: fitted betas used unchanged on the male SMPL-H (behave_gender fit_betas)"
        )
    samples, templates = [], {}
    for ann, person, full, scale, visible in found:
        key = f"{ann.sequence}/{ann.frame}"
        if key in refit:  # the camera views of a frame share its body: refit once, used by each
            ann = dataclasses.replace(ann, betas=refit[key])
        sid = f"behave/{ann.img_id}"
        samples.append(_camera_sample(spec, role, ann, body, sid, person, full, scale, visible, templates))
    if skipped:
        notes.append(f"{skipped} frames skipped: no image, person mask or full object mask")
    return samples, _mesh_templates(templates), notes


# --- one instance per frame (the fits only): what the latent space is fitted on ------------------------


@dataclasses.dataclass(frozen=True)
class FrameInstances:
    """One instance per annotated frame of a real source's split: ``instances`` by ``<sequence>/<frame>``
    (camera frame of the first camera that has the frame; the offsets the latent space encodes are
    camera-independent), the dataset's object scans, and notes for the report."""

    instances: dict[str, HOIInstance]
    templates: TemplateLibrary
    notes: list[str]


def frame_instances(
    spec: str,
    split: Literal["train", "test"],
    *,
    body,
    intercap_split: Path | None = None,
    behave_gender: BehaveGender = "male_refit",
    refit_cache: Path | None = None,
) -> FrameInstances:
    """The frames of a ``behave:`` or ``intercap:`` source's ``split`` as instances, built as the training
    samples of those frames build theirs (the same split files, body models and female-BEHAVE betas), from
    the fits alone: no image or mask is read, so a plain release download is enough."""
    kind, path = parse_source(spec)
    if kind == "behave":
        _need_body(spec, body, "smplh")
        ds = BehaveDataset(path)
        anns = [a for k in range(4) for a in ds.annotations(split=split, camera=k, on_missing="skip")]
        notes = [f"official split.json ({split}), male SMPL-H"]
    elif kind == "intercap":
        _need_body(spec, body, "smplx")
        split_path, sequences = intercap_split_sequences(spec, path, split, intercap_split)
        ds = InterCapDataset(path)
        anns = [a for cam in range(1, 7) for a in ds.annotations(sequences, camera=cam, on_missing="skip")]
        notes = [f"split {split_path.name} ({split}), neutral SMPL-X"]
    else:
        raise ValueError(f"data source {spec!r}: frame instances are read from behave: or intercap: sources")
    first = {}
    for ann in anns:  # the first camera that has the frame
        first.setdefault(f"{ann.sequence}/{ann.frame}", ann)
    refit = {}
    if kind == "behave" and behave_gender == "male_refit":
        cache = Path(refit_cache) if refit_cache is not None else path / BEHAVE_REFIT_CACHE
        refit, note = _female_refit(spec, list(first.values()), body, cache)
        notes += [note] if note else []
    instances, scans = {}, {}
    for key, ann in first.items():
        if key in refit:
            ann = dataclasses.replace(ann, betas=refit[key])
        inst = instance_from_annotation(ann, body, key.replace("/", "_"), source=ann.dataset)
        instances[key] = inst.in_frame(ann.R_wc, ann.t_wc)
        scans.setdefault(ann.object_name, ann.object_template)
    return FrameInstances(instances, _mesh_templates(scans), notes)


def _female_refit(spec, anns, body, cache: Path) -> tuple[dict[str, np.ndarray], str]:
    """``{"<sequence>/<frame>": male betas (10,)}`` for the female frames of ``anns`` (one entry per frame,
    whatever the camera), from the cache ``cache`` or :func:`hoi.body.refit.cached_refit`; and a note.

    Ranks that load the source together all compute a missing entry (the refit is deterministic) and
    write the cache atomically: the last complete file wins, none is ever half-written."""

    frames = {f"{a.sequence}/{a.frame}": a for a in anns if a.gender == "female"}
    if not frames:
        return {}, ""
    female = _female_smplh(spec, body, len(frames))
    keys = sorted(frames)
    betas = np.stack([frames[k].betas for k in keys])
    pose = np.stack([frames[k].pose_rotmat[:22] for k in keys])
    try:
        male, info = cached_refit(cache, female, body, keys, betas, pose)
    except OSError as err:
        raise OSError(
            f"data source {spec!r}: cannot write the refit cache {cache} ({err}); set data.behave_refit_cache "
            "to a writable .npz path"
        ) from err
    stale = ", stale cache rebuilt" if info["stale"] else ""
    note = (
        f"female subjects: betas of {len(keys)} frames refit to the male SMPL-H ({info['computed']} computed, "
        f"{info['cached']} from {cache}{stale})"
    )
    return dict(zip(keys, male)), note


def _female_smplh(spec, body, count: int):
    """The female SMPL-H (float64) next to the male model file of ``body``; clear errors when it cannot be."""

    model_file, gender = getattr(body, "model_file", None), getattr(body, "gender", None)
    switch = "or set data.behave_gender: fit_betas to use the fitted betas unchanged"
    if gender != "male" or model_file is None:
        raise ValueError(
            f"data source {spec!r}: data.behave_gender 'male_refit' (the release's protocol) refits the female "
            f"subjects' betas to the male SMPL-H, but the body model is {gender!r} SMPL-H "
            f"({model_file or 'no model file'}); build it with gender='male', {switch}"
        )
    try:
        path = resolve_model_file("smplh", Path(model_file).parent, "female")
    except (FileNotFoundError, ValueError) as err:
        raise FileNotFoundError(
            f"data source {spec!r}: {count} frames of female subjects need the female SMPL-H to refit their "
            f"betas to the male model (data.behave_gender 'male_refit', the release's protocol): {err}. Put "
            f"SMPLH_FEMALE.npz next to {model_file}, {switch}"
        ) from err
    return SMPLXBody("smplh", path, gender="female", dtype=torch.float64).to(body.device)


def _intercap(spec, path, role, split, body, split_file):

    _need_body(spec, body, "smplx")
    split_path, sequences = intercap_split_sequences(spec, path, split, split_file)
    ds = InterCapDataset(path)
    samples, templates, skipped = [], {}, 0
    for cam in range(1, 7):
        for ann in ds.annotations(sequences, camera=cam, on_missing="skip"):
            person = ds.person_mask_path(ann.sequence, cam, ann.frame)
            full = ds.full_mask_path(ann.sequence, cam, ann.frame)
            if not person.is_file() or not full.is_file() or ann.image_path is None:
                skipped += 1
                continue
            sid = f"intercap/{ann.img_id}"
            samples.append(
                _camera_sample(
                    spec, role, ann, body, sid, person, full, 2.0, None, templates, occluder=person
                )
            )
    notes = [
        f"split {split_path.name} ({split}), cameras 1-6, neutral SMPL-X, visible ratio = 1 − amodal object ∩ "
        "person mask (docs/method.md §8)"
    ]
    if skipped:
        notes.append(f"{skipped} frames skipped: no person mask or full object mask")
    return samples, _mesh_templates(templates), notes
