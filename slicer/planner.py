"""Path planning: the order and direction of a layer's extrusions, and the travel between them.

Open paths (infill lines, foam trails) are ordered by nearest neighbour from
the nozzle's position, each entered at its nearer end, then improved by 2-opt
on the sequence (reversing a run of paths reverses each of them too), in
``kernels/chains.cl`` (the tour is sequential: one work-item).  Closed
loops (perimeters) start at the vertex nearest the nozzle.  A travel needs a
retraction when it is longer than ``retract_min_travel`` and either leaves
the layer's cross-section or is longer than ``max_unretracted``; one that
leaves it but can go around inside the part within ``max_unretracted``
combs instead (:class:`Combing`).  Foam corners are rounded within a tolerance
(:func:`round_corners`).

Seed 002 §7 prints the stochastic foam about 15% slower than straight-line
infill with a "go to next closest path" heuristic (§5.4: 14% slower than rhombic
infill of straight lines); here the foam comes
already chained into Euler trails (``slicer.graph.euler_trails``), so the
planner orders far fewer, longer paths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from .graph import path_ends, split_rows


@dataclass
class Extrusion:
    points: np.ndarray      # (N, 2) mm; a closed loop repeats its first point last
    feature: str            # ;TYPE: name: WALL-OUTER, WALL-INNER, SKIN, FILL, SKIRT, GAP-FILL
    widths: np.ndarray | None = None    # bead width at each point (gap fill); None: the extrusion width
    centres: np.ndarray | None = None   # per point, the arc centre of the segment ending there (round_corners)


SMOOTHING = 0.1             # mm: the default tolerance of round_corners for foam paths
NEIGHBOURS = 8              # candidate endpoints per endpoint for nearest neighbour and 2-opt
MAX_NEIGHBOURS = 16         # the most that path_neighbours keeps (MAX_NEIGHBOURS in kernels/chains.cl)
TWO_OPT_PASSES = 3
MAX_SPAN_UM = 2**31 - 1     # endpoints and the nozzle's position, from their corner, in int32 micrometres


def _tour(starts: np.ndarray, ends: np.ndarray, pos, k: int, passes: int) -> tuple[np.ndarray, np.ndarray]:
    """(order, flips) of open paths (start/end points (n, 2) mm) from pos, in ``kernels/chains.cl``:
    nearest neighbour over each exit's k nearest endpoints in reach (:func:`_neighbours`), then the
    given order where it travels less, and ``passes`` of 2-opt over the same lists (``path_order``).
    k = 0: plain nearest neighbour, every endpoint a candidate.

    Points are rounded to the micrometre, from the corner of their box and pos's."""
    import pyopencl as cl

    from . import runtime

    n = len(starts)
    pts = np.empty((2 * n + 1, 2))
    pts[0:-1:2], pts[1:-1:2], pts[-1] = starts, ends, pos
    um = np.rint(pts * 1000.0)
    um -= um.min(axis=0)
    if um.max() > MAX_SPAN_UM:
        raise ValueError(f"paths span {um.max() / 1e6:.0f} m: more than int32 micrometres hold")
    um = um.astype(np.int32)
    rt = runtime.get()
    with rt.scratch():
        pts_b = rt.buffer(um[:-1])
        knn_b = _neighbours(rt, pts_b, um[:-1], k) if k else rt.empty(4)
        out = np.empty(2 * n, np.int32)
        out_b = rt.empty(out.nbytes)
        rt.kernel("chains", "path_order")(
            rt.queue, (1,), (1,), np.int32(n), np.int32(k), pts_b, knn_b, um[-1].view(cl.cltypes.int2)[0],
            np.int32(passes), rt.empty(n * 4), rt.empty(2 * n * 4), out_b)
        cl.enqueue_copy(rt.queue, out, out_b)
    return out[:n].astype(np.int64), out[n:].astype(bool)


