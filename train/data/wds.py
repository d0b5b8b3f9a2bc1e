"""The ``wds:PATH_OR_PATTERN`` training source: WebDataset shards written by ``--layout webdataset`` or
``invoke convert`` (:mod:`render.webdataset_io`).

``PATH_OR_PATTERN`` is the shard folder (with ``index.json``), its ``index.json``, one ``.tar``, or a
pattern of shards in one folder (braces ``shard-{000000..000009}.tar`` and/or a glob ``shard-*.tar``).

* :func:`train.data.shards.wds_samples` reads the views' ``params.json`` members (a pass over the tar headers that skips
  the image data) and gives the same :class:`train.data.sample.Sample` list as the folder layout: the same
  sample ids (``<dataset>/<id>/kVV``, the dataset's folder name from the index), split and filter. A
  sample's paths name the member inside its shard (``…/shard-000000.tar/<id>_k00.color.jpg``).
* :func:`train.data.shards.read_image` reads such a member by random access (the tar is uncompressed), so the ordinary
  map-style :class:`train.data.dataset.TrainDataset` trains on shards as it does on folders.
* :class:`WdsStreamDataset` streams instead: the shards are dealt to DDP ranks and then to loader workers
  (shard ``i`` of the epoch's seeded shard order goes to rank ``i % world_size``), the samples pass a
  seeded shuffle buffer, and each becomes the batch dict of :class:`TrainDataset`, computed exactly as
  for the same sample there (its crop seed comes from (seed, epoch, its position in the sample list,
  sample id)). With several ranks each loader worker yields the same number of samples (the smallest
  share; the rest of a larger share waits for another epoch's shard order), so every rank runs the same
  number of steps. :func:`build_wds_loader` wraps it in a DataLoader.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
import torch

from hoi.datasets.masks import decode_image
from hoi.instance import sample_seed
from train.data.dataset import DataConfig, TrainDataset, worker_init
from train.data.sample import Sample

__all__ = ["WdsStreamDataset", "build_wds_loader"]


# --- streaming ----------------------------------------------------------------------------------------------------


class WdsStreamDataset(TrainDataset, torch.utils.data.IterableDataset):
    """A :class:`TrainDataset` over ``wds:`` sources that streams its shards (module docstring).

    Every source must be ``wds:``. The stream is the sources' samples (no replacement mix: each sample
    once per epoch, ``aug_ratio`` is not applied). ``rank`` / ``world_size``: this DDP process.
    """

    def __init__(
        self,
        cfg: DataConfig,
        object_names,
        *,
        split: Literal["train", "test"] = "train",
        body=None,
        train: bool | None = None,
        epoch: int = 0,
        rank: int = 0,
        world_size: int = 1,
        shuffle_buffer: int = 1000,
    ):
        specs = [*cfg.real, *cfg.augmented]
        if not specs or any(not s.startswith("wds:") for s in specs):
            raise ValueError(f"data: WdsStreamDataset streams wds: sources only, got {specs}")
        super().__init__(cfg, object_names, split=split, body=body, train=train, epoch=epoch)
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} must be in [0, world_size={world_size})")
        self.rank, self.world_size, self.shuffle_buffer = int(rank), int(world_size), int(shuffle_buffer)
        self.rule = "stream (every sample once per epoch)"
        self._where = {
            (str(s.image_path.parent), s.image_path.name.partition(".")[0]): i
            for i, s in enumerate(self.samples)
        }
        self._shards = list(dict.fromkeys(str(s.image_path.parent) for s in self.samples))
        self._per_shard = {sh: 0 for sh in self._shards}
        for shard, _ in self._where:
            self._per_shard[shard] += 1
        if len(self._shards) < self.world_size:
            raise ValueError(
                f"data: {len(self._shards)} shard(s) hold samples for {world_size} ranks; every rank needs "
                "one: convert with a smaller shard_size"
            )
        self._current: dict | None = None
        self.loader_workers = 0  # the DataLoader's num_workers (build_wds_loader sets it), for __len__

    def shards(self, rank: int | None = None) -> list[str]:
        """A rank's shards this epoch (default: this one's): the seeded epoch order dealt round robin."""
        order = list(self._shards)
        if self.train:
            rng = np.random.default_rng(sample_seed(self.cfg.seed, "wds-shards", self.epoch))
            order = [order[i] for i in rng.permutation(len(order))]
        return order[(self.rank if rank is None else rank) :: self.world_size]

    def per_worker_cap(self, num_workers: int) -> int | None:
        """With several ranks, the samples each loader worker yields: the smallest share of any (rank,
        worker), so that every rank runs the same number of steps (DDP waits for all); None for one rank."""
        if self.world_size == 1:
            return None
        nw = max(1, num_workers)
        shares = [
            sum(self._per_shard[s] for s in self.shards(r)[w::nw])
            for r in range(self.world_size)
            for w in range(nw)
        ]
        if min(shares) == 0:
            raise ValueError(
                f"data: {len(self._shards)} shard(s) for {self.world_size} ranks × {nw} loader workers; every "
                "worker needs one: convert with a smaller shard_size or use fewer workers"
            )
        return min(shares)

    def __len__(self) -> int:
        cap = self.per_worker_cap(self.loader_workers)
        if cap is not None:
            return cap * max(1, self.loader_workers)
        return sum(self._per_shard[s] for s in self.shards())

    def pick(self, index: int) -> Sample:
        return self.samples[index]

    def _read(self, sample: Sample):

        if self._current is None:  # random access (e.g. dataset[i] outside the stream)
            return super()._read(sample)
        cur = self._current
        ext = sample.image_path.name.partition(".")[2]
        bgr = decode_image(cur[ext], cv2.IMREAD_COLOR, source=sample.image_path)
        if bgr is None or bgr.shape[:2] != (sample.height, sample.width):
            raise ValueError(
                f"{sample.image_path}: unreadable or wrongly sized image (sample {sample.sample_id})"
            )
        person = full = None
        if sample.hoi_box is None or self._backgrounds is not None:
            person, full = (
                decode_image(
                    cur[k], cv2.IMREAD_GRAYSCALE, source=sample.image_path.parent / f"{cur['__key__']}.{k}"
                )
                for k in ("person_mask.png", "object_mask_full.png")
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), person, full

    def __iter__(self):
        import webdataset as wds  # lazy: webdataset is a heavy optional dependency (the streamed wds: loader only)

        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        mine, cap = self.shards()[wid::nw], self.per_worker_cap(nw)
        stages = [wds.SimpleShardList(mine), wds.tarfile_to_samples()]
        if self.train and self.shuffle_buffer > 1:
            seed = sample_seed(self.cfg.seed, "wds-shuffle", self.epoch, self.rank, wid) % 2**32
            stages.append(wds.shuffle(self.shuffle_buffer, initial=min(100, self.shuffle_buffer), seed=seed))
        given = 0
        for item in wds.DataPipeline(*stages):
            index = self._where.get((item["__url__"], item["__key__"]))
            if index is None:  # an instance.json member, or a view filtered out / of the other split
                continue
            if cap is not None and given == cap:
                break
            self._current = item
            try:
                yield self[index]
            finally:
                self._current = None
            given += 1


def build_wds_loader(
    cfg: DataConfig,
    object_names,
    *,
    batch_size: int = 32,
    split: Literal["train", "test"] = "train",
    body=None,
    rank: int = 0,
    world_size: int = 1,
    epoch: int = 0,
    drop_last: bool | None = None,
    timeout: float = 0,
    shuffle_buffer: int = 1000,
) -> torch.utils.data.DataLoader:
    """A DataLoader streaming ``wds:`` sources (:class:`WdsStreamDataset`), ``cfg.num_workers`` workers."""
    ds = WdsStreamDataset(
        cfg,
        object_names,
        split=split,
        body=body,
        epoch=epoch,
        rank=rank,
        world_size=world_size,
        shuffle_buffer=shuffle_buffer,
    )
    ds.loader_workers = cfg.num_workers
    train = split == "train"
    return torch.utils.data.DataLoader(
        ds,
        batch_size=batch_size,
        num_workers=cfg.num_workers,
        drop_last=train if drop_last is None else drop_last,
        worker_init_fn=worker_init if cfg.num_workers else None,
        timeout=timeout if cfg.num_workers else 0,
    )
