"""Shells: hatching by scanlines, and the equal sections of a prismatic stretch that let skins and
perimeters be worked out once."""

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from slicer import layers, mesh, shells


def _geos_hatch_length(region, spacing, angle, skip=()):
    """Total length of the same grid lines clipped by GEOS's overlay (an independent reference), but
    for the lines numbered in ``skip`` (line k lies k spacings from the origin)."""
    a = math.radians(angle)
    u, n = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    corners = shapely.get_coordinates(region.envelope)
    k = np.arange(math.floor((corners @ n).min() / spacing) - 1, math.ceil((corners @ n).max() / spacing) + 2)
    k = k[~np.isin(k, list(skip))]
    a0, a1 = (corners @ u).min() - 1, (corners @ u).max() + 1
    c = (k * spacing)[:, None] * n
    lines = shapely.linestrings(np.stack([c + a0 * u, c + a1 * u], axis=1))
    return float(shapely.length(shapely.intersection(lines, region)).sum())


def _lines_through_vertices(region, spacing, n):
    """The grid lines (numbers k) that pass through a vertex of region: where GEOS's overlay is not
    robust (a line through the tip of a spike, one end's coordinate a denormal off it, came back as
    two points where the spike's inside lies on it)."""
    at = shapely.get_coordinates(region) @ n / spacing
    return set(np.round(at[np.abs(at - np.round(at)) < 1e-9]).astype(int).tolist())


@st.composite
def regions(draw):
    """A blob of buffered points with a round hole bitten out: outlines, holes, several parts."""
    pts = draw(st.lists(st.tuples(st.floats(0, 20), st.floats(0, 20)), min_size=1, max_size=8))
    blob = shapely.MultiPoint(pts).buffer(draw(st.floats(0.4, 3.0)), quad_segs=draw(st.integers(1, 8)))
    hole = shapely.Point(draw(st.floats(0, 20)), draw(st.floats(0, 20))).buffer(draw(st.floats(0.3, 4.0)))
    return shells.as_multipolygon(blob.difference(hole))


@settings(max_examples=80, deadline=None)
@given(regions(), st.floats(0.3, 2.5), st.one_of(st.sampled_from([0.0, 45.0, 90.0, 135.0]), st.floats(0, 180)))
def test_hatch_lines_lie_inside_on_the_grid_and_cover_what_the_overlay_does(region, spacing, angle):
    segs = shells.hatch(region, spacing, angle)
    if region.is_empty:
        assert segs == []
        return
    a = math.radians(angle)
    n = np.array([-math.sin(a), math.cos(a)])
    near = shapely.buffer(region, 1e-6)
    for s in segs:
        assert s.shape == (2, 2)
        assert near.covers(shapely.LineString(s))
        across = s @ n
        assert abs(across[0] - across[1]) < 1e-9
        assert abs(across[0] / spacing - round(across[0] / spacing)) < 1e-9       # on the global grid
    skip = _lines_through_vertices(region, spacing, n)
    got = sum(float(np.hypot(*(s[1] - s[0]))) for s in segs if round(float(s[0] @ n) / spacing) not in skip)
    want = _geos_hatch_length(region, spacing, angle, skip)
    # Past the lines through vertices, a grid line that runs exactly along an edge is the only
    # difference allowed (GEOS keeps it).
    assert got <= want + 1e-6 * (1 + want)
    assert got >= want - 1e-6 * (1 + want) - sum(
        float(np.hypot(*(q - p))) for p, q in zip(*_edges_on_grid(region, spacing, n)))


def _edges_on_grid(region, spacing, n):
    p, q = shells._ring_edges(region)
    ap, aq = p @ n, q @ n
    on = (np.abs(ap - aq) < 1e-9) & (np.abs(ap / spacing - np.round(ap / spacing)) < 1e-9)
    return p[on], q[on]


