"""The G-code move reader: modes, offsets, arcs, markers and the odd spellings Marlin accepts."""

import math

import gcode_samples
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slicer import cli
from slicer.estimate import MachineLimits
from slicer.gcodeparse import (
    MAX_DWELL_S,
    MAX_FEED_MM,
    MAX_LINE,
    MAX_MM,
    MIN_FEEDRATE,
    BatchReader,
    Command,
    GcodeLineTooLong,
    GcodeNumberError,
    Move,
    MoveBatch,
    arc_geometry,
    feature_class,
    flatten_arc,
    read_move_batches,
    read_moves,
)


def moves(text, **kw):
    return [m for m in read_moves(text.strip().splitlines(), **kw) if isinstance(m, Move)]


def ends(text):
    return [(m.x, m.y, m.z, m.e) for m in moves(text)]


def test_absolute_relative_and_extruder_modes():
    g = """
G90
M83
G1 X10 Y5 E1 F600
G91
G1 X5 E1
M82
G1 X5 E3
G90
G1 X0 Y0 E4
"""
    # G91 makes E relative too; M82 after it makes E absolute again (E3 = 1 more mm); G90 keeps it so.
    assert ends(g) == [(10, 5, 0, 1), (15, 5, 0, 2), (20, 5, 0, 3), (0, 0, 0, 4)]
    # M83 after G91, then G90: G90 makes E absolute again, as Marlin's G90 clears every relative bit.
    assert ends("G91\nM83\nG1 X1 E1\nG90\nG1 X5 E5") == [(1, 0, 0, 1), (5, 0, 0, 5)]


def test_g92_offsets_and_cumulative_e():
    g = """
G1 X10 E5 F600
G92 X0 E0
G1 X5 E1
G92 E10
G1 X6 E9
G1 X7 E10.5
"""
    # Machine coordinates: X0 after G92 is machine 10. E counts the filament fed: 5, +1, -1, +1.5.
    assert ends(g) == [(10, 0, 0, 5), (15, 0, 0, 6), (16, 0, 0, 5), (17, 0, 0, 6.5)]
    # G28 puts the homed axes at 0 and drops their offset.
    assert ends("G1 X10 F600\nG92 X0\nG1 X1\nG28 X\nG1 X1 Y1")[-2:] == [(0, 0, 0, 0), (1, 1, 0, 0)]
    # G92 with no axis changes nothing.
    assert ends("G1 X10 F600\nG92\nG1 X11") == [(10, 0, 0, 0), (11, 0, 0, 0)]


def test_units_feedrate_and_spellings():
    g = """
G21
G1 X1 F600
F3000
G20
G1 X1 F10
G21
N12 G1 X2 Y2 *34
g1 x3 y3 ; lower case, a comment
G1 X4 (a comment) Y4
G1X5Y5E1
G01 X6
G1 X
T1
M104 S200
"""
    ms = moves(g)
    assert [(m.x, m.y) for m in ms] == [(1, 0), (25.4, 0), (2, 2), (3, 3), (4, 4), (5, 5), (6, 5)]
    assert ms[0].f == 600 and ms[1].f == pytest.approx(254.0) and ms[2].f == pytest.approx(254.0)
    assert [m.line for m in ms] == [2, 5, 7, 8, 9, 10, 11]
    assert moves("F3000\nG1 X1")[0].f == 3000
    assert moves("G1 X1")[0].f == 1500            # Marlin's feedrate before any F


def test_markers_layers_features_widths():
    prusa = """
;LAYER_CHANGE
;Z:0.2
;TYPE:External perimeter
;WIDTH:0.45
G1 X1 E1 F600
;LAYER_CHANGE
;TYPE:Internal infill
G1 X2 E2
"""
    a, b = moves(prusa)
    assert (a.layer, a.feature, a.width) == (0, "External perimeter", 0.45)
    assert (b.layer, b.feature) == (1, "Internal infill")
    cura = ";LAYER:0\n;TYPE:WALL-OUTER\nG1 X1\n;LAYER:1\n;LAYER_CHANGE\n;TYPE:FILL\nG1 X2"
    assert [(m.layer, m.feature) for m in moves(cura)] == [(0, "WALL-OUTER"), (1, "FILL")]
    assert moves("G1 X1")[0].layer == -1


