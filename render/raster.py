"""Fast raster renderer: pyrender (OpenGL through headless EGL) behind the :mod:`render.scene` contract.

One :class:`RasterRenderer` owns one ``pyrender.OffscreenRenderer`` (one GL context) and reuses it for
every view of its resolution. Each :meth:`RasterRenderer.render` makes three passes:

1. **colour**: person, object and floor, lit by ``Scene.lights`` and the ambient term, with shadow maps
   for the directional lights, rendered RGBA with 4× MSAA; the background is composited where alpha < 1;
2. **visible labels**: a segmentation pass (no MSAA, so every pixel is sampled at its centre) of the
   person and the object only; it gives ``person_mask``, ``object_mask`` and the person/object ``depth``;
3. **amodal object**: the same segmentation pass with the object alone; it gives ``object_mask_full``.

Object coordinates
------------------
pyrender's colour buffer is 8-bit, too coarse for template coordinates, so ``object_coords`` come from the
depth buffer instead: every visible object pixel is back-projected to the camera frame, taken to the world
frame, then through the inverse of the object's rigid transform world ← template. That transform is fitted
by least squares (Kabsch, :func:`hoi.procrustes.kabsch`) to ``MeshLayer.vertices`` and
``MeshLayer.template_vertices``. The depth buffer is 24-bit with near/far planes fitted to the scene, so
the result is accurate to well under a millimetre.

Conventions
-----------
* Pixel ``(row i, column j)`` has its centre at ``(u, v) = (j, i)`` (OpenCV); OpenGL samples at
  ``(j + 0.5, i + 0.5)``, so the principal point handed to pyrender is shifted by half a pixel.
* Point-light ``intensity`` is a power in W and becomes a radiant intensity of ``W / 4π`` W/sr;
  directional ``intensity`` is an irradiance in W/m². pyrender's BRDF divides the diffuse term by π, so
  these are radiometric quantities that a path tracer can match.
* ``color`` is pyrender's display output (linear shading raised to 1/2.2), uint8. With no
  ``Scene.background`` the backdrop is the ``ambient`` colour encoded the same way.
* Light order is fixed: pyrender keeps a scene's nodes in ``set``s and binds the lights to the shader's
  light slots in set iteration order, which for address-hashed nodes changes with the heap layout (hence
  with thread timing). The shader sums the lights in slot order, and float addition is not associative,
  so a pixel near a rounding boundary changed by one level from run to run. Every node here is a
  :class:`_Node`, hashed by its insertion rank, so the order depends only on the scene.
* Only directional lights cast shadows (one 2048² shadow map each; pyrender's cube-map point-light
  shadows cost six extra passes per light). A renderer keeps each map while the lights, meshes and floor
  stay the same, so the views of one instance share one shadow pass per light. The shadow map covers the scene's bounding box, floor
  included, so ``floor_half_extent`` trades floor coverage for shadow sharpness.
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless: must be set before pyrender imports OpenGL

import ctypes

import numpy as np
import pyrender
import torch
import trimesh

from hoi.procrustes import apply_rigid, kabsch
from render.scene import FLOOR_DROP, Camera, Light, MeshLayer, RenderOutput, Scene, check_camera, check_layer

__all__ = ["RasterRenderer"]

_OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])  # camera axes: x right, y down, z fwd → y up, z back
_PERSON_SEG = (255, 0, 0)
_OBJECT_SEG = (0, 255, 0)
_MAX_LIGHTS_PER_KIND = 4  # pyrender.constants.MAX_N_LIGHTS
_RIGID_RMS_TOL = 1e-4  # metres: object vertices must be a rigid copy of the template


class _Node(pyrender.Node):
    """A pyrender node hashed by its insertion rank in its scene instead of its memory address.

    pyrender stores nodes in sets and iterates them to order the lights' shader slots and the draw calls;
    rank hashes make that iteration order a function of the insertion sequence alone (see the module
    docstring, "Light order"). Equality stays identity, which rank hashing is consistent with.
    """

    def __init__(self, rank: int, **kwargs):
        super().__init__(**kwargs)
        self._rank = int(rank)

    def __hash__(self) -> int:
        return self._rank


def _add(gl_scene: pyrender.Scene, **kwargs) -> _Node:
    """Add a :class:`_Node` holding ``mesh=``, ``light=`` or ``camera=`` (and ``matrix=``), ranked next."""
    node = _Node(len(gl_scene.nodes), **kwargs)
    gl_scene.add_node(node)
    return node


def _object_pose(layer: MeshLayer) -> tuple[np.ndarray, np.ndarray]:
    """Rigid world ← template transform of the object: ``vertices ≈ template_vertices @ R.T + t``."""
    src = torch.as_tensor(np.asarray(layer.template_vertices, dtype=np.float64))[None]
    dst = torch.as_tensor(np.asarray(layer.vertices, dtype=np.float64))[None]
    R, t = kabsch(src, dst)
    rms = float((apply_rigid(src, R, t) - dst).square().sum(-1).mean().sqrt())
    if rms > _RIGID_RMS_TOL:
        raise ValueError(
            f"Scene.object.vertices are not a rigid transform of Scene.object.template_vertices "
            f"(RMS residual {rms:.2e} m > {_RIGID_RMS_TOL:g} m); object_coords need a rigid object"
        )
    return R[0].numpy(), t[0].numpy()


def _bounded_mesh(
    positions: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, material
) -> pyrender.Mesh:
    normals = trimesh.Trimesh(positions, faces, process=False).vertex_normals
    prim = pyrender.Primitive(
        positions=positions.astype(np.float32),
        normals=np.asarray(normals, dtype=np.float32),
        color_0=None if colors is None else np.asarray(colors, dtype=np.float32),
        indices=faces.astype(np.uint32),
        material=material,
    )
    mesh = pyrender.Mesh(primitives=[prim])
    # pyrender 0.1.45 computes Mesh.bounds with np.infty, which NumPy 2 removed; fill its cache instead.
    mesh._bounds = np.stack([positions.min(0), positions.max(0)]).astype(np.float64)
    return mesh


def _layer_mesh(layer: MeshLayer) -> pyrender.Mesh:
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=(1.0, 1.0, 1.0, 1.0),  # the albedo is in the vertex colours
        metallicFactor=float(layer.metallic),
        roughnessFactor=float(layer.roughness),
        doubleSided=True,  # scanned and template meshes are often open; never cull their back faces
    )
    v = np.asarray(layer.vertices, dtype=np.float64)
    colors = layer.vertex_colors if layer.vertex_colors is not None else np.full_like(v, 0.7)
    return _bounded_mesh(v, np.asarray(layer.faces), np.clip(colors, 0.0, 1.0), material)


def _floor_mesh(y: float, centre_xz: np.ndarray, half: float, color) -> tuple[pyrender.Mesh, np.ndarray]:
    cx, cz = centre_xz
    corners = np.array(
        [
            [cx - half, y, cz - half],
            [cx - half, y, cz + half],
            [cx + half, y, cz + half],
            [cx + half, y, cz - half],
        ]
    )
    faces = np.array([[0, 1, 2], [0, 2, 3]])  # counter-clockwise seen from above: the normal is +y
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=(*map(float, color), 1.0), metallicFactor=0.0, roughnessFactor=0.9, doubleSided=False
    )
    return _bounded_mesh(corners, faces, None, material), corners


def _gl_light(light: Light) -> tuple[pyrender.Light, np.ndarray]:
    """pyrender light and its node pose for a validated :class:`Light`."""
    color = np.asarray(light.color, dtype=np.float64)
    pose = np.eye(4)
    if light.kind == "point":
        pose[:3, 3] = light.position
        return pyrender.PointLight(color=color, intensity=float(light.intensity) / (4.0 * np.pi)), pose
    d = np.asarray(light.direction, dtype=np.float64)
    z = -d / np.linalg.norm(d)  # pyrender lights shine along their node's -z
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return pyrender.DirectionalLight(color=color, intensity=float(light.intensity)), pose


def _light_key(light: Light) -> tuple:
    """A hashable, exactly comparable summary of a light (its fields as Python floats)."""

    def floats(v):
        return None if v is None else tuple(float(x) for x in np.ravel(v))

    return (
        light.kind,
        floats(light.color),
        float(light.intensity),
        floats(light.position),
        floats(light.direction),
    )


class _ShadowCachingRenderer(pyrender.Renderer):
    """pyrender's renderer, skipping the shadow pass of a light whose shadow map is current.

    pyrender renders every shadow map on every colour pass. :meth:`RasterRenderer._gl_lights` keeps the
    light objects (and so their maps) while a map stays valid and empties ``fresh_shadows`` when it does
    not; each map rendered joins the set. (A subclass set on pyrender's instance rather than a closure:
    a closure over the renderer would be a reference cycle, and pyrender's ``__del__``, run later by the
    cyclic collector, would free GL names in whichever context is current then.)
    """

    fresh_shadows: set

    def _shadow_mapping_pass(self, scene, light_node, flags):
        if light_node.light not in self.fresh_shadows:
            super()._shadow_mapping_pass(scene, light_node, flags)
            self.fresh_shadows.add(light_node.light)


def _camera_pose(camera: Camera) -> np.ndarray:
    """OpenGL camera-to-world pose: inverse extrinsics times diag(1, −1, −1, 1)."""
    extr = np.eye(4)
    extr[:3, :3] = camera.R_wc
    extr[:3, 3] = camera.t_wc
    return np.linalg.inv(extr) @ _OPENCV_TO_OPENGL


def _clip_planes(z: np.ndarray) -> tuple[float, float]:
    """(near, far) for the camera-frame depths ``z`` of what the camera sees. A near plane at half the closest
    depth keeps 24-bit depth precise (error ∝ z² / near)."""
    z_front = z[z > 1e-6]
    near = float(np.clip(0.5 * z_front.min(), 1e-3, 1.0)) if z_front.size else 0.05
    return near, float(max(1.5 * z.max(), near * 10.0) + 1.0)


def _display_encode(linear) -> np.ndarray:
    """Linear RGB in [0, 1] → uint8 with pyrender's display curve (power 1/2.2)."""
    return np.rint(np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0) ** (1.0 / 2.2) * 255.0).astype(
        np.uint8
    )


