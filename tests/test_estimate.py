"""The Marlin print-time estimator: against PrusaSlicer's own estimate on its G-code, exact times of
hand-written moves worked out from the trapezoid kinematics, and the numpy planner and reader against
a block-by-block planner and ``read_moves`` on random programs."""

import dataclasses
import io
import itertools
import math
import tracemalloc

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from prusaslicer import prusa_estimate, slice_mesh

import slicer.estimate as estimate_module
from slicer.estimate import (
    _SETTINGS,
    _SYNC,
    MINIMUM_PLANNER_SPEED,
    Estimate,
    Estimator,
    MachineLimits,
    _apply,
    _arc_segments,
    estimate,
)
from slicer.gcodeparse import (
    BatchReader,
    Command,
    GcodeNumberError,
    MoveBatch,
    flatten_arc,
    read_move_batches,
    read_moves,
)
from slicer.mesh import box_mesh, demo_mesh, extrude_polygon

# ------------------------------------------------------------------ PrusaSlicer

CASES = {
    "cube-gyroid": (lambda: box_mesh((20, 20, 20)), ("--fill-pattern", "gyroid", "--fill-density", "20%")),
    "cylinder-rectilinear-fast": (
        lambda: extrude_polygon(shapely.Point(0, 0).buffer(10, 64), 15),
        ("--fill-pattern", "rectilinear", "--fill-density", "15%", "--perimeter-speed", "80",
         "--infill-speed", "150", "--travel-speed", "200")),
    "thin-tall-honeycomb": (lambda: box_mesh((5, 20, 40)),
                            ("--fill-pattern", "honeycomb", "--fill-density", "40%", "--layer-height", "0.15")),
    "demo-cubic-relative-e": (demo_mesh, ("--fill-pattern", "cubic", "--fill-density", "10%",
                                          "--use-relative-e-distances", "--layer-gcode", "G92 E0")),
    "cube-grid-3000-accel": (
        lambda: box_mesh((20, 20, 20)),
        ("--fill-pattern", "grid", "--fill-density", "30%", "--infill-speed", "200",
         "--machine-max-acceleration-extruding", "3000", "--machine-max-acceleration-travel", "3000",
         "--machine-max-acceleration-x", "3000", "--machine-max-acceleration-y", "3000",
         "--machine-max-jerk-x", "8", "--machine-max-jerk-y", "8")),
    "cylinder-concentric-firmware-retract": (
        lambda: extrude_polygon(shapely.Point(0, 0).buffer(10, 64), 15),
        ("--fill-pattern", "concentric", "--fill-density", "25%", "--use-firmware-retraction")),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("mode", ["junction-deviation", "classic-jerk"])
def test_agrees_with_prusaslicer(tmp_path, case, mode):
    """PrusaSlicer's estimator models a classic-jerk Marlin planner; Marlin 2's default is junction
    deviation. The goal is 10%; both land within 2% on these parts (ratios 0.98..1.02)."""
    make, options = CASES[case]
    gcode = slice_mesh(make(), tmp_path, case, *options)
    limits = MachineLimits(junction_deviation=None) if mode == "classic-jerk" else None
    with open(gcode) as fh:
        ours = estimate(fh, limits)
    theirs = prusa_estimate(gcode)
    ratio = ours.total_s / theirs
    print(f"{case} {mode}: ours {ours.total_s:.1f} s, PrusaSlicer {theirs:.0f} s, ratio {ratio:.4f}")
    assert abs(ratio - 1.0) < 0.05, f"{case} {mode}: ours {ours.total_s:.1f} s vs PrusaSlicer {theirs:.0f} s"
    assert ours.moves > 1000 and ours.filament_mm > 100
    assert len(ours.per_layer_s) > 20 and all(t > 0 for t in ours.per_layer_s)
    assert sum(ours.per_feature_s.values()) == pytest.approx(ours.total_s)
    assert sum(ours.per_layer_s) <= ours.total_s + 1e-6
    assert ours.per_feature_s["External perimeter"] > 0 and len(ours.per_feature_s) >= 4


# ------------------------------------------------------------------ exact cases

def trapezoid(length, v, a, v0, v1):
    """Seconds to cover ``length`` accelerating from v0 to v, cruising, braking to v1 (v reached)."""
    da, dd = (v * v - v0 * v0) / (2 * a), (v * v - v1 * v1) / (2 * a)
    assert da + dd <= length
    return (v - v0) / a + (v - v1) / a + (length - da - dd) / v


def limits(**kw):
    base = {"acceleration": 1000.0, "travel_acceleration": 1000.0, "retract_acceleration": 1000.0}
    return MachineLimits(**{**base, **kw})


def test_single_move_ramps_and_cruise():
    # Junction deviation starts from rest; classic jerk starts at the X jerk (10 mm/s); both end at
    # Marlin's MINIMUM_PLANNER_SPEED.
    jd = estimate(["G1 X100 F6000"], limits())
    assert jd.total_s == pytest.approx(trapezoid(100, 100, 1000, 0, MINIMUM_PLANNER_SPEED), rel=1e-12)
    cj = estimate(["G1 X100 F6000"], limits(junction_deviation=None))
    assert cj.total_s == pytest.approx(trapezoid(100, 100, 1000, 10, MINIMUM_PLANNER_SPEED), rel=1e-12)
    assert jd.moves == cj.moves == 1


def test_short_move_never_reaches_its_speed():
    # 2 mm at 1000 mm/s² from rest to (almost) rest: a triangle, peak sqrt(a L).
    est = estimate(["G1 X2 F6000"], limits())
    v1 = MINIMUM_PLANNER_SPEED
    vp = math.sqrt(1000 * 2 + v1 * v1 / 2)
    assert est.total_s == pytest.approx((2 * vp - v1) / 1000, rel=1e-9)


def test_axis_limits_cut_speed_and_acceleration():
    # A diagonal under per-axis limits: Y at most 30 mm/s and 300 mm/s² cut the move to 30√2 and 300√2.
    lim = limits(max_feedrate=(300.0, 30.0, 5.0, 25.0), max_acceleration=(3000.0, 300.0, 100.0, 10000.0))
    est = estimate(["G1 X50 Y50 F12000"], lim)
    L, v, a = 50 * math.sqrt(2), 30 * math.sqrt(2), 300 * math.sqrt(2)
    assert est.total_s == pytest.approx(trapezoid(L, v, a, 0, MINIMUM_PLANNER_SPEED), rel=1e-9)


SQUARE = ["G1 X50 F6000", "G1 Y50", "G1 X0", "G1 Y0"]


def test_square_corners_classic_jerk_vs_junction_deviation():
    # Classic jerk: at a right angle X drops from 100 to v and Y rises from 0 to v, v <= 10 mm/s jerk.
    cj = estimate(SQUARE, limits(junction_deviation=None))
    c = 10.0
    want = (trapezoid(50, 100, 1000, 10, c) + 2 * trapezoid(50, 100, 1000, c, c)
            + trapezoid(50, 100, 1000, c, MINIMUM_PLANNER_SPEED))
    assert cj.total_s == pytest.approx(want, rel=1e-12)
    # Junction deviation 0.013 mm: v² = a δ sin(θ/2) / (1 - sin(θ/2)) with θ = 90°; the junction
    # vector (-1, 1)/√2 keeps the 1000 mm/s² (each axis 707 < 3000).
    jd = estimate(SQUARE, limits())
    s = math.sqrt(0.5)
    j = math.sqrt(1000 * 0.013 * s / (1 - s))
    want = (trapezoid(50, 100, 1000, 0, j) + 2 * trapezoid(50, 100, 1000, j, j)
            + trapezoid(50, 100, 1000, j, MINIMUM_PLANNER_SPEED))
    assert jd.total_s == pytest.approx(want, rel=1e-12)
    assert jd.total_s > cj.total_s
    # A looser junction deviation is faster, and M205 J sets it from the file.
    assert estimate(["M205 J0.05", *SQUARE], limits()).total_s < jd.total_s


def test_collinear_moves_run_as_one():
    one = estimate(["G1 X100 F6000"], limits())
    split = estimate([f"G1 X{10 * k} F6000" for k in range(1, 11)], limits())
    assert split.total_s == pytest.approx(one.total_s, rel=1e-9)
    assert split.moves == 10


def test_lookahead_is_the_planner_buffer():
    # 100 collinear 1 mm moves at 1000 mm/s² toward 300 mm/s. A block that starts has 13 blocks behind
    # it in the plan (16-slot ring: 15 held, the freed slot not yet refilled), the last one ending at
    # rest, so it may end at most at v = sqrt(2 a 13 mm), about 161 mm/s: the moves cruise at v.
    lines = [f"G1 X{k} F18000" for k in range(1, 101)]
    small = estimate(lines, limits(min_segment_time=0.0)).total_s
    big = estimate(lines, limits(min_segment_time=0.0, block_buffer_size=256)).total_s
    assert big == pytest.approx(estimate(["G1 X100 F18000"], limits()).total_s, rel=1e-9)
    v = math.sqrt(2 * 1000 * 13)
    assert small == pytest.approx(100 / v + v / 1000, rel=0.01)


def test_slowdown_after_a_sync():
    # Marlin's SLOWDOWN: while 2..7 blocks are queued, a block shorter than the minimum segment time
    # (20 ms) is stretched to t + 2 (20 ms - t) / queued. 1 mm at 300 mm/s: t = 3.3 ms.
    lim = limits(acceleration=1e6, travel_acceleration=1e6, max_acceleration=(1e6,) * 4)
    lines = [f"G1 X{k} F18000" for k in range(1, 21)]
    t, m = 1 / 300, 0.02
    assert estimate(lines, lim).total_s == pytest.approx(20 * t + sum(2 * (m - t) / q for q in range(2, 8)), rel=1e-2)
    assert estimate(lines, limits(acceleration=1e6, travel_acceleration=1e6, max_acceleration=(1e6,) * 4,
                                  min_segment_time=0.0)).total_s == pytest.approx(20 * t, rel=1e-2)
    assert estimate(["M205 B0", *lines], lim).total_s == pytest.approx(20 * t, rel=1e-2)


def test_relative_and_absolute_e_and_g92_agree():
    absolute = ["M82", "G92 E0", "G1 X20 E1 F3000", "G1 Y20 E2", "G1 E1 F2400", "G1 X0 F6000",
                "G1 E2 F2400", "G1 Y0 E3 F3000"]
    relative = ["M83", "G1 X20 E1 F3000", "G1 Y20 E1", "G1 E-1 F2400", "G1 X0 F6000",
                "G1 E1 F2400", "G1 Y0 E1 F3000"]
    reset = ["M82", "G92 E0", "G1 X20 E1 F3000", "G1 Y20 E2", "G92 E0", "G1 E-1 F2400", "G1 X0 F6000",
             "G1 E0 F2400", "G1 Y0 E1 F3000"]
    times = [estimate(g, limits()) for g in (absolute, relative, reset)]
    assert times[0].total_s == pytest.approx(times[1].total_s, rel=1e-12)
    assert times[0].total_s == pytest.approx(times[2].total_s, rel=1e-12)
    assert [t.filament_mm for t in times] == pytest.approx([3.0, 3.0, 3.0])


def test_retract_uses_retract_acceleration():
    # An E-only move: its length is the filament, its acceleration M204 R.
    # Classic jerk starts it at the E jerk (5 mm/s); E's 25 mm/s limit caps the 50 mm/s asked.
    est = estimate(["M83", "M204 R500", "G1 E-5 F3000"], limits(junction_deviation=None))
    assert est.total_s == pytest.approx(trapezoid(5, 25, 500, 5, MINIMUM_PLANNER_SPEED), rel=1e-9)
    # M221 S200 doubles the filament the motor feeds (the file's E stays what it says).
    flow = estimate(["M83", "M204 R500", "M221 S200", "G1 E-5 F3000"], limits(junction_deviation=None))
    assert flow.total_s == pytest.approx(trapezoid(10, 25, 500, 5, MINIMUM_PLANNER_SPEED), rel=1e-9)
    assert flow.filament_mm == -5.0


def test_quarter_circle_arc():
    # G2, radius 10, at 10 mm/s with high acceleration: arc length / speed plus the two ramps v/a.
    lim = limits(acceleration=20000.0, travel_acceleration=20000.0, max_acceleration=(20000.0,) * 4)
    est = estimate(["G1 X10 Y0 F600", "G2 X20 Y-10 I0 J-10"], lim)
    before = estimate(["G1 X10 Y0 F600"], lim).total_s
    arc = 10 * math.pi / 2
    assert est.total_s - before == pytest.approx(arc / 10 + 10 / 20000, rel=1e-3)
    # The R form and a G3 back the other way take the same time (to a chord more or less).
    assert estimate(["G1 X10 Y0 F600", "G2 X20 Y-10 R10"], lim).total_s == pytest.approx(est.total_s, rel=1e-4)
    back = estimate(["G1 X20 Y-10 F600", "G3 X10 Y0 I-10 J0"], lim).total_s - estimate(["G1 X20 Y-10 F600"], lim).total_s
    assert back == pytest.approx(est.total_s - before, rel=1e-3)


def test_arcs_are_cut_as_the_firmware_cuts_them():
    """Marlin 2.1's plan_arc: a quarter turn of radius 2 mm in 18 segments (5° each: 72 a turn, none
    under 0.1 mm, 1 mm at most); Prusa's firmware (24 a turn, no minimum) in 6; a tiny arc of 0.05 mm
    in one segment under Marlin 2.1's minimum, in 24 a turn's share under Prusa's. Under classic jerk
    the finer cut goes round faster."""
    quarter = next(m for m in read_moves(["G1 X2 Y0 F3000", "G3 X0 Y2 I-2 J0"]) if m.is_arc)
    tiny = next(m for m in read_moves(["G1 X0.05 Y0 F3000", "G3 X0 Y0.05 I-0.05 J0"]) if m.is_arc)
    marlin, prusa = limits(), limits(arc_circle_segments=24, arc_min_segment=0.0)
    assert _arc_segments(quarter, marlin) == 18 and _arc_segments(quarter, prusa) == 6
    assert _arc_segments(tiny, marlin) == 1 and _arc_segments(tiny, prusa) == 6
    assert _arc_segments(quarter, limits(arc_max_segment=0.25)) == 18
    assert _arc_segments(quarter, limits(arc_circle_segments=4)) == 3          # 1 mm segments
    jerk = {"junction_deviation": None, "jerk": (8.0, 8.0, 0.4, 4.5)}
    ring = ["G1 X1 Y0 F4800"] + [f"G3 X{math.cos(a):.4f} Y{math.sin(a):.4f} I{-math.cos(a - 0.5):.4f} "
                                 f"J{-math.sin(a - 0.5):.4f}" for a in np.arange(0.5, 30.0, 0.5)]
    fine, coarse = (estimate(ring, limits(**jerk, arc_circle_segments=n, arc_min_segment=0.0)).total_s
                    for n in (72, 24))
    assert fine < 0.9 * coarse


def test_m220_scales_feedrates():
    lim = limits(acceleration=1e6, travel_acceleration=1e6, max_acceleration=(1e6,) * 4)
    full = estimate(["G1 X100 F600"], lim).total_s
    half = estimate(["M220 S50", "G1 X100 F600"], lim).total_s
    assert full == pytest.approx(10.0, rel=1e-4)
    assert half == pytest.approx(2 * full, rel=1e-4)
    # B saves the percentage, R restores it.
    assert estimate(["M220 B", "M220 S50", "M220 R", "G1 X100 F600"], lim).total_s == pytest.approx(full)


def test_machine_settings_from_the_file():
    g = ["M201 X500 Y500", "M203 X50", "M204 P800 T400", "G1 X100 F6000"]
    est = estimate(g, limits())
    assert est.total_s == pytest.approx(trapezoid(100, 50, 400, 0, MINIMUM_PLANNER_SPEED), rel=1e-9)
    # The caller's limits are left as they were.
    lim = limits()
    estimate(g, lim)
    assert lim.max_feedrate[0] == 300.0 and lim.travel_acceleration == 1000.0


def test_the_files_own_m205_chooses_jerk_or_junction_deviation(tmp_path):
    """``junction_from_file`` (no printer profile): PrusaSlicer's Marlin 2 file sets jerk (M205 X/Y) and
    no J, and is planned with classic jerk, as if the caller had said so; an M205 J after it, with
    junction deviation; a J once given stands (the file is a junction-deviation firmware's)."""
    g = slice_mesh(box_mesh((15, 15, 5)), tmp_path, "cube", "--fill-density", "20%")
    lines = g.read_text().splitlines(keepends=True)
    auto = MachineLimits(junction_from_file=True)
    assert any(ln.startswith("M205 X") for ln in lines) and not any(ln.startswith("M205 J") for ln in lines)
    assert estimate(lines, auto).total_s == estimate(lines, MachineLimits(junction_deviation=None)).total_s
    at = next(k for k, ln in enumerate(lines) if ln.startswith("M205 X")) + 1
    with_j = lines[:at] + ["M205 J0.02\n"] + lines[at:]
    jd = estimate(with_j, auto).total_s
    assert jd == estimate(lines, MachineLimits(junction_deviation=0.02)).total_s
    assert jd != estimate(lines, auto).total_s
    later = lines[:at - 1] + ["M205 J0.02\n"] + lines[at - 1:]          # J first, then X/Y: still J
    assert estimate(later, auto).total_s == jd
    # A file without M205 keeps the default (junction deviation), and a known firmware's kind stands.
    plain = [ln for ln in lines if not ln.startswith("M205")]
    assert estimate(plain, auto).total_s == estimate(plain, MachineLimits()).total_s
    assert estimate(lines, MachineLimits()).total_s == estimate(plain, MachineLimits()).total_s


def test_a_g10_with_tool_words_is_no_firmware_retract():
    """RepRapFirmware's ``G10 S200 P0`` (PrusaSlicer's ``; set temperature``) and G10 L offsets set a
    tool, not a retraction (postprocess takes a file with G10 as firmware-retracting); Marlin's G10 and
    G10 S1 retract."""
    lines = ["G10 S200 P0", "G10 P0 R150 S210", "G10 L2 P1 X0 Y0", "G10", "G10 S1", "G11"]
    assert [m.kind for m in read_moves(lines)] == ["G10", "G10", "G11"]
    assert [m.kind for m in read_move_batches(lines)] == ["G10", "G10", "G11"]


def test_reprapfirmware_feedrates_and_jerk_are_in_mm_per_min():
    """RepRapFirmware's M203 and M566 are in mm/min (PrusaSlicer writes ``M203 X2400 ; mm / min``);
    Marlin's M203 is in mm/s and Marlin ignores M566."""
    rrf = MachineLimits(reprapfirmware=True, junction_deviation=None)
    square = ["G1 X50 Y50 F18000", *SQUARE * 5]
    got = estimate(["M203 X3000 Y2400 Z720", "M566 X480 Y600 E150", *square], rrf).total_s
    marlin = estimate(["M203 X50 Y40 Z12", "M205 X8 Y10 E2.5", *square], MachineLimits(junction_deviation=None))
    assert got == marlin.total_s
    classic = MachineLimits(junction_deviation=None)
    assert estimate(["M566 X60 Y60", *square], classic).total_s == estimate(square, classic).total_s
    assert estimate(["M205 J0.2", *square], rrf).total_s == estimate(square, rrf).total_s   # no J in RRF



@pytest.mark.parametrize("bad, same", [
    ("G1 X10 F0", "G1 X10"), ("G1 X10 F-100", "G1 X10"), ("G1 X10 Fnan", "G1 X10"), ("G1 X10 FINF", "G1 X10"),
    ("G1 X10 E5 F0", "G1 X10 E5"), ("G2 X20 Y20 I5 J5 F0", "G2 X20 Y20 I5 J5"), ("F0", ""), ("G1 Xnan", ""),
    ("G1 X1E400 Y5", "G1 Y5"), ("G92 Enan", ""), ("G4 Sinf", "G4"), ("M204 S0", ""), ("M204 P-5 T0", ""),
    ("M220 S0", ""), ("M205 X-1", ""), ("M221 S-50", ""),
])
def test_words_marlin_would_not_run_on_are_left_out(bad, same):
    """A feedrate of 0 or less (Marlin takes F > 0 only), a number that is not finite (NAN, INF, beyond
    a float), an acceleration or feedrate percentage of 0 or less, a negative jerk or flow: the word
    is left out, a finite estimate, the one of the file without it (once an infinite or NaN total
    and a traceback)."""
    head = ["G28", "G90", "M83", "G1 X5 Y5 F600"]
    tail = ["G1 X20 Y20 F1200", "G1 X30 E1", "G1 X40 Y5"]
    for lim in (limits(), limits(junction_deviation=None)):
        got = estimate(head + [bad] + tail, lim)
        want = estimate(head + ([same] if same else []) + tail, lim)
        assert math.isfinite(got.total_s) and got.total_s == want.total_s and got.filament_mm == want.filament_mm

def test_dwell_stops_the_planner_and_adds_its_time():
    moves = ["G1 X50 F6000", "G1 X100"]
    plain = estimate(moves, limits()).total_s
    dwell = estimate([moves[0], ";LAYER:0", "G4 P500", ";LAYER:1", "G4 S2", moves[1]], limits())
    # Two 50 mm moves from rest to rest instead of one 100 mm move, plus 2.5 s.
    stop = trapezoid(50, 100, 1000, 0, MINIMUM_PLANNER_SPEED)
    assert dwell.total_s == pytest.approx(2 * stop + 2.5, rel=1e-9)
    assert dwell.total_s > plain + 2.5
    assert dwell.per_layer_s[0] == pytest.approx(0.5)
    assert dwell.per_layer_s[1] == pytest.approx(2.0 + stop)


def test_travel_seconds_per_layer():
    """Of each layer's seconds, those of the moves that lay no filament along a path (travels, retracts
    and primes) and of dwells; each move here from rest to rest (M400), so each takes its trapezoid."""
    g = [";LAYER:0", "G0 X50 F6000", "M400", "G1 Y50 E2 F3000", "M400", "G1 E0 F1200", "M400",
         ";LAYER:1", "G0 X0 Y0 Z5 F6000", "M400", "G1 E2 F1200", "M400", "G4 P250", "G1 X50 E4 F3000"]
    est = estimate(g, limits())
    end = MINIMUM_PLANNER_SPEED
    move, draw, retract = trapezoid(50, 100, 1000, 0, end), trapezoid(50, 50, 1000, 0, end), trapezoid(2, 20, 1000, 0, end)
    diagonal = math.hypot(50, 50, 5)              # Z's 5 mm/s cuts the travel to 5 x diagonal / 5 mm/s
    assert est.per_layer_travel_s[0] == pytest.approx(move + retract, rel=1e-9)
    assert est.per_layer_s[0] == pytest.approx(move + retract + draw, rel=1e-9)
    assert est.per_layer_travel_s[1] == pytest.approx(trapezoid(diagonal, diagonal, 1000, 0, end) + retract + 0.25, rel=1e-9)
    assert est.per_layer_s[1] == pytest.approx(est.per_layer_travel_s[1] + draw, rel=1e-9)


def test_started_at_a_point_as_after_a_move_there_and_m400():
    """Estimator.start_at: each layer's seconds as after ``G0`` to the point and ``M400``, but that move is
    not planned."""
    g = [";LAYER:0", "G1 X60 Y40 E2 F3000", "G1 X20 E4", ";LAYER:1", "G0 X30 Y30", "G1 Y45 E5"]
    moved = Estimator(limits())
    moved.feed(["G0 X10.5 Y20.25 Z0.3", "M400"] + g)
    moved = moved.result()
    est = Estimator(limits())
    est.start_at(10.5, 20.25, 0.3)
    est.feed(g)
    res = est.result()
    assert res.per_layer_s == moved.per_layer_s and res.per_layer_travel_s == moved.per_layer_travel_s
    assert res.moves == moved.moves - 1 and res.total_s == pytest.approx(sum(res.per_layer_s))
    assert estimate(g, limits()).per_layer_s[0] > res.per_layer_s[0] + 0.1     # from X0 Y0, farther
    est = Estimator(limits())
    est.start_at(10.5, 20.25, 0.3)
    est.feed(["G91", "G1 X1 Y-0.25 E1 F600", "G90"])          # relative to the point
    assert (est.reader.st.x, est.reader.st.y) == (11.5, 20.0)
    assert est.result().moves == 1 and est.plan.pos[:3] == (11.5, 20.0, 0.3)     # planned from the point


def test_per_layer_and_feature_times():
    g = [";LAYER:0", ";TYPE:WALL-OUTER", "G1 X50 F6000", ";TYPE:FILL", "G1 Y50",
         ";LAYER:1", "G1 X0", ";TYPE:WALL-OUTER", "G1 Y0"]
    est = estimate(g, limits())
    assert len(est.per_layer_s) == 2
    assert sum(est.per_layer_s) == pytest.approx(est.total_s)
    assert set(est.per_feature_s) == {"WALL-OUTER", "FILL"}
    assert est.per_feature_s["FILL"] == pytest.approx(est.per_layer_s[0] + est.per_layer_s[1] - est.per_feature_s["WALL-OUTER"])
    by = est.per_layer_feature_s
    assert set(by) == {"WALL-OUTER", "FILL"} and all(len(v) == 2 for v in by.values())
    assert by["FILL"][0] > 0 and by["FILL"][1] > 0 and by["WALL-OUTER"][0] > 0 and by["WALL-OUTER"][1] > 0
    assert_layer_features_add_up(est)


def assert_layer_features_add_up(est):
    """Each feature's per-layer seconds: summed over the features, the layer's; over the layers, no
    more than the feature's (time before the first layer has none)."""
    by = est.per_layer_feature_s
    n = len(est.per_layer_s)
    assert all(len(v) == n for v in by.values()) and set(by) <= set(est.per_feature_s)
    if by:
        assert np.sum(list(by.values()), axis=0) == pytest.approx(est.per_layer_s, rel=1e-12, abs=1e-12)
    for f, secs in by.items():
        assert sum(secs) <= est.per_feature_s[f] * (1 + 1e-12) + 1e-12


def test_streams_a_generator():
    def lines():
        for k in range(1, 20001):
            yield f"G1 X{(k % 2) * 10} Y{k * 0.01:.2f} F6000\n"

    est = estimate(lines(), limits())
    assert est.moves == 20000 and est.total_s > 20000 * 10 / 100


def test_memory_does_not_grow_with_the_file():
    def peak(n):
        tracemalloc.start()
        try:
            estimate(f"G1 X{(k % 2) * 10} Y{k * 0.001:.3f} E{k * 0.01:.2f} F6000\n" for k in range(1, n + 1))
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    small, large = peak(40_000), peak(200_000)
    assert large < 1.3 * small + 1e6, (small, large)


# ------------------------------------------------------------------ against a straightforward planner

def reference(lines, limits=None):
    """The estimate worked out block by block in plain Python from ``read_moves``: Marlin's reverse
    pass over the buffer every time a block starts, then its forward step (what slicer.estimate did
    before it used numpy, without its sliding-window minimum)."""
    lim = dataclasses.replace(limits) if limits is not None else MachineLimits()
    plan = _Reference(lim)
    backup, moves, filament, target_e = [], 0, 0.0, 0.0
    for m in read_moves(lines, _SETTINGS | _SYNC):
        if isinstance(m, Command):
            if m.code in _SYNC:
                plan.sync()
            else:
                _apply(lim, m, backup)
            continue
        flow, fr = lim.flow_percent * 0.01, m.f * lim.feedrate_percent / 6000.0
        if m.kind in ("G0", "G1"):
            moves += 1
            target_e += (m.e - m.e0) * flow
            plan.line(m.x, m.y, m.z, target_e, fr, m.layer, m.feature)
        elif m.kind in ("G2", "G3"):
            moves += 1
            e_prev = m.e0
            for x, y, z, e in flatten_arc(m, _arc_segments(m, lim)):
                target_e += (e - e_prev) * flow
                plan.line(x, y, z, target_e, fr, m.layer, m.feature)
                e_prev = e
        elif m.kind == "G4":
            plan.sync()
            plan.add_time(m.dwell, m.layer, m.feature)
        elif m.kind == "G28":
            plan.sync()
            plan.pos = (m.x, m.y, m.z, plan.pos[3])
        filament = m.e
    plan.sync()
    return Estimate(plan.total, plan.per_layer, plan.per_feature, moves, filament,
                    per_layer_travel_s=plan.per_travel + [0.0] * (len(plan.per_layer) - len(plan.per_travel)))


class _Reference:
    def __init__(self, lim):
        self.lim, self.window = lim, max(1, lim.block_buffer_size - 2)
        self.total, self.per_layer, self.per_feature, self.per_travel = 0.0, [], {}, []
        self.pos = (0.0, 0.0, 0.0, 0.0)
        self.sync()

    def sync(self):
        while getattr(self, "blocks", None):
            self.run_head()
        self.blocks, self.count, self.exit2 = [], 0, math.inf
        self.prev_unit = self.prev_speed = None
        self.prev_vn2 = self.prev_safe = 0.0

    def add_time(self, secs, layer, feature, lays=False):
        self.total += secs
        if layer >= 0:
            self.per_layer += [0.0] * (layer + 1 - len(self.per_layer))
            self.per_layer[layer] += secs
            if not lays:
                self.per_travel += [0.0] * (layer + 1 - len(self.per_travel))
                self.per_travel[layer] += secs
        self.per_feature[feature] = self.per_feature.get(feature, 0.0) + secs

    def line(self, x, y, z, e, fr, layer, feature):
        lim = self.lim
        d = [a - b for a, b in zip((x, y, z, e), self.pos)]
        if all(abs(v) * s < 6 for v, s in zip(d, lim.steps_per_mm)):
            return                                        # dropped: the distance joins the next block
        self.pos = (x, y, z, e)
        e_only = d[0] == d[1] == d[2] == 0.0
        length = abs(d[3]) if e_only else math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        inv = max(fr, lim.minimum_feedrate if d[3] else lim.min_travel_feedrate) / length
        queued = min(self.count, self.window)
        if 2 <= queued <= lim.block_buffer_size // 2 - 1 and 1.0 / inv < lim.min_segment_time:   # SLOWDOWN
            inv = 1.0 / (1.0 / inv + 2.0 * (lim.min_segment_time - 1.0 / inv) / queued)
        inv /= max(1.0, max(abs(v) / f for v, f in zip(d, lim.max_feedrate)) * inv)
        vn2 = (length * inv) ** 2
        accel = lim.acceleration if d[3] else lim.travel_acceleration
        if e_only:
            accel = lim.retract_acceleration
        else:
            accel /= max(1.0, max(abs(v) / a for v, a in zip(d, lim.max_acceleration)) * accel / length)
        start = not queued or self.prev_vn2 < 1e-12
        # Both kinds' view of the last block kept, for a file that switches (junction_from_file).
        n = math.sqrt(sum(v * v for v in d)) if d[3] else length
        unit, prev_unit, self.prev_unit = [v / n for v in d], self.prev_unit, [v / n for v in d]
        speed, vn = [v * inv for v in d], math.sqrt(vn2)
        safe = vn / max(1.0, max(abs(v) / j for v, j in zip(speed, lim.jerk)))
        prev, prev_safe, self.prev_speed, self.prev_safe = self.prev_speed, self.prev_safe, speed, safe
        if lim.junction_deviation is not None:
            prev = prev_unit
            if start:
                j2 = 0.0
            else:
                cos = -sum(a * b for a, b in zip(prev, unit))
                if cos > 0.999999:
                    j2 = MINIMUM_PLANNER_SPEED ** 2
                elif cos < -0.999999:
                    j2 = min(vn2, self.prev_vn2)
                else:
                    jv = [abs(a - b) for a, b in zip(unit, prev)]
                    ja = accel / max(1.0, max(v / a for v, a in zip(jv, lim.max_acceleration)) * accel
                                     / math.sqrt(sum(v * v for v in jv)))
                    sin_half = math.sqrt(0.5 * (1.0 - cos))
                    j2 = ja * lim.junction_deviation * sin_half / (1.0 - sin_half)
                    if length < 1.0 and cos < -0.7071067812:
                        j2 = min(j2, length * ja / max(math.acos(-cos), 0.033))
                    j2 = min(j2, vn2, self.prev_vn2)
        else:
            if start:
                j2 = safe * safe
            else:
                prev_vn = math.sqrt(self.prev_vn2)
                vmax, smaller = (vn, vn / prev_vn) if vn < prev_vn else (prev_vn, 1.0)
                factor = 1.0
                for v_exit, v_entry, j in zip(prev, speed, lim.jerk):
                    v_exit, v_entry = v_exit * smaller * factor, v_entry * factor
                    if v_exit > v_entry:
                        dv = v_exit - v_entry if (v_entry > 0.0 or v_exit < 0.0) else max(v_exit, -v_entry)
                    else:
                        dv = v_entry - v_exit if (v_entry < 0.0 or v_exit > 0.0) else max(-v_exit, v_entry)
                    if dv > j:
                        factor *= j / dv
                vmax *= factor
                if prev_safe > 0.99 * vmax and safe > 0.99 * vmax:
                    vmax = safe
                j2 = vmax * vmax
        self.prev_vn2 = vn2
        if len(self.blocks) >= self.window:
            self.run_head()
        self.blocks.append((length, accel, vn2, j2, layer, feature, d[3] != 0.0 and not e_only))
        self.count += 1

    def run_head(self):
        length, accel, vn2, j2, layer, feature, lays = self.blocks.pop(0)
        back = MINIMUM_PLANNER_SPEED ** 2                  # the plan's last block ends at this speed
        for bl, ba, _, bj, _, _, _ in reversed(self.blocks):   # Marlin's reverse pass
            back = min(bj, back + 2.0 * ba * bl)
        entry2 = min(self.exit2, j2, back + 2.0 * accel * length)
        self.exit2 = min(entry2 + 2.0 * accel * length, back)
        vn = math.sqrt(vn2)
        v0, v1 = min(math.sqrt(entry2), vn), min(math.sqrt(self.exit2), vn)
        cruise = length - (2 * vn2 - v0 * v0 - v1 * v1) / (2.0 * accel)
        if cruise >= 0.0:
            secs = (2.0 * vn - v0 - v1) / accel + cruise / vn
        else:
            secs = (2.0 * math.sqrt(max(v0 * v0, v1 * v1, accel * length + 0.5 * (v0 * v0 + v1 * v1))) - v0 - v1) / accel
        self.add_time(secs, layer, feature, lays)


def assert_same(ours, ref, rel=1e-11):
    assert ours.moves == ref.moves and ours.filament_mm == ref.filament_mm
    assert ours.total_s == pytest.approx(ref.total_s, rel=rel, abs=1e-9)
    assert ours.per_layer_s == pytest.approx(ref.per_layer_s, rel=rel, abs=1e-9)
    assert ours.per_layer_travel_s == pytest.approx(ref.per_layer_travel_s, rel=rel, abs=1e-9)
    assert list(ours.per_feature_s) == list(ref.per_feature_s)
    assert ours.per_feature_s == pytest.approx(ref.per_feature_s, rel=rel, abs=1e-9)


@st.composite
def programs(draw):
    """Short G-code programs: moves of all lengths (many under 6 steps), feedrates, retracts, layers
    and features, and now and then G92, M204/M205/M220/M221/M201/M203/M92, G4, G28, M400, G91/M83,
    arcs, and lines only read_moves reads (lower case, comments after a move, line numbers)."""
    x = y = 50.0
    e = 0.0
    out = [";LAYER:0"]
    for _ in range(draw(st.integers(1, 80))):
        k = draw(st.integers(0, 99))
        if k < 70:
            step = draw(st.sampled_from([0.0, 0.004, 0.03, 0.07, 0.2, 0.9, 3.0, 25.0]))
            x += step * draw(st.sampled_from([-1, 1]))
            y += draw(st.sampled_from([0.0, 0.004, 0.05, 0.5, 4.0, 20.0])) * draw(st.sampled_from([-1, 1]))
            words = [f"X{x:.3f}", f"Y{y:.3f}"]
            if draw(st.integers(0, 9)) == 0:
                words.append(f"Z{draw(st.sampled_from([0.2, 0.4, 0.6, 5.0]))}")
            if draw(st.booleans()):
                e += draw(st.sampled_from([0.0, 0.001, 0.02, 0.3, 2.0]))
                words.append(f"E{e:.5f}")
            if draw(st.integers(0, 4)) == 0:
                words.append(f"F{draw(st.sampled_from([300, 1200, 3000, 6000, 12000, 30000]))}")
            out.append(draw(st.sampled_from(["G1 ", "G0 ", "G1  "])) + " ".join(draw(st.permutations(words))))
        elif k < 74:
            e -= 0.8
            out.append(f"G1 E{e:.5f} F2100")
        elif k < 77:
            out.append(draw(st.sampled_from([";TYPE:FILL", ";TYPE:WALL-OUTER", ";TYPE:SKIN", "; a comment", ""])))
        elif k < 79:
            out.append(f";LAYER:{draw(st.integers(0, 5))}")
        elif k < 81:
            out.append("G92 E0")
            e = 0.0
        else:
            out.append(draw(st.sampled_from([
                "M204 S500", "M204 P1500 T4000 R800", "M205 X4 Y6 E2", "M205 J0.03", "M205 B5000", "M205 S20 T5",
                "M220 S50", "M220 S100", "M221 S90", "M203 X80 Y60", "M201 X800 Y500", "M92 X100 E400",
                "G4 P15", "G28 X", "M400", "M106 S255", "T0", f"G2 X{x + 2:.3f} Y{y:.3f} I1 J0 E{e + 0.1:.5f}",
                f"g1 x{x:.3f} y{y + 1:.3f}", f"G1 X{x + 0.5:.3f} ; a comment", f"N7 G1 X{x:.3f} Y{y - 1:.3f}*42",
                "G92 X10 Y10", "G91", "G90", "M83", "M82", "G1 X1e1", "G1 X0.123456789"])))
    return out


@pytest.mark.parametrize("limits", [limits(), limits(junction_deviation=None), MachineLimits(),
                                    MachineLimits(junction_deviation=None, block_buffer_size=8),
                                    limits(junction_from_file=True)],
                         ids=["jd", "classic", "marlin-jd", "classic-buffer-8", "from-file"])
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(program=programs())
def test_same_as_a_block_by_block_planner(limits, program):
    ours = estimate(program, limits)
    assert_same(ours, reference(program, limits))
    assert_layer_features_add_up(ours)


@settings(max_examples=40, deadline=None)
@given(program=programs(), chunk=st.integers(1, 40), batch=st.integers(1, 40))
def test_chunks_and_batches_change_nothing(program, chunk, batch):
    """Lines read and blocks planned a few at a time: the buffer's state crosses the boundaries."""
    whole = estimate(program, limits())
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(estimate_module, "CHUNK", chunk)
        mp.setattr(estimate_module, "BATCH", batch)
        assert_same(estimate(program, limits()), whole)


@settings(max_examples=40, deadline=None)
@given(program=programs(), cuts=st.lists(st.integers(0, 400), max_size=6))
def test_fed_in_parts_is_estimated_as_a_whole(program, cuts):
    """Estimator.feed a part of the lines at a time (the slicer feeds its body as it writes it): the
    same estimate as the whole file at once."""
    whole = estimate(program, limits())
    est = Estimator(limits())
    bounds = [0, *sorted(min(c, len(program)) for c in cuts), len(program)]
    for a, b in itertools.pairwise(bounds):
        est.feed(program[a:b])
    assert_same(est.result(), whole)


def _moves(items):
    """read_moves' items, or read_move_batches' with their batches taken apart, as comparable tuples
    (an arc's with its start: a batch's from the move before it, its first from ``start``)."""
    out = []
    for m in items:
        if isinstance(m, MoveBatch):
            arc = [0] * len(m.x) if m.arc is None else m.arc.tolist()
            ci = [0.0] * len(m.x) if m.i is None else m.i.tolist()
            cj = [0.0] * len(m.x) if m.j is None else m.j.tolist()
            prev = m.start
            for t in zip(m.x.tolist(), m.y.tolist(), m.z.tolist(), m.e.tolist(), m.f.tolist(), m.layer.tolist(),
                         m.feature.tolist(), arc, ci, cj):
                if t[7]:
                    out.append(("A", f"G{t[7]}", *prev, *t[:6], m.features[t[6]], t[8], t[9]))
                else:
                    out.append(("G", *t[:6], m.features[t[6]]))
                prev = t[:4]
        elif isinstance(m, Command):
            out.append((m.code, sorted(m.params.items())))
        elif m.kind in ("G0", "G1"):
            out.append(("G", m.x, m.y, m.z, m.e, m.f, m.layer, m.feature))
        elif m.kind in ("G2", "G3"):
            out.append(("A", m.kind, m.x0, m.y0, m.z0, m.e0, m.x, m.y, m.z, m.e, m.f, m.layer, m.feature, m.i, m.j))
        else:
            out.append(m[1:])
    return [tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in t) for t in out]   # NaN equal NaN


