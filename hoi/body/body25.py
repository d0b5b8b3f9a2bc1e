"""OpenPose BODY_25 3D keypoints from a posed body (docs/method.md §7.1, §9.1-9.2).

With EasyMocap's vertex regressor (``J_regressor_body25_smplh.txt`` / ``_smplx.txt``) the keypoints are
``J_reg (25, V) @ vertices``, as StackFLOW's post-optimisation does. Without one (e.g. for anny, or when the
file is not at hand) they are approximated:

* neck, shoulders, elbows, wrists, hips, knees, ankles = the SMPL joints of the same name
  (``hoi.body.skeleton.BODY25_FROM_SMPL``), mid-hip = mean of the two hips;
* nose, eyes, ears, big/small toes, heels = ``model.keypoint_weights @ vertices``: for the SMPL family
  smplx's OpenPose vertex picks (``smplx.vertex_ids``, one vertex each), for anny the COCO-WholeBody
  regressor shipped with anny (``anny/data/keypoints/coco.pth``, weighted vertex means).

The approximation differs from EasyMocap's regressor by a few cm (its joints are vertex regressions, not
SMPL's skeleton joints); use the regressor where the 2D keypoints must match OpenPose closely.

Sparse weights. anny's regressor spreads each keypoint over many vertices (5,927 in all, the ears alone
4,105) with a long tail of tiny weights, so skinning "the vertices BODY_25 reads" would skin nearly half
the mesh. :func:`sparse_keypoint_weights` keeps, per row, the fewest largest weights that hold ``mass`` of
it and renormalises them: at the default 0.99 anny's rows keep 9-62 vertices (301 in all) and the
keypoints move by at most about 0.2 mm over random poses and shapes (``tests/test_body25_sparse.py``
checks ≤ 1 mm against the dense regressor). smplx's rows (one vertex each) are unchanged. Pass the result
as ``keypoint_weights=`` to :func:`body25_vertex_ids` and :func:`body25`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from hoi.body.base import BodyModel, BodyOutput
from hoi.body.skeleton import BODY25_FROM_FACE_FOOT, BODY25_FROM_SMPL, BODY25_NAMES, SMPL_JOINT_NAMES

NUM_BODY25 = len(BODY25_NAMES)


def load_body25_regressor(path: str | Path, *, dtype: torch.dtype = torch.float32) -> Tensor:
    """Read EasyMocap's sparse regressor text file and return its first 25 rows, dense (25, V).

    Format: a first line ``# rows cols`` (e.g. ``# 67 6890``), then one ``row col value`` line per
    non-zero entry (0-based indices). Rows 25 and up (hands, face) are dropped.

    Raises:
        FileNotFoundError: no such file.
        ValueError: bad header, a malformed line, an index out of range, or fewer than 25 rows; the
            message names the file and the line.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"BODY_25 regressor {path} does not exist (EasyMocap data/smplx/J_regressor_body25_*.txt)"
        )
    with path.open("r", encoding="ascii") as stream:
        header = stream.readline().split()
        if len(header) != 3 or header[0] != "#" or not header[1].isdigit() or not header[2].isdigit():
            raise ValueError(f"{path}: line 1 must be '# rows cols', got {' '.join(header)!r}")
        rows, cols = int(header[1]), int(header[2])
        if rows < NUM_BODY25 or cols == 0:
            raise ValueError(
                f"{path}: header says {rows} rows x {cols} columns, expected >= {NUM_BODY25} rows"
            )
        dense = np.zeros((NUM_BODY25, cols), dtype=np.float64)
        for number, line in enumerate(stream, start=2):
            fields = line.split()
            if not fields:
                continue
            try:
                row, col, value = int(fields[0]), int(fields[1]), float(fields[2])
                if len(fields) != 3:
                    raise ValueError
            except (ValueError, IndexError):
                raise ValueError(
                    f"{path}: line {number} must be 'row col value', got {line.strip()!r}"
                ) from None
            if not (0 <= row < rows and 0 <= col < cols) or not np.isfinite(value):
                raise ValueError(
                    f"{path}: line {number}: entry ({row}, {col}) = {value} outside a {rows} x {cols} matrix"
                )
            if row < NUM_BODY25:
                dense[row, col] += value
    return torch.from_numpy(dense).to(dtype)


def sparse_keypoint_weights(weights: Tensor, mass: float = 0.99) -> Tensor:
    """(K, V) ``weights`` (K, V) with each row cut to its fewest largest entries holding ``mass`` of the row's
    total, then rescaled to the row's total (see the module docstring).

    A row's kept entries are its largest ones in order until their running sum reaches ``mass`` × the row
    sum (ties broken by vertex id); every other entry becomes 0. The weights must be ≥ 0 (a vertex mean).

    Raises:
        ValueError: ``weights`` not 2-D, a negative or non-finite entry, a row summing to 0, or ``mass``
            outside (0, 1].
    """
    if weights.ndim != 2:
        raise ValueError(f"keypoint weights: expected shape (K, V), got {tuple(weights.shape)}")
    if not 0.0 < mass <= 1.0:
        raise ValueError(f"keypoint weights: mass must be in (0, 1], got {mass}")
    if not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
        raise ValueError("keypoint weights: entries must be finite and ≥ 0 (weighted vertex means)")
    total = weights.sum(dim=1, keepdim=True)
    if bool((total <= 0).any()):
        raise ValueError(
            f"keypoint weights: rows {torch.nonzero(total[:, 0] <= 0).flatten().tolist()} sum to 0"
        )
    values, order = weights.sort(dim=1, descending=True, stable=True)
    before = values.cumsum(dim=1) - values  # mass of the larger entries: keep until it reaches the target
    kept = torch.where(before < mass * total, values, torch.zeros_like(values))
    sparse = torch.zeros_like(weights).scatter_(1, order, kept)
    return sparse * (total / sparse.sum(dim=1, keepdim=True))


