"""Reading WebDataset shards of a suite dataset (the ``wds:PATH_OR_PATTERN`` source): the shard list, the
samples from the views' ``params.json`` members, and images by random access into the uncompressed tars.
"""

from __future__ import annotations

import glob
import itertools
import json
import tarfile
from pathlib import Path

from braceexpand import braceexpand

from hoi.datasets.masks import decode_image
from hoi.datasets.suite import params_from_json
from hoi.io.bounds import MAX_SHARD_PATTERN_EXPANSION, FileLimitError
from hoi.templates import TemplateLibrary
from render.webdataset_io import INDEX_FILE, check_member_size, member_to_file, read_index
from train.data.sample import suite_split, view_sample


def resolve_shards(spec: str, pattern: str) -> tuple[Path, dict, list[Path]]:
    """``(shard folder, its index, the selected shard paths in index order)``; errors name the spec."""

    p = Path(pattern).expanduser()
    if p.is_dir() or p.name == INDEX_FILE:
        root = p if p.is_dir() else p.parent
        index = read_index(root)
        chosen = [root / s["name"] for s in index["shards"]]
    else:
        # braceexpand is lazy: take one name past the limit, so shard-{0..2000000}.tar is refused at once.
        names = list(itertools.islice(braceexpand(str(p)), MAX_SHARD_PATTERN_EXPANSION + 1))
        if len(names) > MAX_SHARD_PATTERN_EXPANSION:
            raise FileLimitError(
                f"data source {spec!r}: the pattern {pattern!r} expands to more than "
                f"{MAX_SHARD_PATTERN_EXPANSION:,} names (MAX_SHARD_PATTERN_EXPANSION); name the shard "
                "folder instead, which reads the shard list from its index.json"
            )
        found = sorted({Path(f) for pat in names for f in (glob.glob(pat) or [pat])})
        missing = [f for f in found if not f.is_file()]
        if missing:
            raise FileNotFoundError(f"data source {spec!r}: shard {missing[0]} does not exist")
        roots = {f.parent.resolve() for f in found}
        if len(roots) != 1:
            raise ValueError(
                f"data source {spec!r}: the shards lie in several folders {sorted(map(str, roots))}"
            )
        root = found[0].parent
        index = read_index(root)
        listed = {s["name"] for s in index["shards"]}
        extra = [f.name for f in found if f.name not in listed]
        if extra:
            raise ValueError(
                f"data source {spec!r}: {root / extra[0]} is not a finished shard of {root / INDEX_FILE}"
            )
        names = {f.name for f in found}
        chosen = [root / s["name"] for s in index["shards"] if s["name"] in names]
    if not chosen:
        raise ValueError(f"data source {spec!r}: no shards selected")
    for f in chosen:
        if not f.is_file():
            raise FileNotFoundError(
                f"data source {spec!r}: shard {f} (listed in {root / INDEX_FILE}) is missing"
            )
    return root, index, chosen


def _params_members(shard: Path) -> list[tuple[str, dict]]:
    """``(member name, parsed JSON)`` of a shard's ``.params.json`` members, in tar order: read by offset from
    the shard's one pass over its headers (:func:`_members`, which checks every member's size)."""
    names = [name for name in _members(shard) if name.endswith(".params.json")]
    out = []
    with open(shard, "rb") as f:
        for name in names:
            offset, size = _members(shard)[name]
            f.seek(offset)
            try:
                out.append((name, json.loads(f.read(size))))
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise ValueError(f"{shard}: member {name}: unreadable JSON ({err})") from None
    return out


def wds_samples(spec: str, pattern: str, role, split: str, seed: int, test_fraction: float):
    """``(samples, templates, notes)`` of a ``wds:`` source, like the folder layout's (module docstring)."""

    root, index, shards = resolve_shards(spec, pattern)
    dataset = str(index.get("dataset") or root.name)
    views = []  # (instance, view, shard, key, annotation)
    for shard in shards:
        for member, params in _params_members(shard):
            inst, fname = member_to_file(member, where=str(shard))
            where = f"{shard}:{member}"
            views.append(
                (
                    inst,
                    int(fname[1:].split("_")[0]),
                    shard,
                    member.partition(".")[0],
                    params_from_json(params, where=where),
                )
            )
    ids = sorted({v[0] for v in views})
    chosen, note = suite_split(root, ids, split, seed, test_fraction)
    color = {}
    samples = []
    for inst, v, shard, key, ann in sorted(views, key=lambda t: (t[0], t[1])):
        if inst not in chosen:
            continue
        if shard not in color:
            color[shard] = _color_ext(shard)
        samples.append(
            view_sample(
                spec,
                role,
                inst,
                v,
                ann,
                sample_id=f"{dataset}/{inst}/k{v:02d}",
                image=shard / f"{key}.color.{color[shard].get(key, 'jpg')}",
                person_mask=shard / f"{key}.person_mask.png",
                object_mask=shard / f"{key}.object_mask_full.png",
            )
        )
    templates = TemplateLibrary.load(root)
    return samples, templates, [note, f"{len(shards)} WebDataset shard(s) of {root}"]


def _color_ext(shard: Path) -> dict[str, str]:
    """key → colour extension (jpg / png) of a shard's colour members."""
    return {
        name.partition(".")[0]: name.rsplit(".", 1)[1]
        for name in _members(shard)
        if name.partition(".")[2].startswith("color.")
    }


_MEMBERS: dict[str, dict[str, tuple[int, int]]] = {}  # per process: shard → member → (data offset, size)


def _members(shard: Path) -> dict[str, tuple[int, int]]:
    key = str(shard)
    if key not in _MEMBERS:
        try:
            members = {}
            with tarfile.open(shard, mode="r:") as tar:
                for i in tar:  # each header checked before the next: a huge size seeks past the end
                    check_member_size(shard, i)
                    if i.isreg():
                        members[i.name] = (i.offset_data, i.size)
            _MEMBERS[key] = members
        except (tarfile.TarError, EOFError, OSError) as err:
            raise ValueError(f"{shard}: not a readable tar shard ({err})") from None
    return _MEMBERS[key]


def member_bytes(path: Path) -> bytes | None:
    """The bytes of ``…/shard.tar/member`` (None when ``path`` is not inside a ``.tar`` file)."""
    shard = Path(path).parent
    if shard.suffix != ".tar" or not shard.is_file():
        return None
    where = _members(shard).get(Path(path).name)
    if where is None:
        raise ValueError(f"{shard}: no member {Path(path).name!r}")
    with open(shard, "rb") as fh:
        fh.seek(where[0])
        return fh.read(where[1])


def read_image(path, flags: int):
    """``cv2.imread`` for a file or a shard member (``…/shard-000000.tar/<key>.color.jpg``)."""

    path = Path(path)
    data = member_bytes(path)
    if data is None:
        try:
            data = path.read_bytes()
        except OSError:  # as cv2.imread: an unreadable file is None, which the caller reports
            return None
    return decode_image(data, flags, source=path)
