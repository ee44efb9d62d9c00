"""Triangle meshes: the slicer's front end (model.stl -> mesh, DESIGN.md "Data flowing through it").

Loads binary and ASCII STL, 3MF and Wavefront OBJ, repairs what exporters commonly get wrong, and
transforms and places the part on the bed; also builds meshes (boxes, extruded polygons) and
writes STL, atomically.

A :class:`Mesh` leaving this module is closed, 2-manifold and oriented outward: every edge is
shared by exactly two faces that run it in opposite directions, faces are counter-clockwise seen
from outside, and the signed volume of each shell is positive (negative for a shell bounding a
cavity). :mod:`slicer.layers` relies on that to chain cross-sections exactly.

Repair (:func:`repair`), all vectorized except the orientation walk and the hole filling:

* vertices are merged when they fall in the same cell of a grid of pitch 1e-6 of the bounding
  box diagonal (at least 1e-9 mm): bit-identical copies, as in every STL, always merge; the merged
  vertex keeps the coordinates of its first copy;
* faces with a repeated corner (after merging) are dropped; faces over the same three vertices
  cancel as oriented chains: two copies the same way round become one, a back-to-back pair (an
  internal wall between two glued shells) disappears. Zero-area faces whose three corners are
  distinct (needles) are kept: they close the surface, and dropping one would only open a
  zero-width slit that hole filling would close with the same needle;
* faces are oriented consistently per connected shell by a walk over shared edges;
* boundary loops of at most ``hole_edges`` edges are closed by ear clipping in the loop's
  best-fit plane; larger holes and edges with three or more faces are refused;
* each shell is turned so that its signed volume is positive, or negative when it lies inside an
  odd number of other shells (a cavity), nesting found by generalized winding numbers.
"""

from __future__ import annotations

import importlib.resources
import itertools
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from .errors import UserError
from .files import atomic_output

MAX_PART_MM = 1e4               # a side of a scaled part: 10 m, more than any printer's bed
MAX_COORD = 1e12                # a loaded vertex's coordinates, in the file's unit (1 km in nanometres)
_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])    # 50 bytes


@dataclass(frozen=True, eq=False)
class Mesh:
    """An indexed triangle mesh in mm; faces counter-clockwise seen from outside. ``cut``: the
    negative volumes of a slicer's project (``slicer.threemf``), a closed mesh in the same frame,
    cut out of every cross-section (``slicer.layers``); it moves with the part."""

    vertices: np.ndarray
    faces: np.ndarray
    name: str = ""
    repairs: tuple[str, ...] = ()
    cut: Mesh | None = None

    def __post_init__(self):
        self._freeze(np.array(self.vertices, dtype=np.float64).reshape(-1, 3),
                     np.array(self.faces, dtype=np.int64).reshape(-1, 3))

    def _freeze(self, v: np.ndarray, f: np.ndarray) -> None:
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError("Mesh: face indices out of range")
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @classmethod
    def _adopt(cls, vertices: np.ndarray, faces: np.ndarray, name: str = "", repairs: tuple[str, ...] = (),
               cut: Mesh | None = None) -> Mesh:
        """A Mesh of new float64 (N, 3) and int64 (F, 3) arrays that nothing else holds, taken as they
        are (made read-only) instead of copied: a big STL's 2 million faces are 190 MB and 0.5 s."""
        assert vertices.dtype == np.float64 and faces.dtype == np.int64 and vertices.ndim == faces.ndim == 2
        mesh = cls.__new__(cls)
        object.__setattr__(mesh, "name", name)
        object.__setattr__(mesh, "repairs", repairs)
        object.__setattr__(mesh, "cut", cut)
        mesh._freeze(vertices, faces)
        return mesh

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @property
    def size(self) -> np.ndarray:
        lo, hi = self.bounds
        return hi - lo

    def volume(self) -> float:
        """Signed volume (mm^3) by the divergence theorem: positive for an outward-oriented shell."""
        return float(_face_volumes(self.vertices, self.faces).sum())

    def label(self) -> str:
        """The name to put in messages."""
        return self.name or "the mesh"


def _face_volumes(vertices: np.ndarray, faces: np.ndarray, block: int = 1 << 18) -> np.ndarray:
    """Each face's signed volume against the origin, ``block`` faces at a time (the corners' copies
    of 2 million faces at once were 150 MB and their cross products as much again)."""
    out = np.empty(len(faces))
    for lo in range(0, len(faces), block):
        part = faces[lo:lo + block]
        a, b, c = (vertices[part[:, k]] for k in range(3))
        out[lo:lo + len(part)] = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return out