def test_feature_classes():
    assert feature_class("WALL-OUTER") == feature_class("External perimeter") == feature_class("Outer wall") \
        == "outer wall"
    assert feature_class("FILL") == feature_class("Internal infill") == feature_class("Sparse infill") == "infill"
    assert feature_class("Top solid infill") == feature_class("SKIN") == feature_class("Bottom surface") == "top/bottom"
    assert feature_class("GAP-FILL") == feature_class("Gap fill") == "solid infill"          # ours and PrusaSlicer's
    assert feature_class("foam") == feature_class("FOAM") == "foam"
    assert feature_class("Skirt/Brim") == "skirt/brim" and feature_class("Support material") == "support"
    assert feature_class("Custom") == feature_class("") == "other"


def test_arcs():
    g3, g2 = moves("G1 X10 F600\nG3 X0 Y10 I-10 J0 E1\nG2 X10 Y0 R10")[1:]
    r, a0, sweep, length = arc_geometry(g3)
    assert (r, a0, sweep, length) == pytest.approx((10, 0, math.pi / 2, 5 * math.pi))
    assert g3.length == pytest.approx(5 * math.pi)
    # R form, clockwise from (0, 10) to (10, 0): centre (0, 0), a quarter turn clockwise.
    assert (g2.i, g2.j) == pytest.approx((0, -10))
    assert arc_geometry(g2)[2] == pytest.approx(-math.pi / 2)
    # A negative R takes the long way round.
    big = moves("G1 X10 F600\nG3 X0 Y10 R-10")[1]
    assert arc_geometry(big)[2] == pytest.approx(1.5 * math.pi)
    assert (big.i, big.j) == pytest.approx((0, 10))
    # Start = end is a full turn; Z moves along as a helix.
    full = moves("G1 X10 F600\nG2 X10 Y0 Z2 I-10 J0")[1]
    assert arc_geometry(full)[2] == pytest.approx(-2 * math.pi)
    assert full.length == pytest.approx(math.hypot(20 * math.pi, 2))
    pts = flatten_arc(g3, 8)
    assert len(pts) == 8 and pts[-1] == (0, 10, 0, 1)
    assert all(math.hypot(x, y) == pytest.approx(10) for x, y, _, _ in pts)
    assert pts[3][3] == pytest.approx(0.5)


@settings(max_examples=200, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(0.5, 40),
       st.sampled_from([0.0, math.pi / 2, math.pi, -math.pi / 2]) | st.floats(-math.pi, math.pi),
       st.sampled_from([0.0, math.pi, 2 * math.pi]) | st.floats(0.0, 2 * math.pi), st.booleans())
def test_an_arcs_sweep_is_the_angle_it_turns_from_any_start(x0, y0, r, start, turn, ccw):
    """From any start around any centre (a start straight left of it: the angle -pi or pi, which once
    made a clockwise full turn nothing), the sweep is the turn to the end the way the arc goes, a full
    turn where the end is the start; the estimator's chords of the arc (its whole-batch sweep) turn as
    much."""
    from slicer.estimate import _flatten_arcs
    from slicer.gcodeparse import MoveBatch

    i, j = (-r * v if abs(v) > 1e-9 else 0.0 for v in (math.cos(start), math.sin(start)))   # I10 J0 as written
    cx, cy = x0 + i, y0 + j
    sign = 1 if ccw else -1
    a1 = start + sign * turn
    x1, y1 = (x0, y0) if turn < 1e-6 or turn > 2 * math.pi - 1e-6 else (cx + r * math.cos(a1), cy + r * math.sin(a1))
    want = 2 * math.pi if turn < 1e-6 or turn > 2 * math.pi - 1e-6 else turn
    text = f"G90\nM83\nG1 X99 Y99 F600\nG1 X{x0!r} Y{y0!r}\n{'G3' if ccw else 'G2'} X{x1!r} Y{y1!r} I{i!r} J{j!r} E1\n"
    arc = moves(text)[2]
    assert arc_geometry(arc)[2] == pytest.approx(sign * want, abs=1e-6)
    one = [np.array([v]) for v in (x1, y1, 0.0, 1.0, 600.0)]
    batch = MoveBatch(*one, np.array([-1]), np.array([0]), [""], (x0, y0, 0.0, 0.0), np.array([3 if ccw else 2]),
                      np.array([i]), np.array([j]))
    chords = _flatten_arcs(batch, MachineLimits(arc_min_segment=0.0))
    pts = np.column_stack((np.r_[x0, chords.x], np.r_[y0, chords.y]))
    ang = np.unwrap(np.arctan2(pts[:, 1] - cy, pts[:, 0] - cx))
    assert ang[-1] - ang[0] == pytest.approx(sign * want, abs=1e-6)


