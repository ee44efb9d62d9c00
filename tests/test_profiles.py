"""Printer and material profiles: every bundled one loads; mistakes are one-line errors."""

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
     'min_wall_slope = 45\nperimeter_acceleration = -800\n', r"a number >= 0 \(0: print_acceleration\)"),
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
