"""Random appearance for free-viewport renders: body colours, object materials, lights, backgrounds.

Every function takes an explicit ``numpy.random.Generator``; the same seed gives the same result.
Colours are linear RGB in [0, 1] unless named ``uint8`` (then sRGB). The palettes below are written
in sRGB, as people pick colours, and converted to linear once.

Body regions use the 22 SMPL body parts (a vertex's part is, for instance, the argmax of its skinning
weights over the first 22 joints):

0 pelvis, 1 L hip, 2 R hip, 3 spine1, 4 L knee, 5 R knee, 6 spine2, 7 L ankle, 8 R ankle, 9 spine3,
10 L foot, 11 R foot, 12 neck, 13 L collar, 14 R collar, 15 head, 16 L shoulder, 17 R shoulder,
18 L elbow, 19 R elbow, 20 L wrist, 21 R wrist

(a part is named by the joint at its root: "L knee" is the left shin, "L elbow" the left forearm).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from hoi.body.skeleton import SMPL_JOINT_NAMES
from hoi.config import Fraction, Interval
from hoi.datasets.masks import decode_image
from render.images import srgb_to_linear
from render.scene import Light

__all__ = [
    "PALETTES",
    "REGIONS",
    "SMPL_PART_NAMES",
    "AppearanceConfig",
    "BackgroundFolder",
    "Outfit",
    "Pattern",
    "body_vertex_colors",
    "color_temperature_rgb",
    "object_material",
    "part_regions",
    "procedural_background",
    "sample_ambient",
    "sample_lights",
    "sample_outfit",
    "srgb_to_linear",
]

SMPL_PART_NAMES = SMPL_JOINT_NAMES  # a part is named by the joint at its root


def _parts(*names: str) -> tuple[int, ...]:
    return tuple(SMPL_PART_NAMES.index(n) for n in names)


Region = Literal["skin", "hair", "top", "bottom", "shoes"]
REGIONS: tuple[Region, ...] = ("skin", "hair", "top", "bottom", "shoes")
PatternKind = Literal["solid", "stripes", "checks", "noise"]
PATTERN_KINDS: tuple[PatternKind, ...] = ("solid", "stripes", "checks", "noise")

_TOP_PARTS = _parts(
    "spine1", "spine2", "spine3", "left_collar", "right_collar", "left_shoulder", "right_shoulder"
)
_BOTTOM_PARTS = _parts("pelvis", "left_hip", "right_hip")
_SHIN_PARTS = _parts("left_knee", "right_knee")
_FOREARM_PARTS = _parts("left_elbow", "right_elbow")
_SHOE_PARTS = _parts("left_ankle", "right_ankle", "left_foot", "right_foot")
_SKIN_PARTS = _parts("neck", "head", "left_wrist", "right_wrist")
(_HEAD,), (_NECK,) = _parts("head"), _parts("neck")
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def _palette(hex_colors: str) -> np.ndarray:
    rgb = [[int(h[i : i + 2], 16) for i in (0, 2, 4)] for h in hex_colors.split()]
    return srgb_to_linear(np.array(rgb) / 255.0)


# (K, 3) linear RGB. Skin spans light to dark tones; clothes are common garment colours.
PALETTES: dict[Region, np.ndarray] = {
    "skin": _palette("ffe0c4 f1c2a7 e0ac8a c68667 a1664a 8d5524 784b34 583828"),
    "hair": _palette("0e0c0b 2c1e16 4a3223 6f4e37 a57b4f d8b77a 8e3b1f 9b9b9b"),
    "top": _palette("f2f2f2 1c1c1c 1f2f5a c0392b 2e7d32 7f8c8d f1c40f 8e44ad e67e22 16a085 d35d8a 5d4037"),
    "bottom": _palette("2b4a7a 3b5d8f 1c1c1c 5f6a6a c3a875 6d4c41 24324f 8a8d91 4e5b31"),
    "shoes": _palette("f5f5f5 141414 5b3a29 7a7a7a a93226 1e3a5f"),
}


@dataclass(frozen=True)
class AppearanceConfig:
    """Ranges for :func:`sample_outfit`, :func:`object_material`, :func:`sample_lights`.

    Probabilities in [0, 1]; ``color_jitter`` scales each palette channel by ``1 ± jitter``;
    ``pattern_frequency`` in cycles per metre; ``hairline`` is the hair's lower edge as a fraction of
    the head's height along the neck→head axis; irradiances in W/m² at the scene centre; temperatures
    in kelvin; light placement in metres relative to the centre; ``ambient`` linear grey level.
    """

    short_sleeve_prob: Fraction = 0.5
    shorts_prob: Fraction = 0.3
    bald_prob: Fraction = 0.1
    pattern_probs: tuple[float, float, float, float] = (0.4, 0.25, 0.15, 0.2)  # solid, stripes, checks, noise
    pattern_frequency: Annotated[tuple[float, float], Interval(0, 1000, open_lo=True)] = (4.0, 16.0)
    color_jitter: Fraction = 0.08
    hairline: Annotated[tuple[float, float], Interval(0, 1)] = (0.55, 0.75)
    metallic_prob: Fraction = 0.15
    roughness: Annotated[tuple[float, float], Interval(0, 1)] = (0.3, 0.9)
    n_point_lights: Annotated[tuple[int, int], Interval(0, 3)] = (1, 3)
    point_irradiance: Annotated[tuple[float, float], Interval(0, None)] = (0.2, 1.2)
    key_irradiance: Annotated[tuple[float, float], Interval(0, None)] = (1.5, 4.0)
    key_elevation_deg: Annotated[tuple[float, float], Interval(0, 90)] = (35.0, 75.0)
    temperature_k: Annotated[tuple[float, float], Interval(1667, 25000)] = (3200.0, 7500.0)
    light_height_m: tuple[float, float] = (1.0, 3.0)
    light_radius_m: Annotated[tuple[float, float], Interval(0, None, open_lo=True)] = (1.0, 4.0)
    ambient: Annotated[tuple[float, float], Interval(0, 1)] = (0.08, 0.3)

    def __post_init__(self) -> None:
        for name in ("short_sleeve_prob", "shorts_prob", "bald_prob", "metallic_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"AppearanceConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        p = np.asarray(self.pattern_probs, dtype=np.float64)
        if p.shape != (4,) or (p < 0).any() or not p.sum() > 0:
            raise ValueError(
                f"AppearanceConfig.pattern_probs: 4 non-negative weights for {PATTERN_KINDS}, "
                f"got {self.pattern_probs}"
            )
        lo, hi = self.n_point_lights
        if not 0 <= lo <= hi <= 3:
            raise ValueError(
                f"AppearanceConfig.n_point_lights: need 0 <= lo <= hi <= 3, got {self.n_point_lights}"
            )
        ranges = ("pattern_frequency", "hairline", "roughness", "point_irradiance", "key_irradiance")
        ranges += ("key_elevation_deg", "temperature_k", "light_height_m", "light_radius_m", "ambient")
        for name in ranges:
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"AppearanceConfig.{name}: need lo <= hi, got {(lo, hi)}")
        if not (1667.0 <= self.temperature_k[0] and self.temperature_k[1] <= 25000.0):
            raise ValueError(
                f"AppearanceConfig.temperature_k must lie in [1667, 25000] K, got {self.temperature_k}"
            )


# ---------------------------------------------------------------------------------------------------
# Body
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pattern:
    """A two-colour procedural texture in vertex space (metres). Weight 0 = primary, 1 = secondary.

    ``direction`` (3,) unit vector for stripes / the first check axis; ``frequency`` cycles per metre;
    ``seed`` drives the noise lattice.
    """

    kind: PatternKind
    frequency: float = 8.0
    direction: tuple[float, float, float] = (0.0, 1.0, 0.0)
    phase: float = 0.0
    seed: int = 0

    def weight(self, vertices: np.ndarray) -> np.ndarray:
        """(V, 3) vertices, metres → (V,) weight in [0, 1]."""
        v = np.asarray(vertices, dtype=np.float64)
        if self.kind == "solid":
            return np.zeros(len(v))
        d = np.asarray(self.direction, dtype=np.float64)
        if self.kind == "stripes":
            return (np.sin(2 * np.pi * self.frequency * (v @ d) + self.phase) > 0).astype(np.float64)
        if self.kind == "checks":
            e1 = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
            e1 /= np.linalg.norm(e1)
            basis = np.stack([d, e1, np.cross(d, e1)])
            s = np.sin(2 * np.pi * self.frequency * (v @ basis.T) + self.phase)
            return (np.prod(s, axis=1) > 0).astype(np.float64)
        if self.kind == "noise":
            # Value noise: uniform lattice values, trilinear interpolation (scipy), one cell per cycle.
            lo = v.min(0)
            g = (v - lo) * self.frequency
            shape = np.floor(g.max(0)).astype(int) + 2
            lattice = np.random.default_rng(self.seed).random(tuple(shape))
            return np.clip(map_coordinates(lattice, g.T, order=1, mode="nearest"), 0.0, 1.0)
        raise ValueError(f"Pattern.kind must be one of {PATTERN_KINDS}, got {self.kind!r}")


@dataclass(frozen=True)
class Outfit:
    """One person's colours (linear RGB (3,) tuples), garment cut and patterns."""

    skin: tuple[float, float, float]
    hair: tuple[float, float, float]
    top: tuple[float, float, float]
    top_secondary: tuple[float, float, float]
    bottom: tuple[float, float, float]
    bottom_secondary: tuple[float, float, float]
    shoes: tuple[float, float, float]
    short_sleeves: bool = False
    shorts: bool = False
    bald: bool = False
    hairline: float = 0.65
    top_pattern: Pattern = Pattern("solid")
    bottom_pattern: Pattern = Pattern("solid")


