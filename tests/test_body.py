"""Body-model layer: anny and the smplx backends against independent truths (numpy LBS on fabricated model
files, known rigid transforms, anny's own rest mesh), plus the BODY_25 reader and approximation."""

from __future__ import annotations

import itertools
import pickle
from pathlib import Path

import numpy as np
import pytest
import roma
import torch
from body_fixtures import PARENTS, fake_model_arrays, write_fake_model, write_fake_smplh

from hoi.body import (
    BODY25_NAMES,
    SMPL_JOINT_NAMES,
    SMPL_PARENTS,
    body25,
    build_body_model,
    load_body25_regressor,
)
from hoi.body.anny_body import ANNY_PHENOTYPE_NAMES, ANNY_TO_CANONICAL, AnnyBody
from hoi.body.smplx_body import SMPLXBody

F64 = torch.float64
SMPL_NAMES = ("smpl", "smplh", "smplx")
GENDER = {"smpl": "neutral", "smplh": "male", "smplx": "neutral"}
J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}


def random_pose(batch_size: int, seed: int, scale: float = 0.6) -> torch.Tensor:
    """(B, 22, 3, 3) rotations from seeded axis-angles."""
    rotvec = np.random.default_rng(seed).normal(0.0, scale, (batch_size, 22, 3))
    return roma.rotvec_to_rotmat(torch.from_numpy(rotvec))


def identity_pose(batch_size: int = 1) -> torch.Tensor:
    return torch.eye(3, dtype=F64).expand(batch_size, 22, 3, 3).clone()


def rot(axis: str, degrees: float) -> torch.Tensor:
    return roma.euler_to_rotmat(axis, [degrees], degrees=True, dtype=F64)


# ---- fabricated SMPL-family models ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def fake_dirs(tmp_path_factory) -> dict[str, Path]:
    dirs = {"blend": tmp_path_factory.mktemp("models"), "zero": tmp_path_factory.mktemp("models_zero")}
    for name in SMPL_NAMES:
        write_fake_model(name, dirs["blend"], seed=1, gender=GENDER[name])
        write_fake_model(name, dirs["zero"], seed=1, gender=GENDER[name], blendshapes=False)
    return dirs


@pytest.fixture(scope="module")
def smpl_models(fake_dirs) -> dict[tuple[str, str], SMPLXBody]:
    return {
        (name, kind): build_body_model(name, model_dir=fake_dirs[kind], gender=GENDER[name], dtype=F64)
        for name in SMPL_NAMES
        for kind in ("blend", "zero")
    }


def arrays64(name: str, blendshapes: bool = True) -> dict[str, np.ndarray]:
    """The fixture arrays as smplx sees them: float fields rounded through float32, then float64."""
    arrays = fake_model_arrays(name, seed=1, blendshapes=blendshapes)
    return {
        k: v.astype(np.float32).astype(np.float64) if v.dtype.kind == "f" else v for k, v in arrays.items()
    }


