"""Planner and graph helpers: Euler trails print every edge once with the fewest starts; ordering shortens travel."""

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from slicer import planner
from slicer.graph import euler_trails, snap_vertices, split_rows, walls_of


def _edges_of(paths):
    out = []
    for p in paths:
        for a, b in zip(p[:-1], p[1:]):
            out.append(tuple(sorted((tuple(np.round(a, 6)), tuple(np.round(b, 6))))))
    return sorted(out)


def _grid_graph(n, m, drop, rng):
    """Edges of an n x m grid (some dropped) as 2-point polylines."""
    segs = []
    for i in range(n):
        for j in range(m):
            if i + 1 < n:
                segs.append(np.array([[i, j], [i + 1, j]], float))
            if j + 1 < m:
                segs.append(np.array([[i, j], [i, j + 1]], float))
    keep = rng.random(len(segs)) >= drop
    return [s for s, k in zip(segs, keep) if k]


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 7), st.integers(2, 7), st.floats(0.0, 0.6), st.integers(0, 2**31 - 1))
def test_euler_trails_cover_every_edge_once_with_fewest_starts(n, m, drop, seed):
    segs = _grid_graph(n, m, drop, np.random.default_rng(seed))
    trails = euler_trails(segs)
    assert _edges_of(trails) == _edges_of(segs)            # every edge exactly once
    vid, nv = snap_vertices(segs)
    deg = np.bincount(vid.ravel(), minlength=nv)
    from slicer.graph import components
    comp = components(nv, vid)
    expected = 0
    for c in np.unique(comp[deg > 0]):
        odd = int(((deg % 2 == 1) & (comp == c)).sum())
        expected += max(1, odd // 2)
    assert len(trails) == expected


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 6), st.integers(2, 6), st.floats(0.0, 0.6), st.integers(0, 2**31 - 1))
def test_walls_of_trails_are_the_walls_between_junctions(n, m, drop, seed):
    """Cut back at the junctions, a grid's Euler trails give every edge once, and no wall runs
    through a vertex where three or more edges meet or one ends; walls only end at such vertices
    or where a trail ends (each edge has a midpoint, which is never a junction)."""
    segs = [np.array([a, (a + b) / 2, b]) for a, b in _grid_graph(n, m, drop, np.random.default_rng(seed))]
    if not segs:
        assert walls_of(euler_trails(segs)) == []
        return
    trails = euler_trails(segs)
    walls = walls_of(trails)
    assert _edges_of(walls) == _edges_of(segs)
    vid, nv = snap_vertices(segs)
    deg = np.bincount(vid.ravel(), minlength=nv)
    junction = {tuple(np.round(p, 6)) for p, d in zip(np.concatenate([s[[0, -1]] for s in segs]), deg[vid.ravel()])
                if d != 2}
    for w in walls:
        assert not junction & {tuple(np.round(p, 6)) for p in w[1:-1]}
        ends = {tuple(np.round(w[0], 6)), tuple(np.round(w[-1], 6))}
        assert ends <= junction | {tuple(np.round(t[i], 6)) for t in trails for i in (0, -1)}


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 80), st.sampled_from([1e-6, 0.5]), st.sampled_from([1.0, 1e13]), st.integers(0, 2**31 - 1))
def test_point_ids_number_the_grid_nodes_as_unique_rows_would(n, tol, scale, seed):
    """graph._point_ids, by one integer key per node (or, past 2**62 nodes, by rows), gives the
    ids and counts of np.unique over the rounded rows: the same vertex numbers as before."""
    from slicer.graph import _point_ids

    rng = np.random.default_rng(seed)
    pts = np.round(rng.random((n, 2)) * 4, 1) * scale * tol - scale * tol      # repeats, negatives
    ids, count = _point_ids(pts, tol)
    _, inv, want = np.unique(np.round(pts / tol).astype(np.int64), axis=0, return_inverse=True,
                             return_counts=True)
    assert np.array_equal(ids, inv.reshape(-1)) and np.array_equal(count, want)


