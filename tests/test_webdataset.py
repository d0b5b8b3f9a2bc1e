"""WebDataset shards: ``--layout webdataset``, convert both ways, resume per shard, the ``wds:`` training source."""

from __future__ import annotations

import io
import shutil
import tarfile
from pathlib import Path

import pytest
import torch

from hoi.config import load_config
from render.config import RenderConfig
from render.pipeline import render_dataset
from render.webdataset_io import (
    convert_from_webdataset,
    convert_to_webdataset,
    member_to_file,
    read_index,
    read_shard,
)

SMALL = ["instances=3", "views=2", "resolution=[32,24]", "contact_sheet=false"]
OBJECTS = ["basketball", "boxmedium", "boxsmall"]  # the procedural templates the synthetic source draws


def _cfg(out: Path, *extra: str) -> RenderConfig:
    return load_config(RenderConfig, None, [f"out={out}", *SMALL, *extra])


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, Path]:
    """(a folder-layout render, the same render with layout=webdataset, 2 instances per shard)."""
    base = tmp_path_factory.mktemp("wds")
    folder, shards = base / "folder", base / "shards"
    render_dataset(_cfg(folder), progress=False)
    summary = render_dataset(_cfg(shards, "layout=webdataset", "shard_size=2"), progress=False)
    assert summary["instances"] == 3 and summary["views"] == 6 and summary["new_shards"] == 2
    return folder, shards


def test_shards_hold_the_folder_files_and_match_a_conversion(runs, tmp_path):
    folder, shards = runs
    index = read_index(shards)
    assert index["counts"] == {"shards": 2, "instances": 3, "samples": 6}
    assert [s["instances"] for s in index["shards"]] == [["000000", "000001"], ["000002"]]
    assert index["shards"][1]["keys"] == ["000002_k00", "000002_k01"]
    assert not (shards / ".staging").exists()
    # Every member is the folder render's file, byte for byte (the folder run is the truth).
    members = read_shard(shards / "shard-000000.tar") + read_shard(shards / "shard-000001.tar")
    assert len(members) == 3 + 6 * 7
    names = {m for m, _ in members}
    for kind in ("color.jpg", "person_mask.png", "object_mask.png", "object_mask_full.png", "depth.exr"):
        assert f"000001_k01.{kind}" in names
    assert {"000001_k01.object_coords.exr", "000001_k01.params.json", "000001.instance.json"} <= names
    for member, data in members:
        inst, name = member_to_file(member)
        assert data == (folder / inst / name).read_bytes(), member
    assert (shards / "manifest.jsonl").read_bytes() == (folder / "manifest.jsonl").read_bytes()
    # Deterministic tar headers, and the same tar bytes when the folder is converted (twice).
    with tarfile.open(shards / "shard-000000.tar") as tar:
        assert {(i.mtime, i.uid, i.gid, i.uname, i.gname, i.mode) for i in tar} == {(0, 0, 0, "", "", 0o644)}
    for out in (tmp_path / "a", tmp_path / "b"):
        convert_to_webdataset(folder, out, shard_size=2)
        for n in ("shard-000000.tar", "shard-000001.tar"):
            assert (out / n).read_bytes() == (shards / n).read_bytes(), n


def test_convert_round_trip_is_byte_identical(runs, tmp_path):
    folder, _ = runs
    index = convert_to_webdataset(folder, tmp_path / "shards", shard_size=1)
    assert index["counts"]["shards"] == 3 and index["dataset"] == folder.name
    back = convert_from_webdataset(tmp_path / "shards", tmp_path / "back")
    a, b = _files(folder), _files(back)
    assert a.keys() == b.keys() and len(a) > 40
    assert [k for k in a if a[k] != b[k]] == []


