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


def test_homing_some_axes_keeps_the_others(tmp_path):
    """``G28 X Y`` (a park mid-file, Prusa's ``G28 W`` aside) homes X and Y only: Z stays where it was
    (it was taken as a full G28, and a resume after it would have declared Z0)."""
    path = write(tmp_path, "G28\nG1 X5 Y6 Z4.2 F600\nG28 X Y\nG1 X1\nG28 Z\nG1 Z2\nG28 W\n")
    assert (lambda s: (s.x, s.y, s.z))(state_at(path, 4)) == (1.0, 0.0, 4.2)
    assert (lambda s: (s.x, s.y, s.z))(state_at(path, 5)) == (1.0, 0.0, 0.0)
    assert (lambda s: (s.x, s.y, s.z))(state_at(path, 7)) == (0.0, 0.0, 0.0)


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


@pytest.mark.parametrize("data", [
    b"; foamslicer: foam = cone\r\nG28\r\nG1 X1 Y1 ; move\r\n",          # Windows line endings
    b"\xef\xbb\xbf; foamslicer: foam = cone\nG28\nG1 X1 Y1\n",            # a byte order mark
    b"; foamslicer: foam = cone\nM117 D\xfcse\rG28\nG1 X1 Y1",           # Latin-1, a lone CR, no last newline
])
def test_the_hash_is_the_files_bytes_hash(tmp_path, data):
    """The log's SHA-256 is ``sha256sum``'s: of the bytes, not of the lines as read (newlines
    translated, a byte order mark dropped)."""
    import hashlib

    path = tmp_path / "a.gcode"
    path.write_bytes(data)
    info = read_info(str(path))
    assert info.sha256 == hashlib.sha256(data).hexdigest()
    assert info.header == {"foam": "cone"}


def test_a_byte_order_mark_is_no_part_of_the_first_line(tmp_path):
    """Notepad's UTF-8 BOM: the header behind it is read, the command behind it goes out without it."""
    path = tmp_path / "bom.gcode"
    path.write_bytes(b"\xef\xbb\xbf; foamslicer: foam = cone\nG28\n")
    info = read_info(str(path))
    assert info.header == {"foam": "cone"} and info.commands == 1
    path.write_bytes(b"\xef\xbb\xbfG28\nG1 X1\n")
    assert list(iter_commands(str(path))) == [(1, "G28"), (2, "G1 X1")]
    assert read_info(str(path)).longest == 5


def test_state_at_reads_R_targets_and_waits_as_the_file_did(tmp_path):
    """``M109 R``/``M190 R`` set the target as ``S`` does (and wait for cooling too): the preamble
    heats to it and waits the same way; ``S`` wins over ``R`` as in Marlin; ``M104`` has no ``R``."""
    path = write(tmp_path, "\n".join([
        "M190 R60", "M104 S200", "M109 R215", "G28", "G1 Z0.2", "G1 X1 Y1 E1",
        "M109 S210", "M140 S55 R70", "M190 S50 R65", "M104 R100", "G1 X2 Y2 E2",
    ]) + "\n")
    st = state_at(path, 6)
    assert st.bed == 60.0 and st.hotend == {0: 215.0}
    pre = resume_preamble(st, "xy")
    assert pre[:4] == ["M140 S60", "M104 T0 S215", "M190 R60", "M109 T0 R215"]
    st = state_at(path, 11)
    assert st.bed == 50.0 and st.hotend == {0: 210.0}
    assert resume_preamble(st, "xy")[:4] == ["M140 S50", "M104 T0 S210", "M190 S50", "M109 T0 S210"]


def test_a_second_fan_is_not_the_part_fan(tmp_path):
    path = write(tmp_path, "\n".join([
        "M109 S215", "G28", "G1 Z0.2", "M106 S128", "M106 P1 S255", "G1 X1 Y1 E1",
        "M107 P2", "M106 P0 S200", "G1 X2 Y2 E2", "M107 P1", "M107",
    ]) + "\n")
    st = state_at(path, 6)
    assert st.fan == 128.0 and st.fans == {1: 255.0}
    pre = resume_preamble(st, "xy")
    assert pre[pre.index("M106 S128") + 1] == "M106 P1 S255"
    st = state_at(path, 9)
    assert st.fan == 200.0 and st.fans == {1: 255.0, 2: 0.0}
    assert "M107 P2" in resume_preamble(st, "none") and "M106 S200" in resume_preamble(st, "none")
    st = state_at(path, 11)
    assert st.fan == 0.0 and st.fans == {1: 0.0, 2: 0.0}
    pre = resume_preamble(st, "xy")
    assert "M107" in pre and not any(c.startswith("M106") for c in pre)


def test_the_preamble_restores_the_settings_a_reset_loses(tmp_path):
    """Accelerations, jerk, flow and linear advance the file set (each word as it last left it,
    flow per tool), and levelling it turned on, which a reset would put back to the firmware's:
    sent again, the levelling after the homing (which turns it off)."""
    path = write(tmp_path, "\n".join([
        "M201 X1000 Y1000", "M204 P800 T1250", "M205 X8 Y8", "G28", "G29", "M420 Z10",
        "M900 K0.05", "M221 S95", "M221 T1 S90", "G1 Z0.2 F600", "M204 P1000", "M221 S97",
        "G1 X1 Y1 E1", "M220 S110",
    ]) + "\n")
    st = state_at(path, 13)
    for home in ("xy", "all", "none"):
        pre = resume_preamble(st, home)
        for cmd in ("M201 X1000 Y1000", "M204 P1000 T1250", "M205 X8 Y8", "M900 K0.05",
                    "M221 S97", "M221 T1 S90"):
            assert pre.count(cmd) == 1, (home, cmd, pre)
        assert not any(c.startswith("M220") for c in pre)          # set after line 13
        level = pre.index("M420 S1 Z10")
        assert level < pre.index("G1 X1 Y1 F3000")
        if home != "none":
            assert level > max(i for i, c in enumerate(pre) if c.startswith("G28"))
    off = write(tmp_path, "G28\nG29\nM420 S0\nG1 X1 Y1 E1\n", name="off.gcode")
    assert not any(c.startswith("M420") for c in resume_preamble(state_at(off, 4), "xy"))
    plain = resume_preamble(MachineState(x=1, y=1, z=1, hotend={0: 200}), "xy")
    assert not any(c.split()[0] in ("M201", "M204", "M205", "M220", "M221", "M420", "M900")
                   for c in plain)
