"""One object-template library per dataset: which mesh each object name means, and where it came from.

A template is either **procedural** (built by name, :func:`hoi.objects.make_default_object`) or a
**mesh file** (a dataset's scan, e.g. BEHAVE ``objects/chairwood/chairwood_f2500.ply``). The library is
stored with a rendered dataset as ``templates.json``, and user meshes are copied into the dataset's
``templates/`` folder, so the dataset is self-contained: a later reader (``--source dataset``, ``invoke
latent``, the trainer, the evaluator) gets the same vertices in the same order — which matters, since
anchors are vertex indices (docs/method.md §2).

``templates.json``::

    {"format_version": 1,
     "templates": {"chairwood": {"kind": "mesh", "path": "templates/chairwood.ply", "sha256": "…"},
                   "boxsmall": {"kind": "procedural"}}}

Mesh paths are relative to the dataset folder; the hash is checked on load, so a changed file is caught.
"""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from hoi.io.atomic import atomic_path, atomic_write_json
from hoi.io.bounds import read_json
from hoi.objects import DEFAULT_OBJECTS, ObjectTemplate, load_object_mesh, make_default_object

__all__ = ["TEMPLATES_DIR", "TEMPLATES_FILE", "TemplateLibrary", "TemplateRecord"]

TEMPLATES_FILE = "templates.json"
TEMPLATES_DIR = "templates"
_FORMAT_VERSION = 1


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class TemplateRecord:
    """Where one template comes from. ``path`` is absolute in memory; ``sha256`` of the file when known."""

    name: str
    kind: Literal["procedural", "mesh"]
    path: Path | None = None
    sha256: str | None = None

    def load(self) -> ObjectTemplate:
        if self.kind == "procedural":
            return make_default_object(self.name)
        if self.path is None:  # not an assert: a record built by hand must fail clearly under python -O too
            raise ValueError(f"template {self.name!r}: a 'mesh' record needs a path")
        if self.sha256 is not None and self.path.is_file() and _sha256(self.path) != self.sha256:
            raise ValueError(
                f"{self.path}: template {self.name!r} differs from the file recorded with the dataset "
                "(sha256 mismatch); restore it or re-render the dataset"
            )
        return load_object_mesh(self.path, name=self.name)


