"""Tests of slicer.layers: layer heights and cross-sections of real meshes."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from slicer.errors import UserError
from slicer.layers import cross_section, cross_sections, layer_heights
from slicer.mesh import (
    Mesh,
    box_mesh,
    demo_mesh,
    extrude_polygon,
    load_mesh,
    place_on_bed,
    repair,
    transform,
    write_stl,
)


def assert_section(section, area, parts=None, holes=None, rel=1e-9):
    assert isinstance(section, shapely.MultiPolygon)
    assert section.is_valid
    assert section.area == pytest.approx(area, rel=rel, abs=1e-9)
    if parts is not None:
        assert len(section.geoms) == parts
    if holes is not None:
        assert sum(len(p.interiors) for p in section.geoms) == holes
    for p in section.geoms:                         # outlines counter-clockwise, holes clockwise
        assert p.exterior.is_ccw and not any(r.is_ccw for r in p.interiors)


def combine(*meshes: Mesh) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(np.vstack([m.vertices for m in meshes]), np.vstack([m.faces + o for m, o in zip(meshes, offsets)]))


# --------------------------------------------------------------------------
# cross-sections


@pytest.mark.parametrize("z", [1e-12, 0.5, 1.0, 2.5, 3.999999, 4.0])
def test_box_section_inside(z):
    box = box_mesh((10, 20, 4), (-3, 5, 0))
    assert_section(cross_section(box, z), 200, parts=1, holes=0)


@pytest.mark.parametrize("z", [-1.0, 0.0, 4.0 + 1e-9, 10.0])
def test_box_section_outside(z):
    assert cross_section(box_mesh((10, 20, 4)), z).is_empty


def test_section_exactly_at_vertices_of_a_tessellated_wall():
    # walls of many vertices, sliced through the vertices of a middle row
    block = extrude_polygon(shapely.box(0, 0, 10, 10).segmentize(1.0), 2.0)
    stacked = stl_soup_repaired(combine(block, Mesh(block.vertices + [0, 0, 2], block.faces)))
    assert stacked.volume() == pytest.approx(400)
    for z in (2.0, 1.0, 3.0, 4.0):
        assert_section(cross_section(stacked, z), 100, parts=1, holes=0)


def test_stacked_boxes_sharing_a_face():
    lower, upper = box_mesh((10, 10, 5)), box_mesh((6, 6, 5), (2, 2, 5))
    apart = combine(lower, upper)                       # two closed shells touching on z = 5
    merged = stl_soup_repaired(apart)                   # one shell with a step
    for mesh in (apart, merged):
        assert_section(cross_section(mesh, 5.0), 100, parts=1, holes=0)     # the plane sits just under z
        assert_section(cross_section(mesh, 2.0), 100)
        assert_section(cross_section(mesh, 7.0), 36, parts=1)
        assert_section(cross_section(mesh, 10.0), 36)
        assert cross_section(mesh, 0.0).is_empty


def stl_soup_repaired(mesh: Mesh) -> Mesh:
    """The mesh as an STL holds it (no shared vertices), repaired: touching shells merge."""
    soup = Mesh(mesh.vertices[mesh.faces].reshape(-1, 3), np.arange(3 * len(mesh.faces)).reshape(-1, 3))
    return repair(soup)


def test_demo_part_section_has_one_hole():
    mesh = demo_mesh()
    outline = shapely.box(5, 5, 35, 25).buffer(5, quad_segs=16)
    hole = shapely.Point(27, 15).buffer(6, quad_segs=32)
    for z in (0.1, 7.5, 14.9):
        section = cross_section(mesh, z)
        assert_section(section, outline.area - hole.area, parts=1, holes=1, rel=1e-6)     # float32 STL
        assert section.area == pytest.approx(40 * 30 - (4 - math.pi) * 25 - math.pi * 36, rel=2e-3)
        assert section.geoms[0].interiors[0].centroid.distance(shapely.Point(27, 15)) < 1e-5


def test_nested_cavity_and_island():
    outer, island = box_mesh((30, 30, 20)), box_mesh((10, 10, 4), (10, 10, 8))
    cavity = Mesh(box_mesh((20, 20, 10), (5, 5, 5)).vertices, box_mesh().faces[:, ::-1])
    part = repair(combine(outer, cavity, island))
    assert part.volume() == pytest.approx(30 * 30 * 20 - 20 * 20 * 10 + 400)
    assert_section(cross_section(part, 2.0), 900, parts=1, holes=0)
    assert_section(cross_section(part, 6.0), 900 - 400, parts=1, holes=1)
    assert_section(cross_section(part, 10.0), 900 - 400 + 100, parts=2, holes=1)


def test_touching_and_overlapping_shells_are_united():
    side_by_side = combine(box_mesh((2, 2, 2)), box_mesh((2, 2, 2), (2, 0, 0)))
    assert_section(cross_section(side_by_side, 1.0), 8, parts=1, holes=0)
    overlapping = combine(box_mesh((2, 2, 2)), box_mesh((2, 2, 2), (1, 1, 0)))
    assert_section(cross_section(overlapping, 1.0), 7, parts=1, holes=0)
    frame = extrude_polygon(shapely.box(0, 0, 4, 4).difference(shapely.box(1, 1, 3, 3)), 2.0)
    in_hole = combine(frame, box_mesh((1, 1, 2), (2, 2, 0)))            # a block in the hole's corner
    assert_section(cross_section(in_hole, 1.0), 13, parts=1, holes=1)
    across = combine(frame, box_mesh((1, 1, 2), (2.5, 2.5, 0)))         # a block across the hole's edge
    section = cross_section(across, 1.0)
    assert_section(section, 12.25, parts=1, holes=1)
    assert shapely.Polygon(section.geoms[0].interiors[0]).area == pytest.approx(4 - 0.25)
    hollow = combine(box_mesh((10, 10, 2)), Mesh(box_mesh((6, 6, 2), (2, 2, 0)).vertices, box_mesh().faces[:, ::-1]),
                     box_mesh((2, 2, 2), (7, 4, 0)))          # a cavity cut through by a block
    assert_section(cross_section(hollow, 1.0), 100 - 36 + 2, parts=1, holes=1)


def test_rotated_cube_matches_analytic_area():
    a = 10.0
    for rotate in [(45, 0, 30), (0, 45, 0)]:
        cube = place_on_bed(transform(box_mesh((a, a, a), (-a / 2, -a / 2, -a / 2)), rotate=rotate), (100, 100, 100))
        half = a / math.sqrt(2)
        assert cube.size[2] == pytest.approx(2 * half)
        for d in (-6.5, -2.5, 0.0, 1.25, 7.0):
            expected = a * 2 * (half - abs(d))
            assert cross_section(cube, half + d).area == pytest.approx(expected, rel=1e-9)


def test_corner_up_cube_areas():
    # a unit cube standing on a corner: the section at depth t along the diagonal is a triangle,
    # then a hexagon; the cube's volume is their integral
    cube = place_on_bed(transform(box_mesh((1, 1, 1)), rotate=(45, -math.degrees(math.atan(1 / math.sqrt(2))), 0)),
                        (10, 10, 10))
    height = cube.size[2]
    assert height == pytest.approx(math.sqrt(3))
    zs = (np.arange(400) + 0.5) * height / 400
    areas = [s.area for s in cross_sections(cube, zs)]
    assert sum(areas) * height / 400 == pytest.approx(1.0, rel=1e-4)
    t = height / 3                                    # the top of the first triangle: sqrt(3)/2 * (sqrt 2)^2 / 4
    assert cross_section(cube, t).area == pytest.approx(math.sqrt(3) / 2, rel=1e-9)


def test_cross_sections_stream_in_order():
    mesh = demo_mesh()
    zs = [0.1, 5.0, 20.0, 2.0]
    for z, section in zip(zs, cross_sections(mesh, zs)):
        assert section.equals(cross_section(mesh, z)) or (section.is_empty and cross_section(mesh, z).is_empty)
    asked = []
    endless = (asked.append(k) or 0.1 * k for k in itertools.count(1))
    stream = cross_sections(mesh, endless)
    assert isinstance(stream, Iterator) and asked == []
    assert [round(next(stream).area) for _ in range(3)] == [round(mesh.volume() / 15)] * 3
    assert asked == [1, 2, 3]                           # one height taken per section asked for


def test_a_prisms_repeated_section_is_reused_and_a_slanted_wall_is_cut_again():
    """cross_sections gives back the last section where the cut's loops, repeated and collinear points
    dropped, are the last cut's (a prism's walls, whose diagonals move the raw cut points up and down
    the wall), and nests the loops again where they move (a slanted face)."""
    prism = extrude_polygon(shapely.Polygon([(0, 0), (30, 0), (30, 20), (12, 28), (0, 20)]), 10.0)
    zs = [0.1, 2.3, 7.7]
    sections = list(cross_sections(prism, zs))
    assert sections[0] is sections[1] is sections[2]
    assert all(s.equals(cross_section(prism, z)) for s, z in zip(sections, zs))
    pyramid = place_on_bed(transform(box_mesh((10, 10, 10)), rotate=(45, 0, 0)), (100, 100, 100))
    zs = [3.0, 3.5, 4.0]                                  # a cube on its edge: the section widens with z
    sections = list(cross_sections(pyramid, zs))
    assert len({round(s.area, 9) for s in sections}) == 3
    assert all(s.equals(cross_section(pyramid, z)) for s, z in zip(sections, zs))


def test_loaded_stl_slices_like_its_source(tmp_path):
    polygon = shapely.Point(0, 0).buffer(8).difference(shapely.box(-2, -2, 2, 2))
    path = tmp_path / "ring.stl"
    write_stl(path, extrude_polygon(polygon, 3.0), binary=False)
    assert_section(cross_section(load_mesh(path), 1.5), polygon.area, parts=1, holes=1)


def test_open_mesh_is_refused():
    box = box_mesh()
    with pytest.raises(ValueError, match="not closed"):
        cross_section(Mesh(box.vertices, np.delete(box.faces, 4, axis=0)), 0.5)      # a side wall's triangle


@st.composite
def prisms(draw):
    """A star-shaped or convex outline with a convex hole around its centre, extruded."""
    n = draw(st.integers(6, 16))
    jitter = np.array(draw(st.lists(st.floats(0, 0.8), min_size=n, max_size=n)))
    radii = np.array(draw(st.lists(st.floats(0.5, 1.0), min_size=n, max_size=n)))
    size = draw(st.floats(1.0, 40.0))
    cx, cy = draw(st.floats(-50, 50)), draw(st.floats(-50, 50))
    angles = 2 * np.pi * (np.arange(n) + jitter) / n
    outline = shapely.Polygon(np.column_stack([cx + size * radii * np.cos(angles), cy + size * radii * np.sin(angles)]))
    if draw(st.booleans()):
        outline = outline.convex_hull
    k = draw(st.integers(3, 9))
    turn = draw(st.floats(0, 2 * math.pi))
    hx, hy = (draw(st.floats(-0.05, 0.05)) * size for _ in range(2))
    b = turn + 2 * np.pi * np.arange(k) / k
    hole = np.column_stack([cx + hx + 0.15 * size * np.cos(b), cy + hy + 0.15 * size * np.sin(b)])
    polygon = shapely.Polygon(outline.exterior.coords, [hole])
    height = draw(st.floats(0.2, 20.0))
    z0 = draw(st.floats(-20.0, 20.0))
    return polygon, height, z0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(prisms(), st.lists(st.floats(1e-6, 1.0), min_size=1, max_size=4), st.floats(1e-9, 5.0))
def test_prism_section_area_property(prism, fractions, outside):
    polygon, height, z0 = prism
    assume(polygon.is_valid)
    mesh = extrude_polygon(polygon, height, z0)
    zs = [z0 + f * height for f in fractions] + [z0, z0 - outside, z0 + height + outside]
    sections = list(cross_sections(mesh, zs))
    for section in sections[: len(fractions)]:
        assert_section(section, polygon.area, parts=1, holes=1)
        assert section.symmetric_difference(polygon).area <= 1e-9 * polygon.area
    assert all(s.is_empty for s in sections[len(fractions):])



@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(prisms(), st.floats(0.0, 1.0), st.floats(0, 360))
def test_section_bounds_are_the_sections_without_cutting(prism, fraction, turn):
    """section_bounds (the slicer's check that a skirt fits the bed) gives the bounds of the section
    at any height between a tilted prism's (or the demo part's) bottom and top, and none at its bottom
    face and above its top (at the top vertex itself the cut's section is a sliver of no area)."""
    from slicer.layers import section_bounds
    from slicer.mesh import demo_mesh, transform

    polygon, height, z0 = prism
    assume(polygon.is_valid)
    for mesh in (transform(extrude_polygon(polygon, height, z0), rotate=(turn / 9, 0, turn)), demo_mesh()):
        lo, hi = mesh.bounds
        assert section_bounds(mesh, lo[2]) is None and section_bounds(mesh, hi[2] + 1) is None
        z = lo[2] + (0.001 + 0.998 * fraction) * (hi[2] - lo[2])
        section = cross_section(mesh, z)
        assume(not section.is_empty)
        assert np.allclose(section_bounds(mesh, z), section.bounds, atol=1e-9 * (1 + np.abs(lo).max()))


def test_a_nearly_straight_vertex_survives_a_cut_just_above_the_bottom():
    """A vertex 2e-4 mm off the line of its neighbours, cut 1e-6 of the height above the bottom:
    the cuts of the side walls' diagonals lie within 1e-6 mm of the vertices, so close that the
    vertex seems to lie on the line through the two cuts beside it.  Cuts are dropped one at a time
    against the points that stay, and the vertex stays (hypothesis found this)."""
    outline = [(1, 0), (0.5, 0.8660254037844386), (-0.665700075432783, 0.2138931273331371),
               (-0.5146653915, -0.4439534245), (-0.4414062500000004, -0.7645380517784495), (0.5, -0.8660254037844386)]
    hole = [(-0.075, -0.1299038105676658), (0.15, 0), (-0.075, 0.1299038105676658)]
    polygon = shapely.Polygon(outline, [hole])
    section, = cross_sections(extrude_polygon(polygon, 1.0, 0.0), [1e-6])
    assert_section(section, polygon.area, parts=1, holes=1)
    assert section.symmetric_difference(polygon).area <= 1e-9 * polygon.area

# --------------------------------------------------------------------------
# layer heights


def test_layer_heights_stack_from_the_first_layer():
    layers = layer_heights(10.0, 0.2, 0.3)
    assert layers[0] == (0.3, 0.3)
    assert layers[1] == (0.5, 0.2)
    assert all(t == 0.2 for _, t in layers[1:-1])
    assert layers[-1] == (10.0, 0.1)            # 0.1 mm left: half a layer, kept as a thinner last layer
    assert len(layers) == 50
    zs = [z for z, _ in layers]
    assert zs == sorted(zs) and all(z == round(z, 6) for z in zs)
    assert sum(t for _, t in layers) == pytest.approx(10.0)


def test_layer_heights_exact_and_sliver():
    assert layer_heights(1.0, 0.2, 0.2) == [(0.2, 0.2), (0.4, 0.2), (0.6, 0.2), (0.8, 0.2), (1.0, 0.2)]
    assert layer_heights(1.05, 0.2, 0.2)[-1] == (1.0, 0.2)           # a 0.05 mm sliver is skipped
    assert layer_heights(1.1, 0.2, 0.2)[-1] == (1.1, 0.1)
    assert layer_heights(0.2, 0.2, 0.2) == [(0.2, 0.2)]
    many = layer_heights(100.0, 0.1, 0.1)
    assert len(many) == 1000 and many[-1] == (100.0, 0.1)


@pytest.mark.parametrize("top, lh, first, match", [
    (10, 0, 0.2, "layer height 0 mm is out of range"),
    (10, -0.2, 0.2, "layer height -0.2 mm"),
    (10, float("nan"), 0.2, "layer height nan"),
    (10, 50, 0.2, "layer height 50 mm"),
    (10, 0.2, 0, "first layer height 0 mm"),
    (10, 0.2, 0.001, "first layer height"),
    (0, 0.2, 0.2, "part height 0 mm"),
    (float("inf"), 0.2, 0.2, "part height inf"),
    (0.1, 0.2, 0.3, "less than the first layer height"),
])
def test_layer_heights_refuses_bad_heights(top, lh, first, match):
    with pytest.raises(UserError, match=match):
        layer_heights(top, lh, first)
