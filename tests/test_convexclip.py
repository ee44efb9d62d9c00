"""convexclip: polylines clipped to a convex polygon in numpy give GEOS's pieces."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from slicer.conefoam import clip_lines_gathered, clip_lines_geos
from slicer.convexclip import clip_convex, convex_ring


def pieces(gathered) -> list[np.ndarray]:
    flat, lens, first, _ = gathered
    return [flat[a:a + n] for a, n in zip(first.tolist(), lens.tolist())]


def ours(lines, region):
    return clip_convex(shapely.get_coordinates(lines), shapely.get_num_points(lines), convex_ring(region))


def same_cover(a, b, region) -> None:
    """The pieces of a and b cover the same lines (within 1e-9 mm; pieces shorter than that, where a
    line only grazes the region, aside), inside the region."""
    ua, ub = (shapely.union_all([shapely.LineString(x) for x in pieces(g)
                                 if shapely.LineString(x).length > 1e-9] or [shapely.LineString()]) for g in (a, b))
    assert abs(ua.length - ub.length) < 1e-9
    if not (ua.is_empty or ub.is_empty):
        assert shapely.hausdorff_distance(ua, ub) < 1e-9
    grown = region.buffer(1e-9)
    assert all(grown.covers(shapely.LineString(x)) for x in pieces(a))


milli = st.integers(-25000, 25000).map(lambda k: k / 1000)       # mm to the micrometre, as the walls are


@st.composite
def convex_and_walks(draw):
    """A convex polygon (a hull of random points, either way round) and walks that never cross
    themselves (a foam's walls do not; GEOS would cut one where it does), on a micrometre grid:
    far from rounding, where GEOS's and the numpy arithmetic could disagree by 1e-14 mm about a
    walk along an edge."""
    n = draw(st.integers(3, 12))
    pts = np.array(draw(st.lists(st.tuples(milli, milli), min_size=n, max_size=n)))
    hull = shapely.MultiPoint(pts).convex_hull
    if hull.geom_type != "Polygon" or hull.area < 1.0:
        hull = shapely.box(-5, -5, 5, 7)
    if draw(st.booleans()):
        hull = shapely.Polygon(list(hull.exterior.coords)[::-1])       # clockwise
    walks = []
    for _ in range(draw(st.integers(1, 12))):
        k = draw(st.integers(2, 8))
        start = np.array(draw(st.tuples(milli, milli)))
        steps = np.array(draw(st.lists(st.tuples(st.integers(1, 8000), st.integers(-8000, 8000)),
                                       min_size=k - 1, max_size=k - 1))) / 1000
        walks.append(np.vstack([start, start + np.cumsum(steps, axis=0)]))      # x-monotone
    # Walks along an edge of the hull, from one vertex to the next and beyond.
    ring = np.asarray(hull.exterior.coords)
    i = draw(st.integers(0, len(ring) - 2))
    walks.append(np.vstack([ring[i], ring[i + 1], 2 * ring[i + 1] - ring[i]]))
    return hull, walks


@settings(max_examples=200, deadline=None)
@given(convex_and_walks())
def test_random_walks_clipped_as_geos_clips_them(case):
    region, walks = case
    assume(convex_ring(region) is not None)        # not where rounding makes a hull's turn negative
    lines = shapely.linestrings(np.concatenate(walks), indices=np.repeat(np.arange(len(walks)), [len(w) for w in walks]))
    got, geos = ours(lines, region), clip_lines_geos(lines, region)
    same_cover(got, geos, region)
    same_cover(geos, got, region)
    flat, lens, first, last = got
    assert (lens >= 2).all() and (first == np.cumsum(lens) - lens).all() and (last == first + lens - 1).all()
    # The walks inside come first and whole, in order.
    inside = [w for w in walks if shapely.contains_properly(region, shapely.LineString(w))]
    assert all(np.array_equal(p, w) for p, w in zip(pieces(got), inside))


def test_walls_along_the_boundary_through_vertices_and_touching_it():
    region = shapely.box(0, 0, 10, 10)
    walls = [np.array([[0.0, 2.0], [0.0, 8.0]]),                     # along an edge: kept
             np.array([[-2.0, 5.0], [5.0, 5.0], [12.0, 5.0]]),       # across: the middle piece
             np.array([[-1.0, 1.0], [0.0, 0.0], [-1.0, -1.0]]),      # touches a corner: dropped
             np.array([[2.0, 2.0], [0.0, 5.0], [2.0, 8.0]]),         # inside, touching an edge: one piece
             np.array([[-3.0, 13.0], [13.0, -3.0]]),                 # through the corners (0, 10), (10, 0)
             np.array([[5.0, 5.0], [6.0, 6.0]]),                     # inside
             np.array([[20.0, 20.0], [30.0, 30.0]])]                 # outside
    lines = shapely.linestrings(np.concatenate(walls), indices=np.repeat(np.arange(len(walls)), [len(w) for w in walls]))
    got = pieces(ours(lines, region))
    assert np.array_equal(got[0], walls[5])
    expect = [walls[0], [[0, 5], [5, 5], [10, 5]], walls[3], [[0, 10], [10, 0]]]
    assert len(got) == 5
    for p, e in zip(got[1:], expect):
        assert np.allclose(p, e, atol=1e-12)
    same_cover(ours(lines, region), clip_lines_geos(lines, region), region)


def test_convex_regions_only():
    assert convex_ring(shapely.box(0, 0, 2, 1)).shape == (4, 2)
    ccw = convex_ring(shapely.Polygon([(0, 0), (0, 1), (2, 1), (2, 0)]))           # clockwise given
    assert shapely.Polygon(ccw).exterior.is_ccw
    assert convex_ring(shapely.Polygon([(0, 0), (1, 0), (2, 0), (2, 1), (2, 1), (0, 1)])) is not None
    assert convex_ring(shapely.Polygon([(0, 0), (4, 0), (4, 4), (2, 1), (0, 4)])) is None      # an L-ish notch
    assert convex_ring(shapely.box(0, 0, 4, 4).difference(shapely.box(1, 1, 2, 2))) is None   # a hole
    assert convex_ring(shapely.MultiPolygon([shapely.box(0, 0, 1, 1), shapely.box(2, 0, 3, 1)])) is None
    assert convex_ring(shapely.MultiPolygon([shapely.box(0, 0, 1, 1)])) is not None
    assert convex_ring(shapely.Polygon()) is None
    # Nearly straight vertices turning the other way by rounding (1e-14 of a radian, as GEOS's offset
    # of a circle leaves some) count as straight; a real dent, if a small one, does not.
    assert convex_ring(shapely.Polygon([(0, 0), (2, 1e-14), (4, 0), (4, 4), (0, 4)])) is not None
    assert convex_ring(shapely.Polygon([(0, 0), (2, 1e-6), (4, 0), (4, 4), (0, 4)])) is None


@pytest.mark.parametrize("region", [shapely.box(0, 0, 10, 10), shapely.Point(5, 5).buffer(5)])
def test_the_foam_clips_convex_regions_in_numpy(region, monkeypatch):
    """clip_lines_gathered takes the numpy path for a convex region (GEOS is not called) and gives
    GEOS's pieces, points in order."""
    rng = np.random.default_rng(3)
    walls = [np.cumsum(rng.uniform((0.1, -2), (2, 2), (6, 2)), axis=0) + rng.uniform(-3, 9, 2) for _ in range(60)]
    lines = shapely.linestrings(np.concatenate(walls), indices=np.repeat(np.arange(60), 6))
    geos = clip_lines_geos(lines, region)
    monkeypatch.setattr(shapely, "intersection", None)
    got = clip_lines_gathered(lines, region)
    assert [len(p) for p in pieces(got)] == [len(p) for p in pieces(geos)]
    assert np.allclose(got[0], geos[0], atol=1e-9)
