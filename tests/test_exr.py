"""EXR round trips (bit-exact float32, channel names and order) and the PNG/JPEG writers of render.images."""

from __future__ import annotations

import cv2
import numpy as np
import OpenEXR
import pytest

from render.exr import read_exr, read_exr_channels, write_exr
from render.images import contact_sheet, mask_overlay, write_image, write_mask


def _awkward_floats(shape, seed=0) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=shape).astype(np.float32)
    flat = a.reshape(-1)
    flat[:6] = [
        np.nan,
        np.inf,
        -np.inf,
        -0.0,
        np.float32(1e-42),
        np.finfo(np.float32).max,
    ]  # incl. a denormal
    return a


def test_depth_round_trip_bit_exact(tmp_path):
    depth = _awkward_floats((13, 17))
    write_exr(tmp_path / "d.exr", depth)
    back = read_exr(tmp_path / "d.exr")
    assert back.shape == (13, 17) and back.dtype == np.float32
    assert np.array_equal(back.view(np.uint32), depth.view(np.uint32))
    with OpenEXR.File(str(tmp_path / "d.exr")) as f:  # the file itself, read without our reader
        assert list(f.channels()) == ["Z"]
        assert f.channels()["Z"].pixels.dtype == np.float32


def test_coords_round_trip_names_and_order(tmp_path):
    coords = _awkward_floats((9, 11, 3), seed=1)
    write_exr(tmp_path / "rgb.exr", coords)
    assert list(read_exr_channels(tmp_path / "rgb.exr")) == ["R", "G", "B"]
    assert np.array_equal(read_exr(tmp_path / "rgb.exr").view(np.uint32), coords.view(np.uint32))
    with OpenEXR.File(str(tmp_path / "rgb.exr")) as f:  # viewers see an RGB image
        assert np.array_equal(f.channels()["RGB"].pixels.view(np.uint32), coords.view(np.uint32))
    # EXR sorts channels by name; the written order still comes back.
    write_exr(tmp_path / "zxy.exr", coords, ["Z", "X", "Y"])
    chans = read_exr_channels(tmp_path / "zxy.exr")
    assert list(chans) == ["Z", "X", "Y"]
    assert np.array_equal(chans["X"].view(np.uint32), coords[..., 1].view(np.uint32))
    assert np.array_equal(read_exr(tmp_path / "zxy.exr").view(np.uint32), coords.view(np.uint32))


def test_float64_is_cast_and_bad_input_refused(tmp_path):
    a = np.linspace(0, 1, 12).reshape(3, 4)
    write_exr(tmp_path / "a.exr", a)
    assert np.array_equal(read_exr(tmp_path / "a.exr"), a.astype(np.float32))
    with pytest.raises(ValueError, match="float"):
        write_exr(tmp_path / "b.exr", np.zeros((3, 4), np.int32))
    with pytest.raises(ValueError, match="channel_names"):
        write_exr(tmp_path / "b.exr", np.zeros((3, 4, 2), np.float32))
    with pytest.raises(ValueError, match="distinct"):
        write_exr(tmp_path / "b.exr", np.zeros((3, 4, 2), np.float32), ["A", "A"])
    assert not (tmp_path / "b.exr").exists()


def test_atomic_write_leaves_no_temp_files(tmp_path):
    write_exr(tmp_path / "x.exr", np.ones((4, 4), np.float32))
    write_exr(tmp_path / "x.exr", np.zeros((4, 4), np.float32))  # overwrite in place
    assert [p.name for p in tmp_path.iterdir()] == ["x.exr"]
    assert (read_exr(tmp_path / "x.exr") == 0).all()
    with pytest.raises(FileNotFoundError, match="missing"):
        write_exr(tmp_path / "missing" / "x.exr", np.ones((4, 4), np.float32))


def test_read_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.exr"):
        read_exr(tmp_path / "nope.exr")
    (tmp_path / "bad.exr").write_bytes(b"\x76\x2f\x31\x01 truncated")
    with pytest.raises(ValueError, match=r"bad\.exr"):
        read_exr(tmp_path / "bad.exr")


# -- render.images ------------------------------------------------------------------------------------


def test_write_image_png_exact_jpeg_close(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    write_image(tmp_path / "a.png", img)
    assert np.array_equal(cv2.imread(str(tmp_path / "a.png"))[..., ::-1], img)  # RGB in, RGB back
    smooth = cv2.GaussianBlur(img, (0, 0), 3)
    write_image(tmp_path / "a.jpg", smooth)
    back = cv2.imread(str(tmp_path / "a.jpg"))[..., ::-1].astype(int)
    assert np.abs(back - smooth).mean() < 3
    with pytest.raises(ValueError, match="extension"):
        write_image(tmp_path / "a.bmp", img)
    with pytest.raises(ValueError, match="uint8"):
        write_image(tmp_path / "b.png", img.astype(np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.jpg", "a.png"]


def test_write_mask(tmp_path):
    m = np.random.default_rng(1).uniform(size=(15, 25)) > 0.5
    write_mask(tmp_path / "m.png", m)
    back = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint8 and set(np.unique(back)) == {0, 255}
    assert np.array_equal(back > 127, m)
    with pytest.raises(ValueError, match="bool"):
        write_mask(tmp_path / "n.png", m.astype(np.uint8))


def test_contact_sheet_layout_and_labels():
    red = np.zeros((40, 80, 3), np.uint8)
    red[..., 0] = 255
    mask = np.ones((30, 30), bool)
    sheet = contact_sheet([red, mask, red], columns=2, tile_size=(64, 48))
    assert sheet.shape == (96, 128, 3) and sheet.dtype == np.uint8
    # Tile 0: 80×40 scaled to 64×32, centred vertically in the 64×48 cell.
    assert (sheet[8:40, 0:64] == [255, 0, 0]).all() and (sheet[0:8, 0:64] == 0).all()
    # Tile 1: the square mask fills 48×48 in the middle of its cell, white.
    assert (sheet[0:48, 64 + 8 : 64 + 56] == 255).all() and (sheet[0:48, 64:72] == 0).all()
    assert (sheet[48:, 64:] == 0).all()  # no fourth tile
    labelled = contact_sheet([red, mask, red], columns=2, tile_size=(64, 48), labels=["a", "b", ""])
    assert not np.array_equal(labelled[:24, :64], sheet[:24, :64])
    assert np.array_equal(labelled[48:, :], sheet[48:, :])  # an empty label draws nothing
    with pytest.raises(ValueError, match="labels"):
        contact_sheet([red], columns=1, tile_size=32, labels=["a", "b"])


def test_mask_overlay_tints_only_masked_pixels():
    color = np.full((10, 12, 3), 100, np.uint8)
    person = np.zeros((10, 12), bool)
    person[:5] = True
    obj = np.zeros((10, 12), bool)
    obj[:, :4] = True
    out = mask_overlay(color, person, obj)
    assert out.shape == color.shape and out.dtype == np.uint8
    assert (out[~(person | obj)] == 100).all()
    assert (out[person & ~obj][:, 2] > 100).all()  # bluish
    assert (out[obj & ~person][:, 0] > 100).all()  # orange
    assert not np.array_equal(out[person & obj][0], out[person & ~obj][0])
