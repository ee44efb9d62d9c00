"""3MF input: the triangles of every build item of a 3MF package, in millimetres.

3MF (3D Manufacturing Format, Core Specification 1.x) is a ZIP package: ``_rels/.rels`` names the
model part (usually ``3D/3dmodel.model``) by the relationship type below; the model lists
``<object>`` resources, each a ``<mesh>`` (``<vertices>``/``<triangles>``) or ``<components>``
(other objects under a transform), and a ``<build>`` whose ``<item>`` elements place objects on
the plate.  A transform is twelve numbers ``m00 m01 m02 m10 m11 m12 m20 m21 m22 m30 m31 m32``
applied to row vectors, ``[x y z 1] M``.  The model's ``unit`` scales to millimetres.  Components
may point into other model parts with the Production extension's ``p:path`` (as OrcaSlicer and
Bambu Studio write).  PrusaSlicer's own project settings (``Metadata/*.config``) are not read.
"""

from __future__ import annotations

import io
import posixpath
import xml.etree.ElementTree as ET
import zipfile

import numpy as np

from .errors import UserError

MODEL_REL = "http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"
PROD_NS = "http://schemas.microsoft.com/3dmanufacturing/production/2015/06"
UNITS = {"micron": 0.001, "millimeter": 1.0, "centimeter": 10.0, "inch": 25.4, "foot": 304.8, "meter": 1000.0}
MAX_UNPACKED = 2 << 30          # bytes: refuse packages that would unpack to more (a ZIP bomb)
MAX_DEPTH = 32                  # components nested deeper than this are a cycle


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _transform(text: str | None, where: str) -> np.ndarray:
    """The 4 x 3 matrix of a 3MF transform attribute (identity when absent)."""
    if not text:
        return np.vstack([np.eye(3), np.zeros((1, 3))])
    try:
        m = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        m = np.zeros(0)
    if m.size != 12 or not np.all(np.isfinite(m)):
        raise UserError(f"{where}: a transform needs 12 numbers, got '{text[:60]}'")
    return m.reshape(4, 3)