def test_trails_continue_straight_through_junctions():
    # A plus sign: two straight trails (or one), never a turn at the centre when straight is possible.
    arms = [np.array([[0, 0], [1, 0]], float), np.array([[0, 0], [-1, 0]], float),
            np.array([[0, 0], [0, 1]], float), np.array([[0, 0], [0, -1]], float)]
    trails = euler_trails(arms)
    assert len(trails) == 2
    for t in trails:
        d = np.diff(t, axis=0)
        assert np.isclose(d[0, 0] * d[-1, 1] - d[0, 1] * d[-1, 0], 0)   # each trail is straight


def _length(p):
    return float(np.hypot(*np.diff(p, axis=0).T).sum())


def test_polylines_keep_their_inner_points():
    a = np.array([[0, 0], [0.5, 0.2], [1, 0]], float)
    b = np.array([[1, 0], [1.5, -0.2], [2, 0]], float)
    (t,) = euler_trails([a, b[::-1]])
    assert len(t) == 5 and np.isclose(_length(t), _length(a) + _length(b))


def _travel(ps, pos):
    t, p = 0.0, np.asarray(pos, float)
    for q in ps:
        t += float(np.hypot(*(q[0] - p)))
        p = q[-1]
    return t


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 80), st.integers(0, 2**31 - 1))
def test_ordering_never_lengthens_travel_and_keeps_the_paths(n, seed):
    """The tour is never longer than the given order's (within the micrometre the planner rounds
    each point to: 1.5 um a travel) and holds every path once, either way round."""
    rng = np.random.default_rng(seed)
    paths = [rng.random((2, 2)) * 50 for _ in range(n)]
    out = planner.order_open(paths, (0.0, 0.0))
    assert sorted(map(lambda p: tuple(sorted(map(tuple, p))), out)) == sorted(
        map(lambda p: tuple(sorted(map(tuple, p))), paths))
    assert _travel(out, (0, 0)) <= _travel(paths, (0, 0)) + 2 * n * 1.5e-3


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 400), st.sampled_from([0, 250, 1000]), st.integers(1, 16), st.integers(0, 2**31 - 1))
def test_neighbour_lists_are_the_nearest_in_reach(n, grid, k, seed):
    """Each point's k nearest others within reach (3 x the mean spacing over the points' box),
    nearest first, ties to the lower index (points on a grid of ``grid`` um tie often, and
    coincide), found through cells of the reach's width."""
    pts = (np.random.default_rng(seed).random((n, 2)) * 20000).astype(np.int64)
    if grid:
        pts = pts // grid * grid
    got = planner.neighbour_lists(pts.astype(np.int32), k)
    w, h = np.ptp(pts, axis=0)
    reach = max(3.0 * np.sqrt(max(float(w) * float(h), 1.0) / n), 1.0)
    for i in range(n):
        d2 = ((pts - pts[i]) ** 2).sum(axis=1)
        want = sorted((d2[j], j) for j in range(n) if j != i and d2[j] <= reach * reach)[:k]
        assert got[i].tolist() == [j for _, j in want] + [-1] * (k - len(want))


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 60), st.sampled_from([0.0, 0.5]), st.integers(0, 2**31 - 1))
def test_nearest_neighbour_goes_to_the_nearest_endpoint_left(n, grid, seed):
    """Seed 002 §5.4's baseline: from the nozzle, and then from each path's exit, the path with the
    nearest endpoint (the first of equals, starts before ends), entered there."""
    rng = np.random.default_rng(seed)
    starts, ends = rng.random((n, 2)) * 30, rng.random((n, 2)) * 30
    if grid:
        starts, ends = np.round(starts / grid) * grid, np.round(ends / grid) * grid
    order, flip = planner.nearest_neighbour(starts, ends, (1.0, 2.0))
    pts = np.empty((2 * n, 2))
    pts[0::2], pts[1::2] = starts, ends
    um = np.rint(np.vstack([pts, [1.0, 2.0]]) * 1000).astype(np.int64)
    left, at, want = set(range(n)), um[-1], []
    while left:
        d2 = ((um[:-1] - at) ** 2).sum(axis=1)
        j = min((d2[q], q) for q in range(2 * n) if q // 2 in left)[1]
        want.append((j // 2, bool(j & 1)))
        left.discard(j // 2)
        at = um[j ^ 1]
    assert list(zip(order.tolist(), flip.tolist())) == want


@pytest.mark.parametrize("seed", range(3))
def test_two_opt_shortens_the_nearest_neighbour_tour(seed):
    """2-opt never lengthens the tour it starts from, and takes 5-8% off the travel between 200
    random 2 mm strokes (nearest neighbour's long jumps back, untangled)."""
    rng = np.random.default_rng(seed)
    starts = rng.random((200, 2)) * 50
    d = rng.normal(size=(200, 2))
    ends = starts + 2 * d / np.hypot(*d.T)[:, None]
    paths = [np.array([a, b]) for a, b in zip(starts, ends)]
    travel = []
    for passes in (0, 1, planner.TWO_OPT_PASSES):
        order, flip = planner._tour(starts, ends, (0.0, 0.0), planner.NEIGHBOURS, passes)
        travel.append(_travel([paths[i][::-1] if f else paths[i] for i, f in zip(order, flip)], (0, 0)))
    assert travel[2] <= travel[1] + 0.01 <= travel[0] + 0.02
    assert travel[2] < 0.97 * travel[0]


def test_two_opt_untangles_a_crossing():
    # Lines along x at y = 0, 1, 2, 3 given in a zig-zag that crosses; 2-opt makes it a boustrophedon.
    lines = [np.array([[0, y], [10, y]], float) for y in (0, 2, 1, 3)]
    out = planner.order_open(lines, (0.0, 0.0))
    ys = [p[0, 1] for p in out]
    assert ys == [0, 1, 2, 3]
    assert [p[0, 0] for p in out] == [0, 10, 0, 10]


def test_loop_starts_near_the_nozzle():
    ring = np.array([[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]], float)
    r = planner.start_loop_near(ring, (9, 9))
    assert tuple(r[0]) == (10, 10) and tuple(r[-1]) == (10, 10) and len(r) == 5


def test_retract_only_when_leaving_the_region_or_far():
    region = shapely.Polygon([(0, 0), (20, 0), (20, 20), (0, 20)], [[(8, 8), (12, 8), (12, 12), (8, 12)]])
    starts = np.array([[1, 1], [1, 10], [1, 1], [1, 1]], float)
    ends = np.array([[1.5, 1], [19, 10], [19, 1], [19, 19]], float)
    flags = planner.retract_flags(starts, ends, region, min_travel=2.0, max_unretracted=20.0)
    # short hop; crosses the hole; inside and 18 mm; inside but 25 mm long.
    assert flags.tolist() == [False, True, False, True]


def _length(p):
    return np.hypot(*np.diff(p, axis=0).T).sum()


def _turns(p):
    d = np.diff(p, axis=0)
    a = np.arctan2(d[:, 1], d[:, 0])
    return np.abs((np.diff(a) + np.pi) % (2 * np.pi) - np.pi)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(2, 12), min_size=1, max_size=6), st.floats(0.01, 0.3), st.integers(0, 2**31 - 1))
def test_rounded_corners_stay_within_the_tolerance(lengths, tol, seed):
    """Fillets: same ends, every new point within tol of the original path, the original's turns
    spread over chords of at most the step (without a minimum chord), and the path no longer."""
    rng = np.random.default_rng(seed)
    paths = [np.cumsum(rng.uniform(-2, 2, size=(n, 2)), axis=0) for n in lengths]
    step = np.radians(22.5)
    out = planner.round_corners(paths, tol, step=step, min_chord=0.0)
    coarse = planner.round_corners(paths, tol, step=step, min_chord=0.15)
    assert len(out) == len(paths) == len(coarse)
    for p, c in zip(paths, coarse):       # fewer, longer chords on small fillets: still within tol
        assert np.array_equal(p[[0, -1]], c[[0, -1]])
        assert shapely.distance(shapely.LineString(p), shapely.points(c)).max() <= tol + 1e-9
        assert shapely.distance(shapely.LineString(c), shapely.points(p[1:-1])).max(initial=0.0) <= tol + 1e-9
    for p, q in zip(paths, out):
        assert np.array_equal(p[0], q[0]) and np.array_equal(p[-1], q[-1])
        line = shapely.LineString(p)
        dev = shapely.distance(line, shapely.points(q)).max()
        assert dev <= tol + 1e-9
        assert _length(q) <= _length(p) + 1e-9
        qline = shapely.LineString(q)             # the corners themselves are cut by at most tol
        assert shapely.distance(qline, shapely.points(p[1:-1])).max(initial=0.0) <= tol + 1e-9
        tq = _turns(q)
        # every turn is either kept exact (a near reversal) or split into chords of at most the step
        exact = _turns(p)[_turns(p) >= np.radians(150)]
        assert np.sum(tq > step + 1e-6) <= len(exact)


def test_rounded_corner_is_a_tangent_arc():
    """A right angle between 2 mm legs, 0.1 mm: the fillet touches the legs 0.1 / tan(22.5°) from the
    corner, its points on one circle, its middle 0.1 mm from the corner."""
    p = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    (q,) = planner.round_corners([p], 0.1, min_chord=0.0)
    t = 0.1 / np.tan(np.radians(22.5))
    r = t                                    # tan(45°) = 1
    assert np.allclose(q[1], [2.0 - t, 0.0]) and np.allclose(q[-2], [2.0, t])
    centre = np.array([2.0 - r, r])
    assert np.allclose(np.hypot(*(q[1:-1] - centre).T), r)
    mid = q[1:-1][len(q[1:-1]) // 2]
    assert np.hypot(*(mid - [2.0, 0.0])) == pytest.approx(0.1, abs=1e-9)
    assert planner.round_corners([p], 0.0)[0] is p


def test_short_segments_limit_the_fillet():
    """Tangent points never pass the middle of a segment, so neighbouring fillets never overlap."""
    p = np.array([[0.0, 0.0], [0.2, 0.0], [0.2, 0.2], [0.4, 0.2]])
    (q,) = planner.round_corners([p], 0.5)
    xs = q[:, 0]
    assert np.all(np.diff(xs) >= -1e-12)                       # still monotone in x
    assert np.allclose(q[1], [0.1, 0.0])


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(1, 9), min_size=1, max_size=8), st.integers(0, 2**31 - 1))
def test_paths_taken_in_order_each_its_way(lengths, seed):
    """planner.ordered: the gathered paths in the order given, each flipped one reversed, and the
    centres of its segments with it (row 0 its own first row, row i > 0 the centre of the segment
    that now ends at point i: the one that ended at point n - i)."""
    rng = np.random.default_rng(seed)
    paths = [rng.uniform(-5, 5, size=(n, 2)) for n in lengths]
    cents = [rng.uniform(-5, 5, size=(n, 2)) for n in lengths]
    order = rng.permutation(len(paths))
    flip = rng.random(len(paths)) < 0.5
    got, got_c = planner.ordered(np.concatenate(paths), np.array(lengths), order, flip, np.concatenate(cents))
    assert planner.ordered(np.concatenate(paths), np.array(lengths), order, flip)[1] is None
    for k, (i, f) in enumerate(zip(order, flip)):
        assert np.array_equal(got[k], paths[i][::-1] if f else paths[i])
        c = cents[i]
        assert np.array_equal(got_c[k], np.concatenate((c[:1], c[:0:-1])) if f else c)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(2, 12), min_size=1, max_size=6), st.floats(0.01, 0.3), st.integers(0, 2**31 - 1))
