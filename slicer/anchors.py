"""Infill anchors: sparse-infill paths joined end to end along the innermost perimeter.

A foam wall or a rectilinear line that ends on the sparse region's boundary
ends next to the innermost perimeter.  Two such ends that follow each other
along the boundary are joined by extruding along it, as PrusaSlicer joins its
infill lines (its ``infill_anchor_max``): the infill is bonded to the
perimeter there, and the two paths print as one, with no stop, travel or
retraction between them.  Rectilinear lines become a zigzag; a foam's Euler
trails (seed 002 §7: the foam prints slower than straight-line infill;
§5.4: than rhombic infill) lose the restarts at the boundary.

A join runs on the region's boundary, where a bead overlaps the perimeter by
the infill overlap (``shells.split_infill``), and only where that boundary
is the perimeter's (``rim``), never along a skin.
"""

from __future__ import annotations

import numpy as np
import shapely

from .graph import path_ends, snap_ends, split_rows

ON_RIM = 1e-5          # mm: how near an end must lie to the boundary, and a join to the rim
MIN_STEP = 0.001       # mm: a way keeps to the ring within this (a micrometre: beneath the G-code's 3 decimals)
MIN_WAY = 0.01         # mm: two ends closer than this along the ring are joined without a way between them


def _ways(ring: np.ndarray, cum: np.ndarray, s: np.ndarray, ends: np.ndarray,
          which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ways along a closed ring (N + 1, 2; arc lengths cum) forward from end i to the next, for
    each i in ``which``: from ``ends[i]`` (at arc length s[i], s sorted) to ends[i + 1] (the last to
    the first, past the ring's start), through the ring's vertices strictly between them.  All in
    one array, built at once (a layer has a hundred): (points, index of each way's first point)."""
    total = cum[-1]
    ring2 = np.vstack([ring[:-1], ring])
    cum2 = np.concatenate([cum[:-1], cum + total])
    s0, s1 = s[which], np.concatenate((s[1:], s[:1]))[which]
    s1 = np.where(s1 < s0, s1 + total, s1)
    lo = np.searchsorted(cum2, s0 + ON_RIM, side="right")       # the first vertex past s0 (and ON_RIM)
    hi = np.maximum(np.searchsorted(cum2, s1 - ON_RIM, side="left"), lo)
    count = hi - lo + 2
    start = np.cumsum(count) - count
    way_of = np.repeat(np.arange(len(which)), count)
    at = np.arange(len(way_of)) - start[way_of]                 # a point's place in its way
    flat = ring2[np.minimum(lo[way_of] + at - 1, len(ring2) - 1)]
    flat[start] = ends[which]
    flat[start + count - 1] = ends[(which + 1) % len(ends)]
    return flat, start


def _on_rim(flat: np.ndarray, start: np.ndarray, rim) -> np.ndarray:
    """Per way (:func:`_ways`: points, each way's first index), whether every point of it and the
    middle of every segment lie on rim (within ON_RIM)."""
    mid = (flat[1:] + flat[:-1]) / 2
    seg = np.ones(len(mid), bool)
    seg[start[1:] - 1] = False                                  # no segment from one way to the next
    shapely.prepare(rim)            # an index of its segments: 10x quicker on a fine mesh's outline
    ok = shapely.dwithin(rim, shapely.points(np.vstack([flat, mid[seg]])), ON_RIM)
    on_pts, on_mid = ok[:len(flat)], ok[len(flat):]
    return np.logical_and.reduceat(on_pts, start) & np.logical_and.reduceat(on_mid, start - np.arange(len(start)))


def connect(paths: list[np.ndarray], region, max_len: float, rim=None) -> list[np.ndarray]:
    """The paths with ends on region's boundary joined along it, where the way is at most max_len mm.

    The ends are those where a path ends alone (not a closed path's).  Around
    each ring of region (an outline or a hole), from the end after the
    longest gap between two of them, each end is joined to the next one when
    neither is joined yet, the way between them is no longer than max_len and
    lies on ``rim`` (lines; None: anywhere on the boundary), and the join
    links two different chains of paths (joining a chain's own two ends would
    only close it into a loop, no start saved).  In order around the ring,
    each end left out leaves its next one free to join (shortest first would
    strand ends between two shorter ways), and rectilinear lines become one
    zigzag: a join refused on one side puts the other side back in step.  Joined chains come back as one polyline each (path,
    way, path, ...), in the order of their first path; the rest as they were.
    Deterministic: the rings in order, outline before holes.
    """
    if max_len <= 0 or len(paths) < 2:
        return paths
    region = shapely.get_parts(region)
    p0, _, _, pl = path_ends(paths)
    vid, nv = snap_ends(p0, pl)
    count = np.bincount(vid.ravel(), minlength=nv)
    xy = np.empty((nv, 2))
    xy[vid[:, 0]], xy[vid[:, 1]] = p0, pl
    free = (count == 1)
    free[vid[vid[:, 0] == vid[:, 1], 0]] = False           # a closed path's start is no end
    cand = np.flatnonzero(free)
    if len(cand) < 2:
        return paths
    end_of = np.full(nv, -1, np.int64)                     # the path end (2 path + 0 first / 1 last) at a vertex
    end_of[vid[:, 0]] = 2 * np.arange(len(paths))
    end_of[vid[:, 1]] = 2 * np.arange(len(paths)) + 1
    end_of = end_of.tolist()                               # read one by one below
    pts = shapely.points(xy[cand])
    chain = list(range(len(paths)))                        # union-find over paths

    def root(i):
        while chain[i] != i:
            chain[i] = chain[chain[i]]
            i = chain[i]
        return i

    partner: dict[int, tuple[int, np.ndarray]] = {}       # path end -> (path end joined, way from it)

    def usable(w):
        """Whether the way w = (length, vertex a, vertex b, way's points or None) may be taken."""
        length, a, b, way = w
        if way is None:
            return False
        ea, eb = end_of[a], end_of[b]
        return not (ea in partner or eb in partner or root(ea >> 1) == root(eb >> 1))

    def take(w):
        length, a, b, way = w
        ea, eb = end_of[a], end_of[b]
        ra, rb = root(ea >> 1), root(eb >> 1)
        if length < MIN_WAY:  # two walls meeting the boundary at one point, or nearly: the second goes on from there
            way = way[:1]
        elif len(way) > 2:  # a rounded corner of the region has points micrometres apart (3 decimals merge them)
            way = shapely.get_coordinates(shapely.simplify(shapely.linestrings(way), MIN_STEP))
        chain[max(ra, rb)] = min(ra, rb)
        partner[ea] = (eb, way)
        partner[eb] = (ea, way[::-1])

    for ring_geom in (r for poly in region for r in (poly.exterior, *poly.interiors)):
        shapely.prepare(ring_geom)
        near = cand[shapely.dwithin(ring_geom, pts, ON_RIM)]
        if len(near) < 2:
            continue
        ring = shapely.get_coordinates(ring_geom)
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ring, axis=0).T))])
        s = shapely.line_locate_point(ring_geom, shapely.points(xy[near]))
        o = np.argsort(s, kind="stable")
        near, s = near[o], s[o]
        n = len(near)
        gap = (np.concatenate((s[1:], s[:1])) - s) % cum[-1]
        first = (int(np.argmax(gap)) + 1) % n           # start after the longest gap: the ring's natural break
        # The ways' shapes do not depend on the joins made: those short enough, and on the rim, at once.
        short = np.flatnonzero((gap > 0) & (gap <= max_len))
        ways: list = [None] * n
        if len(short):
            flat, start = _ways(ring, cum, s, xy[near], short)
            ok = _on_rim(flat, start, rim) if rim is not None else np.ones(len(short), bool)
            for i, w, good in zip(short.tolist(), split_rows(flat, start[1:]), ok.tolist()):
                ways[i] = w if good else None
        gaps, ids = gap.tolist(), near.tolist()
        q = [(gaps[i], ids[i], ids[(i + 1) % n], ways[i]) for i in ((first + t) % n for t in range(n))]
        t = 0
        while t < len(q):
            if not usable(q[t]):
                t += 1
                continue
            take(q[t])
            t += 2
    if not partner:
        return paths
    joined = {end >> 1 for end in partner}
    out, done = [], set()
    for i in range(len(paths)):
        if i not in joined:                                 # most paths: no join at either end
            out.append(paths[i])
            continue
        if i in done:
            continue
        # Walk to one end of i's chain, then along the whole chain from there.
        end = 2 * i
        while end in partner:                               # chains have two ends: joins close no loop
            end = partner[end][0] ^ 1
        piece = []
        while True:
            k = end >> 1
            done.add(k)
            p = paths[k] if end & 1 == 0 else paths[k][::-1]
            piece.append(p if not piece else p[1:])
            out_end = end ^ 1
            if out_end not in partner:
                break
            nxt, way = partner[out_end]
            piece.append(way[1:])
            end = nxt
        out.append(np.concatenate(piece) if len(piece) > 1 else piece[0])
    return out