def _pick(rng: np.random.Generator, region: Region, jitter: float) -> tuple[float, float, float]:
    pal = PALETTES[region]
    c = pal[rng.integers(len(pal))] * (1.0 + rng.uniform(-jitter, jitter, size=3))
    return tuple(float(x) for x in np.clip(c, 0.0, 1.0))


def _pattern(rng: np.random.Generator, cfg: AppearanceConfig) -> Pattern:
    p = np.asarray(cfg.pattern_probs, dtype=np.float64)
    kind = PATTERN_KINDS[int(rng.choice(4, p=p / p.sum()))]
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    return Pattern(
        kind=kind,
        frequency=float(rng.uniform(*cfg.pattern_frequency)),
        direction=tuple(float(x) for x in d),
        phase=float(rng.uniform(0, 2 * np.pi)),
        seed=int(rng.integers(2**31)),
    )


def sample_outfit(rng: np.random.Generator, cfg: AppearanceConfig = AppearanceConfig()) -> Outfit:
    """Draw colours from :data:`PALETTES` (jittered), a garment cut and two patterns."""
    j = cfg.color_jitter
    return Outfit(
        skin=_pick(rng, "skin", j),
        hair=_pick(rng, "hair", j),
        top=_pick(rng, "top", j),
        top_secondary=_pick(rng, "top", j),
        bottom=_pick(rng, "bottom", j),
        bottom_secondary=_pick(rng, "bottom", j),
        shoes=_pick(rng, "shoes", j),
        short_sleeves=bool(rng.uniform() < cfg.short_sleeve_prob),
        shorts=bool(rng.uniform() < cfg.shorts_prob),
        bald=bool(rng.uniform() < cfg.bald_prob),
        hairline=float(rng.uniform(*cfg.hairline)),
        top_pattern=_pattern(rng, cfg),
        bottom_pattern=_pattern(rng, cfg),
    )


