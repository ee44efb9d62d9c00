"""Printer and material profiles: every bundled one loads; mistakes are one-line errors."""

import re

import pytest

from slicer import profiles
from slicer.cli import main
from slicer.errors import UserError


def test_bundled_profiles_load():
    printers = profiles.available("printers")
    assert {"generic-marlin", "prusa-mk3s", "creality-ender3", "ultimaker2plus"} <= set(printers)
    for name in printers:
        p = profiles.load_printer(name)
        assert p.firmware == "marlin2" and len(p.bed_size) == 3
    assert profiles.load_printer("ultimaker2plus").filament_diameter == 2.85
    for name in profiles.available("materials"):
        assert 0 < profiles.load_material(name).min_wall_slope < 90
    assert profiles.theta_star(profiles.load_printer("prusa-mk3s"), profiles.load_material("ninjaflex85a")) == 55


@pytest.mark.parametrize("text, message", [
    ('name = "x"\n', "missing key"),
    ('name = "x"\nfirmware = "marlin2"\nbed_size = [1, 2]\nnozzle_diameter = 0.4\nfilament_diameter = 1.75\n'
     'min_wall_slope = 45\n', r"three numbers \[x, y, z\] between 1 and 10000 mm"),
    ('name = "x"\nfirmware = "klipper"\nbed_size = [1, 2, 3]\nnozzle_diameter = 0.4\nfilament_diameter = 1.75\n'
     'min_wall_slope = 45\n', "not supported"),
    ('name = "x"\nfirmware = "marlin2"\nbed_size = [1, 2, 3]\nnozzle_diameter = -1\nfilament_diameter = 1.75\n'
     'min_wall_slope = 45\n', "a number between 0.05 and 3 mm"),
    ('name = "x"\nfirmware = "marlin2"\nbed_size = [1, 2, 3]\nnozzle_diameter = 0.4\nfilament_diameter = 1.75\n'
     'min_wall_slope = 95\nextra = 1\n', "unknown key"),
    ('name = "x"\nfirmware = "marlin2"\nbed_size = [1, 2, 3]\nnozzle_diameter = 0.4\nfilament_diameter = 1.75\n'
     'min_wall_slope = 45\nperimeter_acceleration = -800\n', r"a number: 0 \(print_acceleration\) or between 1 and 100000"),
    ("name = [", "not valid TOML"),
])
def test_bad_printer_profiles(tmp_path, text, message):
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(UserError, match=message) as err:
        profiles.load_printer(str(path))
    assert "p.toml" in str(err.value) and "\n" not in str(err.value)


GOOD = ('name = "x"\nfirmware = "marlin2"\nbed_size = [220, 220, 250]\nnozzle_diameter = 0.4\n'
        'filament_diameter = 1.75\nmin_wall_slope = 45\n')


@pytest.mark.parametrize("line, message", [
    ("first_layer_speed = 1e-9", "'first_layer_speed' = 1e-09 must be a number between 1 and 1000"),
    ("travel_speed = 1e9", "'travel_speed' = 1000000000.0 must be a number between 1 and 1000"),
    ("z_speed = 0.01", "'z_speed' = 0.01 must be a number between 0.1 and 1000"),
    ("z_hop = 50", "'z_hop' = 50 must be a number between 0 and 10 mm"),
    ("retract_length = 500", "between 0 and 50 mm"),
])
def test_printer_values_no_printer_takes_are_refused(tmp_path, line, message):
    """Values a printer cannot be given (a first-layer speed of 1e-9 mm/s wrote an infinite estimate
    and a traceback; 1e9 mm/s, F60000000000), refused with the file, the key and the range."""
    path = tmp_path / "p.toml"
    path.write_text(GOOD.replace('filament_diameter = 1.75\n', 'filament_diameter = 1.75\n' + line + "\n"))
    with pytest.raises(UserError, match=message.replace("(", r"\(").replace(")", r"\)")) as err:
        profiles.load_printer(str(path))
    assert "p.toml" in str(err.value) and "\n" not in str(err.value)


