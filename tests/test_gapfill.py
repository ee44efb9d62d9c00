"""Gap fill along the medial axis: widths follow the gap, beads stay inside it, slivers are left out."""

import numpy as np
import pytest
import shapely
from hypothesis import example, given, settings
from hypothesis import strategies as st

from slicer.gapfill import gap_fill
from slicer.shells import bead_spacing

W, H = 0.45, 0.2
ROUND = W - bead_spacing(W, H)      # a bead's round sides: what it reaches beyond the gap it fills


@pytest.mark.parametrize("t", [0.12, 0.25, 0.45, 0.6, 0.85])
def test_a_strip_is_one_bead_along_its_middle_that_fills_it(t):
    """A gap t wide between beads' flat sides gets a bead t + ROUND wide (its flat part t)."""
    (pts, widths), = gap_fill(shapely.box(0, 0, 10, t), W, H)
    assert np.allclose(pts[:, 1], t / 2, atol=1e-6)
    assert sorted(pts[[0, -1], 0]) == pytest.approx([t / 2, 10 - t / 2], abs=0.02)
    assert np.allclose(widths, t + ROUND, atol=0.015)          # the ends: as far as the tip allows


def test_slivers_narrower_than_a_quarter_bead_are_left_empty():
    assert gap_fill(shapely.box(0, 0, 10, 0.1), W, H) == []
    assert gap_fill(shapely.box(0, 0, 0.3, 0.3), W, H) == []          # shorter than a bead width


def test_a_ring_is_one_closed_bead():
    ring = shapely.Point(0, 0).buffer(5, 64).difference(shapely.Point(0, 0).buffer(4.4, 64))
    (pts, widths), = gap_fill(ring, W, H)
    assert np.allclose(pts[0], pts[-1])
    assert np.allclose(np.hypot(*pts.T), 4.7, atol=0.02) and np.allclose(widths, 0.6 + ROUND, atol=0.02)


def test_widths_are_capped_at_two_beads():
    for _, widths in gap_fill(shapely.box(0, 0, 10, 1.5), W, H):
        assert widths.max() <= 2 * W + 1e-12


@settings(max_examples=25, deadline=None)
@given(st.floats(0.25, 0.85), st.floats(0.25, 0.85), st.floats(3.0, 12.0), st.floats(0, 180))
@example(0.3385679654599458, 0.40367256016755126, 8.044114533284887, 68.66551789852788)   # GEOS collapsed it
def test_beads_stay_inside_a_tapered_gap(t0, t1, length, angle):
    """A trapezoid t0 -> t1 wide, any direction: each point's bead disc, less its round sides, lies
    inside it (and the gap is found at all when it is wide enough somewhere)."""
    gap = shapely.Polygon([(0, -t0 / 2), (length, -t1 / 2), (length, t1 / 2), (0, t0 / 2)])
    gap = shapely.affinity.rotate(gap, angle, origin=(0, 0))
    out = gap_fill(gap, W, H)
    assert out
    grown = gap.buffer(1e-6)
    for pts, widths in out:
        assert np.all(widths >= 0.25 * W + ROUND - 1e-9) and np.all(widths <= 2 * W + 1e-9)
        discs = shapely.buffer(shapely.points(pts), (widths - ROUND) / 2 * 0.999)
        assert grown.covers(shapely.union_all(discs))


def test_perimeter_loops_keep_sharp_corners_and_stay_inside():
    """The loops' inset is opened (parts too thin for a loop removed) with mitred joins, cut back to
    the inset: a square's loops keep their corners; an acute triangle's loops stay inside it."""
    from slicer.shells import island_perimeters

    sq = island_perimeters(shapely.box(0, 0, 20, 20), W, 0.2, 2)
    outer = [r for f, r in sq.loops if f == "WALL-OUTER"][0]
    assert np.min(np.hypot(*(outer - [W / 2, W / 2]).T)) < 1e-9
    tri = shapely.Polygon([(0, 0), (30, 0), (30, 4)])
    for _, ring in island_perimeters(tri, W, 0.2, 3).loops:
        assert tri.buffer(-W / 2 + 1e-6).covers(shapely.LineString(ring))


def test_a_gap_round_a_square_tube_is_found_all_along():
    """The first layer of a 1.5 mm tube wall, shrunk to 1.1 mm against its squish: its loops leave a
    0.24 mm gap, a square ring whose boundary points lie four by four on circles about its middle
    (once the Voronoi diagram lost its sides' axis: 3 mm of gap fill at the corners instead of 73)."""
    from slicer.shells import elephant_foot, island_perimeters

    tube = shapely.box(0, 0, 20, 20).difference(shapely.box(1.5, 1.5, 18.5, 18.5))
    isl = island_perimeters(elephant_foot(tube, 0.2).geoms[0], W, H, 2)
    middle = shapely.box(0.75, 0.75, 19.25, 19.25).exterior               # the 1.1 mm wall's middle
    assert sum(shapely.LineString(p).length for p, _ in isl.gaps) > 0.95 * middle.length
    along = shapely.get_coordinates(shapely.segmentize(shapely.MultiLineString([p for p, _ in isl.gaps]), 0.5))
    sides = [q for q in along if 2 < q[0] < 18 or 2 < q[1] < 18]          # not at the corners
    assert sides and all(middle.distance(shapely.Point(q)) < 0.02 for q in sides)
