"""The default start template's purge line (``{purge}``), sliced on real parts and read back with
``slicer.gcodeparse``: its bead per mm whatever the filament, its speed within the material's
``max_volumetric_speed``, and its travel made lifted whatever the template around it does."""

import dataclasses
import math

import pytest

from slicer import mesh, profiles
from slicer.gcode import purge_area
from slicer.gcodeparse import read_moves
from slicer.slicejob import Slicer, SliceSettings


def _slice(tmp_path, printer, material):
    part = mesh.place_on_bed(mesh.box_mesh((10, 10, 1)), printer.bed_size)
    out = tmp_path / "p.gcode"
    Slicer(part, printer, material, SliceSettings(), None, quiet=True).write(str(out))
    with open(out) as fh:
        moves = [mv for mv in read_moves(fh) if hasattr(mv, "x0")]
    return out, moves


@pytest.mark.parametrize("printer_name, material_name", [
    ("generic-marlin", "pla"), ("generic-marlin", "ninjaflex85a"), ("ultimaker2plus", "pla"),
    ("ultimaker2plus", "semiflex"), ("creality-ender3", "tpu95a")])
def test_the_purge_line_lays_one_bead_at_most_at_the_materials_volumetric_speed(tmp_path, printer_name,
                                                                               material_name):
    """The purge line's strokes lay 0.24 mm^3 a mm from a 0.4 mm nozzle (0.1 mm of 1.75 mm filament,
    E9 over 90 mm as before) through the filament's area, and at F1000 at most the material's
    max_volumetric_speed: they laid 0.1 mm of filament a mm whatever its diameter (2.85 mm: 0.64 mm^3
    a mm, a 2.3 mm wide bead) at F1000 whatever the material (NinjaFlex's 1.5 mm^3/s cap: 4.0)."""
    printer, material = profiles.load_printer(printer_name), profiles.load_material(material_name)
    _, moves = _slice(tmp_path, printer, material)
    strokes = [mv for mv in moves if mv.layer < 0 and mv.e > mv.e0 and (mv.x, mv.y) != (mv.x0, mv.y0)]
    assert len(strokes) == 2
    fil = math.pi * printer.filament_diameter ** 2 / 4
    for mv in strokes:
        per_mm = (mv.e - mv.e0) * fil / mv.length
        assert per_mm == pytest.approx(purge_area(printer), rel=0.005) == pytest.approx(0.2405, rel=0.001)
        assert per_mm * mv.f / 60 <= material.max_volumetric_speed * 1.001
        assert mv.f == min(1000, int(material.max_volumetric_speed * 60 / purge_area(printer)))
        assert 1.5 <= per_mm / 0.28 / printer.nozzle_diameter <= 3      # nozzle widths, at its 0.28 mm
        if printer.filament_diameter == 1.75:
            assert mv.e - mv.e0 == pytest.approx(9.0)                    # the 1.75 mm line as it was
    if material.max_volumetric_speed / purge_area(printer) < 1000 / 60:
        assert strokes[0].f < 1000


def test_the_purge_line_lifts_before_it_travels_whatever_the_template(tmp_path):
    """A printer's own start template "G28\\n{purge}" (the placeholder documented for one) travelled
    from the home corner to the line's start at the homed Z, 0 on a Marlin without Z_AFTER_HOMING:
    the purge line lifts to Z5 first (at most the bed's height), then goes down to its 0.28 mm. The
    default template gets that lift once, as before (it lifted to Z5 itself before {purge}, above a
    bed lower than 5 mm); a bed lower than 5 mm gets the purge's lift at its height."""
    generic = profiles.load_printer("generic-marlin")
    pla = profiles.load_material("pla")
    z_feed = f"F{round(generic.z_move_speed * 60)}"
    for start, bed_z, lift in (("G28\n{purge}", 250, 5.0), (generic.start_gcode, 250, 5.0),
                               ("G28\n{purge}", 4.1, 4.1), (generic.start_gcode, 4.1, 4.1)):
        printer = dataclasses.replace(generic, start_gcode=start, bed_size=(220, 220, bed_z))
        out, moves = _slice(tmp_path, printer, pla)
        before = [mv for mv in moves if mv.layer < 0]
        homed = max(i for i, mv in enumerate(before) if mv.kind == "G28")
        after = before[homed + 1:]
        first_xy = next(i for i, mv in enumerate(after) if (mv.x, mv.y) != (mv.x0, mv.y0))
        assert after[first_xy].z0 == pytest.approx(lift) and after[first_xy].z == pytest.approx(lift)
        assert all(mv.z0 == pytest.approx(0.28) for mv in after if mv.e > mv.e0)
        assert max(mv.z for mv in moves) <= bed_z + 1e-9
        text = out.read_text().split(";LAYER:0\n")[0]
        assert text.count(f"G1 Z5 {z_feed}\n") == (1 if bed_z > 5 else 0)
