"""hoi.io: the allowlist unpickler (docs/datasets.md §4) and atomic writes."""

from __future__ import annotations

import collections
import json
import os
import pickle

import cv2
import numpy as np
import pytest
from conftest import REFERENCE_DEMO, REFERENCE_EPROPNP, needs_reference_demo
from dataset_fixtures import python2_numpy_pickle

from hoi.io import (
    ALLOWED_GLOBALS,
    UnsafePickleError,
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    output_path,
    safe_load_pickle,
    safe_loads_pickle,
)

DEMO = REFERENCE_DEMO / "multi_objects"


# --- allowlist ------------------------------------------------------------------------------------------


def test_allowlist_is_exactly_the_spec():
    expected = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy.core.numeric", "_frombuffer"),
        ("_codecs", "encode"),
        ("collections", "OrderedDict"),
    }
    assert set(ALLOWED_GLOBALS) == expected


@needs_reference_demo
@pytest.mark.parametrize("obj", ["keyboard", "stool", "tablesmall"])
def test_loads_reference_epropnp_pickles(obj):
    data = safe_load_pickle(DEMO / f"3_4_keyboard_typing_026_3.object_coor.{obj}.pkl")
    assert sorted(data) == ["w2d", "x2d", "x3d"]
    assert data["x3d"].shape == (4096, 3) and data["x3d"].dtype == np.float32
    assert data["x2d"].shape == (4096, 2) and data["w2d"].shape == (4096, 2)
    # Known content of these files: a 64 × 64 pixel grid from a top-left corner, non-negative weights.
    start, step, w2d_sum = REFERENCE_EPROPNP[obj]
    np.testing.assert_array_equal(data["x2d"][0], start)
    np.testing.assert_array_equal(data["x2d"][1] - data["x2d"][0], (step, 0))
    np.testing.assert_array_equal(data["x2d"][64] - data["x2d"][0], (0, step))
    assert float(data["w2d"].sum()) == pytest.approx(w2d_sum, abs=0.01) and (data["w2d"] >= 0).all()


