"""G-code facts (header, estimate, layers) and the state a resume restores."""

from __future__ import annotations

import pytest

from printer.gcodeinfo import (
    MachineState,
    iter_commands,
    read_info,
    resume_preamble,
    state_at,
)
from slicer.durations import parse_duration
from slicer.errors import UserError


def write(tmp_path, text, name="a.gcode"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_foamslicer_header_prusa_estimate_and_cura_layers(tmp_path):
    path = write(tmp_path, "\n".join([
        "; foamslicer: foam = cone",
        "; foamslicer: mu = 0.6",
        "; foamslicer: density range = 0.1..0.4",
        ";LAYER:0", "G1 Z0.2", "G1 X1 E1 ; first",
        ";LAYER:1", "G1 Z0.4", "", "G1 X2 E2",
        "; estimated printing time (normal mode) = 1h 2m 3s",
    ]) + "\n")
    info = read_info(path)
    assert info.header == {"foam": "cone", "mu": "0.6", "density range": "0.1..0.4"}
    assert info.estimate_s == 3723.0
    assert info.commands == 4 and info.layer_count == 2
    assert info.layer_at(1) == 0 and info.layer_at(5) == 1 and info.layer_at(10) == 2
    assert len(info.sha256) == 64


def test_prusa_layers_and_cura_time(tmp_path):
    path = write(tmp_path, ";TIME:125\n;LAYER_CHANGE\n;Z:0.2\nG1 X1\n;LAYER_CHANGE\n;Z:0.4\nG1 X2\n")
    info = read_info(path)
    assert info.estimate_s == 125.0 and info.layer_count == 2


def test_parse_duration():
    assert parse_duration("1d 2h 3m 4s") == 93784.0
    assert parse_duration("45s") == 45.0
    assert parse_duration("soon") is None


def test_iter_commands_skips_comments_and_blanks(tmp_path):
    path = write(tmp_path, "; c\n\nG28 ; home\nN5 G1 X1*99\n  M104 S200\n")
    assert list(iter_commands(path)) == [(3, "G28"), (4, "G1 X1"), (5, "M104 S200")]
    assert list(iter_commands(path, after_line=3)) == [(4, "G1 X1"), (5, "M104 S200")]


def test_missing_file_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="not found"):
        read_info(str(tmp_path / "nope.gcode"))


def test_state_at_follows_modes_temperatures_and_e(tmp_path):
    path = write(tmp_path, "\n".join([
        "M140 S60", "M104 S210", "M190 S60", "M109 S210", "G21", "G90", "M82", "G28",
        "G92 E0", "G1 Z0.3 F600", "G1 X10 Y20 E1.5 F1800", "M106 S128",
        "G1 X12 Y22 E2.25", "G92 E0", "G1 X13 E0.5", "M83", "G1 X14 E0.2",
    ]) + "\n")
    st = state_at(path, 15)
    assert (st.x, st.y, st.z, st.e) == (13.0, 22.0, 0.3, 0.5)
    assert st.hotend == {0: 210.0} and st.bed == 60.0 and st.fan == 128.0
    assert st.feedrate == 1800.0 and st.e_absolute and st.absolute
    st2 = state_at(path, 17)
    assert not st2.e_absolute and st2.e == pytest.approx(0.7)


def test_resume_preamble_per_homing_mode():
    st = MachineState(x=10, y=20, z=1.2, e=33.5, feedrate=1800, hotend={0: 210}, bed=60, fan=255)
    xy = resume_preamble(st, "xy")
    assert xy[:4] == ["M140 S60", "M104 T0 S210", "M190 S60", "M109 T0 S210"]
    # declare Z, lift, home X Y only: the nozzle never goes down into the print
    i = xy.index("G92 Z1.2")
    assert xy[i + 1] == "G1 Z3.2 F600" and xy[i + 2] == "G28 X Y"
    assert xy[-4:] == ["M106 S255", "G1 F1800", "M82", "G92 E33.5"]
    assert "G1 X10 Y20 F3000" in xy and xy.index("G1 Z1.2 F600") > xy.index("G1 X10 Y20 F3000")
    assert "G28" in resume_preamble(st, "all") and not any(
        c.startswith(("G28", "G92 Z")) for c in resume_preamble(st, "none"))
    with pytest.raises(UserError, match="resume homing"):
        resume_preamble(st, "z")
