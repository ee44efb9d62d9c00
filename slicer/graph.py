"""Graph helpers shared by the foams and the path planner.

:func:`components` labels connected components (seed 003 §4.1
"Connectivity"); :func:`euler_trails` chains the edges of a planar graph of
polylines into the fewest continuous extrusions (seed 003 §5.4: every beam
printed once; seed 002 §7: fewer restarts than "go to next
closest path"; :func:`euler_trails_of` the same of polylines already gathered in one
array, as a clipper gives them), and :func:`walls_of` cuts trails back into the walls between
junctions; :func:`path_ends` gathers polylines' end points and
:func:`snap_vertices` (or :func:`snap_ends`, from the gathered ends) gives
them shared vertex ids; :func:`gathered` holds polylines as one point array
and their counts, :func:`split_rows` cuts flat point arrays back into
polylines.
"""

from __future__ import annotations

import itertools

import numpy as np


def components(n: int, pairs: np.ndarray) -> np.ndarray:
    """Component label (its smallest vertex) of each of n vertices joined by pairs (E, 2).

    Hooking of roots onto the smaller label along every edge, then pointer
    jumping, until no edge joins two labels (vectorized union-find).
    """
    lab = np.arange(n, dtype=np.int64)
    if len(pairs) == 0:
        return lab
    a, b = np.asarray(pairs[:, 0], np.int64), np.asarray(pairs[:, 1], np.int64)
    while True:
        la, lb = lab[a], lab[b]
        if np.array_equal(la, lb):
            return lab
        m = np.minimum(la, lb)
        np.minimum.at(lab, la, m)
        np.minimum.at(lab, lb, m)
        while True:
            nxt = lab[lab]
            if np.array_equal(nxt, lab):
                break
            lab = nxt


def split_rows(a: np.ndarray, cuts: np.ndarray) -> list[np.ndarray]:
    """``np.split(a, cuts)`` (views of a's rows between the cuts) by slicing: np.split pays two
    axis swaps a piece, and a foam layer has a hundred pieces."""
    bounds = [0, *np.asarray(cuts).tolist(), len(a)]
    return [a[i:j] for i, j in itertools.pairwise(bounds)]


