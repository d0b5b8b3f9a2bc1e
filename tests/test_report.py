"""The run report: overlays against hand projection, tables, files, and the page in a real headless browser."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import shutil
import tempfile
import time

import cv2
import numpy as np
import pytest
import trimesh

from hoi.objects import make_default_object
from train.report.page import (
    ReportTable,
    curves_from_jsonl,
    filter_visible,
    mean_std,
    overlay_meshes,
    overlay_panel,
    pick_best_median_worst,
    readme_table,
    side_view,
    write_report,
)
from train.report.viewer import FILL_SHIFT

K = np.array([[300.0, 0.0, 160.0], [0.0, 280.0, 120.0], [0.0, 0.0, 1.0]])
RED, GREEN = (255, 0, 0), (0, 255, 0)


def _triangle(corners, rgb):
    return np.asarray(corners, dtype=np.float64), np.array([[0, 1, 2]]), rgb


# ---------------------------------------------------------------------------------------------------------
# Overlays


def test_overlay_triangle_matches_hand_projection():
    corners = np.array([[-0.31, -0.23, 2.07], [0.43, -0.11, 2.53], [0.02, 0.37, 3.11]])  # off-grid pixels
    image = np.zeros((240, 320, 3), np.uint8)
    out = overlay_meshes(image, K, [_triangle(corners, RED)], alpha=1.0, shade=False)

    # Hand projection: u = fx X / Z + cx, v = fy Y / Z + cy.
    uv = np.stack(
        [300.0 * corners[:, 0] / corners[:, 2] + 160.0, 280.0 * corners[:, 1] / corners[:, 2] + 120.0], 1
    )
    expected = np.zeros((240, 320), np.uint8)
    cv2.fillPoly(expected, [np.round(uv * (1 << FILL_SHIFT)).astype(np.int32)], 1, shift=FILL_SHIFT)
    filled = (out == RED).all(axis=2)
    assert filled.sum() > 2000
    np.testing.assert_array_equal(filled, expected.astype(bool))
    assert (out[~filled] == 0).all()

    # Independent of OpenCV: pixel centres well inside the triangle are filled, those well outside are not.
    ys, xs = np.mgrid[0:240, 0:320]
    p = np.stack([xs, ys], -1).astype(np.float64)
    signed = []
    for a, b in ((uv[0], uv[1]), (uv[1], uv[2]), (uv[2], uv[0])):
        edge = b - a
        signed.append((edge[0] * (p[..., 1] - a[1]) - edge[1] * (p[..., 0] - a[0])) / np.linalg.norm(edge))
    signed = np.stack(signed) * np.sign(signed[0][tuple(np.round(uv.mean(0)[::-1]).astype(int))])
    assert filled[(signed > 1.0).all(axis=0)].all()
    assert not filled[(signed < -1.0).any(axis=0)].any()


def test_overlay_painter_order_and_alpha():
    near = _triangle([[-0.5, -0.5, 2.0], [0.5, -0.5, 2.0], [0.0, 0.5, 2.0]], GREEN)
    far = _triangle([[-0.5, -0.5, 4.0], [0.5, -0.5, 4.0], [0.0, 0.5, 4.0]], RED)
    behind = _triangle([[-0.5, -0.5, -1.0], [0.5, -0.5, 2.0], [0.0, 0.5, 2.0]], (0, 0, 255))
    image = np.full((240, 320, 3), 100, np.uint8)
    centre = (120, 160)
    for order in ([near, far, behind], [far, near, behind]):  # the list order must not matter
        out = overlay_meshes(image, K, order, alpha=1.0, shade=False)
        assert tuple(out[centre]) == GREEN
        assert not (out == (0, 0, 255)).all(axis=2).any()  # a triangle reaching behind the camera is dropped
    half = overlay_meshes(image, K, [far], alpha=0.5, shade=False)
    assert tuple(half[centre]) == (178, 50, 50)  # round(0.5 * 100 + 0.5 * 255), round(0.5 * 100)
    assert tuple(half[0, 0]) == (100, 100, 100)
    with pytest.raises(ValueError, match="uint8"):
        overlay_meshes(image.astype(np.float32), K, [far])


def test_side_view_looks_from_the_right():
    # Two squares overlapping in (y, z): the one at larger x faces the viewer at +x and must cover the other.
    def square(x, rgb):
        v = np.array([[x, -0.2, 2.8], [x, -0.2, 3.2], [x, 0.2, 3.2], [x, 0.2, 2.8]])
        return v, np.array([[0, 1, 2], [0, 2, 3]]), rgb

    marker = (
        np.array([[0.0, 0.0, 3.4], [0.0, 0.05, 3.5], [0.0, -0.05, 3.5]]),
        np.array([[0, 1, 2]]),
        (0, 0, 255),
    )
    for meshes in (
        [square(0.5, GREEN), square(-0.5, RED), marker],
        [square(-0.5, RED), square(0.5, GREEN), marker],
    ):
        view = side_view(meshes, size=(100, 200), shade=False)
        assert tuple(view[50, 100]) == (0, 255, 0)
        assert not (view == RED).all(axis=2).any()
        cols = np.nonzero((view == (0, 0, 255)).all(axis=2).any(axis=0))[0]
        assert cols.min() > 120  # the marker is deeper (larger z): drawn to the right of the squares
    panel = overlay_panel(np.zeros((60, 80, 3), np.uint8), K, [square(0.0, GREEN)])
    assert panel.shape == (60, 140, 3)


# ---------------------------------------------------------------------------------------------------------
# Tables, curves


def _samples(n=20, seed=0):
    rng = np.random.default_rng(seed)
    return [
        {
            "sample_id": f"s{i:02d}",
            "object": ("chair", "box")[i % 2],
            "visible_ratio": float(rng.uniform()),
            "body_cm_aligned": float(rng.gamma(4.0, 1.0)),
            "object_cm_aligned": float(rng.gamma(6.0, 1.5)),
            "body_cm": float(rng.gamma(6.0, 1.0)),
            "object_cm": float(rng.gamma(8.0, 1.5)),
        }
        for i in range(n)
    ]


def test_readme_table_numbers():
    samples = _samples()
    visible = filter_visible(samples, 0.3)
    assert 0 < len(visible) < len(samples)
    # docs/method.md §8 drops ratios below 0.3 (and NaN): exactly 0.3 stays
    edge = [{"visible_ratio": r} for r in (0.29, 0.3, 0.31, float("nan"))]
    assert [s["visible_ratio"] for s in filter_visible(edge, 0.3)] == [0.3, 0.31]
    table = readme_table("t", [("StackFLOW", "all", False, samples), ("StackFLOW", ">0.3", True, visible)])
    assert table.columns[3] == ("HOI aligned", "SMPL") and table.columns[6] == ("w/o aligned", "Object")
    v = np.array([s["object_cm_aligned"] for s in visible])
    assert table.rows[1][4] == pytest.approx((v.mean(), v.std()))
    assert mean_std([1.0, float("nan"), 3.0, None]) == (2.0, 1.0)
    with pytest.raises(ValueError, match="row 0 has 2 cells for 3 columns"):
        ReportTable("bad", ["a", "b", "c"], [[1, 2]])
    ranked = pick_best_median_worst(samples)
    errors = sorted(s["object_cm_aligned"] for s in samples)
    assert [s["object_cm_aligned"] for _, s in ranked] == [errors[0], errors[9], errors[-1]]


def test_curves_from_jsonl(tmp_path):
    # The trainer's records (train.fit.trainer.Trainer._log / _validate_and_keep_best): terms nested in
    # "losses" (weighted, and raw/…), validation in "metrics", bookkeeping at the top level.
    log = tmp_path / "log.jsonl"
    rows = [{"kind": "start", "step": 0, "epoch": 0, "world_size": 1, "amp": False, "time": 5.0}]
    rows += [{"kind": "train", "step": 5, "epoch": 0, "batch": 5, "lr": 1e-3, "grad_norm": 2.0, "eta_s": 9.0,
              "images_per_s": 30.0, "time": 6.0, "losses": {"total": 3.0, "loss_beta": 0.5, "raw/loss_beta": 5.0}},
             {"eval": 1.0},
             {"kind": "val", "step": 8, "epoch": 1, "time": 7.0, "metrics": {"val/total": 2.5}},
             {"kind": "train", "step": 10, "epoch": 1, "batch": 0, "lr": 1e-3, "grad_norm": 1.0, "eta_s": 1.0,
              "images_per_s": 31.0, "time": 8.0, "losses": {"total": 2.0, "loss_beta": 0.25, "raw/loss_beta": 2.5}}]  # fmt: skip
    log.write_text("\n".join(json.dumps(r) for r in rows) + "\n\n")
    curves = curves_from_jsonl(log)
    assert curves["total"] == [(5.0, 3.0), (10.0, 2.0)]
    assert curves["loss_beta"] == [(5.0, 0.5), (10.0, 0.25)]
    assert curves["val/total"] == [(8.0, 2.5)]
    assert curves["lr"] == [(5.0, 1e-3), (10.0, 1e-3)] and curves["grad_norm"] == [(5.0, 2.0), (10.0, 1.0)]
    assert set(curves) == {"total", "loss_beta", "val/total", "lr", "grad_norm"}  # no epoch, time, eta, …
    assert curves_from_jsonl(log, raw=True)["raw/loss_beta"] == [(5.0, 5.0), (10.0, 2.5)]
    # A flat record (another tool's log): its numbers but the bookkeeping ones.
    log.write_text(
        json.dumps({"step": 0, "total": 3.0, "epoch": 0, "time": 1.0, "ok": True, "tag": "x"}) + "\n"
    )
    assert curves_from_jsonl(log) == {"total": [(0.0, 3.0)]}
    log.write_text('{"step": 0, "total": 1}\n{"step": 1, "total": \n')
    with pytest.raises(ValueError, match=r"log\.jsonl:2: not JSON"):
        curves_from_jsonl(log)


# ---------------------------------------------------------------------------------------------------------
# The whole report


def _meshes():
    chair = make_default_object("chair", max_edge=0.1)
    torso = trimesh.creation.capsule(height=0.5, radius=0.15, count=[10, 10])
    head = trimesh.creation.icosphere(subdivisions=1, radius=0.11)
    head.apply_translation([0.0, 0.0, 0.45])
    body = trimesh.util.concatenate([torso, head])
    upright = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])[:3, :3]  # z up -> camera y down
    return {
        "body": (body.vertices @ upright.T + [0.0, -0.2, 3.0], body.faces, (200, 120, 90)),
        "chair": (chair.vertices + [0.45, 0.1, 3.2], chair.faces, (80, 140, 220)),
    }


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    samples = _samples()
    meshes = _meshes()
    image = np.full((120, 160, 3), 90, np.uint8)
    image[60:] = 140
    small_k = K * [[0.5], [0.5], [1.0]]
    overlays = [
        {"label": f"{label} {s['sample_id']}", "image": overlay_panel(image, small_k, list(meshes.values()))}
        for label, s in pick_best_median_worst(samples)
    ]
    curves = {
        "total": [(i, 10 * np.exp(-i / 30) + 0.1) for i in range(60)],
        "raw/kpt": [(i, 1 / (i + 1)) for i in range(60)],
    }
    tables = [
        readme_table(
            "BEHAVE-like", [("StackFLOW", "all", False, samples), ("StackFLOW", "all", True, samples)]
        ),
        ReportTable(
            "Timing",
            ["stage", ("time", "s"), ("time", "share")],
            [["render", 12.5, 0.25], ["train", 37.5, 0.75]],
        ),
    ]
    html_path, md_path = write_report(
        out, title="Trial <report>", tables=tables, samples=samples, curves=curves, overlays=overlays,
        meshes=meshes, notes=["Summary on top."],
    )  # fmt: skip
    return {"html": html_path, "md": md_path, "tables": tables, "meshes": meshes, "out": out}


def test_report_files(report):
    out, page = report["out"], report["html"].read_text()
    md = report["md"].read_text()
    # Self-contained: nothing loaded from elsewhere (file links to the PLY/GLB beside it are fine).
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", page, re.I)
    assert not re.search(r"<link\b|<script[^>]*\bsrc\s*=|@import|url\(\s*['\"]?https?:", page, re.I)
    assert "Trial &lt;report&gt;" in page and "Summary on top." in page and "Summary on top." in md
    assert "THREE.WebGLRenderer" in page  # three.js inlined from trimesh's resources

    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    pngs = sorted(out.glob("*.png"))
    assert len(uris) == len(pngs) == 5  # histograms, curves, three overlays
    for data in uris:
        assert cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR).size > 0
    for png in pngs:
        assert cv2.imread(str(png)) is not None and f"]({png.name})" in md

    for name, (vertices, faces, _) in report["meshes"].items():
        for ext in ("ply", "glb"):
            loaded = trimesh.load(out / f"{name}.{ext}", force="mesh", process=False)
            assert len(loaded.vertices) == len(vertices) and len(loaded.faces) == len(faces)
        ply = trimesh.load(out / f"{name}.ply", process=False)
        np.testing.assert_allclose(ply.vertices, vertices, atol=1e-6)

    for table in report["tables"]:
        for row in table.rows:
            for cell in row[3:] if table.title == "BEHAVE-like" else row[1:2]:
                text = f"{cell[0]:.2f} ± {cell[1]:.2f}" if isinstance(cell, tuple) else f"{cell:.2f}"
                assert text in page and text in md
    assert page.count('<th colspan="2" rowspan="1">HOI aligned</th>') == 2  # main table and per object
    assert not list(out.glob(".*tmp*"))  # atomic writes leave no temporaries


def test_rewritten_report_keeps_only_its_own_overlays(tmp_path):
    image = np.full((40, 60, 3), 90, np.uint8)
    samples = _samples()

    def write(labels):
        overlays = [{"label": label, "image": image} for label in labels]
        write_report(tmp_path, title="t", tables=[], samples=samples, overlays=overlays)
        return sorted(p.name for p in tmp_path.glob("overlay_*.png"))

    assert write(["best a 1.0 cm", "worst b 9.0 cm"]) == [
        "overlay_00_best_a_1_0_cm.png",
        "overlay_01_worst_b_9_0_cm.png",
    ]
    (tmp_path / "overlay_notes.png").write_bytes(b"not ours")  # not a report overlay name: left alone
    assert write(["best c 2.0 cm"]) == ["overlay_00_best_c_2_0_cm.png", "overlay_notes.png"]
    assert "overlay_01" not in (tmp_path / "report.html").read_text()


def test_report_refuses_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="overlay image"):
        write_report(
            tmp_path, title="x", tables=[], samples=[], overlays=[{"label": "a", "image": np.zeros((4, 4))}]
        )
    with pytest.raises(ValueError, match="not a plain file name"):
        write_report(tmp_path, title="x", tables=[], samples=[], meshes={"../evil": _meshes()["body"]})
    bad_faces = {"m": (np.zeros((3, 3)), np.array([[0, 1, 3]]), RED)}
    with pytest.raises(ValueError, match="mesh m: faces"):
        write_report(tmp_path, title="x", tables=[], samples=_samples(), meshes=bad_faces)
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


# ---------------------------------------------------------------------------------------------------------
# In a real browser (Debian packages chromium, chromium-driver; pip selenium)


@contextlib.contextmanager
def _browser(profile):
    """Headless chromium, offline, with its profile under ``profile``; quit and tidied up on exit."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if chromium is None or driver is None:
        pytest.skip("headless browser test needs Debian's chromium and chromium-driver (apt-get install)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="browser test needs selenium (pip install)")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in (
        "--headless=new",
        "--no-sandbox",  # root in a container
        "--disable-dev-shm-usage",
        "--use-angle=swiftshader",  # software WebGL
        "--enable-unsafe-swiftshader",
        "--host-resolver-rules=MAP * ~NOTFOUND",  # no name resolves: nothing could come from the network
        "--window-size=1280,1600",
        f"--user-data-dir={profile}",
    ):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    # Chromium leaves its singleton socket's folder in TMPDIR when the driver ends it. A folder of our own,
    # short because a socket path holds at most 107 bytes, and removed afterwards.
    with tempfile.TemporaryDirectory(prefix="chr") as scratch:
        browser = webdriver.Chrome(
            options=options, service=Service(driver, env={**os.environ, "TMPDIR": scratch})
        )
        try:
            browser.execute_cdp_cmd("Network.enable", {})
            browser.execute_cdp_cmd(
                "Network.emulateNetworkConditions",
                {"offline": True, "latency": 0, "downloadThroughput": -1, "uploadThroughput": -1},
            )
            yield browser
        finally:
            browser.quit()


