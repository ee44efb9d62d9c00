"""Polylines clipped to a convex polygon, in numpy (Liang-Barsky against each edge's half-plane).

A part's sparse region is often one convex polygon (a box's, a cylinder's,
a tensile bar's gauge section).  There a foam layer's hundred walls are
clipped without GEOS's overlay, which costs 10-25 µs for each wall that
crosses the boundary: a point is inside a convex polygon when it lies on
the inner side of every edge, a segment's inside part is the one interval
of its parameter on the inner side of all of them, and a polyline's pieces
are its runs of segments whose intervals meet at a vertex.  The region is
closed (a wall along its boundary is kept), as GEOS's intersection is: a point within rounding
(1e-12 of the coordinates' size) of an edge's line counts as on it.
"""

from __future__ import annotations

import numpy as np
import shapely

from .graph import gathered


def convex_ring(region) -> np.ndarray | None:
    """The exterior (K, 2), counter-clockwise and not closed, of ``region`` where it is one convex polygon
    without holes (collinear vertices allowed); else None."""
    if region.geom_type == "MultiPolygon":
        if len(region.geoms) != 1:
            return None
        region = region.geoms[0]
    if region.geom_type != "Polygon" or region.is_empty or len(region.interiors):
        return None
    v = shapely.get_coordinates(region.exterior)[:-1]
    e = np.diff(v, axis=0, append=v[:1])
    if not e.any(axis=1).all():                                     # repeated vertices
        v = v[e.any(axis=1)]
        e = np.diff(v, axis=0, append=v[:1])
    if len(v) < 3:
        return None
    nxt = np.concatenate([e[1:], e[:1]])
    # The sine of each turn; within rounding of zero (a circle's offset has such nearly straight
    # vertices, turning either way by 1e-14) the vertex counts as straight.
    turn = (e[:, 0] * nxt[:, 1] - e[:, 1] * nxt[:, 0]) / (np.hypot(e[:, 0], e[:, 1]) * np.hypot(nxt[:, 0], nxt[:, 1]))
    turn[np.abs(turn) <= 1e-9] = 0.0
    if (turn <= 0).all():
        v, turn = v[::-1], -turn
    if not (turn >= 0).all() or not (turn > 0).any():
        return None
    return np.ascontiguousarray(v)


def clip_convex(flat: np.ndarray, lens: np.ndarray, ring: np.ndarray):
    """Polylines (all points (M, 2), each one's point count) clipped to the convex polygon ``ring``
    (:func:`convex_ring`), as ``graph.gathered`` gives polylines: (points, each piece's point count,
    index of its first point, of its last).  The polylines inside the polygon (every point strictly
    inside) come first, as they are, in order; then the pieces of the others, in order along each.
    A piece that only touches the polygon (a point), and a polyline of fewer than two points, is
    dropped."""
    flat = np.asarray(flat, np.float64)
    lens = np.asarray(lens, np.int64)
    if (lens < 2).any():
        flat, lens = flat[np.repeat(lens >= 2, lens)], lens[lens >= 2]
    edge = np.diff(ring, axis=0, append=ring[:1])
    normal = np.stack([-edge[:, 1], edge[:, 0]], axis=1)          # pointing inside
    offset = (ring * normal).sum(axis=1)
    side = flat @ normal.T - offset                                 # (M, K): > 0 on the inner side
    # On an edge's line within rounding (a wall along the boundary, a vertex on it): on it exactly, so
    # that a segment along an edge is neither cut short nor taken for one that crosses it.
    scale = 1e-12 * np.hypot(normal[:, 0], normal[:, 1]) * (1.0 + np.abs(ring).max() + np.abs(flat).max(initial=0.0))
    side[np.abs(side) <= scale] = 0.0
    first = np.cumsum(lens) - lens
    inside = np.logical_and.reduceat((side > 0).all(axis=1), first) if len(lens) else np.zeros(0, bool)
    point_line = np.repeat(np.arange(len(lens)), lens)
    if inside.all():
        return gathered(flat, lens)
    kept = inside[point_line]
    # The segments of the other polylines: from point i to i + 1 of the same one.
    rest = np.flatnonzero(~kept)                                    # whole polylines: i + 1 follows i
    seg = rest[:-1][point_line[rest[1:]] == point_line[rest[:-1]]]
    p0, p1 = flat[seg], flat[seg + 1]
    f0, f1 = side[seg], side[seg + 1]
    fd = f1 - f0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -f0 / fd
    t_in = np.maximum(np.where(fd > 0, t, -np.inf).max(axis=1), 0.0)
    t_out = np.minimum(np.where(fd < 0, t, np.inf).min(axis=1), 1.0)
    ok = (t_in < t_out) & ~((fd == 0) & (f0 < 0)).any(axis=1)
    line = point_line[seg]
    # A piece goes on from the segment before where both meet at a vertex inside.
    cont = np.zeros(len(seg), bool)
    cont[1:] = ok[1:] & ok[:-1] & (line[1:] == line[:-1]) & (t_in[1:] == 0) & (t_out[:-1] == 1)
    head = ok & ~cont
    good = np.flatnonzero(ok)
    piece = (np.cumsum(head) - 1)[good]                            # the piece of each segment kept
    heads = np.flatnonzero(head)
    n_seg = np.bincount(piece, minlength=len(heads))
    count = n_seg + 1
    at = np.cumsum(count) - count
    pieces = np.empty((int(count.sum()), 2))
    # Where a piece starts and where each of its segments ends: a vertex as it is, else the crossing.
    h, g = heads, good
    pieces[at] = np.where((t_in[h] == 0)[:, None], p0[h], p0[h] + t_in[h, None] * (p1[h] - p0[h]))
    end = np.where((t_out[g] == 1)[:, None], p1[g], p0[g] + t_out[g, None] * (p1[g] - p0[g]))
    pieces[at[piece] + 1 + np.arange(len(g)) - np.repeat(np.cumsum(n_seg) - n_seg, n_seg)] = end
    return gathered(np.concatenate([flat[kept], pieces]), np.concatenate([lens[inside], count]))
