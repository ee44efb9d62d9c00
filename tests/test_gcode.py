"""slicer.gcode: a chain of paths written in one go matches path-by-path writing; its move lines,
written in OpenCL, are the bytes of Python's %-formats, and their numbers what a reader reads back
(the slice's estimate takes them instead of reading those lines)."""

from __future__ import annotations

import dataclasses
import io
import itertools
import re

import numpy as np
import pytest
import shapely
from hypothesis import example, given, settings
from hypothesis import strategies as st

from slicer import profiles
from slicer.gcode import Writer

PRINTER = profiles.load_printer("prusa-mk3s")
PLA = profiles.load_material("pla")

coord = st.floats(0, 50, allow_nan=False).map(lambda v: round(v, 4))
point = st.tuples(coord, coord)


def _path(steps):
    """Points from (point, near) steps: ``near`` (dx, dy), where given, puts the point that far from
    the one before instead: some closer than the 5e-4 mm that the writer skips, some in runs that
    come back near a point before, some just far enough."""
    out = []
    for p, near in steps:
        out.append((out[-1][0] + near[0], out[-1][1] + near[1]) if near is not None and out else p)
    return out


# Paths of 1 to 8 points, some of them too close to the point before.
small = st.sampled_from([-6e-4, -3e-4, -1e-4, 0.0, 1e-4, 2e-4, 4e-4, 6e-4])
path = st.lists(st.tuples(point, st.one_of(st.none(), st.tuples(small, small))), min_size=1, max_size=8).map(_path)


def _writer(relative: bool, start, retracted: bool) -> tuple[Writer, io.StringIO]:
    buf = io.StringIO()
    wr = Writer(buf, dataclasses.replace(PRINTER, relative_e=relative), PLA)
    if start is not None:
        wr.travel(*start, retract=False)
    wr.e = 3.25
    if retracted:                   # and lifted: the MK3S profile hops on retraction
        wr.retract()
    buf.seek(0)
    buf.truncate()
    return wr, buf


def _numbers(text: str) -> list[tuple[str, dict]]:
    return [(ln.split()[0], {w[0]: float(w[1:]) for w in ln.split()[1:]}) for ln in text.splitlines()]


@settings(max_examples=300, deadline=None)
@given(st.lists(path, min_size=1, max_size=8), st.booleans(), st.one_of(st.none(), point),
       st.booleans(), st.booleans())
def test_extrude_chain_writes_what_travel_and_extrude_write(paths, relative, start, close, retracted):
    """Same lines (G0 travels, G1 extrusions, feedrates; from a retracted and lifted nozzle too) as
    travel + extrude per path; E equal to the printed digits, but for absolute E summed over the chain
    (one cumsum) instead of per path."""
    paths = [np.array(p, float) for p in paths]
    if close:                 # each path starts where the one before ended: no travel between them
        for a, b in itertools.pairwise(paths):
            b[0] = a[-1]
    one, fa = _writer(relative, start, retracted)
    for p in paths:
        one.travel(float(p[0][0]), float(p[0][1]), retract=False)
        one.extrude(p, 0.0333, 40.0)
    chain, fb = _writer(relative, start, retracted)
    length = chain.extrude_chain(paths, 0.0333, 40.0)
    a, b = _numbers(fa.getvalue()), _numbers(fb.getvalue())
    assert [(c, sorted(w)) for c, w in a] == [(c, sorted(w)) for c, w in b]
    for (_, wa), (_, wb) in zip(a, b):
        for k in wa:
            assert abs(wa[k] - wb[k]) <= (2e-5 if k == "E" else 0.0), (k, wa, wb)
    assert re.sub(r" E[-\d.]+", "", fa.getvalue()) == re.sub(r" E[-\d.]+", "", fb.getvalue())
    assert (chain.x, chain.y) == (one.x, one.y) and chain.f == one.f
    assert abs(chain.e - one.e) < 1e-9 and abs(chain.filament - one.filament) < 1e-9
    assert abs(length - one.layer_length) < 1e-9