WORDS = ["X1", "X-2.5", "X+.5", "Y3.", "Y-0.0", "Z0.2", "E1.23456", "E-0.8", "E12345.6789", "E0.7", "E0.1", "F3000", "F1.5e3",
         "X1e3", "X12345678", "Y0.123456789", "Xinf", "X", "E.", "X1.2.3", "S255", "X5Y6", "x7", "X1_0",
         "I1.5", "J-2", "I0", "J0.000", "I", "J+.25", "R2", "R-1.5", "I2J1"]


@settings(max_examples=300, deadline=None)
@given(lines=st.lists(st.one_of(
    st.builds(lambda c, w, sep, end: c + sep + sep.join(w) + end,
              st.sampled_from(["G1", "G0", "G01", "g1", "G1", "G1", "G2", "G3", "G03", "G2"]),
              st.lists(st.sampled_from(WORDS), max_size=5), st.sampled_from([" ", "  ", "\t"]),
              st.sampled_from(["", " ", "\r", " ; note", " (a) X9"])),
    st.sampled_from(["G92 E0", "G92 E5 X1", "G92", "G91", "G90", "M82", "M83", "G20", "G21", "F600", "G28 Y",
                     "G4 S1", "M204 S100", "M106 S1", ";TYPE:FILL", ";LAYER:3", ";LAYER_CHANGE", ";WIDTH:0.4",
                     "  ;TYPE:SKIN", "", "N3 G1 X4*7", "G2 X5 Y5 I2 J0", "T1", "M400"])), max_size=40),
       newline=st.booleans(), chunk=st.integers(1, 9))
