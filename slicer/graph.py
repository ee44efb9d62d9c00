"""Graph helpers shared by the foams and the path planner.

:func:`components` labels connected components (seed 003 §4.1
"Connectivity"); :func:`euler_trails` chains the edges of a planar graph of
polylines into the fewest continuous extrusions (seed 003 §5.4: every beam
printed once; seed 002 §5.4 and §7: fewer restarts than "go to the next
closest path"), and :func:`walls_of` cuts trails back into the walls between
junctions; :func:`path_ends` gathers polylines' end points and
:func:`snap_vertices` gives them shared vertex ids; :func:`split_rows` cuts
flat point arrays back into polylines.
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


def path_ends(polylines: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each polyline's first, second, second-to-last and last points (P, 2), gathered in one go."""
    lens = np.array([len(p) for p in polylines])
    flat = np.concatenate(polylines).astype(np.float64, copy=False)
    last = np.cumsum(lens) - 1
    first = last + 1 - lens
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
    inv, count = _point_ids(np.stack([p0, pl], axis=1).reshape(-1, 2), tol)
    return inv.reshape(-1, 2).astype(np.int64), len(count)


def euler_trails(polylines: list[np.ndarray], vid: np.ndarray | None = None, nv: int | None = None) -> list[np.ndarray]:
    """Polylines (edges between vertices vid (P, 2)) chained into trails, each edge exactly once.

    Per component, odd-degree vertices are paired by virtual links (along
    real edges where possible); an Euler circuit (Hierholzer) of the then
    even multigraph, cut at the virtual links, gives the fewest trails
    (max(1, odd / 2)), in circuit order: each trail starts one link away
    from where the previous one ended.  At each vertex the walk
    leaves by the unused edge turning least from the way it came in (at a
    degree-3 junction it continues instead of restarting); real edges before
    virtual links.  A closed trail comes back as a polyline whose last point
    equals its first.  Deterministic: vertices and edges are visited in index
    order.  ``vid`` defaults to :func:`snap_vertices`.
    """
    P = len(polylines)
    if P == 0:
        return []
    if vid is None:
        vid, nv = snap_vertices(polylines)
    xy = np.zeros((nv, 2))
    ea = vid[:, 0].tolist()
    eb = vid[:, 1].tolist()
    # Unit direction leaving each end along its polyline.
    p0, p1, pl1, pl = path_ends(polylines)
    d0, d1 = p1 - p0, pl1 - pl
    for d in (d0, d1):
        n = np.hypot(d[:, 0], d[:, 1])
        d /= np.where(n > 0, n, 1.0)[:, None]
    xy[vid[:, 0]] = p0
    xy[vid[:, 1]] = pl
    comp = components(nv, vid)
    deg = np.bincount(vid.ravel(), minlength=nv)
    odd = np.flatnonzero(deg % 2 == 1)
    # Virtual links between odd vertices: first along real edges (shortest first), so the travel from
    # one trail's end to the next trail's start runs over a wall already printed (the cheap pairing of
    # the Chinese postman); the odd vertices left over are paired nearest first within their component.
    lengths = np.hypot(pl[:, 0] - p0[:, 0], pl[:, 1] - p0[:, 1])
    is_odd = (deg % 2 == 1).tolist()
    matched = [False] * nv
    for e in np.argsort(lengths, kind="stable").tolist():
        a, b = ea[e], eb[e]
        if a != b and is_odd[a] and is_odd[b] and not matched[a] and not matched[b]:
            matched[a] = matched[b] = True
            ea.append(a)
            eb.append(b)
    left = np.array([v for v in odd.tolist() if not matched[v]], np.int64)
    for c in np.unique(comp[left]):
        o = left[comp[left] == c].tolist()
        while len(o) > 1:
            a = o.pop(0)
            d = np.hypot(*(xy[o] - xy[a]).T)
            b = o.pop(int(np.argmin(d)))
            ea.append(a)
            eb.append(b)
    ne = len(ea)
    dirs = [d0.tolist(), d1.tolist()]
    adj = [[] for _ in range(nv)]
    for e in range(ne):
        adj[ea[e]].append(e)
        adj[eb[e]].append(e)
    used = [False] * ne
    ptr = [0] * nv
    out = []
    done = set()
    for start in range(nv):
        if deg[start] == 0 or comp[start] in done:
            continue
        done.add(comp[start])
        circuit = []                      # (edge, vertex reached), in reverse Hierholzer order
        stack = [(start, -1)]
        while stack:
            v, e_in = stack[-1]
            lst = adj[v]
            while ptr[v] < len(lst) and used[lst[ptr[v]]]:
                ptr[v] += 1
            if ptr[v] < len(lst):
                din = None
                if 0 <= e_in < P:          # arriving direction: minus the direction leaving v along e_in
                    dv = dirs[1] if eb[e_in] == v else dirs[0]
                    din = dv[e_in]
                best, best_score = -1, None
                for e in lst[ptr[v]:]:
                    if used[e]:
                        continue
                    if e >= P:
                        score = (1, 0.0, e)
                    elif din is None:
                        score = (0, 0.0, e)
                    else:
                        do = dirs[0][e] if ea[e] == v else dirs[1][e]
                        score = (0, din[0] * do[0] + din[1] * do[1], e)   # = -cos(turn): straightest first
                    if best_score is None or score < best_score:
                        best, best_score = e, score
                used[best] = True
                stack.append((eb[best] if ea[best] == v else ea[best], best))
            else:
                stack.pop()
                if e_in >= 0:
                    circuit.append((e_in, v))
        circuit.reverse()
        seq_v = [start] + [v for _, v in circuit]
        seq_e = [e for e, _ in circuit]
        virt = [i for i, e in enumerate(seq_e) if e >= P]
        if virt:                           # rotate to begin right after a virtual link
            r = virt[0] + 1
            seq_e = seq_e[r:] + seq_e[:r]
            seq_v = seq_v[r:-1] + seq_v[:r] + [seq_v[r]]
        cur = []
        for i, e in enumerate(seq_e):
            if e >= P:
                if cur:
                    out.append(np.concatenate(cur))
                cur = []
                continue
            p = polylines[e]
            p = p if ea[e] == seq_v[i] else p[::-1]
            cur.append(p if not cur else p[1:])
        if cur:
            out.append(np.concatenate(cur))
    return out


def walls_of(trails: list[np.ndarray], tol: float = 1e-6) -> list[np.ndarray]:
    """The trails cut at every junction: the single walls between vertices where three or more
    walls meet (or one ends), as seed 002 §5.4's "go to the next closest path" prints them.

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