corner = st.tuples(st.floats(0.3, 6.0), st.floats(-2.6, 2.6))     # (leg length, turn in radians)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(corner, min_size=1, max_size=6), min_size=1, max_size=5), st.booleans(),
       st.floats(0.02, 0.3), st.booleans(), st.one_of(st.none(), point), st.booleans())
@example([[(1.0, 0.0)], [(1.0, 1.375), (1.0, 1.375)]], False, 0.25, False, None, False)   # one 158° arc
def test_fillets_are_written_as_arcs_through_their_chords(legs, relative, tol, flip, start, retracted):
    """Each fillet of round_corners written as one G2/G3 arc: the same G0 travels and end points of
    every other line as the chords' writing, each arc about the fillet's centre through every chord
    point it stands for, turning the fillet's way (reversed paths too), E for the arc's length; the
    nozzle ends where the chords' writing leaves it."""
    from slicer import planner
    from slicer.gcodeparse import arc_geometry, flatten_arc, read_moves

    paths = []
    for k, path_legs in enumerate(legs):
        pts, heading = [np.array([10.0 + 15 * k, 20.0])], 0.3 * k
        for length, turn in path_legs + [(2.0, 0.0)]:
            pts.append(pts[-1] + length * np.array([np.cos(heading), np.sin(heading)]))
            heading += turn
        paths.append(np.array(pts))
    rounded, centres = planner.round_corners(paths, tol, centres=True)
    if flip:
        n = len(rounded)
        rounded, centres = planner.ordered(np.concatenate(rounded), np.array([len(p) for p in rounded]),
                                           np.arange(n), np.ones(n, bool), np.concatenate(centres))
    chords, fa = _writer(relative, start, retracted)
    chords.extrude_chain(rounded, 0.0333, 40.0)
    arcs, fb = _writer(relative, start, retracted)
    length = arcs.extrude_chain(rounded, 0.0333, 40.0, centres=centres)
    a, b = fa.getvalue().splitlines(), fb.getvalue().splitlines()
    assert [ln for ln in a if not ln.startswith("G1 X")] == [ln for ln in b if not ln.startswith(("G1 X", "G2", "G3"))]
    assert (arcs.x, arcs.y, arcs.f) == (chords.x, chords.y, chords.f)
    mode = ["M83" if relative else "M82", f"G92 E{3.25 * (not relative)}"]    # as _writer left E and XY
    if start is not None:
        mode.append(f"G0 X{start[0]:.3f} Y{start[1]:.3f}")
    moves = [m for m in read_moves(mode + b) if m.kind in ("G1", "G2", "G3") and (m.x, m.y) != (m.x0, m.y0)]
    written = np.round(np.concatenate(rounded), 3)
    total = 0.0
    for m in moves:
        if not m.is_arc:
            total += np.hypot(m.x - m.x0, m.y - m.y0)
            continue
        r, _, sweep, arc_len = arc_geometry(m)
        total += arc_len
        # Never the long way round: one fillet turns at most 150° (max_turn), two that share a centre
        # (equal turns either side of a short segment) are one arc, which stays under half a turn.
        assert abs(sweep) < np.pi
        assert (m.e - m.e0) == pytest.approx(arc_len * 0.0333, abs=2e-5)
        # The chord points it stands for (those between its ends) lie on it.
        i0 = np.flatnonzero((np.abs(written - (m.x0, m.y0)) < 6e-4).all(axis=1))
        i1 = np.flatnonzero((np.abs(written - (m.x, m.y)) < 6e-4).all(axis=1))
        assert len(i0) and len(i1)
        lo = i0[np.searchsorted(i0, i1[-1]) - 1] if (i0 < i1[-1]).any() else i0[0]
        hi = i1[np.searchsorted(i1, lo)]
        inner = written[lo + 1:hi]
        cx, cy = m.x0 + m.i, m.y0 + m.j
        assert np.allclose(np.hypot(inner[:, 0] - cx, inner[:, 1] - cy), r, atol=3e-3)
        fine = np.array([(x, y) for x, y, _, _ in flatten_arc(m, 64)])
        assert shapely.distance(shapely.LineString(np.vstack([[m.x0, m.y0], fine])),
                                shapely.points(inner)).max(initial=0.0) < 3e-3
    assert length == pytest.approx(total, abs=1e-6)
    assert arcs.layer_length == pytest.approx(length, abs=1e-9)
    e_used = (sum(m.e - m.e0 for m in read_moves(mode + b) if m.e > m.e0)
              - sum(m.e - m.e0 for m in read_moves(mode + a) if m.e > m.e0))
    assert e_used >= -1e-4                                   # arcs are longer than their chords


