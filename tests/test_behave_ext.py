"""BEHAVE-Ext, the 30 fps test keyframes (hoi/datasets/behave_ext.py, train/eval/behave_ext_test.py), on a root
written in the exact layout StackFLOW expects (tests/dataset_fixtures.py ``write_behave_ext_fixture``): what the
split lists and why, the ground truth against the body model and the template posed here from the fixture's own
numbers, the visible ratio against pixels counted by hand, the GT as a prediction at the sampling floor and a
5 cm shift against brute force, and ``invoke evaluate --data behave-ext:ROOT`` end to end with its resume."""

from __future__ import annotations

import json
import pickle
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh
from dataset_fixtures import (
    BEHAVE_EXT_KEYFRAMES,
    BEHAVE_EXT_PARAMS,
    BEHAVE_TEMPLATE_FILE,
    behave_ext_fit,
    behave_extrinsics,
    behave_intrinsics,
)
from eval_fixtures import assert_at_sampling_floor, behave_ext_setup, save_run_checkpoint
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from hoi.body import build_body_model
from hoi.datasets.behave_ext import read_keyframes
from hoi.datasets.masks import read_mask
from hoi.io import UnsafePickleError
from hoi.metrics import sample_surface
from train.eval.behave_ext_test import behave_ext_test_set
from train.eval.evaluate import EvalConfig, _chamfer, evaluate, evaluate_main
from train.eval.results import SAMPLES_FILE, SUMMARY_FILE

CHAIR, BOX, BACKPACK = "3_3_chairwood_sit", "3_4_boxtiny_none", "6_7_backpack_back"
# what the fixture's keyframes give, written out by hand: the listed images (frame, Kinect) that have parameters
EVALUABLE = [f"{CHAIR}_003.000_1", f"{CHAIR}_003.067_0", f"{BOX}_004.000_1", f"{BACKPACK}_003.033_2",
             f"{BACKPACK}_003.033_3"]  # fmt: skip
NO_PARAMETERS = [f"{CHAIR}_003.033_1"]  # a video frame the npz files do not list
NO_OPENPOSE = [f"{CHAIR}_003.067_0"]  # the frame the fixture has no OpenPose files for
SEQUENCES = {
    CHAIR: "Date03_Sub03_chairwood_sit",
    BOX: "Date03_Sub04_boxtiny",
    BACKPACK: "Date06_Sub07_backpack_back",
}


@pytest.fixture(scope="module")
def ext(tmp_path_factory):
    return behave_ext_setup(tmp_path_factory.mktemp("ext"))


def _cfg(ext, **kw) -> EvalConfig:
    base = dict(recipe="none", observations="real", crop_size=64, chamfer_samples=1500, batch_size=4,
                body_model_dir=str(ext["models"]))  # fmt: skip
    return EvalConfig(**{**base, **kw})


def _parts(sid: str) -> tuple[str, str, int]:
    """(sequence, frame folder, Kinect) of a sample id, by hand (no reader involved)."""
    prefix, stamp, k = sid.rsplit("_", 2)
    return SEQUENCES[prefix], f"t0{stamp}", int(k)


