"""Readers for BEHAVE, BEHAVE-30fps (BEHAVE-Ext) and InterCap, and for the files StackFLOW derives from them.

Outputs are numpy arrays and frozen dataclasses; every path is an argument. See
docs/datasets.md for the layouts these follow.
"""

from __future__ import annotations

from hoi.datasets.behave import (
    BEHAVE_OBJECTS,
    BehaveDataset,
    Fit30fps,
    HOIAnnotation,
    SequenceInfo,
    behave_image_id,
    parse_behave_image_id,
    read_30fps_params,
)
from hoi.datasets.behave_ext import BehaveExtDataset, read_keyframes
from hoi.datasets.camera import (
    Intrinsics,
    behave_world_to_camera,
    intercap_world_to_camera,
    object_world_to_camera,
    smpl_world_to_camera,
)
from hoi.datasets.epropnp import EProPnP, ObjectCoorMap, read_epropnp, read_object_coor_map
from hoi.datasets.intercap import (
    INTERCAP_OBJECTS,
    InterCapDataset,
    intercap_calibration_set,
    intercap_image_id,
    parse_intercap_image_id,
)
from hoi.datasets.masks import find_mask, mask_bbox, read_mask
from hoi.datasets.openpose import read_openpose

__all__ = [
    "BEHAVE_OBJECTS",
    "INTERCAP_OBJECTS",
    "BehaveDataset",
    "BehaveExtDataset",
    "EProPnP",
    "Fit30fps",
    "HOIAnnotation",
    "InterCapDataset",
    "Intrinsics",
    "ObjectCoorMap",
    "SequenceInfo",
    "behave_image_id",
    "behave_world_to_camera",
    "find_mask",
    "intercap_calibration_set",
    "intercap_image_id",
    "intercap_world_to_camera",
    "mask_bbox",
    "object_world_to_camera",
    "parse_behave_image_id",
    "parse_intercap_image_id",
    "read_30fps_params",
    "read_epropnp",
    "read_keyframes",
    "read_mask",
    "read_object_coor_map",
    "read_openpose",
    "smpl_world_to_camera",
]
