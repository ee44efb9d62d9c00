"""Infill anchors: sparse-infill ends joined along the innermost perimeter (slicer/anchors.py), as
PrusaSlicer's infill_anchor_max joins its infill lines."""

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from test_shells import regions
from test_slice import _profile_part

from slicer import anchors, mesh, shells
from slicer.gcodeparse import read_moves
from slicer.slicejob import Slicer, SliceSettings


def _length(p):
    return float(np.hypot(*np.diff(p, axis=0).T).sum())


def _segs(paths):
    """All segments of the paths, (S, 2, 2)."""
    return np.concatenate([np.stack([p[:-1], p[1:]], axis=1) for p in paths]) if paths else np.zeros((0, 2, 2))


def _given(seg, given):
    """Per segment of seg (S, 2, 2): the input segment (index into ``_segs(given)``) it prints, either
    way round, an end moved by less than ``anchors.MIN_WAY`` (where two ends were joined without a
    way, the second path goes on from the first's end); -1 for none."""
    ref = _segs(given)
    if not len(seg) or not len(ref):
        return np.full(len(seg), -1)
    fwd = np.abs(seg[:, None] - ref[None]).max(axis=(2, 3))
    rev = np.abs(seg[:, None] - ref[None, :, ::-1]).max(axis=(2, 3))
    d = np.minimum(fwd, rev)
    best = d.argmin(axis=1)
    return np.where(d[np.arange(len(seg)), best] < anchors.MIN_WAY, best, -1)


def _ways(out, given):
    """The runs of each output path that print no input segment: the joins (as polylines)."""
    ways = []
    for p in out:
        mine = _given(_segs([p]), given) if len(p) > 1 else np.zeros(0, int)
        run = None
        for i, k in enumerate(mine):
            if k >= 0:
                if run is not None:
                    ways.append(p[run:i + 1])
                run = None
            elif run is None:
                run = i
        if run is not None:
            ways.append(p[run:])
    return ways


def test_rectilinear_lines_become_one_zigzag():
    sq = shapely.box(0, 0, 20, 20)
    lines = shells.hatch(sq, 2.0, 0.0)
    out = anchors.connect(lines, sq, 50.0)
    assert len(out) == 1
    ways = _ways(out, lines)
    assert len(ways) == len(lines) - 1
    assert all(_length(w) == pytest.approx(2.0) for w in ways)
    # The ways alternate between the left and the right side: a zigzag across the square.
    sides = [round(float(w[0, 0])) for w in ways]
    assert set(sides) == {0, 20} and all(a != b for a, b in zip(sides, sides[1:]))
    assert _length(out[0]) == pytest.approx(sum(map(_length, lines)) + 2.0 * (len(lines) - 1))


@pytest.mark.parametrize("region", [shapely.box(0, 0, 20, 20), shapely.Point(0, 0).buffer(10)])
@pytest.mark.parametrize("angle", [0.0, 30.0, 45.0, 90.0, 135.0])
def test_a_convex_region_is_one_zigzag_at_any_angle(region, angle):
    """Around the corners too: the lines cut short there would pair on the wrong side if the
    joins went shortest first; in order around the outline they keep in step."""
    lines = shells.hatch(region, 1.5, angle)
    out = anchors.connect(lines, region, 50.0)
    assert len(lines) > 10 and len(out) == 1


def test_no_join_longer_than_the_limit_and_none_at_0():
    sq = shapely.box(0, 0, 20, 20)
    lines = shells.hatch(sq, 2.0, 0.0)
    assert anchors.connect(lines, sq, 1.9) is lines
    assert anchors.connect(lines, sq, 0.0) is lines
    # A limit between the spacing and the corner: the lines join, the way round the corner does not.
    out = anchors.connect(lines, sq, 2.5)
    assert max(_length(w) for w in _ways(out, lines)) == pytest.approx(2.0)


def test_joins_only_along_the_rim():
    sq = shapely.box(0, 0, 20, 20)
    lines = shells.hatch(sq, 2.0, 0.0)
    left = shapely.LineString([(0, -1), (0, 21)])            # the perimeter's side; the rest is skin
    out = anchors.connect(lines, sq, 50.0, rim=left)
    ways = _ways(out, lines)
    assert ways and all(np.allclose(w[:, 0], 0.0) for w in ways)
    assert len(out) == len(lines) - len(ways) == (len(lines) + 1) // 2


def test_ends_on_a_hole_join_around_it():
    region = shapely.box(0, 0, 30, 20).difference(shapely.box(10, 6, 20, 14))
    lines = shells.hatch(region, 2.0, 0.0)
    out = anchors.connect(lines, region, 50.0)
    hole = shapely.LinearRing(region.interiors[0])
    ways = _ways(out, lines)
    assert any(shapely.dwithin(hole, shapely.points(w), 1e-6).all() for w in ways)
    assert len(out) < len(lines) / 3


def test_closed_paths_and_shared_ends_stay_as_they_are():
    sq = shapely.box(0, 0, 10, 10)
    loop = np.array([[2.0, 2.0], [4.0, 2.0], [4.0, 4.0], [2.0, 2.0]])
    # Two paths meeting at one boundary point: that point is no free end.
    a = np.array([[0.0, 5.0], [5.0, 5.0]])
    b = np.array([[0.0, 5.0], [5.0, 8.0]])
    assert anchors.connect([loop, a, b], sq, 50.0) == [loop, a, b]


