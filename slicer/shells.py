"""Shells of a layer: perimeters, solid skins and the sparse infill region.

Geometry follows the usual FFF bead model: a bead of width w and height h
has a stadium cross-section, area ``h (w - h) + pi h^2 / 4``, and two
neighbouring beads are ``w - h (1 - pi / 4)`` apart (their flat sides just
touch).  Perimeter i of a layer's cross-section runs ``w / 2 + i s`` inside
its edge; the infill clip region lies ``(1/2 - overlap) w`` inside the inner
edge of the innermost perimeter, so that infill beads overlap it by
``overlap * w``.  Solid skins are the parts of a layer that lie within
``top_layers`` of a surface above or ``bottom_layers`` of one below; the rest
of the inside is the sparse region that the foam fills.

Bridges: where a layer's solid skin lies over nothing that the layer below printed solid (air, or
the sparse infill: the foam's cells are open where its region ends), it is printed as a bridge:
round beads of the nozzle's diameter (what a strand drawn through the air becomes), anchored two
beads into what holds them, in the direction in which the largest share of their length lands on
that support at both ends (over air), or the layer's own skin direction (over the sparse infill,
whose walls hold a strand anywhere). A perimeter over air is cut into its overhanging runs, printed
the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

_EMPTY = shapely.MultiPolygon()


def bead_area(width: float, height: float) -> float:
    """Cross-section of a bead, mm^2: a rectangle with semicircular sides (stadium)."""
    h = min(height, width)
    return h * (width - h) + math.pi * h * h / 4.0


def bead_spacing(width: float, height: float) -> float:
    """Centre distance of two touching beads of the same width and height, mm."""
    return width - min(height, width) * (1.0 - math.pi / 4.0)


def round_bead_area(diameter: float) -> float:
    """Cross-section of a bridge's bead, mm^2: a round strand of that diameter."""
    return math.pi * diameter * diameter / 4.0


BRIDGE_GAP = 0.05                 # mm between two bridge strands (PrusaSlicer's bridge spacing)
BRIDGE_ANCHOR = 2.0               # bead widths a bridge reaches into what holds it


def bridge_regions(solid, over_air, over_sparse, width: float):
    """(over air, over sparse infill): the parts of a layer's ``solid`` skin region that lie over air
    (``over_air``: not in the layer below's section) or over its sparse infill (``over_sparse``), each
    without slivers narrower than a bead, grown ``BRIDGE_ANCHOR`` beads into the rest of the skin so
    that it is anchored, within the skin; the air's first."""
    solid = as_multipolygon(solid)
    out = []
    for under in (over_air, over_sparse):
        part = _EMPTY if solid.is_empty else opening(as_multipolygon(shapely.intersection(solid, under)), width / 2)
        if part.is_empty or part.area < width * width:
            out.append(_EMPTY)
            continue
        grown = shapely.buffer(part, BRIDGE_ANCHOR * width, quad_segs=4)
        out.append(as_multipolygon(shapely.intersection(solid, grown)))
    if not out[0].is_empty and not out[1].is_empty:
        out[1] = as_multipolygon(shapely.difference(out[1], out[0]))
    return out[0], out[1]


def bridge_angle(region, support, spacing: float, step_deg: float = 10.0) -> float:
    """The direction, degrees in [0, 180), of a bridge over air across ``region``: of lines every
    ``step_deg`` and along the axes of the region's smallest enclosing rectangle, the direction with
    the largest share of its lines' length landing on ``support`` (what the layer below printed) at
    both ends; on a tie, the one with the shortest lines (the shortest span)."""
    support = as_multipolygon(support)
    shapely.prepare(support)
    axis = _axis(region)
    angles = sorted({round(float(a), 9) for a in (*np.arange(0.0, 180.0, step_deg), axis, axis + 90.0)})
    best, best_key = 0.0, None
    for angle in angles:
        held = _held_share(region, support, spacing, float(angle), spacing)
        if held is None:
            continue
        key = (-round(held[0], 6), round(held[1], 6))
        if best_key is None or key < best_key:
            best, best_key = float(angle), key
    return best


def _axis(region) -> float:
    """The direction, degrees in [0, 90), of one side of region's smallest enclosing rectangle."""
    box = np.asarray(shapely.oriented_envelope(region).exterior.coords)
    return math.degrees(math.atan2(*(box[1] - box[0])[::-1])) % 90.0