def part_regions(outfit: Outfit) -> tuple[Region, ...]:
    """Region of each of the 22 SMPL parts for this garment cut (hair is decided per vertex on the head)."""
    regions: list[Region] = ["skin"] * 22
    for p in _TOP_PARTS:
        regions[p] = "top"
    for p in _BOTTOM_PARTS:
        regions[p] = "bottom"
    for p in _SHIN_PARTS:
        regions[p] = "skin" if outfit.shorts else "bottom"
    for p in _FOREARM_PARTS:
        regions[p] = "skin" if outfit.short_sleeves else "top"
    for p in _SHOE_PARTS:
        regions[p] = "shoes"
    for p in _SKIN_PARTS:
        regions[p] = "skin"
    return tuple(regions)


def _hair_mask(parts: np.ndarray, vertices: np.ndarray, hairline: float) -> np.ndarray:
    """(V,) bool: head vertices above ``hairline`` of the head's extent along the neck→head axis."""
    head = parts == _HEAD
    if not head.any():
        return head
    c_head = vertices[head].mean(0)
    neck = parts == _NECK
    up = c_head - vertices[neck].mean(0) if neck.any() else np.array([0.0, 1.0, 0.0])
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 0 else np.array([0.0, 1.0, 0.0])
    h = vertices[head] @ up
    s = (h - h.min()) / max(h.max() - h.min(), 1e-9)
    mask = np.zeros(len(parts), dtype=bool)
    mask[np.flatnonzero(head)[s >= hairline]] = True
    return mask


