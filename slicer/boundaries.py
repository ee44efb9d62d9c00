"""Boundary extraction shared by every label foam (seed 002 §4.4, supplemental §3).

A slice of a label foam is a grid of labels (one cell id per label square).
The deposition paths are the boundaries between squares of different labels:

1. every grid edge between two different labels becomes a directed edge with
   the smaller label on its left, so that along a boundary between two cells
   all edges point the same way;
2. edges are chained through vertices where exactly two edges meet; chains
   end at junctions (3 or 4 edges) and at the grid's border; closed loops are
   cut once at their smallest edge;
3. each chain keeps only the vertices where its ``piece`` changes: the caller
   gives a piece code per edge, constant along a straight piece of the true
   boundary (for the cone foam, the facet pair of Proposition 1 that generates
   the bisector facet), so the jagged staircase becomes its straight pieces,
   each vertex within one label square of the true boundary; where the caller
   also gives the boundary's crossing point per edge, the vertex where a
   piece ends is that crossing point, on the true boundary.

All of it runs in ``kernels/chains.cl`` (the ``boundary_*`` kernels), the
edges staying on the device from the labels to the points; the host only adds
up counts into offsets and cuts the closed loops.  The result is a flat array
of lattice vertices (column, row) with a polyline id each, chains in the order
of their first edges.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass
class Edges:
    """Directed boundary edges of a label grid (H rows, W columns), as device buffers.

    Vertex (row, col) has id row * (W + 1) + col; ``mid2`` holds each edge's
    midpoint (col, row) in half-lattice units (int2: square (i, j) spans
    [2j, 2j+2] x [2i, 2i+2]), ``left`` and ``right`` its labels (the smaller on
    the left).
    """

    n: int
    tail: object
    head: object
    left: object
    right: object
    mid2: object
    width: int            # W + 1, for converting vertex ids
    next: object = None   # each edge's successor along its chain (-1: none), set before piece_of sees them


def _items(n: int) -> tuple[int]:
    """The global work size for n work-items in groups of 64."""
    return (-(-n // 64) * 64,)


def _device_edges(rt, lab_b, rows: int, cols: int):
    """The edges of the labels grid on the device, and the maps from a grid position to its vertical and
    horizontal edge's id (written only where there is one)."""
    import pyopencl as cl

    k = lambda name: rt.kernel("chains", name)     # noqa: E731
    g = _items(rows)
    counts_b = rt.empty(2 * rows * 4)
    k("boundary_count")(rt.queue, g, (64,), lab_b, np.int32(rows), np.int32(cols), counts_b)
    counts = np.empty(2 * rows, dtype=np.int32)
    cl.enqueue_copy(rt.queue, counts, counts_b)
    sums = np.cumsum(counts)
    n = int(sums[-1])
    off = (sums - counts).astype(np.int32)
    bufs = [rt.empty(n * 4) for _ in range(4)]
    mid2_b = rt.empty(n * 8)
    eid_v, eid_h = rt.empty(rows * cols * 4), rt.empty(rows * cols * 4)
    if n:
        k("boundary_edges")(rt.queue, g, (64,), lab_b, np.int32(rows), np.int32(cols), rt.buffer(off[:rows]),
                            rt.buffer(off[rows:]), *bufs, mid2_b, eid_v, eid_h)
    return Edges(n, *bufs, mid2_b, cols + 1), eid_v, eid_h


