"""Boundary extraction (seed 002 §4.4): every boundary edge once, chained, straightened."""

import numpy as np
import shapely
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from slicer import boundaries
from slicer.conefoam import ConeFoam, ConeSettings, clip_polylines


def unit_edges_of(pts, ids):
    """Set of unit lattice edges covered by axis-aligned polylines."""
    out = []
    for k in np.unique(ids):
        p = pts[ids == k]
        for a, b in zip(p[:-1], p[1:]):
            n = int(round(np.abs(b - a).sum()))
            assert (a[0] == b[0]) or (a[1] == b[1])
            step = (b - a) / n
            for t in range(n):
                u, v = tuple(a + t * step), tuple(a + (t + 1) * step)
                out.append((min(u, v), max(u, v)))
    return out


def expected_edges(lab):
    out = []
    rows, cols = lab.shape
    for i in range(rows):
        for j in range(cols - 1):
            if lab[i, j] != lab[i, j + 1]:
                out.append(((j + 1.0, float(i)), (j + 1.0, i + 1.0)))
    for i in range(rows - 1):
        for j in range(cols):
            if lab[i, j] != lab[i + 1, j]:
                out.append(((float(j), i + 1.0), (j + 1.0, i + 1.0)))
    return out


@settings(max_examples=200, deadline=None)
@given(arrays(np.int32, st.tuples(st.integers(1, 12), st.integers(1, 12)), elements=st.integers(0, 4)))
def test_every_boundary_edge_is_covered_exactly_once(lab):
    pts, ids = boundaries.extract(lab)
    got = unit_edges_of(pts, ids)
    assert len(got) == len(set(got))
    assert sorted(got) == sorted(expected_edges(lab))


@settings(max_examples=100, deadline=None)
@given(arrays(np.int32, st.tuples(st.integers(2, 12), st.integers(2, 12)), elements=st.integers(0, 3)))
def test_chains_end_only_at_junctions_borders_or_close(lab):
    pts, ids = boundaries.extract(lab)
    deg = {}
    for u, v in expected_edges(lab):
        deg[u] = deg.get(u, 0) + 1
        deg[v] = deg.get(v, 0) + 1
    for k in np.unique(ids):
        p = pts[ids == k]
        closed = np.array_equal(p[0], p[-1])
        for end in (p[0], p[-1]):
            assert closed or deg[tuple(end)] != 2


def test_an_island_is_one_closed_loop():
    lab = np.zeros((8, 8), dtype=np.int32)
    lab[2:5, 3:6] = 1
    pts, ids = boundaries.extract(lab)
    assert len(np.unique(ids)) == 1
    assert np.array_equal(pts[0], pts[-1])
    assert shapely.Polygon(pts).area == 9.0


@settings(max_examples=100, deadline=None)
@given(arrays(np.int32, st.tuples(st.integers(1, 10), st.integers(1, 10)), elements=st.integers(0, 3)))
def test_edges_keep_the_smaller_label_on_the_left(lab):
    pts, ids = boundaries.extract(lab)
    rows, cols = lab.shape
    for k in np.unique(ids):
        p = pts[ids == k]
        for a, b in zip(p[:-1], p[1:]):
            n = int(np.abs(b - a).sum())
            step = (b - a) / n
            for t in range(n):
                mid = a + (t + 0.5) * step                          # each unit edge's midpoint
                lj, li = np.floor(mid + 0.5 * np.array([-step[1], step[0]])).astype(int)   # (col, row)
                rj, ri = np.floor(mid + 0.5 * np.array([step[1], -step[0]])).astype(int)
                assert lab[li, lj] < lab[ri, rj]


def test_a_vertical_boundary_runs_up_with_the_smaller_label_left():
    pts, ids = boundaries.extract(np.array([[0, 1], [0, 1]], dtype=np.int32))
    assert pts.tolist() == [[1.0, 0.0], [1.0, 2.0]] and ids.tolist() == [0, 0]