class TemplateLibrary:
    """Object name → template, with its provenance; templates are built or loaded once, on first use.

    ``procedural_fallback``: an unrecorded name that is a procedural object resolves to it (and is then
    recorded). Off for a library read from a dataset that has ``templates.json``: every name there must
    be recorded, so a BEHAVE-derived dataset never silently swaps in a stand-in.
    """

    def __init__(self, records: dict[str, TemplateRecord] | None = None, *, procedural_fallback: bool = True):
        self.records: dict[str, TemplateRecord] = dict(records or {})
        self.procedural_fallback = procedural_fallback
        self._cache: dict[str, ObjectTemplate] = {}

    # --- building ---------------------------------------------------------------------------------

    @classmethod
    def procedural(cls, names=()) -> TemplateLibrary:
        lib = cls()
        for name in names:
            lib.add_procedural(name)
        return lib

    def add_procedural(self, name: str) -> None:
        if name not in DEFAULT_OBJECTS:
            raise KeyError(f"unknown object {name!r}; procedural objects are {sorted(DEFAULT_OBJECTS)}")
        self._add(TemplateRecord(name, "procedural"))

    def add_mesh(self, name: str, path: str | Path) -> None:
        """Record a mesh file for ``name`` (checked to exist; loaded on first use)."""
        path = Path(path).resolve()
        if not path.is_file():
            raise FileNotFoundError(f"object mesh {path} does not exist (template {name!r})")
        self._add(TemplateRecord(name, "mesh", path, _sha256(path)))

    def _add(self, rec: TemplateRecord) -> None:
        old = self.records.get(rec.name)
        if old is not None and (old.kind, old.sha256) != (rec.kind, rec.sha256):
            raise ValueError(
                f"template {rec.name!r}: two different meshes for one name ({old.path or old.kind} and "
                f"{rec.path or rec.kind})"
            )
        self.records.setdefault(rec.name, rec)

    # --- resolving --------------------------------------------------------------------------------

    def names(self) -> list[str]:
        return sorted(self.records)

    def __contains__(self, name: str) -> bool:
        return name in self.records or (self.procedural_fallback and name in DEFAULT_OBJECTS)

    def record(self, name: str) -> TemplateRecord:
        if name not in self.records:
            if self.procedural_fallback and name in DEFAULT_OBJECTS:
                self.add_procedural(name)
            else:
                known = self.names() or "none"
                hint = f" (procedural objects: {sorted(DEFAULT_OBJECTS)})" if self.procedural_fallback else ""
                raise KeyError(f"no template for object {name!r}; recorded templates: {known}{hint}")
        return self.records[name]

    def get(self, name: str) -> ObjectTemplate:
        """The centred template of ``name``."""
        if name not in self._cache:
            self._cache[name] = self.record(name).load()
        return self._cache[name]

    __getitem__ = get

    def subset(self, names) -> dict[str, ObjectTemplate]:
        """``{name: template}`` for ``names`` (e.g. for :func:`hoi.latent_build.build_latent_space`)."""
        return {n: self.get(n) for n in sorted(set(names))}

    # --- storing with a dataset ------------------------------------------------------------------

    def to_json(self, root: Path) -> dict:
        """The ``templates.json`` content, mesh paths relative to ``root`` (they must lie inside it)."""
        out = {}
        for name in self.names():
            rec = self.records[name]
            if rec.kind == "procedural":
                out[name] = {"kind": "procedural"}
            else:
                rel = Path(rec.path).resolve().relative_to(Path(root).resolve())
                out[name] = {"kind": "mesh", "path": rel.as_posix(), "sha256": rec.sha256}
        return {"format_version": _FORMAT_VERSION, "templates": out}

    def save(self, root: str | Path) -> Path:
        """Copy every mesh into ``root/templates/`` and write ``root/templates.json`` (both atomically).

        Returns the path of ``templates.json``. The library's records then point at the copies.
        """
        root = Path(root)
        copied: dict[str, TemplateRecord] = {}
        for name in self.names():
            rec = self.records[name]
            if rec.kind == "mesh":
                target = root / TEMPLATES_DIR / f"{_safe_file_name(name)}{rec.path.suffix.lower()}"
                if target.resolve() != Path(rec.path).resolve():
                    target.parent.mkdir(parents=True, exist_ok=True)
                    if not (target.is_file() and _sha256(target) == rec.sha256):
                        with atomic_path(target) as tmp:
                            shutil.copyfile(rec.path, tmp)
                rec = TemplateRecord(name, "mesh", target.resolve(), rec.sha256)
            copied[name] = rec
        self.records = copied
        path = root / TEMPLATES_FILE
        atomic_write_json(path, self.to_json(root))
        return path

    @classmethod
    def load(cls, root: str | Path) -> TemplateLibrary:
        """The library stored in dataset folder ``root``.

        A dataset written before ``templates.json`` existed gets a procedural library (that is what it
        was rendered with, unless it came from BEHAVE / InterCap: such names then fail with a clear error).
        """
        root = Path(root)
        path = root / TEMPLATES_FILE
        if not path.is_file():
            return cls()
        try:
            data = read_json(path)
        except (OSError, ValueError) as err:
            raise ValueError(f"{path}: unreadable template list ({err})") from err
        if not isinstance(data, dict) or not isinstance(data.get("templates"), dict):
            raise ValueError(f"{path}: field 'templates' must be an object of name → record")
        records = {}
        for name, d in data["templates"].items():
            where = f"{path}: templates.{name}"
            if not isinstance(d, dict) or d.get("kind") not in ("procedural", "mesh"):
                raise ValueError(f"{where}: field 'kind' must be 'procedural' or 'mesh'")
            if d["kind"] == "procedural":
                if name not in DEFAULT_OBJECTS:
                    raise ValueError(f"{where}: {name!r} is not a procedural object")
                records[name] = TemplateRecord(name, "procedural")
                continue
            rel = d.get("path")
            if not isinstance(rel, str) or not rel:
                raise ValueError(f"{where}: field 'path' must be a relative file path")
            mesh = (root / rel).resolve()
            if Path(rel).is_absolute() or not mesh.is_relative_to(root.resolve()):
                raise ValueError(f"{where}: field 'path' {rel!r} points outside the dataset folder")
            if not mesh.is_file():
                raise FileNotFoundError(f"{where}: mesh {mesh} is missing")
            sha = d.get("sha256")
            records[name] = TemplateRecord(name, "mesh", mesh, sha if isinstance(sha, str) else None)
        return cls(records, procedural_fallback=False)


def _safe_file_name(name: str) -> str:
    """A file name for an object name (names come from dataset folders: keep them plain)."""
    safe = "".join(c if c.isalnum() or c in "_-." else "_" for c in name).lstrip(".")
    return safe or "object"