def _neighbours(rt, pts_b, pts: np.ndarray, k: int):
    """A device buffer (m, k) of each point's k nearest other points (``pts`` (m, 2) int32, on the
    device as pts_b), nearest first, ties to the lower index, -1 past the last found: of those
    within reach, 3 x the mean spacing over their box (``path_neighbours``)."""
    if not 1 <= k <= MAX_NEIGHBOURS:
        raise ValueError(f"{k} neighbours: path_neighbours keeps 1 to {MAX_NEIGHBOURS}")
    m = len(pts)
    lo = pts.min(axis=0)
    w, h = (pts.max(axis=0) - lo).tolist()
    reach = max(3.0 * math.sqrt(max(w * h, 1.0) / m), 1.0)
    cell = (pts - lo) // math.ceil(reach)                   # cells at least reach wide
    ncx, ncy = (cell.max(axis=0) + 1).tolist()
    key = cell[:, 1].astype(np.int64) * ncx + cell[:, 0]
    by_key = np.argsort(key, kind="stable").astype(np.int32)
    knn_b = rt.empty(m * k * 4)
    rt.kernel("chains", "path_neighbours")(
        rt.queue, (-(-m // 64) * 64,), (64,), np.int32(m), np.int32(k), pts_b, rt.buffer(cell.astype(np.int32)),
        rt.buffer(key[by_key]), rt.buffer(by_key), np.int32(ncx), np.int32(ncy), np.int64(math.floor(reach * reach)),
        knn_b)
    return knn_b


def neighbour_lists(pts: np.ndarray, k: int = NEIGHBOURS) -> np.ndarray:
    """:func:`_neighbours` of points (m, 2) int32, read back (m, k)."""
    import pyopencl as cl

    from . import runtime

    rt = runtime.get()
    pts = np.ascontiguousarray(pts, dtype=np.int32)
    out = np.empty((len(pts), k), np.int32)
    cl.enqueue_copy(rt.queue, out, _neighbours(rt, rt.buffer(pts), pts, k))
    return out


def nearest_neighbour(starts: np.ndarray, ends: np.ndarray, pos) -> tuple[np.ndarray, np.ndarray]:
    """Greedy order and flips of open paths (start/end points (n, 2)) from position pos: each next
    path the one with the nearest endpoint to the last one's exit (seed 002 §7's "go to next
    closest path"), entered there."""
    if not len(starts):
        return np.zeros(0, np.int64), np.zeros(0, bool)
    return _tour(np.asarray(starts, float), np.asarray(ends, float), pos, 0, 0)


def order_open(paths: list[np.ndarray], pos) -> list[np.ndarray]:
    """Open paths ordered and oriented to shorten travel from pos (nearest neighbour, then 2-opt).

    The given order is kept as a candidate too (a foam's trails come in the
    order of their Euler circuit, each one a single edge from the next).
    """
    if not paths:
        return []
    order, flip = open_order(paths, pos)
    return [paths[i][::-1] if f else paths[i] for i, f in zip(order, flip)]


def open_order(paths: list[np.ndarray], pos) -> tuple[np.ndarray, np.ndarray]:
    """The order (indices) and flips (reversed or not) that :func:`order_open` applies (:func:`_tour`)."""
    if not paths:
        return np.zeros(0, np.int64), np.zeros(0, bool)
    starts, _, _, ends = path_ends(paths)
    return ends_order(starts, ends, pos)


def ends_order(starts: np.ndarray, ends: np.ndarray, pos) -> tuple[np.ndarray, np.ndarray]:
    """:func:`open_order` of paths given by their first and last points (n, 2), n > 0."""
    return _tour(np.asarray(starts, float), np.asarray(ends, float), pos, NEIGHBOURS, TWO_OPT_PASSES)


def start_loop_near(loop: np.ndarray, pos) -> np.ndarray:
    """A closed loop (last point = first) rotated to start at its vertex nearest pos."""
    ring = loop[:-1]
    k = int(np.argmin(np.hypot(ring[:, 0] - pos[0], ring[:, 1] - pos[1])))
    ring = np.roll(ring, -k, axis=0)
    return np.vstack([ring, ring[:1]])


def order_islands(centres: np.ndarray, pos) -> list[int]:
    """Islands by nearest neighbour from pos (their representative points (n, 2))."""
    if not len(centres):
        return []
    if len(centres) == 1:
        return [0]
    order, _ = nearest_neighbour(centres, centres, pos)
    return order.tolist()


def retract_flags(starts: np.ndarray, ends: np.ndarray, region, min_travel: float,
                  max_unretracted: float) -> np.ndarray:
    """Per travel (start (n, 2) -> end (n, 2)): does it need a retraction?

    Short hops never do; longer ones do when they leave ``region`` (crossing
    a hole or the outside, where oozing would string) or exceed
    ``max_unretracted``.
    """
    if not len(starts):
        return np.zeros(0, bool)
    d = np.hypot(*(ends - starts).T)
    flag = d > min_travel
    check = flag & (d <= max_unretracted)
    if check.any() and region is not None and not region.is_empty:
        lines = shapely.linestrings(np.stack([starts[check], ends[check]], axis=1))
        shapely.prepare(region)
        flag[np.flatnonzero(check)] = ~shapely.covers(region, lines)
    return flag


def round_corners(paths: list[np.ndarray], tol: float, step: float = math.radians(15.0),
                  max_turn: float = math.radians(150.0), min_chord: float = 0.25, centres: bool = False):
    """Each interior corner of each path replaced by a circular fillet whose chords pass within tol mm of it.

    The printer must slow down at a corner (Marlin: junction deviation or
    classic jerk), and a foam wall turns every millimetre or so (seed 002 §7
    prints its foam 15% slower than straight infill).  The fillet is tangent
    to both segments, its tangent points at most half of either segment from
    the corner.  It is drawn as chords of at most ``step`` of turn each and,
    where it is small, none shorter than ``min_chord``: Marlin drops moves
    under 6 steps and plans only 16 blocks ahead, so very short chords slow
    it down again, and a printer fed over USB must keep up with the lines
    (15° and 0.25 mm print as fast as 11.25° and 0.15 mm, in 18% fewer
    lines).  The tangent length is the largest that keeps those chords within
    tol of the corner.  Turns over ``max_turn`` (near reversals) and path
    ends stay exact; so do closed paths' closing points.

    With ``centres``, returns (paths, centres): for each path an (N, 2) array
    whose row i is the centre of the fillet that the segment ending at point i
    is a chord of, NaN for a straight segment (and for row 0), so that a
    writer can put a fillet's chords back as one arc (``Writer.extrude_chain``).
    """
    lens = np.array([len(p) for p in paths])
    if tol <= 0 or not paths or lens.max() < 3:
        return (paths, [np.full((len(p), 2), np.nan) for p in paths]) if centres else paths
    out, arc, counts = round_corners_gathered(np.concatenate(paths), lens, tol, step, max_turn, min_chord, centres)
    cuts = np.cumsum(counts)[:-1]
    if centres:
        return split_rows(out, cuts), split_rows(arc, cuts)
    return split_rows(out, cuts)


def round_corners_gathered(flat: np.ndarray, lens: np.ndarray, tol: float, step: float = math.radians(15.0),
                           max_turn: float = math.radians(150.0), min_chord: float = 0.25, centres: bool = False):
    """:func:`round_corners` of paths given as all their points (M, 2) and each one's point count:
    (all the rounded paths' points, their centres (None without ``centres``), each one's count)."""
    lens = np.asarray(lens, np.int64)
    p = np.asarray(flat).astype(float)
    if tol <= 0 or not len(lens) or lens.max() < 3:
        return p, (np.full((len(p), 2), np.nan) if centres else None), lens
    ends = np.cumsum(lens)
    first = ends - lens
    d = np.diff(p, axis=0)                              # the segment after each point (across paths too)
    seg = np.hypot(d[:, 0], d[:, 1])
    u = d / np.where(seg > 0, seg, 1.0)[:, None]
    inner = np.ones(len(p), bool)                       # corners: neither a path's first nor last point
    inner[first] = inner[ends - 1] = False
    c = np.flatnonzero(inner)
    a, b = u[c - 1], u[c]
    turn = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], (a * b).sum(axis=1))
    mag = np.abs(turn)
    ok = (mag > 1e-3) & (mag < max_turn) & (seg[c - 1] > 0) & (seg[c] > 0)
    m = np.maximum(mag, 1e-3)
    t = np.minimum(np.minimum(seg[c - 1], seg[c]) / 2, tol / np.tan(m / 4))
    r = t / np.tan(m / 2)
    chords = np.where(ok, np.maximum(1, np.minimum(np.ceil(mag / step), np.floor(r * mag / max(min_chord, 1e-12)))),
                      0).astype(np.int64)
    # Chords cut inside the arc: an odd count's middle chord passes r (1 - cos(turn / 2n)) farther from
    # the corner than the arc does.  Shrink the fillet so that the chords, too, pass within tol of it.
    n = np.maximum(chords, 1)
    inward = np.where(n % 2 == 0, 1.0, np.cos(m / (2 * n)))
    t = np.minimum(t, tol * np.tan(m / 2) / (1.0 / np.cos(m / 2) - inward))
    r = t / np.tan(m / 2)
    count = np.ones(len(p), np.int64)                   # output points per input point
    count[c] = chords + 1
    start = p[c] - a * t[:, None]                       # tangent point on the incoming segment
    centre = start + np.stack([-a[:, 1], a[:, 0]], axis=1) * (np.sign(turn) * r)[:, None]
    a0 = np.arctan2(start[:, 1] - centre[:, 1], start[:, 0] - centre[:, 0])
    src_pt = np.repeat(np.arange(len(p)), count)
    k = np.arange(len(src_pt)) - np.repeat(np.cumsum(count) - count, count)
    out = p[src_pt]
    ci = np.full(len(p), -1)
    ci[c[ok]] = np.flatnonzero(ok)
    j = ci[src_pt]
    fil = np.flatnonzero(j >= 0)                        # the fillets' points
    jj, kf = j[fil], k[fil]
    ang = a0[jj] + turn[jj] * (kf / chords[jj])
    rj = r[jj]
    out[fil, 0] = centre[jj, 0] + rj * np.cos(ang)
    out[fil, 1] = centre[jj, 1] + rj * np.sin(ang)
    if centres:                         # the chords after a fillet's first tangent point
        on = fil[kf > 0]
        arc = np.full((len(out), 2), np.nan)
        arc[on] = centre[j[on]]
    # Where two fillets meet in the middle of a segment, their tangent points coincide: keep one.
    pid = np.repeat(np.repeat(np.arange(len(lens)), lens), count)
    gap = np.hypot(*np.diff(out, axis=0).T)
    keep = np.concatenate([[True], (gap > 1e-9) | (pid[1:] != pid[:-1])])
    keep[np.cumsum(np.add.reduceat(count, first)) - 1] = True          # every path keeps its last point
    counts = np.bincount(pid[keep], minlength=len(lens))             # (its first point too: at least 1)
    return out[keep], (arc[keep] if centres else None), counts


