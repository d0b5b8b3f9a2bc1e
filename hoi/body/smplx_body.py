"""SMPL, SMPL-H and SMPL-X (MPI, licensed model files the user supplies) behind the ``BodyModel`` interface.

The bodies come from smplx's ``SMPLLayer`` / ``SMPLHLayer`` / ``SMPLXLayer`` (rotation-matrix input), with
10 betas and identity (flat) hand, jaw and eye rotations. Joints are smplx's ``joints[:, :22]``, parts the
argmax over the first 22 columns of the skinning ``weights`` (docs/method.md §2). Frame: SMPL's own canonical
frame (metres, y up, facing +z).

Model files. Only ``.npz`` is accepted, read with ``np.load(allow_pickle=False)``: MPI's ``.pkl`` files
hold chumpy objects and unpickling runs arbitrary code, so we refuse them. For SMPL and SMPL-H the arrays
reach smplx as its ``data_struct`` and smplx opens nothing. ``SMPLX.__init__`` always re-reads its file
(with ``allow_pickle=True``; SMPL-X ``.npz`` files may carry pickled extra fields), so for SMPL-X we
write the checked numeric arrays to a private temporary ``.npz`` and hand smplx that one. Where ``.npz``
files come from is in ``NPZ_SOURCES`` (the ``.pkl`` error message prints it); this package never unpickles
a body model.

Where the file is looked up (``model_dir`` may also be the file itself): ``model_dir/<name>/<FILE>`` then
``model_dir/<FILE>``, with ``<FILE>`` = ``SMPL_NEUTRAL.npz``, ``SMPLH_MALE.npz``, ``SMPLX_NEUTRAL.npz`` ...
(smplx's naming: model prefix, upper-case gender).
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from hoi.body.base import BodyModel
from hoi.body.skeleton import FACE_FOOT_KEYPOINT_NAMES, NUM_BODY_JOINTS, SMPL_PARENTS

SmplName = Literal["smpl", "smplh", "smplx"]
Gender = Literal["neutral", "male", "female"]

FILE_PREFIX: dict[str, str] = {"smpl": "SMPL", "smplh": "SMPLH", "smplx": "SMPLX"}
NUM_VERTICES: dict[str, int] = {"smpl": 6890, "smplh": 6890, "smplx": 10475}
NUM_JOINTS: dict[str, int] = {"smpl": 24, "smplh": 52, "smplx": 55}
NUM_BETAS = 10

# smplx's vertex ids for the face and foot keypoints, named as in FACE_FOOT_KEYPOINT_NAMES.
_VERTEX_ID_KEYS = (
    "nose",
    "reye",
    "leye",
    "rear",
    "lear",
    "LBigToe",
    "LSmallToe",
    "LHeel",
    "RBigToe",
    "RSmallToe",
    "RHeel",
)

NPZ_SOURCES = """\
  SMPL-X: MPI's download already holds SMPLX_<GENDER>.npz.
  SMPL-H: MPI's "Extended SMPL+H model" (the AMASS release) holds smplh/<gender>/model.npz;
          put it here as SMPLH_<GENDER>.npz (its missing hand PCA fields are filled with zeros).
  SMPL:   convert the .pkl once, in a throw-away environment with chumpy, with the smplx repository's
          tools/clean_ch.py, then np.savez the arrays (v_template, f, shapedirs, posedirs, J_regressor,
          kintree_table, weights).
"""
"""Where ``.npz`` body models come from (printed by the ``.pkl`` error)."""

_REQUIRED_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "kintree_table", "weights")
# Needed by smplx's constructors but unused with flat hands / no face contour: zeros when absent.
_HAND_KEYS = ("hands_componentsl", "hands_componentsr", "hands_meanl", "hands_meanr")
_FACE_KEYS = ("lmk_faces_idx", "lmk_bary_coords")


def model_file_name(name: SmplName, gender: Gender) -> str:
    """smplx's file name for a model, e.g. ``SMPLH_MALE.npz``."""
    return f"{FILE_PREFIX[name]}_{gender.upper()}.npz"


def resolve_model_file(name: SmplName, model_dir: str | Path, gender: Gender) -> Path:
    """The ``.npz`` model file for ``name``/``gender`` under ``model_dir``, or ``model_dir`` if it is a file.

    Raises:
        FileNotFoundError: nothing found; the message lists every path tried.
        ValueError: only a ``.pkl`` was found (chumpy pickles are refused; the message says how to convert).
    """
    model_dir = Path(model_dir)
    file_name = model_file_name(name, gender)
    if model_dir.is_file():
        candidates = [model_dir]
    else:
        candidates = [model_dir / name / file_name, model_dir / file_name]
    for path in candidates:
        if path.suffix == ".pkl" and path.is_file():
            raise ValueError(_pkl_message(path))
        if path.is_file():
            return path
    for path in candidates:
        if path.with_suffix(".pkl").is_file():
            raise ValueError(_pkl_message(path.with_suffix(".pkl")))
    if not model_dir.exists():
        raise FileNotFoundError(
            f"{name} model folder {model_dir} does not exist; expected {model_dir / name / file_name} "
            f"or {model_dir / file_name}"
        )
    tried = ", ".join(str(p) for p in candidates)
    raise FileNotFoundError(f"{name} model file {file_name} not found; tried {tried}")