def numpy_lbs(
    name: str, pose: np.ndarray, betas: np.ndarray, transl: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Plain SMPL linear blend skinning (Loper et al. 2015), written from the paper, not from smplx.

    pose (B, 22, 3, 3): global orientation + 21 body joints; every other joint (hands, jaw, eyes) is identity.
    Returns vertices (B, V, 3) and the 22 body joints (B, 22, 3).
    """
    a = arrays64(name)
    parents = PARENTS[name]
    num_joints = len(parents)
    batch_size = pose.shape[0]
    rotations = np.tile(np.eye(3), (batch_size, num_joints, 1, 1))
    rotations[:, :22] = pose
    v_shaped = a["v_template"][None] + np.einsum("vdk,bk->bvd", a["shapedirs"][:, :, :10], betas)
    joints = np.einsum("jv,bvd->bjd", a["J_regressor"], v_shaped)
    pose_feature = (rotations[:, 1:] - np.eye(3)).reshape(batch_size, -1)
    posedirs = a["posedirs"].reshape(-1, pose_feature.shape[1])  # (V*3, P)
    v_posed = v_shaped + (pose_feature @ posedirs.T).reshape(batch_size, -1, 3)
    world = np.zeros((batch_size, num_joints, 4, 4))
    for j in range(num_joints):
        local = np.zeros((batch_size, 4, 4))
        local[:, :3, :3] = rotations[:, j]
        local[:, :3, 3] = joints[:, j] - (joints[:, parents[j]] if j > 0 else 0.0)
        local[:, 3, 3] = 1.0
        world[:, j] = local if j == 0 else world[:, parents[j]] @ local
    posed_joints = world[:, :, :3, 3].copy()
    skin = world.copy()
    skin[:, :, :3, 3] -= np.einsum("bjik,bjk->bji", world[:, :, :3, :3], joints)
    blended = np.einsum("vj,bjik->bvik", a["weights"], skin)
    vertices = np.einsum("bvik,bvk->bvi", blended[:, :, :3, :3], v_posed) + blended[:, :, :3, 3]
    return vertices + transl[:, None], posed_joints[:, :22] + transl[:, None]


@pytest.mark.parametrize("name", SMPL_NAMES)
def test_smplx_identity_pose_gives_template(smpl_models, name):
    body = smpl_models[(name, "zero")]
    a = arrays64(name, blendshapes=False)
    transl = torch.tensor([[0.1, -0.2, 0.3]], dtype=F64)
    out = body(identity_pose(), torch.randn(1, 10, dtype=F64), transl)
    np.testing.assert_allclose(out.vertices[0].numpy(), a["v_template"] + transl.numpy(), atol=1e-10)
    joints = a["J_regressor"][:22] @ a["v_template"] + transl.numpy()
    np.testing.assert_allclose(out.joints[0].numpy(), joints, atol=1e-10)
    assert out.vertices.dtype == F64 and out.joints.shape == (1, 22, 3)


@pytest.mark.parametrize("name", SMPL_NAMES)
def test_smplx_matches_numpy_lbs(smpl_models, name):
    body = smpl_models[(name, "blend")]
    pose = random_pose(3, seed=2)
    betas = torch.from_numpy(np.random.default_rng(3).normal(0.0, 1.0, (3, 10)))
    transl = torch.from_numpy(np.random.default_rng(4).normal(0.0, 1.0, (3, 3)))
    out = body(pose, betas, transl)
    vertices, joints = numpy_lbs(name, pose.numpy(), betas.numpy(), transl.numpy())
    np.testing.assert_allclose(out.vertices.numpy(), vertices, atol=1e-9)
    np.testing.assert_allclose(out.joints.numpy(), joints, atol=1e-9)


@pytest.mark.parametrize("name", SMPL_NAMES)
def test_smplx_global_orientation_rotates_about_rest_pelvis(smpl_models, name):
    body = smpl_models[(name, "blend")]
    a = arrays64(name)
    pose = random_pose(2, seed=5)
    betas = torch.from_numpy(np.random.default_rng(6).normal(0.0, 1.0, (2, 10)))
    transl = torch.tensor([[0.5, 1.0, -2.0], [0.0, 0.3, 4.0]], dtype=F64)
    local_pose = pose.clone()
    local_pose[:, 0] = torch.eye(3, dtype=F64)
    local = body(local_pose, betas)
    posed = body(pose, betas, transl)
    pelvis = body.rest_pelvis(betas)
    v_shaped = a["v_template"][None] + np.einsum("vdk,bk->bvd", a["shapedirs"][:, :, :10], betas.numpy())
    expected_pelvis = np.einsum("v,bvd->bd", a["J_regressor"][0], v_shaped)
    np.testing.assert_allclose(pelvis.numpy(), expected_pelvis, atol=1e-10)
    for out, key in ((local, "vertices"), (local, "joints")):
        points = getattr(out, key)
        expected = (points - pelvis[:, None]) @ pose[:, 0].transpose(1, 2) + pelvis[:, None] + transl[:, None]
        np.testing.assert_allclose(getattr(posed, key).numpy(), expected.numpy(), atol=1e-10)
    # The pelvis joint itself only moves by transl.
    np.testing.assert_allclose(posed.joints[:, 0].numpy(), (pelvis + transl).numpy(), atol=1e-10)


def test_smplx_betas_act_linearly(smpl_models):
    body = smpl_models[("smplh", "blend")]
    a = arrays64("smplh")
    betas = torch.from_numpy(np.random.default_rng(7).normal(0.0, 2.0, (2, 10)))
    zero = body(identity_pose(2), torch.zeros(2, 10, dtype=F64)).vertices
    shaped = body(identity_pose(2), betas).vertices
    expected = np.einsum("vdk,bk->bvd", a["shapedirs"][:, :, :10], betas.numpy())
    np.testing.assert_allclose((shaped - zero).numpy(), expected, atol=1e-10)
    assert float(expected.std()) > 1e-3  # the fixture's shape directions are not zero


@pytest.mark.parametrize("name", SMPL_NAMES)
def test_smplx_faces_parts_and_metadata(smpl_models, name):
    body = smpl_models[(name, "blend")]
    a = arrays64(name)
    assert body.name == name and body.shape_dim == 10 and body.num_vertices == a["v_template"].shape[0]
    assert body.faces.dtype == torch.int64 and body.parts.dtype == torch.int64
    np.testing.assert_array_equal(body.faces.numpy(), a["f"].astype(np.int64))
    np.testing.assert_array_equal(body.parts.numpy(), a["weights"][:, :22].argmax(axis=1))
    assert set(body.parts.tolist()) <= set(range(22))
    np.testing.assert_array_equal(body.default_shape(3).numpy(), np.zeros((3, 10)))


def test_smplx_input_validation(smpl_models):
    body = smpl_models[("smplh", "blend")]
    with pytest.raises(ValueError, match=r"pose: expected shape \(B, 22, 3, 3\).*got \(2, 21, 3, 3\)"):
        body(torch.eye(3, dtype=F64).expand(2, 21, 3, 3))
    with pytest.raises(ValueError, match=r"pose: expected shape \(B, 22, 3, 3\).*got \(2, 66\)"):
        body(torch.zeros(2, 66, dtype=F64))
    nan_pose = identity_pose(2)
    nan_pose[1, 4, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="pose: contains NaN"):
        body(nan_pose)
    with pytest.raises(ValueError, match=r"shape: expected shape \(2, 10\).*got \(2, 16\)"):
        body(identity_pose(2), torch.zeros(2, 16, dtype=F64))
    with pytest.raises(ValueError, match="shape: contains NaN or inf"):
        body(identity_pose(1), torch.full((1, 10), float("inf"), dtype=F64))
    with pytest.raises(ValueError, match=r"transl: expected shape \(2, 3\)"):
        body(identity_pose(2), None, torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="floating-point"):
        body(torch.ones(1, 22, 3, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"torch\.Tensor"):
        body(np.eye(3)[None, None].repeat(22, axis=1))


def test_smplx_model_file_lookup(tmp_path, fake_dirs):
    file = fake_dirs["blend"] / "smplh" / "SMPLH_MALE.npz"
    direct = build_body_model("smplh", model_dir=file, gender="male", dtype=F64)  # the file itself
    flat = tmp_path / "flat"
    flat.mkdir()
    (flat / "SMPLH_MALE.npz").write_bytes(file.read_bytes())  # model_dir/SMPLH_MALE.npz
    flat_body = build_body_model("smplh", model_dir=flat, gender="male", dtype=F64)
    out_a, out_b = direct(random_pose(1, 8)), flat_body(random_pose(1, 8))
    np.testing.assert_array_equal(out_a.vertices.numpy(), out_b.vertices.numpy())

    with pytest.raises(FileNotFoundError, match="does-not-exist"):
        build_body_model("smplh", model_dir=tmp_path / "does-not-exist", gender="male")
    with pytest.raises(
        FileNotFoundError, match=r"SMPLH_FEMALE\.npz not found; tried .*smplh/SMPLH_FEMALE\.npz"
    ):
        build_body_model("smplh", model_dir=fake_dirs["blend"], gender="female")
    with pytest.raises(ValueError, match="model_dir"):
        build_body_model("smplx", model_dir=None)
    with pytest.raises(ValueError, match="name: expected one of"):
        build_body_model("smpl-h")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="gender"):
        build_body_model("anny", gender="other")  # type: ignore[arg-type]


class _Trap:
    """Unpickling this object creates the sentinel file: proof that something unpickled it."""

    def __init__(self, sentinel: Path) -> None:
        self.sentinel = sentinel

    def __reduce__(self):
        return (Path.touch, (self.sentinel,))


def test_pickles_are_never_loaded(tmp_path):
    sentinel = tmp_path / "unpickled"
    pkl_dir = tmp_path / "pkl"
    (pkl_dir / "smplh").mkdir(parents=True)
    (pkl_dir / "smplh" / "SMPLH_MALE.pkl").write_bytes(pickle.dumps({"v_template": _Trap(sentinel)}))
    with pytest.raises(ValueError, match=r"\.pkl body-model files are refused.*SMPLH_MALE\.npz"):
        build_body_model("smplh", model_dir=pkl_dir, gender="male")
    with pytest.raises(ValueError, match=r"\.pkl"):
        build_body_model("smplh", model_dir=pkl_dir / "smplh" / "SMPLH_MALE.pkl", gender="male")

    # An .npz whose needed field is a pickled object array is refused as well.
    arrays = fake_model_arrays("smplx", seed=0)
    arrays["J_regressor"] = np.array([_Trap(sentinel)], dtype=object)
    obj_dir = tmp_path / "obj" / "smplx"
    obj_dir.mkdir(parents=True)
    np.savez(obj_dir / "SMPLX_NEUTRAL.npz", **arrays)
    with pytest.raises(ValueError, match="'J_regressor' is a pickled object array"):
        build_body_model("smplx", model_dir=tmp_path / "obj")
    assert not sentinel.exists()

    # Extra pickled fields that smplx does not need (the official SMPL-X .npz has some) are ignored.
    arrays = fake_model_arrays("smplx", seed=0)
    arrays["joint2num"] = np.array([_Trap(sentinel)], dtype=object)
    np.savez(obj_dir / "SMPLX_NEUTRAL.npz", **arrays)
    body = build_body_model("smplx", model_dir=tmp_path / "obj")
    assert body.num_vertices == 10475 and not sentinel.exists()


def test_smplx_bad_fields_are_named(tmp_path):
    arrays = fake_model_arrays("smplh", seed=0)
    arrays["weights"] = arrays["weights"][:, :24]
    (tmp_path / "smplh").mkdir()
    np.savez(tmp_path / "smplh" / "SMPLH_MALE.npz", **arrays)
    with pytest.raises(
        ValueError, match=r"SMPLH_MALE\.npz: field 'weights' has shape \(6890, 24\), expected \(6890, 52\)"
    ):
        build_body_model("smplh", model_dir=tmp_path, gender="male")
    del arrays["posedirs"]
    np.savez(tmp_path / "smplh" / "SMPLH_MALE.npz", **arrays)
    with pytest.raises(ValueError, match=r"missing fields \['posedirs'\]"):
        build_body_model("smplh", model_dir=tmp_path, gender="male")


def test_smplx_gradients_flow(smpl_models):
    body = smpl_models[("smplh", "blend")]
    rotvec = torch.from_numpy(np.random.default_rng(9).normal(0.0, 0.5, (2, 22, 3))).requires_grad_(True)
    betas = torch.zeros(2, 10, dtype=F64, requires_grad=True)
    out = body(roma.rotvec_to_rotmat(rotvec), betas)
    (out.vertices.square().sum() + out.joints.sum()).backward()
    for grad in (rotvec.grad, betas.grad):
        assert torch.isfinite(grad).all() and grad.abs().max() > 0


# ---- anny ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def anny() -> AnnyBody:
    return AnnyBody(dtype=F64)  # first use builds anny's cache (~60 s, shared with the whole suite)


@pytest.fixture(scope="module")
def anny_native() -> AnnyBody:
    return AnnyBody(rest_pose="native", dtype=F64)


def descendant_mask(body: AnnyBody, root_label: str) -> torch.Tensor:
    """(K,) bools: anny bones in the subtree of ``root_label``, computed from the parent list."""
    root = body.bone_labels.index(root_label)
    inside = [False] * len(body.bone_labels)
    for b in range(len(body.bone_labels)):
        a = b
        while a >= 0 and a != root:
            a = body.bone_parents[a]
        inside[b] = a == root
    return torch.tensor(inside)


def test_anny_native_rest_is_anny_mesh_in_canonical_axes(anny_native):
    # Independent truth: anny's own rest mesh, rotated by the documented axis change.
    shape = anny_native.default_shape(1)
    rest = anny_native.anny.get_rest_vertices(anny_native._blendshape_coefficients(shape))
    expected = rest[0] @ torch.tensor(ANNY_TO_CANONICAL, dtype=F64).T
    out = anny_native(identity_pose(), shape)
    np.testing.assert_allclose(out.vertices[0].numpy(), expected.numpy(), atol=1e-12)


@pytest.mark.parametrize("fixture", ["anny", "anny_native"])
def test_anny_stands_like_smpl(request, fixture):
    body = request.getfixturevalue(fixture)
    out = body(identity_pose())
    v, joints = out.vertices[0], out.joints[0]
    height = float(v[:, 1].max() - v[:, 1].min())
    assert 1.4 < height < 2.0  # metres, y up
    pelvis = joints[J["pelvis"]]
    assert float(v[:, 1].min()) < float(pelvis[1]) - 0.7  # feet well below the pelvis
    assert joints[J["head"], 1] > joints[J["neck"], 1] > joints[J["spine3"], 1] > pelvis[1]
    assert joints[J["left_hip"], 0] > 0.05 and joints[J["right_hip"], 0] < -0.05  # left side at +x
    keypoints = body25(body, out)[0]
    assert keypoints[BODY25_NAMES.index("nose"), 2] > joints[J["head"], 2] + 0.05  # faces +z
    for side in ("left", "right"):
        toe, heel = (
            keypoints[BODY25_NAMES.index(f"{side}_big_toe")],
            keypoints[BODY25_NAMES.index(f"{side}_heel")],
        )
        assert toe[2] > heel[2] + 0.1 and max(toe[1], heel[1]) < pelvis[1] - 0.7


def test_anny_tpose_and_native_arms(anny, anny_native):
    for body, horizontal in ((anny, True), (anny_native, False)):
        joints = body(identity_pose()).joints[0]
        for side, sign in (("left", 1.0), ("right", -1.0)):
            chain = [joints[J[f"{side}_{n}"]] for n in ("shoulder", "elbow", "wrist")]
            for start, end in itertools.pairwise(chain):
                direction = (end - start) / (end - start).norm()
                if horizontal:
                    np.testing.assert_allclose(direction.numpy(), [sign, 0.0, 0.0], atol=1e-9)
                else:
                    assert direction[1] < -0.4  # anny's A-pose: arms down
    # T-pose palms face down as in SMPL: the flattest axis of the hand is vertical.
    vertices = anny(identity_pose()).vertices[0]
    hand = vertices[anny.parts == J["left_wrist"]]
    normal = torch.linalg.svd(hand - hand.mean(0), full_matrices=False).Vh[2]
    assert abs(float(normal[1])) > 0.9


@pytest.mark.parametrize("fixture", ["anny", "anny_native"])
def test_anny_elbow_rotation_is_the_known_transform(request, fixture):
    body = request.getfixturevalue(fixture)
    weights = body.anny.dense_vertex_bone_weights
    forearm = (weights[:, descendant_mask(body, "lowerarm01.L")]).sum(1)
    rigid, untouched = forearm > 1 - 1e-12, forearm == 0
    assert int(rigid.sum()) > 1000 and int(untouched.sum()) > 10000

    rest = body(identity_pose())
    pose = identity_pose()
    r_elbow = rot("y", 90.0)
    pose[0, J["left_elbow"]] = r_elbow
    posed = body(pose)
    elbow = rest.joints[0, J["left_elbow"]]
    expected = (rest.vertices[0] - elbow) @ r_elbow.T + elbow
    np.testing.assert_allclose(posed.vertices[0, rigid].numpy(), expected[rigid].numpy(), atol=1e-12)
    np.testing.assert_array_equal(posed.vertices[0, untouched].numpy(), rest.vertices[0, untouched].numpy())
    right_leg = torch.isin(
        body.parts, torch.tensor([J[n] for n in ("right_hip", "right_knee", "right_ankle")])
    )
    assert bool((right_leg <= untouched).all())
    moved = [j for j in range(22) if not torch.allclose(posed.joints[0, j], rest.joints[0, j], atol=1e-12)]
    assert moved == [J["left_wrist"]]
    np.testing.assert_allclose(
        posed.joints[0, J["left_wrist"]].numpy(),
        (r_elbow @ (rest.joints[0, J["left_wrist"]] - elbow) + elbow).numpy(),
        atol=1e-12,
    )

    # Parent-relative composition (SMPL): a shoulder rotation carries the rotated forearm with it.
    r_shoulder = rot("z", 30.0)
    pose[0, J["left_shoulder"]] = r_shoulder
    both = body(pose)
    shoulder = rest.joints[0, J["left_shoulder"]]
    expected = ((rest.vertices[0] - elbow) @ r_elbow.T + elbow - shoulder) @ r_shoulder.T + shoulder
    np.testing.assert_allclose(both.vertices[0, rigid].numpy(), expected[rigid].numpy(), atol=1e-12)


def test_anny_global_orientation_and_pelvis(anny):
    shape = anny.default_shape(2)
    shape[1] = torch.tensor([0.2, 0.9, 0.3, 0.7, 0.8, 0.4], dtype=F64)
    pose = random_pose(2, seed=10)
    transl = torch.tensor([[0.1, 0.2, 3.0], [-1.0, 0.5, 2.0]], dtype=F64)
    local_pose = pose.clone()
    local_pose[:, 0] = torch.eye(3, dtype=F64)
    local = anny(local_pose, shape)
    posed = anny(pose, shape, transl)
    pelvis = anny.rest_pelvis(shape)
    np.testing.assert_allclose(
        local.joints[:, 0].numpy(), pelvis.numpy(), atol=1e-12
    )  # body pose: pelvis stays
    _, heads = anny.rest_model(shape)
    np.testing.assert_allclose(pelvis.numpy(), heads[:, 0].numpy(), atol=1e-12)  # the anny root bone's head
    expected = (local.vertices - pelvis[:, None]) @ pose[:, 0].transpose(1, 2) + (pelvis + transl)[:, None]
    np.testing.assert_allclose(posed.vertices.numpy(), expected.numpy(), atol=1e-12)


def test_anny_parts(anny):
    parts = anny.parts
    assert parts.shape == (anny.num_vertices,) and parts.dtype == torch.int64
    counts = torch.bincount(parts, minlength=22)
    assert bool((counts > 0).all()), counts.tolist()  # all 22 labels occur
    for left, right in (
        ("left_hip", "right_hip"),
        ("left_foot", "right_foot"),
        ("left_wrist", "right_wrist"),
    ):
        assert counts[J[left]] == counts[J[right]]  # the mesh is left/right symmetric
    weights = anny.anny.dense_vertex_bone_weights
    expectations = {
        "head": "head",
        "foot.L": "left_ankle",
        "toe3-2.R": "right_foot",
        "finger2-3.L": "left_wrist",
    }
    for bone, joint in expectations.items():
        owned = weights[:, anny.bone_labels.index(bone)] > 0.5  # a majority weight is the argmax
        assert int(owned.sum()) > 0
        assert set(parts[owned].tolist()) == {J[joint]}, bone
    # In the T-pose, the left hand (x > 0.65 m) is the left-wrist part.
    vertices = anny(identity_pose()).vertices[0]
    assert set(parts[vertices[:, 0] > 0.65].tolist()) == {J["left_wrist"]}


def test_anny_shape_vector(anny):
    assert anny.shape_dim == len(ANNY_PHENOTYPE_NAMES) == 6
    np.testing.assert_array_equal(anny.default_shape(2).numpy(), np.full((2, 6), 0.5))
    assert AnnyBody(gender="male").default_shape(1)[0, ANNY_PHENOTYPE_NAMES.index("gender")] == 0.0
    short, tall = anny.default_shape(1), anny.default_shape(1)
    short[0, ANNY_PHENOTYPE_NAMES.index("height")] = 0.0
    tall[0, ANNY_PHENOTYPE_NAMES.index("height")] = 1.0
    heights = [
        float(v[0, :, 1].max() - v[0, :, 1].min())
        for v in (anny(identity_pose(), s).vertices for s in (short, tall))
    ]
    assert heights[1] > heights[0] + 0.1
    with pytest.raises(ValueError, match=r"shape: expected shape \(1, 6\) for the anny model, got \(1, 10\)"):
        anny(identity_pose(), torch.zeros(1, 10, dtype=F64))


def test_anny_batch_equals_single(anny):
    pose = random_pose(3, seed=11)
    shape = torch.from_numpy(np.random.default_rng(12).uniform(0.0, 1.0, (3, 6)))
    transl = torch.from_numpy(np.random.default_rng(13).normal(0.0, 1.0, (3, 3)))
    batch = anny(pose, shape, transl)
    for b in range(3):
        single = anny(pose[b : b + 1], shape[b : b + 1], transl[b : b + 1])
        np.testing.assert_allclose(batch.vertices[b].numpy(), single.vertices[0].numpy(), atol=1e-12)
        np.testing.assert_allclose(batch.joints[b].numpy(), single.joints[0].numpy(), atol=1e-12)


def test_anny_gradients_flow(anny):
    rotvec = torch.from_numpy(np.random.default_rng(14).normal(0.0, 0.5, (1, 22, 3))).requires_grad_(True)
    shape = torch.full((1, 6), 0.4, dtype=F64, requires_grad=True)
    out = anny(roma.rotvec_to_rotmat(rotvec), shape)
    (out.vertices.square().sum() + out.joints.sum()).backward()
    for grad in (rotvec.grad, shape.grad):
        assert torch.isfinite(grad).all() and grad.abs().max() > 0


def test_anny_float32_matches_float64(anny):
    body32 = AnnyBody(dtype=torch.float32)
    pose = random_pose(2, seed=15)
    out32 = body32(pose.float())
    out64 = anny(pose)
    assert out32.vertices.dtype == torch.float32
    np.testing.assert_allclose(out32.vertices.numpy(), out64.vertices.numpy(), atol=2e-5)


# ---- BODY_25 ------------------------------------------------------------------------------------------


def test_body25_regressor_reader(tmp_path):
    path = tmp_path / "J_regressor_body25_test.txt"
    path.write_text("# 30 7\n0 1 0.25\n0 3 0.75\n4 6 1.0\n24 0 0.5\n29 2 1.0\n\n")
    regressor = load_body25_regressor(path, dtype=F64)
    expected = np.zeros((25, 7))
    expected[0, 1], expected[0, 3], expected[4, 6], expected[24, 0] = 0.25, 0.75, 1.0, 0.5
    np.testing.assert_array_equal(regressor.numpy(), expected)  # row 29 (a hand row) is dropped

    bad = {
        "67 6890\n": "line 1 must be '# rows cols'",
        "# 20 5\n": "expected >= 25 rows",
        "# 30 7\n0 7 1.0\n": "line 2: entry \\(0, 7\\)",
        "# 30 7\n0 1\n": "line 2 must be 'row col value'",
        "# 30 7\n0 1 abc\n": "line 2 must be 'row col value'",
    }
    for text, message in bad.items():
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            load_body25_regressor(path)
    with pytest.raises(FileNotFoundError):
        load_body25_regressor(tmp_path / "missing.txt")


def test_body25_with_regressor(smpl_models):
    body = smpl_models[("smplh", "blend")]
    out = body(random_pose(2, seed=16))
    regressor = torch.from_numpy(np.random.default_rng(17).uniform(0.0, 1.0, (25, 6890)))
    np.testing.assert_allclose(
        body25(body, out, regressor).numpy(), (regressor @ out.vertices).numpy(), atol=1e-12
    )
    with pytest.raises(ValueError, match=r"regressor: expected shape \(25, 6890\)"):
        body25(body, out, regressor[:, :100])


@pytest.mark.parametrize("name", ["smplh", "smplx"])
def test_body25_approximation_smplx(smpl_models, name):
    from smplx.vertex_ids import vertex_ids

    body = smpl_models[(name, "blend")]
    out = body(random_pose(2, seed=18), None, torch.ones(2, 3, dtype=F64))
    keypoints = body25(body, out)
    assert keypoints.shape == (2, 25, 3)
    k = {n: i for i, n in enumerate(BODY25_NAMES)}
    for b25, smpl in (
        ("right_wrist", "right_wrist"),
        ("left_wrist", "left_wrist"),
        ("neck", "neck"),
        ("left_knee", "left_knee"),
        ("right_ankle", "right_ankle"),
    ):
        np.testing.assert_array_equal(keypoints[:, k[b25]].numpy(), out.joints[:, J[smpl]].numpy())
    np.testing.assert_array_equal(keypoints[:, 4].numpy(), out.joints[:, 21].numpy())  # #4 = SMPL right_wrist
    mid_hip = (out.joints[:, J["left_hip"]] + out.joints[:, J["right_hip"]]) / 2
    np.testing.assert_allclose(keypoints[:, k["mid_hip"]].numpy(), mid_hip.numpy(), atol=1e-15)
    ids = vertex_ids["smplx" if name == "smplx" else "smplh"]
    for b25, key in (
        ("nose", "nose"),
        ("right_eye", "reye"),
        ("left_ear", "lear"),
        ("left_big_toe", "LBigToe"),
        ("right_heel", "RHeel"),
    ):
        np.testing.assert_array_equal(keypoints[:, k[b25]].numpy(), out.vertices[:, ids[key]].numpy())


def test_body25_approximation_anny(anny):
    out = anny(random_pose(1, seed=19, scale=0.3))
    keypoints = body25(anny, out)
    np.testing.assert_array_equal(keypoints[:, 4].numpy(), out.joints[:, J["right_wrist"]].numpy())
    np.testing.assert_array_equal(keypoints[:, 12].numpy(), out.joints[:, J["left_hip"]].numpy())
    np.testing.assert_allclose(
        keypoints[:, 0].numpy(), (anny.keypoint_weights[0] @ out.vertices[0])[None].numpy()
    )
    np.testing.assert_allclose(anny.keypoint_weights.sum(1).numpy(), np.ones(11), atol=1e-6)


def test_skeleton_constants():
    assert len(SMPL_JOINT_NAMES) == len(SMPL_PARENTS) == 22 and SMPL_PARENTS[0] == -1
    assert all(0 <= p < j for j, p in enumerate(SMPL_PARENTS) if j > 0)
    assert PARENTS["smplh"][:22] == SMPL_PARENTS  # the fixtures' real trees agree with the constants
    assert len(BODY25_NAMES) == 25 and BODY25_NAMES[4] == "right_wrist" and BODY25_NAMES[8] == "mid_hip"


def test_write_fake_smplh_layout(tmp_path):
    path = write_fake_smplh(tmp_path, seed=3)
    assert path == tmp_path / "smplh" / "SMPLH_MALE.npz" and path.stat().st_size < 5_000_000
    with np.load(path, allow_pickle=False) as archive:
        assert archive["kintree_table"].shape == (2, 52) and archive["posedirs"].shape == (6890, 3, 459)


# ---- vertex subsets (forward(..., vertex_ids=...)) -------------------------------------------------------


def _subset_ids(num_vertices: int) -> torch.Tensor:
    """Unsorted ids with repeats, the first and the last vertex among them."""
    ids = torch.from_numpy(np.random.default_rng(21).choice(num_vertices, 40, replace=False))
    return torch.cat([ids, ids[:5], torch.tensor([num_vertices - 1, 0, ids[3]])])


def _subset_vs_full(body, shape: torch.Tensor) -> None:
    """The subset path against the dense reference: values and gradients (pose and shape), float64."""
    batch_size = shape.shape[0]
    ids = _subset_ids(body.num_vertices)
    rng = np.random.default_rng(22)
    rotvec = torch.from_numpy(rng.normal(0.0, 0.6, (batch_size, 22, 3)))
    transl = torch.from_numpy(rng.normal(0.0, 1.0, (batch_size, 3)))
    wv = torch.from_numpy(rng.normal(0.0, 1.0, (batch_size, len(ids), 3)))
    wj = torch.from_numpy(rng.normal(0.0, 1.0, (batch_size, 22, 3)))
    results = []
    for subset in (False, True):
        r, s = rotvec.clone().requires_grad_(True), shape.clone().requires_grad_(True)
        if subset:
            out = body(roma.rotvec_to_rotmat(r), s, transl, vertex_ids=ids)
            vertices = out.vertices
        else:
            out = body(roma.rotvec_to_rotmat(r), s, transl)
            vertices = out.vertices[:, ids]
        # A loss that weighs every coordinate differently, so every gradient entry is checked.
        ((wv * vertices).sum() + (wj * out.joints).sum() + vertices.square().sum()).backward()
        results.append((vertices.detach(), out.joints.detach(), r.grad, s.grad))
    (v_full, j_full, gr_full, gs_full), (v_sub, j_sub, gr_sub, gs_sub) = results
    assert v_sub.shape == (batch_size, len(ids), 3)
    np.testing.assert_allclose(v_sub.numpy(), v_full.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(j_sub.numpy(), j_full.numpy(), rtol=0, atol=1e-10)
    assert gr_full.abs().max() > 1e-3 and gs_full.abs().max() > 1e-3  # the check below is not vacuous
    np.testing.assert_allclose(gr_sub.numpy(), gr_full.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(gs_sub.numpy(), gs_full.numpy(), rtol=0, atol=1e-10)


def test_anny_vertex_subset_equals_full(anny, anny_native, monkeypatch):
    shape = torch.from_numpy(np.random.default_rng(23).uniform(0.1, 0.9, (3, 6)))
    for body in (anny, anny_native):
        _subset_vs_full(body, shape)
        ids = _subset_ids(anny.num_vertices)
        ref = body(random_pose(2, seed=24), shape[:2]).joints
        # The subset path never blends the full mesh.
        with monkeypatch.context() as patch:
            patch.setattr(body.anny, "get_rest_vertices", lambda *a: pytest.fail("full mesh blended"))
            out = body(random_pose(2, seed=24), shape[:2], vertex_ids=ids)
        assert torch.equal(out.joints, ref)  # same operations as the full path: bit-identical joints


@pytest.mark.parametrize("name", SMPL_NAMES)
def test_smplx_vertex_subset_equals_full(smpl_models, name, monkeypatch):
    body = smpl_models[(name, "blend")]
    _subset_vs_full(body, torch.from_numpy(np.random.default_rng(25).normal(0.0, 1.0, (3, 10))))
    # The subset path never runs smplx's full-mesh layer; the rest pelvis agrees with the shaped mesh's.
    betas = torch.from_numpy(np.random.default_rng(26).normal(0.0, 1.0, (2, 10)))
    with monkeypatch.context() as patch:
        patch.setattr(body.layer, "forward", lambda *a, **k: pytest.fail("full mesh posed"))
        body(random_pose(2, seed=27), betas, vertex_ids=torch.tensor([4, 2]))
    a = arrays64(name)
    v_shaped = a["v_template"][None] + np.einsum("vdk,bk->bvd", a["shapedirs"][:, :, :10], betas.numpy())
    np.testing.assert_allclose(
        body.rest_pelvis(betas).numpy(), np.einsum("v,bvd->bd", a["J_regressor"][0], v_shaped), atol=1e-10
    )


def test_vertex_ids_validation(smpl_models):
    body = smpl_models[("smpl", "blend")]
    pose = identity_pose(1)
    for bad, match in (
        (torch.tensor([0.0, 1.0]), "integer"),
        (torch.tensor([[0, 1]]), "1-D"),
        (torch.tensor([True, False]), "1-D integer"),
        (torch.tensor([0, 6890]), r"0\.\.6889"),
        (torch.tensor([-1, 3]), r"0\.\.6889"),
        ([0, 1], "integer torch.Tensor"),
    ):
        with pytest.raises(ValueError, match=f"vertex_ids: .*{match}"):
            body(pose, vertex_ids=bad)
    assert body(pose, vertex_ids=torch.tensor([7], dtype=torch.int32)).vertices.shape == (1, 1, 3)


def _shared_vs_repeated(body, shapes: torch.Tensor) -> None:
    """shape_index against the repeated shapes, with and without a vertex subset, values and gradients."""
    index = torch.tensor([1, 0, 1, 2, 1])
    rng = np.random.default_rng(28)
    rotvec = torch.from_numpy(rng.normal(0.0, 0.6, (len(index), 22, 3)))
    for ids in (None, _subset_ids(body.num_vertices)):
        results = []
        for shared in (False, True):
            r, s = rotvec.clone().requires_grad_(True), shapes.clone().requires_grad_(True)
            kwargs = {"shape_index": index} if shared else {}
            out = body(roma.rotvec_to_rotmat(r), s if shared else s[index], vertex_ids=ids, **kwargs)
            (out.vertices.square().sum() + out.joints.square().sum()).backward()
            results.append((out.vertices.detach(), out.joints.detach(), r.grad, s.grad))
        for a, b in zip(*results):
            # float64; the shared row's gradient sums its bodies in another order (anny's reach 4.5e4 here,
            # where one rounding is 7e-12), so relative as well as absolute
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-12, atol=1e-10)
        assert results[0][3][1].abs().max() > 1e-3  # shape row 1 (three bodies) gets its gradient


def test_anny_shared_shapes(anny):
    _shared_vs_repeated(anny, torch.from_numpy(np.random.default_rng(29).uniform(0.1, 0.9, (3, 6))))


@pytest.mark.parametrize("name", SMPL_NAMES)
def test_smplx_shared_shapes(smpl_models, name):
    body = smpl_models[(name, "blend")]
    _shared_vs_repeated(body, torch.from_numpy(np.random.default_rng(30).normal(0.0, 1.0, (3, 10))))


def test_shape_index_validation(smpl_models):
    body = smpl_models[("smpl", "blend")]
    pose, shapes = identity_pose(3), torch.zeros(2, 10, dtype=F64)
    for bad, match in (
        (torch.tensor([0, 1]), r"one row index per body, shape \(3,\)"),
        (torch.tensor([0, 1, 2]), r"0\.\.1"),
        (torch.tensor([0.0, 1.0, 0.0]), "integer"),
    ):
        with pytest.raises(ValueError, match=f"shape_index: .*{match}"):
            body(pose, shapes, shape_index=bad)
    with pytest.raises(ValueError, match="shape_index: needs the distinct shapes"):
        body(pose, shape_index=torch.zeros(3, dtype=torch.int64))


def test_evaluate_body_anchor_subset(smpl_models):
    """hoi.body.evaluate.evaluate_body: the anchors-only evaluation equals the full-mesh one."""
    from hoi.body.evaluate import evaluate_body

    body = smpl_models[("smplh", "blend")]
    pose = random_pose(4, seed=31)
    shape = torch.from_numpy(np.random.default_rng(32).normal(0.0, 1.0, (2, 10)))
    index = torch.tensor([0, 1, 0, 1])
    anchors = _subset_ids(body.num_vertices)
    full = evaluate_body(body, pose, shape[index], anchors)
    sub = evaluate_body(body, pose, shape, anchors, mesh=False, shape_index=index)
    assert sub.vertices is None and full.vertices.shape == (4, body.num_vertices, 3)
    np.testing.assert_allclose(sub.anchors.numpy(), full.anchors.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(sub.joints.numpy(), full.joints.numpy(), rtol=0, atol=1e-10)


# ---- fixed shapes (rest_state) ---------------------------------------------------------------------------


def _rest_state_vs_shape(body, shapes: torch.Tensor) -> None:
    """forward(pose, rest_state(shapes)) against forward(pose, shapes[index]): values and pose gradients,
    with and without a vertex subset and shape_index, the state reused across calls."""
    index = torch.tensor([2, 0, 2, 1])
    rotvec = torch.from_numpy(np.random.default_rng(33).normal(0.0, 0.6, (len(index), 22, 3)))
    state = body.rest_state(shapes)
    for ids in (None, _subset_ids(body.num_vertices)):
        for shared in (False, True):
            results = []
            for use_state in (False, True):
                r = rotvec.clone().requires_grad_(True)
                if shared:
                    kwargs = {"shape_index": index}
                    shape = state if use_state else shapes
                else:
                    kwargs = {}
                    shape = body.rest_state(shapes[index]) if use_state else shapes[index]
                out = body(roma.rotvec_to_rotmat(r), shape, vertex_ids=ids, **kwargs)
                (out.vertices.square().sum() + out.joints.square().sum()).backward()
                results.append((out.vertices.detach(), out.joints.detach(), r.grad))
            assert results[0][2].abs().max() > 1e-3
            for a, b in zip(*results):
                np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=0, atol=1e-10)


def test_anny_rest_state(anny, monkeypatch):
    shapes = torch.from_numpy(np.random.default_rng(34).uniform(0.1, 0.9, (3, 6)))
    _rest_state_vs_shape(anny, shapes)
    state = anny.rest_state(shapes)
    # Posing from the state never recomputes the shape part.
    with monkeypatch.context() as patch:
        patch.setattr(anny, "_blendshape_coefficients", lambda *a: pytest.fail("shape part recomputed"))
        anny(random_pose(3, seed=35), state, vertex_ids=torch.tensor([3, 9]))


@pytest.mark.parametrize("name", SMPL_NAMES)
def test_smplx_rest_state(smpl_models, name):
    body = smpl_models[(name, "blend")]
    _rest_state_vs_shape(body, torch.from_numpy(np.random.default_rng(36).normal(0.0, 1.0, (3, 10))))


def test_rest_state_validation(anny, smpl_models):
    shapes = torch.full((2, 6), 0.5, dtype=F64)
    with pytest.raises(ValueError, match="requires grad"):
        anny.rest_state(shapes.clone().requires_grad_(True))
    with pytest.raises(ValueError, match=r"shape: expected shape \(B, 6\)"):
        anny.rest_state(torch.zeros(2, 10, dtype=F64))
    state = anny.rest_state(shapes)
    with pytest.raises(ValueError, match="rest state of 2 shapes for 3 bodies; pass shape_index"):
        anny(identity_pose(3), state)
    with pytest.raises(ValueError, match="rest state of the anny model, this is the smpl model"):
        smpl_models[("smpl", "blend")](identity_pose(2), state)
    with pytest.raises(ValueError, match="shape_index: indices must lie in 0..1"):
        anny(identity_pose(3), state, shape_index=torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="make it again after moving the model"):
        anny(identity_pose(2), anny.rest_state(None).__class__("anny", shapes.float(), {}))


def test_evaluate_body_rest_state(anny):
    """hoi.body.evaluate.evaluate_body with a rest state equals it with the shapes."""
    from hoi.body.evaluate import evaluate_body

    pose = random_pose(3, seed=37)
    shape = torch.from_numpy(np.random.default_rng(38).uniform(0.1, 0.9, (3, 6)))
    anchors = _subset_ids(anny.num_vertices)
    for mesh in (True, False):
        a = evaluate_body(anny, pose, shape, anchors, mesh=mesh)
        b = evaluate_body(anny, pose, anny.rest_state(shape), anchors, mesh=mesh)
        np.testing.assert_allclose(b.anchors.numpy(), a.anchors.numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.joints.numpy(), a.joints.numpy(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("fixture", ["anny", "anny_native"])
def test_anny_reduced_chain_equals_anny_kinematics(request, fixture, monkeypatch):
    """The fixed-shape (rest state) pose path, a chain over the driven bones only with the bone weights summed
    per node and our skinning layout, against anny's own forward kinematics and skinning over all 104 bones
    (the shape path): same vertices and joints, and the same gradient to the pose."""
    body = request.getfixturevalue(fixture)
    assert len(body.node_bones) < len(body.bone_labels) / 3
    torch.testing.assert_close(body.node_weights.sum(1), torch.ones(body.num_vertices, dtype=F64))
    shape = torch.from_numpy(np.random.default_rng(41).uniform(0.1, 0.9, (3, 6)))
    pose = random_pose(3, seed=42, scale=0.8).requires_grad_(True)
    weights = torch.randn(3, body.num_vertices, 3, generator=torch.Generator().manual_seed(43), dtype=F64)
    state = body.rest_state(shape)
    results = []
    for out in (body(pose, state), body(pose, shape)):  # reduced chain, anny's chain
        (grad,) = torch.autograd.grad((weights * out.vertices).sum() + out.joints.square().sum(), pose)
        results.append((out.vertices.detach(), out.joints.detach(), grad))
    (v1, j1, g1), (v2, j2, g2) = results
    rest = body(identity_pose(3), shape).vertices
    assert float((v2 - rest).norm(dim=-1).max()) > 0.3  # the pose bites
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-12)
    torch.testing.assert_close(j1, j2, rtol=0, atol=1e-12)
    torch.testing.assert_close(g1, g2, rtol=1e-10, atol=1e-9)
    # The two paths are what they say: the state never runs anny's chain, the shape always does.
    import anny.utils.kinematics as kinematics

    calls = []
    original = kinematics.forward_kinematic
    monkeypatch.setattr(kinematics, "forward_kinematic", lambda *a, **k: calls.append(1) or original(*a, **k))
    body(pose, state)
    assert not calls
    body(pose, shape)
    assert calls


@pytest.mark.parametrize("which", ["anny", "smplh"])
def test_pelvis_frame_is_the_body_unrotated_about_the_pelvis(request, smpl_models, which):
    """BodyModel.pelvis_frame = R0ᵀ (forward(pose, shape, transl) − J0 − transl) for any global orientation
    and translation, vertex subsets and rest states included; the pelvis joint at the origin."""
    body = request.getfixturevalue("anny") if which == "anny" else smpl_models[("smplh", "blend")]
    rng = np.random.default_rng(44)
    shape = torch.from_numpy(rng.uniform(0.1, 0.9, (2, body.shape_dim)))
    pose = random_pose(2, seed=45)
    transl = torch.from_numpy(rng.normal(size=(2, 3)))
    world = body(pose, shape, transl)
    J0 = body.rest_pelvis(shape)
    expected = (world.vertices - (J0 + transl)[:, None]) @ pose[:, 0]  # row form of R0ᵀ x
    local = body.pelvis_frame(pose, shape)
    torch.testing.assert_close(local.vertices, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(
        local.joints, (world.joints - (J0 + transl)[:, None]) @ pose[:, 0], rtol=0, atol=1e-12
    )
    assert float(local.joints[:, 0].abs().max()) < 1e-12
    ids = torch.tensor([5, 0, 77, 5])
    sub = body.pelvis_frame(pose, body.rest_state(shape), vertex_ids=ids)
    torch.testing.assert_close(sub.vertices, expected[:, ids], rtol=0, atol=1e-12)


def test_anny_builds_its_cache_on_one_thread_and_restores_the_count(monkeypatch):
    """anny's cache (its compact blendshapes) came out with other bytes when built beside other work on two
    threads; the body builds it on one, whatever the caller's thread count, and gives that count back."""
    import anny

    seen = []

    class Built(Exception):
        pass

    def fake_anny(**kwargs):
        seen.append((torch.get_num_threads(), kwargs["phenotype_blendshapes"]))
        raise Built

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        monkeypatch.setattr(anny, "Anny", fake_anny)
        with pytest.raises(Built):
            AnnyBody._load_anny()
        assert seen == [(1, "compact")]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