def test_rounded_corners_name_the_centre_of_each_fillet_chord(lengths, tol, seed):
    """With centres: the same paths; each segment given a centre has both ends on one circle about
    it, the segments of one fillet share it, and a path reversed gets its centres reversed."""
    rng = np.random.default_rng(seed)
    paths = [np.cumsum(rng.uniform(-2, 2, size=(n, 2)), axis=0) for n in lengths]
    plain = planner.round_corners(paths, tol)
    out, centres = planner.round_corners(paths, tol, centres=True)
    assert len(out) == len(centres) == len(plain)
    for q, c, p in zip(out, centres, plain):
        assert np.array_equal(q, p) and c.shape == q.shape and np.isnan(c[0]).all()
        on = np.flatnonzero(~np.isnan(c[:, 0]))
        r0 = np.hypot(*(q[on - 1] - c[on]).T)
        r1 = np.hypot(*(q[on] - c[on]).T)
        assert np.allclose(r0, r1, rtol=1e-9, atol=1e-9)
        (rq,), (back,) = planner.ordered(q, np.array([len(q)]), np.array([0]), np.array([True]), c)
        assert np.array_equal(rq, q[::-1])
        on = np.flatnonzero(~np.isnan(back[:, 0]))
        assert np.allclose(np.hypot(*(rq[on - 1] - back[on]).T), np.hypot(*(rq[on] - back[on]).T))
        (qq,), (cc,) = planner.ordered(rq, np.array([len(q)]), np.array([0]), np.array([True]), back)
        assert np.array_equal(qq, q) and np.array_equal(cc, c, equal_nan=True)
    # A right angle's fillet: its chords all about the one centre.
    (q,), (c,) = planner.round_corners([np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])], 0.1, min_chord=0.0,
                                       centres=True)
    r = 0.1 / np.tan(np.radians(22.5))
    assert np.isnan(c[[0, 1, -1]]).all() and np.allclose(c[2:-1], [2.0 - r, r])


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 30), st.lists(st.integers(0, 30), max_size=8))
def test_split_rows_is_np_split(n, cuts):
    a = np.arange(2 * n, dtype=float).reshape(n, 2)
    cuts = np.array(sorted(min(c, n) for c in cuts), np.int64)
    got, want = split_rows(a, cuts), np.split(a, cuts)
    assert len(got) == len(want) and all(np.array_equal(g, w) and g.shape == w.shape for g, w in zip(got, want))


