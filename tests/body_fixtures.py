"""Fabricated SMPL / SMPL-H / SMPL-X model files for tests (random values, real sizes and tree structure).

The files have the real vertex and joint counts, the real SMPL-family kinematic trees (``kintree_table``
with MPI's uint32 root marker), and every field smplx reads. Values are random from ``seed``: a random
skeleton, vertices scattered around their main joint, skinning weights split between a vertex's main
joint and its parent (rows sum to 1), a sparse row-normalised ``J_regressor``, random shape directions
and pose correctives on a subset of vertices. Nothing is downloaded; files are written where the test
asks (``tmp_path``) and stay a few MB because the sparse fields compress.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SMPL_BODY_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)


def _hand_parents(wrist: int, first: int) -> list[int]:
    """15 finger joints, 5 chains of 3 from the wrist, numbered from ``first``."""
    parents = []
    for finger in range(5):
        base = first + 3 * finger
        parents += [wrist, base, base + 1]
    return parents


PARENTS: dict[str, tuple[int, ...]] = {
    "smpl": (*SMPL_BODY_PARENTS, 20, 21),
    "smplh": (*SMPL_BODY_PARENTS, *_hand_parents(20, 22), *_hand_parents(21, 37)),
    "smplx": (*SMPL_BODY_PARENTS, 15, 15, 15, *_hand_parents(20, 25), *_hand_parents(21, 40)),
}
NUM_VERTICES = {"smpl": 6890, "smplh": 6890, "smplx": 10475}
NUM_FACES = {"smpl": 13776, "smplh": 13776, "smplx": 20908}
PREFIX = {"smpl": "SMPL", "smplh": "SMPLH", "smplx": "SMPLX"}


def fake_model_arrays(name: str, seed: int, *, blendshapes: bool = True) -> dict[str, np.ndarray]:
    """The arrays of a fabricated model file (see the module docstring).

    Args:
        name: ``'smpl'``, ``'smplh'`` or ``'smplx'``.
        seed: seeds every random value.
        blendshapes: False gives zero ``shapedirs`` and ``posedirs``.
    """
    rng = np.random.default_rng(seed)
    parents = np.array(PARENTS[name])
    num_joints, num_vertices = len(parents), NUM_VERTICES[name]

    joints = np.zeros((num_joints, 3))
    for j in range(1, num_joints):
        joints[j] = joints[parents[j]] + rng.normal(0.0, 0.12, 3)
    # Every joint owns some vertices; the rest are spread at random.
    owner = np.concatenate([np.repeat(np.arange(num_joints), 20), rng.integers(0, num_joints, num_vertices)])
    owner = rng.permutation(owner[:num_vertices])
    v_template = joints[owner] + rng.normal(0.0, 0.04, (num_vertices, 3))

    weights = np.zeros((num_vertices, num_joints), np.float32)
    main = rng.uniform(0.6, 1.0, num_vertices).astype(np.float32)  # 1 - main is exact: rows sum to 1.0
    weights[np.arange(num_vertices), owner] = main
    parent_of_owner = np.maximum(parents[owner], 0)
    weights[np.arange(num_vertices), parent_of_owner] += np.float32(1.0) - main

    j_regressor = np.zeros((num_joints, num_vertices), np.float32)
    for j in range(num_joints):
        picks = rng.choice(np.flatnonzero(owner == j), size=8)
        np.add.at(j_regressor[j], picks, rng.uniform(0.5, 1.0, 8))
        j_regressor[j] /= j_regressor[j].sum()

    num_betas = 16 if name == "smplh" else (10 if name == "smpl" else 20)  # SMPL-X: 10 shape + 10 expression
    shapedirs = np.zeros((num_vertices, 3, num_betas), np.float32)
    posedirs = np.zeros((num_vertices, 3, 9 * (num_joints - 1)), np.float32)
    if blendshapes:
        shapedirs[:] = rng.normal(0.0, 0.01, shapedirs.shape)
        rows = rng.choice(num_vertices, size=150, replace=False)  # sparse, so the file compresses
        posedirs[rows] = rng.normal(0.0, 0.01, (len(rows), 3, posedirs.shape[2]))

    kintree = np.stack([parents, np.arange(num_joints)]).astype(np.int64)
    kintree[0, 0] = 4294967295  # MPI files mark the root with uint32(-1)
    faces = np.stack([rng.permutation(num_vertices)[:3] for _ in range(8)])
    faces = np.concatenate([faces, rng.integers(0, num_vertices, (NUM_FACES[name] - len(faces), 3))])
    arrays = {
        "v_template": v_template,
        "f": faces.astype(np.uint32),
        "shapedirs": shapedirs,
        "posedirs": posedirs,
        "J_regressor": j_regressor,
        "kintree_table": kintree,
        "weights": weights,
    }
    if name in ("smplh", "smplx"):
        for side in "lr":
            arrays[f"hands_components{side}"] = rng.normal(0.0, 0.1, (45, 45)).astype(np.float32)
            arrays[f"hands_mean{side}"] = rng.normal(0.0, 0.1, 45).astype(np.float32)
    if name == "smplx":
        arrays["lmk_faces_idx"] = rng.integers(0, NUM_FACES[name], 51).astype(np.int64)
        bary = rng.uniform(0.0, 1.0, (51, 3))
        arrays["lmk_bary_coords"] = (bary / bary.sum(1, keepdims=True)).astype(np.float32)
    return arrays


def write_fake_model(
    name: str, directory: str | Path, seed: int, *, gender: str = "neutral", blendshapes: bool = True
) -> Path:
    """Write ``directory/<name>/<PREFIX>_<GENDER>.npz`` (smplx's layout) and return its path."""
    path = Path(directory) / name / f"{PREFIX[name]}_{gender.upper()}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **fake_model_arrays(name, seed, blendshapes=blendshapes))
    return path


def write_fake_smpl(
    directory: str | Path, seed: int, *, gender: str = "neutral", blendshapes: bool = True
) -> Path:
    return write_fake_model("smpl", directory, seed, gender=gender, blendshapes=blendshapes)


def write_fake_smplh(
    directory: str | Path, seed: int, *, gender: str = "male", blendshapes: bool = True
) -> Path:
    return write_fake_model("smplh", directory, seed, gender=gender, blendshapes=blendshapes)


def write_fake_smplx(
    directory: str | Path, seed: int, *, gender: str = "neutral", blendshapes: bool = True
) -> Path:
    return write_fake_model("smplx", directory, seed, gender=gender, blendshapes=blendshapes)


def fake_female_smplh_arrays(seed: int) -> dict[str, np.ndarray]:
    """A female SMPL-H that differs from the male ``fake_model_arrays('smplh', seed)`` as real ones do.

    Same skeleton regressor, topology, skinning and pose correctives; the template is the male one moved
    along the male shape space (betas drawn from ``seed``) plus a small residual no male shape reaches, and
    the shape directions are the male ones scaled and perturbed. So a female body is close to, but not
    exactly, a male body with other betas: the case the BEHAVE refit handles.
    """
    arrays = fake_model_arrays("smplh", seed)
    rng = np.random.default_rng([seed, 0xF])
    shapedirs = arrays["shapedirs"].astype(np.float64)
    offset = np.zeros(shapedirs.shape[2])
    offset[:10] = rng.normal(0.0, 1.5, 10)  # within the 10 betas the models use
    residual = rng.normal(0.0, 0.002, arrays["v_template"].shape)
    female = dict(arrays)
    female["v_template"] = arrays["v_template"] + shapedirs @ offset + residual
    female["shapedirs"] = (0.85 * shapedirs + rng.normal(0.0, 0.001, shapedirs.shape)).astype(np.float32)
    return female


def write_fake_smplh_female(directory: str | Path, seed: int) -> Path:
    """Write ``directory/smplh/SMPLH_FEMALE.npz`` (:func:`fake_female_smplh_arrays`) and return its path;
    pair it with ``write_fake_smplh(directory, seed)`` (the male of the same seed)."""
    path = Path(directory) / "smplh" / "SMPLH_FEMALE.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **fake_female_smplh_arrays(seed))
    return path
