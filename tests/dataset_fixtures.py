"""Fabricated BEHAVE and InterCap roots that copy the real on-disk layout (docs/datasets.md §5).

Nothing here is dataset content: numbers are the public, real-like constants that docs/datasets.md quotes (camera
extrinsics of one BEHAVE date, one SMPL-H fit, InterCap camera 2, …) and the meshes are tiny cones placed
away from the origin, so that a reader which forgets to centre a template, or centres it on the bounding
box instead of the vertex mean, gives visibly wrong poses.

Images are full resolution (2048×1536 BEHAVE, 1920×1080 InterCap) because readers report the image size;
they are flat colours with rectangles, so writing them is quick. Masks are rectangles whose inclusive
bounding boxes are :data:`BEHAVE_PERSON_BOX` / :data:`BEHAVE_OBJECT_BOX` / :data:`INTERCAP_PERSON_BOX`.

Writers: :func:`write_behave_fixture` and :func:`write_intercap_fixture`; each takes a set of variant names
(§5.1.8 robustness cases and the add-ons of §5.2–5.4) and returns the dataset root.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

# ---------------------------------------------------------------------------------------------------------
# BEHAVE constants (docs/datasets.md §1, §5.1)

BEHAVE_SEQUENCE = "Date03_Sub03_chairwood_sit"
BEHAVE_FRAMES = ("t0003.000", "t0004.000")
BEHAVE_BALL_SEQUENCE = "Date03_Sub03_basketball"  # no action → "none" in image ids; folder "sports ball"
BEHAVE_ABSENT_SEQUENCE = "Date03_Sub04_boxlarge"  # listed in split.json by variant "absent_sequence" only
BEHAVE_FRAMES_30FPS = ("t0003.000", "t0003.033")
BEHAVE_SIZE = (2048, 1536)  # (width, height)

BEHAVE_OBJECTS = (
    "backpack",
    "basketball",
    "boxlarge",
    "boxlong",
    "boxmedium",
    "boxsmall",
    "boxtiny",
    "chairblack",
    "chairwood",
    "keyboard",
    "monitor",
    "plasticcontainer",
    "stool",
    "suitcase",
    "tablesmall",
    "tablesquare",
    "toolbox",
    "trashbin",
    "yogaball",
    "yogamat",
)
BEHAVE_TEMPLATE_FILE = {name: f"{name}_f1000.ply" for name in BEHAVE_OBJECTS} | {
    "chairblack": "chairblack_f2500.ply",
    "chairwood": "chairwood_f2500.ply",
    "monitor": "monitor_closed_f1000.ply",
    "tablesquare": "tablesquare_f2000.ply",
}

BEHAVE_FX, BEHAVE_FY, BEHAVE_CX, BEHAVE_CY = 979.7844, 979.840, 1018.952, 779.486


def behave_intrinsics(k: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) written for Kinect k: BEHAVE's values for k1 (docs/datasets.md §1.7), slightly different for the others,
    so that reading the wrong Kinect's file shows."""
    d = 0.5 * (k - 1)
    return BEHAVE_FX + d, BEHAVE_FY + d, BEHAVE_CX - d, BEHAVE_CY + d


def _ry(deg: float) -> np.ndarray:
    return Rotation.from_euler("y", deg, degrees=True).as_matrix()


# camera k → world (config.json), ProciGen's BEHAVE date rounded (docs/datasets.md §1.7); k1 = world.
BEHAVE_EXTRINSICS: dict[int, tuple[np.ndarray, np.ndarray]] = {
    0: (_ry(-96.0), np.array([2.403, 0.001, 2.338])),
    1: (np.eye(3), np.zeros(3)),
    2: (_ry(95.0), np.array([-2.394, -0.161, 2.380])),
    3: (np.diag([-1.0, 1.0, -1.0]), np.array([-0.082, -0.106, 4.544])),
}