def body_vertex_colors(
    parts: np.ndarray,
    rng: np.random.Generator,
    *,
    vertices: np.ndarray | None = None,
    outfit: Outfit | None = None,
    cfg: AppearanceConfig = AppearanceConfig(),
) -> np.ndarray:
    """(V,) SMPL part ids in 0..21 → (V, 3) float32 linear RGB vertex colours.

    ``outfit`` defaults to :func:`sample_outfit` ``(rng, cfg)``; with an explicit outfit the result does
    not depend on ``rng``. ``vertices`` (V, 3), metres (any frame), enable the clothing patterns and the
    hair on the upper head; without them every garment is its primary colour and the head is skin.
    Each clothing vertex is a mix ``(1 − w)·primary + w·secondary`` of its garment's two colours.
    """
    parts = np.asarray(parts)
    if parts.ndim != 1 or not np.issubdtype(parts.dtype, np.integer):
        raise ValueError(f"parts: expected (V,) integers, got {parts.shape} {parts.dtype}")
    if parts.size and (parts.min() < 0 or parts.max() > 21):
        raise ValueError(f"parts: SMPL body part ids must lie in 0..21, got [{parts.min()}, {parts.max()}]")
    if vertices is not None:
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.shape != (len(parts), 3):
            raise ValueError(f"vertices: expected ({len(parts)}, 3) to match parts, got {vertices.shape}")
    if outfit is None:
        outfit = sample_outfit(rng, cfg)
    regions = np.array(part_regions(outfit))[parts]
    colors = np.empty((len(parts), 3))
    for region, primary, secondary, pattern in (
        ("top", outfit.top, outfit.top_secondary, outfit.top_pattern),
        ("bottom", outfit.bottom, outfit.bottom_secondary, outfit.bottom_pattern),
    ):
        sel = regions == region
        w = pattern.weight(vertices[sel])[:, None] if vertices is not None else np.zeros((sel.sum(), 1))
        colors[sel] = (1.0 - w) * np.asarray(primary) + w * np.asarray(secondary)
    colors[regions == "skin"] = outfit.skin
    colors[regions == "shoes"] = outfit.shoes
    if vertices is not None and not outfit.bald:
        colors[_hair_mask(parts, vertices, outfit.hairline)] = outfit.hair
    return np.clip(colors, 0.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------------------------------------
# Object, lights
# ---------------------------------------------------------------------------------------------------


def object_material(
    rng: np.random.Generator, cfg: AppearanceConfig = AppearanceConfig()
) -> tuple[np.ndarray, float, float]:
    """A plain object material: ``(color (3,) linear RGB, roughness, metallic)``."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(40, 230), rng.uniform(60, 245)]]], dtype=np.float32)
    srgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    metallic = float(rng.uniform(0.5, 1.0)) if rng.uniform() < cfg.metallic_prob else 0.0
    return srgb_to_linear(srgb), float(rng.uniform(*cfg.roughness)), metallic


def color_temperature_rgb(kelvin: float) -> tuple[float, float, float]:
    """Linear-sRGB colour of a black body at ``kelvin`` (1667–25000 K), brightest channel = 1.

    Planckian-locus chromaticity from the cubic fit of Kim et al. (US patent 7,024,034); no colour
    package is a dependency of this suite, and the fit is twelve numbers.
    """
    T = float(kelvin)
    if not 1667.0 <= T <= 25000.0:
        raise ValueError(f"color_temperature_rgb: kelvin must lie in [1667, 25000], got {kelvin}")
    if T <= 4000.0:
        x = -0.2661239e9 / T**3 - 0.2343589e6 / T**2 + 0.8776956e3 / T + 0.179910
    else:
        x = -3.0258469e9 / T**3 + 2.1070379e6 / T**2 + 0.2226347e3 / T + 0.240390
    if T <= 2222.0:
        y = -1.1063814 * x**3 - 1.34811020 * x**2 + 2.18555832 * x - 0.20219683
    elif T <= 4000.0:
        y = -0.9549476 * x**3 - 1.37418593 * x**2 + 2.09137015 * x - 0.16748867
    else:
        y = 3.0817580 * x**3 - 5.87338670 * x**2 + 3.75112997 * x - 0.37001483
    xyz = np.array([x / y, 1.0, (1.0 - x - y) / y])
    xyz_to_srgb = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]])
    rgb = np.clip(xyz_to_srgb @ xyz, 0.0, None)
    return tuple(float(c) for c in rgb / rgb.max())


def sample_lights(
    rng: np.random.Generator, centre: np.ndarray, cfg: AppearanceConfig = AppearanceConfig()
) -> tuple[Light, ...]:
    """A directional key light (first; it casts the shadows) and 1–3 point lights above ``centre`` (3,).

    ``centre``: world frame, metres, y up. Point-light powers are set so that each gives an irradiance
    drawn from ``cfg.point_irradiance`` at the centre (power = E · 4π d²).
    """
    centre = np.asarray(centre, dtype=np.float64)
    if centre.shape != (3,):
        raise ValueError(f"centre: expected (3,), got {centre.shape}")
    az = rng.uniform(0, 2 * np.pi)
    el = np.deg2rad(rng.uniform(*cfg.key_elevation_deg))
    towards_light = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    lights = [
        Light(
            kind="directional",
            color=color_temperature_rgb(rng.uniform(*cfg.temperature_k)),
            intensity=float(rng.uniform(*cfg.key_irradiance)),
            direction=tuple(float(x) for x in -towards_light),
        )
    ]
    for _ in range(int(rng.integers(cfg.n_point_lights[0], cfg.n_point_lights[1] + 1))):
        a = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(*cfg.light_radius_m)
        offset = np.array([r * np.sin(a), rng.uniform(*cfg.light_height_m), r * np.cos(a)])
        power = rng.uniform(*cfg.point_irradiance) * 4.0 * np.pi * float(offset @ offset)
        lights.append(
            Light(
                kind="point",
                color=color_temperature_rgb(rng.uniform(*cfg.temperature_k)),
                intensity=float(power),
                position=tuple(float(x) for x in centre + offset),
            )
        )
    return tuple(lights)


def sample_ambient(
    rng: np.random.Generator, cfg: AppearanceConfig = AppearanceConfig()
) -> tuple[float, float, float]:
    """A grey ambient level (linear RGB) for ``Scene.ambient``."""
    g = float(rng.uniform(*cfg.ambient))
    return (g, g, g)


# ---------------------------------------------------------------------------------------------------
# Backgrounds
# ---------------------------------------------------------------------------------------------------


def procedural_background(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 sRGB: a two-colour gradient, low-frequency colour noise, random shapes, blur, grain."""
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"procedural_background: width and height must be positive, got {width}×{height}")
    W, H = int(width), int(height)
    c0, c1 = rng.uniform(0, 255, size=(2, 3)).astype(np.float32)
    a = rng.uniform(0, 2 * np.pi)
    # float32, broadcasting and per-shape regions of interest throughout: this runs once per view.
    xs, ys = np.arange(W, dtype=np.float32)[None, :], np.arange(H, dtype=np.float32)[:, None]
    t = xs * np.float32(np.cos(a)) + ys * np.float32(np.sin(a))
    t = (t - t.min()) / max(float(t.max() - t.min()), 1e-9)
    img = c0 + t[..., None] * (c1 - c0)
    grid = rng.uniform(-1, 1, size=(int(rng.integers(2, 7)), int(rng.integers(2, 7)), 3)).astype(np.float32)
    img += np.float32(rng.uniform(10, 50)) * cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
    scale = max(W, H)
    for _ in range(int(rng.integers(3, 13))):
        color = tuple(float(c) for c in rng.uniform(0, 255, size=3))
        kind = rng.integers(3)
        p = np.array([int(rng.uniform(0, W)), int(rng.uniform(0, H))])
        if kind == 0:
            q = np.array([int(rng.uniform(0, W)), int(rng.uniform(0, H))])
            lo, hi = np.minimum(p, q), np.maximum(p, q)
        elif kind == 1:
            radius = int(rng.uniform(0.02, 0.3) * scale)
            lo, hi = p - radius - 1, p + radius + 1
        else:
            q = np.array([int(rng.uniform(0, W)), int(rng.uniform(0, H))])
            thick = max(1, int(rng.uniform(0.005, 0.04) * scale))
            lo, hi = np.minimum(p, q) - thick, np.maximum(p, q) + thick
        alpha = float(rng.uniform(0.3, 0.9))
        # Blend only the shape's bounding box: outside it the layer equals the image.
        x0, y0 = np.maximum(lo, 0)
        x1, y1 = np.minimum(hi + 1, (W, H))
        if x1 <= x0 or y1 <= y0:
            continue
        roi = img[y0:y1, x0:x1]
        layer = roi.copy()
        o = np.array([x0, y0])
        if kind == 0:
            cv2.rectangle(layer, tuple(map(int, p - o)), tuple(map(int, q - o)), color, thickness=-1)
        elif kind == 1:
            cv2.circle(layer, tuple(map(int, p - o)), radius, color, thickness=-1)
        else:
            cv2.line(layer, tuple(map(int, p - o)), tuple(map(int, q - o)), color, thickness=thick)
        img[y0:y1, x0:x1] = cv2.addWeighted(roi, 1.0 - alpha, layer, alpha, 0.0)
    sigma = rng.uniform(0.0, 0.01) * scale
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    # Uniform grain with the variance of N(0, σ²): a third of the cost of normal draws at this size.
    grain = rng.random(size=img.shape, dtype=np.float32)
    grain -= np.float32(0.5)
    grain *= np.float32(rng.uniform(0.0, 4.0) * np.sqrt(12.0))
    img += grain
    np.rint(img, out=img)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)