def test_cone_paths_stay_within_a_label_square_of_the_staircase():
    foam = ConeFoam(ConeSettings(cell=1.0, label=0.05, seed=2))
    box = (0.0, 0.0, 6.0, 6.0)
    gi0, gj0, nx, ny = foam.grid_window(*box)
    lab, sl = foam.labels(1.5, gi0, gj0, nx, ny)
    raw_pts, raw_ids = boundaries.extract(lab)                       # only collinear points merged
    pts, ids = boundaries.extract(lab, foam.facet_pieces(1.5, gi0, gj0, sl))
    edges = len(expected_edges(lab))
    assert len(pts) < 0.6 * len(raw_pts) and len(pts) < 0.4 * edges  # straightening removes most corners
    assert len(pts) / len(np.unique(ids)) < 4.5                       # few vertices per chain
    raw = shapely.MultiLineString([raw_pts[raw_ids == k] for k in np.unique(raw_ids)])
    simp = shapely.MultiLineString([pts[ids == k] for k in np.unique(ids)])
    assert shapely.hausdorff_distance(raw, simp) <= 1.5             # lattice units: labels


def staircase_distance(foam, z, box):
    """Per point of the foam's walls at z in box (sampled every half label), its distance in labels to
    the nearest grid edge between two different labels of that layer's labels grid."""
    h = foam.settings.label
    gi0, gj0, nx, ny = foam.grid_window(*box)
    lab, _ = foam.labels(z, gi0, gj0, nx, ny)
    i, j = np.nonzero(lab[:, :-1] != lab[:, 1:])
    vertical = np.stack([j + 1, i, j + 1, i + 1], 1)
    i, j = np.nonzero(lab[:-1] != lab[1:])
    horizontal = np.stack([j, i + 1, j + 1, i + 1], 1)
    seg = (np.concatenate([vertical, horizontal]) + [gi0, gj0, gi0, gj0]) * h
    tree = shapely.STRtree(shapely.linestrings(seg.reshape(-1, 2, 2)))
    walls = [shapely.LineString(p) for p in foam.paths(z, shapely.box(*box))]
    pts = np.concatenate([shapely.line_interpolate_point(w, np.arange(0.0, w.length, h / 2)) for w in walls])
    _, dist = tree.query_nearest(pts, return_distance=True)
    return dist / h


def test_a_bend_of_a_wall_is_kept_where_a_site_changes_facet_next_to_it():
    """A wall's bend between two pieces (Proposition 1) is kept where one site's own facets change
    within half a label of the wall (two sites at nearly the same height: its base facet on its
    side, its side facet on the other): the facet pairs taken on the bisector, not at the edges'
    midpoints, where both pieces read (base, base) and the wall went straight across the bend,
    18 labels (0.9 mm) off the cell boundary here (tester t5's bug 1)."""
    foam = ConeFoam(ConeSettings(cell=5.811))
    dist = staircase_distance(foam, 1.0, (12.0, 9.0, 20.0, 17.0))
    assert len(dist) > 500 and dist.max() <= 1.5


@settings(max_examples=50, deadline=None)
@given(cell=st.sampled_from([2.0, 3.5, 5.811, 8.0]), mu=st.floats(0.3, 0.9),
       z=st.floats(0.8, 31.0), x0=st.floats(0.0, 10.0), y0=st.floats(0.0, 10.0))
@example(cell=5.811, mu=0.6, z=1.0, x0=10.0, y0=8.0)
@example(cell=5.811, mu=0.3, z=1.0, x0=10.0, y0=8.0)
@example(cell=3.5, mu=0.3, z=1.1, x0=5.0, y0=2.0)
@example(cell=2.0, mu=0.3, z=4.4, x0=10.0, y0=10.0)
@example(cell=2.0, mu=0.3, z=30.95, x0=8.0, y0=8.0)
def test_cone_walls_lie_within_a_label_of_the_label_boundaries(cell, mu, z, x0, y0):
    """Every point of a layer's walls (straightened, simplified within half a label, clipped) lies
    within about a label of a boundary between two different labels of that layer."""
    foam = ConeFoam(ConeSettings(cell=cell, mu=mu))
    dist = staircase_distance(foam, z, (x0, y0, x0 + 10.0, y0 + 10.0))
    assert dist.max() <= 1.5