class _Package:
    def __init__(self, path, data: bytes):
        self.path = path
        try:
            self.zip = zipfile.ZipFile(io.BytesIO(data))
        except zipfile.BadZipFile:
            raise UserError(f"{path}: not a 3MF file (a 3MF is a ZIP package; export it again)") from None
        if sum(i.file_size for i in self.zip.infolist()) > MAX_UNPACKED:
            raise UserError(f"{path}: the 3MF package would unpack to more than {MAX_UNPACKED >> 30} GiB")
        self.names = {n.lstrip("/"): n for n in self.zip.namelist()}
        self.models: dict[str, tuple[float, dict]] = {}

    def read(self, name: str) -> bytes:
        key = name.lstrip("/")
        if key not in self.names:
            raise UserError(f"{self.path}: the 3MF package has no part '/{key}'")
        return self.zip.read(self.names[key])

    def root_model(self) -> str:
        try:
            rels = ET.fromstring(self.read("_rels/.rels"))
        except (UserError, ET.ParseError):
            rels = None
        if rels is not None:
            for rel in rels:
                if rel.get("Type") == MODEL_REL and rel.get("Target"):
                    return rel.get("Target").lstrip("/")
        if "3D/3dmodel.model" in self.names:
            return "3D/3dmodel.model"
        raise UserError(f"{self.path}: no 3D model in the 3MF package (no 3dmodel relationship in _rels/.rels)")

    def model(self, name: str) -> tuple[float, dict, list]:
        """(unit scale, objects by id, build items) of one model part."""
        if name in self.models:
            return self.models[name]
        where = f"{self.path}: /{name}"
        try:
            root = ET.fromstring(self.read(name))
        except ET.ParseError as exc:
            raise UserError(f"{where}: not valid XML ({exc})") from None
        if _local(root.tag) != "model":
            raise UserError(f"{where}: not a 3MF model (its root is <{_local(root.tag)}>)")
        unit = root.get("unit", "millimeter")
        if unit not in UNITS:
            raise UserError(f"{where}: unknown unit '{unit}' (one of {', '.join(UNITS)})")
        objects, items = {}, []
        for el in root:
            if _local(el.tag) == "resources":
                for obj in el:
                    if _local(obj.tag) == "object":
                        objects[obj.get("id")] = obj
            elif _local(el.tag) == "build":
                items = [it for it in el if _local(it.tag) == "item"]
        out = (UNITS[unit], objects, items)
        self.models[name] = out
        return out

    def triangles(self, name: str, oid: str, m: np.ndarray, depth: int, parts: list) -> None:
        """Append (vertices (N, 3) mm, faces) of object oid of model part name under transform m."""
        where = f"{self.path}: /{name}"
        if depth > MAX_DEPTH:
            raise UserError(f"{where}: components nested more than {MAX_DEPTH} deep (a cycle?)")
        scale, objects, _ = self.model(name)
        obj = objects.get(oid)
        if obj is None:
            raise UserError(f"{where}: the build refers to object {oid}, which the model does not define")
        for child in obj:
            tag = _local(child.tag)
            if tag == "mesh":
                verts = tris = None
                for sub in child:
                    if _local(sub.tag) == "vertices":
                        verts = sub
                    elif _local(sub.tag) == "triangles":
                        tris = sub
                if verts is None or tris is None:
                    raise UserError(f"{where}: object {oid} has a mesh without vertices or triangles")
                try:
                    v = np.array([(float(e.get("x")), float(e.get("y")), float(e.get("z"))) for e in verts],
                                 dtype=np.float64).reshape(-1, 3)
                    f = np.array([(int(e.get("v1")), int(e.get("v2")), int(e.get("v3"))) for e in tris],
                                 dtype=np.int64).reshape(-1, 3)
                except (TypeError, ValueError):
                    raise UserError(f"{where}: object {oid} has a vertex or triangle that is not numbers") from None
                if len(f) and (f.min() < 0 or f.max() >= len(v)):
                    raise UserError(f"{where}: object {oid} has a triangle naming a vertex it does not have "
                                    f"(it has {len(v)})")
                v = v * scale
                parts.append((np.hstack([v, np.ones((len(v), 1))]) @ m, f))
            elif tag == "components":
                for comp in child:
                    if _local(comp.tag) != "component":
                        continue
                    target = comp.get(f"{{{PROD_NS}}}path")
                    target = posixpath.normpath(target).lstrip("/") if target else name
                    t = _transform(comp.get("transform"), where)
                    t[3] *= scale           # the translation is in the unit of the part that holds it
                    self.triangles(target, comp.get("objectid"), _compose(t, m), depth + 1, parts)


def _compose(inner: np.ndarray, outer: np.ndarray) -> np.ndarray:
    """The 4 x 3 transform of applying inner, then outer (row vectors)."""
    a = np.vstack([inner.T, [0.0, 0.0, 0.0, 1.0]]).T                       # 4 x 4
    b = np.vstack([outer.T, [0.0, 0.0, 0.0, 1.0]]).T
    return (a @ b)[:, :3]


def parse_3mf(path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) in mm and faces (F, 3) of every build item of a 3MF package, placed as the
    build places them (the items are one part: the slicer places it on the bed as a whole)."""
    pkg = _Package(path, data)
    root = pkg.root_model()
    scale, _, items = pkg.model(root)
    if not items:
        raise UserError(f"{path}: the 3MF model has no build items (nothing to print)")
    parts: list = []
    for it in items:
        m = _transform(it.get("transform"), f"{path}: /{root}")
        m[3] *= scale                             # the build's translation is in the root model's unit
        target = it.get(f"{{{PROD_NS}}}path")
        target = posixpath.normpath(target).lstrip("/") if target else root
        pkg.triangles(target, it.get("objectid"), m, 0, parts)
    if not parts:
        raise UserError(f"{path}: the 3MF model holds no triangles")
    offset = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    vertices = np.concatenate([v for v, _ in parts])
    faces = np.concatenate([f + o for (_, f), o in zip(parts, offset)])
    return vertices, faces
