"""3MF input: the triangles of every build item of a 3MF package, in millimetres.

3MF (3D Manufacturing Format, Core Specification 1.x) is a ZIP package: ``_rels/.rels`` names the
model part (usually ``3D/3dmodel.model``) by the relationship type below; the model lists
``<object>`` resources, each a ``<mesh>`` (``<vertices>``/``<triangles>``) or ``<components>``
(other objects under a transform), and a ``<build>`` whose ``<item>`` elements place objects on
the plate.  A transform is twelve numbers ``m00 m01 m02 m10 m11 m12 m20 m21 m22 m30 m31 m32``
applied to row vectors, ``[x y z 1] M``.  The model's ``unit`` scales to millimetres.  Components
may point into other model parts with the Production extension's ``p:path`` (as OrcaSlicer and
Bambu Studio write).  A transform that mirrors (negative determinant) reverses the faces, as the
Core spec's 3.3 asks ("the resultant shape MUST NOT change the sign of its volume").

Of the slicers' project settings (``Metadata/*.config``) only what says which triangles are plastic
is read. PrusaSlicer writes all the volumes of an object into its one mesh and lists them in
``Metadata/Slic3r_PE_model.config`` (``<object id><volume firstid lastid>`` with ``volume_type``,
or ``modifier`` = 1 in older files); Bambu Studio and OrcaSlicer write each volume as a component
and list it in ``Metadata/model_settings.config`` (``<object id><part id subtype>``, the part's id
the component's objectid). Modifiers and support blockers and enforcers are left out (with a
note); a negative volume is cut out of the part's cross-sections (``Mesh.cut``, ``slicer.layers``). A build item marked
``printable="0"`` (as all three write it, unprefixed; not in the Core spec) is left out too.

The model parts are parsed as they unpack (expat, a MiB at a time), keeping only the objects'
vertices and triangles (packed arrays), their components and the build's items: memory follows the
mesh, not its XML. A package past what any slicer writes is refused with one line (a ZIP bomb packs
1.5 GB of XML comment into 1.5 MB): more than :data:`MAX_MODEL_XML` bytes of XML as it really
unpacks, more than :data:`MAX_TOKEN` in one tag or comment, entity declarations, more than
:data:`MAX_PLACED` triangles or :data:`MAX_INSTANCES` objects placed (components nested many times
over), or parts that do not unpack (a bad CRC).
"""

from __future__ import annotations

import array
import io
import posixpath
import zipfile
import zlib
from xml.parsers import expat

import numpy as np

from .errors import UserError

MODEL_REL = "http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"
PROD_NS = "http://schemas.microsoft.com/3dmanufacturing/production/2015/06"
UNITS = {"micron": 0.001, "millimeter": 1.0, "centimeter": 10.0, "inch": 25.4, "foot": 304.8, "meter": 1000.0}
# A model part's XML, in all the parts one package has read: a 10-million-triangle mesh as PrusaSlicer
# writes it (5 M vertices of ~61 bytes, 10 M triangles of ~55) is ~860 MB, so 1 GiB is that with a
# margin of a quarter; more is not a model file a slicer would write (a ZIP bomb: 1.5 GB of XML comment
# packs into 1.5 MB). Counted as the bytes really unpack, whatever sizes the ZIP declares.
MAX_MODEL_XML = 1 << 30
# Bytes of XML between two tags (one comment, text or tag): far more than any 3MF holds (its longest,
# a painted triangle's attribute, is a few kB), and what bounds the XML parser's buffer.
MAX_TOKEN = 16 << 20
MAX_PLACED = 20_000_000         # triangles the build may place in all (instances counted), twice a big model
MAX_INSTANCES = 100_000         # objects the build may place in all: components nested 32 deep, 2 each, are 4e9
MAX_DEPTH = 32                  # components nested deeper than this are a cycle
_CHUNK = 1 << 20                # bytes unpacked and parsed at a time
CONFIGS = ("Metadata/Slic3r_PE_model.config", "Metadata/model_settings.config")     # PrusaSlicer's; Bambu's, Orca's
# Volumes that are not plastic, by the name the slicers write (ModelVolume::type_to_string; PrusaSlicer's,
# then Bambu's and Orca's); any other name is a model part, as they read it.
NOT_PARTS = {"ParameterModifier": "modifier", "NegativeVolume": "negative volume", "SupportBlocker": "support blocker",
             "SupportEnforcer": "support enforcer", "modifier_part": "modifier", "negative_part": "negative volume",
             "support_blocker": "support blocker", "support_enforcer": "support enforcer"}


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