def test_dwell_home_retract_and_commands():
    ms = list(read_moves("G1 X5 F600\nG4 P250\nG4 S2 P100\nG10\nG11\nM204 P500 T800\nM220 S50\nG28".splitlines(),
                         commands={"M204"}))
    kinds = [m.kind if isinstance(m, Move) else m.code for m in ms]
    assert kinds == ["G1", "G4", "G4", "G10", "G11", "M204", "G28"]
    assert ms[1].dwell == 0.25 and ms[2].dwell == 2.0
    assert all((m.x0, m.x) == (5, 5) for m in ms[1:5])
    assert isinstance(ms[5], Command) and ms[5].params == {"P": 500.0, "T": 800.0}
    assert (ms[6].x0, ms[6].x) == (5, 0)


def test_zero_length_moves_are_dropped():
    assert ends("G1 X0 Y0 F600\nG1 F1200\nG1 X1\nG1 X1") == [(1, 0, 0, 0)]


# A number no printer takes, and the same number just within the limit: (line, refused, words).
LIMITS = [
    ("G1 X100000 Y5", None), ("G1 X100000.1 Y5", "X 100000 mm is beyond any printer"),
    ("G1 Y-100001", "Y -100001 mm is beyond any printer"), ("G1 Z1e30", "Z 1e+30 mm"),
    ("G1 X1.7e308", "X 1.7e+308 mm"),                          # (X1e309, no float, is read past)
    ("G20\nG1 X3937", None), ("G20\nG1 X3938", "X 100025 mm"),   # inches
    ("G91\nG1 X60000\nG1 X50000", "X 110001 mm"),                # where the moves add up to (from X1)
    ("G92 X-99999\nG1 X0", None), ("G92 X-99999\nG1 X0.1", "X 100000 mm"),      # machine coordinates ("G92 X-100001", "the position X -100001 mm"),
    ("M83\nG1 E10000000", None), ("M83\nG1 E-10000001", "it feeds -1e+07 mm of filament"),
    ("G1 E1e300 F100", "it feeds 1e+300 mm of filament in one move"),
    ("G92 E1e300\nG1 E5", "it feeds -1e+300 mm"),
    ("G2 X10 Y0 I100000 J0", None), ("G2 X10 Y0 I100001 J0", "the arc's centre offset I 100001 mm"),
    ("G3 X10 Y10 R1e300", "the arc's radius R 1e+300 mm"), ("G3 X10 Y10 J-2e5 I1", "offset J -200000 mm"),
    ("G4 S86400", None), ("G4 P86400001", "a dwell of 86400 s is more than a day"), ("G4 P1e20", "1e+17 s"),
    ("G1 X5 F0.001", None), ("G1 X5 F0.0009", "a feedrate of 0.0009 mm/min"), ("G1 F1e-300", "1e-300 mm/min"),
    ("G2 X5 Y5 I1 J0 F0.0000001", "a feedrate of 1e-07 mm/min"),
]


def _all(read):
    return [(m.x.tolist(), m.e.tolist()) if isinstance(m, MoveBatch) else m for m in read]