def test_hatch_of_a_ring_with_a_hole_leaves_the_hole_empty():
    ring = shells.as_multipolygon(shapely.Point(0, 0).buffer(15, 64).difference(shapely.Point(0, 0).buffer(10, 64)))
    segs = shells.hatch(ring, 0.5, 30.0)
    hole = shapely.Point(0, 0).buffer(9.99, 64)
    assert segs and not any(hole.intersects(shapely.LineString(s)) for s in segs)
    assert sum(float(np.hypot(*(s[1] - s[0]))) for s in segs) * 0.5 == pytest.approx(ring.area, rel=0.02)


def test_sections_of_a_prismatic_stretch_are_equal():
    """The demo part's side walls are triangles whose diagonals cross every layer's plane at another
    point; without those points and in normal form, the sections at any two heights are equal."""
    m = mesh.demo_mesh()
    secs = [shells.as_multipolygon(s) for s in layers.cross_sections(m, [1.1, 5.3, 9.7, 14.9])]
    assert all(s == secs[0] for s in secs[1:])
    assert secs[0].is_valid and all(p.exterior.is_ccw and not any(r.is_ccw for r in p.interiors)
                                    for p in secs[0].geoms)
    # No point lies on the straight segment between its neighbours.
    for p in secs[0].geoms:
        for r in (p.exterior, *p.interiors):
            c = np.asarray(r.coords)[:-1]
            a, b = np.roll(c, 1, axis=0), np.roll(c, -1, axis=0)
            cross = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
            assert np.all(np.abs(cross) > 1e-9 * np.hypot(*(b - a).T))


def test_skin_masks_of_equal_sections():
    sq = shells.as_multipolygon(shapely.box(0, 0, 10, 10))
    small = shells.as_multipolygon(shapely.box(2, 2, 8, 8))
    assert shells.skin_masks([sq, sq], sq, [sq, sq]).is_empty                   # inside a prism
    assert shells.skin_masks([None, sq], sq, [sq]).equals(sq)                    # the bottom layer
    top = shells.skin_masks([sq], sq, [sq, small])                               # a step above
    assert math.isclose(top.area, 100 - 36)


@pytest.mark.parametrize("turn", [0.0, 30.0, 90.0, 135.0])
def test_a_bridge_spans_its_gap(turn):
    """Two supports with a gap between them, turned by ``turn``: the strands run from one to the
    other (the direction whose lines land on support at both ends), not along the gap."""
    from shapely import affinity

    from slicer.shells import bridge_angle

    support = shapely.union(shapely.box(-6, -5, 0, 5), shapely.box(8, -5, 14, 5))
    region = shapely.box(-1, -5, 9, 5)                        # the 8 mm gap and 1 mm anchors
    support, region = (affinity.rotate(g, turn, origin=(4, 0)) for g in (support, region))
    assert bridge_angle(region, support, 0.45) == pytest.approx(turn % 180, abs=1e-9)


def test_bridge_regions_are_anchored_within_the_skin():
    from slicer.shells import BRIDGE_ANCHOR, bridge_regions

    solid = shapely.box(0, 0, 30, 10)
    air = shapely.box(5, 0, 25, 10)
    sparse = shapely.box(0, 0, 3, 10)
    a, s = bridge_regions(solid, air, sparse, 0.45)
    assert a.bounds == pytest.approx((5 - BRIDGE_ANCHOR * 0.45, 0, 25 + BRIDGE_ANCHOR * 0.45, 10), abs=1e-6)
    assert s.intersection(a).area < 1e-9 and s.bounds[0] == 0 and s.bounds[2] < a.bounds[0] + 1e-6
    # Slivers narrower than a bead are not bridges.
    a, s = bridge_regions(solid, shapely.box(5, 0, 5.3, 10), shapely.box(0, 0, 0.1, 10), 0.45)
    assert a.is_empty and s.is_empty