def test_batches_are_read_moves(lines, newline, chunk):
    """The numpy reader gives read_moves' moves to the bit, whatever the lines and the chunks; a
    number no printer takes (X12345678: beyond 100 m) is refused by both, at the same line."""
    if newline:
        lines = [line + "\n" for line in lines]
    assert (_moves_or_refusal(read_move_batches(lines, ("M204", "M400"), chunk))
            == _moves_or_refusal(read_moves(lines, ("M204", "M400"))))


def _moves_or_refusal(items):
    try:
        return _moves(items)
    except GcodeNumberError as exc:
        return str(exc)


@settings(max_examples=200, deadline=None)
@given(lines=st.lists(st.sampled_from(["G1 X1 Y2 E0.5", "G0 X3 F9000", "G1 X1.5 E1.25", ";TYPE:FILL", ";LAYER:2",
                                       "G92 E0", "M204 S800", "", "G2 X5 Y5 I2 J0 E2", "G1 X2 ; a note", "M400",
                                       "G1 Y7 E3\r", "G1 X4 E3.5\r\n"]), max_size=40),
       ending=st.sampled_from(["\n", "\r\n", "\r"]), last=st.booleans(), chunk=st.integers(1, 9),
       parts=st.lists(st.integers(0, 40), max_size=4))