def _camera(sequence: str, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(R_k, t_k) camera k → world of the sequence's date, as the fixture wrote config.json."""
    return behave_extrinsics(int(sequence[4:6]), k)


def _independent_gt(ext, sid: str, bodies: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(body vertices, object vertices, R, t of the object) in Kinect k's frame, posed here from the numbers the
    fixture wrote: the SMPL-H of the subject's gender with the npz row's pose, betas and ``trans`` (added after
    posing) in the world, the template centred on its vertex mean under the row's pose; then x_k = R_kᵀ (x − t_k)."""
    sequence, frame, k = _parts(sid)
    fit = behave_ext_fit(sequence, frame)
    body = bodies["female" if "Sub07" in sequence else "male"]
    pose = Rotation.from_rotvec(fit["pose"].reshape(52, 3)[:22].astype(np.float64)).as_matrix()
    f = lambda a: torch.tensor(np.asarray(a, dtype=np.float64)[None], dtype=body.dtype)  # noqa: E731
    with torch.no_grad():
        world = body(f(pose), f(fit["betas"]), f(fit["trans"])).vertices[0].double().numpy()
    name = sequence.split("_")[2]
    mesh = trimesh.load(ext["root"] / "objects" / name / BEHAVE_TEMPLATE_FILE[name], process=False)
    centred = np.asarray(mesh.vertices) - np.asarray(mesh.vertices).mean(axis=0)
    R_obj = Rotation.from_rotvec(fit["angle"]).as_matrix()
    R_k, t_k = _camera(sequence, k)
    R, t = R_k.T @ R_obj, R_k.T @ (fit["obj_trans"] - t_k)
    return (world - t_k) @ R_k, centred @ R.T + t, R, t


def test_the_split_is_each_listed_keyframe_image_and_lists_what_it_lacks(ext):
    """Every image (sequence, frame, Kinect) the keyframe pickle names, as StackFLOW's frame evaluation takes
    them, in sequence, frame and Kinect order: the second part of a split sequence under its parent's name, a
    frame listed for two Kinects twice; a video frame without parameters and a frame without its OpenPose files listed with the reason. Each
    annotation is the fixture's npz row in the world frame with the Kinect's calibration of the sequence's date,
    and the subject's gender (Sub07 female)."""
    test = behave_ext_test_set(ext["root"], _cfg(ext, recipe="paper"))
    assert list(test.entries) == [s for s in EVALUABLE if s not in NO_OPENPOSE]
    assert list(test.missing) == NO_PARAMETERS + NO_OPENPOSE
    for sid in NO_PARAMETERS:
        assert "no 30 fps parameters: t0003.033 is not in both npz files of" in test.missing[sid]
    assert all(test.missing[s] == "no keypoints file" for s in NO_OPENPOSE)
    none = behave_ext_test_set(ext["root"], _cfg(ext))  # the network mode reads no observation file
    assert list(none.entries) == EVALUABLE and list(none.missing) == NO_PARAMETERS
    for sid, e in none.entries.items():
        sequence, frame, k = _parts(sid)
        ann, fit = e.ann, behave_ext_fit(sequence, frame)
        assert (ann.sequence, ann.frame, ann.camera, ann.img_id) == (sequence, frame, k, sid)
        assert ann.gender == ("female" if sequence.startswith("Date06_Sub07") else "male")
        np.testing.assert_allclose(ann.pose.reshape(-1), fit["pose"], atol=1e-7)
        np.testing.assert_allclose(ann.betas, fit["betas"], atol=1e-7)
        np.testing.assert_allclose(ann.transl, fit["trans"], atol=1e-7)
        np.testing.assert_allclose(ann.object_R, Rotation.from_rotvec(fit["angle"]).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(ann.object_t, fit["obj_trans"], atol=1e-12)
        R_k, t_k = _camera(sequence, k)
        np.testing.assert_allclose(ann.R_wc, R_k.T, atol=1e-12)
        np.testing.assert_allclose(ann.t_wc, -R_k.T @ t_k, atol=1e-12)
        fx, fy, cx, cy = behave_intrinsics(k)
        np.testing.assert_allclose(ann.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        assert ann.image_path == ext["root"] / "raw_images" / sequence / frame / f"k{k}.color.jpg"
    # the merged frame's row (checked above) is in the second part's folder only
    assert (
        "t0004.000"
        not in BEHAVE_EXT_PARAMS["Date03_Sub04_boxtiny"][0] + BEHAVE_EXT_PARAMS["Date03_Sub04_boxtiny"][1]
    )


def test_the_ground_truth_is_the_gendered_smplh_posed_by_the_row_and_the_template_under_its_pose(ext):
    """The evaluator's GT body is the SMPL-H of the subject's gender posed by the npz row and brought into the
    Kinect's frame; posed here directly (world frame, then the extrinsics) it agrees to float32 rounding, and the
    other gender's body is centimetres away, so the gender is what was read. The GT object is the template under
    the row's pose."""
    cfg = _cfg(ext)
    test = behave_ext_test_set(ext["root"], cfg)
    bodies = {g: build_body_model("smplh", model_dir=ext["models"], gender=g) for g in ("male", "female")}
    for sid in (f"{CHAIR}_003.000_1", f"{BOX}_004.000_1", f"{BACKPACK}_003.033_2", f"{BACKPACK}_003.033_3"):
        s = test.sample(sid, None, ext["model"].object_names, cfg)
        human, obj, _, _ = _independent_gt(ext, sid, bodies)
        np.testing.assert_allclose(s.gt_human, human, atol=2e-5)
        np.testing.assert_allclose(s.gt_object, obj, atol=1e-9)
        np.testing.assert_array_equal(s.gt_human_faces, bodies["male"].faces.numpy())
        other = {"male": "female", "female": "male"}[test.entries[sid].ann.gender]
        swapped, *_ = _independent_gt(ext, sid, {"male": bodies[other], "female": bodies[other]})
        assert np.linalg.norm(swapped - human, axis=1).mean() > 0.01


def test_the_visible_ratio_is_one_minus_the_hand_counted_share_the_person_covers(ext):
    """On Kinect k the person mask is rows 400..1303 × columns 800+16k..1199+16k; the un-occluded object mask,
    at half resolution rows 448..699 × columns 448+8k..647+8k, is rows 896..1399 × columns 896+16k..1295+16k at
    full resolution: 504 × 400 pixels, of which rows 896..1303 × columns 896+16k..1199+16k, 408 × 304, lie behind
    the person. The visible object the post-optimisation sees is the rest of the un-occluded mask."""
    want = 1 - (408 * 304) / (504 * 400)
    cfg = _cfg(ext)
    test = behave_ext_test_set(ext["root"], cfg)
    for sid in test.sample_ids():
        s, e = test.sample(sid, None, ext["model"].object_names, cfg), test.entries[sid]
        assert s.visible_ratio == pytest.approx(want, abs=1e-12), sid
        k = e.ann.camera
        visible = np.zeros((1536, 2048), bool)
        visible[1304:1400, 896 + 16 * k : 1296 + 16 * k] = True  # below the person
        visible[896:1304, 1200 + 16 * k : 1296 + 16 * k] = True  # right of the person
        assert visible.sum() == 504 * 400 - 408 * 304
        np.testing.assert_array_equal(s.observations.object_mask[0].numpy() > 0.5, visible)
        assert (
            e.person == ext["root"] / "person_mask" / e.ann.sequence / e.ann.frame / f"k{k}.person_mask.jpg"
        )
        assert read_mask(e.full).shape == (768, 1024)


class _Predict(torch.nn.Module):
    """Predicts the given (body vertices, R_obj, t_obj) of each sample, looked up by its crop centre and image
    sum (the fixture shades every frame differently)."""

    def __init__(self, model, by_input):
        super().__init__()
        self.body, self.object_names, self.by_input = model.body, model.object_names, by_input

    @staticmethod
    def key(inputs, i=None) -> tuple:
        pick = (lambda v: v[i]) if i is not None else (lambda v: v)
        return (*pick(inputs["box_center"]).tolist(), round(float(pick(inputs["image"]).sum()), 2))

    def predict(self, batch):
        rows = [self.by_input[self.key(batch, i)] for i in range(len(batch["box_center"]))]
        f = lambda a: torch.tensor(np.stack(a), dtype=torch.float32)  # noqa: E731
        return {
            "vertices": f([r[0] for r in rows]),
            "R_obj": f([r[1] for r in rows]),
            "t_obj": f([r[2] for r in rows]),
        }


def test_the_gt_as_prediction_is_at_the_sampling_floor_and_a_5cm_shift_scores_the_brute_force_chamfer(
    ext, tmp_path
):
    """The ground truth posed independently (as in the test above), given as the prediction, scores each
    sample's sampling floor (to 0.1 mm), for both genders; the object moved by 5 cm scores what the dense
    brute-force Chamfer of the same surface samples gives."""
    cfg = _cfg(ext, chamfer_samples=10_000)
    test = behave_ext_test_set(ext["root"], cfg)
    samples = list(test.samples(ext["model"].object_names, cfg))
    bodies = {g: build_body_model("smplh", model_dir=ext["models"], gender=g) for g in ("male", "female")}
    by_input = {}
    for s in samples:
        human, _, R, t = _independent_gt(ext, s.sample_id, bodies)
        by_input[_Predict.key(s.inputs)] = (human, R, t)
    assert len(by_input) == len(samples) == 5  # every input tells its sample apart
    summary = evaluate(_Predict(ext["model"], by_input), None, cfg, samples=samples, out=tmp_path / "gt")
    rows = [json.loads(x) for x in (tmp_path / "gt" / SAMPLES_FILE).read_text().splitlines()]
    assert summary["samples"] == 5 and [r["sample_id"] for r in rows] == EVALUABLE
    faces = ext["body"].faces.numpy()
    assert_at_sampling_floor(rows, samples, faces, cfg)
    s = next(x for x in samples if x.sample_id.startswith(BACKPACK))
    human, _, R, t = _independent_gt(ext, s.sample_id, bodies)
    moved = s.object_vertices @ R.T + t + np.array([0.05, 0.0, 0.0])
    got = _chamfer(human, moved, s, faces, replace(cfg, chamfer_samples=800))["none"]["object"]
    a = sample_surface(moved, s.object_faces, 800, 7 + 2)
    g = sample_surface(s.gt_object, s.object_faces, 800, 7 + 3)
    d = cdist(a, g)
    assert got == pytest.approx(100 * (d.min(axis=1).mean() + d.min(axis=0).mean()), rel=1e-9)
    assert 4.0 < got < 11.0  # a 5 cm shift: between one and two shifts' worth of directional means


def _checkpoint(ext, tmp_path):
    from train.fit.run import TrainRunConfig

    run_cfg = TrainRunConfig(
        model=ext["tiny"], latent=ext["latent"], body="smplh", body_model_dir=ext["models"]
    )
    run_cfg = replace(run_cfg, data=replace(run_cfg.data, crop=replace(run_cfg.data.crop, size=64)))
    return save_run_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt", ext["model"], run_cfg)


def test_invoke_evaluate_behave_ext_runs_resumes_and_refuses_what_it_cannot_do(ext, tmp_path):
    """`invoke evaluate --data behave-ext:ROOT`: real observations by default, the ground-truth SMPL-H from the
    run's body_model_dir; the paper recipe runs both observation terms on the keyframes with every file (the
    four here) and lists the others; the network mode needs no derived file; a killed run resumes;
    another keyframe pickle by --split-file; a folder without the female SMPL-H, or another keyframe list into
    the same output, is refused before anything is written."""
    ckpt = _checkpoint(ext, tmp_path)
    root = ext["root"]
    summary = evaluate_main(ckpt, f"behave-ext:{root}", recipe="paper", overrides=["stages=1", "steps=2"],
                            out=tmp_path / "paper", batch_size=4)  # fmt: skip
    assert summary["observations"] == "real" and summary["samples"] == 4 and summary["missing"]["count"] == 2
    assert summary["postopt_terms"][:3] == ["offset", "keypoints", "coor"]
    assert set(json.loads((tmp_path / "paper" / SUMMARY_FILE).read_text())["missing"]["samples"]) == set(
        NO_PARAMETERS + NO_OPENPOSE
    )
    out = tmp_path / "none"
    summary = evaluate_main(ckpt, f"behave-ext:{root}", recipe="none", out=out, batch_size=4)
    assert summary["samples"] == 5 and summary["missing"]["count"] == 1
    assert (out / "report.html").is_file()
    lines = (out / SAMPLES_FILE).read_text().splitlines()
    (out / SAMPLES_FILE).write_text("\n".join(lines[:3]) + "\n" + lines[3][:25])  # killed mid-write
    again = evaluate_main(ckpt, f"behave-ext:{root}", recipe="none", out=out, batch_size=4)
    resumed = (out / SAMPLES_FILE).read_text().splitlines()
    assert again["samples"] == 5 and resumed[:3] == lines[:3] and len(resumed) == 5
    assert [json.loads(x)["sample_id"] for x in resumed] == EVALUABLE
    # --split-file: another keyframe pickle (the female subject's frame only)
    (tmp_path / "keyframes.pkl").write_bytes(pickle.dumps({"test": [BEHAVE_EXT_KEYFRAMES[4]]}))
    one = evaluate_main(ckpt, f"behave-ext:{root}", recipe="none", out=tmp_path / "one",
                        split_file=tmp_path / "keyframes.pkl", limit=1)  # fmt: skip
    assert one["samples"] == 1 and one["missing"]["count"] == 0
    assert [
        json.loads(x)["sample_id"] for x in (tmp_path / "one" / SAMPLES_FILE).read_text().splitlines()
    ] == [f"{BACKPACK}_003.033_2"]
    # the ground truth needs both genders' SMPL-H: a folder with the male one only is named, nothing written
    male_only = tmp_path / "male_only" / "smplh"
    male_only.mkdir(parents=True)
    shutil.copy(ext["models"] / "smplh" / "SMPLH_MALE.npz", male_only)
    with pytest.raises(FileNotFoundError, match="SMPLH_FEMALE.npz not found"):
        evaluate_main(
            ckpt, f"behave-ext:{root}", recipe="none", out=tmp_path / "nf", body_model_dir=male_only.parent
        )
    assert not (tmp_path / "nf").exists()
    # another keyframe list into the same folder would mix two evaluations: refused, naming what differs
    with pytest.raises(ValueError, match=r"other settings \(split_file differ"):
        evaluate_main(ckpt, f"behave-ext:{root}", recipe="none", out=out, batch_size=4,
                      split_file=tmp_path / "keyframes.pkl")  # fmt: skip


@pytest.mark.parametrize(
    "content, names",
    [
        ([1, 2], "expected a dict with 'train' and 'test' lists, got list"),
        ({"train": []}, "field 'test' is missing (keys: ['train'])"),
        ({"test": "Date03_Sub03_chairwood_sit/t0003.000/k1.color.jpg"}, "field 'test' is a str"),
        ({"test": []}, "field 'test' is empty"),
        ({"test": [BEHAVE_EXT_KEYFRAMES[0], 7]}, "field 'test' entry 1 is a int"),
        (
            {"test": ["Date03_Sub03_chairwood_sit/t0003.000"]},
            "field 'test' entry 0 'Date03_Sub03_chairwood_sit/t0003.000' is not",
        ),
        (
            {"test": ["Date03_Sub03_chairwood_sit/t0003.000/color.jpg"]},
            "is not '<sequence>/<frame>/k<k>.<…>'",
        ),
        ({"test": ["Sub03_chairwood/t0003.000/k1.color.jpg"]}, "is not a BEHAVE sequence name"),
        ({"test": ["Date03_Sub03_chairwood_sit/3.000/k1.color.jpg"]}, "is not a BEHAVE frame folder name"),
    ],
)
def test_a_malformed_keyframe_pickle_is_one_line_naming_the_file_and_the_field(tmp_path, content, names):
    path = tmp_path / "behave-split-30fps-keyframes.pkl"
    path.write_bytes(pickle.dumps(content))
    with pytest.raises(ValueError) as info:
        read_keyframes(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and names in message and "\n" not in message


def test_a_hostile_keyframe_pickle_is_refused_unrun(tmp_path):
    """The keyframe pickle goes through the restricted unpickler: a pickle that would run a command names the
    file and the global, and the command does not run."""
    import os

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    path = tmp_path / "behave-split-30fps-keyframes.pkl"
    path.write_bytes(pickle.dumps({"test": [Payload()]}))
    with pytest.raises(UnsafePickleError, match=rf"{path}.*system"):
        read_keyframes(path)
    assert not marker.exists()