class _Payload:
    """Pickles as a call of ``func(*args)``: what a hostile file would contain."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def test_refuses_os_system_and_does_not_run_it(tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"x": _Payload(os.mkdir, str(marker))}))
    with pytest.raises(UnsafePickleError) as err:
        safe_load_pickle(path)
    assert str(path) in str(err.value) and "mkdir" in str(err.value)
    assert not marker.exists()

    path.write_bytes(pickle.dumps(_Payload(os.system, "true"), protocol=0))
    with pytest.raises(UnsafePickleError, match=r"refused global (posix|nt|os)\.system"):
        safe_load_pickle(path)


def test_refuses_torch_and_sklearn(tmp_path):
    torch = pytest.importorskip("torch")
    preprocessing = pytest.importorskip("sklearn.preprocessing")
    for name, obj in [("torch", torch.zeros(3)), ("sklearn", preprocessing.StandardScaler())]:
        path = tmp_path / f"{name}.pkl"
        path.write_bytes(pickle.dumps({"model": obj}))
        with pytest.raises(UnsafePickleError) as err:
            safe_load_pickle(path)
        assert str(path) in str(err.value)
        assert f"refused global {name}" in str(err.value)


@pytest.mark.parametrize("blob", [b"cbuiltins\neval\n.", b"cnumpy\nload\n.", b"cscipy.sparse\ncsr_matrix\n."])
def test_refuses_other_globals(blob):
    with pytest.raises(UnsafePickleError, match="refused global"):
        safe_loads_pickle(blob, source="blob.pkl")


def test_unsafe_error_is_a_value_error():
    with pytest.raises(ValueError):
        safe_loads_pickle(b"cbuiltins\nexec\n.")


@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_round_trip_numpy_dicts(protocol):
    data = {
        "pose": np.linspace(-1, 1, 156, dtype=np.float32),
        "rot": np.eye(3)[None].repeat(4, axis=0),
        "fortran": np.asfortranarray(np.arange(12, dtype=np.int64).reshape(3, 4)),
        "flags": np.array([True, False]),
        "scalar": np.float64(2.5),
        "count": np.int32(7),
        "nested": [{"a": np.zeros((1, 3), dtype=np.float32)}, ("text", 1, 2.0, None)],
        "ordered": collections.OrderedDict(b=1, a=2),
        "name": "Date03_Sub03_chairwood_sit",
        "raw": b"\x00\xff",
    }
    loaded = safe_loads_pickle(pickle.dumps(data, protocol=protocol))
    assert loaded.keys() == data.keys()
    for key in ("pose", "rot", "fortran", "flags"):
        np.testing.assert_array_equal(loaded[key], data[key])
        assert loaded[key].dtype == data[key].dtype
    assert loaded["scalar"] == 2.5 and type(loaded["scalar"]) is np.float64
    assert loaded["count"] == 7 and type(loaded["count"]) is np.int32
    np.testing.assert_array_equal(loaded["nested"][0]["a"], np.zeros((1, 3)))
    assert loaded["nested"][1] == ("text", 1, 2.0, None)
    assert isinstance(loaded["ordered"], collections.OrderedDict) and list(loaded["ordered"]) == ["b", "a"]
    assert loaded["name"] == data["name"] and loaded["raw"] == data["raw"]


@pytest.mark.parametrize("core", ["numpy.core", "numpy._core"])
def test_both_numpy_spellings_of_frombuffer_and_scalar(core):
    values = np.array([1.5, -2.0])
    # Hand-assembled protocol-3 streams naming the NumPy 1 or 2 module (the writer's NumPy decides).
    frombuffer = (
        b"\x80\x03c"
        + f"{core}.numeric\n_frombuffer\n".encode()
        + b"(C\x10"
        + values.tobytes()
        + b"X\x07\x00\x00\x00float64K\x02\x85X\x01\x00\x00\x00CtR."
    )
    np.testing.assert_array_equal(safe_loads_pickle(frombuffer), values)
    scalar = (
        b"\x80\x03c"
        + f"{core}.multiarray\nscalar\n".encode()
        + b"(cnumpy\ndtype\n(X\x02\x00\x00\x00f8K\x00K\x01tRC\x08"
        + values[:1].tobytes()
        + b"tR."
    )
    assert safe_loads_pickle(scalar) == 1.5


def test_python2_latin1_pickles_decode(tmp_path):
    array = np.array([[0.0, 1.5, -2.25], [255.0, 1e-300, np.pi]])  # bytes ≥ 0x80 force the latin1 path
    blob = python2_numpy_pickle(array)
    path = tmp_path / "py2.pkl"
    path.write_bytes(blob)
    loaded = safe_load_pickle(path)
    assert loaded.dtype == np.float64
    np.testing.assert_array_equal(loaded, array)
    np.testing.assert_array_equal(safe_loads_pickle(python2_numpy_pickle(np.arange(7))), np.arange(7))


def test_truncated_and_missing(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps({"pose": np.zeros(156)}, protocol=4)[:-40])
    with pytest.raises(ValueError, match="corrupt or truncated") as err:
        safe_load_pickle(path)
    assert str(path) in str(err.value)
    path.write_bytes(b"not a pickle at all")
    with pytest.raises(ValueError, match=str(path)):
        safe_load_pickle(path)
    with pytest.raises(FileNotFoundError):
        safe_load_pickle(tmp_path / "absent.pkl")


# --- atomic writes ---------------------------------------------------------------------------------------


def test_atomic_writes_round_trip(tmp_path):
    atomic_write_bytes(tmp_path / "a.bin", b"\x00\x01")
    atomic_write_text(tmp_path / "a.txt", "héllo")
    atomic_write_json(tmp_path / "a.json", {"x": [1, 2.5]})
    assert (tmp_path / "a.bin").read_bytes() == b"\x00\x01"
    assert (tmp_path / "a.txt").read_text(encoding="utf-8") == "héllo"
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": [1, 2.5]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "a.json", "a.txt"]
    mode = (tmp_path / "a.bin").stat().st_mode & 0o777
    assert mode & 0o044, "not readable by group/others: mkstemp's 0600 leaked through"


def test_atomic_path_keeps_suffix_for_format_sniffing_writers(tmp_path):
    target = tmp_path / "mask.png"
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".png" and tmp != target
        assert cv2.imwrite(str(tmp), np.full((4, 5), 255, np.uint8))
    assert cv2.imread(str(target), cv2.IMREAD_GRAYSCALE).shape == (4, 5)
    assert [p.name for p in tmp_path.iterdir()] == ["mask.png"]


def test_exception_mid_write_leaves_no_file(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text('{"half": ')
        raise RuntimeError("killed mid-write")
    assert list(tmp_path.iterdir()) == []
    # An existing file survives a failed rewrite untouched.
    atomic_write_text(target, "old")
    with pytest.raises(ValueError):
        atomic_write_json(target, {"bad": float("nan")})  # NaN is not JSON: fails before the rename
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("new but incomplete")
        raise RuntimeError
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_atomic_path_needs_existing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        atomic_write_bytes(tmp_path / "missing" / "x.bin", b"")


def test_output_path_in_place_writes_directly_and_removes_a_failed_file(tmp_path):
    target = tmp_path / "view.png"
    with output_path(target, atomic=False) as path:
        assert path == target  # no temporary name: the folder itself is the unit published by rename
        assert cv2.imwrite(str(path), np.zeros((3, 4), np.uint8))
    assert cv2.imread(str(target), cv2.IMREAD_GRAYSCALE).shape == (3, 4)
    with pytest.raises(RuntimeError), output_path(tmp_path / "half.json", atomic=False, fsync=False) as path:
        path.write_text('{"half": ')
        raise RuntimeError("failed mid-write")
    assert [p.name for p in tmp_path.iterdir()] == ["view.png"]
    with output_path(tmp_path / "a.txt") as tmp:  # the default stays atomic
        assert tmp != tmp_path / "a.txt"
        tmp.write_text("x")
    assert (tmp_path / "a.txt").read_text() == "x"


# --- size limits: bombs refused, documented dataset shapes accepted ------------------------------------------


class _Call:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _nest(levels):
    x = []
    for _ in range(levels):
        x = [x, x]
    return x


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (lambda: pickle.dumps(_Call(np.ndarray, (10**10,))), r"74.5 GiB exceeds the 2 GiB limit"),
        (lambda: pickle.dumps({"pose": _nest(30)}), r"expands to more than 50,000,000 elements"),
        (lambda: b"\x80\x02" + b"]" * 100_000 + b"a" * 99_999 + b".", r"nested more than 32 levels"),
        (lambda: b"\x80\x02]q\x00h\x00a.", r"refers to itself"),
    ],
)
def test_bombs_are_refused_quickly_naming_the_file(tmp_path, payload, message):
    import time

    from hoi.io.safe_pickle import FileLimitError

    path = tmp_path / "bomb.pkl"
    path.write_bytes(payload())
    t0 = time.perf_counter()
    with pytest.raises(FileLimitError, match=f"bomb.pkl: .*{message}"):
        safe_load_pickle(path)
    assert time.perf_counter() - t0 < 2.0  # refused from the reference graph, not by expanding it


def test_limits_pass_documented_dataset_shapes():
    # docs/datasets.md §3: a StackFLOW annotation list (dict of per-sample lists of arrays, depth 3) and a PCA
    # model (135,168-dim offsets × 32 components, float64); arrays shared between samples stay shared.
    shared = np.zeros((22, 3), np.float32)
    annotations = {
        "img_id": [f"Date01_Sub01_x_{i}" for i in range(20_000)],
        "smpler_betas": [np.zeros(10, np.float32) for _ in range(20_000)],
        "joints": [shared] * 20_000,
    }
    data = safe_loads_pickle(pickle.dumps(annotations, protocol=4), source="behave_train_list.pkl")
    assert len(data["joints"]) == 20_000 and type(data["joints"][0]) is np.ndarray
    assert data["joints"][0] is data["joints"][1]
    pca = {"mean": np.zeros(135_168), "components": np.ones((32, 135_168)), "labels": ["chair"]}
    out = safe_loads_pickle(pickle.dumps(pca, protocol=4), source="pca.pkl")
    assert out["components"].shape == (32, 135_168) and type(out["components"]) is np.ndarray
    assert float(out["components"].sum()) == 32 * 135_168


def test_object_arrays_round_trip_as_plain_arrays():
    a = np.array([1, None, "x", np.arange(3)], dtype=object)
    out = safe_loads_pickle(pickle.dumps({"a": a, "t": (a, a)}, protocol=2))
    assert type(out["a"]) is np.ndarray and out["a"][1] is None and out["a"][2] == "x"
    np.testing.assert_array_equal(out["a"][3], [0, 1, 2])
    assert out["t"][0] is out["a"] and out["t"][1] is out["a"]