def test_text_read_whole_is_its_lines_read(lines, ending, last, chunk, parts):
    """BatchReader.read_text (the slicer's body, estimated as it is written) reads what read gives for the
    text's lines as a file in text mode returns them (universal newlines), part after part."""
    text = ending.join(lines) + (ending if last and lines else "")
    cuts = sorted({min(c, len(lines)) for c in parts} | {0, len(lines)})
    pieces = [ending.join(lines[a:b]) + (ending if b < len(lines) or (last and lines) else "")
              for a, b in itertools.pairwise(cuts)]
    assert "".join(pieces) == text
    as_file = io.StringIO(text, newline=None).readlines()
    want = _moves(BatchReader(("M204", "M400"), chunk).read(as_file))
    whole = BatchReader(("M204", "M400"), chunk)
    assert _moves(item for piece in pieces for item in whole.read_text(piece)) == want


@settings(max_examples=200, deadline=None)
@given(lines=st.lists(st.sampled_from(["G1 X1 Y2 E0.5", "G0 X3 F9000", "G1 X1.5 E1.25", ";TYPE:FILL", ";LAYER:2",
                                       ";LAYER_CHANGE", "G4 S1", "G28 X", "G92 E0", "M204 S800", "", "; 215\u00b0C",
                                       "G2 X5 Y5 I2 J0 E2", "G1 X2 ; a note", "G1 Y7 E3\r", "G1 X4 E3.5\r\n"]),
                      max_size=40),
       ending=st.sampled_from(["\n", "\r\n", "\r"]), chunk=st.integers(1, 9), data=st.data())
