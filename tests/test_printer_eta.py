"""Time left in a print (printer.eta) on a real G-code file, as a printer taking it at its own pace
would confirm its lines: a slow first layer of long lines, foam-like layers of many short moves and a
slow solid top, with minutes of heating before the first layer."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from printer.eta import MIN_MEASURED_S, Eta
from printer.gcodeinfo import read_info
from printer.job import Progress
from slicer.remaining import timeline_by_line

HEAT_S = 180.0


def _write(path) -> None:
    out = ["M201 X1000 Y1000 Z200 E5000", "M204 P1000 T1000", "M190 S60", "M109 S210", "G28", "G92 E0",
           "G1 Z0.2 F600"]
    e = 0.0

    def line(x, y, f):
        nonlocal e
        e += 0.05
        out.append(f"G1 X{x:.3f} Y{y:.3f} E{e:.5f} F{f}")

    for layer in range(14):
        out += [";LAYER_CHANGE", f";Z:{0.2 * (layer + 1):.1f}", f"G1 Z{0.2 * (layer + 1):.1f} F600"]
        if layer == 0 or layer >= 12:           # long lines, slow: 20 mm/s on the first layer
            for k in range(40):
                line(10.0 + 60.0 * (k % 2), 10.0 + k, 1200 if layer == 0 else 2400)
        else:                                    # foam: short zigzags
            for k in range(1500):
                ang = 2 * math.pi * k / 1500
                line(40 + 25 * math.cos(ang) + 0.6 * (k % 2), 40 + 25 * math.sin(ang), 3600)
    out += ["M104 S0", "M140 S0", "M84"]
    path.write_text("\n".join(out) + "\n")


@pytest.fixture(scope="module")
def part(tmp_path_factory):
    """(path, its info, the estimate's seconds at the start of every line: the printer's own clock)"""
    path = tmp_path_factory.mktemp("eta") / "part.gcode"
    _write(path)
    info = read_info(str(path))
    total, lines, elapsed = timeline_by_line(path.read_text().split("\n")[:-1], every=1)
    assert len(lines) == info.lines + 1 and elapsed[-1] == total
    return path, info, total, elapsed


def _at(elapsed, t_print):
    """The last file line the printer has finished t_print seconds into its printing."""
    return max(1, int(np.searchsorted(elapsed, t_print, side="right")) - 1)


@pytest.mark.parametrize("points", [50_000, 2_000])
@pytest.mark.parametrize("pace", [1.0, 1.3, 0.8])
def test_time_left_follows_the_estimate_at_the_printers_pace(part, pace, points, monkeypatch):
    """Heating first, then printing at ``pace`` times the estimate: once a minute of the estimate has
    printed, the time left is within 3% of the truth, with the elapsed time kept at every line or
    (``points``) at every 8th; the share of commands left would be far off (the foam's short moves
    are most of the commands and a fraction of the time)."""
    from printer import eta as eta_module

    monkeypatch.setattr(eta_module, "MAX_POINTS", points)
    path, info, total, elapsed = part
    eta = Eta.for_file(info)
    first_layer = elapsed[info.layer_lines[0] - 1]
    commands = np.array(info_lines(path))
    worst_ours = worst_commands = 0.0
    for share in np.linspace(0.0, 0.95, 60):
        ln = _at(elapsed, first_layer + share * (total - first_layer))
        t_print = elapsed[ln]                         # line ln just done
        now = HEAT_S + pace * t_print                 # the wall clock: heating, then printing at pace
        got = eta.left(now, ln)
        truth = pace * (total - t_print)
        if t_print - first_layer > 2 * MIN_MEASURED_S:
            worst_ours = max(worst_ours, abs(got - truth) / truth)
            commands_left = np.count_nonzero(commands > ln) / info.commands
            worst_commands = max(worst_commands, abs(commands_left * pace * total - truth) / truth)
        elif t_print - first_layer < MIN_MEASURED_S * 0.5 and points == 50_000:
            assert got == pytest.approx(total - t_print, rel=1e-6)           # the estimate alone
    assert worst_ours < 0.03
    assert worst_commands > 0.3


def info_lines(path):
    from printer.gcodeinfo import iter_commands
    return [no for no, _ in iter_commands(str(path))]


def test_the_slicers_stated_total_scales_it_until_the_printer_has_shown_its_pace(part):
    path, info, total, elapsed = part
    eta = Eta.for_file(dataclasses.replace(info, estimate_s=1.5 * total))
    assert eta.left(0.0, 1) == pytest.approx(1.5 * (total - elapsed[1]), rel=0.01)
    wild = Eta.for_file(dataclasses.replace(info, estimate_s=100 * total))        # clamped to 2x
    assert wild.left(0.0, 1) == pytest.approx(2.0 * (total - elapsed[1]), rel=0.01)


def test_a_pause_does_not_count_as_slow_printing(part):
    """Ten minutes paused mid-print: the pace is measured afresh after it, so the time left stays the
    estimate's (at pace 1) instead of doubling."""
    path, info, total, elapsed = part
    eta = Eta.for_file(info)
    first = elapsed[info.layer_lines[0] - 1]
    t = first
    for share in np.linspace(0.0, 0.4, 20):
        t = first + share * (total - first)
        eta.left(HEAT_S + t, _at(elapsed, t))
    eta.hold()
    pause = 600.0
    for share in np.linspace(0.4, 0.8, 20):
        t = first + share * (total - first)
        ln = _at(elapsed, t)
        got = eta.left(HEAT_S + pause + t, ln)
        assert got == pytest.approx(total - elapsed[ln], rel=0.03)