def _held_share(region, support, spacing: float, angle: float, near: float, clear: float | None = None):
    """(share of the length of region's lines every ``spacing`` at ``angle`` whose two ends lie within
    ``near`` of the prepared ``support`` (and, with ``clear``, whose middle lies farther than that from
    it: a line that spans air, not one along the support's edge), their mean length), or None where
    no line crosses it."""
    lines = hatch(region, spacing, angle)
    if not lines:
        return None
    seg = np.array(lines)                                  # (N, 2, 2)
    length = np.hypot(*(seg[:, 1] - seg[:, 0]).T)
    held = shapely.dwithin(support, shapely.points(seg.reshape(-1, 2)), near).reshape(-1, 2).all(axis=1)
    if clear is not None:
        held &= ~shapely.dwithin(support, shapely.points(seg.mean(axis=1)), clear)
    return float(length[held].sum() / length.sum()), float(length.mean())


ON_EDGE = 1e-3          # mm: a line's end this close to the grown layer below lands on its edge


@dataclass(frozen=True)
class Overhang:
    """What a layer needs support for (:func:`unsupported`): the area, mm^2, how far it reaches
    beyond the layer below's section at most, mm, and whether an island of it starts in mid-air."""
    area: float
    reach: float
    floating: bool


def unsupported(section, under, step: float, spacing: float) -> Overhang | None:
    """Where a layer's ``section`` needs support that the slicer does not print, or None.

    Seed 002 §4's two fabrication constraints, applied to the part: the angle constraint (no wall
    flatter than theta*) and the no-local-minimum one (nothing starts in mid-air). The layer may
    reach ``step`` beyond the layer below's section ``under`` all round (``h / tan(theta*)``: a wall
    as flat as the profiles' min_wall_slope). What lies farther out, in pieces of ``spacing`` squared
    (a bead's width) or more, needs support unless it is a bridge: lines across it every
    ``spacing``, along either axis of its smallest enclosing rectangle, land on that edge at both
    ends, crossing air between them, for at least half their length (an opening spanned between
    two walls). A ledge held on one side only is not, nor an island that touches nothing below."""
    if under is None or section is under:       # (a prism's layers: the very section of the layer below)
        return None
    section = as_multipolygon(section)
    if section.is_empty or section == under:
        return None
    under = as_multipolygon(under)
    grown = as_multipolygon(shapely.buffer(under, step, quad_segs=4))
    out = as_multipolygon(shapely.difference(section, grown))
    pieces = [p for p in out.geoms if p.area >= spacing * spacing]
    if not pieces:
        return None
    shapely.prepare(grown)
    area, reach, floating = 0.0, 0.0, False
    for piece in pieces:
        alone = not shapely.dwithin(grown, piece, ON_EDGE)
        if not alone:
            axis = _axis(piece)
            shares = [_held_share(piece, grown, spacing, a, ON_EDGE, 2.0 * ON_EDGE) for a in (axis, axis + 90.0)]
            if max((sh[0] for sh in shares if sh is not None), default=0.0) >= 0.5:
                continue
        floating = floating or alone
        area += piece.area
        if not under.is_empty:
            ring = shapely.points(shapely.get_coordinates(piece.exterior))
            reach = max(reach, float(shapely.distance(under, ring).max()))
    return Overhang(area, reach, floating) if area > 0 else None


def overhang_runs(loop: np.ndarray, held, width: float) -> list[tuple[np.ndarray, bool]]:
    """A closed perimeter loop cut into (run, overhangs) pieces in order from its start, their ends
    shared: a piece overhangs where its bead's centre lies outside ``held`` (the layer below's
    section grown by half a bead: less than half the bead rests on it, PrusaSlicer's "overhang
    perimeter"). Each edge is looked at in steps of at most a bead; a piece keeps the loop's own
    vertices and the points where it is cut; runs of overhang shorter than two beads stay walls. A
    loop that rests on ``held`` all along comes back whole."""
    if held.covers(shapely.LineString(loop)):
        return [(loop, False)]
    d = np.diff(loop, axis=0)
    steps = np.maximum(1, np.ceil(np.hypot(d[:, 0], d[:, 1]) / width).astype(int))
    t = np.concatenate([np.arange(n) / n for n in steps.tolist()])
    edge = np.repeat(np.arange(len(d)), steps)
    pts = np.vstack([loop[edge] + d[edge] * t[:, None], loop[-1:]])
    own = np.r_[t == 0, True]                                  # the loop's own vertices
    mid = (pts[1:] + pts[:-1]) / 2.0
    over = ~shapely.contains_xy(held, mid[:, 0], mid[:, 1])
    seg = np.hypot(*np.diff(pts, axis=0).T)

    def pieces():
        cuts = np.flatnonzero(np.diff(over.astype(np.int8))) + 1
        bounds = [0, *cuts.tolist(), len(over)]
        return list(zip(bounds[:-1], bounds[1:]))

    for a, b in pieces():                                     # short overhangs (a clipped corner): walls
        if over[a] and seg[a:b].sum() < 2.0 * width:
            over[a:b] = False
    if not over.any():
        return [(loop, False)]
    out = []
    for a, b in pieces():
        keep = own[a:b + 1].copy()
        keep[0] = keep[-1] = True
        out.append((pts[a:b + 1][keep], bool(over[a])))
    return out


