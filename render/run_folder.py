"""A render run's folder: the settings that decide its bytes (:func:`fingerprint`, ``run.json``), the checks
a resume must pass, the manifest, the contact sheet and the run's summary.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import yaml

from hoi.config import config_from_dict, config_to_dict, flat_dict, save_config
from hoi.datasets.suite import (
    FORMAT_VERSION,
    MANIFEST,
    manifest_text,
    validate_instance_id,
)
from hoi.datasets.suite import read_manifest as suite_read_manifest
from hoi.io.atomic import atomic_write_json, atomic_write_text
from hoi.io.bounds import read_json
from hoi.templates import TEMPLATES_FILE, TemplateLibrary
from render.config import RenderConfig
from render.images import contact_sheet, mask_overlay, write_image
from render.instance_render import source_object_names

RUN_FILE = "run.json"


# Settings that change no instance's bytes: where it goes, how fast, how much, the preview, where it runs.
_NOT_FINGERPRINTED = (
    *("out", "workers", "shard", "instances", "first_instance", "contact_sheet"),
    *("executor", "ray_address"),
)


def fingerprint(cfg: RenderConfig) -> dict:
    """The flat ``{key: value}`` of every setting that decides the bytes of a run folder's instances.

    The source root is recorded resolved, so the same folder reached by another path is the same run.
    """

    flat = flat_dict(config_to_dict(cfg))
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


def check_resume(out: Path, cfg: RenderConfig, suffix: str, has_instances: bool) -> dict:
    """The recorded fingerprint must match ``cfg``; a folder of an older version falls back to its
    ``config.yaml``. Raises ValueError naming the keys that differ."""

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


def check_templates_unchanged(out: Path, templates) -> None:
    """A resume must render with the meshes the run started with (a source's scan may have changed)."""

    if not (out / TEMPLATES_FILE).is_file():
        return
    old = TemplateLibrary.load(out).records
    for name, rec in templates.records.items():
        if name in old and (old[name].kind, old[name].sha256) != (rec.kind, rec.sha256):
            raise ValueError(
                f"{out / TEMPLATES_FILE}: template {name!r} differs from the one this run started with "
                f"({old[name].path or old[name].kind} vs {rec.path or rec.kind}); render into a new --out"
            )


def shard_suffix(shard: tuple[int, int]) -> str:
    """``.shardIII-of-NNN`` of shard I of N (empty for one shard): shards share the folder, each with its
    own config and manifest."""
    i, n = shard
    return "" if n == 1 else f".shard{i:03d}-of-{n:03d}"


def start_run(out: Path, cfg: RenderConfig, source, *, started: bool, folder: Path) -> None:
    """Check a run's settings against a started one, resolve the source's meshes (a missing one fails
    before any write), then create ``folder`` and write the run's files: ``config[suffix].yaml``,
    ``run.json`` and the templates (the meshes travel with the dataset, :mod:`hoi.templates`)."""
    suffix = shard_suffix(cfg.shard)
    run_fp = check_resume(out, cfg, suffix, started)
    templates = source.templates()
    if cfg.source != "synthetic":
        templates.subset(source_object_names(source))
    if started:
        check_templates_unchanged(out, templates)
    folder.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / f"config{suffix}.yaml")
    atomic_write_json(out / RUN_FILE, {"fingerprint": run_fp})
    templates.save(out)


def check_paths(cfg: RenderConfig) -> Path:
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


def read_manifest(path: Path) -> list[dict]:
    """Manifest entries (:func:`hoi.datasets.suite.read_manifest`); a torn last line is dropped."""
    return suite_read_manifest(path)


def run_summary(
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


def _counts(entries: list[dict], key: str) -> dict:
    out: dict = {}
    for e in entries:
        out[e.get(key, "")] = out.get(e.get(key, ""), 0) + 1
    return dict(sorted(out.items()))


def write_contact_sheet(out: Path, entries: list[dict], *, max_instances: int = 8) -> Path:
    """``contact_sheet.png``: colour, mask overlay and depth of the first view of some instances."""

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