def test_a_run_of_chords_about_one_centre_past_half_a_turn_stays_chords():
    """Chords about one centre that turn 240° (two fillets that happen to share it): an arc between
    the run's ends would go the short way round, so the writer keeps the chords; 90° of them is one
    counter-clockwise arc with E for its length."""
    from slicer.gcodeparse import arc_geometry, read_moves

    for turn, arcs in ((240, 0), (90, 1)):
        a = np.radians(np.linspace(0, turn, 17))
        pts = np.stack([20 + 5 * np.cos(a), 20 + 5 * np.sin(a)], axis=1)
        centres = np.full_like(pts, 20.0)
        centres[0] = np.nan
        wr, buf = _writer(False, tuple(pts[0]), False)
        wr.extrude_chain([pts], 0.0333, 40.0, centres=[centres])
        moves = list(read_moves([f"G0 X{pts[0][0]:.3f} Y{pts[0][1]:.3f}", "G92 E3.25"] + buf.getvalue().splitlines()))
        got = [m for m in moves if m.is_arc]
        assert len(got) == arcs
        for m in got:
            r, _, sweep, length = arc_geometry(m)
            assert r == pytest.approx(5.0, abs=1e-3) and sweep == pytest.approx(np.radians(turn), abs=1e-3)
            assert m.e - m.e0 == pytest.approx(length * 0.0333, abs=2e-5)
        assert (moves[-1].x, moves[-1].y) == pytest.approx(tuple(np.round(pts[-1], 3)))


@pytest.mark.parametrize("ccw", [True, False])
@pytest.mark.parametrize("heading", [0.0, 90.0, 180.0, 270.0, 33.0])
def test_a_half_turn_is_written_the_way_its_chords_turn(ccw, heading):
    """A hairpin's fillet (a half turn about one centre, as a foam wall's U makes): its ends alone
    say nothing of its way round (the cross product of the ends' radii is +-0, and the sign of a
    rounded zero chose G2 or G3: the nozzle went round the other half, back over the legs); it turns
    as its chords do, its midpoint on them."""
    from slicer.gcodeparse import arc_geometry, flatten_arc, read_moves

    a = np.radians(heading) + (1 if ccw else -1) * np.radians(np.linspace(-90, 90, 9))
    rot = np.radians(heading)
    centre = np.array([20.0, 20.0])
    arc = centre + 0.075 * np.stack([np.cos(a), np.sin(a)], axis=1)
    back = np.array([-np.cos(rot), -np.sin(rot)])                  # the legs run back from the turn
    pts = np.vstack([arc[0] + 2 * back, arc, arc[-1] + 2 * back])
    centres = np.full_like(pts, np.nan)
    centres[2:-1] = centre
    wr, buf = _writer(False, tuple(pts[0]), False)
    wr.extrude_chain([pts], 0.0333, 40.0, centres=[centres])
    moves = list(read_moves([f"G0 X{pts[0][0]:.3f} Y{pts[0][1]:.3f}", "G92 E3.25"] + buf.getvalue().splitlines()))
    (m,) = [m for m in moves if m.is_arc]
    assert m.kind == ("G3" if ccw else "G2")
    _, _, sweep, _ = arc_geometry(m)
    assert abs(sweep) == pytest.approx(np.pi, abs=0.02)
    mid = np.array(flatten_arc(m, 64))[31, :2]
    assert shapely.distance(shapely.LineString(arc), shapely.Point(mid)) < 3e-3


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.floats(-1e6, 1e6, allow_nan=False), st.integers(-10**9, 10**9).map(lambda k: (k + 0.5) / 1000),
                          st.integers(0, 4096).map(lambda k: k / 16 + 0.0005)), min_size=1, max_size=20))
