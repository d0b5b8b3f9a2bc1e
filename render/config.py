"""The settings of one ``invoke render`` run (:class:`RenderConfig`), saved as ``config.yaml`` in its output
folder; ``configs/render.yaml`` holds the defaults.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

from hoi.config import Check, Fraction, ImageSide, NonNegativeInt, PositiveInt, Range, Seed
from render.appearance import (
    AppearanceConfig,
)
from render.cameras import ViewSamplerConfig
from render.synthetic import SyntheticConfig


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
    gender: Literal["neutral", "male", "female"] | None = (
        None  # None: male SMPL-H, neutral SMPL-X (docs/method.md §1)
    )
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
    executor: Literal["local", "ray"] = "local"  # ray: instances as Ray tasks (hoi/jobs/ray_pool.py)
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
