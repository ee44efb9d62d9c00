"""Boundary extraction shared by every label foam (seed 002 §4.4, supplemental §3).

A slice of a label foam is a grid of labels (one cell id per label square).
The deposition paths are the boundaries between squares of different labels:

1. every grid edge between two different labels becomes a directed edge with
   the smaller label on its left, so that along a boundary between two cells
   all edges point the same way;
2. edges are chained through vertices where exactly two edges meet; chains
   end at junctions (3 or 4 edges) and at the grid's border, each walked by
   one work-item of ``kernels/chains.cl``; closed loops are cut once at their
   smallest edge and ranked by pointer jumping in numpy;
3. each chain keeps only the vertices where its ``piece`` changes: the caller
   gives a piece code per edge, constant along a straight piece of the true
   boundary (for the cone foam, the facet pair of Proposition 1 that generates
   the bisector facet), so the jagged staircase becomes its straight pieces,
   each vertex within one label square of the true boundary; where the caller
   also gives the boundary's crossing point per edge, the vertex where a
   piece ends is that crossing point, on the true boundary.

The result is a flat array of lattice vertices (column, row) with a polyline
id each: vectorized to the end, so a 1000 x 1000 slice takes milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass
class Edges:
    """Directed boundary edges of a label grid (H rows, W columns)."""

    tail: np.ndarray      # vertex ids, vertex (row, col) -> row * (W + 1) + col
    head: np.ndarray
    left: np.ndarray      # label on the left (the smaller one)
    right: np.ndarray
    width: int            # W + 1, for converting vertex ids

    def midpoints2(self) -> np.ndarray:
        """Edge midpoints (col, row) in half-lattice units (int32): square (i, j) spans [2j, 2j+2] x [2i, 2i+2]."""
        w = self.width
        col2 = self.tail % w + self.head % w
        row2 = self.tail // w + self.head // w
        return np.stack([col2, row2], axis=1).astype(np.int32)


def boundary_edges(labels: np.ndarray) -> Edges:
    """All grid edges between squares of different labels, oriented smaller label on the left."""
    lab = np.asarray(labels)
    rows, cols = lab.shape
    w = cols + 1
    if (rows + 1) * w >= 2**31:
        raise ValueError("label grid too large for 32-bit vertex ids")
    flat = lab.ravel()
    # Vertical edges between (i, j) and (i, j+1), on column line j + 1 (flat index f = i * cols + j).
    diff = flat[:-1] != flat[1:]
    diff[cols - 1::cols] = False                        # no edge between a row's end and the next row
    f = np.flatnonzero(diff).astype(np.int32)
    a, b = flat[f], flat[f + 1]
    up = a < b
    lo_v = f + f // cols + 1                            # vertex (i, j + 1)
    hi_v = lo_v + w
    v_tail = np.where(up, lo_v, hi_v)
    v_head = np.where(up, hi_v, lo_v)
    v_left, v_right = np.minimum(a, b), np.maximum(a, b)
    # Horizontal edges between (i, j) and (i+1, j), on row line i + 1.
    f = np.flatnonzero(flat[:-cols] != flat[cols:]).astype(np.int32)
    bot, top = flat[f], flat[f + cols]
    east = top < bot
    west_v = f + f // cols + w                          # vertex (i + 1, j)
    east_v = west_v + 1
    h_tail = np.where(east, west_v, east_v)
    h_head = np.where(east, east_v, west_v)
    h_left, h_right = np.minimum(top, bot), np.maximum(top, bot)
    return Edges(tail=np.concatenate([v_tail, h_tail]), head=np.concatenate([v_head, h_head]),
                 left=np.concatenate([v_left, h_left]), right=np.concatenate([v_right, h_right]), width=w)


def _rank(prev: np.ndarray):
    """Pointer jumping: (first edge of chain, position in chain, unfinished mask) for each edge."""
    n = len(prev)
    jump = prev.astype(np.int64)
    dist = (prev >= 0).astype(np.int64)
    first = np.where(prev >= 0, prev, np.arange(n))
    active = np.flatnonzero(jump >= 0)
    for _ in range(max(1, int(np.ceil(np.log2(max(n, 2)))) + 1)):
        if active.size == 0:
            break
        j = jump[active]
        dist[active] += dist[j]
        first[active] = first[j]
        jump[active] = jump[j]
        active = active[jump[active] >= 0]
    unfinished = np.zeros(n, dtype=bool)
    unfinished[active] = True
    return first, dist, unfinished


def _walk(nxt: np.ndarray, heads: np.ndarray):
    """(head, rank) of every edge reached from a chain head, -1 for loop edges (kernels/chains.cl)."""
    import pyopencl as cl

    from . import runtime

    n = len(nxt)
    rt = runtime.get()
    first = np.full(n, -1, dtype=np.int32)
    rank = np.zeros(n, dtype=np.int32)
    first_b, rank_b = rt.buffer(first, write=True), rt.empty(n * 4)
    if len(heads):
        rt.kernel("chains", "chain_walk")(rt.queue, (-(-len(heads) // 64) * 64,), (64,), rt.buffer(nxt),
                                          rt.buffer(heads), np.int32(len(heads)), first_b, rank_b)
    cl.enqueue_copy(rt.queue, first, first_b)
    cl.enqueue_copy(rt.queue, rank, rank_b)
    return first.astype(np.int64), rank.astype(np.int64)


def chain(edges: Edges, nvertices: int, piece: np.ndarray | None = None, cross: np.ndarray | None = None):
    """Chain edges into polylines: (points (M, 2) lattice (col, row), polyline ids (M,)) in path order.

    A chain runs from its first edge's tail vertex to its last edge's head
    vertex.  Between them it keeps, where a run of equal ``piece`` ends,
    either the lattice vertex there (no ``cross``) or the boundary's crossing
    point ``cross`` (E, 2) at the run's last edge, which lies on the true
    straight piece.
    """
    n = len(edges.tail)
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    # A vertex where exactly two edges meet has one coming in and one going out (both have the same
    # smaller label on their left), so a chain goes on through the vertices that are the head of one
    # edge and the tail of one.  Per vertex: its one incoming (outgoing) edge, -1 for none, -2 for
    # more; only the entries at edge ends are ever written or read, so no pass over the whole grid.
    ar = np.arange(n, dtype=np.int32)
    in_edge = np.empty(nvertices, dtype=np.int32)
    in_edge[edges.tail] = -1
    in_edge[edges.head] = ar
    in_edge[edges.head[in_edge[edges.head] != ar]] = -2
    out_edge = np.empty(nvertices, dtype=np.int32)
    out_edge[edges.head] = -1
    out_edge[edges.tail] = ar
    out_edge[edges.tail[out_edge[edges.tail] != ar]] = -2
    t_in, h_out = in_edge[edges.tail], out_edge[edges.head]
    prev = np.where((t_in >= 0) & (out_edge[edges.tail] >= 0), t_in, -1)
    nxt = np.where((h_out >= 0) & (in_edge[edges.head] >= 0), h_out, -1).astype(np.int32)
    first, rank = _walk(nxt, np.flatnonzero(prev < 0).astype(np.int32))
    loop = first < 0
    if loop.any():
        # Closed loops: cut each at its smallest edge id (pointer jumping), then rank them alone.
        cyc = np.flatnonzero(loop)
        local = np.full(n, -1, dtype=np.int64)
        local[cyc] = np.arange(len(cyc))
        sub_prev = local[prev[cyc]]
        mn = cyc.copy()
        jump = sub_prev.copy()
        for _ in range(int(np.ceil(np.log2(max(len(cyc), 2)))) + 1):
            mn = np.minimum(mn, mn[jump])
            jump = jump[jump]
        sub_prev[mn == cyc] = -1
        sub_first, sub_rank, _ = _rank(sub_prev)
        first[cyc] = cyc[sub_first]
        rank[cyc] = sub_rank
    # Order edges by chain, then by rank, with one scatter (no sort).
    is_first = first == np.arange(n)
    heads = np.flatnonzero(is_first)
    length = np.bincount(first, minlength=n)[heads]
    offset = np.zeros(n, dtype=np.int64)
    offset[heads] = np.cumsum(length) - length
    order = np.empty(n, dtype=np.int64)
    order[offset[first] + rank] = np.arange(n)
    starts = is_first[order]
    ends = np.r_[starts[1:], True]
    if piece is None:
        piece = edges.head - edges.tail          # only collinear edges merge
    p = piece[order]
    change = np.r_[p[1:] != p[:-1], True]
    run_end = ends | change
    w = edges.width
    vx = lambda v: np.stack([v % w, v // w], axis=1).astype(np.float64)  # noqa: E731
    # Each position emits, in order: the chain's first vertex, then its own points, then the last vertex.
    if cross is None:
        mid = [(run_end & ~ends, lambda k: vx(edges.head[order[k]]))]
    else:
        c = cross[order]
        mid = [(run_end & ~ends, lambda k: c[k])]
    emits = [(starts, lambda k: vx(edges.tail[order[k]]))] + mid + [(ends, lambda k: vx(edges.head[order[k]]))]
    count = np.zeros(n, dtype=np.int64)
    for m, _ in emits:
        count += m
    out_at = np.cumsum(count) - count
    total = int(out_at[-1] + count[-1])
    pts = np.empty((total, 2))
    ids = np.empty(total, dtype=np.int64)
    chain_no = np.cumsum(starts) - 1
    shift = np.zeros(n, dtype=np.int64)
    for mask, value in emits:
        k = np.flatnonzero(mask)
        at = out_at[k] + shift[k]
        pts[at] = value(k)
        ids[at] = chain_no[k]
        shift[k] += 1
    return pts, ids


def extract(labels: np.ndarray, piece_of: Callable | None = None):
    """Polylines of the label boundaries: (points (M, 2) as lattice (col, row), polyline ids (M,)).

    ``piece_of(edges)`` returns a piece code per edge, or (codes, crossing points).
    """
    lab = np.asarray(labels)
    edges = boundary_edges(lab)
    piece = cross = None
    if piece_of is not None and len(edges.tail):
        piece = piece_of(edges)
        if isinstance(piece, tuple):
            piece, cross = piece
    return chain(edges, (lab.shape[0] + 1) * (lab.shape[1] + 1), piece, cross)
