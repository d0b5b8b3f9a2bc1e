"""WebDataset shards of a suite dataset: ``--layout webdataset``, ``invoke convert``, and the shard reader.

Shard folder (``DIR``)::

    DIR/shard-000000.tar          shard_size instances; members in a fixed order (below)
    DIR/shard-000000.json         that shard's record: instances, sample keys, counts, bytes, sha256, entries
    DIR/index.json                every shard record, the dataset name and the totals (rebuilt from records)
    DIR/manifest.jsonl            the folder layout's manifest (same bytes), DIR/templates.json + templates/,
    DIR/config.yaml, DIR/run.json, DIR/split.json   side files, copied verbatim

Members of one instance ``ID`` (a WebDataset sample key is the member name up to its first dot, so ids
with a dot are refused): ``ID.instance.json``, then per view ``ID_kVV.color.jpg`` (or ``.png``),
``.person_mask.png``, ``.object_mask.png``, ``.object_mask_full.png``, ``.depth.exr``,
``.object_coords.exr``, ``.params.json``. Member bytes are the folder layout's file bytes, so a folder
converts to shards and back byte for byte (:func:`convert_to_webdataset`, :func:`convert_from_webdataset`).

Tar bytes are deterministic (mtime 0, uid/gid 0, no user names, mode 0644, fixed order): the same seed
gives the same shards, whether rendered directly or converted. Each tar is written to a temporary file,
flushed and renamed; its record is written after it, so a shard counts as finished only when both exist
and agree (a resume redoes any other shard).

``--layout webdataset`` (:func:`render_webdataset`) renders each instance into ``DIR/.staging/`` with the
ordinary renderer (local, worker pool or Ray), and packs a shard as soon as all its instances are in;
shard ``j`` holds source keys ``j·N … (j+1)·N − 1`` (sorted source order), and ``--shard I/N`` takes the
shards with ``j % N == I``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import tarfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

from tqdm import tqdm

from hoi.config import PositiveInt
from hoi.datasets.suite import (
    INSTANCE_FILE,
    MANIFEST,
    SuiteDataset,
    append_manifest,
    inside,
    manifest_text,
    read_instance_json,
    read_manifest,
    shard_manifest_name,
    validate_instance_id,
    view_index,
)
from hoi.io.atomic import atomic_path, atomic_write_json, atomic_write_text, fsync_path
from hoi.io.bounds import MAX_TAR_MEMBER_BYTES, FileLimitError
from hoi.jobs.failures import InstanceFailures
from render.instance_render import (
    InstanceRenderer,
    probe_source,
    render_keys,
)
from render.run_folder import (
    check_paths,
    run_summary,
    start_run,
)

__all__ = [
    "INDEX_FILE",
    "WDS_FORMAT",
    "ConvertTask",
    "check_member_size",
    "convert",
    "convert_from_webdataset",
    "convert_to_webdataset",
    "instance_members",
    "member_to_file",
    "read_index",
    "read_shard",
    "render_webdataset",
    "shard_name",
    "write_tar",
]

INDEX_FILE = "index.json"
WDS_FORMAT = "hoi-suite-webdataset"
WDS_VERSION = 1
STAGING = ".staging"
# Dataset-level files that travel next to the shards, verbatim.
SIDE_FILES = ("templates.json", "split.json", "run.json", "config.yaml")
SIDE_DIRS = ("templates",)
_VIEW_FILE = re.compile(r"(k\d{2,})_([a-z_]+\.[a-z0-9]+)")


def shard_name(j: int) -> str:
    return f"shard-{j:06d}.tar"


def _wds_id(key: str, *, where: str) -> str:
    validate_instance_id(key, where=where)
    if "." in key:
        raise ValueError(
            f"{where}: instance_id {key!r} contains '.', which WebDataset reads as the start of a member's "
            "extension; use the folder layout or rename the instances"
        )
    return key


# --- members ------------------------------------------------------------------------------------------------


def _in_dataset(root: Path, path: Path) -> Path:
    """``path`` resolved and checked to lie inside the dataset ``root``: a symlink that leaves the dataset
    is refused (ValueError naming both), so a conversion never copies what it points at."""
    return inside(root, path, what="file", folder="the dataset")


def instance_members(folder: Path, key: str) -> list[tuple[str, bytes]]:
    """``(member name, bytes)`` of one published instance folder, in shard order: ``instance.json``,
    then each view's files in view order and the folder's file order (sorted names). Every file must lie
    inside the dataset (``folder``'s parent), symlinks resolved."""
    _wds_id(key, where=str(folder))
    _in_dataset(folder.parent, folder)
    _in_dataset(folder.parent, folder / INSTANCE_FILE)
    _, record = read_instance_json(folder / INSTANCE_FILE, key=key)
    members = [(f"{key}.instance.json", (folder / INSTANCE_FILE).read_bytes())]
    views = {name: [] for name in record.get("views", [])}
    for p in sorted(folder.iterdir()):
        if p.name == INSTANCE_FILE:
            continue
        _in_dataset(folder.parent, p)
        m = _VIEW_FILE.fullmatch(p.name)
        if not m or m.group(1) not in views or not p.is_file():
            raise ValueError(
                f"{p}: not a view file of {folder / INSTANCE_FILE} (kVV_kind.ext of a listed view)"
            )
        views[m.group(1)].append((f"{key}_{m.group(1)}.{m.group(2)}", p.read_bytes()))
    for name, files in views.items():
        if not files:
            raise ValueError(f"{folder}: view {name} is listed in {INSTANCE_FILE} but has no files")
        members += files
    return members


def member_to_file(member: str, *, where: str = "shard") -> tuple[str, str]:
    """``(instance id, file name in its folder)`` of a member name (inverse of :func:`instance_members`)."""
    key, dot, ext = member.partition(".")
    if not dot or "/" in member:
        raise ValueError(f"{where}: member {member!r} is not KEY.EXT")
    if ext == INSTANCE_FILE:
        return _wds_id(key, where=where), INSTANCE_FILE
    inst, _, view = key.rpartition("_")
    view_index(view, where=f"{where}: member {member!r}")
    return _wds_id(inst, where=where), f"{view}_{ext}"


def write_tar(path: Path, members: list[tuple[str, bytes]]) -> tuple[int, str]:
    """Write ``members`` as a deterministic tar at ``path`` (temporary file, fsync, rename).
    Returns (bytes, sha256)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            tar.addfile(info, io.BytesIO(data))
    data = buf.getvalue()
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
    return len(data), hashlib.sha256(data).hexdigest()


def check_member_size(shard: str | Path, info: tarfile.TarInfo) -> None:
    """Raise FileLimitError naming the shard and member when its header declares more than
    ``MAX_TAR_MEMBER_BYTES``: checked before the member is read, which allocates its declared size."""
    if info.size > MAX_TAR_MEMBER_BYTES:
        raise FileLimitError(
            f"{shard}: member {info.name!r} declares {info.size:,} bytes, over the limit of "
            f"{MAX_TAR_MEMBER_BYTES:,} (MAX_TAR_MEMBER_BYTES); refusing to read it"
        )


def read_shard(path: str | Path, *, data: bool = True) -> list[tuple[str, bytes]]:
    """``(member name, bytes)`` of every regular member of a shard, in order; errors name the file.

    Each header is checked (a regular file, at most ``MAX_TAR_MEMBER_BYTES``) before its member is read;
    ``data=False`` checks the headers only and returns the names with empty bytes."""
    path = Path(path)
    try:
        with tarfile.open(path, mode="r:") as tar:
            out = []
            for info in tar:
                if not info.isreg():
                    raise ValueError(f"{path}: member {info.name!r} is not a regular file")
                check_member_size(path, info)
                out.append((info.name, tar.extractfile(info).read() if data else b""))
            return out
    except (tarfile.TarError, EOFError) as err:
        raise ValueError(f"{path}: not a readable tar shard ({err}); re-render or re-convert it") from None


# --- records and index ------------------------------------------------------------------------------------------


def _record_path(out: Path, j: int) -> Path:
    return out / shard_name(j).replace(".tar", ".json")


def _shard_record(out: Path, j: int, entries: list[dict], members, size: int, sha: str, **extra) -> dict:
    keys = list(dict.fromkeys(m.partition(".")[0] for m, _ in members if not m.endswith(".instance.json")))
    return {
        "name": shard_name(j),
        "index": j,
        "instances": [e["instance_id"] for e in entries],
        "keys": keys,
        "samples": len(keys),
        "members": len(members),
        "bytes": size,
        "sha256": sha,
        "entries": sorted(entries, key=lambda e: e["instance_id"]),
        **extra,
    }


def _finished(out: Path, j: int) -> dict | None:
    """The record of shard ``j`` when its tar and record agree (a finished shard), else None."""
    rec_path, tar = _record_path(out, j), out / shard_name(j)
    if not (rec_path.is_file() and tar.is_file()):
        return None
    try:
        rec = json.loads(rec_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return rec if isinstance(rec, dict) and rec.get("bytes") == tar.stat().st_size else None


def write_index(out: Path, dataset: str, shard_size: int) -> dict:
    """Rebuild ``index.json`` and ``manifest.jsonl`` from the finished shards' records."""
    records = []
    for rec_path in sorted(out.glob("shard-*.json")):
        rec = _finished(out, int(rec_path.stem.split("-")[1]))
        if rec is not None:
            records.append(rec)
    entries = [e for r in records for e in r["entries"]]
    index = {
        "format": WDS_FORMAT,
        "format_version": WDS_VERSION,
        "dataset": dataset,
        "shard_size": shard_size,
        "shards": [{k: v for k, v in r.items() if k != "entries"} for r in records],
        "counts": {
            "shards": len(records),
            "instances": len(entries),
            "samples": sum(r["samples"] for r in records),
        },
    }
    atomic_write_text(out / MANIFEST, manifest_text(entries))
    atomic_write_json(out / INDEX_FILE, index)
    return index


def read_index(root: str | Path) -> dict:
    """``index.json`` of a shard folder (or the file itself), checked; errors name the file and field."""
    root = Path(root)
    path = root if root.is_file() else root / INDEX_FILE
    try:
        index = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path}: missing; not a WebDataset folder written by `--layout webdataset` or `invoke convert`"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: unreadable index ({err})") from None
    if not isinstance(index, dict) or index.get("format") != WDS_FORMAT:
        raise ValueError(f"{path}: field 'format' must be {WDS_FORMAT!r}")
    if index.get("format_version") != WDS_VERSION:
        raise ValueError(f"{path}: field 'format_version' is {index.get('format_version')!r}; expected 1")
    if not isinstance(index.get("shards"), list):
        raise ValueError(f"{path}: field 'shards' must be a list")
    for n, s in enumerate(index["shards"]):
        if (
            not isinstance(s, dict)
            or not isinstance(s.get("name"), str)
            or not isinstance(s.get("keys"), list)
        ):
            raise ValueError(f"{path}: shards[{n}] needs 'name' (str) and 'keys' (list)")
        if Path(s["name"]).name != s["name"]:
            raise ValueError(f"{path}: shards[{n}].name {s['name']!r} is not a plain file name")
    return index


