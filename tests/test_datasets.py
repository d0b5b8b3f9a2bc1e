"""Dataset readers on the reference-demo files and on fabricated BEHAVE / InterCap roots (docs/datasets.md §5).

Truths used: numbers measured on the reference demo (a real BEHAVE photo with its OpenPose, EPro-PnP and mask
files), the constants the fixture writer put on disk (tests/dataset_fixtures.py), meshes the fixture posed independently
(``chair_fit.ply``, ``_second_obj.ply``), and brute-force point transforms for the camera conventions.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil

import numpy as np
import pytest
import trimesh
from conftest import REFERENCE_DEMO, REFERENCE_EPROPNP, needs_reference_demo
from dataset_fixtures import (
    BEHAVE_ABSENT_SEQUENCE,
    BEHAVE_BALL_SEQUENCE,
    BEHAVE_FRAMES,
    BEHAVE_OBJECT_FITS,
    BEHAVE_OBJECTS,
    BEHAVE_SEQUENCE,
    BEHAVE_SMPLH_BETAS,
    BEHAVE_SMPLH_TRANS,
    BEHAVE_TEMPLATE_FILE,
    INTERCAP_CALIBRATION,
    INTERCAP_FRAMES,
    INTERCAP_GLOBAL_ORIENT,
    INTERCAP_OB_POSE,
    INTERCAP_OB_TRANS,
    INTERCAP_PERSON_BOX,
    INTERCAP_SEQUENCE,
    INTERCAP_TRANSL,
    behave_extrinsics,
    behave_intrinsics,
    behave_object_box,
    behave_person_box,
    behave_smplh_pose,
    intercap_res2_transl,
    write_behave_fixture,
    write_intercap_fixture,
)
from PIL import Image
from scipy.spatial.transform import Rotation

from hoi.datasets import (
    BehaveDataset,
    InterCapDataset,
    behave_image_id,
    find_mask,
    intercap_calibration_set,
    intercap_image_id,
    mask_bbox,
    parse_behave_image_id,
    parse_intercap_image_id,
    read_30fps_params,
    read_epropnp,
    read_mask,
    read_object_coor_map,
    read_openpose,
)
from hoi.datasets.behave import BEHAVE_OBJECTS as READER_OBJECTS
from hoi.datasets.behave import behave_aug_image_id, parse_behave_sequence
from hoi.datasets.camera import (
    axis_angle_to_matrix_np,
    behave_world_to_camera,
    intercap_world_to_camera,
    object_world_to_camera,
    smpl_world_to_camera,
    transform_points,
)
from hoi.datasets.masks import image_size, read_image
from hoi.io import UnsafePickleError, safe_load_pickle

MULTI = REFERENCE_DEMO / "multi_objects"
OCCLUSION = REFERENCE_DEMO / "occlusion"
DEMO_ID = "3_4_keyboard_typing_026_3"


def rod(v) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(v, dtype=np.float64)).as_matrix()


def centred_vertices(path) -> np.ndarray:
    v = np.asarray(trimesh.load(path, process=False, force="mesh").vertices, dtype=np.float64)
    return v - v.mean(axis=0)


# --- fixtures -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def behave(tmp_path_factory) -> BehaveDataset:
    return BehaveDataset(
        write_behave_fixture(tmp_path_factory.mktemp("behave") / "B", variants={"30fps", "stackflow"})
    )


BEHAVE_ROBUSTNESS = {
    "png_masks",
    "raw_object_folder",
    "missing_fit",
    "sports_ball",
    "absent_sequence",
    "no_kinects",
    "stray_file",
    "30fps_mismatch",
}


@pytest.fixture(scope="module")
def behave_variants(tmp_path_factory) -> BehaveDataset:
    return BehaveDataset(
        write_behave_fixture(tmp_path_factory.mktemp("behave_v") / "B", variants=BEHAVE_ROBUSTNESS)
    )


@pytest.fixture
def behave_copy(behave, tmp_path) -> BehaveDataset:
    """A private copy of the BEHAVE root for tests that corrupt files."""
    return BehaveDataset(
        shutil.copytree(behave.root, tmp_path / "B", ignore=shutil.ignore_patterns("*.jpg", "*.png"))
    )


@pytest.fixture(scope="module")
def intercap(tmp_path_factory) -> InterCapDataset:
    return InterCapDataset(
        write_intercap_fixture(tmp_path_factory.mktemp("intercap") / "I", variants={"stackflow"})
    )


# --- OpenPose -----------------------------------------------------------------------------------------------


@needs_reference_demo
def test_openpose_reference_demo():
    kp = read_openpose(MULTI / f"{DEMO_ID}.color_keypoints.json")
    assert kp.shape == (25, 3)
    assert (kp[:, 2] > 0).all()
    assert kp[:, 2].min() == pytest.approx(0.229, abs=1e-3) and kp[:, 2].max() == pytest.approx(
        0.943, abs=1e-3
    )
    np.testing.assert_allclose(kp[0], [988.276, 850.145, 0.934972])  # nose, first triple of the file
    # Keypoints lie on the person: inside the person-mask box (825, 755, 1220, 1454) up to a margin.
    assert (
        (kp[:, 0] > 800).all()
        and (kp[:, 0] < 1250).all()
        and (kp[:, 1] > 750).all()
        and (kp[:, 1] < 1460).all()
    )


def test_openpose_missing_and_empty_are_zeros(behave, tmp_path):
    assert not read_openpose(tmp_path / "absent.json").any()
    empty = behave.openpose_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 3)
    assert json.loads(empty.read_text())["people"] == []
    zeros = read_openpose(empty)
    assert zeros.shape == (25, 3) and not zeros.any()
    kp = read_openpose(behave.openpose_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 1))
    np.testing.assert_allclose(kp[3], [931.0, 590.0, 0.325])


@pytest.mark.parametrize(
    ("content", "field"),
    [
        ('{"version": 1.3, "people": [{"pose_keypoints_2d": [1, 2, 3]}]}', "people[0].pose_keypoints_2d"),
        ('{"version": 1.3, "people": [{"face_keypoints_2d": []}]}', "people[0].pose_keypoints_2d"),
        ('{"version": 1.3, "people": {"a": 1}}', "people"),
        ('{"version": 1.3, "people": [{"pose_keypoints_2d": ["x"]}]}', "people[0].pose_keypoints_2d"),
        ('{"version": 1.3, "people": [', "JSON"),
    ],
)
def test_openpose_malformed_names_file_and_field(tmp_path, content, field):
    path = tmp_path / "k1.color_keypoints.json"
    path.write_text(content)
    with pytest.raises(ValueError) as err:
        read_openpose(path)
    assert str(path) in str(err.value) and field in str(err.value)


# --- EPro-PnP -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("obj", "start", "step", "w2d_sum"), [(k, *v) for k, v in REFERENCE_EPROPNP.items()])
@needs_reference_demo
def test_epropnp_reference_demo(obj, start, step, w2d_sum):
    e = read_epropnp(MULTI / f"{DEMO_ID}.object_coor.{obj}.pkl")
    assert e.x3d.shape == (4096, 3) and e.x2d.shape == (4096, 2) and e.w2d.shape == (4096, 2)
    assert e.x3d.dtype == np.float32 and e.pose_opt is None
    np.testing.assert_array_equal(e.x2d[0], start)
    np.testing.assert_array_equal(e.x2d[1] - e.x2d[0], (step, 0))  # x inner
    np.testing.assert_array_equal(e.x2d[64] - e.x2d[0], (0, step))  # y outer
    assert float(e.w2d.sum()) == pytest.approx(w2d_sum, abs=0.01)
    assert (e.w2d >= 0).all()


def test_epropnp_with_pose_opt_and_coor_maps(behave):
    with_pose = read_epropnp(behave.epropnp_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 1))
    assert with_pose.pose_opt.shape == (7,)
    np.testing.assert_allclose(with_pose.pose_opt[3:], [1, 0, 0, 0])
    x1, y1, x2, y2 = behave_object_box(1)
    side = 1.5 * max(x2 - x1 + 1, y2 - y1 + 1)
    np.testing.assert_allclose(with_pose.x2d[1] - with_pose.x2d[0], (side / 64, 0), rtol=1e-6)
    assert read_epropnp(behave.epropnp_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 0)).pose_opt is None
    cmap = read_object_coor_map(behave.coor_map_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 1))
    assert (cmap.u, cmap.l) == (y1 // 2, x1 // 2) and cmap.coor.shape == (cmap.h, cmap.w, 3)
    assert (
        read_object_coor_map(behave.coor_map_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 3)) is None
    )  # empty dict
    assert read_mask(behave.full_mask_half_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 1)).shape == (768, 1024)


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d.pop("w2d"), "w2d"),
        (lambda d: d.__setitem__("x3d", np.zeros((4096, 2), np.float32)), "x3d"),
        (lambda d: d.__setitem__("x2d", np.zeros((100, 2), np.float32)), "x2d"),
        (lambda d: d.__setitem__("w2d", np.full((4096, 2), np.nan, np.float32)), "w2d"),
        (lambda d: d.__setitem__("x3d", np.array(["a"] * 4096)), "x3d"),
        (lambda d: d.__setitem__("pose_opt", np.zeros(6, np.float32)), "pose_opt"),
    ],
)
@needs_reference_demo
def test_epropnp_validation_names_file_and_key(tmp_path, mutate, field):
    data = safe_load_pickle(MULTI / f"{DEMO_ID}.object_coor.keyboard.pkl")
    mutate(data)
    path = tmp_path / "k1.obj_coor.pkl"
    path.write_bytes(pickle.dumps(data))
    with pytest.raises(ValueError) as err:
        read_epropnp(path)
    assert str(path) in str(err.value) and f"'{field}'" in str(err.value)


# --- masks --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("path", "box"),
    [
        (OCCLUSION / "3_3_basketball_none_026_0.person_mask.jpg", (929, 511, 1216, 1309)),
        (MULTI / f"{DEMO_ID}.person_mask.jpg", (825, 755, 1220, 1454)),
        (MULTI / f"{DEMO_ID}.object_mask.keyboard.jpg", (905, 1005, 1183, 1074)),
        (MULTI / f"{DEMO_ID}.object_mask.stool.jpg", (854, 1152, 1058, 1396)),
        (MULTI / f"{DEMO_ID}.object_mask.tablesmall.jpg", (898, 1012, 1218, 1508)),
    ],
)
@needs_reference_demo
def test_mask_bbox_reference_demo(path, box):
    mask = read_mask(path)
    assert mask.dtype == bool and mask.shape == (1536, 2048)  # the 3-channel object masks come back grey
    assert mask_bbox(mask) == box


@needs_reference_demo
def test_read_image_is_rgb_and_size_from_header(behave):
    path = behave.image_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 1)
    image = read_image(path)
    assert image.shape == (1536, 2048, 3) and image.dtype == np.uint8
    np.testing.assert_allclose(image[5, 5], (150, 120, 90), atol=3)  # written by cv2 as BGR (90, 120, 150)
    assert image_size(path) == (2048, 1536)
    assert image_size(OCCLUSION / "3_3_basketball_none_026_0.color.jpg") == (2048, 1536)


def test_mask_lookup_png_then_jpg(tmp_path):
    import cv2

    base = tmp_path / "k1.person_mask"  # ".person_mask" is not an image suffix
    cv2.imwrite(str(tmp_path / "k1.person_mask.jpg"), np.full((6, 8), 255, np.uint8))
    assert read_mask(base).all() and find_mask(base).suffix == ".jpg"
    png = np.zeros((6, 8), np.uint8)
    png[2:4, 3:6] = 200
    cv2.imwrite(str(tmp_path / "k1.person_mask.png"), png)
    for given in (base, tmp_path / "k1.person_mask.jpg", tmp_path / "k1.person_mask.png"):
        assert mask_bbox(read_mask(given)) == (3, 2, 5, 3)  # the PNG wins, whatever the caller wrote
    with pytest.raises(FileNotFoundError, match=r"absent\.png"):
        read_mask(tmp_path / "absent")
    with pytest.raises(ValueError, match="empty"):
        mask_bbox(np.zeros((4, 4), bool))
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match=r"bad\.png"):
        read_mask(tmp_path / "bad.png")
    cv2.imwrite(str(tmp_path / "other.jpeg"), np.full((3, 3), 255, np.uint8))
    assert read_mask(tmp_path / "other.jpeg").all()  # neither .png nor .jpg: the path as given


# --- camera conventions (brute force on points) -------------------------------------------------------------


def _random_rigid(rng):
    return Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3)


def test_smpl_world_to_camera_exact_and_behave_omission():
    rng = np.random.default_rng(0)
    v0 = rng.normal(scale=0.5, size=(50, 3))  # rest-pose vertices, model frame
    j0 = np.array([0.003, -0.22, 0.028])  # a rest pelvis (it depends on betas only)
    R_g, t = _random_rigid(rng)
    R_wc, t_wc = _random_rigid(rng)

    def body(R, tr):  # SMPL's rigid part: rotate about J0, then translate
        return (v0 - j0) @ R.T + j0 + tr

    world = body(R_g, t)
    in_camera = transform_points(world, R_wc, t_wc)
    R_c, t_c = smpl_world_to_camera(R_g, t, j0, R_wc, t_wc)
    np.testing.assert_allclose(R_c, R_wc @ R_g, atol=1e-12)
    np.testing.assert_allclose(body(R_c, t_c), in_camera, atol=1e-12)

    R_o, t_o = smpl_world_to_camera(R_g, t, j0, R_wc, t_wc, exact=False)
    np.testing.assert_allclose(R_o, R_c)
    error = in_camera - body(R_o, t_o)  # the omission shifts every vertex by the same (R_wc − I) J0
    np.testing.assert_allclose(error, np.broadcast_to((R_wc - np.eye(3)) @ j0, error.shape), atol=1e-12)
    assert np.linalg.norm(error[0]) > 0.05


def test_smpl_world_to_camera_batched():
    rng = np.random.default_rng(1)
    R_g = Rotation.random(4, random_state=rng).as_matrix()
    t, j0 = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    R_wc, t_wc = _random_rigid(rng)
    R_c, t_c = smpl_world_to_camera(R_g, t, j0, R_wc, t_wc)
    for i in range(4):
        Ri, ti = smpl_world_to_camera(R_g[i], t[i], j0[i], R_wc, t_wc)
        np.testing.assert_allclose(R_c[i], Ri)
        np.testing.assert_allclose(t_c[i], ti)
    with pytest.raises(ValueError, match="j0"):
        smpl_world_to_camera(R_g, t, np.zeros(2), R_wc, t_wc)


def test_object_world_to_camera_matches_points():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(20, 3))
    R, t = _random_rigid(rng)
    R_wc, t_wc = _random_rigid(rng)
    Rc, tc = object_world_to_camera(R, t, R_wc, t_wc)
    np.testing.assert_allclose(
        transform_points(v, Rc, tc), transform_points(transform_points(v, R, t), R_wc, t_wc)
    )


def test_dataset_camera_directions():
    # BEHAVE: config.json is camera → world, so the camera centre t_k maps to the camera origin and the
    # camera's optical axis R_k[:, 2] maps to +z.
    R_k, t_k = behave_extrinsics(3, 0)
    R_wc, t_wc = behave_world_to_camera(R_k, t_k)
    np.testing.assert_allclose(transform_points(t_k[None], R_wc, t_wc), 0, atol=1e-12)
    np.testing.assert_allclose(R_wc @ R_k[:, 2], [0, 0, 1], atol=1e-12)
    # InterCap: Color_c.json is world → camera, so the camera centre is −Rod(R)ᵀ T.
    _, _, rvec, T = INTERCAP_CALIBRATION["third"][2]
    R_wc, t_wc = intercap_world_to_camera(rvec, T)
    np.testing.assert_allclose(R_wc, rod(rvec))
    centre = -rod(rvec).T @ np.asarray(T)
    np.testing.assert_allclose(transform_points(centre[None], R_wc, t_wc), 0, atol=1e-12)
    np.testing.assert_allclose(
        axis_angle_to_matrix_np(np.zeros((2, 4, 3))), np.broadcast_to(np.eye(3), (2, 4, 3, 3))
    )


# --- BEHAVE: names, ids -------------------------------------------------------------------------------------


def test_behave_image_ids():
    assert behave_image_id(BEHAVE_SEQUENCE, "t0003.000", 1) == "3_3_chairwood_sit_003_1"
    assert behave_image_id(BEHAVE_SEQUENCE, "t0003.033", 1, millis=True) == "3_3_chairwood_sit_003.033_1"
    assert behave_image_id("Date04_Sub05_boxlarge", "t0012.000", 2) == "4_5_boxlarge_none_012_2"
    assert behave_aug_image_id(BEHAVE_SEQUENCE, "t0003.000", 1, 5) == "3_3_chairwood_sit_003_01_05"
    with pytest.raises(ValueError, match="millis"):
        behave_image_id(BEHAVE_SEQUENCE, "t0003.033", 1)
    # The reference-demo file names are StackFLOW image ids.
    assert parse_behave_image_id("3_3_basketball_none_026_0") == ("Date03_Sub03_basketball", "t0026.000", 0)
    assert parse_behave_image_id("3_4_keyboard_typing_026_3") == (
        "Date03_Sub04_keyboard_typing",
        "t0026.000",
        3,
    )
    assert parse_behave_image_id("3_3_chairwood_sit_003.033_1") == (BEHAVE_SEQUENCE, "t0003.033", 1)
    for seq in ("Date03_Sub05_chairwood_part2", "Date01_Sub01_chairblack_liftreal", "Date03_Sub05_yogamat"):
        assert parse_behave_image_id(behave_image_id(seq, "t0042.000", 2)) == (seq, "t0042.000", 2)
    assert parse_behave_sequence("Date03_Sub05_yogamat") == (3, 5, "yogamat", None)
    with pytest.raises(ValueError):
        parse_behave_sequence("sequences")
    with pytest.raises(ValueError):
        parse_behave_image_id("chairwood_003_1")


def test_intercap_ids_and_calibration_table():
    assert intercap_image_id(INTERCAP_SEQUENCE, 1, "00000") == "01_01_0_1_00000"
    assert parse_intercap_image_id("10_07_2_6_01234") == ("10_07_2", 6, "01234")
    with pytest.raises(ValueError):
        intercap_image_id(INTERCAP_SEQUENCE, 1, "0")
    table = {
        (1, 1): "first",
        (3, 7): "first",
        (4, 4): "first",
        (4, 6): "first",  # 4/05–07: unmatched → first
        (8, 1): "second",
        (10, 10): "second",
        (1, 8): "second",
        (7, 10): "second",
        (4, 9): "second",
        (3, 8): "third",
        (3, 10): "third",
        (5, 1): "third",
        (7, 7): "third",
    }
    for (sub, obj), expected in table.items():
        assert intercap_calibration_set(sub, obj) == expected, (sub, obj)


# --- BEHAVE: layout, calibration, fits ----------------------------------------------------------------------


def test_behave_listing(behave, behave_variants):
    assert behave.split() == {"train": [], "test": [BEHAVE_SEQUENCE]}
    assert behave.sequences() == [BEHAVE_SEQUENCE]
    assert behave.frames(BEHAVE_SEQUENCE) == list(BEHAVE_FRAMES)
    seq_dir = behave_variants.sequence_dir(BEHAVE_SEQUENCE)
    assert {p.name for p in seq_dir.iterdir() if p.is_file()} == {"info.json", "notes.txt"}
    assert behave_variants.frames(BEHAVE_SEQUENCE) == list(BEHAVE_FRAMES)
    assert behave_variants.sequences() == sorted([BEHAVE_SEQUENCE, BEHAVE_BALL_SEQUENCE])


def test_behave_sequence_info(behave, behave_variants):
    info = behave.sequence_info(BEHAVE_SEQUENCE)
    assert (info.date, info.subject, info.object_name, info.action) == (3, 3, "chairwood", "sit")
    assert info.gender == "male" and info.kinects == (0, 1, 2, 3)
    assert info.config_dir.resolve() == (behave.root / "calibs" / "Date03" / "config").resolve()
    assert info.intrinsic_dir.resolve() == (behave.root / "calibs" / "intrinsics").resolve()
    assert info.empty_dir.is_dir()
    assert behave_variants.sequence_info(BEHAVE_SEQUENCE).kinects == (0, 1, 2)  # no "kinects": the official 3


def test_behave_calibration(behave):
    for k in range(4):
        intr = behave.intrinsics(k)
        assert (intr.fx, intr.fy, intr.cx, intr.cy) == pytest.approx(behave_intrinsics(k))
        assert (intr.width, intr.height) == (2048, 1536)
    assert behave.intrinsics(1).K[0, 0] == 979.7844 and behave.intrinsics(1).K[1, 2] == 779.486
    for date in (1, 3, 7):
        for k in range(4):
            R, t = behave.extrinsics(date, k)
            R_ref, t_ref = behave_extrinsics(date, k)
            np.testing.assert_allclose(R, R_ref, atol=1e-12)
            np.testing.assert_allclose(t, t_ref, atol=1e-12)
    np.testing.assert_array_equal(behave.extrinsics("Date03", 1)[0], np.eye(3))  # k1 = world


def test_behave_object_templates(behave):
    assert READER_OBJECTS == BEHAVE_OBJECTS
    for name in BEHAVE_OBJECTS:
        assert behave.object_template_path(name).name == BEHAVE_TEMPLATE_FILE[name]
    assert behave.object_template_path("chairwood").name == "chairwood_f2500.ply"
    assert behave.object_template_path("monitor").name == "monitor_closed_f1000.ply"
    with pytest.raises(FileNotFoundError, match="tried"):
        behave.object_template_path("piano")


def test_behave_fits(behave):
    for frame in BEHAVE_FRAMES:
        fit = behave.read_smplh_fit(BEHAVE_SEQUENCE, frame)
        assert set(fit) == {"pose", "betas", "trans"}  # the extra "note" key is ignored
        np.testing.assert_allclose(fit["pose"], behave_smplh_pose(frame), rtol=1e-6)
        np.testing.assert_allclose(fit["betas"], BEHAVE_SMPLH_BETAS, rtol=1e-6)
        np.testing.assert_allclose(fit["trans"], BEHAVE_SMPLH_TRANS[frame], rtol=1e-6)
        obj = behave.read_object_fit(BEHAVE_SEQUENCE, frame)
        np.testing.assert_array_equal(obj["angle"], BEHAVE_OBJECT_FITS[frame][0])
        np.testing.assert_array_equal(obj["trans"], BEHAVE_OBJECT_FITS[frame][1])
    assert behave.object_fit_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0]).parent.parent.name == "chair"
    mesh = trimesh.load(behave.person_fit_mesh_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0]), process=False)
    assert len(mesh.vertices) == 6890


def test_behave_object_fit_reproduces_chair_fit_ply(behave):
    template = centred_vertices(behave.object_template_path("chairwood"))
    for frame in BEHAVE_FRAMES:
        obj = behave.read_object_fit(BEHAVE_SEQUENCE, frame)
        posed = template @ axis_angle_to_matrix_np(obj["angle"]).T + obj["trans"]
        gt = trimesh.load(behave.object_fit_mesh_path(BEHAVE_SEQUENCE, frame), process=False).vertices
        np.testing.assert_allclose(posed, gt, atol=1e-6)
        # Centring on the bounding box (not the vertex mean) would be off by centimetres.
        raw = np.asarray(trimesh.load(behave.object_template_path("chairwood"), process=False).vertices)
        bbox_centred = raw - (raw.min(0) + raw.max(0)) / 2
        assert np.abs(bbox_centred @ axis_angle_to_matrix_np(obj["angle"]).T + obj["trans"] - gt).max() > 0.05


def test_behave_annotations(behave):
    anns = list(behave.annotations("test", camera=2))
    assert [a.img_id for a in anns] == ["3_3_chairwood_sit_003_2", "3_3_chairwood_sit_004_2"]
    R_k, t_k = behave_extrinsics(3, 2)
    j0 = np.array([0.002, -0.214, 0.026])
    for ann, frame in zip(anns, BEHAVE_FRAMES):
        assert (ann.dataset, ann.body_model, ann.gender, ann.object_name) == (
            "behave",
            "smplh",
            "male",
            "chairwood",
        )
        assert ann.pose.shape == (52, 3) and ann.betas.shape == (10,) and ann.frame == frame
        assert not ann.pose.flags.writeable
        fx, fy, cx, cy = behave_intrinsics(2)
        np.testing.assert_allclose(ann.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        # The reported image size is that of the colour image on disk.
        with Image.open(ann.image_path) as im:
            assert ann.image_size == im.size == (2048, 1536)
        # Object in camera 2 = the world-frame chair_fit.ply mapped with x_k = R_kᵀ (x − t_k).
        gt_world = np.asarray(
            trimesh.load(behave.object_fit_mesh_path(BEHAVE_SEQUENCE, frame), process=False).vertices
        )
        R_c, t_c = ann.object_in_camera()
        np.testing.assert_allclose(
            centred_vertices(ann.object_template) @ R_c.T + t_c, (gt_world - t_k) @ R_k, atol=1e-6
        )
        # Body: the exact formula of docs/method.md §1 t' = R_kᵀ(t + J0 − t_k) − J0 and StackFLOW's t' = R_kᵀ(t − t_k).
        R_b, t_b = ann.body_in_camera(j0)
        np.testing.assert_allclose(R_b, R_k.T @ rod(behave_smplh_pose(frame)[:3]), atol=1e-6)
        np.testing.assert_allclose(t_b, R_k.T @ (BEHAVE_SMPLH_TRANS[frame] + j0 - t_k) - j0, atol=1e-6)
        np.testing.assert_allclose(
            ann.body_in_camera(j0, exact=False)[1], R_k.T @ (BEHAVE_SMPLH_TRANS[frame] - t_k), atol=1e-6
        )
        # Ready for a body model forward(pose (B, 22, 3, 3), shape, transl) in the camera frame.
        rotmats, transl = ann.body_params_in_camera(j0)
        assert rotmats.shape == (22, 3, 3)
        np.testing.assert_allclose(rotmats[0], R_b)
        np.testing.assert_allclose(rotmats[1], rod(behave_smplh_pose(frame)[3:6]), atol=1e-6)
        np.testing.assert_allclose(transl, t_b)
        with pytest.raises(dataclasses.FrozenInstanceError):
            ann.transl = np.zeros(3)
    assert list(behave.annotations("train")) == []
    assert len(list(behave.annotations(None, camera=0))) == 2


def test_behave_masks_and_images(behave):
    for k in range(4):
        assert mask_bbox(
            read_mask(behave.person_mask_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], k))
        ) == behave_person_box(k)
        assert mask_bbox(
            read_mask(behave.object_mask_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], k))
        ) == behave_object_box(k)
    full = read_mask(behave.object_full_mask_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 1))
    visible = read_mask(behave.object_mask_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 1))
    assert (full | visible).sum() == full.sum() and visible.sum() / full.sum() > 0.3
    import cv2

    depth = cv2.imread(str(behave.depth_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], 1)), cv2.IMREAD_ANYDEPTH)
    assert depth.dtype == np.uint16 and depth.shape == (1536, 2048) and depth.max() == 2500


# --- BEHAVE: robustness variants (§5.1.8) -------------------------------------------------------------------


def test_behave_png_masks(behave_variants):
    for k in range(4):
        base = behave_variants.person_mask_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0], k)
        assert find_mask(base).suffix == ".png"
        assert mask_bbox(read_mask(base)) == behave_person_box(k)


def test_behave_raw_object_folder_and_missing_fit(behave_variants):
    path = behave_variants.object_fit_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0])
    assert path.parent.parent.name == "chairwood" and path.name == "chairwood_fit.pkl"
    obj = behave_variants.read_object_fit(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0])
    np.testing.assert_array_equal(obj["angle"], BEHAVE_OBJECT_FITS[BEHAVE_FRAMES[0]][0])
    assert behave_variants.read_object_fit(BEHAVE_SEQUENCE, BEHAVE_FRAMES[1]) is None  # no fit01: "no GT"
    assert behave_variants.read_smplh_fit(BEHAVE_SEQUENCE, BEHAVE_FRAMES[1]) is not None


def test_behave_sports_ball_and_absent_sequence(behave_variants):
    with pytest.raises(FileNotFoundError, match=BEHAVE_ABSENT_SEQUENCE):
        list(behave_variants.annotations("test"))
    anns = list(behave_variants.annotations("test", camera=1, on_missing="skip"))
    assert [a.img_id for a in anns] == ["3_3_chairwood_sit_003_1", "3_3_basketball_none_003_1"]
    ball = anns[1]
    assert ball.object_name == "basketball" and ball.object_template.name == "basketball_f1000.ply"
    fit_ply = behave_variants.object_fit_mesh_path(BEHAVE_BALL_SEQUENCE, BEHAVE_FRAMES[0])
    assert fit_ply.parent.parent.name == "sports ball"
    posed = centred_vertices(ball.object_template) @ ball.object_R.T + ball.object_t
    np.testing.assert_allclose(posed, trimesh.load(fit_ply, process=False).vertices, atol=1e-6)
    # Camera 3 is absent from the chair sequence's info.json (3 Kinects assumed), present for the ball.
    assert [a.sequence for a in behave_variants.annotations("test", camera=3, on_missing="skip")] == [
        BEHAVE_BALL_SEQUENCE
    ]


# --- BEHAVE 30 fps (§5.2) -----------------------------------------------------------------------------------


def test_behave_30fps_params(behave, behave_variants):
    fits = read_30fps_params(behave.root, BEHAVE_SEQUENCE)
    assert list(fits) == ["t0003.000", "t0003.033"]
    with np.load(behave.root / "behave-30fps-params-v1" / BEHAVE_SEQUENCE / "smpl_fit_all.npz") as smpl:
        np.testing.assert_allclose(fits["t0003.033"].smplh["pose"], smpl["poses"][1])
        np.testing.assert_allclose(fits["t0003.000"].smplh["betas"], BEHAVE_SMPLH_BETAS, rtol=1e-6)
    # Row-count mismatch (object npz has only the second frame): joined on frame_times, not on row index.
    joined = read_30fps_params(behave_variants.root, BEHAVE_SEQUENCE)
    assert list(joined) == ["t0003.033"]
    np.testing.assert_allclose(
        joined["t0003.033"].smplh["trans"], BEHAVE_SMPLH_TRANS["t0003.000"] + 0.001, rtol=1e-6
    )
    np.testing.assert_allclose(joined["t0003.033"].obj["angle"], BEHAVE_OBJECT_FITS["t0003.000"][0] + 0.002)


def test_behave_30fps_bad_rows(tmp_path):
    folder = tmp_path / "behave-30fps-params-v1" / BEHAVE_SEQUENCE
    folder.mkdir(parents=True)
    frames = np.array(["t0003.000", "t0003.033"])
    np.savez(
        folder / "smpl_fit_all.npz",
        poses=np.zeros((3, 156)),
        betas=np.zeros((2, 10)),
        trans=np.zeros((2, 3)),
        frame_times=frames,
    )
    np.savez(
        folder / "object_fit_all.npz", angles=np.zeros((2, 3)), trans=np.zeros((2, 3)), frame_times=frames
    )
    with pytest.raises(ValueError, match=r"smpl_fit_all\.npz: field 'poses' has shape \(3, 156\)"):
        read_30fps_params(tmp_path, BEHAVE_SEQUENCE)
    np.savez(
        folder / "smpl_fit_all.npz",
        poses=np.zeros((2, 156)),
        betas=np.zeros(10),
        trans=np.zeros((2, 3)),
        frame_times=frames,
    )
    np.savez(
        folder / "object_fit_all.npz",
        angles=np.zeros((2, 3)),
        trans=np.zeros((2, 3)),
        frame_times=np.array([object(), 1]),
    )
    with pytest.raises(ValueError, match=r"object_fit_all\.npz"):  # an object array needs pickle: refused
        read_30fps_params(tmp_path, BEHAVE_SEQUENCE)


# --- BEHAVE: errors -----------------------------------------------------------------------------------------


def _rewrite_pickle(path, **changes):
    data = safe_load_pickle(path)
    data.update(changes)
    path.write_bytes(pickle.dumps(data))


def test_behave_nan_and_shape_errors(behave_copy):
    path = behave_copy.smplh_fit_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0])
    _rewrite_pickle(path, trans=np.array([0.0, np.nan, 2.0], np.float32))
    with pytest.raises(ValueError) as err:
        behave_copy.read_smplh_fit(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0])
    assert str(path) in str(err.value) and "'trans'" in str(err.value) and "NaN" in str(err.value)
    with pytest.raises(ValueError, match="'trans'"):
        list(behave_copy.annotations())
    _rewrite_pickle(path, trans=np.zeros(3), pose=np.zeros(72, np.float32))
    with pytest.raises(ValueError, match=r"field 'pose' has 72 numbers"):
        behave_copy.read_smplh_fit(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0])
    obj_path = behave_copy.object_fit_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[1])
    obj_path.write_bytes(pickle.dumps({"angle": np.zeros(3)}))
    with pytest.raises(ValueError, match="field 'trans' is missing") as err:
        behave_copy.read_object_fit(BEHAVE_SEQUENCE, BEHAVE_FRAMES[1])
    assert str(obj_path) in str(err.value)


def test_behave_corrupt_and_hostile_files(behave_copy):
    path = behave_copy.smplh_fit_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[1])
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(ValueError, match="truncated") as err:
        behave_copy.read_smplh_fit(BEHAVE_SEQUENCE, BEHAVE_FRAMES[1])
    assert str(path) in str(err.value)
    obj_path = behave_copy.object_fit_path(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0])
    obj_path.write_bytes(b"cos\nsystem\n(S'true'\ntR.")
    with pytest.raises(UnsafePickleError, match=r"os\.system"):
        behave_copy.read_object_fit(BEHAVE_SEQUENCE, BEHAVE_FRAMES[0])
    calib = behave_copy.root / "calibs" / "intrinsics" / "1" / "calibration.json"
    data = json.loads(calib.read_text())
    del data["color"]["fx"]
    calib.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"calibration\.json: field 'fx' is missing"):
        behave_copy.intrinsics(1)
    config = behave_copy.root / "calibs" / "Date03" / "config" / "0" / "config.json"
    config.write_text(json.dumps({"rotation": [1, 0, 0, 0, 1, 0, 0, 0, 2], "translation": [0, 0, 0]}))
    with pytest.raises(ValueError, match="'rotation' is not a rotation"):
        behave_copy.extrinsics(3, 0)


def test_missing_roots(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        BehaveDataset(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="sequences"):
        BehaveDataset(tmp_path)
    with pytest.raises(FileNotFoundError):
        InterCapDataset(tmp_path / "nowhere")


# --- InterCap -----------------------------------------------------------------------------------------------


def test_intercap_layout_and_calibration(intercap):
    assert intercap.sequences() == [INTERCAP_SEQUENCE]
    assert intercap.frames(INTERCAP_SEQUENCE, 4) == list(INTERCAP_FRAMES)
    assert intercap.calibration_set(INTERCAP_SEQUENCE) == "first"
    third = InterCapDataset(intercap.root, calibration="third")
    for cam in range(1, 7):
        for ds, name in ((intercap, "first"), (third, "third")):
            f, c, rvec, T = INTERCAP_CALIBRATION[name][cam]
            intr, R_wc, t_wc = ds.camera(INTERCAP_SEQUENCE, cam)
            assert (intr.fx, intr.fy, intr.cx, intr.cy) == (*f, *c)
            np.testing.assert_allclose(R_wc, rod(rvec), atol=1e-12)
            np.testing.assert_allclose(t_wc, T)
    # The sets differ for camera 3 only here: forcing "third" (StackFLOW) changes that camera.
    assert (
        np.abs(intercap.camera(INTERCAP_SEQUENCE, 3)[2] - third.camera(INTERCAP_SEQUENCE, 3)[2]).max() > 0.01
    )
    np.testing.assert_array_equal(
        intercap.camera(INTERCAP_SEQUENCE, 2)[1], third.camera(INTERCAP_SEQUENCE, 2)[1]
    )
    np.testing.assert_array_equal(intercap.camera(INTERCAP_SEQUENCE, 1)[1], np.eye(3))
    with pytest.raises(ValueError):
        InterCapDataset(intercap.root, calibration="fourth")


def test_intercap_annotations(intercap):
    anns = list(intercap.annotations(camera=2))
    assert [a.img_id for a in anns] == ["01_01_0_2_00000", "01_01_0_2_00001"]
    for i, ann in enumerate(anns):
        assert (ann.dataset, ann.body_model, ann.gender, ann.object_name) == (
            "intercap",
            "smplx",
            "male",
            "suitcase1",
        )
        assert ann.pose.shape == (25, 3) and ann.hand_pca.shape == (2, 12)  # body + jaw + eyes; PCA hands
        np.testing.assert_allclose(ann.pose[0], INTERCAP_GLOBAL_ORIENT[i], rtol=1e-6)
        np.testing.assert_allclose(ann.pose[22], [0.05, 0, 0], rtol=1e-6)  # jaw after the 21 body joints
        np.testing.assert_allclose(ann.transl, INTERCAP_TRANSL[i], rtol=1e-6)
        assert ann.image_size == (1920, 1080)
        np.testing.assert_allclose(ann.K[:2, 2], INTERCAP_CALIBRATION["first"][2][1])


def test_intercap_object_conversion_reproduces_second_obj_ply(intercap):
    raw = np.asarray(
        trimesh.load(intercap.object_template_path("01"), process=False).vertices, dtype=np.float64
    )
    assert np.linalg.norm(raw.mean(axis=0)) > 0.5  # the raw template is far from centred
    for ann, frame in zip(intercap.annotations(camera=1), INTERCAP_FRAMES):
        _, obj_ply = intercap.mesh_paths(INTERCAP_SEQUENCE, frame)
        gt = np.asarray(trimesh.load(obj_ply, process=False).vertices)
        np.testing.assert_allclose((raw - raw.mean(axis=0)) @ ann.object_R.T + ann.object_t, gt, atol=1e-6)
        # Raw parameters on the raw template give the same mesh (InterCap's own convention).
        i = INTERCAP_FRAMES.index(frame)
        np.testing.assert_allclose(raw @ rod(INTERCAP_OB_POSE[i]).T + INTERCAP_OB_TRANS[i], gt, atol=1e-6)
    body_ply, _ = intercap.mesh_paths(INTERCAP_SEQUENCE, INTERCAP_FRAMES[0])
    assert len(trimesh.load(body_ply, process=False).vertices) == 10475


def test_intercap_camera_frame_object(intercap):
    ann = next(intercap.annotations(camera=5))
    _, obj_ply = intercap.mesh_paths(INTERCAP_SEQUENCE, INTERCAP_FRAMES[0])
    _, _, rvec, T = INTERCAP_CALIBRATION["first"][5]
    gt_cam = (
        np.asarray(trimesh.load(obj_ply, process=False).vertices) @ rod(rvec).T + T
    )  # x_cam = Rod(R) x + T
    R_c, t_c = ann.object_in_camera()
    np.testing.assert_allclose(centred_vertices(ann.object_template) @ R_c.T + t_c, gt_cam, atol=1e-6)


@pytest.mark.parametrize("variant", ["res_lists", "res_pkl", "res2_smplx"])
def test_intercap_container_variants(tmp_path, intercap, variant):
    ds = InterCapDataset(write_intercap_fixture(tmp_path / "I", variants={variant}))
    anns = list(ds.annotations(camera=1))
    ref = list(intercap.annotations(camera=1))
    assert len(anns) == 2
    for a, r in zip(anns, ref):
        np.testing.assert_allclose(a.object_R, r.object_R, atol=1e-12)
        np.testing.assert_allclose(a.object_t, r.object_t, atol=1e-12)
        np.testing.assert_allclose(a.pose[:22], r.pose[:22], atol=1e-7)
    transl = np.stack([a.transl for a in anns])
    expected = intercap_res2_transl() if variant == "res2_smplx" else INTERCAP_TRANSL
    np.testing.assert_allclose(transl, expected, rtol=1e-6)


def test_annotation_record_validates(behave):
    ann = next(behave.annotations())
    with pytest.raises(ValueError, match="'object_R' has shape"):
        dataclasses.replace(ann, object_R=np.eye(4))
    with pytest.raises(ValueError, match="'betas' contains NaN"):
        dataclasses.replace(ann, betas=np.full(10, np.nan))
    with pytest.raises(ValueError, match="'pose' has shape"):
        dataclasses.replace(ann, pose=np.zeros((21, 3)))
    with pytest.raises(ValueError, match="'hand_pca' has shape"):
        dataclasses.replace(ann, hand_pca=np.zeros(12))
    with pytest.raises(ValueError, match="'gender'"):
        dataclasses.replace(ann, gender="other")


def test_intercap_errors(tmp_path):
    root = write_intercap_fixture(tmp_path / "I")
    res_2 = root / "Res" / "01" / "01" / "Seg_0" / "res_2.pkl"
    data = safe_load_pickle(res_2)
    data["ob_trans"] = np.array([[0, 0, 0], [0, np.nan, 0]], np.float32)
    res_2.write_bytes(pickle.dumps(data))
    with pytest.raises(ValueError, match=r"res_2\.pkl: field 'ob_trans' contains NaN"):
        list(InterCapDataset(root).annotations())
    data["ob_trans"] = [np.zeros((1, 3)), np.zeros((1, 2))]
    res_2.write_bytes(pickle.dumps(data))
    with pytest.raises(ValueError, match=r"field 'ob_trans\[1\]' has 2 numbers"):
        InterCapDataset(root).read_object_fits(INTERCAP_SEQUENCE)
    res_1 = res_2.with_name("res_1.pkl")
    frames = safe_load_pickle(res_1)
    del frames[1]["body_pose"]
    res_1.write_bytes(pickle.dumps(frames))
    with pytest.raises(ValueError, match=r"res_1\.pkl: field '\[1\]\.body_pose' is missing"):
        InterCapDataset(root).read_smplx_fits(INTERCAP_SEQUENCE)
    with pytest.raises(FileNotFoundError, match="no images"):
        list(InterCapDataset(root).annotations(["02_01_0"]))


def test_intercap_stackflow_files(intercap):
    mask = read_mask(intercap.person_mask_path(INTERCAP_SEQUENCE, 1, "00000"))
    assert mask.shape == (1080, 1920) and mask_bbox(mask) == INTERCAP_PERSON_BOX
    e = read_epropnp(intercap.epropnp_path(INTERCAP_SEQUENCE, 1, "00001"))
    assert e.pose_opt is not None and e.x3d.shape == (4096, 3)