def as_multipolygon(geom) -> shapely.MultiPolygon:
    """The polygonal part of any shapely geometry, as a MultiPolygon (slivers and lines dropped)."""
    if geom is None or geom.is_empty:
        return _EMPTY
    parts = shapely.get_parts(geom)
    if geom.geom_type == "MultiPolygon" and not shapely.is_empty(parts).any():
        return geom                     # one already (a layer's section and regions, mostly): not copied
    polys = [g for g in parts if g.geom_type == "Polygon" and not g.is_empty]
    if not polys:
        sub = [as_multipolygon(g) for g in shapely.get_parts(geom) if g.geom_type == "GeometryCollection"]
        polys = [p for m in sub for p in m.geoms]
    return shapely.MultiPolygon(polys) if polys else _EMPTY


def inset(region, d: float):
    """The region shrunk by d mm (grown for d < 0), as a MultiPolygon."""
    if region.is_empty:
        return _EMPTY
    return as_multipolygon(shapely.buffer(region, -d, quad_segs=4, join_style="round"))


def elephant_foot(section, d: float):
    """The first layer's section shrunk by ``d`` mm against its squish (PrusaSlicer's
    elefant_foot_compensation; holes grow by as much), island by island: an island that the
    shrinking would split, or leave with less than half its area, keeps its outline."""
    section = as_multipolygon(section)
    if d <= 0 or section.is_empty:
        return section
    out = []
    for poly in section.geoms:
        small = inset(poly, d)
        out.extend(small.geoms if len(small.geoms) == 1 and small.area >= 0.5 * poly.area else [poly])
    return as_multipolygon(shapely.MultiPolygon(out))


def opening(region, r: float):
    """The region without its parts narrower than 2 r (shrunk, then grown back, by r), as a
    MultiPolygon; mitred joins keep its corners sharp, and the result never leaves the region."""
    if region.is_empty or r <= 0:
        return as_multipolygon(region)
    grown = shapely.buffer(shapely.buffer(region, -r, join_style="mitre"), r, join_style="mitre")
    out = as_multipolygon(shapely.intersection(region, grown))
    if out.area < 0.5 * grown.area:
        # Where nothing was narrower than 2 r, grown is the region again up to rounding, and GEOS's
        # overlay of two nearly coincident outlines can collapse (to points: a 0.34 mm strip seen
        # in a test): the same intersection on a 1e-9 mm grid is robust.
        out = as_multipolygon(shapely.intersection(region, grown, grid_size=1e-9))
    return out


def rings(region) -> list[np.ndarray]:
    """Every ring of a (Multi)Polygon as a closed (N, 2) array (last point = first), exterior first."""
    out = []
    for poly in as_multipolygon(region).geoms:
        for ring in (poly.exterior, *poly.interiors):
            c = np.asarray(ring.coords)[:, :2]
            if len(c) >= 4:
                out.append(c)
    return out


@dataclass(frozen=True)
class Island:
    """One connected part of a layer: its perimeter loops (inner ones first) and infill lines."""
    outline: shapely.Polygon
    loops: list[tuple[str, np.ndarray]]       # (feature, closed ring), in print order
    inner: shapely.MultiPolygon               # inside the innermost perimeter's inner edge
    gaps: list = ()                           # gap fill: (points (N, 2), bead widths (N,)) each


MIN_LOOP_GAP = 0.85       # of the bead spacing: a loop's two sides closer than this would overlap