class _Object:
    """One ``<object>`` of a model part: its meshes and component lists, in the order it lists them."""
    __slots__ = ("children",)

    def __init__(self):
        self.children: list = []         # ["mesh", vertices array('d') | None, triangles array('q') | None, bad]
        #                                    or ["components", [attribute dicts]]


class _Package:
    def __init__(self, path, data: bytes):
        self.path = path
        try:
            self.zip = zipfile.ZipFile(io.BytesIO(data))
        except zipfile.BadZipFile:
            raise UserError(f"{path}: not a 3MF file (a 3MF is a ZIP package; export it again)") from None
        self.names = {n.lstrip("/"): n for n in self.zip.namelist()}
        self.models: dict[str, tuple[float, dict, list]] = {}
        self.unpacked = 0                # bytes of XML unpacked so far, in all parts
        self.placed = self.instances = 0
        self.config: dict = {}           # the slicers' volume lists (volumes())
        self.left_out: dict = {}         # (object id, volume number) -> kind, of the volumes not printed

    def _too_big(self, key: str) -> UserError:
        return UserError(f"{self.path}: /{key} unpacks to more than {MAX_MODEL_XML >> 20} MiB of XML: not a model "
                         f"file a slicer would write (a 10-million-triangle mesh takes ~860 MB)")

    def parse(self, name: str, start, end=None) -> None:
        """Feed part ``name`` to an expat parser with these element handlers (names ``uri}local``),
        unpacking at most a MiB at a time; raises UserError past MAX_MODEL_XML bytes in all or when
        the parser holds back more than MAX_TOKEN bytes (one tag or comment that long), and ExpatError
        where it is not XML."""
        key = name.lstrip("/")
        if key not in self.names:
            raise UserError(f"{self.path}: the 3MF package has no part '/{key}'")
        if self.unpacked + self.zip.getinfo(self.names[key]).file_size > MAX_MODEL_XML:
            raise self._too_big(key)                 # as the ZIP declares it: refused before unpacking
        parser = expat.ParserCreate(namespace_separator="}")

        def no_entities(*_):
            raise UserError(f"{self.path}: /{key} declares XML entities, which no 3MF model has")

        parser.StartElementHandler = start
        if end is not None:
            parser.EndElementHandler = end
        parser.EntityDeclHandler = no_entities
        fed = 0
        try:
            with self.zip.open(self.names[key]) as fh:
                while chunk := fh.read(_CHUNK):
                    self.unpacked += len(chunk)
                    if self.unpacked > MAX_MODEL_XML:
                        raise self._too_big(key)
                    parser.Parse(chunk, False)
                    fed += len(chunk)
                    # Between calls, CurrentByteIndex is where the token the parser holds back begins.
                    if fed - max(parser.CurrentByteIndex, 0) > MAX_TOKEN:
                        raise UserError(f"{self.path}: /{key} holds more than {MAX_TOKEN >> 20} MiB of XML in one "
                                        f"tag or comment: not a model file a slicer would write")
            parser.Parse(b"", True)
        except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError) as exc:
            raise UserError(f"{self.path}: the 3MF package is damaged: /{key} cannot be unpacked ({exc}); "
                            "export it again") from None

    def root_model(self) -> str:
        if "_rels/.rels" in self.names:
            found: list[str] = []
            depth = [0]

            def start(tag, attrs):
                depth[0] += 1
                if depth[0] == 2 and not found and attrs.get("Type") == MODEL_REL and attrs.get("Target"):
                    found.append(attrs["Target"].lstrip("/"))

            def end(tag):
                depth[0] -= 1

            try:
                self.parse("_rels/.rels", start, end)
            except expat.ExpatError:
                found.clear()
            if found:
                return found[0]
        if "3D/3dmodel.model" in self.names:
            return "3D/3dmodel.model"
        raise UserError(f"{self.path}: no 3D model in the 3MF package (no 3dmodel relationship in _rels/.rels)")

    def model(self, name: str) -> tuple[float, dict, list]:
        """(unit scale, objects by id, build items' attributes) of one model part, read as it unpacks:
        nothing is kept of the XML but the objects' vertices and triangles (as packed arrays), their
        components and the build's items."""
        if name in self.models:
            return self.models[name]
        where = f"{self.path}: /{name}"
        path: list[str] = []                         # local names of the open elements
        unit = ["millimeter"]
        objects: dict = {}
        items: list = []
        obj: list = [None]                           # the open <object> (or None), its open mesh / components
        mesh: list = [None]
        comps: list = [None]

        def start(tag, attrs):
            local = tag.rsplit("}", 1)[-1]
            path.append(local)
            depth = len(path)
            if depth == 1:
                if local != "model":
                    raise UserError(f"{where}: not a 3MF model (its root is <{local}>)")
                unit[0] = attrs.get("unit", "millimeter")
                if unit[0] not in UNITS:
                    raise UserError(f"{where}: unknown unit '{unit[0]}' (one of {', '.join(UNITS)})")
            elif depth == 6 and local == "vertex" and mesh[0] is not None and path[4] == "vertices":
                try:
                    mesh[0][1].extend((float(attrs["x"]), float(attrs["y"]), float(attrs["z"])))
                except (KeyError, ValueError):
                    mesh[0][3] = True
            elif depth == 6 and local == "triangle" and mesh[0] is not None and path[4] == "triangles":
                try:
                    corners = (int(attrs["v1"]), int(attrs["v2"]), int(attrs["v3"]))
                except (KeyError, ValueError):
                    mesh[0][3] = True
                    return
                tris = mesh[0][2]
                try:
                    tris.extend(corners)
                except OverflowError:                # past any index: a vertex it does not have
                    del tris[len(tris) - len(tris) % 3:]
                    tris.extend((-1, -1, -1))
            elif depth == 3 and local == "object" and path[1] == "resources":
                obj[0] = objects[attrs.get("id")] = _Object()
            elif depth == 4 and obj[0] is not None and local == "mesh":
                mesh[0] = ["mesh", None, None, False]
                obj[0].children.append(mesh[0])
            elif depth == 5 and mesh[0] is not None and local in ("vertices", "triangles"):
                mesh[0][1 if local == "vertices" else 2] = array.array("d" if local == "vertices" else "q")
            elif depth == 4 and obj[0] is not None and local == "components":
                comps[0] = []
                obj[0].children.append(["components", comps[0]])
            elif depth == 5 and comps[0] is not None and local == "component":
                comps[0].append(attrs)
            elif depth == 2 and local == "build":
                items.clear()
            elif depth == 3 and local == "item" and path[1] == "build":
                items.append(attrs)

        def end(tag):
            depth = len(path)
            path.pop()
            if depth == 3:
                obj[0] = None
            elif depth == 4:
                mesh[0] = comps[0] = None

        try:
            self.parse(name, start, end)
        except expat.ExpatError as exc:
            raise UserError(f"{where}: not valid XML ({exc})") from None
        out = (UNITS[unit[0]], objects, items)
        self.models[name] = out
        return out

    def volumes(self) -> dict[str, list]:
        """The slicers' volume lists (:data:`CONFIGS`) by object id: [object name, [[volume type, firstid,
        lastid, part id], ...]], the type as the last of ``modifier`` and ``volume_type`` sets it."""
        out: dict = {}
        for key in CONFIGS:
            if key not in self.names:
                continue
            path: list[str] = []
            obj: list = [None]
            vol: list = [None]

            def start(tag, attrs):
                local = tag.rsplit("}", 1)[-1]
                path.append(local)
                if len(path) == 2 and local == "object":
                    obj[0] = out.setdefault(attrs.get("id"), ["", []])
                elif len(path) == 3 and obj[0] is not None and local in ("volume", "part"):
                    vol[0] = [attrs.get("subtype", ""), attrs.get("firstid"), attrs.get("lastid"), attrs.get("id")]
                    obj[0][1].append(vol[0])
                elif len(path) == 3 and obj[0] is not None and local == "metadata" and attrs.get("key") == "name":
                    obj[0][0] = attrs.get("value", "")
                elif len(path) == 4 and vol[0] is not None and local == "metadata":
                    if attrs.get("key") == "modifier":
                        vol[0][0] = "ParameterModifier" if attrs.get("value", "").strip() == "1" else ""
                    elif attrs.get("key") == "volume_type":
                        vol[0][0] = attrs.get("value", "")

            def end(tag):
                path.pop()
                if len(path) == 1:
                    obj[0] = None
                elif len(path) == 2:
                    vol[0] = None

            try:
                self.parse(key, start, end)
            except expat.ExpatError as exc:
                raise UserError(f"{self.path}: /{key} is not valid XML ({exc}); export the project again") from None
        return out

    def not_parts(self, oid: str, obj: _Object, where: str) -> tuple[np.ndarray | None, set, np.ndarray | None, set]:
        """Of a build item's object: which of its mesh's triangles (a mask, or None) and which of its
        components (their object ids) are volumes that are not printed, and which are negative
        volumes (cut out of the part: a mask, component ids)."""
        vols = self.config.get(oid, ("", []))[1]
        total = sum(len(c[2] or ()) // 3 for c in obj.children if c[0] == "mesh")
        masks: dict[bool, np.ndarray | None] = {False: None, True: None}
        skips: dict[bool, set] = {False: set(), True: set()}
        for k, (kind, first, last, part) in enumerate(vols):
            what = NOT_PARTS.get(kind)
            if what is None:
                continue
            negative = what == "negative volume"
            if not negative:
                self.left_out[oid, k] = what
            if first is None or last is None:
                skips[negative].add(part)           # Bambu's and Orca's: the part is the component of that id
                continue
            try:
                lo, hi = int(first), int(last)
            except ValueError:
                lo = hi = -1
            if not 0 <= lo <= hi < total:
                raise UserError(f"{where}: the slicer's volume list gives object {oid} triangles {first} to {last}, "
                                f"but it has {total}: export the project again")
            if masks[negative] is None:
                masks[negative] = np.zeros(total, bool)
            masks[negative][lo:hi + 1] = True
        return masks[False], skips[False], masks[True], skips[True]

    def triangles(self, name: str, oid: str, m: np.ndarray, depth: int, parts: list, cuts: list | None = None) -> None:
        """Append (vertices (N, 3) mm, faces) of object oid of model part name under transform m; for a
        build item's object (``cuts`` a list), without the volumes the slicers' lists say are not
        printed, and its negative volumes appended to ``cuts`` instead."""
        where = f"{self.path}: /{name}"
        if depth > MAX_DEPTH:
            raise UserError(f"{where}: components nested more than {MAX_DEPTH} deep (a cycle?)")
        self.instances += 1
        if self.instances > MAX_INSTANCES:
            raise UserError(f"{self.path}: the build places more than {MAX_INSTANCES:,} objects and components "
                            "(components nested many times over): not a plate a slicer would write")
        scale, objects, _ = self.model(name)
        obj = objects.get(oid)
        if obj is None:
            raise UserError(f"{where}: the build refers to object {oid}, which the model does not define")
        drop, skip, neg, negs = self.not_parts(oid, obj, where) if cuts is not None else (None, set(), None, set())
        first = 0                                    # the object's triangles before this mesh
        for child in obj.children:
            if child[0] == "mesh":
                _, verts, tris, bad = child
                if verts is None or tris is None:
                    raise UserError(f"{where}: object {oid} has a mesh without vertices or triangles")
                if bad:
                    raise UserError(f"{where}: object {oid} has a vertex or triangle that is not numbers")
                v = np.frombuffer(verts, dtype=np.float64).reshape(-1, 3)
                f = np.frombuffer(tris, dtype=np.int64).reshape(-1, 3)
                if len(f) and (f.min() < 0 or f.max() >= len(v)):
                    raise UserError(f"{where}: object {oid} has a triangle naming a vertex it does not have "
                                    f"(it has {len(v)})")
                nonfinite = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))      # (x="1e400" too)
                if nonfinite:
                    raise UserError(f"{where}: object {oid} has {nonfinite} vertices with NaN or infinite "
                                    "coordinates (export the mesh again)")
                here = slice(first, first + len(f))
                first += len(f)
                keep = None if drop is None and neg is None else ~np.zeros(len(f), bool)
                for mask, out in ((drop, None), (neg, cuts)):
                    if mask is not None:
                        keep &= ~mask[here]
                        if out is not None:
                            self._place(v, f[mask[here]], scale, m, out, compact=True)
                self._place(v, f if keep is None else f[keep], scale, m, parts, compact=keep is not None)
            else:
                for comp in child[1]:
                    cid = comp.get("objectid")
                    if cid in skip:
                        continue
                    target = comp.get(f"{PROD_NS}}}path")
                    target = posixpath.normpath(target).lstrip("/") if target else name
                    t = _transform(comp.get("transform"), where)
                    t[3] *= scale           # the translation is in the unit of the part that holds it
                    self.triangles(target, cid, _compose(t, m), depth + 1, cuts if cid in negs else parts)

    def _place(self, v: np.ndarray, f: np.ndarray, scale: float, m: np.ndarray, out: list,
               compact: bool = False) -> None:
        """Append triangles ``f`` of vertices ``v`` (the model's unit), placed by transform ``m`` in mm,
        to ``out``; with ``compact`` (some of the mesh's triangles left out), only the vertices they use."""
        if compact:
            used, f = np.unique(f, return_inverse=True)
            v, f = v[used], f.reshape(-1, 3)
        self.placed += len(f)
        if self.placed > MAX_PLACED:
            raise UserError(f"{self.path}: the build places more than {MAX_PLACED:,} triangles "
                            "(instances counted): more than a printer's part has")
        with np.errstate(over="ignore", invalid="ignore"):      # past a float: load_mesh refuses it
            v = np.hstack([v * scale, np.ones((len(v), 1))]) @ m
        out.append((v, f[:, ::-1] if np.linalg.det(m[:3]) < 0 else f))      # a mirror: turned back out


