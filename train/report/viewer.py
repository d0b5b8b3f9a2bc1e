"""Pictures of meshes without OpenGL: painter's-order overlays, a side view, and an offline three.js viewer.

Overlays and side views fill projected triangles with OpenCV, far to near (painter's algorithm), which is
exact enough for a report and needs no GL context. The interactive view reuses the three.js build that
trimesh ships inside its HTML viewer template (``trimesh/resources/templates/viewer.zip``): the library
part of that template's inline script is copied into the page, so nothing is fetched from a CDN.

A mesh is ``(vertices, faces, rgb)``: vertices ``(V, 3)`` metres in the OpenCV camera frame (x right, y down,
z forward), faces ``(F, 3)`` int, rgb a colour ``(3,)`` (uint8 0–255 or float 0–1) or per-vertex ``(V, 3)``.
"""

from __future__ import annotations

import base64
import functools
import json
from collections.abc import Sequence

import cv2
import numpy as np
import trimesh
from trimesh import resources, util

__all__ = ["Mesh", "overlay_meshes", "overlay_panel", "side_view", "three_viewer_html", "to_trimesh"]

Mesh = tuple[np.ndarray, np.ndarray, "np.ndarray | Sequence[float]"]

# cv2.fillPoly takes fixed-point vertices with this many fractional bits: sub-pixel accurate edges.
FILL_SHIFT = 4
_NEAR = 1e-3  # metres; triangles with a vertex closer than this to the camera plane are dropped


def _colours(rgb, n_vertices: int) -> np.ndarray:
    """``rgb`` (3,) or (V, 3), uint8 or float in [0, 1] -> (V, 3) float in [0, 1]."""
    c = np.asarray(rgb, dtype=np.float64)
    if c.shape not in ((3,), (n_vertices, 3)):
        raise ValueError(f"mesh colour must have shape (3,) or ({n_vertices}, 3), got {c.shape}")
    if np.issubdtype(np.asarray(rgb).dtype, np.integer) or c.max(initial=0.0) > 1.0:
        c = c / 255.0
    return np.broadcast_to(np.clip(c, 0.0, 1.0), (n_vertices, 3))


