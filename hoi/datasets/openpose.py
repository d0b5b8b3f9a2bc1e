"""OpenPose 1.3 keypoint JSON → BODY_25 array (stackflow.md §9.1, datasets.md §3.5).

BODY_25 order: 0 nose, 1 neck, 2–4 right shoulder/elbow/wrist, 5–7 left shoulder/elbow/wrist, 8 mid-hip,
9–11 right hip/knee/ankle, 12–14 left hip/knee/ankle, 15/16 right/left eye, 17/18 right/left ear,
19–21 left big toe/small toe/heel, 22–24 right big toe/small toe/heel.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["BODY25_NUM_JOINTS", "read_openpose"]

BODY25_NUM_JOINTS = 25


def read_openpose(path: str | Path) -> np.ndarray:
    """Read ``people[0].pose_keypoints_2d`` as (25, 3) float64 ``(x, y, confidence)``, full-resolution pixels.

    A missing file, ``"people": []`` or an empty keypoint list gives zeros (StackFLOW's convention: "no
    detection" = zero confidence). Anything else malformed raises ValueError naming the file and field.
    """
    path = Path(path)
    zeros = np.zeros((BODY25_NUM_JOINTS, 3))
    if not path.is_file():
        return zeros
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(data, dict) or not isinstance(data.get("people"), list):
        raise ValueError(f"{path}: field 'people' must be a list (OpenPose 1.3 JSON)")
    if not data["people"]:
        return zeros
    person = data["people"][0]
    if not isinstance(person, dict) or "pose_keypoints_2d" not in person:
        raise ValueError(f"{path}: field 'people[0].pose_keypoints_2d' is missing")
    try:
        flat = np.asarray(person["pose_keypoints_2d"], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: field 'people[0].pose_keypoints_2d' is not a list of numbers") from err
    if flat.size == 0:
        return zeros
    if flat.shape != (BODY25_NUM_JOINTS * 3,):
        raise ValueError(
            f"{path}: field 'people[0].pose_keypoints_2d' has shape {flat.shape}; expected 75 numbers "
            f"(BODY_25 × (x, y, confidence))"
        )
    if not np.isfinite(flat).all():
        raise ValueError(f"{path}: field 'people[0].pose_keypoints_2d' contains NaN or inf")
    return flat.reshape(BODY25_NUM_JOINTS, 3)