@example([0.0625, 0.0005, 2.0005, 1.0015, -0.0005, 1e6 + 0.0625])
def test_round3_rounds_as_python_rounds(values):
    """The travels' targets rounded in numpy as travel() rounds them, ties and near ties too."""
    from slicer.gcode import _round3

    v = np.array(values, float)
    assert _round3(v).tolist() == [round(x, 3) for x in values]


_FORMATS = {0: "G0 X%.3f Y%.3f", 1: "G1 X%.3f Y%.3f E%.5f", 2: "G2 X%.3f Y%.3f I%.3f J%.3f E%.5f",
            3: "G3 X%.3f Y%.3f I%.3f J%.3f E%.5f"}
_OWN = {0: [0, 1], 1: [0, 1, 4], 2: [0, 1, 2, 3, 4], 3: [0, 1, 2, 3, 4]}
_SUFFIXES = ("", " F1800", " F9000", " F600")

# Within what a reader takes (gcodeparse.MAX_MM: 100 m, beyond any printer; a line past it is refused).
number = st.one_of(st.floats(-1e4, 1e4, allow_nan=False),
                   st.integers(-10**7, 10**7).map(lambda k: k / 1000),            # already 3 decimals
                   st.integers(-99 * 10**6, 99 * 10**6).map(lambda k: (k + 0.5) / 1000),  # near a tie (or on one)
                   st.integers(0, 4096).map(lambda k: k / 32),                    # exact binary ties
                   st.sampled_from([0.0, -0.0, -0.0001, -0.0004999, 0.0005, 1e-9, 99999.9999]))
line = st.tuples(st.integers(0, 3), st.lists(number, min_size=5, max_size=5), st.integers(0, 3))


def _percent(lines) -> str:
    return "".join(_FORMATS[k] % tuple(v[c] for c in _OWN[k]) + _SUFFIXES[s] + "\n" for k, v, s in lines)


def _move_text_args(lines):
    return (np.array([k for k, _, _ in lines], np.int8), np.array([v for _, v, _ in lines], float),
            np.array([s for _, _, s in lines], np.int8), _SUFFIXES)


@settings(max_examples=150, deadline=None)
@given(st.lists(line, min_size=1, max_size=300))
@example([(1, [1.0625, -0.0005, 0.0, 0.0, 2.000005], 1)] * 70)       # ties of 3 and of 5 decimals
@example([(2, [-0.0, -0.0001, 0.0004999, -1e-9, 0.0], 3)] * 70)      # "-0.000" where % writes it
def test_move_lines_are_what_percent_writes(lines):
    """move_lines' lines, in OpenCL from MOVE_TEXT_ON_DEVICE lines on, are the %-formats' to the byte:
    every kind, feedrate suffixes, negative zero, numbers that round up into the next digit, and
    numbers on or within rounding of a tie (which % decides on the exact binary value)."""
    from slicer.gcode import MOVE_TEXT_ON_DEVICE, move_lines

    assert move_lines(*_move_text_args(lines), words=False)[0] == _percent(lines)
    if len(lines) < MOVE_TEXT_ON_DEVICE:
        padded = lines + [(1, [10.5, 20.25, 0.0, 0.0, 1.5], 0)] * MOVE_TEXT_ON_DEVICE
        assert move_lines(*_move_text_args(padded), words=False)[0] == _percent(padded)