@pytest.mark.parametrize("told", [True, False])
def test_a_wait_mid_print_does_not_count_as_slow_printing(part, told):
    """A filament change (M600) or a reheat (M109) mid-print: ten minutes on one command, which the
    estimate counts as nothing. Told that the printer was busy, the time left stays the estimate's
    (at pace 1) while it waits and after; untold, the ten minutes look like slow printing."""
    path, info, total, elapsed = part
    eta = Eta.for_file(info)
    first = elapsed[info.layer_lines[0] - 1]
    wait, worst = 600.0, 0.0
    for share in np.linspace(0.0, 0.8, 41):
        t = first + share * (total - first)
        ln = _at(elapsed, t)
        now = HEAT_S + t + (wait if share > 0.4 else 0.0)
        if told and share == pytest.approx(0.4):      # the wait: busy from here for ten minutes
            eta.busy(now, True)
            for k in range(1, 11):                     # the display refreshes during it
                mid = eta.left(now + 60 * k, ln)
                assert mid == pytest.approx(total - elapsed[ln], rel=0.03)
            eta.busy(now + wait, False)
        got = eta.left(now, ln)
        if share > 0.4:
            worst = max(worst, abs(got - (total - elapsed[ln])) / (total - elapsed[ln]))
    assert (worst < 0.03) == told, worst


def test_a_resumed_job_measures_its_pace_from_where_it_starts(part):
    path, info, total, elapsed = part
    start = info.layer_lines[7] + 20
    eta = Eta.for_file(info, start_line=start)
    assert eta.left(0.0, start) == pytest.approx(total - elapsed[start], rel=0.01)
    t0 = elapsed[start]
    for share in np.linspace(0.0, 0.9, 30):            # 5 minutes of re-heating, then at pace 1.2
        t = t0 + share * (total - t0)
        ln = _at(elapsed, t)
        got = eta.left(300.0 + 1.2 * (t - t0), ln)
        if t - t0 > 2 * MIN_MEASURED_S:               # (measured from the first sample past the start)
            assert got == pytest.approx(1.2 * (total - elapsed[ln]), rel=0.03)


def test_the_progress_bar_shows_the_share_of_the_time():
    p = Progress(job_id=1, state="printing", confirmed=900, total=1000, file_line=950, layer=3, layers=12,
                 elapsed_s=60, eta_s=100, printed=0.25)
    assert p.percent == 25.0
    assert Progress(job_id=1, state="printing", confirmed=900, total=1000, file_line=950, layer=3, layers=12,
                    elapsed_s=60, eta_s=None).percent == 90.0


def test_the_share_done_never_reads_below_nothing(tmp_path):
    """A file sliced by foamslicer has nothing to print before its first layer (the estimate's time
    there is its total less its layers', 0 but for rounding): the share done at its first lines is
    0, not a hair below (the bar read -0.0%), and it only grows from there up to 1."""
    from slicer import mesh, profiles
    from slicer.slicejob import Slicer, SliceSettings

    printer = profiles.load_printer("generic-marlin")
    part = mesh.place_on_bed(mesh.box_mesh((12, 12, 1)), printer.bed_size)
    path = tmp_path / "box.gcode"
    Slicer(part, printer, profiles.load_material("pla"), SliceSettings(), None, quiet=True).write(str(path))
    info = read_info(str(path))
    eta = Eta.for_file(info, 0)
    shares = np.array([eta.printed(line) for line in range(info.lines + 1)])
    assert shares[0] == 0.0 and not np.signbit(shares[0]) and f"{100 * shares[0]:5.1f}" == "  0.0"
    assert np.all(np.diff(shares) >= 0) and shares.min() >= 0.0 and shares[-1] == 1.0