def test_resume_redoes_only_an_unfinished_shard(runs, tmp_path):
    _, shards = runs
    out = tmp_path / "shards"
    shutil.copytree(shards, out)
    good = (out / "shard-000001.tar").read_bytes()
    (out / "shard-000001.tar").write_bytes(good[: len(good) // 2])  # a torn shard: its record disagrees
    (out / ".shard-000000.x1y2.tmp.tar").write_bytes(b"partial")  # a killed writer's temporary file
    summary = render_dataset(_cfg(out, "layout=webdataset", "shard_size=2"), progress=False)
    assert (summary["new_instances"], summary["skipped"], summary["new_shards"]) == (1, 2, 1)
    assert (out / "shard-000001.tar").read_bytes() == good
    assert (out / "index.json").read_bytes() == (shards / "index.json").read_bytes()
    again = render_dataset(_cfg(out, "layout=webdataset", "shard_size=2"), progress=False)
    assert (again["new_instances"], again["new_shards"], again["instances"]) == (0, 0, 3)
    with pytest.raises(ValueError, match="shard_size"):  # another shard size is another run
        render_dataset(_cfg(out, "layout=webdataset", "shard_size=3"), progress=False)


def test_resume_packs_instances_a_killed_run_had_staged(runs, tmp_path):
    """A driver killed after rendering an instance but before packing its shard: the staged instance
    (published folder + staging manifest line) is packed without rendering it again."""
    folder, shards = runs
    out = tmp_path / "shards"
    shutil.copytree(shards, out)
    for name in ("shard-000001.tar", "shard-000001.json"):
        (out / name).unlink()
    shutil.copytree(folder / "000002", out / ".staging" / "000002")
    line = next(ln for ln in (folder / "manifest.jsonl").read_text().splitlines() if '"000002"' in ln)
    (out / ".staging" / "manifest.jsonl").write_text(line + "\n")
    summary = render_dataset(_cfg(out, "layout=webdataset", "shard_size=2"), progress=False)
    assert (summary["new_instances"], summary["new_shards"], summary["instances"]) == (0, 1, 3)
    assert (out / "shard-000001.tar").read_bytes() == (shards / "shard-000001.tar").read_bytes()
    assert not (out / ".staging").exists()


def _same(x: dict, y: dict) -> bool:
    return x.keys() == y.keys() and all(
        torch.equal(x[k], y[k]) if torch.is_tensor(x[k]) else x[k] == y[k] for k in x
    )


def test_wds_source_gives_the_folder_batches(runs):
    from train.data.dataset import DataConfig, TrainDataset
    from train.data.wds import WdsStreamDataset, build_wds_loader

    folder, shards = runs
    conv = shards.parent / "converted"
    convert_to_webdataset(folder, conv, shard_size=1)  # the folder's name: the same sample ids
    kw = dict(test_fraction=0.0, num_workers=0)
    ref_set = TrainDataset(DataConfig(real=(f"suite:{folder}",), **kw), OBJECTS)  # training jitter on
    ref = {ref_set[i]["sample_id"]: ref_set[i] for i in range(len(ref_set))}
    assert len(ref) == 6
    mapped = TrainDataset(DataConfig(real=(f"wds:{conv}",), **kw), OBJECTS)  # random access into shards
    assert all(_same(ref[mapped[i]["sample_id"]], mapped[i]) for i in range(len(mapped)))
    pattern = f"wds:{conv}/shard-{{000000..000002}}.tar"
    streamed = list(WdsStreamDataset(DataConfig(real=(pattern,), **kw), OBJECTS, shuffle_buffer=4))
    assert sorted(s["sample_id"] for s in streamed) == sorted(ref)
    assert all(_same(ref[s["sample_id"]], s) for s in streamed)
    # Split by shard per rank (disjoint, complete), then per loader worker.
    ranks = [
        [
            s["sample_id"]
            for s in WdsStreamDataset(DataConfig(real=(f"wds:{conv}",), **kw), OBJECTS, rank=r, world_size=2)
        ]
        for r in (0, 1)
    ]
    assert not set(ranks[0]) & set(ranks[1]) and len(ranks[0]) == len(ranks[1]) == 2  # equal steps for DDP
    # Whole shards (one instance each here) go to a rank: no instance is seen by both.
    assert not {i.split("/")[1] for i in ranks[0]} & {i.split("/")[1] for i in ranks[1]}
    cfg = DataConfig(real=(f"wds:{conv}",), test_fraction=0.0, num_workers=2)
    loader = build_wds_loader(cfg, OBJECTS, batch_size=2, drop_last=False)
    ids = [i for batch in loader for i in batch["sample_id"]]
    assert sorted(ids) == sorted(ref)


def test_bad_shard_inputs_name_the_file(runs, tmp_path):
    from train.data.sources import load_source

    folder, shards = runs
    with pytest.raises(FileNotFoundError, match="index.json"):
        load_source(f"wds:{folder}", "real")
    with pytest.raises(FileNotFoundError, match="shard-000002.tar does not exist"):
        load_source(f"wds:{shards}/shard-{{000000..000009}}.tar", "real")
    bad = tmp_path / "bad"
    shutil.copytree(shards, bad)
    (bad / "shard-000001.tar").write_bytes(b"not a tar" * 100)
    with pytest.raises(ValueError, match="shard-000001.tar"):
        load_source(f"wds:{bad}", "real", test_fraction=0.0)
    from render.webdataset_io import instance_members

    with pytest.raises(ValueError, match="'a.b' contains '.'"):  # a dot would split the member key
        instance_members(folder / "000000", "a.b")
    with pytest.raises(ValueError, match="kVV"):
        member_to_file("000000_x00.color.jpg", where="shard")


def test_tar_members_in_a_fixed_order(runs):
    _, shards = runs
    data = (shards / "shard-000001.tar").read_bytes()
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        names = tar.getnames()
    assert names[0] == "000002.instance.json"
    assert names[1:8] == sorted(names[1:8]) and all(n.startswith("000002_k00.") for n in names[1:8])