def test_clear_numbers_are_written_on_the_device_and_ties_by_percent():
    """The device writes a chain whose numbers are clear of rounding ties; one number on a tie (x 1000
    exactly half an integer), one too large or not finite leaves the whole chain to %."""
    from slicer.gcode import _move_text_on_device

    clean = [(k % 4, [1.25 + k, -3.5, 0.125, -0.0, 0.00125 * k], k % 4) for k in range(100)]
    assert _move_text_on_device(*_move_text_args(clean))[0] == _percent(clean)
    for bad in (1.0625, 0.0005, 2e6, float("inf"), float("nan")):
        lines = [*clean, (1, [bad, 1.0, 0.0, 0.0, 1.0], 0)]
        assert _move_text_on_device(*_move_text_args(lines)) is None
    lines = [*clean, (0, [1.0, 1.0, 0.0, 0.0, 1.0625], 0)]        # a G0's E is not written: no matter
    assert _move_text_on_device(*_move_text_args(lines))[0] == _percent(lines)
    lines = [*clean, (1, [1.0, 1.0, 0.0, 0.0, 2.000005], 0)]      # E's tie at 5 decimals
    assert _move_text_on_device(*_move_text_args(lines)) is None


def _batches(items) -> list:
    """A reader's items, its batches taken apart into one tuple a move (however the lines were cut
    into batches), as comparable tuples."""
    from slicer.gcodeparse import MoveBatch

    out = []
    for m in items:
        if isinstance(m, MoveBatch):
            n = len(m.x)
            cols = [m.x, m.y, m.z, m.e, m.f, m.layer, [m.features[k] for k in m.feature]]
            cols += [np.zeros(n) if c is None else c for c in (m.arc, m.i, m.j)]
            out += list(zip(*(np.asarray(c).tolist() if isinstance(c, np.ndarray) else c for c in cols)))
        else:
            out.append(m)
    return out


@settings(max_examples=150, deadline=None)
@given(st.lists(line, min_size=1, max_size=150), st.lists(st.sampled_from(
    [";TYPE:FILL", ";LAYER:3", "G92 E0", "G1 E-0.8 F2100", "M204 P900", "G1 Z0.4 F600", "G91", "G90", "M83",
     "G0 X5 Y5", "g1 x2 y2 e0.1"]), max_size=4), st.integers(1, 40))
@example([(2, [10.0, 10.0, 0.0, 0.0, 1.0], 1)] * 70, [], 7)            # arcs without a centre: not plain
@example([(k % 4, [1.25 + k, -3.5, 0.125, -0.0, 0.00125 * k], k % 4) for k in range(100)], ["G92 E0"], 9)
def test_the_words_of_lines_written_on_the_device_are_what_a_reader_reads(lines, around, chunk):
    """move_lines' words are the numbers a G-code reader reads back from its lines, to the bit: the
    reader given them as known runs (not reading those lines) yields the same moves as from the
    text alone, with other lines around and between the runs, and blocks cut anywhere (or the same
    refusal, where relative moves add up past what a printer takes)."""
    from slicer.gcode import MOVE_TEXT_ON_DEVICE, move_lines
    from slicer.gcodeparse import BatchReader, GcodeNumberError

    pad = [(1, [10.5, 20.25, 0.0, 0.0, 1.5], 0)] * MOVE_TEXT_ON_DEVICE
    cut = len(lines) // 2
    text, known = "", []
    for part, extra in ((lines[:cut] + pad, around[:2]), (lines[cut:] + pad, around[2:])):
        run, words = move_lines(*_move_text_args(part))
        assert run == _percent(part)
        text += "".join(f"{ln}\n" for ln in extra) + run
        if words is not None:
            known.append((len(text) - len(run), len(text), words.words()))
    def read(runs=()):                  # the moves, or the refusal of a position past MAX_MM (under G91
        try:                            # the moves add up), which both ways must give alike
            return _batches(BatchReader(("M204",), chunk).read_text(text, runs))
        except GcodeNumberError as exc:
            return str(exc)

    assert read(known) == read()