def test_marks_are_the_layers_of_lines_put_in_before_them(lines, ending, chunk, data):
    """BatchReader.read_text's marks (the slicer's M73 marks, the estimate's layers): the moves of
    the text with a ``;LAYER:<n>`` line put in at each mark and its own layer lines hidden, part
    after part, any text (universal newlines, not ASCII)."""
    marks = sorted(set(data.draw(st.lists(st.integers(0, len(lines)), max_size=8))))
    parts = sorted(set(data.draw(st.lists(st.integers(0, len(lines)), max_size=3))) | {0, len(lines)})
    hidden = [";layer" + ln[6:] if ln.startswith(";LAYER") else ln for ln in lines]
    put_in = "".join((f";LAYER:{marks.index(i)}" + ending if i in marks else "") + hidden[i] + ending
                     for i in range(len(lines))) + (f";LAYER:{len(marks) - 1}" + ending if len(lines) in marks else "")
    want = _moves(BatchReader(("M204",), chunk).read_text(put_in))
    reader, got, count = BatchReader(("M204",), chunk), [], 0
    for a, b in itertools.pairwise(parts):
        piece = [ln + ending for ln in lines[a:b]]
        starts = [sum(map(len, piece[:i - a])) for i in marks if a <= i < b]
        got += reader.read_text("".join(piece), (), starts, count)
        count += len(starts)
    assert _moves(got) == want