@pytest.mark.parametrize("text, refused", LIMITS)
def test_numbers_no_printer_takes_are_refused_with_their_line(text, refused):
    """Past MAX_MM (100 m: a position in machine coordinates, an arc's centre offset or radius),
    MAX_FEED_MM (10 km of filament in one move), MAX_DWELL_S (a day) or under MIN_FEEDRATE: a
    damaged file, refused with one line naming the line and its text, by read_moves and by the numpy
    reader alike (the plain lines' numbers, up to 7 digits, are its own). Up to the limit: read."""
    assert (MAX_MM, MAX_FEED_MM, MAX_DWELL_S, MIN_FEEDRATE) == (1e5, 1e7, 86400.0, 1e-3)
    lines = ["G28", "G1 X1 Y1 F600", *text.split("\n"), "G1 Y2"]
    if refused is None:
        assert len(_all(read_moves(lines))) >= 2
        assert len(_all(read_move_batches(lines))) >= 1
        return
    for read in (read_moves, read_move_batches):
        with pytest.raises(GcodeNumberError) as err:
            _all(read(lines))
        msg = str(err.value)
        last = text.split("\n")[-1]
        assert msg.startswith(f"line {len(lines) - 1}: '{last}': ") and refused in msg, (read, msg)
        assert "\n" not in msg and "damaged" in msg
        assert err.value.with_path("a.gcode").args[0] == f"a.gcode, {msg}"


def test_words_that_are_no_number_are_still_read_past():
    """NAN, INF and numbers past a float (1E400) are no number: left out, as a bare letter is (the
    estimate's test_words_marlin_would_not_run_on_are_left_out); only numbers are refused."""
    lines = ["G1 X5 Y5", "G1 X1e309 Y7", "G1 Xnan Y8 E-inf", "G4 Sinf", "G1 X9"]
    assert [(m.x, m.y, m.e) for m in moves("\n".join(lines)) if m.kind == "G1"] == [
        (5, 5, 0), (5, 7, 0), (5, 8, 0), (9, 8, 0)]


def test_absolute_e_past_any_print_would_have_lost_every_later_extrusion():
    """E1e300 (a tester's damaged Orca file): the filament count became 1e300, to which a later
    move's 0.2 mm adds nothing, so no later move extruded and postprocess found the sparse infill of
    only the layers before it (23 of 50). Refused now, at its line."""
    text = "M82\nG1 X1 E1\nG1 E1e300 F100\nG92 E0\nG1 X2 E0.2"
    with pytest.raises(GcodeNumberError, match="line 3: 'G1 E1e300 F100'"):
        moves(text)


# --------------------------------------------------------------------------
# a line longer than any G-code

def _flat(read):
    """(x, y, z, e, feature) of every move a reader yields, MoveBatch runs move by move."""
    out = []
    for m in read:
        if isinstance(m, MoveBatch):
            out += [(*v, m.features[k]) for *v, k in zip(m.x.tolist(), m.y.tolist(), m.z.tolist(), m.e.tolist(),
                                                         m.feature.tolist())]
        elif isinstance(m, Move):
            out.append((m.x, m.y, m.z, m.e, m.feature))
    return out


def _readers(lines):
    """Each reader over ``lines`` (without newlines): read_moves and read_move_batches, on the lines
    and on them as a file gives them (with their newlines), and BatchReader.read_text on the text."""
    text = "\n".join(lines) + "\n"
    nl = [ln + "\n" for ln in lines]
    return {"read_moves": lambda: _flat(read_moves(lines)), "read_moves, file": lambda: _flat(read_moves(nl)),
            "batches": lambda: _flat(read_move_batches(lines)), "batches, file": lambda: _flat(read_move_batches(nl)),
            "read_text": lambda: _flat(BatchReader().read_text(text))}


HEAD = ["G28", "G1 X1 Y1 F600", "M83"]