def _gather(polylines: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(all points in one array, each polyline's point count, index of its first point, of its last)."""
    return gathered(np.concatenate(polylines), np.array([len(p) for p in polylines]))


def gathered(flat: np.ndarray, lens: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Polylines given as all their points and each one's point count, as :func:`_gather` gives them."""
    last = np.cumsum(lens) - 1
    return flat, lens, last + 1 - lens, last


def path_ends(polylines: list[np.ndarray], gathered=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each polyline's first, second, second-to-last and last points (P, 2), gathered in one go
    (``gathered``: :func:`_gather` of them, where the caller has it)."""
    flat, _, first, last = gathered or _gather(polylines)
    flat = flat.astype(np.float64, copy=False)
    return flat[first], flat[np.minimum(first + 1, last)], flat[np.maximum(last - 1, first)], flat[last]


def _point_ids(pts: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(id of each point (N,), count of each id): points on the same tol grid node share an id,
    ids in the order of (x, y) of the nodes (as ``np.unique(..., axis=0)`` numbers rows)."""
    keys = np.round(pts / tol).astype(np.int64)
    lo, hi = keys.min(axis=0), keys.max(axis=0)
    span = hi - lo + 1
    if float(span[0]) * float(span[1]) < 2.0 ** 62:       # one integer key per node: a 1-D unique
        one = (keys[:, 0] - lo[0]) * span[1] + (keys[:, 1] - lo[1])
        _, inv, count = np.unique(one, return_inverse=True, return_counts=True)
    else:
        _, inv, count = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return inv.reshape(-1), count


def snap_vertices(polylines: list[np.ndarray], tol: float = 1e-6) -> tuple[np.ndarray, int]:
    """Vertex ids (P, 2) of each polyline's first and last point; ends closer than ~tol share an id."""
    if not polylines:
        return np.zeros((0, 2), np.int64), 0
    p0, _, _, pl = path_ends(polylines)
    return snap_ends(p0, pl, tol)


def snap_ends(p0: np.ndarray, pl: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, int]:
    """:func:`snap_vertices` of polylines whose first and last points (P, 2) are already gathered."""
    inv, count = _point_ids(np.stack([p0, pl], axis=1).reshape(-1, 2), tol)
    return inv.reshape(-1, 2).astype(np.int64), len(count)


def euler_trails(polylines: list[np.ndarray], vid: np.ndarray | None = None, nv: int | None = None) -> list[np.ndarray]:
    """Polylines (edges between vertices vid (P, 2)) chained into trails, each edge exactly once.

    Per component, odd-degree vertices are paired by virtual links (along
    real edges where possible, shortest first; the rest nearest first); an
    Euler circuit (Hierholzer) of the then even multigraph, cut at the virtual
    links, gives the fewest trails (max(1, odd / 2)), in circuit order: each
    trail starts one link away from where the previous one ended.  At each
    vertex the walk leaves by the unused edge turning least from the way it
    came in (at a degree-3 junction it continues instead of restarting); real
    edges before virtual links.  A closed trail comes back as a polyline whose
    last point equals its first.  Deterministic: vertices and edges are
    visited in index order.  ``vid`` defaults to :func:`snap_vertices`.

    The walk runs in ``kernels/chains.cl`` (one work-item: it is sequential);
    here the inputs are gathered and the trails' points assembled, vectorized.
    """
    if not polylines:
        return []
    return euler_trails_of(_gather(polylines), vid, nv)


def euler_trails_of(gathered, vid: np.ndarray | None = None, nv: int | None = None) -> list[np.ndarray]:
    """:func:`euler_trails` of polylines given gathered (:func:`_gather`'s (points, counts, first
    and last indices)), as a clipper's output comes: not cut into arrays only to be joined again."""
    import pyopencl as cl

    from . import runtime

    flat, lens, first, _ = gathered
    P = len(lens)
    if P == 0:
        return []
    p0, p1, pl1, pl = path_ends(None, gathered)
    if vid is None:
        vid, nv = snap_ends(p0, pl)
    vid = np.ascontiguousarray(vid, dtype=np.int32)
    d0, d1 = p1 - p0, pl1 - pl
    for d in (d0, d1):
        n = np.hypot(d[:, 0], d[:, 1])
        d /= np.where(n > 0, n, 1.0)[:, None]
    xy = np.zeros((nv, 2))
    xy[vid[:, 0]] = p0
    xy[vid[:, 1]] = pl
    comp = components(nv, vid)
    deg = np.bincount(vid.ravel(), minlength=nv)
    by_len = np.argsort(np.hypot(pl[:, 0] - p0[:, 0], pl[:, 1] - p0[:, 1]), kind="stable")
    ne = P + nv // 2
    rt = runtime.get()
    with rt.scratch():
        i32 = lambda a: rt.buffer(np.asarray(a, dtype=np.int32))          # noqa: E731
        f32 = lambda a: rt.buffer(np.asarray(a, dtype=np.float32))        # noqa: E731
        ea, eb = np.zeros(ne, np.int32), np.zeros(ne, np.int32)
        ea[:P], eb[:P] = vid[:, 0], vid[:, 1]
        out = np.empty((P, 2), np.int32)
        out_b = rt.empty(P * 8)
        rt.kernel("chains", "euler_trails")(
            rt.queue, (1,), (1,), np.int32(P), np.int32(nv), rt.buffer(ea, write=True), rt.buffer(eb, write=True),
            f32(d0), f32(d1), f32(xy), i32(comp), i32(deg), i32(by_len),
            rt.empty((nv + 1) * 4), rt.empty(2 * ne * 4), rt.empty(nv * 4), rt.empty(max(nv, ne)),
            rt.empty((ne + 1) * 4), rt.empty((ne + 1) * 4), rt.empty(ne * 4), rt.empty(ne * 4), out_b)
        cl.enqueue_copy(rt.queue, out, out_b)
    out_e, out_f = out[:, 0], out[:, 1]
    # Points: each walked edge's points, reversed where it is walked backwards, less its first point
    # where it goes on from the previous edge of its trail.
    e = out_e.astype(np.int64)
    rev, fresh = (out_f & 1).astype(bool), (out_f & 2).astype(bool)
    skip = (~fresh).astype(np.int64)
    count = lens[e] - skip
    at = np.cumsum(count) - count
    q = np.arange(int(count.sum())) - np.repeat(at - skip, count)      # point index within its edge
    n_e, f_e = np.repeat(lens[e], count), np.repeat(first[e], count)
    idx = f_e + np.where(np.repeat(rev, count), n_e - 1 - q, q)
    return split_rows(flat[idx], at[fresh][1:])


def walls_of(trails: list[np.ndarray], tol: float = 1e-6) -> list[np.ndarray]:
    """The trails cut at every junction: the single walls between vertices where three or more
    walls meet (or one ends), as seed 002 §7's "go to next closest path" prints them.

    A point where another trail passes or ends, or that a trail visits twice, is a junction
    (points closer than ~tol are one); a trail's own ends cut nothing more.  The walls cover the
    trails' segments exactly once, in trail order.
    """
    if not trails:
        return []
    lens = np.array([len(t) for t in trails])
    flat = np.concatenate(trails).astype(np.float64, copy=False)
    inv, count = _point_ids(flat, tol)
    cut = count[inv] > 1
    out = []
    start = 0
    for n in lens.tolist():
        inner = np.flatnonzero(cut[start + 1:start + n - 1]) + 1
        bounds = [0, *inner.tolist(), n - 1]
        t = flat[start:start + n]
        out.extend(t[a:b + 1] for a, b in itertools.pairwise(bounds))
        start += n
    return out