def behave_extrinsics(date: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """config.json of Kinect k on Date<date>: Date03 is :data:`BEHAVE_EXTRINSICS`; other dates shift the
    non-reference cameras by a centimetre per day, so that reading the wrong date shows."""
    R, t = BEHAVE_EXTRINSICS[k]
    if k != 1:
        t = t + np.array([0.01 * (date - 3), 0.0, 0.0])
    return R, t


_POSE_HEAD = np.array([-2.736, -0.0957, 0.0844, -0.847, -0.075, 0.081, -0.576, -0.137, -0.180])
BEHAVE_SMPLH_BETAS = np.array([0.468, 0.598, 0.150, -0.488, -0.131, -0.611, -0.370, 0.123, -0.019, -0.060])
BEHAVE_SMPLH_TRANS = {
    "t0003.000": np.array([-0.017, 0.513, 2.698]),
    "t0004.000": np.array([-0.031, 0.477, 2.587]),
}
BEHAVE_OBJECT_FITS = {  # (angle, trans): centred template → world
    "t0003.000": (np.array([-1.983, 0.169, 0.041]), np.array([-0.118, 1.008, 2.247])),
    "t0004.000": (np.array([-2.339, 0.856, -0.465]), np.array([-0.173, 0.585, 2.075])),
}


def behave_smplh_pose(frame: str) -> np.ndarray:
    """(156,) float32: a measured BEHAVE global orientation and first two joints (docs/datasets.md §1.8), a frame-dependent
    hand value so that frames differ, zeros elsewhere."""
    pose = np.zeros(156, dtype=np.float32)
    pose[:9] = _POSE_HEAD
    pose[66] = 0.1 * (1 + BEHAVE_FRAMES.index(frame)) if frame in BEHAVE_FRAMES else 0.05
    return pose


def behave_person_box(k: int) -> tuple[int, int, int, int]:
    """Inclusive (x1, y1, x2, y2) of the person mask rectangle of Kinect k."""
    return 800 + 16 * k, 400, 1199 + 16 * k, 1303


def behave_object_box(k: int) -> tuple[int, int, int, int]:
    """Inclusive box of the visible-object mask rectangle of Kinect k."""
    return 896 + 16 * k, 896, 1295 + 16 * k, 1399


BEHAVE_PERSON_BOX = behave_person_box(1)
BEHAVE_OBJECT_BOX = behave_object_box(1)

# ---------------------------------------------------------------------------------------------------------
# InterCap constants (docs/datasets.md §2, §5.3)

INTERCAP_SEQUENCE = "01_01_0"
INTERCAP_FRAMES = ("00000", "00001")
INTERCAP_SIZE = (1920, 1080)
INTERCAP_PERSON_BOX = (760, 200, 1159, 999)

# camera c: (f, c, R Rodrigues, T) with x_cam = Rod(R) x_world + T; camera 2 is InterCap's calibration_third.
_INTERCAP_FIRST: dict[int, tuple[tuple, tuple, tuple, tuple]] = {
    1: ((918.0, 917.9), (957.5, 553.1), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    2: ((915.30, 915.20), (956.66, 551.62), (0.0336, -0.9293, -0.2152), (2.102, -0.219, 0.921)),
    3: ((912.4, 912.1), (957.9, 550.4), (0.05, -2.05, -0.05), (0.35, -0.12, 4.52)),
    4: ((920.7, 920.5), (956.1, 555.9), (-0.02, 1.92, 0.15), (-1.21, -0.08, 4.05)),
    5: ((909.2, 909.0), (958.2, 552.7), (0.02, 0.95, 0.18), (-2.31, -0.17, 1.02)),
    6: ((916.6, 916.4), (956.9, 554.0), (0.30, -0.02, 0.01), (0.05, 0.61, 0.35)),
}
INTERCAP_CALIBRATION: dict[str, dict[int, tuple[tuple, tuple, tuple, tuple]]] = {
    "first": _INTERCAP_FIRST,
    # "second" moves cameras 2 and 3 by a few centimetres; "third" = first's camera 2 + second's camera 3.
    "second": _INTERCAP_FIRST
    | {
        2: ((915.30, 915.20), (956.66, 551.62), (0.0340, -0.9250, -0.2100), (2.150, -0.214, 0.900)),
        3: ((912.4, 912.1), (957.9, 550.4), (0.06, -2.07, -0.04), (0.42, -0.10, 4.46)),
    },
}
INTERCAP_CALIBRATION["third"] = INTERCAP_CALIBRATION["first"] | {3: INTERCAP_CALIBRATION["second"][3]}

INTERCAP_OB_POSE = np.array([[1.75, 0.28, -0.20], [1.78, 0.25, -0.18]], dtype=np.float32)
INTERCAP_OB_TRANS = np.array([[-0.16, 1.07, 2.86], [-0.15, 1.06, 2.84]], dtype=np.float32)
INTERCAP_BETAS = np.array(
    [[0.21, -0.35, 0.60, 0.12, -0.08, 0.30, -0.12, 0.05, 0.02, -0.04]], dtype=np.float32
)
INTERCAP_GLOBAL_ORIENT = np.array([[3.10, 0.02, -0.05], [3.08, 0.04, -0.06]], dtype=np.float32)
INTERCAP_TRANSL = np.array([[0.01, 0.50, 2.80], [0.02, 0.49, 2.78]], dtype=np.float32)
INTERCAP_OBJECT_IDS = tuple(f"{i:02d}" for i in range(1, 11))

BEHAVE_VARIANTS = frozenset(
    {
        "png_masks",  # masks stored as .png instead of .jpg
        "raw_object_folder",  # chairwood/ instead of chair/
        "missing_fit",  # second frame has no chair/fit01
        "sports_ball",  # adds a basketball sequence with a "sports ball/" folder
        "absent_sequence",  # split.json lists a sequence that is not on disk
        "no_kinects",  # info.json without "kinects" (the official reader then assumes 3)
        "stray_file",  # an extra file next to info.json in the sequence folder
        "30fps",  # §5.2 parameter npz pair and raw_images
        "30fps_mismatch",  # §5.2 with the object npz one row short
        "stackflow",  # §5.4 openpose/, epro_pnp/, object_coor_maps/
    }
)
INTERCAP_VARIANTS = frozenset(
    {
        "res_lists",  # res_2 ob_pose/ob_trans as lists of (1, 3) arrays
        "res_pkl",  # single newer res.pkl instead of res_1/res_2
        "res2_smplx",  # res_2 also carries batched SMPL-X keys (second stage)
        "stackflow",  # person masks, obj_full_mask, obj_coor, epro_pnp for camera 1
    }
)

# ---------------------------------------------------------------------------------------------------------
# small writers


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def _json(path: Path, obj) -> None:
    _mkdir(path.parent)
    path.write_text(json.dumps(obj, indent=1))


def _pickle(path: Path, obj, protocol: int = 4) -> None:
    _mkdir(path.parent)
    path.write_bytes(pickle.dumps(obj, protocol=protocol))


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, *, double: bool = True) -> None:
    """Binary little-endian PLY. ``double=True`` writes Open3D-style double xyz + uchar RGB (as BEHAVE's
    real templates); ``False`` writes float xyz + uchar RGBA (as the VCGLIB demo template)."""
    _mkdir(path.parent)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int32)
    kind, ncol = ("double", 3) if double else ("float", 4)
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {len(vertices)}",
        f"property {kind} x",
        f"property {kind} y",
        f"property {kind} z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        *(["property uchar alpha"] if ncol == 4 else []),
        f"element face {len(faces)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    vdtype = np.dtype([("xyz", "<f8" if double else "<f4", 3), ("rgb", "u1", ncol)])
    vrec = np.zeros(len(vertices), dtype=vdtype)
    vrec["xyz"] = vertices
    vrec["rgb"] = 180
    frec = np.zeros(len(faces), dtype=[("n", "u1"), ("idx", "<i4", 3)])
    frec["n"] = 3
    frec["idx"] = faces
    path.write_bytes(("\n".join(header) + "\n").encode() + vrec.tobytes() + frec.tobytes())


