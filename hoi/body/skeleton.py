"""Skeleton constants shared by every body backend: the 22-joint SMPL body skeleton and OpenPose BODY_25.

All backends report joints in the SMPL body order below, in the SMPL canonical frame (metres, y up, the
body facing +z and its left side at +x at identity pose). ``BODY25_FROM_SMPL`` says which BODY_25
keypoints are plain SMPL joints; the others come from vertices (``FACE_FOOT_KEYPOINT_NAMES``).
"""

from __future__ import annotations

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)
"""The 22 SMPL body joints (SMPL, SMPL-H and SMPL-X share them), pelvis first."""

SMPL_PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
"""Parent index of each of the 22 SMPL body joints; -1 for the pelvis (the root)."""

NUM_BODY_JOINTS = len(SMPL_JOINT_NAMES)

BODY25_NAMES: tuple[str, ...] = (
    "nose",
    "neck",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "mid_hip",
    "right_hip",
    "right_knee",
    "right_ankle",
    "left_hip",
    "left_knee",
    "left_ankle",
    "right_eye",
    "left_eye",
    "right_ear",
    "left_ear",
    "left_big_toe",
    "left_small_toe",
    "left_heel",
    "right_big_toe",
    "right_small_toe",
    "right_heel",
)
"""OpenPose BODY_25 keypoint order (docs/method.md §9.1)."""

BODY25_LR_PAIRS: tuple[tuple[int, int], ...] = tuple(
    (i, BODY25_NAMES.index("left_" + name[len("right_") :]))
    for i, name in enumerate(BODY25_NAMES)
    if name.startswith("right_")
)
"""(right, left) BODY_25 index pairs: shoulders, elbows, wrists, hips, knees, ankles, eyes, ears, feet (11)."""

BODY25_FROM_SMPL: dict[int, int] = {
    1: SMPL_JOINT_NAMES.index("neck"),
    2: SMPL_JOINT_NAMES.index("right_shoulder"),
    3: SMPL_JOINT_NAMES.index("right_elbow"),
    4: SMPL_JOINT_NAMES.index("right_wrist"),
    5: SMPL_JOINT_NAMES.index("left_shoulder"),
    6: SMPL_JOINT_NAMES.index("left_elbow"),
    7: SMPL_JOINT_NAMES.index("left_wrist"),
    9: SMPL_JOINT_NAMES.index("right_hip"),
    10: SMPL_JOINT_NAMES.index("right_knee"),
    11: SMPL_JOINT_NAMES.index("right_ankle"),
    12: SMPL_JOINT_NAMES.index("left_hip"),
    13: SMPL_JOINT_NAMES.index("left_knee"),
    14: SMPL_JOINT_NAMES.index("left_ankle"),
}
"""BODY_25 index -> SMPL joint index, for the keypoints that are SMPL joints (mid-hip, #8, is the mean of
the two hips)."""

FACE_FOOT_KEYPOINT_NAMES: tuple[str, ...] = (BODY25_NAMES[0], *BODY25_NAMES[15:])
"""The 11 vertex-based keypoints every backend provides (``BodyModel.keypoint_weights`` rows), in the
order of smplx's ``VertexJointSelector``: nose, eyes, ears, then the feet (BODY_25 #0 and #15–24)."""

BODY25_FROM_FACE_FOOT: dict[int, int] = {
    BODY25_NAMES.index(n): i for i, n in enumerate(FACE_FOOT_KEYPOINT_NAMES)
}
"""BODY_25 index -> row of ``FACE_FOOT_KEYPOINT_NAMES``."""
