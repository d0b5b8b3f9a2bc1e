"""Body models behind one interface: anny (default, embedded, Apache-2.0) and SMPL / SMPL-H / SMPL-X (smplx,
from the user's licensed ``.npz`` model files).

Every backend takes a pose ``(B, 22, 3, 3)`` (global orientation then the 21 SMPL body joints, parent-relative
rotation matrices), a shape ``(B, shape_dim)`` and a translation ``(B, 3)``, and returns vertices
``(B, V, 3)`` and the 22 SMPL-order joints ``(B, 22, 3)`` in metres, in the SMPL canonical frame (y up, facing
+z), the global orientation rotating about the rest pelvis J0 as in smplx. See ``hoi.body.base``.

Example::

    body = build_body_model("anny")  # or build_body_model("smplh", model_dir="data/models", gender="male")
    out = body(torch.eye(3).expand(1, 22, 3, 3))  # identity pose, default shape, zero translation
    keypoints = body25(body, out)  # (1, 25, 3) OpenPose BODY_25
    anchors = body(pose, shape, vertex_ids=ids).vertices  # (B, len(ids), 3): skins those vertices only

``vertex_ids`` (any order, repeats allowed) gives the full result's ``vertices[:, ids]`` at the cost of
those vertices; ``shape_index`` lets bodies that share a shape (a mode and its samples) share its blend
shapes (``hoi.body.base``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import torch

from hoi.body.anny_body import AnnyBody
from hoi.body.base import BodyModel, BodyOutput
from hoi.body.body25 import body25, load_body25_regressor
from hoi.body.skeleton import BODY25_NAMES, SMPL_JOINT_NAMES, SMPL_PARENTS
from hoi.body.smplx_body import build_smplx_body

__all__ = [
    "BODY25_NAMES",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "BodyModel",
    "BodyOutput",
    "body25",
    "build_body_model",
    "load_body25_regressor",
]

BODY_MODEL_NAMES = ("anny", "smpl", "smplh", "smplx")


def build_body_model(
    name: Literal["anny", "smpl", "smplh", "smplx"] = "anny",
    *,
    model_dir: str | Path | None = None,
    gender: Literal["neutral", "male", "female"] = "neutral",
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> BodyModel:
    """Build a body model.

    Args:
        name: ``'anny'`` (no files needed; first use builds anny's cache, about 60 s) or ``'smpl'``,
            ``'smplh'``, ``'smplx'`` (need ``model_dir``).
        model_dir: folder with ``<name>/<PREFIX>_<GENDER>.npz`` (smplx naming, e.g. ``smplh/SMPLH_MALE.npz``)
            or ``<PREFIX>_<GENDER>.npz``, or the ``.npz`` file itself. Ignored for anny.
        gender: which model file (SMPL family) or the default gender phenotype (anny: male 0, neutral 0.5,
            female 1).
        device, dtype: where the model lives and its floating dtype.
    Raises:
        ValueError: unknown name or gender, no ``model_dir`` for the SMPL family, a ``.pkl`` model file.
        FileNotFoundError: the model folder or file does not exist.
    """
    if name not in BODY_MODEL_NAMES:
        raise ValueError(f"name: expected one of {BODY_MODEL_NAMES}, got {name!r}")
    if gender not in ("neutral", "male", "female"):
        raise ValueError(f"gender: expected 'neutral', 'male' or 'female', got {gender!r}")
    if name == "anny":
        return AnnyBody(gender=gender, dtype=dtype, device=device)

    return build_smplx_body(name, model_dir, gender=gender, device=device, dtype=dtype)