def _cone(extents, centre, sections: int = 8, tilt_deg: float = 0.0) -> trimesh.Trimesh:
    """A closed cone (apex up, +y), scaled to ``extents`` and placed with its **bounding-box** centre at
    ``centre``. Its vertex mean sits low, near the base, so vertex-mean and bbox centring differ."""
    mesh = trimesh.creation.cone(radius=0.5, height=1.0, sections=sections)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # z-axis → y-axis
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(np.asarray(extents, dtype=np.float64))
    if tilt_deg:
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.radians(tilt_deg), [0, 0, 1]))
    mesh.apply_translation(centre)
    # float32-representable, so float and double PLY encodings hold exactly the same vertices.
    return trimesh.Trimesh(mesh.vertices.astype(np.float32).astype(np.float64), mesh.faces, process=False)


def behave_template(name: str) -> trimesh.Trimesh:
    """The fixture's simplified template of a BEHAVE object (uncentred, metres)."""
    i = BEHAVE_OBJECTS.index(name)
    if name == "chairwood":
        return _cone((0.45, 0.9, 0.45), (0.5, 1.0, 0.2), sections=9, tilt_deg=7.0)
    extents = (0.2 + 0.02 * i, 0.3 + 0.015 * (i % 7), 0.25 + 0.01 * (i % 5))
    return _cone(
        extents, (0.4 + 0.02 * i, 0.9 + 0.01 * i, 0.1 + 0.015 * i), sections=6 + i % 5, tilt_deg=3.0 * i
    )


def intercap_template(obj_id: str) -> trimesh.Trimesh:
    """The fixture's raw InterCap template ``objs/<id>.ply`` (uncentred, metres)."""
    i = int(obj_id)
    if obj_id == "02":  # vertex mean near the measured (−0.06, 0.92, 1.75) of the real 02.ply
        return _cone((0.78, 0.18, 0.32), (-0.06, 0.97, 1.75), sections=10)
    extents = (0.2 + 0.03 * i, 0.35 + 0.02 * i, 0.15 + 0.02 * (i % 4))
    return _cone(
        extents, (0.3 - 0.05 * i, 0.8 + 0.03 * i, 1.2 + 0.04 * i), sections=7 + i % 4, tilt_deg=5.0 * i
    )


def _pose_vertices(vertices: np.ndarray, rotvec, trans) -> np.ndarray:
    return vertices @ Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix().T + trans


def _placeholder_body(
    n_vertices: int, n_faces: int, centre: np.ndarray, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """A placeholder body mesh with the model's vertex and face counts (no body model needed)."""
    rng = np.random.default_rng(seed)
    vertices = centre + rng.normal(scale=(0.15, 0.45, 0.12), size=(n_vertices, 3))
    i = np.arange(n_faces)
    faces = np.stack([i % n_vertices, (i + 1) % n_vertices, (i + 7) % n_vertices], axis=1)
    return vertices, faces


def _write_image(path: Path, image: np.ndarray) -> None:
    _mkdir(path.parent)
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1] if path.suffix == ".png" else [cv2.IMWRITE_JPEG_QUALITY, 95]
    if not cv2.imwrite(str(path), image, params):
        raise OSError(f"cv2 could not write {path}")


def _box_mask(size: tuple[int, int], box: tuple[int, int, int, int]) -> np.ndarray:
    width, height = size
    mask = np.zeros((height, width), dtype=np.uint8)
    x1, y1, x2, y2 = box
    mask[y1 : y2 + 1, x1 : x2 + 1] = 255
    return mask


def _colour(size: tuple[int, int], boxes: list[tuple[int, int, int, int]], shade: int) -> np.ndarray:
    width, height = size
    image = np.empty((height, width, 3), dtype=np.uint8)
    image[:] = (90 + shade, 120, 150)
    for j, (x1, y1, x2, y2) in enumerate(boxes):
        image[y1 : y2 + 1, x1 : x2 + 1] = (40 + 80 * j, 190, 60)
    return image


def _epropnp_record(
    centre: tuple[float, float], side: float, rng: np.random.Generator, *, pose_opt: bool
) -> dict:
    step = side / 64.0
    rows, cols = np.meshgrid(np.arange(64), np.arange(64), indexing="ij")  # y outer, x inner
    x0, y0 = centre[0] - side / 2, centre[1] - side / 2
    x2d = np.stack([x0 + cols * step, y0 + rows * step], axis=-1).reshape(-1, 2).astype(np.float32)
    record = {
        "x3d": rng.uniform(-0.2, 0.2, size=(4096, 3)).astype(np.float32),
        "x2d": x2d,
        "w2d": rng.uniform(0.0, 0.03, size=(4096, 2)).astype(np.float32),
    }
    if pose_opt:
        record["pose_opt"] = np.array([0.1, 0.9, 2.3, 1.0, 0.0, 0.0, 0.0], dtype=np.float32)
    return record


# ---------------------------------------------------------------------------------------------------------
# BEHAVE


def _check_variants(variants, allowed: frozenset[str]) -> frozenset[str]:
    variants = frozenset(variants)
    unknown = variants - allowed
    if unknown:
        raise ValueError(f"unknown fixture variants {sorted(unknown)}; choose from {sorted(allowed)}")
    return variants


