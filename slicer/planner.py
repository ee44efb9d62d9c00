"""Path planning: the order and direction of a layer's extrusions, and the travel between them.

Open paths (infill lines, foam trails) are ordered by nearest neighbour from
the nozzle's position, each entered at its nearer end, then improved by 2-opt
on the sequence (reversing a run of paths reverses each of them too).  Closed
loops (perimeters) start at the vertex nearest the nozzle.  A travel needs a
retraction when it is longer than ``retract_min_travel`` and either leaves
the layer's cross-section or is longer than ``max_unretracted``; one that
leaves it but can go around inside the part within ``max_unretracted``
combs instead (:func:`comb`).  Foam corners are rounded within a tolerance
(:func:`round_corners`).

Seed 002 §5.4 and §7 print the stochastic foam 14-15% slower than straight
infill with a "go to the next closest path" heuristic; here the foam comes
already chained into Euler trails (``slicer.graph.euler_trails``), so the
planner orders far fewer, longer paths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from .graph import split_rows


@dataclass
class Extrusion:
    points: np.ndarray      # (N, 2) mm; a closed loop repeats its first point last
    feature: str            # ;TYPE: name: WALL-OUTER, WALL-INNER, SKIN, FILL, SKIRT, GAP-FILL
    widths: np.ndarray | None = None    # bead width at each point (gap fill); None: the extrusion width
    centres: np.ndarray | None = None   # per point, the arc centre of the segment ending there (round_corners)


SMOOTHING = 0.1             # mm: the default tolerance of round_corners for foam paths
NEIGHBOURS = 8              # candidate endpoints per endpoint for nearest neighbour and 2-opt


def _tour_cost(starts, ends, order, flip, pos):
    s = np.where(flip[:, None], ends[order], starts[order])
    e = np.where(flip[:, None], starts[order], ends[order])
    prev = np.vstack([pos[None], e[:-1]])
    return float(np.hypot(*(s - prev).T).sum())


BRUTE_KNN = 320              # up to this many points, _knn compares every pair with numpy


def _pairs_in_reach(tree, pts: np.ndarray, rows: np.ndarray, reach: float):
    """(a, b, squared distance) of the points b within reach of each point a of rows, a != b, by
    (a, b) (an STRtree query of rows' points, then the exact test on the squared distance)."""
    i, b = tree.query(shapely.points(pts[rows]), predicate="dwithin", distance=reach * (1.0 + 1e-9))
    a = rows[i]
    o = np.argsort(a * len(pts) + b)
    a, b = a[o], b[o]
    dx, dy = (pts[a] - pts[b]).T
    d2 = dx * dx + dy * dy
    keep = (a != b) & (d2 <= reach * reach)
    return a[keep], b[keep], d2[keep]


def _knn(pts: np.ndarray, k: int, brute: bool | None = None) -> np.ndarray:
    """Indices (n, k) of each point's nearest other points, nearest first, -1 past the last found.

    Only points within a radius (a few times the mean spacing) count, ties
    going to the lower index; a point with fewer neighbours in reach gets
    fewer.  The pairs in reach come from comparing every pair at once, up to
    ``BRUTE_KNN`` points, or from a shapely STRtree (``brute`` chooses); both
    give the same lists.  The tree is asked for half the radius first, which
    holds the k nearest of most points (the radius is reckoned over the
    points' bounding box, which a ring or an L fills loosely), then for the
    whole radius around the points with fewer than k in the half.
    """
    n = len(pts)
    out = np.full((n, k), -1, np.int64)
    if n < 2:
        return out
    span = np.ptp(pts, axis=0)
    reach = max(3.0 * math.sqrt(max(span[0] * span[1], 1e-6) / n), 1e-3)
    if n <= BRUTE_KNN if brute is None else brute:
        dx = pts[:, None, 0] - pts[None, :, 0]
        dy = pts[:, None, 1] - pts[None, :, 1]
        d2 = dx * dx + dy * dy
        np.fill_diagonal(d2, np.inf)
        d2[d2 > reach * reach] = np.inf
        # Only the pairs up to each point's k-th nearest distance (ties at it included) are sorted.
        kth = np.partition(d2, min(k, n - 1) - 1, axis=1)[:, min(k, n - 1) - 1]
        a, b = np.nonzero((d2 <= kth[:, None]) & (d2 < np.inf))   # pairs (a, b) in row-major order
        d2 = d2[a, b]
    else:
        tree = shapely.STRtree(shapely.points(pts))
        a, b, d2 = _pairs_in_reach(tree, pts, np.arange(n), reach / 2)
        # k within half the radius: those are the k nearest within the radius too (ties included).
        found = np.bincount(a, minlength=n)
        short = np.flatnonzero(found < k)
        if len(short):
            far = _pairs_in_reach(tree, pts, short, reach)
            keep = found[a] >= k
            a, b, d2 = (np.concatenate([x[keep], y]) for x, y in zip((a, b, d2), far))
    o = np.argsort(d2, kind="stable")           # by a, then distance, then b (stable sorts, last key first)
    o = o[np.argsort(a[o], kind="stable")]
    a, b = a[o], b[o]
    first = np.searchsorted(a, np.arange(n))
    rank = np.arange(len(a)) - first[a]
    sel = rank < k
    out[a[sel], rank[sel]] = b[sel]
    return out


def nearest_neighbour(starts: np.ndarray, ends: np.ndarray, pos, knn: np.ndarray | None = None):
    """Greedy order and flips of open paths (start/end points (n, 2)) from position pos.

    Endpoint 2i is path i's start, 2i + 1 its end; after a path the next one
    is sought among its exit's ``knn`` neighbours first (all endpoints when
    none of them is left).
    """
    n = len(starts)
    pts = np.empty((2 * n, 2))
    pts[0::2], pts[1::2] = starts, ends
    alive = np.ones(n, bool)
    order = np.empty(n, np.int64)
    flip = np.zeros(n, bool)
    p = np.asarray(pos, float)
    exit_pt = -1
    for i in range(n):
        j = -1
        if exit_pt >= 0 and knn is not None:
            for q in knn[exit_pt]:
                if q >= 0 and alive[q >> 1]:
                    j = int(q)
                    break
        if j < 0:
            d = np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1])
            d[np.repeat(~alive, 2)] = np.inf
            j = int(np.argmin(d))
        path = j >> 1
        order[i] = path
        flip[i] = bool(j & 1)
        alive[path] = False
        exit_pt = j ^ 1
        p = pts[exit_pt]
    return order, flip