def island_perimeters(poly: shapely.Polygon, width: float, height: float, count: int,
                      gap_fill: bool = True) -> Island:
    """``count`` perimeters of one island, printed from the inside out (outer wall last).

    A loop is drawn only where its two sides stay at least ``MIN_LOOP_GAP``
    bead spacings apart (the inset is opened by half that); the inside
    (``inner``, for the infill) is what all ``count`` loops leave, where they
    all fit.  With ``gap_fill``, what the loops and the inside leave
    uncovered, such as a wall too thin for its loops (thinner than two beads,
    or than 2 ``count`` beads: what the outer loops leave between them) or a
    strip of the inside narrower than two beads, gets single beads of its own
    width along its middle (``slicer.gapfill``).
    """
    s = bead_spacing(width, height)
    loops: list[tuple[str, np.ndarray]] = []
    last = 0
    r = MIN_LOOP_GAP * s / 2
    for i in range(count):
        ring_region = opening(inset(poly, width / 2 + i * s), r)
        if ring_region.is_empty:
            break
        feat = "WALL-OUTER" if i == 0 else "WALL-INNER"
        loops = [(feat, ring) for ring in rings(ring_region)] + loops
        last = i + 1
    # The inside is what the ``count`` loops leave, where all of them fit: where one of them does not
    # (a wall thinner than 2 count beads), what the loops that fit leave is the gap fill's (a 1.5 mm
    # wall's 0.6 mm between its outer loops), as PrusaSlicer's classic perimeters leave it.
    inner = inset(poly, width / 2 + (count - 1) * s + width / 2) if last else _EMPTY
    gaps: list = []
    if gap_fill and count:
        # Strips of the inside narrower than two beads would get infill lines a fraction of a bead
        # long once clipped (split_infill), dabs with gaps between them: they go to the gap fill,
        # whose single bead is up to two beads wide.
        inner = opening(inner, width)
        from .gapfill import gap_fill as fill

        # The gaps are measured as beads lie side by side, by their flat sides: a loop covers half a
        # bead spacing either side of its line, the inside reaches half a spacing in from the
        # innermost loop, the outline lies (w - s) / 2 beyond (the outer loop's round side), as
        # PrusaSlicer's classic gap fill measures them; gap_fill widens its beads by as much.
        flat = (width - s) / 2
        beads = [shapely.LineString(ring).buffer(s / 2, quad_segs=4) for _, ring in loops]
        rest = shapely.difference(inset(poly, flat), shapely.union_all(beads + [inset(inner, -flat)]))
        gaps = fill(rest, width, height)
    return Island(outline=poly, loops=loops, inner=inner, gaps=gaps)


def hatch(region, spacing: float, angle_deg: float) -> list[np.ndarray]:
    """Parallel lines ``spacing`` apart at ``angle_deg``, clipped to region, as (2, 2) segments.

    The lines sit on a fixed global grid (multiples of the spacing across the
    direction of the lines), so that neighbouring islands and layers line up.
    A scanline fill: each line crosses the region's rings where their edges
    straddle it (an edge holds its lower end, not its upper one, so a line
    through a vertex counts it once and an edge along the line not at all),
    and the crossings, sorted along the line, pair up into the pieces inside
    (even-odd: outlines and holes alike).  Lines in order across, pieces in
    order along each.
    """
    region = as_multipolygon(region)
    if region.is_empty:
        return []
    a = math.radians(angle_deg)
    u = np.array([math.cos(a), math.sin(a)])          # along the lines
    n = np.array([-math.sin(a), math.cos(a)])          # across them
    p, q = _ring_edges(region)
    ap, aq = p @ n, q @ n
    lo, hi = np.minimum(ap, aq), np.maximum(ap, aq)
    k_lo, k_hi = _first_line_at_or_above(lo, spacing), _first_line_at_or_above(hi, spacing)
    count = k_hi - k_lo                                # lines with lo <= k spacing < hi
    if not count.any():
        return []
    e = np.repeat(np.arange(len(p)), count)
    k = k_lo[e] + (np.arange(len(e)) - np.repeat(np.cumsum(count) - count, count))
    s = k * spacing
    t = (s - ap[e]) / (aq[e] - ap[e])
    lp, lq = p[e] @ u, q[e] @ u
    along = lp + t * (lq - lp)
    order = np.lexsort((along, k))
    k, s, along = k[order], s[order], along[order]
    # Closed rings cross every line an even number of times: pair them in order.
    first = np.r_[True, k[1:] != k[:-1]]
    rank = np.arange(len(k)) - np.maximum.accumulate(np.where(first, np.arange(len(k)), 0))
    keep = rank % 2 == 0                               # a piece starts at each even crossing
    keep[-1] = False
    keep[:-1] &= (k[1:] == k[:-1]) & (along[1:] - along[:-1] > 1e-6)
    i = np.flatnonzero(keep)
    base = s[i, None] * n
    return list(np.stack([base + along[i, None] * u, base + along[i + 1, None] * u], axis=1))