def test_a_name_of_several_lines_is_refused(tmp_path):
    """A profile's name goes into the header's comments: a newline in it would put a live line
    (G28) into the G-code."""
    for kind, text, load in (("printer", GOOD, profiles.load_printer),
                             ("material", 'name = "x"\ndensity = 1.24\nmin_wall_slope = 45\n', profiles.load_material)):
        path = tmp_path / f"{kind}.toml"
        path.write_text(text.replace('name = "x"', 'name = "Evil\\nG28 ; injected"'))
        with pytest.raises(UserError, match="must be one line of text"):
            load(str(path))
        path.write_text(text)
        assert load(str(path)).name == "x"


def test_unknown_profile_lists_the_bundled_ones():
    with pytest.raises(UserError, match="prusa-mk3s"):
        profiles.load_printer("prusa-mk9")


def test_material_theta_star_reaches_the_foam(capsys):
    # NinjaFlex needs walls of 55 deg: a theta of 45 is then refused, 60 accepted, and with none given
    # the slope is the material's 55 (the default 45 where the profiles allow it).
    assert main(["foam", "check", "--z", "1", "--material", "ninjaflex85a", "--theta", "45"]) == 2
    assert "theta* = 55.0" in capsys.readouterr().err
    assert main(["foam", "check", "--z", "1", "--material", "ninjaflex85a", "--theta", "60"]) == 0
    assert '"theta": 60.0' in capsys.readouterr().out
    for argv, theta in ((["--material", "ninjaflex85a"], 55.0), (["--theta-star", "50"], 50.0),
                        (["--foam-param", "theta-star=52"], 52.0), (["--material", "ninjaflex85a", "--mu", "0.5"], 55.0),
                        (["--material", "pla"], 45.0), ([], 45.0)):
        assert main(["foam", "check", "--z", "1", *argv]) == 0
        assert f'"theta": {theta}' in capsys.readouterr().out, argv


@pytest.mark.parametrize("line, message", [("min_layer_time = -1", "between 0 and 600 seconds"),
                                           ("min_print_speed = 0", "between 1 and 1000")])
def test_bad_cooling_keys_of_a_material(tmp_path, line, message):
    path = tmp_path / "m.toml"
    path.write_text(f'name = "x"\ndensity = 1.2\nmin_wall_slope = 45\n{line}\n')
    with pytest.raises(UserError, match=message) as err:
        profiles.load_material(str(path))
    assert "m.toml" in str(err.value) and "min_" in str(err.value)


@pytest.mark.parametrize("name", ["generic-marlin", "creality-ender3", "ultimaker2plus"])
def test_a_profiles_m204_asks_no_more_than_its_own_m201(tmp_path, capsys, name):
    """The Ender-3 wrote M201 X500 Y500 and then M204 T1000, a travel acceleration the firmware holds
    to 500 anyway; its stock firmware (Marlin's Creality/Ender-3 example) and Cura's Creality profiles
    say T500. No bundled profile's M204 asks more than its M201 X and Y, but the MK3S's, which copies
    PrusaSlicer's 0.20mm QUALITY @MK3 (M204 P1250 T1250 over M201 1000, documented there)."""
    import re

    from slicer import mesh

    stl, out = tmp_path / "c.stl", tmp_path / "c.gcode"
    mesh.write_stl(str(stl), mesh.box_mesh((10, 10, 1)))
    assert main(["slice", str(stl), "--printer", name, "--foam", "none", "-q", "-o", str(out)]) == 0
    text = out.read_text()
    m201 = {k: float(v) for k, v in re.findall(r"([XYZE])([0-9.]+)", re.search(r"^M201 .*$", text, re.M)[0])}
    m204 = {k: float(v) for k, v in re.findall(r"([PRT])([0-9.]+)", re.search(r"^M204 .*$", text, re.M)[0])}
    assert max(m204["P"], m204["T"]) <= min(m201["X"], m201["Y"])


MATERIAL = 'name = "x"\ndensity = 1.24\nmin_wall_slope = 45\n'


