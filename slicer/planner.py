"""Path planning: the order and direction of a layer's extrusions, and the travel between them.

Open paths (infill lines, foam trails) are ordered by nearest neighbour from
the nozzle's position, each entered at its nearer end, then improved by 2-opt
on the sequence (reversing a run of paths reverses each of them too).  Closed
loops (perimeters) start at the vertex nearest the nozzle.  A travel needs a
retraction when it is longer than ``retract_min_travel`` and either leaves
the layer's cross-section or is longer than ``max_unretracted``.

Seed 002 §5.4 and §7 print the stochastic foam 14-15% slower than straight
infill with a "go to the next closest path" heuristic; here the foam comes
already chained into Euler trails (``slicer.graph.euler_trails``), so the
planner orders far fewer, longer paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

TWO_OPT_REACH = 150         # 2-opt reverses runs of at most this many paths


@dataclass
class Extrusion:
    points: np.ndarray      # (N, 2) mm; a closed loop repeats its first point last
    feature: str            # ;TYPE: name: WALL-OUTER, WALL-INNER, SKIN, FILL, SKIRT
    closed: bool = False


def _tour_cost(starts, ends, order, flip, pos):
    s = np.where(flip[:, None], ends[order], starts[order])
    e = np.where(flip[:, None], starts[order], ends[order])
    prev = np.vstack([pos[None], e[:-1]])
    return float(np.hypot(*(s - prev).T).sum())


def nearest_neighbour(starts: np.ndarray, ends: np.ndarray, pos) -> tuple[np.ndarray, np.ndarray]:
    """Greedy order and flips of open paths (start/end points (n, 2)) from position pos."""
    n = len(starts)
    alive = np.ones(n, bool)
    order = np.empty(n, np.int64)
    flip = np.zeros(n, bool)
    p = np.asarray(pos, float)
    for i in range(n):
        ds = np.hypot(starts[:, 0] - p[0], starts[:, 1] - p[1])
        de = np.hypot(ends[:, 0] - p[0], ends[:, 1] - p[1])
        d = np.minimum(ds, de)
        d[~alive] = np.inf
        j = int(np.argmin(d))
        order[i] = j
        flip[i] = de[j] < ds[j]
        alive[j] = False
        p = starts[j] if flip[i] else ends[j]
    return order, flip


def two_opt(starts, ends, order, flip, pos, passes: int = 4, reach: int = TWO_OPT_REACH):
    """2-opt on an open tour of paths: reverse runs i..j (j - i < reach) while it shortens the travel."""
    order, flip = order.copy(), flip.copy()
    n = len(order)
    if n < 3:
        return order, flip
    for _ in range(passes):
        improved = False
        s = np.where(flip[:, None], ends[order], starts[order])
        e = np.where(flip[:, None], starts[order], ends[order])
        prev_end = np.vstack([np.asarray(pos, float)[None], e[:-1]])       # prev_end[i]: the point before path i
        for i in range(n - 1):
            # Reversing i..j turns travel prev_end[i]->s[i] and e[j]->s[j+1] into prev_end[i]->e[j] and s[i]->s[j+1].
            j = np.arange(i + 1, min(n, i + reach))
            old = np.hypot(*(s[i] - prev_end[i])) + np.where(
                j < n - 1, np.hypot(*(s[np.minimum(j + 1, n - 1)] - e[j]).T), 0.0)
            new = np.hypot(*(e[j] - prev_end[i]).T) + np.where(
                j < n - 1, np.hypot(*(s[np.minimum(j + 1, n - 1)] - s[i]).T), 0.0)
            gain = old - new
            k = int(np.argmax(gain))
            if gain[k] > 1e-9:
                jj = int(j[k])
                order[i:jj + 1] = order[i:jj + 1][::-1].copy()
                flip[i:jj + 1] = ~flip[i:jj + 1][::-1]
                s = np.where(flip[:, None], ends[order], starts[order])
                e = np.where(flip[:, None], starts[order], ends[order])
                prev_end = np.vstack([np.asarray(pos, float)[None], e[:-1]])
                improved = True
        if not improved:
            break
    return order, flip


def order_open(paths: list[np.ndarray], pos) -> list[np.ndarray]:
    """Open paths ordered and oriented to shorten travel from pos (nearest neighbour, then 2-opt).

    The given order is kept as a candidate too (a foam's trails come in the
    order of their Euler circuit, each one a single edge from the next).
    """
    if not paths:
        return []
    starts = np.array([p[0] for p in paths], float)
    ends = np.array([p[-1] for p in paths], float)
    order, flip = nearest_neighbour(starts, ends, pos)
    given = np.arange(len(paths))
    gflip = np.zeros(len(paths), bool)
    if _tour_cost(starts, ends, given, gflip, np.asarray(pos, float)) < _tour_cost(starts, ends, order, flip,
                                                                                     np.asarray(pos, float)):
        order, flip = given, gflip
    order, flip = two_opt(starts, ends, order, flip, pos)
    return [paths[i][::-1] if f else paths[i] for i, f in zip(order, flip)]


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
