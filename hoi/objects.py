"""Object templates: procedural defaults that resemble BEHAVE's objects, and user meshes.

Every template is mean-centred on load (docs/method.md §0): ``vertices ← vertices − mean(vertices)``, and all
object poses refer to the centred copy. ``offset`` keeps the removed mean so that a BEHAVE-style fit
(which acts on the centred template) can be related back to the file on disk.

The defaults are built from trimesh primitives, unioned with manifold3d so they are watertight, and
subdivided to edges of at most ``max_edge`` metres so that vertex-indexed anchors (docs/method.md §2: the first
vertex of each sampled face) are spread over the surface, as on BEHAVE's ~500-vertex scans.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

__all__ = ["DEFAULT_OBJECTS", "ObjectTemplate", "load_object_mesh", "make_default_object"]


@dataclass(frozen=True)
class ObjectTemplate:
    """A centred template. vertices (V, 3) float64 metres; faces (F, 3) int64; offset (3,) removed mean."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    offset: np.ndarray
    source: str = "procedural"

    @property
    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @property
    def extent(self) -> np.ndarray:
        """(3,) axis-aligned size in metres."""
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)


def _centred(name: str, vertices: np.ndarray, faces: np.ndarray, source: str) -> ObjectTemplate:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    offset = vertices.mean(axis=0)
    return ObjectTemplate(name=name, vertices=vertices - offset, faces=faces, offset=offset, source=source)


