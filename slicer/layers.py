"""Layers: the heights to print at and the part's cross-section at each (mesh -> layers(z) -> regions).

:func:`layer_heights` stacks the layers from the bed to the top of the part. :func:`cross_section`
cuts a closed, outward-oriented mesh (as :mod:`slicer.mesh` delivers) with a horizontal plane;
:func:`cross_sections` does so for many heights, streaming, one layer's segments at a time.

The cut is exact in topology, with no matching of floating-point points:

* a vertex counts as above the plane when z >= plane, else below (a symbolic perturbation: the
  plane sits just under z). Each face with corners on both sides then yields exactly one segment,
  a face lying in the plane none, and the section at z is the limit of sections just below z: a
  box's top face still cuts as the full box, its bottom face as nothing;
* a segment's ends are named by the mesh edges they lie on, and each such edge has exactly two
  faces, which run it in opposite directions: so each segment has one successor, and the segments
  chain into closed loops by following edge ids; each edge's point is computed once;
* loops are nested by containment: a loop inside an even number of others is an outline, one
  inside an odd number a hole of the loop that directly contains it. Polygons are oriented
  (outlines counter-clockwise) and checked valid. Only shells that touch along a wall or overlap
  (separate bodies in one file), or a self-intersecting mesh, leave them invalid: then the section
  is the region of positive winding number of the (oriented) loops, which unites such bodies.

Loop points on the straight segment between their neighbours (the cuts of a wall's diagonals) are
dropped and each section is put in one normal form, so that the layers of a prismatic stretch have
equal sections. Faces are sorted by their lowest and by their highest z once, so each height looks only at the faces
that could cross it (the fewer of those starting below it and those ending at or above it).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator

import numpy as np
import shapely

from .errors import UserError
from .mesh import Mesh

MIN_LAYER_HEIGHT = 0.01   # mm
MAX_LAYER_HEIGHT = 5.0    # mm
_POINT_TOL = 1e-9         # mm: consecutive loop points closer than this are one point
_AREA_TOL = 1e-12         # mm^2: loops of less area (pinched at a vertex on the plane) are dropped


def layer_heights(top: float, layer_height: float, first_layer_height: float) -> list[tuple[float, float]]:
    """(z of the layer's top, thickness) per layer, from the bed (z = 0) up to at most ``top``.

    The first layer is ``first_layer_height`` thick, the others ``layer_height``; what is left under
    ``top`` becomes a thinner last layer if it is at least half a layer height, and is skipped if less.
    Heights are rounded to 1e-6 mm.
    """
    for what, h in (("layer height", layer_height), ("first layer height", first_layer_height)):
        if not (math.isfinite(h) and MIN_LAYER_HEIGHT <= h <= MAX_LAYER_HEIGHT):
            raise UserError(f"{what} {h:g} mm is out of range: choose {MIN_LAYER_HEIGHT:g} to {MAX_LAYER_HEIGHT:g} mm")
    if not (math.isfinite(top) and top > 0):
        raise UserError(f"part height {top:g} mm: the part must stand above the bed (check its placement)")
    if round(top, 6) < round(first_layer_height, 6):
        raise UserError(f"the part is {top:g} mm tall, less than the first layer height {first_layer_height:g} mm "
                        "(lower the first layer height or scale the part up)")
    count = math.floor((top - first_layer_height) / layer_height + 1e-6)
    tops = np.round(first_layer_height + layer_height * np.arange(count + 1), 6)
    tops = tops[tops <= round(top, 6)]
    rest = round(top - tops[-1], 6)
    if rest >= layer_height / 2:
        tops = np.append(tops, round(top, 6))
    thick = np.round(np.diff(tops, prepend=0.0), 6)
    return list(zip(tops.tolist(), thick.tolist()))


def cross_section(mesh: Mesh, z: float) -> shapely.MultiPolygon:
    """The region of the part in the plane at height z: polygons with holes."""
    return next(cross_sections(mesh, [z]))


def cross_sections(mesh: Mesh, zs: Iterable[float]) -> Iterator[shapely.MultiPolygon]:
    """One :func:`cross_section` per height, in order, computed as they are asked for; the mesh's
    negative volumes (``Mesh.cut``: a slicer project's) cut out of each."""
    cutter = _Cutter(mesh)
    negative = None if mesh.cut is None else _Cutter(mesh.cut)
    last = None                                     # (section, cut, their difference) of the last height
    for z in zs:
        section = cutter.cut(float(z))
        if negative is None:
            yield section
            continue
        cut = negative.cut(float(z))
        if last is None or last[0] is not section or last[1] is not cut:    # (a prism's repeated sections)
            if cut.is_empty:
                last = (section, cut, section)
            else:
                polys = [g for g in shapely.get_parts(shapely.difference(section, cut))
                         if isinstance(g, shapely.Polygon) and not g.is_empty]
                last = (section, cut, _canonical(shapely.MultiPolygon(polys)))
        yield last[2]


def section_bounds(mesh: Mesh, z: float) -> tuple[float, float, float, float] | None:
    """The (x0, y0, x1, y1) bounds of :func:`cross_section` at height z, or None where it is empty,
    without nesting its loops: the points where the faces' edges cross the plane (corners below z on
    one side, at or above it on the other, as the cut counts them), a few array operations on the
    faces instead of a cut (0.1 s on a mesh of 360,000 triangles)."""
    below = mesh.vertices[:, 2] < z
    n = below[mesh.faces].sum(axis=1)
    crossing = (n > 0) & (n < 3)
    if not crossing.any():
        return None
    t3 = mesh.vertices[mesh.faces[crossing]]                   # (crossing faces, 3, 3)
    a, b = t3, t3[:, [1, 2, 0]]
    cut = (a[:, :, 2] < z) != (b[:, :, 2] < z)                 # the edges that cross
    a, b = a[cut], b[cut]
    t = (z - a[:, 2]) / (b[:, 2] - a[:, 2])
    pts = a[:, :2] + t[:, None] * (b[:, :2] - a[:, :2])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


class _Cutter:
    """A mesh prepared for horizontal cuts: its edges and its faces sorted by z range."""

    def __init__(self, mesh: Mesh):
        f = mesh.faces
        self.xy = mesh.vertices[:, :2]
        self.z = mesh.vertices[:, 2]
        self.faces = f
        nv = len(mesh.vertices)
        tail, head = f.ravel(), f[:, [1, 2, 0]].ravel()
        keys, inverse = np.unique(np.minimum(tail, head) * nv + np.maximum(tail, head), return_inverse=True)
        self.face_edges = inverse.reshape(-1, 3)             # edge k of a face runs corner k -> k + 1
        self.edges = np.stack([keys // nv, keys % nv], axis=1)
        fz = self.z[f]
        zmin, zmax = fz.min(axis=1), fz.max(axis=1)
        self.by_min = np.argsort(zmin, kind="stable")
        self.by_max = np.argsort(zmax, kind="stable")
        self.zmin_sorted = zmin[self.by_min]
        self.zmax_sorted = zmax[self.by_max]
        self.zmin, self.zmax = zmin, zmax
        self._last = None                           # the last cut: (its loops' points, loop numbers, section)

    def crossing(self, z: float) -> np.ndarray:
        """Faces with corners below z (< z) and above it (>= z)."""
        start_below = int(np.searchsorted(self.zmin_sorted, z, side="left"))      # zmin < z
        end_above = int(np.searchsorted(self.zmax_sorted, z, side="left"))        # zmax >= z from here
        if start_below <= len(self.zmax_sorted) - end_above:
            cand = self.by_min[:start_below]
            return np.sort(cand[self.zmax[cand] >= z])
        cand = self.by_max[end_above:]
        return np.sort(cand[self.zmin[cand] < z])

    def cut(self, z: float) -> shapely.MultiPolygon:
        faces = self.crossing(z)
        if len(faces) == 0:
            return shapely.MultiPolygon()
        above = self.z[self.faces[faces]] >= z
        after = above[:, [1, 2, 0]]                  # each corner's next (np.roll: 5 us more a call)
        # Along a face's boundary the plane is crossed once downwards and once upwards; with
        # outward faces the segment runs from the downward crossing to the upward one, leaving the
        # solid on its left seen from above.
        start = self.face_edges[faces, np.argmax(above & ~after, axis=1)]
        end = self.face_edges[faces, np.argmax(~above & after, axis=1)]
        nodes, local = np.unique(np.concatenate([start, end]), return_inverse=True)
        start, end = local[: len(faces)], local[len(faces):]
        if len(nodes) != len(faces) or np.bincount(start).max() > 1 or np.bincount(end).max() > 1:
            raise ValueError("cross_section: the mesh is not closed and consistently oriented (load or repair() it)")
        successor = np.empty(len(nodes), dtype=np.int64)
        successor[start] = np.arange(len(faces))
        order, loop = _walk(successor[end])
        pts, loop = _loops(self._points(nodes, z)[end[order]], loop)
        last = self._last
        if last is not None and np.array_equal(loop, last[1]) and np.array_equal(pts, last[0]):
            return last[2]              # the same loops as the last cut (a prism's walls): the same section
        section = _polygons(pts, loop)
        self._last = (pts, loop, section)
        return section

    def _points(self, edges: np.ndarray, z: float) -> np.ndarray:
        """Where the plane cuts each edge, interpolated from its lower end (the same for both faces)."""
        a, b = self.edges[edges, 0], self.edges[edges, 1]
        swap = self.z[a] >= z
        low, high = np.where(swap, b, a), np.where(swap, a, b)
        t = (z - self.z[low]) / (self.z[high] - self.z[low])
        return self.xy[low] + t[:, None] * (self.xy[high] - self.xy[low])


def _walk(successor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cycles of a permutation: its elements cycle after cycle, and each one's cycle number."""
    nxt = successor.tolist()
    seen = [False] * len(nxt)
    order: list[int] = []
    loop: list[int] = []
    count = 0
    for s in range(len(nxt)):
        if seen[s]:
            continue
        i = s
        while not seen[i]:
            seen[i] = True
            order.append(i)
            i = nxt[i]
        loop.extend([count] * (len(order) - len(loop)))
        count += 1
    return np.array(order), np.array(loop)


def _loops(pts: np.ndarray, loop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed loops (points, loop number per point, loops contiguous) without repeated points and
    without points on the straight segment between their neighbours (:func:`_drop_collinear`)."""
    d = pts - pts[_previous(loop)]
    keep = np.sqrt(np.add.reduce(d * d, axis=1)) > _POINT_TOL     # np.linalg.norm's sum, without its wrapper
    return _drop_collinear(pts[keep], loop[keep])


def _polygons(pts: np.ndarray, loop: np.ndarray) -> shapely.MultiPolygon:
    """Nest closed loops (points, loop number per point, loops contiguous; :func:`_loops`) into a
    valid MultiPolygon."""
    x, y = pts[:, 0], pts[:, 1]
    prev = _previous(loop)
    signed = 0.5 * np.bincount(loop, weights=x[prev] * y - x * y[prev])
    good = (np.bincount(loop, minlength=len(signed)) >= 3) & (np.abs(signed) > _AREA_TOL)
    if not good.any():
        return shapely.MultiPolygon()
    chosen = good[loop]
    pts, signed = pts[chosen], signed[good]
    loop = np.cumsum(good)[loop[chosen]] - 1
    rings = shapely.linearrings(pts, indices=loop)
    polys = shapely.polygons(rings)
    depth = np.zeros(len(rings), dtype=np.int64)
    parent = np.arange(len(rings))
    if len(rings) > 1:
        # Loop i lies within loop j: the pairs whose boxes meet, then j's prepared contains (the same
        # as the tree's "within", which is not prepared: 2-4 ms a layer on the torus, now 0.05 ms).
        inner, outer = shapely.STRtree(polys).query(polys)
        keep = inner != outer
        inner, outer = inner[keep], outer[keep]
        shapely.prepare(polys)
        keep = shapely.contains(polys[outer], polys[inner])
        inner, outer = inner[keep], outer[keep]
        np.add.at(depth, inner, 1)
        direct = depth[outer] == depth[inner] - 1
        parent[inner[direct]] = outer[direct]
    hole = depth % 2 == 1
    shell = np.where(hole, parent, np.arange(len(rings)))     # the outline each ring belongs to
    order = np.lexsort((hole, shell))                         # each outline, then its holes
    parts = shapely.polygons(rings[order], indices=np.unique(shell[order], return_inverse=True)[1])
    result = _canonical(shapely.MultiPolygon(list(parts)))
    if result.is_valid:
        return result
    return _canonical(_nonzero(polys, np.sign(signed)))


def _drop_collinear(pts: np.ndarray, loop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Loop points that lie on the straight segment between their two neighbours (within
    _POINT_TOL) dropped: a vertical wall split into triangles is cut at its diagonals too, at
    points that slide along a straight side from one height to the next.

    Each point is judged against neighbours that stay: of a run of such points only the first goes
    in a pass (near a vertex a cut can lie so close to it that the vertex itself seems to be on a
    straight line through that cut and the next).
    """
    for _ in range(64):
        if len(pts) < 4:
            break
        prev = _previous(loop)
        nxt = np.empty_like(prev)
        nxt[prev] = np.arange(len(prev))
        a, b = pts[prev], pts[nxt]
        chord, off = b - a, pts - a
        length2 = np.einsum("ij,ij->i", chord, chord)
        along = np.einsum("ij,ij->i", off, chord)
        cross = chord[:, 0] * off[:, 1] - chord[:, 1] * off[:, 0]
        flat = (np.abs(cross) <= _POINT_TOL * np.sqrt(length2)) & (along > 0) & (along < length2)
        drop = flat & ~flat[prev]
        if not drop.any():
            break
        pts, loop = pts[~drop], loop[~drop]
    return pts, loop


def _canonical(region: shapely.MultiPolygon) -> shapely.MultiPolygon:
    """The region in one normal form (GEOS's order of parts, rings and start points; outlines then
    counter-clockwise, holes clockwise): sections of the same shape are then equal (``==``)
    whatever the faces that cut them, which lets the shells of a prismatic stretch be reused."""
    return shapely.orient_polygons(shapely.normalize(region))


def _previous(loop: np.ndarray) -> np.ndarray:
    """Index of each point's predecessor in its loop (loops contiguous, closed)."""
    prev = np.arange(len(loop)) - 1
    if len(loop):
        first = np.flatnonzero(np.concatenate(([True], loop[1:] != loop[:-1])))
        last = np.concatenate((first[1:], [len(loop)])) - 1
        prev[first] = last
    return prev


def _nonzero(polys: np.ndarray, sign: np.ndarray) -> shapely.MultiPolygon:
    """Where loops cross or touch along a wall: the faces of their arrangement of positive winding number.

    Loops of an outward mesh run counter-clockwise around material, so this is the union of
    overlapping shells, less their cavities.
    """
    lines = shapely.union_all(shapely.get_exterior_ring(polys))          # noded where loops cross
    faces = shapely.get_parts(shapely.polygonize(shapely.get_parts(lines)))
    probe = shapely.get_coordinates(shapely.point_on_surface(faces))
    winding = np.zeros(len(faces), dtype=np.int64)
    for s, poly in zip(sign.tolist(), polys):
        winding += int(s) * shapely.contains_xy(poly, probe[:, 0], probe[:, 1])
    region = shapely.union_all(faces[winding > 0])
    return shapely.orient_polygons(shapely.MultiPolygon(list(shapely.get_parts(region))))