@pytest.mark.parametrize("lines", [
    ["G1 X1 E0.7", "G1 X2 E0.1", "G1 X3 E0.2", "G1 X4 E0.3"],        # E axis += (E - axis) rounds off E
    ["G1 X1 E0.7", "G1 X2 E0.1", "G92 E0.7", "G1 X3 E0.1", "G1 X4 E0.2", "G92 E0", "G92 E0.3"],
    ["G91", "G1 X1 X2 Y1", "G1 X0.5 E1", "M82", "G1 E3", "G90", "G1 X5", "M83", "G1 E1 E2"],
    ["G20", "G1 X1 Y1 F10", "G21", "G1 X1", "G92 X10 Y-5 E2", "G1 X1 Y1 E2.5", "G28 X", "G1 X1 Y1"],
], ids=["e-rounding", "e-rounding-g92", "relative", "inches-offsets"])
@pytest.mark.parametrize("chunk", [1, 2, 3, 16384])
def test_batches_are_read_moves_in_corner_cases(lines, chunk):
    assert _moves(read_move_batches(lines, (), chunk)) == _moves(read_moves(lines))


@pytest.mark.parametrize("mode", ["junction-deviation", "classic-jerk"])
def test_same_as_a_block_by_block_planner_on_prusaslicer_gcode(tmp_path, monkeypatch, mode):
    gcode = slice_mesh(box_mesh((15, 15, 5)), tmp_path, "cube", "--fill-pattern", "gyroid", "--fill-density", "20%")
    lines = gcode.read_text().splitlines(keepends=True)
    lim = MachineLimits(junction_deviation=None) if mode == "classic-jerk" else None
    ref = reference(lines, lim)
    assert_same(estimate(lines, lim), ref)
    monkeypatch.setattr(estimate_module, "CHUNK", 777)
    monkeypatch.setattr(estimate_module, "BATCH", 333)
    assert_same(estimate(lines, lim), ref)