def test_combing_goes_the_shorter_way_around_the_hole_it_would_cross():
    """docs/slicing.md, planner: a travel across a hole goes around it inside the part, the shorter
    way; one that is too long that way, or that reaches another island, gets no route."""
    hole = [(8, 8), (12, 8), (12, 12), (8, 12)]
    part = shapely.MultiPolygon([shapely.Polygon([(0, 0), (20, 0), (20, 20), (0, 20)], [hole]), shapely.box(30, 0, 40, 20)])
    combing = planner.Combing(part, 20.0)
    route = combing.route((5, 9), (15, 9))
    way = np.vstack([[5, 9], route])
    assert way.tolist() == [[5, 9], [8, 9], [8, 8], [12, 8], [12, 9], [15, 9]]     # below the hole: 1 mm from it
    assert part.covers(shapely.LineString(way))
    assert combing.route((1, 1), (19, 1)).tolist() == [[19, 1]]                     # inside: straight
    assert planner.Combing(part, 11.0).route((5, 9), (15, 9)) is None               # 12 mm around
    assert combing.route((15, 5), (35, 5)) is None                                  # to the other island


def _plate(holes):
    """A 100 mm square with 2 mm square holes at the middles of the 5 mm cells (i, j) of ``holes``."""
    rings = [shapely.box(5 * i + 1.5, 5 * j + 1.5, 5 * i + 3.5, 5 * j + 3.5).exterior for i, j in holes]
    return shapely.MultiPolygon([shapely.Polygon([(0, 0), (100, 0), (100, 100), (0, 100)], rings)])