def _pkl_message(path: Path) -> str:
    return (
        f"{path}: .pkl body-model files are refused (MPI's pickles hold chumpy objects and unpickling runs "
        f"code). Use the .npz release instead, as {path.with_suffix('.npz').name}:\n" + NPZ_SOURCES
    )


def load_model_arrays(path: Path, name: SmplName) -> dict[str, np.ndarray]:
    """The arrays smplx needs from an ``.npz`` model file, read without unpickling, shapes checked.

    Raises:
        ValueError: not an ``.npz``, a pickled (object) array among the needed fields, or a missing or
            wrongly shaped field; the message names the file and the field.
    """
    if path.suffix != ".npz":
        raise ValueError(
            _pkl_message(path) if path.suffix == ".pkl" else f"{path}: expected an .npz model file"
        )
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise ValueError(f"{path}: not a readable .npz file ({error})") from error
    if not isinstance(archive, np.lib.npyio.NpzFile):  # a bare .npy renamed .npz
        raise ValueError(f"{path}: not an .npz archive (holds a single array)")
    wanted = _REQUIRED_KEYS + (_HAND_KEYS if name != "smpl" else ()) + (_FACE_KEYS if name == "smplx" else ())
    arrays: dict[str, np.ndarray] = {}
    with archive:
        for key in wanted:
            if key not in archive.files:
                continue
            try:
                arrays[key] = np.asarray(archive[key])
            except ValueError as error:  # object arrays need pickle
                raise ValueError(
                    f"{path}: field {key!r} is a pickled object array, which we refuse to load; store it as "
                    "a plain numeric array (e.g. a dense J_regressor via .todense())"
                ) from error
    _check_arrays(arrays, path, name)
    return arrays