def _behave_calibs(root: Path) -> None:
    for k in range(4):
        fx, fy, cx, cy = behave_intrinsics(k)
        distortion = {name: 0.0 for name in ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2")}
        extra = {"codx": 0.0, "cody": 0.0, "metric_radius": 0.0}
        color = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "width": 2048, "height": 1536, **distortion, **extra}
        color["opencv"] = [cx, cy, fx, fy] + [0.0] * 8
        depth = {**color, "fx": 504.1, "fy": 504.2, "cx": 321.5, "cy": 329.9, "width": 640, "height": 576}
        depth["opencv"] = [321.5, 329.9, 504.1, 504.2] + [0.0] * 8
        identity = {"rotation": np.eye(3).reshape(-1).tolist(), "translation": [0.0, 0.0, 0.0]}
        calib = {"color": color, "depth": depth, "color_to_depth": identity, "depth_to_color": identity}
        _json(root / "calibs" / "intrinsics" / str(k) / "calibration.json", calib)
        for date in range(1, 8):
            R, t = behave_extrinsics(date, k)
            config = {"rotation": R.reshape(-1).tolist(), "translation": t.tolist()}
            _json(root / "calibs" / f"Date{date:02d}" / "config" / str(k) / "config.json", config)
    _mkdir(root / "calibs" / "Date03" / "background")


def _behave_objects(root: Path) -> None:
    for name in BEHAVE_OBJECTS:
        mesh = behave_template(name)
        # Alternate the two encodings seen in real files (Open3D double+RGB, VCGLIB float+RGBA).
        write_ply(
            root / "objects" / name / BEHAVE_TEMPLATE_FILE[name],
            mesh.vertices,
            mesh.faces,
            double=name != "basketball",
        )


def _behave_info(seq_dir: Path, obj: str, *, kinects: bool, date: int = 3, gender: str = "male") -> None:
    info = {
        "config": f"../../calibs/Date{date:02d}/config",
        "intrinsic": "../../calibs/intrinsics",
        "empty": f"../../calibs/Date{date:02d}/background",
        "cat": obj,
        "gender": gender,
        "kinects": [0, 1, 2, 3],
        "beta": None,
    }
    if not kinects:
        del info["kinects"]
    _json(seq_dir / "info.json", info)


def _behave_frame(
    root: Path, seq: str, frame: str, obj: str, objdir: str, *, mask_ext: str, with_object_fit: bool
) -> None:
    frame_dir = _mkdir(root / "sequences" / seq / frame)
    shade = BEHAVE_FRAMES.index(frame) * 20 if frame in BEHAVE_FRAMES else 0
    for k in range(4):
        pbox, obox = behave_person_box(k), behave_object_box(k)
        _write_image(frame_dir / f"k{k}.color.jpg", _colour(BEHAVE_SIZE, [pbox, obox], shade))
        depth = ((_box_mask(BEHAVE_SIZE, pbox) | _box_mask(BEHAVE_SIZE, obox)) > 0).astype(np.uint16) * 2500
        _write_image(frame_dir / f"k{k}.depth.png", depth)
        _write_image(frame_dir / f"k{k}.person_mask.{mask_ext}", _box_mask(BEHAVE_SIZE, pbox))
        _write_image(frame_dir / f"k{k}.obj_rend_mask.{mask_ext}", _box_mask(BEHAVE_SIZE, obox))
    x1, y1, x2, y2 = behave_object_box(1)
    _write_image(frame_dir / f"k1.obj_rend_full.{mask_ext}", _box_mask(BEHAVE_SIZE, (x1, y1 - 96, x2, y2)))

    fit_dir = frame_dir / "person" / "fit02"
    trans = BEHAVE_SMPLH_TRANS.get(frame, BEHAVE_SMPLH_TRANS["t0003.000"])
    smplh = {
        "pose": behave_smplh_pose(frame),
        "betas": BEHAVE_SMPLH_BETAS.astype(np.float32),
        "trans": trans.astype(np.float32),
        "note": "extra keys must be ignored",
    }
    _pickle(fit_dir / "person_fit.pkl", smplh)
    vertices, faces = _placeholder_body(6890, 13776, trans, seed=3)
    write_ply(fit_dir / "person_fit.ply", vertices, faces)

    _mkdir(frame_dir / objdir)
    if not with_object_fit:
        return
    angle, obj_trans = BEHAVE_OBJECT_FITS.get(frame, BEHAVE_OBJECT_FITS["t0003.000"])
    obj_fit_dir = frame_dir / objdir / "fit01"
    _pickle(
        obj_fit_dir / f"{objdir}_fit.pkl",
        {"angle": angle.astype(np.float64), "trans": obj_trans.astype(np.float64)},
    )
    template = behave_template(obj)
    centred = np.asarray(template.vertices) - np.asarray(template.vertices).mean(axis=0)
    write_ply(obj_fit_dir / f"{objdir}_fit.ply", _pose_vertices(centred, angle, obj_trans), template.faces)


def _behave_30fps(root: Path, *, mismatch: bool) -> None:
    frames = np.array(BEHAVE_FRAMES_30FPS)
    param_dir = _mkdir(root / "behave-30fps-params-v1" / BEHAVE_SEQUENCE)
    poses = np.stack([behave_smplh_pose("t0003.000"), behave_smplh_pose("t0003.000")])
    poses[1, 3] += 0.01
    np.savez(
        param_dir / "smpl_fit_all.npz",
        poses=poses,
        betas=np.tile(BEHAVE_SMPLH_BETAS.astype(np.float32), (2, 1)),
        trans=np.stack([BEHAVE_SMPLH_TRANS["t0003.000"], BEHAVE_SMPLH_TRANS["t0003.000"] + 0.001]).astype(
            np.float32
        ),
        frame_times=frames,
        save_name=np.array("fit03"),
    )
    angles = np.stack([BEHAVE_OBJECT_FITS["t0003.000"][0], BEHAVE_OBJECT_FITS["t0003.000"][0] + 0.002])
    trans = np.stack([BEHAVE_OBJECT_FITS["t0003.000"][1], BEHAVE_OBJECT_FITS["t0003.000"][1] + 0.001])
    rows = slice(1, 2) if mismatch else slice(0, 2)  # mismatch: only the second frame has an object fit
    np.savez(
        param_dir / "object_fit_all.npz",
        angles=angles[rows],
        trans=trans[rows],
        frame_times=frames[rows],
        save_name=np.array("fit01-smooth"),
    )
    raw_dir = root / "raw_images" / BEHAVE_SEQUENCE
    _behave_info(raw_dir, "chairwood", kinects=True)
    for frame in BEHAVE_FRAMES_30FPS:
        for k in range(4):
            boxes = [behave_person_box(k), behave_object_box(k)]
            _write_image(raw_dir / frame / f"k{k}.color.jpg", _colour(BEHAVE_SIZE, boxes, 10))