def body25_vertex_ids(
    model: BodyModel, regressor: Tensor | None = None, *, keypoint_weights: Tensor | None = None
) -> Tensor:
    """(N,) sorted int64 ids of the vertices that :func:`body25` reads: the non-zero columns of
    ``regressor`` (25, V), or of ``keypoint_weights`` (default ``model.keypoint_weights``) for the
    approximation.

    Pose the body with ``vertex_ids=`` these and pass the same ids (and ``keypoint_weights``) to
    :func:`body25`: the keypoints are those of the full mesh, while only these vertices are skinned.
    """
    weights = _weights(model, regressor, keypoint_weights)
    return torch.nonzero(weights.abs().sum(dim=0) > 0).flatten().to(device=model.device)


def _weights(model: BodyModel, regressor: Tensor | None, keypoint_weights: Tensor | None) -> Tensor:
    if regressor is not None:
        return regressor
    if keypoint_weights is None:
        return model.keypoint_weights
    expected = tuple(model.keypoint_weights.shape)
    if tuple(keypoint_weights.shape) != expected:
        raise ValueError(f"keypoint_weights: expected shape {expected}, got {tuple(keypoint_weights.shape)}")
    return keypoint_weights


def body25(
    model: BodyModel,
    output: BodyOutput,
    regressor: Tensor | None = None,
    *,
    vertex_ids: Tensor | None = None,
    keypoint_weights: Tensor | None = None,
) -> Tensor:
    """(B, 25, 3) BODY_25 keypoints of a posed body, same frame and units as ``output``.

    Args:
        model: the body model that produced ``output`` (its ``keypoint_weights`` serve the approximation).
        output: ``BodyOutput`` with vertices (B, V, 3) — or (B, N, 3), the vertices ``vertex_ids`` only —
            and joints (B, 22, 3).
        regressor: optional (25, V) vertex regressor (``load_body25_regressor``); None = approximation
            (see the module docstring).
        vertex_ids: (N,) distinct ids of the vertices in ``output`` (e.g. :func:`body25_vertex_ids`), or
            None for the full mesh. They must cover every vertex the regressor reads.
        keypoint_weights: (11, V) rows for the approximation's vertex keypoints instead of
            ``model.keypoint_weights`` (e.g. :func:`sparse_keypoint_weights`); ignored with a regressor.
    """
    vertices = output.vertices
    weights = _weights(model, regressor, keypoint_weights)
    if vertex_ids is not None:
        if vertex_ids.ndim != 1 or vertices.shape[1] != vertex_ids.shape[0]:
            raise ValueError(
                f"output: {vertices.shape[1]} vertices, but vertex_ids lists {tuple(vertex_ids.shape)}"
            )
        if regressor is not None and (regressor.ndim != 2 or regressor.shape[0] != NUM_BODY25):
            raise ValueError(f"regressor: expected shape ({NUM_BODY25}, V), got {tuple(weights.shape)}")
        # Only the listed columns; the keypoints are unchanged when they cover the regressor's support.
        weights = weights[:, vertex_ids.to(device=weights.device)]
    elif regressor is not None:
        if regressor.ndim != 2 or tuple(regressor.shape) != (NUM_BODY25, vertices.shape[1]):
            raise ValueError(
                f"regressor: expected shape ({NUM_BODY25}, {vertices.shape[1]}) for a "
                f"{vertices.shape[1]}-vertex body, got {tuple(regressor.shape)}"
            )
    elif weights.shape[1] != vertices.shape[1]:
        raise ValueError(
            f"output: {vertices.shape[1]} vertices, but the {model.name} model has {weights.shape[1]}"
        )
    if regressor is not None:
        return torch.einsum("kv,bvd->bkd", weights.to(vertices), vertices)
    joints = output.joints
    face_foot = torch.einsum("kv,bvd->bkd", weights.to(vertices), vertices)
    mid_hip = joints[:, _HIPS].mean(dim=1, keepdim=True)
    # One gather from [joints (22) | face & foot (11) | mid-hip (1)]: 25 selects and a stack cost 10× more
    # in the backward (each select's gradient is a zero-filled copy of its whole input).
    order = torch.as_tensor(_ORDER, device=joints.device)
    return torch.cat([joints, face_foot, mid_hip], dim=1).index_select(1, order)


_HIPS = [SMPL_JOINT_NAMES.index("left_hip"), SMPL_JOINT_NAMES.index("right_hip")]


def _gather_order() -> list[int]:
    """Row of each BODY_25 keypoint in ``[joints (22) | face & foot (11) | mid-hip (1)]``."""
    order = [-1] * NUM_BODY25
    for k, j in BODY25_FROM_SMPL.items():
        order[k] = j
    for k, row in BODY25_FROM_FACE_FOOT.items():
        order[k] = len(SMPL_JOINT_NAMES) + row
    order[BODY25_NAMES.index("mid_hip")] = len(SMPL_JOINT_NAMES) + len(BODY25_FROM_FACE_FOOT)
    if min(order) < 0:
        raise RuntimeError("hoi.body.skeleton: BODY_25 keypoints without a source")
    return order


_ORDER = _gather_order()