def extract(labels, piece_of: Callable | None = None, shape: tuple[int, int] | None = None):
    """Polylines of the label boundaries: (points (M, 2) as lattice (col, row), polyline ids (M,)).

    ``labels``: the grid (H, W) of int labels, or, with its ``shape``, a device buffer of it (int32,
    row-major).

    ``piece_of(edges)`` returns a device buffer of an int32 piece code per
    edge, or (codes, crossing points as float2, read only at an edge whose
    successor ``edges.next`` has another code); without it only collinear
    edges merge.  A chain runs from its first edge's tail vertex to its last
    edge's head vertex.  Between them it keeps, where a run of equal piece
    ends, either the lattice vertex there (no crossing points) or the
    boundary's crossing point at the run's last edge, which lies on the true
    straight piece.
    """
    import pyopencl as cl

    from . import runtime

    rt = runtime.get()
    lab = np.ascontiguousarray(labels, dtype=np.int32) if shape is None else None
    rows, cols = lab.shape if shape is None else shape
    if (rows + 1) * (cols + 1) >= 2**31:
        raise ValueError("label grid too large for 32-bit vertex ids")
    lab_b = rt.buffer(lab) if shape is None else labels
    edges, eid_v, eid_h = _device_edges(rt, lab_b, rows, cols)
    n = edges.n
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    g = _items(n)
    prev_b, next_b = rt.empty(n * 4), rt.empty(n * 4)
    cl.enqueue_fill_buffer(rt.queue, prev_b, np.int32(-1), 0, n * 4)
    rt.kernel("chains", "boundary_links")(rt.queue, g, (64,), lab_b, np.int32(rows), np.int32(cols), eid_v, eid_h,
                                          edges.tail, edges.mid2, np.int32(n), prev_b, next_b)
    edges.next = next_b
    piece_b = cross_b = None
    if piece_of is not None:
        piece_b = piece_of(edges)
        if isinstance(piece_b, tuple):
            piece_b, cross_b = piece_b
    unused = rt.empty(4)
    piece = (unused if piece_b is None else piece_b, np.int32(piece_b is not None))
    info_b = rt.buffer(np.full(n, -1, dtype=np.int32), write=True)
    rt.kernel("chains", "boundary_chains")(rt.queue, g, (64,), prev_b, next_b, edges.tail, edges.head, *piece,
                                           np.int32(n), info_b)
    info = np.empty(n, dtype=np.int32)
    cl.enqueue_copy(rt.queue, info, info_b)
    heads = np.flatnonzero(info > 0)                 # chain heads, with their point counts
    count = info[heads]
    loops = np.flatnonzero(info < 0)
    if len(loops):
        # Closed loops: each is cut at its smallest edge id (pointer jumping along next); a loop of L
        # edges has at most L + 1 points, and the slots it leaves unused are dropped below.
        nxt = np.empty(n, dtype=np.int32)
        cl.enqueue_copy(rt.queue, nxt, next_b)
        local = np.full(n, -1, dtype=np.int64)
        local[loops] = np.arange(len(loops))
        jump = local[nxt[loops]]
        mn = loops.copy()
        for _ in range(int(np.ceil(np.log2(max(len(loops), 2)))) + 1):
            mn = np.minimum(mn, mn[jump])
            jump = jump[jump]
        cut, size = np.unique(mn, return_counts=True)
        heads = np.concatenate([heads, cut])
        count = np.concatenate([count, size + 1])
        order = np.argsort(heads, kind="stable")
        heads, count = heads[order], count[order]
    at = np.cumsum(count) - count
    total = int(at[-1] + count[-1])
    out_b = rt.buffer(np.full((total, 3), -1, dtype=np.int32), write=True)
    rt.kernel("chains", "boundary_points")(
        rt.queue, _items(len(heads)), (64,), rt.buffer(heads.astype(np.int32)), np.int32(len(heads)),
        rt.buffer(at.astype(np.int32)), next_b, edges.tail, edges.head, np.int32(edges.width), *piece,
        unused if cross_b is None else cross_b, np.int32(cross_b is not None), out_b)
    out = np.empty((total, 3), dtype=np.int32)
    cl.enqueue_copy(rt.queue, out, out_b)
    if len(loops):
        out = out[out[:, 2] >= 0]
    return out[:, :2].view(np.float32).astype(np.float64), out[:, 2].astype(np.int64)