def _side_files(src: Path) -> list[Path]:
    """The dataset-level files of ``src`` that travel with it, each checked to lie inside ``src``."""
    files = [src / name for name in SIDE_FILES if (src / name).is_file() or (src / name).is_symlink()]
    for name in SIDE_DIRS:
        if (src / name).is_dir():
            files += [p for p in sorted((src / name).rglob("*")) if p.is_file() or p.is_symlink()]
    for p in files:
        _in_dataset(src, p)
    return files


def _copy_side_files(src: Path, out: Path, files: list[Path]) -> None:
    """Copy ``files`` (:func:`_side_files` of ``src``) to the same places under ``out``."""
    for p in files:
        target = out / p.relative_to(src)
        inside(out, target, what=f"copy of {p}")
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp:
            shutil.copyfile(p, tmp)


def _check_folder_source(src: Path, ids: list[str]) -> list[Path]:
    """Every file a conversion of the folder dataset ``src`` reads lies inside it; checked before anything
    is written, so a refused dataset leaves no output behind. Returns the side files."""
    side = _side_files(src)
    for k in ids:
        for p in [src / k, *sorted((src / k).iterdir())] if (src / k).is_dir() else [src / k]:
            _in_dataset(src, p)
    return side


# --- convert -------------------------------------------------------------------------------------------------