@pytest.mark.parametrize("line, message", [
    ("nozzle_temperature = 0", "'nozzle_temperature' = 0 must be a number between 150 and 450 degrees C"),
    ("nozzle_temperature = 149", "between 150 and 450"),
    ("nozzle_temperature = 451", "between 150 and 450"),
    ("first_layer_nozzle_temperature = 100", "0 (as nozzle_temperature) or between 150 and 450"),
])
def test_a_nozzle_too_cold_to_print_is_refused(tmp_path, line, message):
    """``nozzle_temperature = 0`` (by analogy with the first layer's 0, "as nozzle_temperature") switched
    the heater off after the first layer: M104 S0, and the rest printed cold."""
    path = tmp_path / "m.toml"
    path.write_text(MATERIAL + line + "\n")
    with pytest.raises(UserError, match=re.escape(message)) as err:
        profiles.load_material(str(path))
    assert "m.toml" in str(err.value) and "\n" not in str(err.value)


def test_printing_temperatures_at_the_ends_of_their_ranges_load(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text(MATERIAL + "nozzle_temperature = 150\nfirst_layer_nozzle_temperature = 0\n"
                    "bed_temperature = 0\nfirst_layer_bed_temperature = 0\n")
    m = profiles.load_material(str(path))
    assert (m.first_layer_nozzle, m.first_layer_bed) == (150, 0)            # 0: as the others; no heated bed
    path.write_text(MATERIAL + "nozzle_temperature = 450\nfirst_layer_nozzle_temperature = 150\n")
    assert profiles.load_material(str(path)).first_layer_nozzle == 150


@pytest.mark.parametrize("line, message", [
    ("max_feedrate = [1e308, 1e308, 1e308, 1e308]", "between 0.1 and 10000 (mm/s)"),
    ("max_feedrate = [300, 300, 0.001, 25]", "between 0.1 and 10000 (mm/s)"),
    ("max_acceleration = [1e-9, 1e-9, 100, 10000]", "between 1 and 100000 (mm/s^2)"),
    ("max_acceleration = [3000, 3000, 100, 1e9]", "between 1 and 100000 (mm/s^2)"),
    ("print_acceleration = 1e308", "'print_acceleration' = 1e+308 must be a number between 1 and 100000"),
    ("retract_acceleration = 0", "between 1 and 100000"),
    ("travel_acceleration = 0.5", "between 1 and 100000"),
    ("infill_acceleration = 0.5", "0 (print_acceleration) or between 1 and 100000"),
    ("first_layer_acceleration = 200000", "0 (print_acceleration) or between 1 and 100000"),
    ("jerk = [10, 10, 0.3, 5000]", "between 0 and 1000 (mm/s)"),
    ("junction_deviation = 1e308", "0 (classic jerk) or between 0.01 and 0.3 mm"),
    ("junction_deviation = 0.005", "0 (classic jerk) or between 0.01 and 0.3 mm"),
    ("arc_segments_per_circle = 1000000000000", "an integer between 0 and 360"),
    ("arc_segments_per_circle = 361", "an integer between 0 and 360"),
    ("arc_max_segment = 0.0001", "'arc_max_segment' = 0.0001 must be a number between 0.01 and 10"),
    ("arc_max_segment = 0", "between 0.01 and 10"),
    ("arc_min_segment = 1e-12", "0 (none) or between 0.01 and 10"),
])
def test_machine_limits_no_firmware_is_set_to_are_refused(tmp_path, line, message):
    """Machine limits went to M201/M203/M204/M205 unbounded (M203 X1e+308 and an overflow warning;
    a Z of 0.001 mm/s wrote F0 and a 6-hour estimate of a 2 mm cube), and arcs cut into 1e12
    segments a circle hung the slice and the estimate."""
    path = tmp_path / "p.toml"
    path.write_text(GOOD + line + "\n")
    with pytest.raises(UserError, match=re.escape(message)) as err:
        profiles.load_printer(str(path))
    assert "p.toml" in str(err.value) and line.split()[0] in str(err.value) and "\n" not in str(err.value)


def test_machine_limits_at_the_ends_of_their_ranges_load(tmp_path):
    path = tmp_path / "p.toml"
    for lines in ("max_feedrate = [10000, 10000, 0.1, 0.1]\nmax_acceleration = [1, 1, 100000, 100000]\n"
                  "print_acceleration = 1\nretract_acceleration = 100000\ntravel_acceleration = 100000\n"
                  "perimeter_acceleration = 0\ninfill_acceleration = 1\njerk = [0, 0, 0, 1000]\n"
                  "junction_deviation = 0.3\narc_max_segment = 0.01\narc_min_segment = 0\n"
                  "arc_segments_per_circle = 360\n",
                  "junction_deviation = 0.01\narc_max_segment = 10\narc_min_segment = 10\narc_segments_per_circle = 0\n",
                  "junction_deviation = 0\narc_min_segment = 0.01\n"):
        path.write_text(GOOD + lines)
        profiles.load_printer(str(path))


@pytest.mark.parametrize("template", ["G1 X{bed_x:.1f}", "G1 X{bed_x!r}", "G1 X{bed_x:{bed_y}}", "G1 X{bed_x!z}",
                                      "G1 X{bed_x:d}"])
def test_a_template_with_a_format_spec_is_refused_on_load(tmp_path, template):
    """Placeholders are names only: ``{bed_x:.1f}`` passed the check and failed at slice time with a
    traceback (the values are text), ``{bed_x!r}`` wrote G1 X'220'."""
    path = tmp_path / "p.toml"
    path.write_text(GOOD + f'end_gcode = "{template}"\n')
    with pytest.raises(UserError) as err:
        profiles.load_printer(str(path))
    msg = str(err.value)
    assert "p.toml" in msg and "'end_gcode'" in msg and template[4:] in msg and "names only" in msg, msg
    path.write_text(GOOD + 'end_gcode = "G1 X{bed_x} Y{bed_y:} ; {{literal}}"\n')
    assert profiles.load_printer(str(path)).end_gcode.startswith("G1 X{bed_x}")


def test_a_huge_integer_is_one_short_line(tmp_path, capsys):
    """A 330-digit integer is valid TOML: it gave an OverflowError traceback in ``_number``; one of
    over 4300 digits, a ValueError in tomllib."""
    path = tmp_path / "p.toml"
    path.write_text(GOOD.replace("nozzle_diameter = 0.4", "nozzle_diameter = " + "9" * 330))
    with pytest.raises(UserError, match="'nozzle_diameter' = 9+\\.\\.\\. .* must be a number between 0.05 and 3 mm"):
        profiles.load_printer(str(path))
    path.write_text(GOOD + "max_feedrate = [300, 300, 5, " + "1" * 330 + "]\n")
    with pytest.raises(UserError, match="'max_feedrate'"):
        profiles.load_printer(str(path))
    mat = tmp_path / "m.toml"
    mat.write_text(MATERIAL + "nozzle_temperature = " + "2" * 5000 + "\n")
    with pytest.raises(UserError, match="not valid TOML"):
        profiles.load_material(str(mat))
    assert main(["foam", "check", "--z", "1", "--printer", str(path)]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and len(err) < 300 and "Traceback" not in err, err


def test_a_profile_that_exists_is_found_whatever_its_name_ends_with(tmp_path, monkeypatch):
    """``--printer p/nosuffix``, ``p/UP.TOML`` and the bundled ``generic-marlin.toml`` were "not found"."""
    monkeypatch.chdir(tmp_path)
    text = (profiles.profiles_dir() / "printers" / "prusa-mk3s.toml").read_text()
    (tmp_path / "nosuffix").write_text(text)
    (tmp_path / "UP.TOML").write_text(text)
    for ref in ("nosuffix", "UP.TOML", str(tmp_path / "nosuffix")):
        assert profiles.load_printer(ref).name == "Prusa i3 MK3S"
    assert profiles.load_printer("generic-marlin.toml").name == "Generic Marlin"
    assert profiles.load_material("pla.toml") == profiles.load_material("pla")
    (tmp_path / "pla").write_text("not a profile")          # a bundled name stays the bundled profile
    assert profiles.load_material("pla").name == profiles.load_material("pla.toml").name
    for ref in ("missing.toml", "missing", str(tmp_path)):
        with pytest.raises(UserError, match="not found"):
            profiles.load_printer(ref)