def test_combing_a_travel_works_on_the_rings_it_meets_not_on_every_ring(monkeypatch):
    """A travel across one hole of a plate with 400 of them (the one it crosses listed last) costs
    what it costs on a plate with only the holes around it: the same route, the same coordinates
    overlaid, the same distances taken."""
    few = [(1, 0), (0, 1), (0, 0)]
    many = [(i, j) for i in range(20) for j in range(20) if (i, j) not in few] + few
    overlaid, distances = [], []
    difference, distance = shapely.difference, shapely.geometry.base.BaseGeometry.distance
    monkeypatch.setattr(shapely, "difference",
                        lambda a, b: overlaid.append(shapely.get_num_coordinates(b)) or difference(a, b))
    monkeypatch.setattr(shapely.geometry.base.BaseGeometry, "distance",
                        lambda self, other: distances.append(1) or distance(self, other))
    counts = []
    for holes in (few, many):
        combing = planner.Combing(_plate(holes), 20.0)
        overlaid.clear(), distances.clear()
        route = combing.route((0.5, 2.0), (4.5, 2.0))
        counts.append((route.tolist(), overlaid[:], len(distances)))
    assert counts[0] == counts[1]
    assert counts[0][0] == [[1.5, 2.0], [1.5, 1.5], [3.5, 1.5], [3.5, 2.0], [4.5, 2.0]]
    assert counts[0][1] == [10] and counts[0][2] == 2           # the outline and the hole crossed; its two ends
