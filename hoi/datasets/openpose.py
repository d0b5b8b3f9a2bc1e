"""OpenPose 1.3 keypoint JSON → BODY_25 array (docs/method.md §9.1, docs/datasets.md §3.5).

BODY_25 order: 0 nose, 1 neck, 2–4 right shoulder/elbow/wrist, 5–7 left shoulder/elbow/wrist, 8 mid-hip,
9–11 right hip/knee/ankle, 12–14 left hip/knee/ankle, 15/16 right/left eye, 17/18 right/left ear,
19–21 left big toe/small toe/heel, 22–24 right big toe/small toe/heel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hoi.io.bounds import Limits, read_json

__all__ = ["BODY25_NUM_JOINTS", "read_openpose"]

BODY25_NUM_JOINTS = 25
# An OpenPose 1.3 file is ~1 KB per person and 4 levels deep (people[i].pose_keypoints_2d[j]).
OPENPOSE_LIMITS = Limits(max_file_bytes=16 << 20, max_depth=8, max_items=1_000_000)


def read_openpose(path: str | Path) -> np.ndarray:
    """Read ``people[0].pose_keypoints_2d`` as (25, 3) float64 ``(x, y, confidence)``, full-resolution pixels.

    A missing file, ``"people": []`` or an empty keypoint list gives zeros (StackFLOW's convention: "no
    detection" = zero confidence). Anything else malformed raises ValueError naming the file and field.
    """
    path = Path(path)
    zeros = np.zeros((BODY25_NUM_JOINTS, 3))
    if not path.is_file():
        return zeros
    data = read_json(path, OPENPOSE_LIMITS)  # ValueError naming the file: not JSON, too large, too deep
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
