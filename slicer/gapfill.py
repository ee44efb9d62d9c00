"""Gap fill: single beads of varying width along the middle of places too thin for perimeter loops.

A wall thinner than two beads has no room for a perimeter loop (its two
passes would lie on top of each other), and one thinner than a bead has no
loop at all: without gap fill it would not be printed.  Such gaps are
filled along their medial axis, approximated by the Voronoi diagram of
points spaced ``step`` apart along the gap's boundary (the Voronoi edges
inside the gap, away from the boundary), with the bead as wide as the gap
there (twice the distance to the boundary, within [min_width, max_width]),
measured between the flat sides of the beads around it, plus its own round
sides (a segment is printed as wide as its narrower end).
"""

from __future__ import annotations

import numpy as np
import shapely


def medial_axis(poly, step: float, min_half: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Polylines (N, 2) along the middle of a polygon, with the distance (N,) to its boundary at each
    point; points nearer the boundary than ``min_half`` (the spurs into corners) are cut away."""
    boundary = shapely.segmentize(poly.boundary, step)
    pts = np.unique(shapely.get_coordinates(boundary), axis=0)
    if len(pts) < 3:
        return []
    # Points spaced evenly along a rectangle's sides lie four by four on circles about its middle, and
    # GEOS's Voronoi diagram of many such points comes out wrong (a first layer's 0.24 mm gap round a
    # tube lost its sides' axis): moved a millionth of the step, the same way every time, none is.
    pts = pts + np.random.default_rng(0).uniform(-1e-6, 1e-6, pts.shape) * step
    edges = shapely.get_parts(shapely.voronoi_polygons(shapely.multipoints(pts), only_edges=True))
    if not len(edges):
        return []
    shapely.prepare(poly)
    edges = edges[shapely.contains_properly(poly, edges)]
    if not len(edges):
        return []
    ends = shapely.get_coordinates(edges).reshape(-1, 2, 2)
    d = shapely.distance(poly.boundary, shapely.points(ends.reshape(-1, 2))).reshape(-1, 2)
    edges = edges[(d >= min_half).all(axis=1)]
    # Cocircular boundary points give Voronoi vertices a hair apart and zero-length edges: snap them.
    edges = shapely.set_precision(edges, step * 1e-4)
    edges = edges[shapely.length(edges) > 0]
    if not len(edges):
        return []
    lines = shapely.get_parts(shapely.line_merge(shapely.multilinestrings(edges)))
    # Drop stubs: pieces shorter than the gap is wide with a loose end; merge what remains again.
    for _ in range(8):
        ends = np.round(shapely.get_coordinates(shapely.boundary(lines)) / (step * 1e-3)).astype(np.int64)
        _, inv, count = np.unique(ends, axis=0, return_inverse=True, return_counts=True)
        loose = (count[inv.reshape(-1)] == 1).reshape(-1, 2).any(axis=1) if len(ends) == 2 * len(lines) else \
            np.zeros(len(lines), bool)
        mid = shapely.line_interpolate_point(lines, 0.5, normalized=True)
        stub = loose & (shapely.length(lines) < 2.0 * shapely.distance(poly.boundary, mid))
        if not stub.any() or stub.all():
            break
        lines = shapely.get_parts(shapely.line_merge(shapely.multilinestrings(lines[~stub])))
    out = []
    for line in shapely.get_parts(shapely.simplify(lines, step / 4)):
        c = np.asarray(line.coords)[:, :2]
        if len(c) >= 2:
            out.append((c, shapely.distance(poly.boundary, shapely.points(c))))
    return out


def gap_fill(gaps, width: float, height: float, step: float = 0.1) -> list[tuple[np.ndarray, np.ndarray]]:
    """Beads (points (N, 2), widths (N,)) filling the gaps (a (multi)polygon) of an island of layer
    height ``height``.

    A gap is measured between the flat sides of the beads around it (half a bead spacing from their
    lines): a bead as wide as the gap plus ``width - spacing`` (its round sides) fills it, touching
    them as two loops touch. Gaps narrower than a quarter of a bead width are left empty (they would
    only be a trace of plastic; PrusaSlicer's classic gap fill goes down to 0.12 of a width), widths
    are capped at two beads, and pieces shorter than a bead width are dropped.
    """
    from .shells import bead_spacing, opening

    min_w, max_w = 0.25 * width, 2.0 * width
    flat = width - bead_spacing(width, height)
    gaps = opening(gaps, min_w / 2)
    out = []
    for poly in shapely.get_parts(gaps):
        if poly.geom_type != "Polygon" or poly.is_empty or poly.area < min_w * width:
            continue
        for c, half in medial_axis(poly, step, min_w / 2):
            length = float(np.hypot(*np.diff(c, axis=0).T).sum())
            if length >= width:
                out.append((c, np.clip(2.0 * half + flat, min_w + flat, max_w)))
    return out
