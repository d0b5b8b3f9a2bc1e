"""Differentiable two-channel (person, object) silhouettes with Mitsuba's projective integrators.

Each mesh is a black surface that emits constant radiance, (1, 0, 0) for the person and (0, 1, 0) for
the object, over a black background. Only directly seen emission is rendered, so the red and green
channels of a box-filtered image are the fractions of each pixel covered by the *visible* person and
object: mutual occlusion comes from ray tracing, and gradients with respect to the vertices come from
the projective integrator's sampling of silhouette edges (Zhang et al. 2023, "Projective Sampling for
Differentiable Rendering of Geometry"); the interior of a constant emitter has no derivative.

The camera is folded into the vertices, so the Mitsuba scene (one sensor, two meshes) is built once and
only the meshes change per call. With OpenCV intrinsics ``K`` the camera-frame point
``(x, y, z)`` projects to ``u = fx x / z + cx``. The linear map

    x' = (fx x + (cx - c0) z) / f,   y' = (fy y + (cy - c1) z) / f,   z' = z

sends it to a point that a canonical pinhole (focal ``f``, principal point ``(c0, c1)`` at the image
centre) projects to the same pixel; it maps rays through the optical centre to rays and keeps the depth
order along each, so visibility is unchanged. It is exact for any ``fx``, ``fy``, ``cx``, ``cy`` and the
gradient also reaches ``K``, ``R_wc`` and ``t_wc`` through torch.

Gotcha that shapes the design: ``mi.render``'s backward pass re-renders the scene *as it is when
backward runs*, so wrapping it with ``dr.wrap`` gives wrong gradients once the scene is updated again
(the next batch element, a second call) before ``loss.backward()``. :class:`_SilhouetteFunction` keeps
the vertices of every call and sets them again in its backward pass.

Cost (measured in docs/benchmarks.md): per element and call, the acceleration structure that Mitsuba
rebuilds whenever vertices change (Embree, high quality; linear in triangles, ~2 µs each on one core, so batching
elements into one scene would not make it cheaper), the ray-tracing kernels, and the Python tracing of
the integrator (kernels themselves come from Dr.Jit's cache). Five measures cut it: only the
camera-facing faces of closed meshes go to Mitsuba (exact, :meth:`SilhouetteRenderer._front_faces`);
the default integrator, ``emission_projective`` (:func:`_register_emission_integrator`), casts one ray
where Mitsuba's general ones run a path loop, for the same values;
:meth:`SilhouetteRenderer.mse` runs the gradient pass inside the forward while the element's scene is
built, so each element is built once instead of twice; the gradient pass takes its own, smaller number
of silhouette-edge samples (``SilhouetteConfig.spp_grad``); and its silhouette samples are evaluated
once instead of twice (:func:`_evaluated_projective_detail`). One scene for a whole batch, its elements
in tiles of one wide film, was measured too and was slower: it saves the tracing, but each boundary
sample cost 1.45× more and the gaps between tiles add samples.

Emission is one-sided (Mitsuba's ``area`` emitter): faces are seen from their front only. Closed meshes
are turned outward-facing automatically; open meshes must face the camera.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np
import torch
import trimesh

from render.mitsuba_util import make_mesh, mitsuba_modules, one_drjit_thread, perspective_sensor

__all__ = ["IntegratorName", "SilhouetteConfig", "SilhouetteRenderer", "fold_camera", "render_silhouettes"]

log = logging.getLogger(__name__)

IntegratorName = Literal["emission_projective", "direct_projective", "prb_projective"]
_INTEGRATORS = get_args(IntegratorName)
_ROLES = ("person", "object")
_RADIANCE = {"person": (1.0, 0.0, 0.0), "object": (0.0, 1.0, 0.0)}


@dataclass(frozen=True)
class SilhouetteConfig:
    """Image size in pixels, samples per pixel, integrator and base seed.

    ``spp`` is the primal's samples per pixel (the covered fractions); ``spp_grad`` the gradient pass's
    silhouette-edge samples per pixel (None = ``spp``). The gradient pass samples points on the meshes'
    silhouette edges only, so far fewer of them than primal samples give a good gradient (measured in
    tests/test_silhouette.py and docs/benchmarks.md). ``integrator``: ``emission_projective`` (ours, the
    fastest), or Mitsuba's ``direct_projective`` or ``prb_projective`` (at depth 1); all three render the
    same image and gradient.
    """

    width: int
    height: int
    spp: int = 16
    integrator: IntegratorName = "emission_projective"
    seed: int = 0
    spp_grad: int | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height", "spp"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"SilhouetteConfig.{name}: expected a positive int, got {value!r}")
        if self.spp_grad is not None and (not isinstance(self.spp_grad, int) or self.spp_grad < 1):
            raise ValueError(
                f"SilhouetteConfig.spp_grad: expected None or a positive int, got {self.spp_grad!r}"
            )
        if self.integrator not in _INTEGRATORS:
            raise ValueError(
                f"SilhouetteConfig.integrator: expected one of {', '.join(_INTEGRATORS)}, "
                f"got {self.integrator!r}"
            )
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise ValueError(f"SilhouetteConfig.seed: expected an int in [0, 2**32), got {self.seed!r}")

    @property
    def grad_spp(self) -> int:
        """Silhouette-edge samples per pixel of the gradient pass."""
        return self.spp if self.spp_grad is None else self.spp_grad

    @property
    def canonical_K(self) -> np.ndarray:
        """(3, 3) intrinsics of the fixed Mitsuba sensor: focal max(W, H), principal point at the centre."""
        f = float(max(self.width, self.height))
        return np.array([[f, 0.0, self.width / 2 - 0.5], [0.0, f, self.height / 2 - 0.5], [0.0, 0.0, 1.0]])


def _batched(name: str, value: torch.Tensor, tail: tuple[int, ...], batch: int) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
    if not value.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got {value.dtype}")
    if tuple(value.shape) == tail:
        return value.expand(batch, *tail)
    if value.ndim == len(tail) + 1 and tuple(value.shape[1:]) == tail and value.shape[0] in (1, batch):
        return value.expand(batch, *tail)
    shape = ", ".join(str(d) for d in tail)
    raise ValueError(f"{name}: expected shape ({batch}, {shape}) or ({shape}), got {tuple(value.shape)}")


def fold_camera(
    verts_world: torch.Tensor,
    K: torch.Tensor,
    R_wc: torch.Tensor,
    t_wc: torch.Tensor,
    canonical_K: torch.Tensor,
) -> torch.Tensor:
    """(B, V, 3) world → (B, V, 3) points that the canonical camera sees where ``K, R_wc, t_wc`` sees them.

    ``K`` (B, 3, 3), ``R_wc`` (B, 3, 3), ``t_wc`` (B, 3); ``canonical_K`` (3, 3) (see module docstring).
    The result is in the canonical OpenCV camera frame (metres along z).
    """
    cam = torch.einsum("bij,bvj->bvi", R_wc, verts_world) + t_wc[:, None, :]
    x, y, z = cam.unbind(-1)
    f = canonical_K[1, 1]
    xp = (K[:, 0, 0, None] * x + K[:, 0, 1, None] * y + (K[:, 0, 2, None] - canonical_K[0, 2]) * z) / f
    yp = (K[:, 1, 1, None] * y + (K[:, 1, 2, None] - canonical_K[1, 2]) * z) / f
    return torch.stack([xp, yp, z], dim=-1)


def _check_faces(name: str, faces: np.ndarray) -> tuple[np.ndarray, bool]:
    """Validate (F, 3) faces, make their winding consistent; return them and whether the mesh is closed."""

    faces = np.asarray(faces)
    if (
        faces.ndim != 2
        or faces.shape[1] != 3
        or faces.shape[0] == 0
        or not np.issubdtype(faces.dtype, np.integer)
    ):
        raise ValueError(
            f"{name}: expected a non-empty integer array of shape (F, 3), got {faces.dtype} {faces.shape}"
        )
    if faces.min() < 0:
        raise ValueError(f"{name}: vertex indices must be >= 0, got {faces.min()}")
    # Winding and closedness are topological, so placeholder vertices do.
    mesh = trimesh.Trimesh(np.zeros((int(faces.max()) + 1, 3)), faces.astype(np.int64), process=False)
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
        log.warning("%s: face winding was inconsistent; fixed it so all faces emit on one side", name)
    return np.asarray(mesh.faces, dtype=np.int64), bool(mesh.is_watertight)


def _evaluated_projective_detail(mi: Any, integrator: Any) -> Any:
    """Mitsuba's projective-sampling helper with its silhouette samples, sensor Jacobians and radiance
    differences evaluated as soon as they are made.

    Left symbolic (as Mitsuba does), they are computed twice per gradient pass: once in the kernel that
    develops the (unused) primal of the derivative image and once more inside the backward kernel,
    each time with the ray tests of the radiance difference. Evaluated, the backward kernel only reads
    them, which removes one of the gradient pass's two heavy kernels; the values are the same.
    """
    dr = mitsuba_modules()[1]

    class _Evaluated(mi.ad.ProjectiveDetail):
        def sample_primarily_visible_silhouette(self, *args, **kwargs):
            ss = super().sample_primarily_visible_silhouette(*args, **kwargs)
            dr.eval(ss)
            return ss

        def sensor_jacobian(self, *args, **kwargs):
            J = super().sensor_jacobian(*args, **kwargs)
            dr.eval(J)
            return J

        def eval_primary_silhouette_radiance_difference(self, *args, **kwargs):
            dL, wavelengths = super().eval_primary_silhouette_radiance_difference(*args, **kwargs)
            dr.eval(dL, wavelengths)
            return dL, wavelengths

    return _Evaluated(integrator)


@functools.cache
def _register_emission_integrator() -> str:
    """Register ``emission_projective`` with Mitsuba (once per process) and return its name.

    A projective integrator for exactly this scene: constant emitters seen directly, nothing else. Its
    ``sample`` is one ray cast and one emitter lookup. ``prb_projective`` at ``max_depth`` 1 computes the
    same values (bit for bit, tests/test_silhouette.py), but it traces a symbolic loop with BSDF and emitter
    sampling. At depth 1 that work is masked off, yet an LLVM kernel still runs it for every lane, and its
    Python tracing is repeated per element and step (its cost: docs/benchmarks.md). Only the primal and the
    primarily visible silhouette are implemented, the two that :class:`SilhouetteRenderer` uses
    (``sppc = sppi = 0``).
    """
    mi, dr = mitsuba_modules()
    name = "emission_projective"

    class EmissionProjective(mi.ad.integrators.common.PSIntegrator):
        # Position and geometric normal are all the emitter lookup needs (meshes carry no normals or uvs).
        _FLAGS = mi.RayFlags.Minimal

        def sample(self, mode, scene, sampler, ray, depth=None, δL=None, state_in=None, active=True,
                   project=False, si_shade=None, coherent=True, **_unused):  # fmt: skip
            if mode != dr.ADMode.Primal or project:
                raise NotImplementedError(
                    f"{name}: only primal radiance; the interior of a constant emitter has no derivative "
                    "(sppc = 0) and there is no indirect light to project (sppi = 0)"
                )
            active = mi.Bool(active)
            if si_shade is None:
                ray = mi.Ray3f(dr.detach(ray))
                si = scene.ray_intersect(ray, ray_flags=self._FLAGS, coherent=coherent, active=active)
            else:
                si = si_shade
            valid = active & si.is_valid()
            return si.emitter(scene, valid).eval(si, valid), valid, [], None

        def sample_radiance_difference(self, scene, ss, curr_depth, sampler, wavelengths, active):
            # Behind the silhouette point: what the ray continuing past the edge sees. These rays start
            # at edge points scattered over the image, so they go to Embree as incoherent rays: the same
            # hits, and the kernel takes half the time it took with the camera rays' coherent mode.
            behind, _, _, _ = self.sample(
                dr.ADMode.Primal, scene, sampler, ss.spawn_ray(wavelengths), active=active, coherent=False
            )
            # At it: the sampled shape's own emission, seen from the camera's side of the edge.
            pi = dr.zeros(mi.PreliminaryIntersection3f)
            pi.valid, pi.t, pi.prim_index, pi.prim_uv, pi.shape = active, 1, ss.prim_index, ss.uv, ss.shape
            si = pi.compute_surface_interaction(mi.Ray3f(ss.p - ss.d, ss.d), self._FLAGS, active)
            # On a contour edge the face may turn away from the camera: turn its normal towards it,
            # as Mitsuba's own projective integrators do, so a one-sided emitter is seen.
            alpha = dr.dot(si.sh_frame.n, ss.d)
            eps = dr.epsilon(alpha) * 100
            wrong_side = active & (alpha > -eps)
            si.sh_frame[wrong_side] = mi.Frame3f(dr.normalize(si.sh_frame.n - (alpha + eps) * ss.d))
            si.wi[wrong_side] = si.to_local(-ss.d)
            difference = si.emitter(scene, active).eval(si, active) - behind
            return difference, active & (dr.max(dr.abs(difference)) > 0)

    mi.register_integrator(name, lambda props: EmissionProjective(props))
    return name


class SilhouetteRenderer:
    """Differentiable (person, object) silhouettes of two meshes with fixed topology.

    ``faces_person`` (Fp, 3), ``faces_object`` (Fo, 3) int. Mitsuba work starts on the first call, which
    builds the scene; later calls only update vertex positions and the faces that go to Mitsuba. It runs on
    one Dr.Jit thread (:func:`render.mitsuba_util.one_drjit_thread`), so images and gradients are the same
    bytes from run to run (on two threads a demo evaluation's silhouette row moved in the second decimal).
    """

    def __init__(self, faces_person: np.ndarray, faces_object: np.ndarray, cfg: SilhouetteConfig) -> None:
        if not isinstance(cfg, SilhouetteConfig):
            raise ValueError(f"cfg: expected a SilhouetteConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        fp, closed_p = _check_faces("faces_person", faces_person)
        fo, closed_o = _check_faces("faces_object", faces_object)
        self._faces = {"person": fp, "object": fo}
        self._closed = {"person": closed_p, "object": closed_o}
        self._scene: Any = None
        self._params: Any = None

    # --------------------------------------------------------------------------- Mitsuba state
    def _build(self, verts: dict[str, np.ndarray]) -> None:
        mi, _ = mitsuba_modules()
        cfg = self.cfg
        # The sampled boundary segments already carry the whole derivative: the interior of a constant
        # emitter has none (sppc = 0) and only directly seen emission matters (sppi = 0, black BSDF).
        if cfg.integrator == "emission_projective":
            _register_emission_integrator()
        integrator: dict[str, Any] = {"type": cfg.integrator, "sppc": 0, "sppi": 0}
        if cfg.integrator == "prb_projective":
            integrator["max_depth"] = 1
        scene: dict[str, Any] = {
            "type": "scene",
            "integrator": integrator,
            "sensor": perspective_sensor(
                cfg.canonical_K,
                np.eye(3),
                np.zeros(3),
                cfg.width,
                cfg.height,
                spp=cfg.spp,
                rfilter="box",  # box filter: pixel value = covered fraction of the pixel
                sample_border=True,  # gradients of shapes entering or leaving the frame
            ),
        }
        for role in _ROLES:
            scene[role] = make_mesh(
                role,
                verts[role],
                self._faces[role],
                bsdf={"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
                emitter={"type": "area", "radiance": {"type": "rgb", "value": list(_RADIANCE[role])}},
            )
        self._scene = mi.load_dict(scene)
        integ = self._scene.integrator()
        integ.proj_detail = _evaluated_projective_detail(mi, integ)
        self._params = mi.traverse(self._scene)
        self._params.keep([f"{role}.{key}" for role in _ROLES for key in ("vertex_positions", "faces")])

    def _set_vertices(self, verts: dict[str, torch.Tensor], *, grad: bool) -> dict[str, Any]:
        """Put (V, 3) canonical-frame vertices into the scene; return the Dr.Jit buffers."""
        mi, dr = mitsuba_modules()
        np_verts = {r: v.detach().to("cpu", torch.float32).numpy() for r, v in verts.items()}
        if self._scene is None:
            self._build(np_verts)
        buffers = {}
        for role in _ROLES:
            buf = mi.Float(np_verts[role].reshape(-1))
            if grad:
                dr.enable_grad(buf)
            self._params[f"{role}.vertex_positions"] = buf
            buffers[role] = buf
            if self._closed[role]:
                faces = self._front_faces(role, np_verts[role])
                self._params[f"{role}.faces"] = mi.UInt32(
                    np.ascontiguousarray(faces, dtype=np.uint32).ravel()
                )
        self._params.update()
        return buffers

    def _front_faces(self, role: str, verts: np.ndarray) -> np.ndarray:
        """(F', 3) outward-wound faces of a closed mesh that face the camera (at the origin).

        Back faces of a closed mesh seen from outside are never the first surface a ray meets, and the
        edges between front and back faces (the contour that the projective integrator samples) are
        exactly the boundary edges of the front part, so dropping them changes neither the image nor its
        gradient, while the acceleration structure, rebuilt on every call and most of a call's cost for
        a ~14k-vertex body, gets ~60 % fewer triangles. All faces when the camera is inside the mesh's
        bounding box (then back faces may be the first hit) or none face it.
        """
        tri = verts[self._faces[role]]  # (F, 3, 3)
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        # Twice the signed volume's sign (tri[:, 0] · normal sums to 6 V): < 0 for inward winding.
        height = np.einsum("fi,fi->f", normal, tri[:, 0], dtype=np.float64)
        inward = bool(height.sum() < 0)
        faces = self._faces[role][:, ::-1] if inward else self._faces[role]
        if np.all(verts.min(0) <= 0.0) and np.all(verts.max(0) >= 0.0):
            return faces
        front = height >= 0.0 if inward else height <= 0.0  # the outward normal points at the origin
        return faces[front] if front.any() else faces

    def _seeds(self, seed: int) -> tuple[int, int]:
        mi, _ = mitsuba_modules()
        # As mi.render does: a second, decorrelated seed for the gradient pass.
        return seed, int(mi.sample_tea_32(seed, 1)[0])

    def render_primal(
        self, verts_person: torch.Tensor, verts_object: torch.Tensor, seed: int
    ) -> torch.Tensor:
        """(B, Vp, 3), (B, Vo, 3) canonical-frame vertices → (B, 2, H, W) float32 (no gradient)."""
        mi, dr = mitsuba_modules()
        images = []
        with dr.suspend_grad(), one_drjit_thread():
            for b in range(verts_person.shape[0]):
                self._set_vertices({"person": verts_person[b], "object": verts_object[b]}, grad=False)
                img = mi.render(self._scene, seed=self._seeds(seed)[0], spp=self.cfg.spp)
                images.append(torch.from_numpy(np.array(img)[..., :2]).permute(2, 0, 1))
        return torch.stack(images).to(verts_person.device)

    def render_backward(
        self, verts_person: torch.Tensor, verts_object: torch.Tensor, grad_image: torch.Tensor, seed: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Vector-Jacobian product: (B, 2, H, W) image gradient → gradients of the two vertex tensors."""
        grads_p, grads_o = [], []
        with one_drjit_thread():
            for b in range(verts_person.shape[0]):
                g = grad_image[b].detach().to("cpu", torch.float32)
                if not torch.any(g != 0):
                    grads_p.append(torch.zeros(verts_person.shape[1:]))
                    grads_o.append(torch.zeros(verts_object.shape[1:]))
                    continue
                buffers = self._set_vertices(
                    {"person": verts_person[b], "object": verts_object[b]}, grad=True
                )
                gp, go = self._element_vjp(buffers, g, seed)
                grads_p.append(gp)
                grads_o.append(go)
        dev = verts_person.device
        return torch.stack(grads_p).to(dev), torch.stack(grads_o).to(dev)

    def _element_vjp(
        self, buffers: dict[str, Any], grad_image: torch.Tensor, seed: int
    ) -> list[torch.Tensor]:
        """(2, H, W) image gradient → [(Vp, 3), (Vo, 3)] vertex gradients of the element the scene holds now;
        ``buffers`` are its grad-enabled vertex buffers (:meth:`_set_vertices`), disabled afterwards."""
        mi, dr = mitsuba_modules()
        grad_in = np.zeros((self.cfg.height, self.cfg.width, 3), dtype=np.float32)
        grad_in[..., :2] = grad_image.detach().to("cpu", torch.float32).permute(1, 2, 0).numpy()
        self._scene.integrator().render_backward(
            self._scene, self._params, mi.TensorXf(grad_in), seed=self._seeds(seed)[1], spp=self.cfg.grad_spp
        )
        out = []
        for role in _ROLES:
            grad = np.array(dr.grad(buffers[role]), dtype=np.float32).reshape(-1, 3)
            # A degenerate (zero-length) silhouette edge yields 0/0; it carries no derivative.
            out.append(torch.from_numpy(np.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)))
            dr.disable_grad(buffers[role])
        return out

    def render_mse(
        self,
        verts_person: torch.Tensor,
        verts_object: torch.Tensor,
        target: torch.Tensor,
        seed: int,
        grad: bool,
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """Per-sample mean squared error against ``target`` with its vertex gradients, in one pass.

        (B, Vp, 3), (B, Vo, 3) canonical-frame vertices, (B, 2, H, W) target → (B,) MSE, the (B, 2, H, W)
        images and, with ``grad``, d MSE_b / d vertices ((B, Vp, 3), (B, Vo, 3)), else None. Each element's
        gradient pass runs while the scene still holds its vertices, so the acceleration structure (the
        bulk of a call's cost for a ~14k-vertex body) is built once per element instead of twice.
        """
        with one_drjit_thread():
            return self._render_mse(verts_person, verts_object, target, seed, grad)

    def _render_mse(self, verts_person, verts_object, target, seed: int, grad: bool):
        mi, dr = mitsuba_modules()
        losses, images, grads_p, grads_o = [], [], [], []
        for b in range(verts_person.shape[0]):
            buffers = self._set_vertices({"person": verts_person[b], "object": verts_object[b]}, grad=grad)
            with dr.suspend_grad():
                img = mi.render(self._scene, seed=self._seeds(seed)[0], spp=self.cfg.spp)
            img = torch.from_numpy(np.array(img)[..., :2]).permute(2, 0, 1)
            diff = img - target[b].detach().to("cpu", torch.float32)
            losses.append(diff.square().mean())
            images.append(img)
            if grad:
                gp, go = self._element_vjp(buffers, diff * (2.0 / diff.numel()), seed)
                grads_p.append(gp)
                grads_o.append(go)
        dev = verts_person.device
        vjp = (torch.stack(grads_p).to(dev), torch.stack(grads_o).to(dev)) if grad else None
        return torch.stack(losses).to(dev), torch.stack(images).to(dev), vjp

    # --------------------------------------------------------------------------- public call
    def __call__(
        self,
        verts_person: torch.Tensor,
        verts_object: torch.Tensor,
        K: torch.Tensor,
        R_wc: torch.Tensor,
        t_wc: torch.Tensor,
        *,
        seed: int | None = None,
    ) -> torch.Tensor:
        """Silhouettes of world-frame meshes seen by OpenCV cameras.

        ``verts_person`` (B, Vp, 3), ``verts_object`` (B, Vo, 3) world frame, metres; ``K`` (B, 3, 3) or
        (3, 3) pixels; ``R_wc`` (B, 3, 3) or (3, 3), ``t_wc`` (B, 3) or (3,) world → camera
        (``x_cam = R_wc x + t_wc``). Returns (B, 2, H, W) float32 in [0, 1]: channel 0 the visible
        person, channel 1 the visible object, per-pixel covered fractions. ``seed`` overrides
        ``cfg.seed`` (vary it across optimisation steps to decorrelate the noise).
        """
        seed, vp, vo = self._fold(verts_person, verts_object, K, R_wc, t_wc, seed)
        return _SilhouetteFunction.apply(self, seed, vp, vo)

    def mse(
        self,
        verts_person: torch.Tensor,
        verts_object: torch.Tensor,
        K: torch.Tensor,
        R_wc: torch.Tensor,
        t_wc: torch.Tensor,
        target: torch.Tensor,
        *,
        seed: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample mean squared error of the silhouettes against ``target`` (B, 2, H, W): (B,) loss,
        differentiable like :meth:`__call__`, and the (B, 2, H, W) images (no gradient).

        Equal to ``((self(...) - target) ** 2).mean((1, 2, 3))`` with the same seed, value and gradient,
        but the gradient pass runs inside the forward, once per element while its scene is still built
        (:meth:`render_mse`), so use it where the loss is this MSE. Other arguments as :meth:`__call__`.
        """
        seed, vp, vo = self._fold(verts_person, verts_object, K, R_wc, t_wc, seed)
        shape = (vp.shape[0], 2, self.cfg.height, self.cfg.width)
        if not isinstance(target, torch.Tensor) or tuple(target.shape) != shape:
            got = tuple(target.shape) if isinstance(target, torch.Tensor) else type(target).__name__
            raise ValueError(f"target: expected a tensor of shape {shape}, got {got}")
        grad = torch.is_grad_enabled() and (vp.requires_grad or vo.requires_grad)
        return _SilhouetteMSEFunction.apply(self, seed, grad, vp, vo, target)

    def _fold(
        self,
        verts_person: torch.Tensor,
        verts_object: torch.Tensor,
        K: torch.Tensor,
        R_wc: torch.Tensor,
        t_wc: torch.Tensor,
        seed: int | None,
    ) -> tuple[int, torch.Tensor, torch.Tensor]:
        """Check the inputs of :meth:`__call__`; return the seed and the canonical-frame vertices."""
        for name, v, faces in (
            ("verts_person", verts_person, self._faces["person"]),
            ("verts_object", verts_object, self._faces["object"]),
        ):
            if (
                not isinstance(v, torch.Tensor)
                or v.ndim != 3
                or v.shape[-1] != 3
                or not v.is_floating_point()
            ):
                got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
                raise ValueError(f"{name}: expected a float tensor of shape (B, V, 3), got {got}")
            if v.shape[1] <= faces.max():
                raise ValueError(
                    f"{name}: faces index vertex {faces.max()}, but only {v.shape[1]} vertices given"
                )
        batch = verts_person.shape[0]
        if batch == 0:
            raise ValueError("verts_person: expected a batch of at least one mesh, got B = 0")
        if verts_object.shape[0] != batch:
            raise ValueError(f"verts_object: batch size {verts_object.shape[0]} != verts_person's {batch}")
        K = _batched("K", K, (3, 3), batch)
        R_wc = _batched("R_wc", R_wc, (3, 3), batch)
        t_wc = _batched("t_wc", t_wc, (3,), batch)
        seed = self.cfg.seed if seed is None else int(seed)
        if not 0 <= seed < 2**32:
            raise ValueError(f"seed: expected an int in [0, 2**32), got {seed}")

        ck = torch.as_tensor(self.cfg.canonical_K, dtype=torch.float32, device=verts_person.device)
        vp, vo = (
            fold_camera(v.float(), K.float(), R_wc.float(), t_wc.float(), ck)
            for v in (verts_person, verts_object)
        )
        return seed, vp, vo


class _SilhouetteFunction(torch.autograd.Function):
    """Renders in forward; in backward sets each element's vertices again and runs the projective pass."""

    @staticmethod
    def forward(
        ctx, renderer: SilhouetteRenderer, seed: int, vp: torch.Tensor, vo: torch.Tensor
    ) -> torch.Tensor:
        ctx.renderer = renderer
        ctx.seed = seed
        ctx.save_for_backward(vp, vo)
        return renderer.render_primal(vp, vo, seed)

    @staticmethod
    def backward(
        ctx, grad_image: torch.Tensor
    ) -> tuple[None, None, torch.Tensor | None, torch.Tensor | None]:
        vp, vo = ctx.saved_tensors
        if not (ctx.needs_input_grad[2] or ctx.needs_input_grad[3]):
            return None, None, None, None
        gp, go = ctx.renderer.render_backward(vp, vo, grad_image, ctx.seed)
        return None, None, gp.to(vp.dtype), go.to(vo.dtype)


class _SilhouetteMSEFunction(torch.autograd.Function):
    """Per-sample MSE whose vertex gradients are computed in forward (see :meth:`SilhouetteRenderer.mse`);
    backward only scales them by the incoming (B,) loss gradient."""

    @staticmethod
    def forward(
        ctx,
        renderer: SilhouetteRenderer,
        seed: int,
        grad: bool,
        vp: torch.Tensor,
        vo: torch.Tensor,
        target: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        loss, images, vjp = renderer.render_mse(vp, vo, target, seed, grad)
        ctx.vjp = vjp
        ctx.mark_non_differentiable(images)
        return loss, images

    @staticmethod
    def backward(
        ctx, grad_loss: torch.Tensor, _grad_images: torch.Tensor | None
    ) -> tuple[None, None, None, torch.Tensor | None, torch.Tensor | None, None]:
        if ctx.vjp is None:
            return None, None, None, None, None, None
        gp, go = ctx.vjp
        w = grad_loss[:, None, None]
        return None, None, None, (gp * w).to(grad_loss.dtype), (go * w).to(grad_loss.dtype), None


def render_silhouettes(
    faces_person: np.ndarray,
    faces_object: np.ndarray,
    verts_person: torch.Tensor,
    verts_object: torch.Tensor,
    K: torch.Tensor,
    R_wc: torch.Tensor,
    t_wc: torch.Tensor,
    cfg: SilhouetteConfig,
) -> torch.Tensor:
    """One-off functional form of :class:`SilhouetteRenderer` (builds a scene per call; reuse a
    renderer inside loops). Shapes as in :meth:`SilhouetteRenderer.__call__`; returns (B, 2, H, W)."""
    return SilhouetteRenderer(faces_person, faces_object, cfg)(verts_person, verts_object, K, R_wc, t_wc)