def _compose(inner: np.ndarray, outer: np.ndarray) -> np.ndarray:
    """The 4 x 3 transform of applying inner, then outer (row vectors)."""
    a = np.vstack([inner.T, [0.0, 0.0, 0.0, 1.0]]).T                       # 4 x 4
    b = np.vstack([outer.T, [0.0, 0.0, 0.0, 1.0]]).T
    return (a @ b)[:, :3]


def parse_3mf(path, data: bytes) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], tuple | None]:
    """Vertices (N, 3) in mm and faces (F, 3) of every printable build item of a 3MF package, placed
    as the build places them (the items are one part: the slicer places it on the bed as a whole),
    notes on what was left out, and the negative volumes of the slicers' projects, placed likewise
    (vertices, faces; None where there are none): cut out of the part (``Mesh.cut``)."""
    pkg = _Package(path, data)
    root = pkg.root_model()
    scale, _, items = pkg.model(root)
    if not items:
        raise UserError(f"{path}: the 3MF model has no build items (nothing to print)")
    printed = [it for it in items if it.get("printable", "1").strip() not in ("0", "false")]
    if not printed:
        raise UserError(f"{path}: every build item is marked not printable (printable=\"0\"): nothing to print")
    pkg.config = pkg.volumes()
    parts: list = []
    cuts: list = []
    for it in printed:
        m = _transform(it.get("transform"), f"{path}: /{root}")
        m[3] *= scale                             # the build's translation is in the root model's unit
        target = it.get(f"{PROD_NS}}}path")
        target = posixpath.normpath(target).lstrip("/") if target else root
        pkg.triangles(target, it.get("objectid"), m, 0, parts, cuts if target == root else None)
    if not any(len(f) for _, f in parts):
        raise UserError(f"{path}: the 3MF model holds no triangles")
    notes = []
    if len(printed) < len(items):
        k = len(items) - len(printed)
        notes.append(f"left out {k} build item{'s' * (k > 1)} marked not printable")
    if pkg.left_out:
        kinds = list(pkg.left_out.values())
        counts = ", ".join(f"{kinds.count(w)} {w}{'s' * (kinds.count(w) > 1)}" for w in dict.fromkeys(kinds))
        notes.append(f"left out the volumes that are not printed ({counts})")
    cut = _joined(cuts) if any(len(f) for _, f in cuts) else None
    if cut is not None:
        notes.append("cut the project's negative volumes out of the part")
    return *_joined(parts), tuple(notes), cut


def _joined(parts: list) -> tuple[np.ndarray, np.ndarray]:
    """One (vertices, faces) of several."""
    offset = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return np.concatenate([v for v, _ in parts]), np.concatenate([f + o for (_, f), o in zip(parts, offset)])