def _errors(browser):
    return [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]


def _wait_for_viewer(browser, timeout: float):
    """``window.viewer3d`` once the page's 3D view has loaded, or None after ``timeout`` seconds."""
    deadline, state = time.monotonic() + timeout, None
    while state is None and time.monotonic() < deadline:
        state = browser.execute_script("return window.viewer3d || null")
        time.sleep(0.1)
    return state


_CANVAS_PIXELS = """
const c = document.querySelector('.viewer3d canvas');
const t = document.createElement('canvas'); t.width = c.width; t.height = c.height;
const g = t.getContext('2d'); g.drawImage(c, 0, 0);
const p = g.getImageData(0, 0, t.width, t.height).data;
let fg = 0; const colours = new Set();
for (let i = 0; i < p.length; i += 4) {
  if (Math.abs(p[i] - 244) + Math.abs(p[i + 1] - 244) + Math.abs(p[i + 2] - 244) > 6) fg++;
  if (i % 64 === 0) colours.add(p[i] + ',' + p[i + 1] + ',' + p[i + 2]);
}
return [fg / (t.width * t.height), colours.size, c.toDataURL('image/png').length];
"""


def test_report_in_headless_browser(report, tmp_path):
    with _browser(tmp_path / "browser") as browser:
        # The check can fail: a page that wants the network logs an error here.
        bait = tmp_path / "bait.html"
        bait.write_text('<!DOCTYPE html><html><body><img src="https://example.org/x.png"></body></html>')
        browser.get(bait.as_uri())
        time.sleep(0.3)
        assert _errors(browser), "an external image should fail offline and be logged"

        browser.get(report["html"].as_uri())
        state = _wait_for_viewer(browser, 20)
        assert state is not None, "the 3D view never finished loading"
        images = browser.execute_script(
            "return Array.from(document.images).map(i => [i.complete, i.naturalWidth])"
        )
        assert len(images) == 5 and all(done and width > 0 for done, width in images), images
        assert state["webgl"], "no WebGL in headless chromium (SwiftShader missing?)"
        assert state["ready"] and state["meshes"] == 2
        size = browser.execute_script(
            "const r = document.querySelector('.viewer3d canvas').getBoundingClientRect(); return [r.width, r.height]"
        )
        assert size[0] > 100 and size[1] > 100
        covered, colours, _ = browser.execute_script(_CANVAS_PIXELS)
        assert 0.01 < covered < 0.9 and colours > 10  # shaded meshes drawn over the background
        assert _errors(browser) == []