# --------------------------------------------------------------------------
# loading


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read a binary or ASCII STL, a 3MF (``slicer.threemf``) or a Wavefront OBJ file and :func:`repair` it."""
    p = Path(path)
    if p.exists() and not p.is_file() and not p.is_dir():
        raise UserError(f"{path}: not a regular file (a device or a pipe); give an .stl, .3mf or .obj file")
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: no such file (check the path)") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a folder, not a mesh file (give an .stl, .3mf or .obj file)") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot be read ({exc.strerror}); check its permissions") from None
    if not data:
        raise UserError(f"{path}: the file is empty (export the mesh again)")
    vertices, faces, notes, cut = _parse(path, p.suffix.lower(), data)
    del data                                        # (a big STL's bytes: not held while it is repaired)
    far = ~(np.abs(vertices) <= MAX_COORD)          # NaN too
    if far.any():
        bad = ~np.isfinite(vertices)
        if bad.any():
            raise UserError(f"{path}: {int(bad.any(axis=1).sum())} vertices have NaN or infinite coordinates "
                            "(export the mesh again)")
        raise UserError(f"{path}: {int(far.any(axis=1).sum())} vertices lie more than {MAX_COORD:g} from the origin "
                        "(in any unit, more than anything printed; export the mesh again)")
    del far
    if len(faces) == 0:
        raise UserError(f"{path}: the file holds no triangles (export the mesh again)")
    if cut is not None:                             # a project's negative volumes: closed, outward
        cut = repair(Mesh(*cut, name=f"{p.name} (its negative volumes)"), label=f"{path} (its negative volumes)")
    mesh = Mesh._adopt(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64),
                       name=p.name, repairs=notes, cut=cut)     # (the parsers' arrays: new, and no one else's)
    del vertices, faces
    return repair(mesh, label=str(path))


def _parse(path, suffix: str, data: bytes) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], tuple | None]:
    """Vertices, faces, notes for the user (they lead ``Mesh.repairs``) and a 3MF project's negative
    volumes (vertices, faces; else None) of a mesh file's bytes.

    A binary STL whose header's triangle count is wrong (0, as streaming writers leave it, or any
    other) is read as the records its size holds when it is 84 bytes and whole 50-byte records, as
    admesh (PrusaSlicer's stl_open) reads it, with a note; bytes past the last whole record are refused.
    """
    if suffix == ".3mf" or data[:4] == b"PK\x03\x04":
        from .threemf import parse_3mf

        return parse_3mf(path, data)
    if len(data) >= 84:
        n = int(np.frombuffer(data, "<u4", count=1, offset=80)[0])
        if len(data) == 84 + 50 * n:
            return *_parse_binary_stl(data, n), (), None
    text = data[3:] if data.startswith(b"\xef\xbb\xbf") else data          # a UTF-8 byte order mark
    if text.lstrip()[:5].lower() == b"solid" and b"\0" not in text:
        return *_parse_ascii_stl(path, text), (), None
    obj = re.search(rb"^[ \t]*v[ \t]", data[:65536], re.MULTILINE) and b"\0" not in data[:65536]
    if suffix == ".obj" or (suffix != ".stl" and obj):
        return *_parse_obj(path, data), (), None
    records, rest = divmod(len(data) - 84, 50)
    if records > 0 and not rest and not obj and b"\0" in data and not data.startswith(b"\x1f\x8b"):
        return *_parse_binary_stl(data, records), (f"its binary STL header announced {n} triangles: read the "
                                                   f"{records} that the file holds",), None
    if suffix == ".stl":
        if data.startswith(b"\x1f\x8b"):
            raise UserError(f"{path}: gzip-compressed, not an STL file (decompress it first: gunzip)")
        if obj:
            raise UserError(f"{path}: a Wavefront OBJ file named .stl (rename it .obj)")
        if b"\0" not in data[:512] and len(data) >= 84:
            raise UserError(f"{path}: text that is not an ASCII STL file (one starts with 'solid'; "
                            "export the mesh again)")
        if len(data) >= 84:
            raise UserError(f"{path}: truncated or corrupt binary STL: its header announces {n} triangles "
                            f"({84 + 50 * n} bytes) but the file has {len(data)} bytes (export it again)")
        raise UserError(f"{path}: only {len(data)} bytes, too short for an STL file (export it again)")
    raise UserError(f"{path}: unknown mesh format (give a binary or ASCII STL, a 3MF or a Wavefront OBJ file)")


def _parse_binary_stl(data: bytes, n: int) -> tuple[np.ndarray, np.ndarray]:
    records = np.frombuffer(data, _STL_RECORD, count=n, offset=84)
    vertices = np.empty((3 * n, 3), dtype=np.float64)
    vertices.reshape(n, 3, 3)[...] = records["v"]          # float32 to float64 straight from the records
    return vertices, np.arange(3 * n, dtype=np.int64).reshape(-1, 3)


_ASCII_VERTEX = re.compile(rb"\bvertex\s+(\S+)\s+(\S+)\s+(\S+)", re.IGNORECASE)
_ASCII_FACET = re.compile(rb"\bfacet\s+normal\b", re.IGNORECASE)


def _parse_ascii_stl(path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    if not re.search(rb"\bendsolid\b", data, re.IGNORECASE):
        raise UserError(f"{path}: truncated ASCII STL (no 'endsolid' line); export it again")
    data = _ASCII_NAMES.sub(b"", data)             # a solid's name may hold any words ("vertex 1 2 3")
    found = _ASCII_VERTEX.findall(data)
    n = len(_ASCII_FACET.findall(data))
    if len(found) != 3 * n:
        raise UserError(f"{path}: ASCII STL with {n} facets but {len(found)} vertices "
                        "(every facet needs exactly 3; export it again)")
    try:
        vertices = np.array(found, dtype=np.bytes_).astype(np.float64).reshape(-1, 3)
    except ValueError:
        raise UserError(f"{path}: ASCII STL has a vertex coordinate that is not a number (export it again)") from None
    return vertices, np.arange(3 * n, dtype=np.int64).reshape(-1, 3)


_ASCII_NAMES = re.compile(rb"^[ \t]*(?:end)?solid\b[^\r\n]*", re.MULTILINE | re.IGNORECASE)
_OBJ_V = re.compile(rb"^[ \t]*v[ \t]+([^\r\n]*)", re.MULTILINE)
_OBJ_F = re.compile(rb"^[ \t]*f[ \t]+([^\r\n]*)", re.MULTILINE)
_OBJ_CONTINUED = re.compile(rb"\\\r?\n")
_OBJ_COMMENT = re.compile(rb"#[^\r\n]*")


def _parse_obj(path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """OBJ 'v' and 'f' lines (other lines ignored); polygons fanned into triangles.

    Face corners may read "7", "7/1", "7//3" or "7/1/3"; negative numbers count back from the
    last vertex defined before the face. A line ending in a backslash goes on in the next (the
    format's continuation), and a '#' starts a comment anywhere in a line. Parsed in bulk; lines are
    located again only for a message.
    """
    if b"\\\n" in data or b"\\\r\n" in data:
        data = _OBJ_CONTINUED.sub(b" ", data)
    if b"#" in data:
        data = _OBJ_COMMENT.sub(b"", data)
    v_text = _OBJ_V.findall(data)
    rows = [t.split()[:3] for t in v_text]
    if any(len(r) < 3 for r in rows):
        k = next(i for i, r in enumerate(rows) if len(r) < 3)
        raise UserError(f"{path}, {_nth(data, _OBJ_V, k)}: cannot read it (an OBJ 'v' line needs 3 numbers)")
    try:
        vertices = np.array([x for r in rows for x in r], dtype=np.bytes_).astype(np.float64).reshape(-1, 3)
    except ValueError:
        k = next(i for i, r in enumerate(rows) if not _all_numbers(r))
        raise UserError(f"{path}, {_nth(data, _OBJ_V, k)}: cannot read it (an OBJ 'v' line needs 3 numbers)") from None
    f_text = _OBJ_F.findall(data)
    if not f_text:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    corners = re.sub(rb"/\S*", b"", b"\n".join(f_text)).split(b"\n")
    sizes = np.array([len(c.split()) for c in corners], dtype=np.int64)
    try:
        ids = np.array(b" ".join(corners).split(), dtype=np.bytes_).astype(np.int64)
    except ValueError:
        k = next(i for i, c in enumerate(corners) if not all(t.lstrip(b"+-").isdigit() for t in c.split()))
        raise UserError(f"{path}, {_nth(data, _OBJ_F, k)}: cannot read it (an OBJ 'f' line needs vertex numbers)") \
            from None
    line = np.repeat(np.arange(len(corners)), sizes)
    if np.any(ids < 0):
        before = np.searchsorted([m.start() for m in _OBJ_V.finditer(data)], [m.start() for m in _OBJ_F.finditer(data)])
        ids = np.where(ids < 0, before[line] + ids, ids - 1)
    else:
        ids = ids - 1
    wrong = sizes < 3
    np.logical_or.at(wrong, line, (ids < 0) | (ids >= len(vertices)))
    if wrong.any():
        raise UserError(f"{path}, {_nth(data, _OBJ_F, int(np.argmax(wrong)))}: a face needs at least 3 vertices "
                        f"among the {len(vertices)} the file defines")
    count = sizes - 2                                       # a polygon of k corners: k - 2 triangles
    first = np.repeat(np.cumsum(sizes) - sizes, count)
    step = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count) + 1
    return vertices, ids[np.stack([first, first + step, first + step + 1], axis=1)]


def _all_numbers(tokens: list[bytes]) -> bool:
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return True


def _nth(data: bytes, pattern: re.Pattern, k: int) -> str:
    """'line N: 'text'' of the k-th line that ``pattern`` matches, for messages."""
    match = next(itertools.islice(pattern.finditer(data), k, None))
    number = data.count(b"\n", 0, match.start()) + 1
    return f"line {number}: '{match.group(0).strip().decode('utf-8', 'replace')[:60]}'"


# --------------------------------------------------------------------------
# repair


def repair(mesh: Mesh, *, hole_edges: int = 64, label: str | None = None) -> Mesh:
    """A closed, manifold, outward-oriented copy of ``mesh``; each fix is noted in ``.repairs``.

    Raises UserError where the mesh cannot be made so: a flat mesh (no volume), holes of more than
    ``hole_edges`` edges, edges of three or more faces, surfaces that cannot be oriented. ``label``
    names the mesh in those messages (default ``mesh.label()``; load_mesh: the path as given).
    """
    name = label or mesh.label()
    notes: list[str] = []
    v, f = mesh.vertices, mesh.faces
    if len(f) == 0:
        raise UserError(f"{name}: the mesh has no faces (export it again)")

    v, f, unused = _compact(v, f)
    v, f, merged = _merge_vertices(v, f)
    if merged:
        notes.append(f"merged {merged} duplicate vertices")
    good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    if not good.all():
        notes.append(f"dropped {int((~good).sum())} degenerate faces")
        f = f[good]
    f, dropped = _cancel_duplicate_faces(f)
    if dropped:
        notes.append(f"dropped {dropped} duplicate or back-to-back faces")
    if len(f) == 0:
        raise UserError(f"{name}: the mesh is flat (no volume): no faces are left after dropping degenerate ones")
    if _flat(v):        # (its holes would be closed into a pillow of no volume, its edges of 3 and 4 faces)
        raise UserError(f"{name}: the mesh is flat (no volume): all its faces lie in one plane; export the "
                        "solid part, not a surface")

    open_edges = _check_edges(name, f, len(v), closed=False)
    flip, comp = _orient(name, f, len(v))
    f = np.where(flip[:, None], f[:, ::-1], f)

    loops = _boundary_loops(f, len(v)) if open_edges else []
    small = [(loop, int(comp[face])) for loop, face in loops if len(loop) <= hole_edges]
    left = sum(len(loop) for loop, _ in loops) - sum(len(loop) for loop, _ in small)
    if left:
        raise UserError(f"{name}: the mesh is not closed: {left} open edges remain after repair "
                        f"(holes too large to fill); repair it in a mesh tool")
    if small:
        new = [(tri, c) for loop, c in small for tri in _fill_loop(v, loop)]
        f = np.vstack([f, np.array([t for t, _ in new], dtype=np.int64)])
        comp = np.concatenate([comp, np.array([c for _, c in new], dtype=np.int64)])
        notes.append(f"filled {len(small)} hole{'s' * (len(small) > 1)} with {len(new)} "
                     f"triangle{'s' * (len(new) > 1)}")
        _check_edges(name, f, len(v), closed=True)
        _check_oriented(name, f, len(v))

    turn = _outward(v, f, comp)
    f = np.where(turn[:, None], f[:, ::-1], f)
    turned = int(np.count_nonzero(flip ^ turn[: len(flip)]))
    if turned:
        notes.append(f"re-oriented {turned} faces")

    v, f, orphans = _compact(v, f)
    if unused + orphans:
        notes.append(f"removed {unused + orphans} unused vertices")
    return Mesh._adopt(np.ascontiguousarray(v), np.ascontiguousarray(f), name=mesh.name,
                       repairs=mesh.repairs + tuple(notes), cut=mesh.cut)     # (v and f are new: _merge_vertices' and np.where's)


def _compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Drop vertices no face uses (keeping the others' order)."""
    seen = np.zeros(len(v), bool)
    seen[f.ravel()] = True
    if seen.all():                      # as an STL's parse gives them, and after a repair: nothing to drop
        return v, f, 0
    used, inverse = np.unique(f, return_inverse=True)
    return v[used], inverse.reshape(-1, 3), len(v) - len(used)


def _flat(v: np.ndarray) -> bool:
    """Whether the vertices lie in one plane, within the merging pitch (1e-6 of the diagonal)."""
    lo, hi = v.min(axis=0), v.max(axis=0)
    pitch = max(float(np.linalg.norm(hi - lo)) * 1e-6, 1e-9)
    d = v - v.mean(axis=0)
    w, vec = np.linalg.eigh(d.T @ d)                    # the best-fit plane's normal: the least axis
    if w[0] > len(v) * pitch * pitch:                  # the sum of squared distances from it: too big
        return False
    return float(np.abs(d @ vec[:, 0]).max()) <= pitch


def _merge_vertices(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge vertices in the same grid cell (pitch 1e-6 of the diagonal); keeps first-seen order."""
    lo, hi = v.min(axis=0), v.max(axis=0)
    pitch = max(float(np.linalg.norm(hi - lo)) * 1e-6, 1e-9)
    key = np.zeros(len(v), np.int64)
    for axis, shift in ((0, 42), (1, 21), (2, 0)):          # a column at a time: floor((v - lo) / pitch + 0.5)
        c = v[:, axis] - lo[axis]
        c /= pitch
        c += 0.5
        np.floor(c, out=c)
        key |= c.astype(np.int64) << shift                   # < 2**21 on each axis
        del c
    # np.unique(key, return_index=True, return_inverse=True), from an unstable sort (each cell's first
    # vertex is the least index in its run, whatever the sort): 0.1 s instead of 0.27 s for a million.
    by_key = np.argsort(key)
    key = key[by_key]
    run = np.empty(len(key), bool)
    run[:1] = True
    np.not_equal(key[1:], key[:-1], out=run[1:])
    del key
    first = np.minimum.reduceat(by_key, np.flatnonzero(run))
    inverse = np.empty(len(by_key), np.int64)
    runs = np.cumsum(run)
    del run
    runs -= 1
    inverse[by_key] = runs
    del by_key, runs
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    inverse = rank[inverse]
    return v[first[order]], inverse[f], len(v) - len(first)


def _cancel_duplicate_faces(f: np.ndarray) -> tuple[np.ndarray, int]:
    """Faces over the same vertex set summed as oriented chains: keep one if the sum is non-zero."""
    s = np.sort(f, axis=1)
    order = np.lexsort((s[:, 2], s[:, 1], s[:, 0]))
    ss = s[order]
    starts = np.ones(len(f), dtype=bool)
    starts[1:] = (ss[1:] != ss[:-1]).any(axis=1)
    if starts.all():
        return f, 0
    a, b, c = f[order].T
    sign = np.where((a < b).astype(int) + (b < c) + (c < a) == 2, 1, -1)
    group = np.cumsum(starts) - 1
    net = np.sign(np.bincount(group, weights=sign))
    candidates = np.flatnonzero(sign == net[group])
    _, first = np.unique(group[candidates], return_index=True)
    keep = np.sort(order[candidates[first]])
    return f[keep], len(f) - len(keep)


def _half_edges(f: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-edge h runs tail[h] -> head[h] in face h // 3; key is its undirected edge."""
    tail = f.ravel()
    head = f[:, [1, 2, 0]].ravel()
    key = np.minimum(tail, head)
    key *= nv
    key += np.maximum(tail, head)
    return tail, head, key


def _tail_and_key(f: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_half_edges`' tail and key (its head not held: 8 bytes a half-edge)."""
    tail, _, key = _half_edges(f, nv)
    return tail, key


def _check_edges(name: str, f: np.ndarray, nv: int, *, closed: bool) -> int:
    """Refuse edges of 3+ faces and, where ``closed``, edges of one face; the number of edges of one face."""
    _, key = _tail_and_key(f, nv)
    _, counts = np.unique(key, return_counts=True)
    bad = int(np.count_nonzero(counts > 2))
    if bad:
        raise UserError(f"{name}: the mesh is not manifold: {bad} edges are shared by 3 or more faces "
                        "(touching or overlapping shells); repair it in a mesh tool")
    left = int(np.count_nonzero(counts == 1))
    if left and closed:
        raise UserError(f"{name}: the mesh is not closed: {left} open edges remain after filling holes "
                        "(pinched holes); repair it in a mesh tool")
    return left


def _orientation_error(name: str) -> UserError:
    return UserError(f"{name}: the faces cannot be oriented consistently (a one-sided or self-overlapping "
                     "surface); repair it in a mesh tool")


def _check_oriented(name: str, f: np.ndarray, nv: int) -> None:
    tail, head, _ = _half_edges(f, nv)
    if len(np.unique(tail * nv + head)) < len(tail):
        raise _orientation_error(name)


def _orient(name: str, f: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """Per face: whether to flip it to agree with its shell's first face, and its shell number."""
    tail, key = _tail_and_key(f, nv)
    n = len(key)
    order = np.argsort(key, kind="stable")
    key = key[order]
    pair = np.flatnonzero(key[1:] == key[:-1])
    del key
    h1, h2 = order[pair], order[pair + 1]
    del order, pair
    same_way = tail[h1] == tail[h2]           # the neighbour runs the shared edge the same way
    if not same_way.any():
        # Already consistent (most exports): nothing flips, and the shells are the components of
        # the faces joined across their edges, numbered by their first face as the walk below does.
        from .graph import components

        del tail, same_way
        first = components(len(f), np.stack([h1 // 3, h2 // 3], axis=1))
        return np.zeros(len(f), dtype=bool), np.unique(first, return_inverse=True)[1].reshape(-1).astype(np.int64)
    partner = np.full(n, -1, dtype=np.int64)
    partner[h1], partner[h2] = h2, h1
    same = np.zeros(n, dtype=bool)
    same[h1] = same[h2] = same_way
    partner_l, same_l = partner.tolist(), same.tolist()
    flip = [False] * len(f)
    comp = [-1] * len(f)
    shells = 0
    for seed in range(len(f)):
        if comp[seed] >= 0:
            continue
        comp[seed] = shells
        stack = [seed]
        while stack:
            face = stack.pop()
            for h in (3 * face, 3 * face + 1, 3 * face + 2):
                other = partner_l[h]
                if other < 0:
                    continue
                g = other // 3
                want = flip[face] ^ same_l[h]
                if comp[g] < 0:
                    comp[g] = shells
                    flip[g] = want
                    stack.append(g)
                elif flip[g] != want:
                    raise _orientation_error(name)
        shells += 1
    return np.array(flip, dtype=bool), np.array(comp, dtype=np.int64)


def _boundary_loops(f: np.ndarray, nv: int) -> list[tuple[list[int], int]]:
    """Open edges chained into simple hole loops: vertex lists running against the faces, each with a face on it.

    In an oriented mesh every vertex has as many open edges in as out, so each walk closes; a walk
    through a vertex twice (holes meeting at a corner) is split there into simple loops.
    """
    tail, head, key = _half_edges(f, nv)
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    open_h = np.flatnonzero(counts[inverse.ravel()] == 1).tolist()
    outgoing: dict[int, list[int]] = {}
    for h in open_h[::-1]:
        outgoing.setdefault(int(head[h]), []).append(h)      # the hole runs head -> tail
    loops = []
    for h0 in open_h:
        start = int(head[h0])
        if h0 not in outgoing[start]:
            continue
        outgoing[start].remove(h0)
        walk = [h0]
        while int(tail[walk[-1]]) != start:
            walk.append(outgoing[int(tail[walk[-1]])].pop())
        verts = [int(head[h]) for h in walk] + [start]
        stack: list[int] = []                 # walk positions; edge walk[s] leaves verts[s]
        pos: dict[int, int] = {}              # vertex -> its place in the stack
        for k, x in enumerate(verts):
            if x in pos:
                i = pos[x]
                loops.append(([verts[s] for s in stack[i:]], walk[stack[i]] // 3))
                for s in stack[i + 1:]:
                    del pos[verts[s]]
                stack[i:] = [k]
            else:
                pos[x] = len(stack)
                stack.append(k)
    return loops


def _fill_loop(v: np.ndarray, loop: list[int]) -> list[tuple[int, int, int]]:
    """Ear-clip a hole loop in its best-fit plane; triangles keep the loop's direction."""
    if len(loop) == 3:
        return [tuple(loop)]
    p = v[loop]
    q = np.roll(p, -1, axis=0)
    normal = np.array([np.sum((p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2])),     # Newell's normal:
                       np.sum((p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0])),     # the loop runs
                       np.sum((p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1]))])    # counter-clockwise about it
    length = np.linalg.norm(normal)
    normal = normal / length if length > 0 else np.array([0.0, 0.0, 1.0])     # a loop of no area: any plane
    u = np.cross(normal, np.eye(3)[np.argmin(np.abs(normal))])
    u /= np.linalg.norm(u)
    xy = (p - p[0]) @ np.stack([u, np.cross(normal, u)]).T
    idx = list(range(len(loop)))
    tris = []
    while len(idx) > 3:
        pts = xy[idx]
        prev, nxt = np.roll(pts, 1, axis=0), np.roll(pts, -1, axis=0)
        turn = _cross2(pts - prev, nxt - pts)
        ear = int(np.argmax(turn))                 # no true ear (a non-simple projection): the most convex
        for i in np.flatnonzero(turn > 0).tolist():
            others = np.delete(pts, [(i - 1) % len(idx), i, (i + 1) % len(idx)], axis=0)
            a, b, c = prev[i], pts[i], nxt[i]
            inside = (_cross2(b - a, others - a) >= 0) & (_cross2(c - b, others - b) >= 0) & \
                     (_cross2(a - c, others - c) >= 0)
            if not inside.any():
                ear = i
                break
        tris.append((idx[ear - 1], idx[ear], idx[(ear + 1) % len(idx)]))
        del idx[ear]
    tris.append(tuple(idx))
    return [t for t in ((loop[a], loop[b], loop[c]) for a, b, c in tris) if len(set(t)) == 3]


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _outward(v: np.ndarray, f: np.ndarray, comp: np.ndarray) -> np.ndarray:
    """Per face: whether to turn its shell over so the shell's volume is positive, negative in a cavity.

    A shell lies in a cavity when it lies inside an odd number of other shells. It lies inside
    another when its bounding box does and no point of it is outside: its extreme vertices along the
    axes, up to 26 more of its vertices spread over it and its first face's centroid are each inside
    or on the other (generalized winding number above 1/4), one of them clearly inside (above 3/4).
    Shells that overlap (a part made of boxes put through one another) are each solid: the sections
    are their union (``slicer.layers``).
    """
    shells = int(comp.max()) + 1
    vol = np.bincount(comp, weights=_face_volumes(v, f), minlength=shells)
    depth = np.zeros(shells, dtype=np.int64)
    if shells > 1:
        tri = v[f]
        order = np.argsort(comp, kind="stable")
        starts = np.searchsorted(comp[order], np.arange(shells + 1))
        lo = np.full((shells, 3), np.inf)
        hi = np.full((shells, 3), -np.inf)
        np.minimum.at(lo, comp, tri.min(axis=1))
        np.maximum.at(hi, comp, tri.max(axis=1))
        tol = 1e-9 * (1.0 + np.abs(v).max())
        for s in range(shells):
            around = np.flatnonzero(np.all((lo <= lo[s] + tol) & (hi[s] <= hi + tol), axis=1))
            around = around[around != s]
            if not len(around):
                continue
            corners = tri[order[starts[s]:starts[s + 1]]].reshape(-1, 3)
            spread = corners[np.linspace(0, len(corners) - 1, min(26, len(corners))).astype(np.intp)]
            probes = np.vstack([corners[np.argmin(corners, axis=0)], corners[np.argmax(corners, axis=0)], spread,
                                corners[:3].mean(axis=0)])
            for t in around.tolist():
                w = np.abs([_winding(p, tri[order[starts[t]:starts[t + 1]]]) for p in probes])
                depth[s] += bool(w.min() > 0.25 and w.max() > 0.75)
    want_negative = depth % 2 == 1
    return ((vol < 0) != want_negative)[comp] & (vol != 0)[comp]


def _winding(point: np.ndarray, tri: np.ndarray) -> float:
    """Generalized winding number of triangles (n, 3, 3) about a point (van Oosterom-Strackee)."""
    a, b, c = (tri[:, k] - point for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la + \
        np.einsum("ij,ij->i", c, a) * lb
    return float(np.arctan2(det, den).sum() / (2 * math.pi))


# --------------------------------------------------------------------------
# placing


def transform(mesh: Mesh, *, scale: float | tuple[float, float, float] = 1.0,
              rotate: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Mesh:
    """Scale (one factor or one per axis), then rotate by degrees about x, then y, then z.

    A mirroring scale (an odd number of negative factors) reverses the faces, so they stay outward.
    """
    s = np.asarray(scale, dtype=np.float64).ravel()
    if s.size not in (1, 3) or not np.all(np.isfinite(s)) or np.any(s == 0):
        raise UserError(f"{mesh.label()}: scale {scale} must be one or three finite, non-zero factors")
    r = np.asarray(rotate, dtype=np.float64).ravel()
    if r.size != 3 or not np.all(np.isfinite(r)):
        raise UserError(f"{mesh.label()}: rotate {rotate} must be three finite angles in degrees (x, y, z)")
    if np.any(s != 1.0) and len(mesh.vertices):
        with np.errstate(over="ignore", invalid="ignore"):
            size = mesh.size * np.abs(np.broadcast_to(s, (3,)))
        if not np.all(size <= MAX_PART_MM):                   # (inf and NaN too: a factor past a float)
            factors = ",".join(f"{v:g}" for v in s.tolist())
            what = (f"{_mm(size[0])} x {_mm(size[1])} x {_mm(size[2])} mm, larger than any printer"
                    if np.all(np.isfinite(size)) else "larger than a number holds")
            raise UserError(f"{mesh.label()}: scale {factors} makes the part {what} (at most {MAX_PART_MM:g} mm "
                            "a side): give a smaller factor")
    vertices = (mesh.vertices * np.broadcast_to(s, (3,))) @ rotation(r.tolist()).T
    mirrored = np.prod(np.broadcast_to(np.sign(s), (3,))) < 0
    cut = None if mesh.cut is None else transform(mesh.cut, scale=scale, rotate=rotate)
    return Mesh(vertices, mesh.faces[:, ::-1] if mirrored else mesh.faces, name=mesh.name, repairs=mesh.repairs,
                cut=cut)


def rotation(rotate) -> np.ndarray:
    """The 3 x 3 rotation of :func:`transform`: by degrees about x, then y, then z."""
    (cx, sx), (cy, sy), (cz, sz) = (_cos_sin(float(a)) for a in rotate)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def untransform(scale, rotate) -> np.ndarray:
    """The 3 x 3 map back from :func:`transform`'s coordinates to the model's own: un-rotate (z, y, x),
    then un-scale.  A field drawn on the model is read through it (docs/fields.md, "The frame")."""
    return np.diag(1.0 / np.broadcast_to(np.asarray(scale, dtype=np.float64).ravel(), (3,))) @ rotation(rotate).T


def _mm(v: float) -> str:
    """A length for a message: to 0.1 mm, or in three figures past 100 m (``2e+301``, not 300 digits)."""
    return f"{v:.1f}" if abs(v) < 1e5 else f"{v:.3g}"


def _cos_sin(degrees: float) -> tuple[float, float]:
    """Exact for quarter turns, so faces turned flat stay exactly flat."""
    quarter, rest = divmod(degrees, 90.0)
    if rest == 0:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[int(quarter) % 4]
    return math.cos(math.radians(degrees)), math.sin(math.radians(degrees))


def place_on_bed(mesh: Mesh, bed_size: tuple[float, float, float], *,
                 center: tuple[float, float] | None = None) -> Mesh:
    """Translate so the part stands on z = 0 with its xy bounding box centred on the bed (or ``center``)."""
    bed = np.asarray(bed_size, dtype=np.float64)
    lo, hi = mesh.bounds
    size = hi - lo
    mid = bed[:2] / 2 if center is None else np.asarray(center, dtype=np.float64)
    shift = np.array([mid[0] - (lo[0] + hi[0]) / 2, mid[1] - (lo[1] + hi[1]) / 2, -lo[2]])
    eps = 1e-9 * max(1.0, float(bed.max()))
    placed_lo, placed_hi = lo + shift, hi + shift
    if np.any(placed_lo < -eps) or np.any(placed_hi > bed + eps):
        where = "" if center is None else f" centred at ({mid[0]:g}, {mid[1]:g})"
        raise UserError(f"{mesh.label()}: the part ({_mm(size[0])} x {_mm(size[1])} x {_mm(size[2])} mm) does not fit "
                        f"the bed ({bed[0]:g} x {bed[1]:g} x {bed[2]:g} mm){where}; scale or rotate it")
    cut = None if mesh.cut is None else Mesh(mesh.cut.vertices + shift, mesh.cut.faces, name=mesh.cut.name)
    return Mesh(mesh.vertices + shift, mesh.faces, name=mesh.name, repairs=mesh.repairs, cut=cut)


# --------------------------------------------------------------------------
# building


def extrude_polygon(polygon, height: float, z0: float = 0.0) -> Mesh:
    """A closed, outward prism over a shapely Polygon or MultiPolygon (holes allowed), z0 to z0 + height.

    Caps are the polygon's constrained Delaunay triangulation; walls are two triangles per ring edge.
    """
    if not (math.isfinite(height) and height > 0 and math.isfinite(z0)):
        raise UserError(f"extrude: height {height:g} mm and base {z0:g} mm must be finite, the height positive")
    if not isinstance(polygon, shapely.Polygon | shapely.MultiPolygon) or polygon.is_empty or not polygon.is_valid:
        raise UserError("extrude: the outline must be a non-empty, valid shapely Polygon or MultiPolygon "
                        "(fix self-intersections, e.g. with shapely.make_valid)")
    geom = shapely.orient_polygons(polygon)           # exteriors counter-clockwise, holes clockwise
    index: dict[tuple[float, float], int] = {}
    walls = []
    for part in shapely.get_parts(geom):
        for ring in [part.exterior, *part.interiors]:
            ids = [index.setdefault(xy, len(index)) for xy in map(tuple, np.asarray(ring.coords)[:-1].tolist())]
            ids = [i for k, i in enumerate(ids) if i != ids[k - 1]]
            walls.extend(zip(ids, ids[1:] + ids[:1]))
    xy = np.array(list(index), dtype=np.float64)
    tri_xy = shapely.get_coordinates(shapely.get_parts(shapely.constrained_delaunay_triangles(geom))).reshape(-1, 4, 2)
    caps = np.array([[index[tuple(p)] for p in t[:3].tolist()] for t in tri_xy], dtype=np.int64)
    a, b, c = (xy[caps[:, k]] for k in range(3))
    cw = _cross2(b - a, c - a) < 0
    caps[cw] = caps[cw][:, ::-1]                       # counter-clockwise seen from above
    n = len(xy)
    w = np.array(walls, dtype=np.int64)
    faces = np.vstack([caps + n, caps[:, ::-1],
                       np.stack([w[:, 0], w[:, 1], w[:, 1] + n], axis=1),
                       np.stack([w[:, 0], w[:, 1] + n, w[:, 0] + n], axis=1)])
    vertices = np.vstack([np.column_stack([xy, np.full(n, z0)]), np.column_stack([xy, np.full(n, z0 + height)])])
    return Mesh(vertices, faces)


def box_mesh(size: tuple[float, float, float] = (1.0, 1.0, 1.0),
             origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Mesh:
    """An axis-aligned box of 8 vertices and 12 outward triangles."""
    s = np.asarray(size, dtype=np.float64)
    if s.shape != (3,) or not np.all(np.isfinite(s) & (s > 0)):
        raise UserError(f"box: size {size} must be three positive lengths (mm)")
    corners = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], dtype=np.float64)
    faces = [[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
             [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]]
    return Mesh(np.asarray(origin, dtype=np.float64) + corners * s, faces)


# --------------------------------------------------------------------------
# writing


def write_stl(path: str | os.PathLike, mesh: Mesh, *, binary: bool = True) -> None:
    """Write an STL file atomically (temporary file renamed at the end); binary keeps float32 coordinates."""
    tri = mesh.vertices[mesh.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    name = re.sub(r"\s+", "_", mesh.name).encode("ascii", "replace").decode() or "mesh"
    if binary:
        records = np.zeros(len(tri), dtype=_STL_RECORD)
        records["normal"] = normal
        records["v"] = tri
        with atomic_output(path, "wb") as fh:
            fh.write(f"foamslicer binary STL {name}".encode()[:80].ljust(80, b" "))
            fh.write(np.uint32(len(tri)).astype("<u4").tobytes())
            fh.write(records.tobytes())
        return
    with atomic_output(path, "w", encoding="ascii", newline="\n") as fh:
        fh.write(f"solid {name}\n")
        for nrm, (p, q, r) in zip(normal.tolist(), tri.tolist()):
            fh.write(f"  facet normal {nrm[0]!r} {nrm[1]!r} {nrm[2]!r}\n    outer loop\n"
                     f"      vertex {p[0]!r} {p[1]!r} {p[2]!r}\n      vertex {q[0]!r} {q[1]!r} {q[2]!r}\n"
                     f"      vertex {r[0]!r} {r[1]!r} {r[2]!r}\n    endloop\n  endfacet\n")
        fh.write(f"endsolid {name}\n")


def demo_mesh() -> Mesh:
    """The bundled demo part (slicer/data/demo-part.stl, described in slicer/data/README.md)."""
    resource = importlib.resources.files(__package__).joinpath("data", "demo-part.stl")
    with importlib.resources.as_file(resource) as path:
        return load_mesh(path)