@pytest.fixture(scope="module")
def prusa_box(tmp_path_factory):
    folder = tmp_path_factory.mktemp("absurd")
    return slice_mesh(box_mesh((15, 15, 5)), folder, "box", "--fill-density", "20%")


@pytest.mark.parametrize("bad, words", [
    ("G1 E1e300 F100", "it feeds 1e+300 mm of filament in one move"),
    ("G4 P1e20", "a dwell of 1e+17 s is more than a day"),
    ("G1 X1e30 Y100", "X 1e+30 mm is beyond any printer"),
    ("G1 X123456.7 Y100", "X 123457 mm is beyond any printer"),          # a plain line: the numpy reader's
    ("G1 X90 F1e-300", "a feedrate of 1e-300 mm/min"),
    ("G2 X90 Y90 R1e300 E0.5", "the arc's radius R 1e+300 mm"),
])
def test_a_real_file_with_a_number_no_printer_takes_is_refused(prusa_box, tmp_path, capsys, bad, words):
    """PrusaSlicer's G-code with one damaged line in its middle layer: `foamslicer estimate` says
    which line and what it asks for, in one line, exit code 2, without numpy's overflow warnings
    (once: "RuntimeWarning: overflow" and an estimate of 300 digits, "1157407407407d 9h")."""
    import warnings

    from slicer.cli import main

    lines = prusa_box.read_text().splitlines()
    changes = [k for k, ln in enumerate(lines) if ln.startswith(";LAYER_CHANGE")]
    at = changes[len(changes) // 2] + 1
    lines.insert(at, bad)
    g = tmp_path / "damaged.gcode"
    g.write_text("\n".join(lines) + "\n")
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert main(["estimate", str(g)]) == 2
    assert not [w for w in seen if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in seen]
    out = capsys.readouterr()
    err = out.err.strip()
    assert out.out == "" and len(err.splitlines()) == 1, err
    assert f"foamslicer: error: {g}, line {at + 1}: '{bad}': {words}" in err, err   # the file named too


def test_arcs_are_planned_in_pieces(monkeypatch):
    """A batch of full circles (1,000 of 100 mm radius: 628,000 chords) is cut into chords and
    planned ARC_POINTS at a time: memory that of a piece (16,384 of them once took 5 GB), the same
    estimate as all at once."""
    lines = ["G28", "G1 X5 Y5 F6000", *(f"G2 X5 Y5 I100 J0 E{k + 1}" for k in range(1000)), "G1 X30 Y30"]
    tracemalloc.start()
    try:
        pieces = estimate(lines, limits())
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 150 << 20, peak
    assert estimate_module.ARC_POINTS == 1 << 17
    monkeypatch.setattr(estimate_module, "ARC_POINTS", 10 ** 9)
    assert_same(pieces, estimate(lines, limits()))
    monkeypatch.setattr(estimate_module, "ARC_POINTS", 1000)
    assert_same(pieces, estimate(lines, limits()))