def load_object_mesh(path: str | Path, name: str | None = None) -> ObjectTemplate:
    """Load a user mesh (PLY/OBJ/…, e.g. BEHAVE ``*_f1000.ply``), keeping the vertex order, and centre it.

    Raises FileNotFoundError for a missing file and ValueError naming the file for one that cannot be
    read, has no faces, vertices that are not (V, 3) finite numbers, or face indices outside [0, V).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"object mesh {path} does not exist")
    if path.stat().st_size > MAX_MESH_BYTES:
        raise ValueError(f"{path}: {path.stat().st_size / 2**20:.0f} MiB is too large for an object template")
    if path.suffix.lower() == ".obj":
        _check_obj_vertices(path)
    try:
        # process=False: keep vertex order and duplicates, since anchors are vertex indices (docs/datasets.md §1.10).
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:
        raise ValueError(f"{path}: cannot read mesh ({type(err).__name__}: {err})") from err
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))))
    if faces.ndim != 2 or len(faces) == 0:
        raise ValueError(f"{path}: field 'faces' is empty; an object template needs a triangle mesh")
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))))
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3:
        raise ValueError(f"{path}: field 'vertices' has shape {vertices.shape}; expected (V, 3) with V >= 3")
    if not np.isfinite(vertices).all():
        raise ValueError(f"{path}: field 'vertices' contains NaN or inf")
    if faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{path}: field 'faces' has shape {faces.shape}; expected (F, 3) vertex indices")
    bad = (faces < 0) | (faces >= len(vertices))
    if bad.any():
        face = int(np.flatnonzero(bad.any(axis=1))[0])
        raise ValueError(
            f"{path}: field 'faces' row {face} is {faces[face].tolist()}; indices must lie in [0, {len(vertices)})"
        )
    return _centred(name or path.stem, vertices, faces, source=str(path))


MAX_MESH_BYTES = 512 << 20
_OBJ_VERTEX_WIDTHS = (3, 4, 6, 7)  # x y z [w] | x y z r g b [a]


def _check_obj_vertices(path: Path) -> None:
    # trimesh reads an OBJ with a short `v` line as a 2-D mesh; name the line instead.
    with path.open("rb") as f:
        for number, line in enumerate(f, 1):
            if line.startswith(b"v ") or line.startswith(b"v\t"):
                width = len(line.split()) - 1
                if width not in _OBJ_VERTEX_WIDTHS:
                    raise ValueError(
                        f"{path}:{number}: vertex line has {width} numbers; expected x y z (optionally w or rgb)"
                    )


# --- procedural defaults ------------------------------------------------------------------------------


def _box(size, centre=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=size)
    m.apply_translation(centre)
    return m


def _cyl(radius, height, centre=(0.0, 0.0, 0.0), sections=32) -> trimesh.Trimesh:
    """Vertical (y-axis) cylinder."""
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    m.apply_translation(centre)
    return m


def _union(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.boolean.union(parts, engine="manifold") if len(parts) > 1 else parts[0]


def _chair() -> trimesh.Trimesh:
    legs = [_cyl(0.02, 0.45, (x, -0.225, z), 12) for x in (-0.19, 0.19) for z in (-0.19, 0.19)]
    seat = _box((0.44, 0.04, 0.44), (0, 0.02, 0))
    back = _box((0.44, 0.45, 0.03), (0, 0.265, -0.205))
    return _union([*legs, seat, back])


def _stool() -> trimesh.Trimesh:
    legs = [_cyl(0.018, 0.42, (x, -0.21, z), 12) for x, z in ((0.12, 0.0), (-0.06, 0.104), (-0.06, -0.104))]
    return _union([*legs, _cyl(0.17, 0.04, (0, 0.02, 0))])


def _table() -> trimesh.Trimesh:
    legs = [_box((0.04, 0.5, 0.04), (x, -0.25, z)) for x in (-0.26, 0.26) for z in (-0.21, 0.21)]
    return _union([*legs, _box((0.6, 0.03, 0.5), (0, 0.015, 0))])


def _backpack() -> trimesh.Trimesh:
    body = _box((0.30, 0.42, 0.16))
    pocket = _box((0.22, 0.18, 0.06), (0, -0.08, 0.10))
    top = _cyl(0.08, 0.16, (0, 0.21, 0), 16)
    top.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1], point=(0, 0.21, 0)))
    return _union([body, pocket, top])


def _suitcase() -> trimesh.Trimesh:
    shell = _box((0.42, 0.62, 0.22))
    handle = _union(
        [
            _box((0.14, 0.025, 0.03), (0, 0.35, 0)),
            *[_box((0.02, 0.04, 0.03), (x, 0.325, 0)) for x in (-0.06, 0.06)],
        ]
    )
    return _union([shell, handle])


def _trashbin() -> trimesh.Trimesh:
    # A slightly tapered bin: a cone frustum via scaled cylinder top ring.
    m = _cyl(0.16, 0.5, sections=40)
    top = m.vertices[:, 1] > 0
    m.vertices[top, 0] *= 1.15
    m.vertices[top, 2] *= 1.15
    return m


DEFAULT_OBJECTS: dict[str, Callable[[], trimesh.Trimesh]] = {
    "boxsmall": lambda: _box((0.25, 0.22, 0.25)),
    "boxmedium": lambda: _box((0.38, 0.32, 0.38)),
    "boxlarge": lambda: _box((0.55, 0.48, 0.55)),
    "basketball": lambda: trimesh.creation.icosphere(subdivisions=3, radius=0.12),
    "yogaball": lambda: trimesh.creation.icosphere(subdivisions=4, radius=0.32),
    "stool": _stool,
    "chair": _chair,
    "tablesmall": _table,
    "backpack": _backpack,
    "suitcase": _suitcase,
    "keyboard": lambda: _box((0.45, 0.03, 0.15)),
    "trashbin": _trashbin,
    "yogamat": lambda: _box((0.61, 0.01, 1.73)),
}


def make_default_object(name: str, *, max_edge: float = 0.06) -> ObjectTemplate:
    """Build a procedural template by name (see :data:`DEFAULT_OBJECTS`), centred, metres."""
    if name not in DEFAULT_OBJECTS:
        raise KeyError(f"unknown object {name!r}; procedural objects are {sorted(DEFAULT_OBJECTS)}")
    mesh = DEFAULT_OBJECTS[name]()
    vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge)
    mesh = trimesh.Trimesh(vertices, faces, process=True)  # merge duplicate vertices from subdivision
    return _centred(name, mesh.vertices, mesh.faces, source="procedural")