def _behave_stackflow(root: Path, seq: str, frame: str) -> None:
    rng = np.random.default_rng(5)
    for k in range(4):
        keypoints = []
        for j in range(25):
            keypoints += [900.0 + 10 * j + k, 500.0 + 30 * j, 0.25 + 0.025 * j]
        people = (
            [] if k == 3 else [{"person_id": [-1], "pose_keypoints_2d": keypoints, "face_keypoints_2d": []}]
        )
        _json(
            root / "openpose" / seq / frame / f"k{k}.color_keypoints.json", {"version": 1.3, "people": people}
        )
        x1, y1, x2, y2 = behave_object_box(k)
        centre, side = ((x1 + x2 + 1) / 2, (y1 + y2 + 1) / 2), 1.5 * max(x2 - x1 + 1, y2 - y1 + 1)
        _pickle(
            root / "epro_pnp" / seq / frame / f"k{k}.obj_coor.pkl",
            _epropnp_record(centre, side, rng, pose_opt=k != 0),
        )
        coor_dir = root / "object_coor_maps" / seq / frame
        half = (x1 // 2, y1 // 2, x2 // 2, y2 // 2)
        _write_image(coor_dir / f"k{k}.mask_full.jpg", _box_mask((1024, 768), half))
        h, w = half[3] - half[1], half[2] - half[0]
        coor = {
            "u": half[1],
            "l": half[0],
            "h": h,
            "w": w,
            "coor": rng.uniform(-0.2, 0.2, (h, w, 3)).astype(np.float32),
        }
        _pickle(coor_dir / f"k{k}.obj_coor.pkl", {} if k == 3 else coor)


def write_behave_fixture(root: Path, *, variants: set[str] | frozenset[str] = frozenset()) -> Path:
    """Write a BEHAVE root at ``root`` (docs/datasets.md §5.1; one sequence, 2 frames, 4 Kinects) and return it.

    ``variants`` ⊆ :data:`BEHAVE_VARIANTS` adds the robustness cases of §5.1.8 and the add-ons of §5.2/§5.4.
    """
    variants = _check_variants(variants, BEHAVE_VARIANTS)
    root = _mkdir(Path(root))
    mask_ext = "png" if "png_masks" in variants else "jpg"
    test = [BEHAVE_SEQUENCE]
    if "sports_ball" in variants:
        test.append(BEHAVE_BALL_SEQUENCE)
    if "absent_sequence" in variants:
        test.append(BEHAVE_ABSENT_SEQUENCE)
    _json(root / "split.json", {"train": [], "test": test})
    _behave_calibs(root)
    _behave_objects(root)

    seq_dir = _mkdir(root / "sequences" / BEHAVE_SEQUENCE)
    _behave_info(seq_dir, "chairwood", kinects="no_kinects" not in variants)
    if "stray_file" in variants:
        (seq_dir / "notes.txt").write_text("a stray file a reader must ignore\n")
    objdir = "chairwood" if "raw_object_folder" in variants else "chair"
    for i, frame in enumerate(BEHAVE_FRAMES):
        with_fit = not ("missing_fit" in variants and i == 1)
        _behave_frame(
            root, BEHAVE_SEQUENCE, frame, "chairwood", objdir, mask_ext=mask_ext, with_object_fit=with_fit
        )
    if "sports_ball" in variants:
        ball_dir = _mkdir(root / "sequences" / BEHAVE_BALL_SEQUENCE)
        _behave_info(ball_dir, "basketball", kinects=True)
        _behave_frame(
            root,
            BEHAVE_BALL_SEQUENCE,
            BEHAVE_FRAMES[0],
            "basketball",
            "sports ball",
            mask_ext=mask_ext,
            with_object_fit=True,
        )
    if "30fps" in variants or "30fps_mismatch" in variants:
        _behave_30fps(root, mismatch="30fps_mismatch" in variants)
    if "stackflow" in variants:
        _behave_stackflow(root, BEHAVE_SEQUENCE, BEHAVE_FRAMES[0])
    return root


# ---------------------------------------------------------------------------------------------------------
# BEHAVE-Ext: the 30 fps version as StackFLOW lays it out (docs/datasets.md §1.12, §3)

BEHAVE_EXT_FRAMES: dict[str, tuple[str, ...]] = {  # raw_images/<sequence>/<frame>: the extracted video frames
    "Date03_Sub03_chairwood_sit": ("t0003.000", "t0003.033", "t0003.067"),
    "Date03_Sub04_boxtiny": ("t0003.000", "t0004.000"),  # with its second part's frames
    "Date06_Sub07_backpack_back": ("t0003.000", "t0003.033"),  # a female subject (Sub07), Date06's cameras
}
BEHAVE_EXT_OBJECTS = {"Date03_Sub03_chairwood_sit": "chairwood", "Date03_Sub04_boxtiny": "boxtiny",
                      "Date06_Sub07_backpack_back": "backpack"}  # fmt: skip
# behave-30fps-params-v1/<folder>: (the SMPL npz's frame_times, the object npz's)
BEHAVE_EXT_PARAMS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "Date03_Sub03_chairwood_sit": (("t0003.000", "t0003.067"),) * 2,  # t0003.033: a frame without parameters
    "Date03_Sub04_boxtiny": (("t0003.000",),) * 2,
    "Date03_Sub04_boxtiny_part2": (("t0004.000",),) * 2,  # the second part, merged into its parent
    # the SMPL file one row longer than the object file (as two v1 sequences are): joined on frame_times
    "Date06_Sub07_backpack_back": (("t0003.000", "t0003.033", "t0003.067"), ("t0003.000", "t0003.033")),
}
BEHAVE_EXT_KEYFRAMES = (  # behave-split-30fps-keyframes.pkl['test']
    "Date03_Sub03_chairwood_sit/t0003.000/k1.color.jpg",
    "Date03_Sub03_chairwood_sit/t0003.033/k1.color.jpg",  # no parameters: listed with the reason
    "Date03_Sub03_chairwood_sit/t0003.067/k0.color.jpg",  # no OpenPose files were made for it
    "Date03_Sub04_boxtiny_part2/t0004.000/k1.color.jpg",  # a second part: read as Date03_Sub04_boxtiny
    "Date06_Sub07_backpack_back/t0003.033/k2.color.jpg",
    "Date06_Sub07_backpack_back/t0003.033/k3.color.jpg",  # the same frame on another Kinect: another sample
    "Date06_Sub07_backpack_back/t0003.033/k3.color.jpg",  # an image listed twice: one sample
)
BEHAVE_EXT_NO_OPENPOSE = ("Date03_Sub03_chairwood_sit", "t0003.067")
BEHAVE_EXT_FEMALE_BETAS = np.array([-0.62, 0.35, -0.21, 0.44, 0.18, -0.05, 0.27, -0.33, 0.09, 0.12])