class BackgroundFolder:
    """The ``.jpg`` / ``.jpeg`` / ``.png`` images directly inside a user folder, sampled as random crops.

    A missing folder raises FileNotFoundError, a file path NotADirectoryError, a folder without images
    ValueError, each naming the folder. An image that cv2 cannot decode raises ValueError naming the file
    when it is drawn: a silently skipped file would change which backgrounds a seed gives.
    ``min_crop`` is the smallest crop side as a fraction of the largest crop of the target aspect.
    """

    def __init__(self, path: str | Path, *, min_crop: float = 0.5):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"background folder {self.path} does not exist")
        if not self.path.is_dir():
            raise NotADirectoryError(f"background folder {self.path} is not a directory")
        if not 0.0 < min_crop <= 1.0:
            raise ValueError(f"BackgroundFolder: min_crop must be in (0, 1], got {min_crop}")
        try:
            entries = sorted(self.path.iterdir())
        except PermissionError as e:
            raise PermissionError(f"background folder {self.path} is not readable: {e}") from e
        self.paths = tuple(p for p in entries if p.is_file() and p.suffix.lower() in _IMAGE_SUFFIXES)
        if not self.paths:
            raise ValueError(f"background folder {self.path} holds no {'/'.join(_IMAGE_SUFFIXES)} images")
        self.min_crop = float(min_crop)

    def __len__(self) -> int:
        return len(self.paths)

    def load(self, index: int) -> np.ndarray:
        """(h, w, 3) uint8 RGB of image ``index``."""
        path = self.paths[index]
        bgr = decode_image(Path(path).read_bytes(), cv2.IMREAD_COLOR, source=path)
        if bgr is None:
            raise ValueError(
                f"background image {path} cannot be decoded (corrupt or not an image); remove it"
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def sample(self, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
        """(height, width, 3) uint8 RGB: a random image, random crop of the target aspect, random flip."""
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(
                f"BackgroundFolder.sample: width and height must be positive, got {width}×{height}"
            )
        img = self.load(int(rng.integers(len(self.paths))))
        h, w = img.shape[:2]
        aspect = width / height
        cw_max = min(w, h * aspect)
        s = rng.uniform(self.min_crop, 1.0)
        cw = max(1, round(cw_max * s))
        ch = max(1, min(h, round(cw / aspect)))
        x0 = int(rng.integers(0, w - cw + 1))
        y0 = int(rng.integers(0, h - ch + 1))
        crop = img[y0 : y0 + ch, x0 : x0 + cw]
        if rng.uniform() < 0.5:
            crop = crop[:, ::-1]
        interp = cv2.INTER_AREA if cw > width else cv2.INTER_LINEAR
        return cv2.resize(np.ascontiguousarray(crop), (int(width), int(height)), interpolation=interp)