def test_a_layers_lines_written_on_the_device_are_handed_to_the_estimate():
    """A slice's layer keeps the runs of its lines written in OpenCL with their words
    (``LayerOut.moves``), each at its place in the layer's text."""
    from slicer.gcodeparse import BatchReader

    text, runs = _cube_layer()
    assert runs and all(text[a:b].endswith("\n") and (a == 0 or text[a - 1] == "\n") for a, b, _ in runs)
    known = [(a, b, m.words()) for a, b, m in runs]
    assert sum(w.shape[1] for _, _, w in known) > 0.8 * text.count("\nG1 X")       # most of the layer
    assert _batches(BatchReader().read_text(text, known)) == _batches(BatchReader().read_text(text))


def _cube_layer():
    from slicer.cli import build_parser, foam_from_args
    from slicer.mesh import box_mesh, place_on_bed
    from slicer.slicejob import Slicer, SliceSettings

    args = build_parser("slice").parse_args(["slice", "--foam", "cone"])
    foam = foam_from_args(args, density=0.2, spacing=0.45)
    sl = Slicer(place_on_bed(box_mesh((20.0, 20.0, 4.0)), PRINTER.bed_size), PRINTER, PLA, SliceSettings(), foam)
    jobs = list(sl.jobs())
    out = sl.layer(*jobs[8])
    return out.text, out.moves


@pytest.mark.parametrize("marks, every", [(False, 1024), (True, 1024), (True, 1 << 20)])
def test_the_estimate_of_a_body_is_the_same_with_its_known_runs(marks, every):
    """The slice's running estimate (``_EstimatedFile``) fed layers with their runs of known words
    estimates what it estimates reading every line: with M73's marks too (a ``;LAYER:`` line put in
    at each: inside runs, cutting them, or only before them, at the features' starts)."""
    from slicer.gcode import planner_limits
    from slicer.slicejob import _EstimatedFile

    text, runs = _cube_layer()
    results = []
    for moves in (runs, ()):
        sink = _EstimatedFile(io.StringIO(), planner_limits(PRINTER), marks=marks)
        sink.FEED, sink.EVERY = 5000, every     # fed a layer at a time
        for _ in range(3):
            sink.write(";LAYER:0\n;TYPE:FILL\n")
            sink.write(text, moves)
        results.append((sink.estimate(), list(sink.marks)))
    (a, marks_a), (b, marks_b) = results
    assert marks_a == marks_b and (len(marks_a) > 30) == (marks and every == 1024)
    assert a.moves == b.moves and a.filament_mm == b.filament_mm
    assert a.total_s == pytest.approx(b.total_s, rel=1e-11)
    assert a.per_layer_s == pytest.approx(b.per_layer_s, rel=1e-11)
    assert a.per_feature_s == pytest.approx(b.per_feature_s, rel=1e-11)


def test_what_a_start_template_says_of_its_heating_and_where_it_leaves_the_nozzle():
    """Writer.begin's reading of a rendered start template: whether a line sets the bed's or the
    nozzle's temperature (M140/M190, M104/M109, whatever their S, as PrusaSlicer reads it; not in a
    comment, nor M1040), whether it extrudes, and where it leaves the nozzle in x and y (None where
    a G28 homed it after, or it never said)."""
    from slicer.gcode import end_position, extrudes, sets_temperature

    assert sets_temperature("G28\n  M190 S60 ; bed", (140, 190)) and sets_temperature("m104", (104, 109))
    assert not sets_temperature("G28 ; M104 S200\nM1040 S1\nM1090", (104, 109))
    assert extrudes("G92 E0\nG1 X10 E5 F1000") and not extrudes("G28\nG92 E0\nG1 X10 Y5 ; E5")
    assert end_position("G28\nG1 X2 Y10 F6000\nG1 X2.4 Y100 E9") == (2.4, 100.0)
    assert end_position("G1 X5 Y5\nG28\nG1 Z5") is None and end_position("G28 Z\nG1 Z5") is None
    assert end_position("G1 X5 Y5\nG28 Z\nG91\nG1 X1 Y-2\nG90") == (6.0, 3.0)
    assert end_position("G28 W\nG1 Y-3.0 F1000\nG1 X60.0 E9.0\nG1 X100.0 E12.5") == (100.0, -3.0)