def behave_ext_fit(sequence: str, frame: str) -> dict[str, np.ndarray]:
    """The world-frame parameters the fixture writes for a frame of a (merged) sequence: ``pose`` (156,)
    float32, ``betas`` (10,) float32, ``trans`` (3,) float32 (SMPL-H), ``angle`` (3,), ``obj_trans`` (3,)
    float64 (the centred template's pose). Real-like values (docs/datasets.md §5.1) moved a little per frame."""
    step = round((float(frame[1:]) - 3.0) * 30)  # frames since the video's first, 3.0 s
    pose = behave_smplh_pose("t0003.000").copy()
    pose[3:6] += np.float32(0.02 * step)
    pose[66] = np.float32(0.05 + 0.01 * step)
    female = BEHAVE_EXT_OBJECTS[sequence] == "backpack"
    angle, obj_trans = BEHAVE_OBJECT_FITS["t0003.000"]
    return {
        "pose": pose,
        "betas": (BEHAVE_EXT_FEMALE_BETAS if female else BEHAVE_SMPLH_BETAS).astype(np.float32),
        "trans": (BEHAVE_SMPLH_TRANS["t0003.000"] + [0.004 * step, 0.0, 0.002 * step]).astype(np.float32),
        "angle": angle + 0.01 * step,
        "obj_trans": obj_trans + np.array([0.003 * step, 0.0, -0.002 * step]),
    }


def _behave_ext_params(root: Path) -> None:
    for folder, (smpl_frames, obj_frames) in BEHAVE_EXT_PARAMS.items():
        parent = folder.removesuffix("_part2")
        smpl = [behave_ext_fit(parent, f) for f in smpl_frames]
        obj = [behave_ext_fit(parent, f) for f in obj_frames]
        out = _mkdir(root / "behave-30fps-params-v1" / folder)
        np.savez(
            out / "smpl_fit_all.npz", poses=np.stack([f["pose"] for f in smpl]),
            betas=np.stack([f["betas"] for f in smpl]), trans=np.stack([f["trans"] for f in smpl]),
            frame_times=np.array(smpl_frames), save_name=np.array("fit03"),
        )  # fmt: skip
        np.savez(
            out / "object_fit_all.npz", angles=np.stack([f["angle"] for f in obj]),
            trans=np.stack([f["obj_trans"] for f in obj]), frame_times=np.array(obj_frames),
            save_name=np.array("fit01-smooth"),
        )  # fmt: skip


def behave_ext_fitted(sequence: str) -> set[str]:
    """The frames of a (merged) sequence that both npz files of one of its folders list."""
    fitted = set()
    for folder, (smpl_frames, obj_frames) in BEHAVE_EXT_PARAMS.items():
        if folder.removesuffix("_part2") == sequence:
            fitted |= set(smpl_frames) & set(obj_frames)
    return fitted