def two_opt(starts, ends, order, flip, pos, knn: np.ndarray, passes: int = 3):
    """2-opt on an open tour of paths with neighbour lists (reversing a run reverses each path in it).

    For the travel into the path at position i, from point A (the end of
    position i - 1, or pos), the candidate runs i..j are those whose last
    path ends at one of A's ``knn`` neighbours: reversing the run turns the
    travels A -> s_i and e_j -> s_{j+1} into A -> e_j and s_i -> s_{j+1}.
    """
    n = len(order)
    if n < 3:
        return order.copy(), flip.copy()
    # Plain Python lists and floats: this loop reads single elements, which numpy makes slow.
    xy = np.empty((2 * n, 2))
    xy[0::2], xy[1::2] = starts, ends
    pts = xy.tolist()
    nbr = knn.tolist()
    order_l, flip_l = [int(v) for v in order], [bool(v) for v in flip]
    exit_at = [-1] * (2 * n)             # per endpoint: the tour position of the path it is the exit of, or -1
    for k, (path, f) in enumerate(zip(order_l, flip_l)):
        exit_at[(2 * path + f) ^ 1] = k
    pos = [float(pos[0]), float(pos[1])]
    hypot = math.hypot

    for _ in range(passes):
        improved = False
        for i in range(n - 1):
            a_idx = (2 * order_l[i - 1] + flip_l[i - 1]) ^ 1 if i > 0 else -1
            ax, ay = pts[a_idx] if a_idx >= 0 else pos
            sx, sy = pts[2 * order_l[i] + flip_l[i]]
            best, best_j = 1e-9, -1
            d_ai = hypot(ax - sx, ay - sy)
            for q in (nbr[a_idx] if a_idx >= 0 else ()):
                if q < 0:
                    break
                j = exit_at[q]
                if j <= i:                      # q must be the exit of a path after i
                    continue
                ex, ey = pts[q]
                gain = d_ai - hypot(ax - ex, ay - ey)
                if j < n - 1:
                    nx, ny = pts[2 * order_l[j + 1] + flip_l[j + 1]]
                    gain += hypot(ex - nx, ey - ny) - hypot(sx - nx, sy - ny)
                if gain > best:
                    best, best_j = gain, j
            if best_j >= 0:
                order_l[i:best_j + 1] = order_l[i:best_j + 1][::-1]
                flip_l[i:best_j + 1] = [not f for f in flip_l[i:best_j + 1][::-1]]
                for k in range(i, best_j + 1):
                    e = (2 * order_l[k] + flip_l[k]) ^ 1
                    exit_at[e], exit_at[e ^ 1] = k, -1
                improved = True
        if not improved:
            break
    return np.array(order_l, np.int64), np.array(flip_l, bool)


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
    """The order (indices) and flips (reversed or not) that :func:`order_open` applies."""
    starts = np.array([p[0] for p in paths], float)
    ends = np.array([p[-1] for p in paths], float)
    pts = np.empty((2 * len(paths), 2))
    pts[0::2], pts[1::2] = starts, ends
    knn = _knn(pts, NEIGHBOURS)
    pos = np.asarray(pos, float)
    order, flip = nearest_neighbour(starts, ends, pos, knn)
    given, gflip = np.arange(len(paths)), np.zeros(len(paths), bool)
    if _tour_cost(starts, ends, given, gflip, pos) < _tour_cost(starts, ends, order, flip, pos):
        order, flip = given, gflip
    return two_opt(starts, ends, order, flip, pos, knn)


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
    if tol <= 0 or not paths or max(len(p) for p in paths) < 3:
        return (paths, [np.full((len(p), 2), np.nan) for p in paths]) if centres else paths
    lens = np.array([len(p) for p in paths])
    p = np.concatenate(paths).astype(float)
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
    fil = j >= 0
    jj = j[fil]
    ang = a0[jj] + turn[jj] * (k[fil] / chords[jj])
    out[fil] = centre[jj] + r[jj, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    if centres:                         # the chords after a fillet's first tangent point
        on = np.flatnonzero(fil)[k[fil] > 0]
        arc = np.full((len(out), 2), np.nan)
        arc[on] = centre[j[on]]
    # Where two fillets meet in the middle of a segment, their tangent points coincide: keep one.
    pid = np.repeat(np.repeat(np.arange(len(paths)), lens), count)
    gap = np.hypot(*np.diff(out, axis=0).T)
    keep = np.concatenate([[True], (gap > 1e-9) | (pid[1:] != pid[:-1])])
    keep[np.cumsum(np.add.reduceat(count, first)) - 1] = True          # every path keeps its last point
    out, pid = out[keep], pid[keep]
    cuts = np.flatnonzero(np.diff(pid)) + 1
    if centres:
        return split_rows(out, cuts), split_rows(arc[keep], cuts)
    return split_rows(out, cuts)


def reversed_centres(centres: np.ndarray) -> np.ndarray:
    """:func:`round_corners`' centres of a path's segments for the path reversed (``p[::-1]``)."""
    return np.concatenate((centres[:1], centres[:0:-1]))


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


def comb(a, b, inside, max_len: float) -> np.ndarray | None:
    """A travel from a to b that stays inside ``inside`` (a polygon or multipolygon), or None.

    Combing: each stretch of the straight line that leaves ``inside`` (across
    a hole, or outside a concave outline) is replaced by the shorter way
    around the boundary ring it left through.  Returns the points after a
    (ending with b), None when the way is longer than max_len or leaves
    through one ring and comes back through another (another island).
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    seg = shapely.LineString([a, b])
    if inside.covers(seg):
        return b[None]
    out = shapely.get_parts(shapely.difference(seg, inside))
    out = [g for g in out if g.geom_type == "LineString" and g.length > 1e-9]
    if not out:
        return b[None]
    rings = [np.asarray(r.coords)[:, :2] for poly in shapely.get_parts(inside)
             for r in (poly.exterior, *poly.interiors)]
    lines = [shapely.LineString(r) for r in rings]
    pieces = sorted(out, key=lambda g: seg.project(shapely.Point(g.coords[0])))
    route = []
    for g in pieces:
        p, q = np.asarray(g.coords[0]), np.asarray(g.coords[-1])
        if seg.project(shapely.Point(p)) > seg.project(shapely.Point(q)):
            p, q = q, p
        pp, qq = shapely.Point(p), shapely.Point(q)
        k = next((i for i, ln in enumerate(lines) if ln.distance(pp) < 1e-6 and ln.distance(qq) < 1e-6), None)
        if k is None:
            return None
        ring = rings[k]
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ring, axis=0).T))])
        route += [p, *_ring_arc(ring, cum, lines[k].project(pp), lines[k].project(qq)), q]
    route.append(b)
    pts = np.array(route)
    length = float(np.hypot(*np.diff(np.vstack([a, pts]), axis=0).T).sum())
    return pts if length <= max_len else None