def _address(handle) -> int | None:
    """The pointer value of an EGL handle (PyOpenGL returns a new ctypes object per call)."""

    return ctypes.cast(handle, ctypes.c_void_p).value if handle is not None else None


def _release(gl: pyrender.OffscreenRenderer) -> None:
    """Free one OffscreenRenderer's GL objects and EGL context, but leave the EGL display alive.

    pyrender's own ``delete()`` calls ``eglTerminate`` on the display, which every context on that device
    in the process shares, so closing one renderer would break all the others (EGL_BAD_DISPLAY).
    """
    platform = getattr(gl, "_platform", None)
    if platform is None or not hasattr(platform, "_egl_context"):  # not EGL: pyrender's path is safe
        gl.delete()
        return
    # lazy: OpenGL loads with the raster renderer only
    from OpenGL.EGL import (
        EGL_DRAW,
        EGL_NO_CONTEXT,
        EGL_NO_SURFACE,
        EGL_READ,
        eglDestroyContext,
        eglGetCurrentContext,
        eglGetCurrentDisplay,
        eglGetCurrentSurface,
        eglMakeCurrent,
    )

    display, context = platform._egl_display, platform._egl_context
    if display is None or context is None:
        return
    # This may run from the garbage collector in the middle of another renderer's render on this thread:
    # whatever context was current is made current again afterwards.
    previous = (eglGetCurrentDisplay(), eglGetCurrentSurface(EGL_DRAW), eglGetCurrentSurface(EGL_READ),
                eglGetCurrentContext())  # fmt: skip
    platform.make_current()
    gl._renderer.delete()
    # pyrender's delete() forgets its framebuffers but not the shadow one, and its __del__ calls delete()
    # again, maybe later, in another renderer's context: it would free that context's framebuffer 1.
    gl._renderer._shadow_fb = None
    eglMakeCurrent(display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
    eglDestroyContext(display, context)
    if _address(previous[3]) not in (None, 0, _address(context)):
        eglMakeCurrent(*previous)
    # Disarm pyrender's __del__ hooks, which would otherwise call eglTerminate.
    platform._egl_context = None
    platform._egl_display = None
    gl._renderer = None
    gl._platform = None


class RasterRenderer:
    """pyrender renderer for ``width × height`` views; one GL context, reused.

    ``floor_half_extent`` (m): half the side of the square floor centred under the person and object.
    ``shadows``: shadow maps for directional lights. Use as a context manager or call :meth:`close`.

    The GL meshes of the last person and object layer stay uploaded, and the object's fitted pose is kept:
    rendering the *same* ``MeshLayer`` object again (one instance seen from many cameras) skips the upload
    and the fit, so do not modify a layer's arrays in place between renders; build a new layer instead.
    """

    def __init__(self, *, width: int, height: int, floor_half_extent: float = 5.0, shadows: bool = True):
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"RasterRenderer: width and height must be positive, got {width}×{height}")
        if not floor_half_extent > 0:
            raise ValueError(f"RasterRenderer: floor_half_extent must be > 0 m, got {floor_half_extent}")
        self.width, self.height = int(width), int(height)
        self.floor_half_extent = float(floor_half_extent)
        self.shadows = bool(shadows)
        self._gl: pyrender.OffscreenRenderer | None = pyrender.OffscreenRenderer(self.width, self.height)
        # slot → (layer or floor key, GL mesh; or for "object_pose" the object layer's fitted pose)
        self._meshes: dict[str, tuple[object, object]] = {}
        self._lights: tuple | None = None  # (lights and floor key, person layer, object layer, GL lights)
        self._fresh_shadows: set = set()  # GL lights whose shadow map is current (see _gl_lights)
        self._gl._renderer.__class__ = _ShadowCachingRenderer
        self._gl._renderer.fresh_shadows = self._fresh_shadows

    # -- lifetime -------------------------------------------------------------------------------------
    def close(self) -> None:
        """Free the GL context (idempotent). Other renderers in the process keep working."""
        gl, self._gl = self._gl, None
        self._meshes, self._lights = {}, None
        self._fresh_shadows.clear()
        if gl is not None:
            _release(gl)

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: PyOpenGL may be unloaded already
            pass

    def __enter__(self) -> RasterRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- rendering ------------------------------------------------------------------------------------
    def render(self, scene: Scene, *, seed: int | None = None) -> RenderOutput:
        """Render one view; see :class:`render.scene.RenderOutput` for the arrays. ``seed`` is unused
        (rasterisation draws nothing at random); it is there for the :class:`render.scene.Renderer` protocol.

        ``extras``: ``'object_depth_full'`` (H, W) float32 camera-frame z of the whole object (0 off it).
        """
        if self._gl is None:
            raise RuntimeError("RasterRenderer.render called after close()")
        scene.validate()
        cam = scene.camera
        if (cam.width, cam.height) != (self.width, self.height):
            raise ValueError(
                f"Scene.camera is {cam.width}×{cam.height} but this RasterRenderer renders "
                f"{self.width}×{self.height}; make one renderer per resolution"
            )
        K = np.asarray(cam.K, dtype=np.float64)
        n_dir = sum(light.kind == "directional" for light in scene.lights)
        if max(n_dir, len(scene.lights) - n_dir) > _MAX_LIGHTS_PER_KIND:
            raise ValueError(
                f"Scene.lights: pyrender takes at most {_MAX_LIGHTS_PER_KIND} lights of each kind"
            )

        gl_scene, person_node, object_node, near, far = self._build(scene)
        _add(
            gl_scene,
            camera=pyrender.IntrinsicsCamera(
                fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=near, zfar=far
            ),
            matrix=_camera_pose(cam),
        )

        # 1. colour
        flags = pyrender.RenderFlags.RGBA
        if self.shadows:
            flags |= pyrender.RenderFlags.SHADOWS_DIRECTIONAL
        rgba, _ = self._gl.render(gl_scene, flags=flags)
        if scene.background is not None:
            bg = np.asarray(scene.background, dtype=np.float64)
        else:
            bg = np.broadcast_to(
                _display_encode(scene.ambient).astype(np.float64), (self.height, self.width, 3)
            )
        # MSAA resolves against a (0, 0, 0, 0) clear colour, so rgb is premultiplied by alpha.
        alpha = rgba[..., 3:].astype(np.float64) / 255.0
        color = np.clip(np.rint(rgba[..., :3] + (1.0 - alpha) * bg), 0, 255).astype(np.uint8)

        # 2. visible labels and depth (person + object, no floor)
        seg_map = {person_node: _PERSON_SEG, object_node: _OBJECT_SEG}
        seg, depth = self._gl.render(gl_scene, flags=pyrender.RenderFlags.SEG, seg_node_map=seg_map)
        person_mask = seg[..., 0] > 127
        object_mask = seg[..., 1] > 127

        # 3. amodal object
        seg_o, depth_o = self._gl.render(
            gl_scene, flags=pyrender.RenderFlags.SEG, seg_node_map={object_node: _OBJECT_SEG}
        )
        object_mask_full = seg_o[..., 1] > 127

        depth = np.where(person_mask | object_mask, depth, 0.0).astype(np.float32)
        coords = self._object_coords(scene.camera, scene.object, depth, object_mask)
        return RenderOutput(
            color=color,
            person_mask=person_mask,
            object_mask=object_mask,
            object_mask_full=object_mask_full,
            depth=depth,
            object_coords=coords,
            extras={"object_depth_full": np.where(object_mask_full, depth_o, 0.0).astype(np.float32)},
        )

    def render_amodal(self, camera: Camera, obj: MeshLayer) -> tuple[np.ndarray, np.ndarray]:
        """The object alone, in one segmentation pass: its un-occluded mask (H, W) bool and the centred-template
        coordinates (H, W, 3) float32 of the surface the camera sees (0 off the object), as StackFLOW's
        preprocessing renders them for real frames. ``obj`` needs ``template_vertices``."""
        if self._gl is None:
            raise RuntimeError("RasterRenderer.render_amodal called after close()")
        check_camera(camera)
        check_layer(obj, "object")
        if obj.template_vertices is None:
            raise ValueError(
                "render_amodal: the object layer needs template_vertices (they give the coordinates)"
            )
        if (camera.width, camera.height) != (self.width, self.height):
            raise ValueError(
                f"render_amodal: the camera is {camera.width}×{camera.height}, this renderer "
                f"{self.width}×{self.height}"
            )
        gl_scene = pyrender.Scene(ambient_light=np.zeros(3), bg_color=(0, 0, 0, 0))
        node = _add(gl_scene, mesh=self._cached("object", obj, lambda: _layer_mesh(obj)))
        z = camera.to_camera(np.asarray(obj.vertices, dtype=np.float64))[:, 2]
        near, far = _clip_planes(z)
        K = np.asarray(camera.K, dtype=np.float64)
        _add(
            gl_scene,
            camera=pyrender.IntrinsicsCamera(
                fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=near, zfar=far
            ),
            matrix=_camera_pose(camera),
        )
        seg, depth = self._gl.render(
            gl_scene, flags=pyrender.RenderFlags.SEG, seg_node_map={node: _OBJECT_SEG}
        )
        mask = seg[..., 1] > 127
        return mask, self._object_coords(camera, obj, np.where(mask, depth, 0.0), mask)

    def _build(self, scene: Scene):
        """pyrender scene with person, object, floor and lights; near/far fitted to what the camera sees."""
        gl_scene = pyrender.Scene(
            ambient_light=np.asarray(scene.ambient, dtype=np.float64), bg_color=(0, 0, 0, 0)
        )
        nodes = [
            _add(gl_scene, mesh=self._cached(slot, layer, lambda layer=layer: _layer_mesh(layer)))
            for slot, layer in (("person", scene.person), ("object", scene.object))
        ]
        hoi = np.concatenate(
            [np.asarray(layer.vertices, dtype=np.float64) for layer in (scene.person, scene.object)]
        )
        z = scene.camera.to_camera(hoi)[:, 2]
        key = None
        if scene.floor_y is not None:
            lo, hi = hoi.min(0), hoi.max(0)
            key = (float(scene.floor_y), *(0.5 * (lo + hi))[[0, 2]].tolist(), tuple(scene.floor_color))
            floor, corners = self._cached(
                "floor",
                key,
                lambda: _floor_mesh(key[0] - FLOOR_DROP, np.array(key[1:3]), self.floor_half_extent, key[3]),
            )
            _add(gl_scene, mesh=floor)
            z = np.concatenate([z, scene.camera.to_camera(corners)[:, 2]])
        for gl_light, pose in self._gl_lights(scene, key):
            _add(gl_scene, light=gl_light, matrix=pose)
        near, far = _clip_planes(z)
        return gl_scene, nodes[0], nodes[1], near, far

    def _gl_lights(self, scene: Scene, floor_key) -> list[tuple[pyrender.Light, np.ndarray]]:
        """pyrender lights and node poses for ``scene.lights``.

        A directional light's shadow map depends on the light, the meshes and the floor, not on the camera.
        While those stay the same (the views of one instance), the same light objects come back, and with
        them their shadow maps: the 2048² shadow passes run once per instance instead of once per view,
        and every view gets the bytes a fresh render would give.
        """
        key = (tuple(_light_key(light) for light in scene.lights), floor_key)
        hit = self._lights
        if hit is None or hit[0] != key or hit[1] is not scene.person or hit[2] is not scene.object:
            self._fresh_shadows.clear()
            hit = self._lights = (key, scene.person, scene.object, [_gl_light(x) for x in scene.lights])
        return hit[3]

    def _cached(self, slot: str, key, make):
        """The value made for ``key`` last time in this slot (layers compared by identity), else ``make()``."""
        hit = self._meshes.get(slot)
        if hit is not None and (
            hit[0] is key or (isinstance(key, tuple) and isinstance(hit[0], tuple) and hit[0] == key)
        ):
            return hit[1]
        value = make()
        self._meshes[slot] = (key, value)
        return value

    def _object_coords(
        self, camera: Camera, layer: MeshLayer, depth: np.ndarray, object_mask: np.ndarray
    ) -> np.ndarray:
        coords = np.zeros((self.height, self.width, 3), dtype=np.float32)
        if layer.template_vertices is None or not object_mask.any():
            return coords
        # world ← template; fitted once per object layer (the views of one instance share it)
        R, t = self._cached("object_pose", layer, lambda: _object_pose(layer))
        rows, cols = np.nonzero(object_mask)
        z = depth[rows, cols].astype(np.float64)
        K = np.asarray(camera.K, dtype=np.float64)
        x_cam = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=1)
        world = (x_cam - camera.t_wc) @ camera.R_wc  # R_wcᵀ (x − t), row-vector form
        coords[rows, cols] = (world - t) @ R  # Rᵀ (x − t)
        return coords