def _check_arrays(arrays: dict[str, np.ndarray], path: Path, name: SmplName) -> None:
    missing = [k for k in _REQUIRED_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing fields {missing} (a {name} model needs {list(_REQUIRED_KEYS)})")
    v, j = NUM_VERTICES[name], NUM_JOINTS[name]
    for key, value in arrays.items():
        if value.dtype.kind not in "fiub":
            raise ValueError(f"{path}: field {key!r} has dtype {value.dtype}, expected a numeric array")

    def expect(key: str, ok: bool, expected: str) -> None:
        if not ok:
            raise ValueError(
                f"{path}: field {key!r} has shape {arrays[key].shape}, expected {expected} for {name}"
            )

    expect("v_template", arrays["v_template"].shape == (v, 3), f"({v}, 3)")
    f = arrays["f"]
    expect("f", f.ndim == 2 and f.shape[1] == 3 and f.shape[0] > 0, "(F, 3)")
    if f.min() < 0 or f.max() >= v:
        raise ValueError(f"{path}: field 'f' indexes vertices outside 0..{v - 1}")
    sd = arrays["shapedirs"]
    expect(
        "shapedirs",
        sd.ndim == 3 and sd.shape[:2] == (v, 3) and sd.shape[2] >= NUM_BETAS,
        f"({v}, 3, >={NUM_BETAS})",
    )
    pd = arrays["posedirs"]
    expect(
        "posedirs", pd.shape[-1] == 9 * (j - 1) and pd.size == v * 3 * 9 * (j - 1), f"({v}, 3, {9 * (j - 1)})"
    )
    expect("J_regressor", arrays["J_regressor"].shape == (j, v), f"({j}, {v})")
    expect("kintree_table", arrays["kintree_table"].shape == (2, j), f"(2, {j})")
    expect("weights", arrays["weights"].shape == (v, j), f"({v}, {j})")
    parents = arrays["kintree_table"][0].astype(np.int64)
    if tuple(int(p) for p in parents[1:NUM_BODY_JOINTS]) != SMPL_PARENTS[1:]:
        raise ValueError(
            f"{path}: field 'kintree_table' does not hold the SMPL body-joint parents {SMPL_PARENTS}"
        )


def _fill_unused(arrays: dict[str, np.ndarray], name: SmplName) -> dict[str, np.ndarray]:
    """Zeros for the hand-PCA and face-landmark fields smplx reads but flat hands never use."""
    arrays = dict(arrays)
    if name != "smpl":
        for key, shape in (("hands_componentsl", (45, 45)), ("hands_componentsr", (45, 45))):
            arrays.setdefault(key, np.zeros(shape, np.float32))
        for key in ("hands_meanl", "hands_meanr"):
            arrays.setdefault(key, np.zeros(45, np.float32))
    if name == "smplx":
        arrays.setdefault("lmk_faces_idx", np.zeros(1, np.int64))
        arrays.setdefault("lmk_bary_coords", np.full((1, 3), 1.0 / 3.0, np.float32))
    return arrays


def _build_layer(
    name: SmplName, arrays: dict[str, np.ndarray], path: Path, gender: Gender, dtype: torch.dtype
):
    # lazy: smplx serves the SMPL-family bodies only (the user's licensed model files)
    import smplx
    from smplx.utils import Struct

    common = dict(gender=gender, dtype=dtype, num_betas=NUM_BETAS)
    # smplx prints a warning for models with few shape components; the 10 we use are always there.
    with contextlib.redirect_stdout(io.StringIO()):
        if name == "smpl":
            return smplx.SMPLLayer(model_path=str(path), data_struct=Struct(**arrays), **common)
        hand = dict(use_pca=False, flat_hand_mean=True)
        if name == "smplh":
            return smplx.SMPLHLayer(model_path=str(path), data_struct=Struct(**arrays), **hand, **common)
        with tempfile.TemporaryDirectory(prefix="hoi_smplx_") as tmp:
            clean = Path(tmp) / model_file_name(name, gender)
            np.savez(clean, **arrays)
            return smplx.SMPLXLayer(
                model_path=str(clean), ext="npz", num_expression_coeffs=10, **hand, **common
            )


class SMPLXBody(BodyModel):
    """SMPL / SMPL-H / SMPL-X through smplx (see the module docstring).

    Args:
        name: ``'smpl'``, ``'smplh'`` or ``'smplx'``.
        model_file: the ``.npz`` model file (see ``resolve_model_file``).
        gender: recorded (the file decides the body; smplx uses it only for naming).
        dtype: floating dtype of buffers and outputs.
    """

    shape_dim = NUM_BETAS

    def __init__(
        self, name: SmplName, model_file: str | Path, *, gender: Gender = "neutral", dtype=torch.float32
    ):
        super().__init__()
        if name not in FILE_PREFIX:
            raise ValueError(f"name: expected one of {sorted(FILE_PREFIX)}, got {name!r}")
        model_file = Path(model_file)
        if not model_file.is_file():
            raise FileNotFoundError(f"{name} model file {model_file} does not exist")
        arrays = _fill_unused(load_model_arrays(model_file, name), name)
        self.name = name
        self.gender = gender
        self.model_file = model_file
        self.layer = _build_layer(name, arrays, model_file, gender, dtype)
        vertex_ids = np.array([_vertex_ids(name)[k] for k in _VERTEX_ID_KEYS])
        keypoint_weights = torch.zeros(len(FACE_FOOT_KEYPOINT_NAMES), NUM_VERTICES[name], dtype=dtype)
        keypoint_weights[torch.arange(len(vertex_ids)), torch.from_numpy(vertex_ids)] = 1.0
        # The joint regressor applied to the template and to the shape directions: the rest joints
        # J(β) = J_regressor (v_template + shapedirs β) = J_template + J_shapedirs β need no shaped mesh.
        regressor = self.layer.J_regressor.to(torch.float64)
        j_template = regressor @ self.layer.v_template.to(torch.float64)
        j_shapedirs = torch.einsum("jv,vdk->jdk", regressor, self.layer.shapedirs.to(torch.float64))
        buffers = {
            "faces": torch.as_tensor(arrays["f"].astype(np.int64)),
            "parts": torch.as_tensor(arrays["weights"][:, :NUM_BODY_JOINTS].argmax(axis=1).astype(np.int64)),
            "keypoint_weights": keypoint_weights,
            "j_template": j_template.to(dtype),
            "j_shapedirs": j_shapedirs[..., :NUM_BETAS].to(dtype),
        }
        for key, value in buffers.items():
            self.register_buffer(key, value, persistent=False)

    def default_shape(self, batch_size: int) -> Tensor:
        """(B, 10) zero betas: the template shape."""
        return torch.zeros(batch_size, NUM_BETAS, dtype=self.dtype, device=self.device)

    def _rest_joints(self, shape: Tensor) -> Tensor:
        """(B, J, 3) rest joints of all J model joints (hands, jaw, eyes included) for betas (B, 10)."""
        return self.j_template + torch.einsum("jdk,bk->bjd", self.j_shapedirs, shape)

    def _rest_pelvis(self, shape: Tensor) -> Tensor:
        return self.j_template[0] + shape @ self.j_shapedirs[0].T

    def _forward_local(
        self, body_pose: Tensor, shape: Tensor, vertex_ids: Tensor | None, shape_index: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        if vertex_ids is not None:
            return self._forward_subset(body_pose, shape, vertex_ids, shape_index)
        if shape_index is not None:  # smplx's layer blends per body: nothing to share on the full mesh
            shape = shape[shape_index]
        batch_size = body_pose.shape[0]
        eye = torch.eye(3, dtype=self.dtype, device=self.device)
        if self.name == "smpl":  # SMPL's 23 body joints end with the two hand joints: kept flat
            body_pose = torch.cat([body_pose, eye.expand(batch_size, 2, 3, 3)], dim=1)
        output = self.layer(
            betas=shape,
            global_orient=eye.expand(batch_size, 1, 3, 3),
            body_pose=body_pose,
            transl=torch.zeros(batch_size, 3, dtype=self.dtype, device=self.device),
        )
        return output.vertices, output.joints[:, :NUM_BODY_JOINTS], self._rest_pelvis(shape)

    def _forward_subset(
        self, body_pose: Tensor, shape: Tensor, vertex_ids: Tensor, shape_index: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """smplx's ``lbs`` restricted to the vertices ``vertex_ids`` (V',): same vertices, same joints.

        The rest joints come from the precomputed regressor of the template and shape directions. Hand,
        jaw and eye joints are identity (flat hands), so their pose-corrective rows multiply exact zeros
        and only the 21 body joints' rows of ``posedirs`` are kept. The shaped rest joints and vertices
        are computed once per row of ``shape`` and gathered by ``shape_index``.
        """
        # lazy: smplx serves the SMPL-family bodies only (the user's licensed model files)
        from smplx.lbs import batch_rigid_transform, blend_shapes

        layer = self.layer
        batch_size = body_pose.shape[0]
        num_joints = self.j_template.shape[0]
        eye = torch.eye(3, dtype=self.dtype, device=self.device)
        rotations = torch.cat(
            [
                eye.expand(batch_size, 1, 3, 3),
                body_pose,
                eye.expand(batch_size, num_joints - 1 - body_pose.shape[1], 3, 3),
            ],
            dim=1,
        )
        shapedirs = layer.shapedirs[..., :NUM_BETAS].index_select(0, vertex_ids)
        rest_joints = self._rest_joints(shape)
        v_shaped = layer.v_template.index_select(0, vertex_ids) + blend_shapes(shape, shapedirs)
        if shape_index is not None:
            rest_joints, v_shaped = rest_joints[shape_index], v_shaped[shape_index]
        posed_joints, transforms = batch_rigid_transform(
            rotations, rest_joints, layer.parents, dtype=self.dtype
        )

        num_vertices = layer.v_template.shape[0]
        feature = (body_pose - eye).reshape(batch_size, -1)  # (B, 21 * 9)
        posedirs = layer.posedirs[: feature.shape[1]].reshape(feature.shape[1], num_vertices, 3)
        posedirs = posedirs.index_select(1, vertex_ids).reshape(feature.shape[1], -1)
        v_posed = v_shaped + (feature @ posedirs).reshape(batch_size, -1, 3)
        weights = layer.lbs_weights.index_select(0, vertex_ids)  # (V', J)
        blend = torch.einsum("vj,bjik->bvik", weights, transforms[:, :, :3, :])  # (B, V', 3, 4)
        vertices = (blend[..., :3] @ v_posed[..., None])[..., 0] + blend[..., 3]
        return vertices, posed_joints[:, :NUM_BODY_JOINTS], rest_joints[:, 0]


def _vertex_ids(name: SmplName) -> dict[str, int]:
    # lazy: smplx serves the SMPL-family bodies only (the user's licensed model files)
    from smplx.vertex_ids import vertex_ids

    return vertex_ids["smplx" if name == "smplx" else "smplh"]


def build_smplx_body(
    name: SmplName,
    model_dir: str | Path | None,
    *,
    gender: Gender = "neutral",
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> SMPLXBody:
    """Find the model file under ``model_dir`` (see ``resolve_model_file``) and build the body."""
    if model_dir is None:
        raise ValueError(
            f"model_dir: the {name} body needs the licensed MPI model files; pass model_dir= a folder "
            f"holding {name}/{model_file_name(name, gender)} (or the .npz file itself)"
        )
    if os.fspath(model_dir) == "":
        raise ValueError("model_dir: empty path")
    body = SMPLXBody(name, resolve_model_file(name, model_dir, gender), gender=gender, dtype=dtype)
    return body.to(device) if device is not None else body