def convert_to_webdataset(src: str | Path, out: str | Path, shard_size: int = 256) -> dict:
    """A folder dataset (``invoke render`` layout) → tar shards of ``shard_size`` instances in ``out``.

    Instances go in manifest (sorted id) order. Every shard is rewritten (the tar bytes are deterministic,
    so a rerun writes the same files) and shards past the new count are removed. Returns the index."""
    src, out = Path(src), Path(out)
    if shard_size < 1:
        raise ValueError(f"shard_size: must be >= 1, got {shard_size}")
    if out.resolve() == src.resolve() or out.resolve().is_relative_to(src.resolve()):
        raise ValueError(f"out: {out} is (inside) the source folder {src}; choose a folder outside it")
    _in_dataset(src, src / MANIFEST)
    ds = SuiteDataset(src)
    ids = [_wds_id(k, where=str(src / MANIFEST)) for k in ds.instance_ids()]
    side = _check_folder_source(src, ids)
    out.mkdir(parents=True, exist_ok=True)
    _copy_side_files(src, out, side)
    for j in range(0, (len(ids) + shard_size - 1) // shard_size):
        keys = ids[j * shard_size : (j + 1) * shard_size]
        members = [m for k in keys for m in instance_members(src / k, k)]
        size, sha = write_tar(out / shard_name(j), members)
        rec = _shard_record(out, j, [ds.entries[k] for k in keys], members, size, sha)
        atomic_write_json(_record_path(out, j), rec)
    for stale in sorted(out.glob("shard-*.json")):  # shards of an earlier, longer conversion
        j = int(stale.stem.split("-")[1])
        if j * shard_size >= len(ids):
            stale.unlink()
            (out / shard_name(j)).unlink(missing_ok=True)
    return write_index(out, src.name, shard_size)


def convert_from_webdataset(src: str | Path, out: str | Path) -> Path:
    """Tar shards (a folder with ``index.json``) → the folder layout in ``out``, byte for byte.

    Each instance is written into a temporary folder and renamed into place; ``manifest.jsonl`` last."""
    src, out = Path(src), Path(out)
    _in_dataset(src, src / INDEX_FILE)
    index = read_index(src)
    # Every file read lies inside the shard folder, checked before anything is written.
    side = _side_files(src)
    for shard in index["shards"]:
        read_shard(_in_dataset(src, src / shard["name"]), data=False)
    _in_dataset(src, src / MANIFEST)
    out.mkdir(parents=True, exist_ok=True)
    _copy_side_files(src, out, side)
    for shard in index["shards"]:
        tar = src / shard["name"]
        files: dict[str, list[tuple[str, bytes]]] = {}
        for member, data in read_shard(tar):
            inst, name = member_to_file(member, where=str(tar))
            files.setdefault(inst, []).append((name, data))
        for inst, content in files.items():
            tmp = inside(out, out / f".{inst}.tmp", what="temporary folder")
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            for name, data in content:
                (tmp / name).write_bytes(data)
                fsync_path(tmp / name)
            final = inside(out, out / inst, what=f"instance folder of {inst!r}")
            shutil.rmtree(final, ignore_errors=True)
            os.replace(tmp, final)
    fsync_path(out)
    manifest = src / MANIFEST
    if not manifest.is_file():
        raise FileNotFoundError(f"{manifest}: missing; the shard folder is incomplete")
    with atomic_path(out / MANIFEST) as tmp:
        shutil.copyfile(manifest, tmp)
    return out


def convert(src: str | Path, out: str | Path, *, shard_size: int = 256) -> str:
    """``invoke convert SRC OUT``: a folder dataset → shards, or shards (``SRC/index.json``) → a folder.
    Returns a one-line report."""
    src = Path(src)
    if (src / INDEX_FILE).is_file():
        back = convert_from_webdataset(src, out)
        return f"wrote the folder layout of {src} to {back}"
    index = convert_to_webdataset(src, out, shard_size)
    c = index["counts"]
    return f"wrote {c['shards']} shard(s), {c['instances']} instances, {c['samples']} samples to {out}"


@dataclass(frozen=True)
class ConvertTask:
    """``invoke convert SRC OUT``: the dataset, the new folder, and the shard size (:func:`convert` takes the
    same names)."""

    src: Path  # a folder dataset (manifest.jsonl) or a WebDataset folder (index.json)
    out: Path  # the converted dataset (a new folder)
    shard_size: PositiveInt = 256  # instances per tar shard when converting to WebDataset


# --- render --------------------------------------------------------------------------------------------------


def _pack(out: Path, staging: Path, j: int, keys: list[str], entries: dict[str, dict]) -> dict:
    """Shard ``j`` from its staged instances; then the staged folders are removed."""
    done = [entries[k] for k in keys if entries[k]["views"] > 0]
    members = [m for e in done for m in instance_members(staging / e["instance_id"], e["instance_id"])]
    size, sha = write_tar(out / shard_name(j), members)
    without = sorted(k for k in keys if entries[k]["views"] == 0)
    rec = _shard_record(out, j, done, members, size, sha, instances_without_views=without)
    atomic_write_json(_record_path(out, j), rec)
    for k in keys:
        shutil.rmtree(inside(staging, staging / k, what="staged instance"), ignore_errors=True)
    return rec


def _prepare_wds_run(cfg, out: Path, worker):
    """Check the source, shard and a resume's settings, write the run's files and reload what a killed run
    staged; returns (this shard's groups {shard index: keys}, staging folder, staging manifest, finished
    shard indices, staged entries {key: entry})."""

    source = worker.source if worker else probe_source(cfg)
    keys = [_wds_id(k, where=f"source {cfg.source}") for k in source.keys()]
    N, (si, sn) = cfg.shard_size, cfg.shard
    groups = {j: keys[j * N : (j + 1) * N] for j in range((len(keys) + N - 1) // N) if j % sn == si}
    staging = out / STAGING
    # A folder-layout run in --out counts too: its settings then refuse this layout, naming it.
    started = any(out.glob("shard-*.tar")) or staging.is_dir() or (out / MANIFEST).is_file()
    start_run(out, cfg, source, started=started, folder=staging)

    finished = {j for j in groups if _finished(out, j) is not None}
    # Instances already staged by a killed run (published folder + a line in the staging manifest).
    smanifest = staging / shard_manifest_name(cfg.shard)
    staged = {
        e["instance_id"]: e
        for e in read_manifest(smanifest)
        if e["views"] == 0
        or (staging / validate_instance_id(e["instance_id"], where=str(smanifest))).is_dir()
    }
    atomic_write_text(smanifest, manifest_text(list(staged.values())))
    return groups, staging, smanifest, finished, staged


def render_webdataset(cfg, *, progress: bool = True) -> dict:
    """``render_dataset`` for ``layout=webdataset`` (module docstring); returns the summary, with
    ``shards`` (finished in this run) and ``failed`` ({key: error}, Ray executor) added."""

    out = check_paths(cfg)
    t0 = time.perf_counter()
    local = cfg.executor == "local"
    worker = InstanceRenderer(cfg) if local and cfg.workers <= 1 else None
    N, sn = cfg.shard_size, cfg.shard[1]
    groups, staging, smanifest, finished, staged = _prepare_wds_run(cfg, out, worker)
    shard_of = {k: j for j, ks in groups.items() if j not in finished for k in ks}
    todo = [k for k in shard_of if k not in staged]
    entries: dict[str, dict] = {k: e for k, e in staged.items() if k in shard_of}
    results, packed, images = [], [], 0
    bar = tqdm(total=len(todo), unit="inst", disable=not progress, desc=f"render {cfg.source} → shards")

    def pack_ready(j: int) -> None:
        if j not in packed and all(k in entries for k in groups[j]):
            _pack(out, staging, j, groups[j], entries)
            packed.append(j)
            write_index(out, out.name, N)

    def record(entry: dict) -> None:
        nonlocal images
        results.append(entry)
        entries[entry["instance_id"]] = entry
        append_manifest(smanifest, entry)
        images += entry["views"]
        bar.update(1)
        bar.set_postfix(img_s=f"{images / max(time.perf_counter() - t0, 1e-9):.2f}")
        pack_ready(shard_of[entry["instance_id"]])

    for j in sorted({shard_of[k] for k in entries}):  # shards whose instances were all staged already
        pack_ready(j)
    failed = render_keys(cfg, worker, todo, staging, record, progress=progress)
    bar.close()
    index = write_index(out, out.name, N)
    mine = [s for s in index["shards"] if s["index"] in groups]
    all_entries = [e for j in groups if (r := _finished(out, j)) for e in r["entries"]]
    skipped = sum(len(ks) for ks in groups.values()) - len(todo)
    elapsed = time.perf_counter() - t0
    summary = run_summary(
        replace(cfg, contact_sheet=False), out, all_entries, results, skipped, images, elapsed
    )
    summary.update(shards=len(mine), new_shards=len(packed), failed=failed)
    if failed:
        raise InstanceFailures(failed, summary)
    if sn == 1 and len(mine) == len(groups):  # every shard packed: the staging folder is spent
        shutil.rmtree(staging, ignore_errors=True)
    return summary