def _check_mesh(mesh: Mesh, i: int | str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vertices, faces, rgb = mesh
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"mesh {i}: vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
        raise ValueError(f"mesh {i}: faces must be (F, 3) indices into {len(v)} vertices")
    return v, f, _colours(rgb, len(v))


def _triangles(meshes: Sequence[Mesh]) -> tuple[np.ndarray, np.ndarray]:
    """All meshes' triangles: corners (T, 3, 3) camera frame and colours (T, 3) in [0, 1]."""
    corners, colours = [np.zeros((0, 3, 3))], [np.zeros((0, 3))]
    for i, mesh in enumerate(meshes):
        v, f, c = _check_mesh(mesh, i)
        corners.append(v[f])
        colours.append(c[f].mean(axis=1))
    return np.concatenate(corners), np.concatenate(colours)


def _shading(corners: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Headlight Lambert factor (T,) in [0.35, 1]: |cos| between face normals and view directions (T, 3)."""
    n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    view = view / (np.linalg.norm(view, axis=1, keepdims=True) + 1e-12)
    return 0.35 + 0.65 * np.abs((n * view).sum(axis=1))


def _paint(shape: tuple[int, int], tri_px: np.ndarray, distance: np.ndarray, colours: np.ndarray):
    """Fill triangles far to near. tri_px (T, 3, 2) pixels, distance (T,) from the viewer, colours (T, 3)
    in [0, 1] -> layer (H, W, 3) uint8 and coverage mask (H, W) bool."""
    layer = np.zeros((*shape, 3), np.uint8)
    mask = np.zeros(shape, np.uint8)
    fixed = np.round(tri_px * (1 << FILL_SHIFT)).astype(np.int32)
    rgb = np.round(colours * 255.0).astype(np.uint8)
    for t in np.argsort(-distance, kind="stable"):
        cv2.fillPoly(layer, [fixed[t]], rgb[t].tolist(), lineType=cv2.LINE_8, shift=FILL_SHIFT)
        cv2.fillPoly(mask, [fixed[t]], 1, lineType=cv2.LINE_8, shift=FILL_SHIFT)
    return layer, mask.astype(bool)


def _blend(image: np.ndarray, layer: np.ndarray, mask: np.ndarray, alpha: float) -> np.ndarray:
    out = image.astype(np.float64)
    out[mask] = (1.0 - alpha) * out[mask] + alpha * layer[mask]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def overlay_meshes(
    image: np.ndarray, K: np.ndarray, meshes: Sequence[Mesh], alpha: float = 0.6, *, shade: bool = True
) -> np.ndarray:
    """Draw meshes projected with intrinsics ``K`` (3, 3) pixels over ``image`` (H, W, 3) uint8 RGB.

    Triangles are filled in painter's order (farthest centroid first), shaded by a headlight unless
    ``shade=False``, and blended with ``alpha``. Triangles reaching behind the camera are dropped.
    Returns a new (H, W, 3) uint8 image.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    corners, colours = _triangles(meshes)
    in_front = (corners[..., 2] > _NEAR).all(axis=1)
    corners, colours = corners[in_front], colours[in_front]
    if shade:
        colours = colours * _shading(corners, corners.mean(axis=1))[:, None]
    proj = corners @ K.T
    tri_px = proj[..., :2] / proj[..., 2:3]
    layer, mask = _paint(image.shape[:2], tri_px, corners.mean(axis=1)[:, 2], colours)
    return _blend(image, layer, mask, alpha)


def side_view(
    meshes: Sequence[Mesh],
    *,
    size: tuple[int, int] = (256, 256),
    margin: float = 0.08,
    background: int = 255,
    shade: bool = True,
) -> np.ndarray:
    """The meshes seen from the camera's right (+x side, looking along −x), orthographic, as (H, W, 3) uint8.

    ``size`` is (H, W). In the picture, right is the camera's +z (depth grows to the right) and down is the
    camera's +y, so the scene keeps its up direction. The view is fitted to the meshes' bounding box.
    """
    height, width = size
    canvas = np.full((height, width, 3), background, np.uint8)
    corners, colours = _triangles(meshes)
    if not len(corners):
        return canvas
    points = corners.reshape(-1, 3)
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = (lo + hi) / 2
    extent = max(hi[2] - lo[2], 1e-9) / width, max(hi[1] - lo[1], 1e-9) / height
    scale = (1.0 - 2.0 * margin) / max(extent)
    tri_px = np.stack(
        [
            (corners[..., 2] - centre[2]) * scale + width / 2,
            (corners[..., 1] - centre[1]) * scale + height / 2,
        ],
        axis=-1,
    )
    if shade:
        colours = colours * _shading(corners, np.tile([[1.0, 0.0, 0.0]], (len(corners), 1)))[:, None]
    # The viewer stands at +x: larger x is nearer, so distance is −x.
    layer, mask = _paint((height, width), tri_px, -corners.mean(axis=1)[:, 0], colours)
    return _blend(canvas, layer, mask, 1.0)


def overlay_panel(image: np.ndarray, K: np.ndarray, meshes: Sequence[Mesh], alpha: float = 0.6) -> np.ndarray:
    """The overlay on the input and a square side view of the same height, side by side: (H, W + H, 3) uint8."""
    over = overlay_meshes(image, K, meshes, alpha)
    side = side_view(meshes, size=(image.shape[0], image.shape[0]))
    return np.concatenate([over, side], axis=1)


def to_trimesh(mesh: Mesh, name: str = "0") -> trimesh.Trimesh:
    """``(vertices, faces, rgb)`` -> a trimesh with per-vertex RGBA colours (kept by PLY and GLB export)."""
    v, f, c = _check_mesh(mesh, name)
    rgba = np.concatenate([np.round(c * 255), np.full((len(v), 1), 255.0)], axis=1).astype(np.uint8)
    return trimesh.Trimesh(v, f, vertex_colors=rgba, process=False)


# ----------------------------------------------------------------------------------------------------------
# Offline three.js viewer

# The template's inline script is three.js + TrackballControls + GLTFLoader followed by the template's own
# page code, which begins with this declaration. Only the library part is reused.
_PAGE_CODE_MARKER = "var camera,controls,scene,renderer,tracklight;"
_REQUIRED = ("THREE.WebGLRenderer", "THREE.TrackballControls", "THREE.GLTFLoader")


@functools.cache
def three_js_library() -> str:
    """three.js (with TrackballControls and GLTFLoader) as inlined in trimesh's installed viewer template."""

    archive = util.decompress(resources.get_bytes("templates/viewer.zip"), file_type="zip")
    template = archive["viewer.html.template"].read().decode("utf-8")
    start = template.find("<script>")
    end = template.find(_PAGE_CODE_MARKER)
    if start < 0 or end < 0:
        raise RuntimeError(
            "trimesh's templates/viewer.zip no longer has the expected inline three.js script "
            f"(looked for <script> and {_PAGE_CODE_MARKER!r}); update train/report/viewer.py for trimesh "
            f"{trimesh.__version__}"
        )
    library = template[start + len("<script>") : end]
    missing = [name for name in _REQUIRED if name.split(".")[1] not in library]
    if missing or "</script" in library:
        raise RuntimeError(f"trimesh's inline three.js lacks {missing} (trimesh {trimesh.__version__})")
    return library


# Meshes are in the OpenCV camera frame; three.js is y up, looking along −z, so the scene is turned by π
# about x and the initial view is the input camera's (at the origin, looking at the meshes).
_VIEWER_JS = r"""
(function () {
  const box = document.getElementById(%(id)s);
  const status = box.querySelector('.viewer-status');
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({antialias: true, preserveDrawingBuffer: true});
  } catch (err) {
    status.textContent = 'The 3D view needs WebGL, which this browser does not provide; '
      + 'the meshes are in the PLY and GLB files beside this report.';
    console.warn('3D view unavailable: ' + err);
    window.viewer3d = {ready: false, webgl: false};
    return;
  }
  const width = box.clientWidth || 640, height = %(height)d;
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(width, height);
  box.insertBefore(renderer.domElement, status);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf4f4f4);
  scene.add(new THREE.AmbientLight(0xffffff, 0.55));
  const light = new THREE.DirectionalLight(0xffffff, 0.9);
  scene.add(light);
  scene.add(light.target);  // a headlight: from the camera towards the orbit centre
  const camera = new THREE.PerspectiveCamera(45, width / height, 0.01, 100);
  const controls = new THREE.TrackballControls(camera, renderer.domElement);
  controls.rotateSpeed = 3.0;
  function render() {
    light.position.copy(camera.position); light.target.position.copy(controls.target);
    renderer.render(scene, camera);
  }
  controls.addEventListener('change', render);
  (function animate() { requestAnimationFrame(animate); controls.update(); })();
  const bytes = Uint8Array.from(atob(%(glb)s), c => c.charCodeAt(0));
  new THREE.GLTFLoader().parse(bytes.buffer, '', function (gltf) {
    const root = gltf.scene;
    root.rotation.x = Math.PI;
    // glTF's default metalness is 1, which renders black without an environment map: use a matte material.
    root.traverse(function (o) {
      if (!o.isMesh) return;
      if (!o.geometry.attributes.normal) o.geometry.computeVertexNormals();
      o.material = new THREE.MeshStandardMaterial({vertexColors: !!o.geometry.attributes.color,
        metalness: 0.0, roughness: 0.8, side: THREE.DoubleSide});
    });
    scene.add(root);
    root.updateMatrixWorld(true);
    const sphere = new THREE.Box3().setFromObject(root).getBoundingSphere(new THREE.Sphere());
    const dir = sphere.center.clone().normalize();
    if (!(dir.lengthSq() > 0)) dir.set(0, 0, -1);
    const dist = Math.max(sphere.radius / Math.tan(Math.PI * 22.5 / 180) * 1.1, 1e-3);
    camera.position.copy(sphere.center).addScaledVector(dir, -dist);
    camera.near = dist / 100; camera.far = dist * 100; camera.updateProjectionMatrix();
    controls.target.copy(sphere.center);
    controls.update();
    render();
    status.textContent = %(hint)s;
    window.viewer3d = {ready: true, webgl: true, meshes: root.children.length};
  }, function (err) {
    status.textContent = 'Could not read the embedded meshes.';
    console.error('3D view: ' + err);
  });
})();
"""


def three_viewer_html(meshes: dict[str, Mesh], *, element_id: str = "viewer3d", height: int = 480) -> str:
    """An HTML fragment with an interactive view of ``meshes`` ({name: mesh}); works offline.

    The meshes travel as one base64 GLB; the three.js library is inlined from trimesh's resources. The page
    sets ``window.viewer3d = {ready, webgl, meshes}`` once the scene is shown (tests wait on it).
    """
    scene = trimesh.Scene()
    for name, mesh in meshes.items():
        scene.add_geometry(to_trimesh(mesh, name), node_name=name, geom_name=name)
    glb = base64.b64encode(scene.export(file_type="glb")).decode("ascii")
    hint = "Drag to rotate, right-drag to pan, scroll to zoom. Meshes: " + ", ".join(meshes)
    code = _VIEWER_JS % {
        "id": json.dumps(element_id),
        "height": int(height),
        "glb": json.dumps(glb),
        "hint": json.dumps(hint),
    }
    return (
        f'<div id="{element_id}" class="viewer3d" style="width:100%;min-height:{int(height)}px">'
        '<p class="viewer-status">Loading the 3D view…</p></div>\n'
        f"<script>{three_js_library()}</script>\n<script>{code}</script>\n"
    )
