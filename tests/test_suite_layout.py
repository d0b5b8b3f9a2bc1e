"""The dataset contract (hoi/datasets/suite.py) and the template library (hoi/templates.py), without rendering."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from hoi.datasets.suite import (
    FORMAT_VERSION,
    OfficialAugDataset,
    SuiteDataset,
    ViewAnnotation,
    inside,
    instance_record,
    official_folder,
    params_from_json,
    params_to_json,
    read_instance_json,
    read_manifest,
    validate_instance_id,
    view_file,
)
from hoi.instance import HOIInstance, relative_object_pose
from hoi.objects import load_object_mesh, make_default_object
from hoi.rotations import axis_angle_to_matrix
from hoi.templates import TemplateLibrary


def _instance(seed: int = 0, key: str = "000007") -> HOIInstance:
    rng = np.random.default_rng(seed)
    pose = axis_angle_to_matrix(torch.as_tensor(rng.normal(scale=0.3, size=(22, 3)))).numpy()
    R = axis_angle_to_matrix(torch.as_tensor(rng.normal(size=3))).numpy()
    return HOIInstance(
        key, "anny", rng.normal(size=11), pose, rng.normal(size=3) + [0, 0, 3], "boxsmall", R,
        rng.normal(scale=0.3, size=3), gender="female", interaction="push", source="synthetic", seed=1234,
    )  # fmt: skip


# --- ids and manifests ------------------------------------------------------------------------------------


@pytest.mark.parametrize("key", ["000001", "Date03_Sub03_chairwood_sit_003_1", "a.b-c_d", "x..y"])
def test_plain_ids_pass(key):
    assert validate_instance_id(key, where="m") == key


@pytest.mark.parametrize(
    "key", [".", "..", "/tmp/abs", "../../dir", "a/b", "a\\b", ".hidden", "", "x\x00y", "é", " a", 5, None]
)
def test_other_ids_are_refused_naming_where(key):
    with pytest.raises(ValueError, match="where.jsonl:3"):
        validate_instance_id(key, where="where.jsonl:3")


def test_read_manifest_errors_name_file_and_line(tmp_path):
    path = tmp_path / "manifest.jsonl"
    good = '{"instance_id": "000000", "views": 2}\n'
    cases = {
        "[1, 2, 3]\n": "must be a JSON object",
        '{"instance_id": 5}\n': "must be a string",
        '{"views": 2}\n': "'instance_id' is missing",
        '{"instance_id": ".."}\n': "not a plain name",
        "{not json\n": "corrupt manifest line",
    }
    for line, message in cases.items():
        path.write_text(good + line + good.replace("000000", "000002"))
        with pytest.raises(ValueError, match=rf"manifest.jsonl:2: .*{message}"):
            read_manifest(path)
    # A torn last line (no newline: a kill mid-append) is dropped; the entries before it are kept.
    path.write_text(good + '{"instance_id": "0000')
    assert [e["instance_id"] for e in read_manifest(path)] == ["000000"]
    with pytest.raises(ValueError, match="manifest.jsonl:2"):
        read_manifest(path, torn_tail_ok=False)
    path.write_bytes(b'{"instance_id": "\xff"}\n')
    with pytest.raises(ValueError, match="not UTF-8"):
        read_manifest(path)
    assert read_manifest(tmp_path / "absent.jsonl") == []


def test_inside_refuses_paths_that_leave_the_root(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (out / "link").symlink_to(tmp_path / "elsewhere")
    assert inside(out, out / "000001") == (out / "000001").resolve()
    for bad in (out, out / "..", out / "../elsewhere", out / "link", Path("/tmp")):
        with pytest.raises(ValueError, match="not inside the output folder"):
            inside(out, bad)


# --- params.json and instance.json ---------------------------------------------------------------------------


def _annotation(inst: HOIInstance) -> ViewAnnotation:
    rng = np.random.default_rng(3)
    R_wc = axis_angle_to_matrix(torch.as_tensor(rng.normal(size=3))).numpy()
    t_wc = rng.normal(size=3)
    return ViewAnnotation(
        instance=inst.in_frame(R_wc, t_wc), K=np.array([[50.0, 0, 32], [0, 51, 24], [0, 0, 1]]), R_wc=R_wc,
        t_wc=t_wc, width=64, height=48, joints_2d=rng.normal(size=(22, 2)), body25_2d=rng.normal(size=(25, 2)),
        person_box=(1, 2, 30, 40), object_box=(10, 12, 50, 44), hoi_box=(1, 2, 50, 44), visible_ratio=0.625,
        seed=2**62 + 5,
    )  # fmt: skip


def test_params_round_trip_is_exact_and_reads_version_1():
    inst = _instance()
    a = _annotation(inst)
    d = json.loads(json.dumps(params_to_json(a), allow_nan=False))
    assert d["format_version"] == FORMAT_VERSION
    b = params_from_json(d)
    for f in ("K", "R_wc", "t_wc", "joints_2d", "body25_2d"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert (b.person_box, b.object_box, b.hoi_box, b.visible_ratio, b.seed) == (
        a.person_box, a.object_box, a.hoi_box, a.visible_ratio, a.seed,
    )  # fmt: skip
    ci = b.instance
    for f in ("pose", "t_hoi", "R_rel", "t_rel", "shape"):
        np.testing.assert_array_equal(getattr(ci, f), getattr(a.instance, f))
    assert (ci.seed, ci.source, ci.gender, ci.interaction) == (1234, "synthetic", "female", "push")
    # Back to the world frame: the instance the view was made from (independent truth: the original).
    w = b.world_instance()
    np.testing.assert_allclose(w.pose, inst.pose, atol=1e-12)
    np.testing.assert_allclose(w.t_hoi, inst.t_hoi, atol=1e-12)
    # The axis-angle copy agrees with the matrices.
    np.testing.assert_allclose(
        axis_angle_to_matrix(torch.tensor(d["pose_axis_angle"], dtype=torch.float64)).numpy(),
        a.instance.pose,
        atol=1e-9,
    )
    # Version 1 (the first release): no instance_seed/source; 'seed' is the view's.
    v1 = {k: v for k, v in d.items() if k not in ("instance_seed", "source")} | {"format_version": 1}
    old = params_from_json(v1)
    assert old.seed == a.seed and old.instance.seed == 0 and old.instance.source == ""
    with pytest.raises(ValueError, match="format_version"):
        params_from_json(d | {"format_version": 99})


def test_params_shape_errors_name_the_field():
    d = params_to_json(_annotation(_instance()))
    bad = {
        "joints_2d": (d | {"joints_2d": [[0, 0]] * 21}, "joints_2d"),
        "K": (d | {"camera": d["camera"] | {"K": [[1, 0], [0, 1]]}}, "camera: field 'K'"),
        "box": (d | {"boxes": d["boxes"] | {"person": [1, 2, 3]}}, "boxes.person"),
        "id": (d | {"instance_id": "../x"}, "not a plain name"),
        "pose": (d | {"pose_rotmat": [[0.0] * 3] * 3}, "pose"),
        "width": (d | {"camera": d["camera"] | {"width": "64"}}, "width"),
    }
    for data, message in bad.values():
        with pytest.raises(ValueError, match=message):
            params_from_json(data, where="k00_params.json")


def test_instance_json_checks_its_id(tmp_path):
    inst = _instance()
    path = tmp_path / "instance.json"
    path.write_text(json.dumps(instance_record(inst, {"ok": True}, ["k00", "k01"])))
    back, rec = read_instance_json(path, key="000007")
    np.testing.assert_array_equal(back.pose, inst.pose)
    assert rec["views"] == ["k00", "k01"] and rec["gates"] == {"ok": True}
    with pytest.raises(ValueError, match="differs from its manifest id"):
        read_instance_json(path, key="000008")
    evil = instance_record(inst, {}, []) | {"instance": inst.to_json() | {"instance_id": "../../x_1_2"}}
    path.write_text(json.dumps(evil))
    with pytest.raises(ValueError, match="not a plain name"):
        read_instance_json(path)
    path.write_text('{"instance": {"instance_id": "0')
    with pytest.raises(ValueError, match="instance.json: unreadable JSON"):
        read_instance_json(path)


def test_suite_dataset_reads_a_handwritten_layout(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(FileNotFoundError, match="no manifest"):
        SuiteDataset(root)
    inst = _instance()
    (root / inst.instance_id).mkdir(parents=True)
    (root / inst.instance_id / "instance.json").write_text(json.dumps(instance_record(inst, {}, ["k00"])))
    a = _annotation(inst)
    (root / inst.instance_id / view_file(0, "params")).write_text(json.dumps(params_to_json(a)))
    (root / inst.instance_id / "k00_color.png").write_bytes(b"")
    lines = [{"instance_id": inst.instance_id, "views": 1}, {"instance_id": "000009", "views": 0}]
    (root / "manifest.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines))
    ds = SuiteDataset(root)
    assert ds.instance_ids() == ["000007"]  # a zero-view entry is not a finished instance
    assert ds.views("000007") == [0]
    assert ds.view_path("000007", 0, "color").name == "k00_color.png"
    assert ds.view_path("000007", 0, "object_mask_full").name == "k00_object_mask_full.png"
    np.testing.assert_array_equal(ds.view("000007", 0).K, a.K)
    np.testing.assert_array_equal(ds.instance("000007").R_rel, inst.R_rel)
    with pytest.raises(KeyError, match="not in manifest"):
        ds.instance("000001")


# --- templates ---------------------------------------------------------------------------------------------


def test_template_library_travels_with_the_dataset(tmp_path):
    mesh = trimesh.creation.cone(radius=0.2, height=0.5, sections=7)
    mesh.apply_translation([1.0, 2.0, 3.0])  # off-centre: the loaded template is mean-centred
    src = tmp_path / "scans" / "chairwood_f2500.ply"
    src.parent.mkdir()
    mesh.export(src)
    lib = TemplateLibrary(procedural_fallback=False)
    lib.add_mesh("chairwood", src)
    lib.add_procedural("boxsmall")
    out = tmp_path / "out"
    out.mkdir()
    lib.save(out)
    src.unlink()  # the dataset no longer needs the original
    back = TemplateLibrary.load(out)
    assert back.names() == ["boxsmall", "chairwood"] and back.records["chairwood"].path.is_relative_to(out)
    np.testing.assert_allclose(
        back.get("chairwood").vertices, mesh.vertices - mesh.vertices.mean(0), atol=1e-6
    )
    np.testing.assert_array_equal(back.get("boxsmall").vertices, make_default_object("boxsmall").vertices)
    with pytest.raises(KeyError, match="no template for object 'basketball'"):
        back.get("basketball")  # recorded libraries never fall back to a procedural stand-in
    # A changed mesh is caught by its hash.
    copy = out / back.records["chairwood"].path.relative_to(out)
    trimesh.creation.box().export(copy)
    with pytest.raises(ValueError, match="sha256"):
        TemplateLibrary.load(out).get("chairwood")
    # A record may not point outside the dataset.
    data = json.loads((out / "templates.json").read_text())
    data["templates"]["chairwood"]["path"] = "../scans/x.ply"
    (out / "templates.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="outside the dataset folder"):
        TemplateLibrary.load(out)
    # A dataset from before templates.json: procedural names resolve, others fail by name.
    legacy = TemplateLibrary.load(tmp_path / "nothing")
    assert legacy.get("basketball").name == "basketball"
    with pytest.raises(KeyError, match="chairwood"):
        legacy.get("chairwood")
    with pytest.raises(ValueError, match="two different meshes"):
        lib2 = TemplateLibrary()
        lib2.add_procedural("chair")
        lib2.add_mesh("chair", copy)


# --- the official augmented layout -------------------------------------------------------------------------


def _write_official(folder: Path, params: dict, person: np.ndarray, obj: np.ndarray) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "k03_params.json").write_text(json.dumps(params))
    cv2.imwrite(str(folder / "k03_person_mask.jpg"), person.astype(np.uint8) * 255)
    cv2.imwrite(str(folder / "k03_object_mask.jpg"), obj.astype(np.uint8) * 255)
    cv2.imwrite(str(folder / "k03_hoi_color.jpg"), np.zeros((*obj.shape, 3), np.uint8))


def test_official_layout_reader(tmp_path):
    from hoi.body import build_body_model

    body = build_body_model("anny")
    rng = np.random.default_rng(0)
    pose_aa = np.zeros((24, 3))
    pose_aa[:22] = rng.normal(scale=0.2, size=(22, 3))
    betas = body.default_shape(1)[0].double().numpy()
    R_obj = axis_angle_to_matrix(torch.as_tensor(rng.normal(size=3))).numpy()
    t_obj, transl = np.array([0.1, 0.2, 2.5]), np.array([0.0, 0.1, 2.4])
    person = np.zeros((96, 128), bool)
    person[10:80, 20:60] = True
    obj = np.zeros((96, 128), bool)
    obj[40:90, 50:100] = True
    params = {"smplh_params": {"betas": betas.tolist(), "pose": pose_aa.reshape(-1).tolist(), "transl": transl.tolist()},
              "object_RT": {"R": R_obj.tolist(), "T": t_obj.tolist()}}  # fmt: skip
    root = tmp_path / "B"
    _write_official(root / "rendered_images" / "Date03_Sub03_chairwood_sit" / "t0003.000" / "00032_shortlong",
                    params, person, obj)  # fmt: skip
    ds = OfficialAugDataset(root)
    key = "Date03_Sub03_chairwood_sit/t0003.000/00032_shortlong"
    assert ds.items() == [(key, 3)]
    with pytest.raises(ValueError, match="pass body="):
        ds.view(key, 3)  # smplx transl semantics need J0
    with pytest.raises(ValueError, match="field 'body_model' is 'smplh'"):
        OfficialAugDataset(root, body=body).view(key, 3)  # an anny J0 for an SMPL-H file: refused
    params["body_model"] = "anny"  # the reader follows the file's body model (SMPL-H files need model files)
    _write_official(ds.root / key, params, person, obj)
    a = OfficialAugDataset(root, body=body).view(key, 3)
    j0 = body.rest_pelvis(torch.tensor(betas[None], dtype=body.dtype))[0].double().numpy()
    np.testing.assert_allclose(a.instance.t_hoi, transl + j0, atol=1e-6)
    R_rel, t_rel = relative_object_pose(a.instance.pose[0], a.instance.t_hoi, R_obj, t_obj)
    np.testing.assert_allclose(a.instance.R_rel, R_rel, atol=1e-12)
    np.testing.assert_allclose(a.instance.t_rel, t_rel, atol=1e-12)
    np.testing.assert_allclose(a.instance.object_pose()[0], R_obj, atol=1e-9)
    np.testing.assert_allclose(a.instance.object_pose()[1], t_obj, atol=1e-9)
    assert a.instance.object_name == "chairwood" and a.instance.gender == "male"
    assert (a.width, a.height) == (128, 96)
    np.testing.assert_allclose(a.K[0, 0], 979.7844 * 128 / 2048)
    assert (
        a.person_box == (20, 10, 59, 79)
        and a.object_box == (50, 40, 99, 89)
        and a.hoi_box == (20, 10, 99, 89)
    )
    # Visible share of the amodal object mask: the person covers columns 50..59 of rows 40..79.
    assert a.visible_ratio == pytest.approx(1 - (10 * 40) / (50 * 50), abs=0.02)
    # The pelvis projects where the camera-frame pelvis does.
    p = a.instance.t_hoi
    np.testing.assert_allclose(a.joints_2d[0], p[:2] / p[2] * np.diag(a.K)[:2] + a.K[:2, 2], atol=1e-3)
    assert ds.image_path(key, 3).is_file() and all(p.is_file() for p in ds.mask_paths(key, 3))


def test_official_folder_names_are_plain():
    inst = _instance()
    assert official_folder(inst) == ("Synthetic_boxsmall_push", "t0007.000", "anny")
    behave = HOIInstance(**{**inst.__dict__, "instance_id": "3_3_chairwood_sit_003_1", "source": "dataset"})
    assert official_folder(behave) == ("3_3_chairwood_sit", "t0003.000", "anny")
    evil = HOIInstance(**{**inst.__dict__, "instance_id": "../../../../elsewhere/x_1_2"})
    with pytest.raises(ValueError, match="not a plain name"):
        official_folder(evil)
    with pytest.raises(FileNotFoundError):
        load_object_mesh(Path("/nonexistent.ply"))