def _behave_ext_derived(root: Path, seq: str, frame: str, k: int, rng: np.random.Generator) -> None:
    """StackFLOW's files for one (frame, Kinect): person mask, half-resolution un-occluded mask and coordinate
    map, OpenPose JSON (unless :data:`BEHAVE_EXT_NO_OPENPOSE`) and EPro-PnP pickle."""
    pbox, (x1, y1, x2, y2) = behave_person_box(k), behave_object_box(k)
    rel = Path(seq, frame)
    _write_image(root / "person_mask" / rel / f"k{k}.person_mask.jpg", _box_mask(BEHAVE_SIZE, pbox))
    half = (x1 // 2, y1 // 2, x2 // 2, y2 // 2)
    coor_dir = root / "object_coor_maps_extend" / rel
    _write_image(coor_dir / f"k{k}.mask_full.jpg", _box_mask((1024, 768), half))
    h, w = half[3] - half[1], half[2] - half[0]
    coor = rng.uniform(-0.2, 0.2, (h, w, 3)).astype(np.float32)
    _pickle(coor_dir / f"k{k}.obj_coor.pkl", {"u": half[1], "l": half[0], "h": h, "w": w, "coor": coor})
    centre, side = ((x1 + x2 + 1) / 2, (y1 + y2 + 1) / 2), 1.5 * max(x2 - x1 + 1, y2 - y1 + 1)
    _pickle(
        root / "epro_pnp_extend" / rel / f"k{k}.obj_coor.pkl",
        _epropnp_record(centre, side, rng, pose_opt=True),
    )
    if (seq, frame) != BEHAVE_EXT_NO_OPENPOSE:
        keypoints = [v for j in range(25) for v in (900.0 + 10 * j + k, 500.0 + 30 * j, 0.25 + 0.025 * j)]
        person = {"person_id": [-1], "pose_keypoints_2d": keypoints, "face_keypoints_2d": []}
        _json(
            root / "openpose_extend" / rel / f"k{k}.color_keypoints.json",
            {"version": 1.3, "people": [person]},
        )


def write_behave_ext_fixture(root: Path) -> Path:
    """Write a BEHAVE-Ext root at ``root`` and return it: calibration and templates as :func:`write_behave_fixture`,
    the frames of :data:`BEHAVE_EXT_FRAMES` under ``raw_images/`` (each sequence with its ``info.json``; images
    shaded per frame, so that network inputs differ), the npz pairs of :data:`BEHAVE_EXT_PARAMS`, the keyframe
    pickle of :data:`BEHAVE_EXT_KEYFRAMES`, and StackFLOW's derived files for every fitted frame and Kinect.
    Masks are the rectangles of :func:`behave_person_box` and :func:`behave_object_box` (the un-occluded one
    at half resolution)."""
    root = _mkdir(Path(root))
    _json(root / "split.json", {"train": [], "test": list(BEHAVE_EXT_FRAMES)})
    _behave_calibs(root)
    _mkdir(root / "calibs" / "Date06" / "background")
    _behave_objects(root)
    _behave_ext_params(root)
    _pickle(root / "behave-split-30fps-keyframes.pkl", {"train": [], "test": list(BEHAVE_EXT_KEYFRAMES)})
    rng = np.random.default_rng(13)
    shade = 0
    for seq, frames in BEHAVE_EXT_FRAMES.items():
        date, subject = int(seq[4:6]), int(seq[10:12])  # Date<DD>_Sub<SS>_…
        seq_dir = root / "raw_images" / seq
        gender = "female" if subject >= 6 else "male"  # Sub06–Sub08 are female (docs/datasets.md §1.2)
        _behave_info(seq_dir, BEHAVE_EXT_OBJECTS[seq], kinects=True, date=date, gender=gender)
        for frame in frames:
            shade += 9
            for k in range(4):
                boxes = [behave_person_box(k), behave_object_box(k)]
                _write_image(seq_dir / frame / f"k{k}.color.jpg", _colour(BEHAVE_SIZE, boxes, shade))
                if frame in behave_ext_fitted(seq):
                    _behave_ext_derived(root, seq, frame, k, rng)
    return root


# ---------------------------------------------------------------------------------------------------------
# InterCap


def _intercap_calibration(root: Path) -> None:
    for name, cameras in INTERCAP_CALIBRATION.items():
        for cam, (f, c, R, T) in cameras.items():
            K = [[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]]
            view = np.eye(3, 4).tolist()
            calib = {
                "c": list(c),
                "f": list(f),
                "k": [0.0] * 8,
                "camera_mtx": K,
                "view_mtx": view,
                "R": list(R),
                "T": list(T),
            }
            _json(
                root / "Data" / f"calibration_{name}" / ("Color.json" if cam == 1 else f"Color_{cam}.json"),
                calib,
            )


def _intercap_res_1() -> list[dict]:
    frames = []
    for i in range(len(INTERCAP_FRAMES)):
        body = np.zeros((1, 63), dtype=np.float32)
        body[0, :6] = (0.1 * (i + 1), 0.02, -0.03, -0.05, 0.01, 0.02)
        frames.append(
            {
                "camera_rotation": np.eye(3, dtype=np.float32)[None],
                "camera_translation": np.zeros((1, 3), dtype=np.float32),
                "betas": INTERCAP_BETAS,
                "global_orient": INTERCAP_GLOBAL_ORIENT[i : i + 1],
                "transl": INTERCAP_TRANSL[i : i + 1],
                "body_pose": body,
                "left_hand_pose": np.full((1, 12), 0.1 * (i + 1), dtype=np.float32),
                "right_hand_pose": np.full((1, 12), -0.1, dtype=np.float32),
                "jaw_pose": np.array([[0.05, 0.0, 0.0]], dtype=np.float32),
                "leye_pose": np.zeros((1, 3), dtype=np.float32),
                "reye_pose": np.zeros((1, 3), dtype=np.float32),
                "expression": np.zeros((1, 10), dtype=np.float32),
                "pose_embedding": np.zeros((1, 32), dtype=np.float32),
            }
        )
    return frames


def intercap_res2_transl() -> np.ndarray:
    """(2, 3) ``transl`` of the second stage written by variant ``res2_smplx`` (differs from res_1)."""
    return INTERCAP_TRANSL + np.float32(0.01)


def write_intercap_fixture(root: Path, *, variants: set[str] | frozenset[str] = frozenset()) -> Path:
    """Write an InterCap root at ``root`` (docs/datasets.md §5.3; sequence 01_01_0, 2 frames, 6 cameras).

    ``variants`` ⊆ :data:`INTERCAP_VARIANTS` (container variants of ``res_2``/``res.pkl``, StackFLOW files:
    ``stackflow`` writes camera 1's person and amodal masks, coordinate maps and EPro-PnP pickles of both
    frames, and the OpenPose file of the first).
    """
    variants = _check_variants(variants, INTERCAP_VARIANTS)
    root = _mkdir(Path(root))
    seq_parts = ("01", "01", "Seg_0")
    for cam in range(1, 7):
        for frame in INTERCAP_FRAMES:
            path = Path(root, "RGBD_Images", *seq_parts, f"Frames_Cam{cam}", "color", f"{frame}.jpg")
            _write_image(path, _colour(INTERCAP_SIZE, [INTERCAP_PERSON_BOX], 10 * cam))
    _intercap_calibration(root)
    for obj_id in INTERCAP_OBJECT_IDS:
        mesh = intercap_template(obj_id)
        write_ply(root / "objs" / f"{obj_id}.ply", mesh.vertices, mesh.faces, double=False)

    res_dir = _mkdir(Path(root, "Res", *seq_parts))
    res_1 = _intercap_res_1()
    if "res_lists" in variants:
        res_2 = {
            "ob_pose": [p[None] for p in INTERCAP_OB_POSE],
            "ob_trans": [t[None] for t in INTERCAP_OB_TRANS],
        }
    else:
        res_2 = {"ob_pose": INTERCAP_OB_POSE, "ob_trans": INTERCAP_OB_TRANS}
    if "res2_smplx" in variants:
        res_2 |= {
            "global_orient": INTERCAP_GLOBAL_ORIENT,
            "transl": intercap_res2_transl(),
            "body_pose": np.concatenate([f["body_pose"] for f in res_1]),
            "betas": INTERCAP_BETAS,
        }
    if "res_pkl" in variants:
        batched = {k: np.concatenate([f[k] for f in res_1]) for k in res_1[0] if not k.startswith("camera")}
        _pickle(res_dir / "res.pkl", batched | {"ob_pose": INTERCAP_OB_POSE, "ob_trans": INTERCAP_OB_TRANS})
    else:
        _pickle(res_dir / "res_1.pkl", res_1, protocol=2)  # PROX wrote protocol 2
        _pickle(res_dir / "res_2.pkl", res_2, protocol=2)
    template = intercap_template("01")
    for i, frame in enumerate(INTERCAP_FRAMES):
        body_v, body_f = _placeholder_body(10475, 20908, INTERCAP_TRANSL[i].astype(np.float64), seed=9)
        write_ply(res_dir / "Mesh" / f"{frame}_second.ply", body_v, body_f)
        posed = _pose_vertices(
            np.asarray(template.vertices), INTERCAP_OB_POSE[i], INTERCAP_OB_TRANS[i].astype(np.float64)
        )
        write_ply(res_dir / "Mesh" / f"{frame}_second_obj.ply", posed, template.faces)

    if "stackflow" in variants:
        rng = np.random.default_rng(11)
        for frame in INTERCAP_FRAMES:
            cam_dir = ("Frames_Cam1",)
            _write_image(
                Path(root, "mask", *seq_parts, *cam_dir, "mask", f"{frame}_person.jpg"),
                _box_mask(INTERCAP_SIZE, INTERCAP_PERSON_BOX),
            )
            coor_dir = Path(root, "object_coor_maps", *seq_parts, *cam_dir)
            _write_image(
                coor_dir / "obj_full_mask" / f"{frame}.jpg", _box_mask((960, 540), (400, 300, 520, 420))
            )
            coor = {
                "u": 300,
                "l": 400,
                "h": 120,
                "w": 120,
                "coor": rng.uniform(-0.1, 0.1, (120, 120, 3)).astype(np.float32),
            }
            _pickle(coor_dir / "obj_coor" / f"{frame}.pkl", coor)
            record = _epropnp_record((920.0, 720.0), 360.0, rng, pose_opt=True)
            _pickle(Path(root, "epro_pnp", *seq_parts, *cam_dir, "obj_coor", f"{frame}.pkl"), record)
            if frame == INTERCAP_FRAMES[0]:  # OpenPose for the first frame only: the second lacks its file
                keypoints = [v for j in range(25) for v in (800.0 + 10 * j, 250.0 + 28 * j, 0.3 + 0.02 * j)]
                person = {"person_id": [-1], "pose_keypoints_2d": keypoints, "face_keypoints_2d": []}
                _json(
                    Path(root, "openpose", *seq_parts, *cam_dir, "color", f"{frame}_keypoints.json"),
                    {"version": 1.3, "people": [person]},
                )
    return root


# ---------------------------------------------------------------------------------------------------------
# Python-2 pickle (for the safe unpickler's latin1 fallback)


def python2_numpy_pickle(array: np.ndarray) -> bytes:
    """Protocol-0 bytes of ``array`` exactly as Python 2 + NumPy 1.x wrote them: the buffer is a Python-2
    ``str`` (``S'...'`` opcode), which Python 3 can only decode with ``encoding='latin1'``.

    Only little-endian float64 / int64 / uint8 arrays, C order.
    """
    codes = {np.dtype("<f8"): "f8", np.dtype("<i8"): "i8", np.dtype("u1"): "u1"}
    array = np.ascontiguousarray(array)
    if array.dtype not in codes:
        raise ValueError(f"unsupported dtype {array.dtype}")
    order = "|" if array.dtype.itemsize == 1 else "<"

    def py2_str(data: bytes) -> str:
        # Python 2 repr of a byte string: printable ASCII as is, the rest \xNN, single-quoted.
        out = []
        for b in data:
            ch = chr(b)
            if ch in "\\'":
                out.append("\\" + ch)
            elif 32 <= b < 127:
                out.append(ch)
            else:
                out.append(f"\\x{b:02x}")
        return "S'" + "".join(out) + "'\n"

    shape = "".join(f"I{n}\n" for n in array.shape)
    text = (
        "cnumpy.core.multiarray\n_reconstruct\np0\n(cnumpy\nndarray\np1\n(I0\ntp2\nS'b'\np3\ntp4\nRp5\n"
        f"(I1\n({shape}tp6\ncnumpy\ndtype\np7\n(S'{codes[array.dtype]}'\np8\nI0\nI1\ntp9\nRp10\n"
        f"(I3\nS'{order}'\np11\nNNNI-1\nI-1\nI0\ntp12\nbI00\n"
    )
    return text.encode("ascii") + py2_str(array.tobytes()).encode("ascii") + b"p13\ntp14\nb."