@settings(max_examples=60, deadline=None)
@given(ledge=st.floats(0.0, 12.0), turn=st.floats(0.0, 180.0), step=st.floats(0.1, 0.6))
def test_a_ledge_held_on_one_side_needs_support_by_how_far_it_reaches(ledge, turn, step):
    """A 10 x 10 layer below, and above it the same with a ledge of ``ledge`` mm on one side, turned
    about the middle: it needs support exactly where the ledge reaches past ``step`` with a bead's
    area or more beyond it; then the area and reach are the ledge's beyond that."""
    from shapely import affinity

    under = shapely.box(0, 0, 10, 10)
    here = shapely.box(0, 0, 10 + ledge, 10)
    under, here = (affinity.rotate(g, turn, origin=(5, 5)) for g in (under, here))
    got = shells.unsupported(here, under, step, 0.45)
    beyond = (ledge - step) * 10                  # the part of the ledge beyond the step, mm^2
    if beyond < 0.45 ** 2 - 1e-6:
        assert got is None
    elif beyond > 0.45 ** 2 + 1e-6:
        assert got is not None and not got.floating
        assert got.area == pytest.approx(beyond, rel=1e-3, abs=1e-3)
        assert got.reach == pytest.approx(ledge, rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("turn", [0.0, 30.0, 90.0, 135.0])
def test_a_span_between_two_walls_is_a_bridge_and_an_island_in_the_air_is_not(turn):
    """A slab across a 20 mm gap between two legs needs no support (a bridge, whichever way it lies);
    the same slab on one leg only does, as does a second island that touches nothing below."""
    from shapely import affinity

    def turned(*gs):
        return [affinity.rotate(g, turn, origin=(15, 5)) for g in gs]

    legs, slab = turned(shapely.union(shapely.box(0, 0, 5, 10), shapely.box(25, 0, 30, 10)),
                        shapely.box(0, 0, 30, 10))
    assert shells.unsupported(slab, legs, 0.2, 0.45) is None
    leg, = turned(shapely.box(0, 0, 5, 10))
    ledge = shells.unsupported(slab, leg, 0.2, 0.45)
    assert ledge is not None and ledge.area == pytest.approx(24.8 * 10, rel=1e-3) and not ledge.floating
    assert ledge.reach == pytest.approx(25.0, rel=1e-3)
    island, = turned(shapely.box(40, 0, 45, 5))
    both = shells.unsupported(shapely.union(slab, island), legs, 0.2, 0.45)
    assert both is not None and both.floating and both.area == pytest.approx(25.0, rel=1e-6)
    assert shells.unsupported(legs, legs, 0.2, 0.45) is None          # the layer below's own section
    inside, = turned(shapely.box(1, 1, 4, 9))
    assert shells.unsupported(inside, legs, 0.2, 0.45) is None         # within it


def test_a_thin_ledge_needs_support_wherever_the_lines_across_it_fall():
    """A ledge 0.375 mm beyond the step along a 10 mm edge, the edge swept across a line spacing: a
    line along the ledge that runs on the edge of the layer below has both ends on it, but spans no
    air, and the ledge is not taken for a bridge."""
    for d in np.linspace(0.0, 0.45, 91):
        under, here = shapely.box(0, 0, 10 + d, 10), shapely.box(0, 0, 10.6 + d, 10)
        got = shells.unsupported(here, under, 0.225, 0.45)
        assert got is not None and got.area == pytest.approx(3.75, rel=1e-6), d


def test_the_first_layer_shrinks_against_its_squish_but_keeps_thin_islands():
    """elephant_foot: a 20 mm square with a 6 mm hole shrinks by 0.2 mm outside and its hole grows
    by as much; a 0.3 mm strip (which the shrinking would all but erase) and a dumbbell whose 0.3 mm
    neck it would cut keep their outlines; 0 changes nothing."""
    plate = shapely.box(0, 0, 20, 20).difference(shapely.box(7, 7, 13, 13))
    strip = shapely.box(30, 0, 30.3, 20)
    bell = shapely.union_all([shapely.box(40, 0, 45, 5), shapely.box(44, 2.35, 51, 2.65), shapely.box(50, 0, 55, 5)])
    got = shells.elephant_foot(shapely.MultiPolygon([plate, strip, bell]), 0.2)
    assert len(got.geoms) == 3
    small = next(g for g in got.geoms if g.bounds[0] < 10)
    assert small.bounds == pytest.approx((0.2, 0.2, 19.8, 19.8), abs=1e-9)
    assert small.interiors[0].bounds == pytest.approx((6.8, 6.8, 13.2, 13.2), abs=1e-9)
    assert small.area == pytest.approx(19.6 ** 2 - 6.4 ** 2, rel=1e-2)        # the hole's corners round
    assert any(g.equals(strip) for g in got.geoms) and any(g.equals(bell) for g in got.geoms)
    assert shells.elephant_foot(plate, 0.0).equals(plate)


# The gap bead: the wall less 2 n bead spacings (n loops a side): the loops' beads as they lie side by
# side, by their flat sides, and the gap bead's round sides (w - s) beyond its own.
@pytest.mark.parametrize("hole, loops, gap", [(6.5, 2, 1.5 - 2 * 0.4071), (5.8, 4, 2.2 - 4 * 0.4071), (5.0, 4, None)])
def test_an_inside_narrower_than_two_beads_is_gap_fill_not_infill(hole, loops, gap):
    """Two perimeters of a tube 16 mm across. A 1.5 mm wall has room for the outer loops only: the
    strip between them was the inside (infill clipped to 0.29 mm, dabs), and is now one gap fill bead
    along the middle, 0.686 mm wide (the 1.05 mm between the loops' lines less a bead spacing, plus
    its round sides); a 2.2 mm wall's four loops leave one 0.572 mm wide, the same; a 3 mm wall's
    leave 1.29 mm, wider than two beads: the inside, for infill, with no gap fill."""
    ring = shapely.Point(0, 0).buffer(8, 64).difference(shapely.Point(0, 0).buffer(hole, 64))
    isl = shells.island_perimeters(ring, 0.45, 0.2, 2)
    assert len(isl.loops) == loops
    if gap is None:
        assert not isl.gaps and isl.inner.area == pytest.approx(math.pi * ((8 - 0.857) ** 2 - (hole + 0.857) ** 2),
                                                                 rel=0.01)
        return
    assert isl.inner.is_empty
    (pts, widths), = isl.gaps
    assert np.allclose(pts[0], pts[-1]) and np.allclose(np.hypot(*pts.T), (8 + hole) / 2, atol=0.01)
    assert np.allclose(widths, gap, atol=0.01)


def test_a_skin_sliver_narrower_than_a_bead_joins_the_sparse_region():
    """A 20 mm inside whose skin mask lies outside it (a slope's surface, within the perimeters): grown
    a bead into the inside, it leaves a 0.29 mm ring of skin round the sparse region, which hatching
    would cut into dabs: it joins the sparse region. A mask reaching 0.5 mm in makes a 0.79 mm ring,
    which stays skin, and a mask over the whole inside (a top) is all skin."""
    w = 0.45
    inner = shells.as_multipolygon(shapely.box(0, 0, 20, 20))
    for reach, ring in ((0.0, None), (0.5, 0.5 + w - 0.35 * w)):
        mask = shells.as_multipolygon(shapely.box(-1, -1, 21, 21).difference(shapely.box(*[reach] * 2, *[20 - reach] * 2)))
        solid, sparse, clip = shells.split_infill(inner, mask, w, 0.15)
        assert (solid.area + sparse.area) == pytest.approx(clip.area, rel=1e-9)
        if ring is None:
            assert solid.is_empty and sparse.equals(clip)
        else:
            assert solid.area == pytest.approx(4 * ring * (clip.bounds[2] - clip.bounds[0] - ring), rel=0.01)
    solid, sparse, clip = shells.split_infill(inner, inner, w, 0.15)
    assert sparse.is_empty and solid.equals(clip)