def _ring_edges(region) -> tuple[np.ndarray, np.ndarray]:
    """Every edge of every ring of a MultiPolygon: starts (E, 2) and ends (E, 2)."""
    rings = [r for poly in region.geoms for r in (poly.exterior, *poly.interiors)]
    coords, ring = shapely.get_coordinates(np.array(rings, dtype=object), return_index=True)
    same = ring[1:] == ring[:-1]
    return coords[:-1][same], coords[1:][same]


def _first_line_at_or_above(v: np.ndarray, spacing: float) -> np.ndarray:
    """The smallest integer k with k * spacing >= v, for each v (exact in the products compared)."""
    k = np.ceil(v / spacing).astype(np.int64)
    k[k * spacing < v] += 1
    down = (k - 1) * spacing >= v
    k[down] -= 1
    return k


def skin_masks(below: list, here, above: list):
    """Where layer ``here`` needs solid infill: not covered within the layers above, or below.

    ``below`` and ``above`` hold the cross-sections of the bottom_layers and
    top_layers neighbours (None past the part's ends, which count as empty).
    """
    # Layers of a prismatic stretch have the very same section (the same coordinates, ``==``):
    # their overlays are skipped, which is most of the layers of most parts.
    def covered(sections):
        cov = None
        for s in sections:
            if s is None or s.is_empty:
                return _EMPTY
            cov = s if cov is None or s == cov else shapely.intersection(cov, s)
        return cov

    def uncovered(sections):
        if not sections:
            return _EMPTY
        cov = covered(sections)
        return _EMPTY if cov == here else shapely.difference(here, cov)
    top, bottom = uncovered(above), uncovered(below)
    if top.is_empty and bottom.is_empty:
        return _EMPTY
    return as_multipolygon(shapely.union(top, bottom))


def split_infill(inner, solid_mask, width: float, overlap: float):
    """(solid clip region, sparse clip region, both together) of an island's inside.

    Both together are the inside of the innermost perimeter, shrunk so that
    a bead on their boundary overlaps it by ``overlap`` widths.  Solid areas
    are grown by one bead into the sparse region (so skins are anchored),
    solid slivers narrower than a bead that border the sparse region join it,
    and sparse leftovers narrower than two beads join the solid.
    """
    clip = inset(inner, (0.5 - overlap) * width)
    if clip.is_empty:
        return _EMPTY, _EMPTY, _EMPTY
    if solid_mask.is_empty:
        return _EMPTY, clip, clip
    solid = as_multipolygon(shapely.intersection(clip, shapely.buffer(solid_mask, width, quad_segs=4)))
    # Skin narrower than a bead (what an opening by half a bead removes: a slope's surface, which the
    # perimeters cover, reaches the inside only by the bead it is grown) would be hatched into dabs a
    # fraction of a bead long: where it borders the sparse region it is sparse, as PrusaSlicer opens
    # its solid shells; a narrow skin with no sparse region beside it (a whole narrow top) stays.
    thin = shapely.get_parts(shapely.difference(solid, opening(solid, width / 2)))
    thin = thin[shapely.dwithin(shapely.difference(clip, solid), thin, 1e-6) & (shapely.area(thin) > 0)]
    if len(thin):
        solid = as_multipolygon(shapely.difference(solid, shapely.union_all(thin)))
        if solid.is_empty:
            return _EMPTY, clip, clip
    sparse = as_multipolygon(shapely.difference(clip, solid))
    sparse = inset(inset(sparse, width), -width)          # opening: drop slivers
    sparse = as_multipolygon(shapely.intersection(sparse, clip))
    solid = as_multipolygon(shapely.difference(clip, sparse))
    return solid, sparse, clip