def test_a_line_longer_than_any_gcode_is_refused_with_its_line_and_length():
    """A command line of 1.5 MB (``G1 X1.0 X1.0 ...``): the numpy reader held it in arrays of 34
    bytes a character (3.4 GiB and 47 s for 100 MB, a MemoryError traceback where memory was short).
    Every reader refuses it now, in one line naming the line and its length, before reading its
    words; a command of MAX_LINE characters is still read."""
    assert MAX_LINE == 1 << 20
    long = "G1 " + "X1.0 " * 300_000
    for name, read in _readers([*HEAD, long, "G1 Y2"]).items():
        with pytest.raises(GcodeLineTooLong) as err:
            read()
        msg = str(err.value)
        assert msg.startswith("line 4: 'G1 X1.0 X1.0 X1.0") and f"a line of {len(long)} characters" in msg, (name, msg)
        assert "\n" not in msg and "damaged" in msg and isinstance(err.value, GcodeNumberError)
        assert err.value.with_path("a.gcode").args[0] == f"a.gcode, {msg}"
    at_limit = "G1 X5" + " " * (MAX_LINE - 5)
    for name, read in _readers([*HEAD, at_limit, "G1 Y2"]).items():
        assert [m[:2] for m in read()] == [(0, 0), (1, 1), (5, 1), (5, 2)], name
    for name, read in _readers([*HEAD, at_limit + "; and a comment " * 10, "G1 Y2"]).items():
        assert [m[:2] for m in read()] == [(0, 0), (1, 1), (5, 1), (5, 2)], name
    for name, read in _readers([*HEAD, at_limit + "0", "G1 Y2"]).items():
        with pytest.raises(GcodeLineTooLong, match=f"^line 4: 'G1 X5': a line of {MAX_LINE + 1} characters, its "
                                                   f"command .* more than {MAX_LINE}: "):
            read()


def test_a_long_comment_is_read_as_its_first_mib():
    """A comment of 3 MB (a thumbnail written on one line), alone or after a command: no printer
    reads it, so it is not refused; every reader takes the line's first MAX_LINE characters, which
    gives the moves the file gives without the comment, in every reader alike; a marker's text
    past MAX_LINE is cut alike too."""
    thumb = "; thumbnail " + "A" * 3_000_000
    plain = [*HEAD, ";TYPE:Perimeter", "G1 X5 E1", "G1 Y5 E1", "G1 Y9"]
    want = _flat(read_moves(plain))
    assert want == [(0, 0, 0, 0, ""), (1, 1, 0, 0, ""), (5, 1, 0, 1, "Perimeter"), (5, 5, 0, 2, "Perimeter"), (5, 9, 0, 2, "Perimeter")]
    for lines in ([*plain[:4], thumb, *plain[4:]], [*plain[:4], "G1 X5 E1 " + thumb, *plain[5:]]):
        for name, read in _readers(lines).items():
            assert read() == want, name
    mark = ";TYPE:" + "B" * (MAX_LINE + 10)
    for name, read in _readers([*HEAD, mark, *plain[4:]]).items():
        assert {m[4] for m in read()} == {"", "B" * (MAX_LINE - 6)}, name


@pytest.mark.parametrize("command", ["estimate", "preview", "postprocess"])
def test_the_commands_refuse_a_long_line_in_one_line_naming_the_file(tmp_path, capsys, command):
    """estimate, preview and postprocess of an OrcaSlicer file with a 1.5 MB command line in it:
    exit 2 and one line naming the file, the line and its length (no traceback, no 34 bytes a
    character); the same file with a 3 MB comment line there is read."""
    lines = gcode_samples.orca(False).split("\n")
    at = next(k for k, ln in enumerate(lines) if ln.startswith(";LAYER_CHANGE")) + 5
    out = {"preview": ["-o", str(tmp_path / "p.png"), "-q"], "postprocess": ["-o", str(tmp_path / "pp.gcode"), "-q"],
           "estimate": []}[command]
    bad = tmp_path / "long.gcode"
    bad.write_text("\n".join([*lines[:at], "G1 " + "X1.0 " * 300_000, *lines[at:]]))
    assert cli.main([command, str(bad), *out]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{bad}, line {at + 1}: 'G1 X1.0" in err and "a line of 1500003 characters" in err
    fine = tmp_path / "comment.gcode"
    fine.write_text("\n".join([*lines[:at], "; thumbnail " + "A" * 3_000_000, *lines[at:]]))
    assert cli.main([command, str(fine), *out]) == 0, capsys.readouterr().err