def _sliced(tmp_path, printer, size=(10, 10, 1)):
    """The moves of a box of ``size`` sliced for ``printer`` (PLA, no foam), as gcodeparse reads them."""
    from slicer import mesh
    from slicer.gcodeparse import read_moves
    from slicer.slicejob import Slicer, SliceSettings

    part = mesh.place_on_bed(mesh.box_mesh(size), printer.bed_size)
    out = tmp_path / "w.gcode"
    Slicer(part, printer, PLA, SliceSettings(), None, quiet=True).write(str(out))
    with open(out) as fh:
        return [mv for mv in read_moves(fh) if hasattr(mv, "x0")]


@pytest.mark.parametrize("name", ["generic-marlin", "creality-ender3", "prusa-mk3s"])
def test_retractions_are_no_faster_than_the_printers_max_e_feedrate(tmp_path, name):
    """The generic printer retracts at 35 mm/s and the Ender-3 at 40, both over their own M203 E25:
    every retraction and prime is written at most max_feedrate e (F1500 there; the MK3S's 35 mm/s
    under its E120 stays F2100), as Z moves are held to max_feedrate z; the firmware would hold them
    to it anyway (they were written F2100 and F2400)."""
    printer = profiles.load_printer(name)
    moves = _sliced(tmp_path, printer, (12, 12, 1.6))
    feeds = {mv.f for mv in moves if mv.layer >= 0 and mv.kind == "G1" and mv.e != mv.e0
             and (mv.x, mv.y, mv.z) == (mv.x0, mv.y0, mv.z0)}
    assert feeds == {min(printer.retract_speed, printer.max_feedrate[3]) * 60}
    assert max(feeds) <= printer.max_feedrate[3] * 60


@pytest.mark.parametrize("bed_z", [4.1, 4.0])
def test_z_hops_stay_under_the_bed_height_and_the_end_lift_never_lowers_the_nozzle(tmp_path, bed_z):
    """A 4 mm part under a bed 4.1 mm high (or 4 mm: its top layer at the bed's height), a 0.5 mm
    z-hop: the hops went to 4.5 mm, past the printer's height, and the end template's "lift" to
    {max_z} (4.1) then lowered the nozzle to 0.1 mm over the part's top. Each hop now goes as high as
    the bed allows (none on a layer at its height), and the end template's moves never go down."""
    printer = dataclasses.replace(profiles.load_printer("generic-marlin"), bed_size=(220, 220, bed_z), z_hop=0.5,
                                  start_gcode="G28\n{purge}")
    moves = _sliced(tmp_path, printer, (10, 10, 4))
    assert max(mv.z for mv in moves) <= bed_z + 1e-9
    layer_z = {mv.layer: mv.z for mv in moves if mv.layer >= 0 and mv.e > mv.e0 and (mv.x, mv.y) != (mv.x0, mv.y0)}
    assert max(layer_z.values()) == pytest.approx(4.0)
    retracted, checked = False, 0
    for mv in moves:
        if mv.layer < 0 or mv.feature == "CUSTOM":
            continue
        if (mv.x, mv.y) == (mv.x0, mv.y0) and mv.e != mv.e0:
            retracted = mv.e < mv.e0
        elif mv.kind == "G0" and retracted:
            assert mv.z == pytest.approx(min(layer_z[mv.layer] + 0.5, bed_z), abs=1e-6)
            checked += 1
    assert checked > len(layer_z)
    end = [mv for mv in moves if mv.layer >= 0 and mv.feature == "CUSTOM"]
    assert end and all(mv.z >= mv.z0 - 1e-9 for mv in end)
    assert end[0].z0 == pytest.approx(min(4.5, bed_z))            # lifted by the last retraction's hop
