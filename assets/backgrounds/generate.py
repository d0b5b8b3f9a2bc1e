"""Write the sample backgrounds in this folder: small procedural room views (wall, floor, furniture blocks).

Run from the repository root: ``python assets/backgrounds/generate.py``. The output depends only on the
seeds below, so re-running rewrites the same pictures (JPEG bytes may differ between OpenCV builds).
They are produced by this project and released under CC0 1.0; ``--background-dir assets/backgrounds``
uses them (random crops, flips).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

SIZE = (256, 192)  # width, height: the Kinect aspect, 4:3
COUNT = 6
QUALITY = 85
HERE = Path(__file__).resolve().parent


def _shade(color, factor: float) -> tuple[float, float, float]:
    return tuple(float(np.clip(c * factor, 0, 255)) for c in color)


def room(seed: int, size: tuple[int, int] = SIZE) -> np.ndarray:
    """(H, W, 3) uint8 RGB: a wall over a floor seen in perspective, with a window or door and a few
    boxes of furniture, then soft light falloff, blur and grain."""
    rng = np.random.default_rng(seed)
    W, H = size
    img = np.zeros((H, W, 3), np.float32)
    horizon = int(rng.uniform(0.45, 0.7) * H)
    wall = rng.uniform(90, 235, 3)
    floor = rng.uniform(50, 180, 3)
    img[:horizon] = wall
    img[horizon:] = floor
    # Floor boards or tiles converging to a vanishing point on the horizon.
    vx = rng.uniform(0.2, 0.8) * W
    line = _shade(floor, 0.7)
    for x in np.linspace(-W, 2 * W, int(rng.integers(8, 20))):
        cv2.line(img, (int(vx), horizon), (int(x), H), line, 1, cv2.LINE_AA)
    if rng.uniform() < 0.5:  # tiles: lines across too, closer together towards the horizon
        for k in range(1, 8):
            y = horizon + int((H - horizon) * (k / 8) ** 1.8)
            cv2.line(img, (0, y), (W, y), line, 1, cv2.LINE_AA)
    cv2.rectangle(img, (0, horizon - 4), (W, horizon), _shade(wall, 0.6), -1)  # skirting board
    # A window (bright, with bars) or a door (darker panel).
    x0 = int(rng.uniform(0.05, 0.6) * W)
    if rng.uniform() < 0.6:
        w, h = int(rng.uniform(0.2, 0.35) * W), int(rng.uniform(0.25, 0.4) * H)
        y0 = int(rng.uniform(0.08, 0.2) * H)
        cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), rng.uniform(200, 255, 3).tolist(), -1)
        bar = _shade(wall, 0.5)
        cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), bar, 3)
        cv2.line(img, (x0 + w // 2, y0), (x0 + w // 2, y0 + h), bar, 2)
        cv2.line(img, (x0, y0 + h // 2), (x0 + w, y0 + h // 2), bar, 2)
    else:
        w = int(rng.uniform(0.15, 0.22) * W)
        top = int(horizon * rng.uniform(0.15, 0.3))
        cv2.rectangle(img, (x0, top), (x0 + w, horizon), rng.uniform(40, 140, 3).tolist(), -1)
        cv2.circle(img, (x0 + int(0.8 * w), (top + horizon) // 2), 2, (220, 200, 120), -1)
    # Furniture: boxes standing on the floor line, a lit top and a shaded side.
    for _ in range(int(rng.integers(1, 4))):
        color = rng.uniform(30, 220, 3)
        w, h = int(rng.uniform(0.1, 0.3) * W), int(rng.uniform(0.15, 0.45) * H)
        x = int(rng.uniform(-0.1, 0.9) * W)
        base = horizon + int(rng.uniform(0.05, 0.3) * (H - horizon))
        depth = int(0.25 * w)
        cv2.rectangle(img, (x, base - h), (x + w, base), color.tolist(), -1)
        top = np.array(
            [
                [x, base - h],
                [x + depth, base - h - depth // 2],
                [x + w + depth, base - h - depth // 2],
                [x + w, base - h],
            ]
        )
        cv2.fillConvexPoly(img, top.astype(np.int32), _shade(color, 1.25), cv2.LINE_AA)
        side = np.array(
            [
                [x + w, base - h],
                [x + w + depth, base - h - depth // 2],
                [x + w + depth, base - depth // 2],
                [x + w, base],
            ]
        )
        cv2.fillConvexPoly(img, side.astype(np.int32), _shade(color, 0.7), cv2.LINE_AA)
    # A light pool: brighter near a random point, darker towards the corners.
    cx, cy = rng.uniform(0.2, 0.8) * W, rng.uniform(0.0, 0.5) * H
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    r = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2) / np.hypot(W, H)
    img *= (1.15 - 0.6 * r)[..., None]
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.6, 1.4))
    img += rng.normal(0.0, 3.0, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def main() -> None:
    for k in range(COUNT):
        path = HERE / f"room_{k:02d}.jpg"
        bgr = cv2.cvtColor(room(seed=1000 + k), cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, QUALITY]):
            raise OSError(f"cv2 could not write {path}")
        print(path.relative_to(HERE.parents[1]), path.stat().st_size, "bytes")


if __name__ == "__main__":
    main()