def ordered(flat: np.ndarray, lens: np.ndarray, order: np.ndarray, flip: np.ndarray, centres=None):
    """Paths given as all their points and each one's count, taken in ``order``, those of ``flip``
    reversed (``p[::-1]``), as arrays; and with ``centres`` (:func:`round_corners_gathered`'s), each
    one's centres for the way it goes, else None (a path reversed: row 0 stays, row i > 0 is the
    centre of the segment that now ends at point i, the one that ended at point n - i): in one pass."""
    first = np.cumsum(lens) - lens
    n = lens[order]
    start = np.cumsum(n) - n
    q = np.arange(int(n.sum())) - np.repeat(start, n)          # a point's place in its path as taken
    back = np.repeat(np.asarray(flip, bool), n)
    a = np.repeat(first[order], n)
    b = a + np.repeat(n - 1, n)                                 # the path's last point
    paths = split_rows(flat[np.where(back, b - q, a + q)], start[1:])
    if centres is None:
        return paths, None
    return paths, split_rows(centres[np.where(back, np.where(q == 0, a, b + 1 - q), a + q)], start[1:])


def _ring_arc(ring: np.ndarray, cum: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The shorter way along a closed ring (N + 1, 2; arc lengths cum) from arc length s0 to s1."""
    total = cum[-1]
    fwd = (s1 - s0) % total
    if fwd <= total / 2:
        lo, hi, rev = s0, s0 + fwd, False
    else:
        lo, hi, rev = s1, s1 + (total - fwd), True
    ring2 = np.vstack([ring[:-1], ring])
    cum2 = np.concatenate([cum[:-1], cum + total])
    pts = ring2[(cum2 > lo) & (cum2 < hi)]
    return pts[::-1] if rev else pts


class Combing:
    """Travels that stay inside a layer's part (docs/slicing.md, "planner": combing), built once per
    layer from ``inside`` (a polygon or multipolygon: the part a quarter width in from its edge) for
    :meth:`route` to call per travel.

    The rings of ``inside`` are made into lines once, in an STRtree, and ``inside`` is prepared: a
    travel takes from the tree the rings within 0.01 µm of it, overlays only those (with their
    polygons' outlines) and looks among them for the ring each of its stretches leaves through, so
    that its work grows with the rings it meets, not with the layer's.  The routes are those of
    overlaying and scanning every ring: no ring farther away cuts the travel, nor is within the
    1e-6 mm that picks the ring at a stretch's ends.
    """

    def __init__(self, inside, max_len: float):
        self.inside, self.max_len = inside, max_len
        shapely.prepare(inside)
        polys = shapely.get_parts(inside)
        counts = shapely.get_num_interior_rings(polys) + 1
        self._ring_geoms = [r for poly in polys for r in (poly.exterior, *poly.interiors)]
        self._rings = [np.asarray(r.coords)[:, :2] for r in self._ring_geoms]
        self._lines = [shapely.LineString(r) for r in self._rings]
        self._polygon = np.repeat(np.arange(len(polys)), counts)   # each ring's polygon
        self._exterior = np.cumsum(counts) - counts                # each polygon's exterior ring
        self._tree = shapely.STRtree(self._lines)
        self._cum: dict[int, np.ndarray] = {}

    def route(self, a, b) -> np.ndarray | None:
        """A travel from a to b that stays inside the part, or None.

        Each stretch of the straight line that leaves the part (across a hole,
        or outside a concave outline) is replaced by the shorter way around the
        boundary ring it left through.  Returns the points after a (ending with
        b), None when the way is longer than ``max_len`` or leaves through one
        ring and comes back through another (another island).
        """
        a, b = np.asarray(a, float), np.asarray(b, float)
        seg = shapely.LineString([a, b])
        if self.inside.covers(seg):
            return b[None]
        near = np.sort(self._tree.query(seg, predicate="dwithin", distance=1e-5))
        out = shapely.get_parts(shapely.difference(seg, self._polygons(near)))
        out = [g for g in out if g.geom_type == "LineString" and g.length > 1e-9]
        if not out:
            return b[None]
        pieces = sorted(out, key=lambda g: seg.project(shapely.Point(g.coords[0])))
        route = []
        for g in pieces:
            p, q = np.asarray(g.coords[0]), np.asarray(g.coords[-1])
            if seg.project(shapely.Point(p)) > seg.project(shapely.Point(q)):
                p, q = q, p
            pp, qq = shapely.Point(p), shapely.Point(q)
            k = next((int(i) for i in near if self._lines[i].distance(pp) < 1e-6
                      and self._lines[i].distance(qq) < 1e-6), None)
            if k is None:
                return None
            ring = self._rings[k]
            if k not in self._cum:
                self._cum[k] = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ring, axis=0).T))])
            route += [p, *_ring_arc(ring, self._cum[k], self._lines[k].project(pp), self._lines[k].project(qq)), q]
        route.append(b)
        pts = np.array(route)
        length = float(np.hypot(*np.diff(np.vstack([a, pts]), axis=0).T).sum())
        return pts if length <= self.max_len else None

    def _polygons(self, near: np.ndarray) -> shapely.MultiPolygon:
        """The part's polygons that rings ``near`` (indices, in order) belong to, each with its outline
        and only those of its holes: a travel's overlay with the part needs no ring farther from it."""
        owner = self._polygon[near]
        holes = near[near != self._exterior[owner]]
        return shapely.MultiPolygon([
            shapely.Polygon(self._ring_geoms[self._exterior[i]],
                            [self._ring_geoms[h] for h in holes[self._polygon[holes] == i]])
            for i in np.unique(owner)])