@settings(max_examples=60, deadline=None)
@given(regions(), st.floats(0.5, 3.0), st.floats(0, 180), st.floats(0.5, 40.0))
def test_joins_run_on_the_boundary_and_keep_every_path(region, spacing, angle, max_len):
    lines = shells.hatch(region, spacing, angle)
    out = anchors.connect(lines, region, max_len)
    ways = _ways(out, lines)
    # Every input segment is printed exactly once, and nothing else but the joins.
    printed = _given(_segs(out), lines)
    assert sorted(printed[printed >= 0].tolist()) == list(range(len(_segs(lines))))
    # Each join saves one start and runs along the region's boundary (where two ends met, the second
    # path goes on from the first's end, with no way), no longer than the limit.
    assert len(ways) <= len(lines) - len(out)
    boundary = region.boundary
    for w in ways:
        assert _length(w) <= max_len + 1e-6
        assert shapely.dwithin(boundary, shapely.points(w), 1e-5).all()
    # No join closes a chain on itself: a path comes back closed only where two given paths ended at
    # one point (a line through a vertex of the region) and the join went round from their other ends.
    ends = [tuple(e) for p in lines for e in (p[0], p[-1])]
    for p in out:
        if np.array_equal(p[0], p[-1]):
            assert ends.count(tuple(p[0])) >= 2


def _fill_runs(path):
    """Per layer, the continuous FILL extrusions (lists of (x0, y0, x1, y1))."""
    runs, cur = {}, None
    with open(path) as fh:
        for mv in read_moves(fh):
            moves = (mv.x, mv.y) != (mv.x0, mv.y0)
            if mv.feature == "FILL" and mv.e > mv.e0 and moves:
                if cur is None:
                    cur = []
                    runs.setdefault(mv.layer, []).append(cur)
                cur.append((mv.x0, mv.y0, mv.x, mv.y))
            elif moves or mv.e < mv.e0:
                cur = None
    return runs


@pytest.mark.parametrize("foam", [None, "cone"])
def test_sliced_infill_is_joined_along_the_perimeter(tmp_path, foam):
    from slicer.foam import make_foam
    from slicer.profiles import load_material, load_printer

    m = mesh.place_on_bed(mesh.box_mesh((20, 20, 6)), (220, 220, 250))
    printer, material = load_printer("generic-marlin"), load_material("pla")
    counts = {}
    for anchor in (0.0, 50.0):
        f = None if foam is None else make_foam(foam, {"label": "0.1"}, density=0.2, spacing=0.4)
        out = tmp_path / f"{anchor:g}.gcode"
        Slicer(m, printer, material, SliceSettings(infill_anchor_max=anchor), foam=f, quiet=True,
               threads=1).write(str(out))
        runs = _fill_runs(out)
        counts[anchor] = sum(len(r) for r in runs.values())
        assert f"; foamslicer: infill_anchor_max = {anchor}" in out.read_text()
    assert counts[50.0] < (0.5 if foam is None else 0.9) * counts[0.0]


def test_no_joins_without_perimeters(tmp_path):
    """With --perimeters 0 the sparse region's boundary is the part's surface: a join there would be a
    wall of its own, so the lines stay as they are."""
    from slicer.profiles import load_material, load_printer

    m = mesh.place_on_bed(mesh.box_mesh((20, 20, 6)), (220, 220, 250))
    texts = []
    for anchor in (0.0, 50.0):
        out = tmp_path / f"{anchor:g}.gcode"
        Slicer(m, load_printer("generic-marlin"), load_material("pla"),
               SliceSettings(perimeters=0, infill_anchor_max=anchor), quiet=True, threads=1).write(str(out))
        texts.append([ln for ln in out.read_text().splitlines() if not ln.startswith("; foamslicer: infill_anchor")])
    assert ";TYPE:FILL" in texts[0] and texts[0] == texts[1]


def test_sparse_infill_is_not_joined_along_a_skin(tmp_path):
    """A step: the lower block's uncovered half is top skin for its last layers, beside sparse infill
    under the upper block.  The lines join along the perimeters, not along the skin."""
    from slicer.profiles import load_material, load_printer

    step = _profile_part(shapely.Polygon([(0, 0), (20, 0), (20, 4), (10, 4), (10, 8), (0, 8)]), depth=20.0)
    m = mesh.place_on_bed(step, (220, 220, 250))
    out = tmp_path / "step.gcode"
    rep = Slicer(m, load_printer("generic-marlin"), load_material("pla"), SliceSettings(infill_density=0.3),
                 quiet=True, threads=1).write(str(out))
    runs = _fill_runs(out)
    x_step = m.bounds[0][0] + 10.0
    beside = [ly for ly, r in runs.items() if rep.layer_heights[ly][0] < 4.0
              and max(max(g[0], g[2]) for run in r for g in run) < x_step]
    assert beside, "no layer with the sparse infill beside a skin"
    for ly in beside:
        segs = [g for r in runs[ly] for g in r]
        lo, hi = min(min(g[0], g[2]) for g in segs), max(max(g[0], g[2]) for g in segs)

        def along(x):                   # FILL segments running along y at x
            return [g for g in segs if abs(g[0] - x) < 0.05 and abs(g[2] - x) < 0.05 and abs(g[3] - g[1]) > 0.1]
        assert along(lo), f"layer {ly}: not joined along the perimeter"
        assert not along(hi), f"layer {ly}: joined along the skin at x = {hi}"