def test_clipping_keeps_paths_inside_the_region():
    foam = ConeFoam(ConeSettings(cell=1.0, label=0.05))
    region = shapely.Point(3, 3).buffer(2.5).difference(shapely.box(2, 2, 4, 4))
    paths = foam.paths(2.0, region)
    assert paths
    grown = region.buffer(1e-6)
    for p in paths:
        assert grown.contains(shapely.LineString(p))
    total = sum(shapely.LineString(p).length for p in paths)
    pts, ids, _, _ = foam.slice_paths(2.0, region.bounds, keys=False)
    full = shapely.MultiLineString([pts[ids == k] for k in np.unique(ids)])
    clipped = full.intersection(region)
    # Walls are simplified within half a label before clipping: about as long, never farther than that.
    assert clipped.length * 0.97 <= total <= clipped.length * 1.01
    dense = shapely.get_coordinates(shapely.MultiLineString(paths).segmentize(0.005))
    assert shapely.distance(full, shapely.points(dense)).max() <= foam.settings.label / 2 + 1e-9
    assert clip_polylines(np.zeros((0, 2)), np.zeros(0, dtype=int), region) == []


def test_clipped_walls_gathered_chain_as_the_pieces_do():
    """The foam hands its clipped walls to the Euler trails as one array (``clip_lines_gathered``,
    ``graph.euler_trails_of``): the same pieces, and the same trails, as cut into arrays."""
    import shapely

    from slicer.conefoam import clip_lines, clip_lines_gathered
    from slicer.graph import _gather, euler_trails, euler_trails_of

    foam = ConeFoam(ConeSettings(cell=2.0, label=0.05))
    for region in (shapely.Point(5, 5).buffer(4.0).difference(shapely.box(4, 4, 6, 6)), shapely.box(1, 1, 9, 9)):
        pts, ids, _, _ = foam.slice_paths(2.0, region.bounds, keys=False)
        lines = shapely.linestrings(pts, indices=ids)
        pieces = clip_lines(lines, region)
        gathered = clip_lines_gathered(lines, region)
        assert all(np.array_equal(a, b) for a, b in zip(gathered, _gather(pieces)))
        a, b = euler_trails(pieces), euler_trails_of(gathered)
        assert len(a) == len(b) > 10 and all(np.array_equal(x, y) for x, y in zip(a, b))
    empty = clip_lines_gathered(lines, shapely.box(100, 100, 101, 101))
    assert clip_lines(lines, shapely.box(100, 100, 101, 101)) == [] == euler_trails_of(empty)


def test_labels_left_on_the_device_give_the_same_boundaries():
    """``labels(device=True)`` (one block: not read back; several: uploaded) and ``extract`` of the
    buffer with its shape: the same points and ids as from the grid read back."""
    foam = ConeFoam(ConeSettings(cell=1.0, label=0.05, seed=3))
    gi0, gj0, nx, ny = foam.grid_window(0.0, 0.0, 5.0, 4.0)
    lab, sl = foam.labels(2.5, gi0, gj0, nx, ny)
    want = boundaries.extract(lab, foam.facet_pieces(2.5, gi0, gj0, sl))
    for block in (1024, 32):
        buf, _ = foam.labels(2.5, gi0, gj0, nx, ny, block=block, device=True)
        assert not isinstance(buf, np.ndarray)
        got = boundaries.extract(buf, foam.facet_pieces(2.5, gi0, gj0, sl), shape=(ny, nx))
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
