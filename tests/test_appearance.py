"""Appearance samplers: determinism, ranges, palette and region membership, lights, background folders."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from render.appearance import (
    PALETTES,
    AppearanceConfig,
    BackgroundFolder,
    Outfit,
    Pattern,
    body_vertex_colors,
    color_temperature_rgb,
    object_material,
    part_regions,
    procedural_background,
    sample_lights,
    sample_outfit,
)


@pytest.fixture(scope="module")
def body():
    """A stand-in body: 22 clusters of vertices (one per SMPL part) placed roughly where the parts are."""
    rng = np.random.default_rng(0)
    heights = np.array(
        [
            0.9,
            0.8,
            0.8,
            1.0,
            0.45,
            0.45,
            1.15,
            0.08,
            0.08,
            1.3,
            0.03,
            0.03,
            1.5,
            1.4,
            1.4,
            1.62,
            1.35,
            1.35,
            1.1,
            1.1,
            0.9,
            0.9,
        ]
    )
    parts = np.repeat(np.arange(22), 60)
    vertices = rng.normal(scale=0.05, size=(len(parts), 3)) + np.column_stack(
        [np.zeros(len(parts)), heights[parts], np.zeros(len(parts))]
    )
    return parts, vertices


def _outfit(**kw) -> Outfit:
    base = dict(
        skin=(0.8, 0.6, 0.5),
        hair=(0.05, 0.04, 0.03),
        top=(0.9, 0.1, 0.1),
        top_secondary=(0.1, 0.9, 0.1),
        bottom=(0.1, 0.1, 0.9),
        bottom_secondary=(0.9, 0.9, 0.1),
        shoes=(0.2, 0.2, 0.2),
        hairline=0.6,
        top_pattern=Pattern("stripes", frequency=10.0),
        bottom_pattern=Pattern("noise", frequency=6.0, seed=3),
    )
    base.update(kw)
    return Outfit(**base)


def _on_segment(c: np.ndarray, a, b) -> np.ndarray:
    a, b = np.asarray(a), np.asarray(b)
    w = np.clip(((c - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(c - (a + w[:, None] * (b - a)), axis=1) < 1e-6


def test_body_colors_deterministic_and_in_range(body):
    parts, vertices = body
    a = body_vertex_colors(parts, np.random.default_rng(1), vertices=vertices)
    b = body_vertex_colors(parts, np.random.default_rng(1), vertices=vertices)
    c = body_vertex_colors(parts, np.random.default_rng(2), vertices=vertices)
    assert a.shape == (len(parts), 3) and a.dtype == np.float32
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.min() >= 0.0 and a.max() <= 1.0


def test_every_part_gets_its_region_colour(body):
    parts, vertices = body
    for short_sleeves in (False, True):
        for shorts in (False, True):
            outfit = _outfit(short_sleeves=short_sleeves, shorts=shorts)
            colors = body_vertex_colors(parts, np.random.default_rng(0), vertices=vertices, outfit=outfit)
            regions = part_regions(outfit)
            for p in range(22):
                sel = parts == p
                c = colors[sel].astype(np.float64)
                if regions[p] == "top":
                    assert _on_segment(c, outfit.top, outfit.top_secondary).all(), p
                elif regions[p] == "bottom":
                    assert _on_segment(c, outfit.bottom, outfit.bottom_secondary).all(), p
                elif p == 15:  # head: skin below the hairline, hair above
                    hair = np.all(np.isclose(c, outfit.hair, atol=1e-6), axis=1)
                    skin = np.all(np.isclose(c, outfit.skin, atol=1e-6), axis=1)
                    assert (hair | skin).all() and hair.any() and skin.any()
                    assert vertices[sel][hair, 1].min() > vertices[sel][skin, 1].min()
                else:
                    assert np.allclose(c, getattr(outfit, regions[p]), atol=1e-6), p
            assert regions[18] == ("skin" if short_sleeves else "top")
            assert regions[4] == ("skin" if shorts else "bottom")
    assert part_regions(_outfit())[7] == "shoes" and part_regions(_outfit())[20] == "skin"
    # The stripes really alternate between the two top colours.
    top = colors[np.isin(parts, [3, 6, 9])]
    assert (
        np.isclose(top, _outfit().top, atol=1e-6).all(1).any()
        and np.isclose(top, _outfit().top_secondary, atol=1e-6).all(1).any()
    )


def test_sampled_colours_come_from_palettes():
    cfg = AppearanceConfig()
    rng = np.random.default_rng(4)
    for _ in range(50):
        o = sample_outfit(rng, cfg)
        fields = [("skin", "skin"), ("hair", "hair"), ("top", "top"), ("top_secondary", "top")]
        fields += [("bottom", "bottom"), ("bottom_secondary", "bottom"), ("shoes", "shoes")]
        for field, region in fields:
            c = np.asarray(getattr(o, field))
            ratio = c / PALETTES[region]
            # Some palette entry, scaled per channel by 1 ± jitter (clipping at 1 only lowers the ratio).
            assert (np.abs(ratio - 1.0) <= cfg.color_jitter + 1e-9).all(axis=1).any(), (field, c)


def test_no_vertices_means_solid_garments(body):
    parts, _ = body
    o = _outfit()
    colors = body_vertex_colors(parts, np.random.default_rng(0), outfit=o)
    assert np.allclose(colors[parts == 3], o.top) and np.allclose(colors[parts == 15], o.skin)
    with pytest.raises(ValueError, match=r"0\.\.21"):
        body_vertex_colors(np.array([0, 22]), np.random.default_rng(0))


def test_pattern_weights():
    v = np.random.default_rng(0).uniform(-0.5, 0.5, size=(2000, 3))
    for kind in ("stripes", "checks"):
        w = Pattern(kind, frequency=5.0).weight(v)
        assert set(np.unique(w)) == {0.0, 1.0}
    n = Pattern("noise", frequency=5.0, seed=1).weight(v)
    assert 0.0 <= n.min() and n.max() <= 1.0 and n.std() > 0.05
    assert np.array_equal(n, Pattern("noise", frequency=5.0, seed=1).weight(v))
    assert (Pattern("solid").weight(v) == 0).all()


def test_object_material_ranges():
    rng = np.random.default_rng(0)
    mats = [object_material(rng) for _ in range(200)]
    assert all(c.shape == (3,) and (0 <= c).all() and (c <= 1).all() for c, _, _ in mats)
    assert all(0.3 <= r <= 0.9 and (m == 0 or 0.5 <= m <= 1) for _, r, m in mats)
    assert any(m > 0 for _, _, m in mats) and any(m == 0 for _, _, m in mats)
    assert (
        object_material(np.random.default_rng(9))[0].tolist()
        == object_material(np.random.default_rng(9))[0].tolist()
    )


def test_color_temperature():
    assert min(color_temperature_rgb(6500)) > 0.9  # near the sRGB white point
    warm, cool = color_temperature_rgb(3000), color_temperature_rgb(10000)
    assert warm[0] == 1.0 and warm[2] < 0.5 and cool[2] == 1.0 and cool[0] < 0.9
    with pytest.raises(ValueError):
        color_temperature_rgb(1000)


def test_sample_lights():
    cfg = AppearanceConfig()
    centre = np.array([0.2, 0.9, -0.1])
    counts = set()
    for seed in range(30):
        lights = sample_lights(np.random.default_rng(seed), centre, cfg)
        assert lights == sample_lights(np.random.default_rng(seed), centre, cfg)
        key, points = lights[0], lights[1:]
        assert key.kind == "directional" and key.direction[1] < 0  # shining downwards
        elev = np.degrees(np.arcsin(-key.direction[1] / np.linalg.norm(key.direction)))
        assert cfg.key_elevation_deg[0] - 1e-9 <= elev <= cfg.key_elevation_deg[1] + 1e-9
        assert cfg.key_irradiance[0] <= key.intensity <= cfg.key_irradiance[1]
        counts.add(len(points))
        for light in lights:
            assert max(light.color) == pytest.approx(1.0) and min(light.color) >= 0
        for light in points:
            assert light.kind == "point" and light.position[1] > centre[1]
            d2 = np.sum((np.asarray(light.position) - centre) ** 2)
            irradiance = light.intensity / (4 * np.pi * d2)
            assert cfg.point_irradiance[0] - 1e-9 <= irradiance <= cfg.point_irradiance[1] + 1e-9
    assert counts == {1, 2, 3}


def test_procedural_background():
    a = procedural_background(64, 48, np.random.default_rng(0))
    assert a.shape == (48, 64, 3) and a.dtype == np.uint8
    assert np.array_equal(a, procedural_background(64, 48, np.random.default_rng(0)))
    assert not np.array_equal(a, procedural_background(64, 48, np.random.default_rng(1)))
    assert a.std() > 5


def test_background_folder(tmp_path):
    # A 4:3 horizontal ramp: with min_crop = 1 a crop of the same aspect is the whole image (maybe flipped).
    ramp = np.tile(np.linspace(0, 255, 80, dtype=np.uint8)[None, :, None], (60, 1, 3))
    ramp[..., 1] = 40
    cv2.imwrite(str(tmp_path / "good.png"), ramp[..., ::-1])
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg at all")
    (tmp_path / "notes.txt").write_text("ignored")
    folder = BackgroundFolder(tmp_path, min_crop=1.0)
    assert [p.name for p in folder.paths] == ["broken.jpg", "good.png"]
    with pytest.raises(ValueError, match=r"broken\.jpg"):
        folder.load(0)
    seen_good = seen_bad = False
    for seed in range(20):
        try:
            img = folder.sample(40, 30, np.random.default_rng(seed))
        except ValueError as e:
            assert "broken.jpg" in str(e)
            seen_bad = True
            continue
        seen_good = True
        assert img.shape == (30, 40, 3) and img.dtype == np.uint8
        expected = cv2.resize(ramp, (40, 30), interpolation=cv2.INTER_AREA)
        assert np.array_equal(img, expected) or np.array_equal(img, expected[:, ::-1])
    assert seen_good and seen_bad
    crop = BackgroundFolder(tmp_path, min_crop=0.3)
    crop.paths = (tmp_path / "good.png",)
    a = crop.sample(40, 30, np.random.default_rng(3))
    assert np.array_equal(a, crop.sample(40, 30, np.random.default_rng(3)))
    assert (a[..., 1] >= 38).all() and (a[..., 1] <= 42).all()  # the content comes from the image


def test_background_folder_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing"):
        BackgroundFolder(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "a.txt").write_text("x")
    with pytest.raises(ValueError, match="empty"):
        BackgroundFolder(tmp_path / "empty")
    with pytest.raises(NotADirectoryError, match=r"a\.txt"):
        BackgroundFolder(tmp_path / "empty" / "a.txt")


def test_config_validation():
    with pytest.raises(ValueError, match="shorts_prob"):
        AppearanceConfig(shorts_prob=1.5)
    with pytest.raises(ValueError, match="n_point_lights"):
        AppearanceConfig(n_point_lights=(0, 5))
    with pytest.raises(ValueError, match="temperature_k"):
        dataclasses.replace(AppearanceConfig(), temperature_k=(1000.0, 6500.0))


def test_sample_backgrounds_in_assets_load():
    """assets/backgrounds: the shipped samples decode, are listed in assets/README.md and are small."""
    from conftest import ROOT

    folder = ROOT / "assets" / "backgrounds"
    bg = BackgroundFolder(folder, min_crop=1.0)
    assert len(bg) >= 4 and sum(p.stat().st_size for p in bg.paths) < 200_000
    readme = (ROOT / "assets" / "README.md").read_text()
    assert "backgrounds/" in readme and "CC0" in readme
    images = [bg.load(i) for i in range(len(bg))]
    assert all(im.shape == (192, 256, 3) and im.std() > 10 for im in images)
    # A full-size crop at the images' own size is one of the files, maybe mirrored.
    for seed in range(4):
        s = bg.sample(256, 192, np.random.default_rng(seed))
        assert any(np.array_equal(s, im) or np.array_equal(s, im[:, ::-1]) for im in images)
    small = BackgroundFolder(folder).sample(64, 48, np.random.default_rng(0))
    assert small.shape == (48, 64, 3) and small.dtype == np.uint8
