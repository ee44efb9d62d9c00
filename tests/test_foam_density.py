"""The foam's fill of the sparse region under density fields (seed 002 §4.3.1: a density field
subdivides the sites, cell / 2**level, and the fill grows as 1 / cell): a constant field is its
parameter when the cell is chosen for --infill-density, and a field that asks for more than the beads
hold where it is densest is refused (``slicer.foam.check_fill``), on real parts and real OpenCL."""

from __future__ import annotations

import re
from collections import Counter

import pytest

from slicer import mesh
from slicer.cli import main
from slicer.errors import UserError
from slicer.fields import Linear, constant
from slicer.foam import make_foam
from slicer.gcodeparse import read_moves

GRADIENT = "density=linear from=0,0,0 to=0,0,20 values=0,{top}"      # 0 at the bed, top at z = 20 mm


def _stl(tmp_path, size):
    path = tmp_path / f"cube{size}.stl"
    mesh.write_stl(str(path), mesh.box_mesh((size, size, size)))
    return path


def _slice(tmp_path, stl, *opts, name="part.gcode"):
    """(exit code, the G-code's path) of ``foamslicer slice STL OPTS -q``."""
    out = tmp_path / name
    code = main(["slice", str(stl), *opts, "-q", "-o", str(out)])
    return code, out


def _fill(path) -> Counter:
    """Filament (mm) of the sparse infill (``;TYPE:FILL``) per layer."""
    per = Counter()
    with open(path) as fh:
        for mv in read_moves(fh):
            if hasattr(mv, "x0") and mv.feature == "FILL" and mv.e > mv.e0 and (mv.x, mv.y) != (mv.x0, mv.y0):
                per[mv.layer] += mv.e - mv.e0
    return per


def _refusal(capsys, code, out):
    """The one line a refused slice said (exit 2, no file)."""
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and not out.exists(), err
    return err[0]


def test_a_constant_density_field_is_the_density_parameter(tmp_path, capsys):
    """--field density=1 slices as --density 1: the cell is chosen for 20% infill on the foam whose
    density is 1 (44 mm), not on the foam of density 0 (5.8 mm) whose sites the field then split into
    cells 8x finer (150% of the sparse region at layer 20 of the 10 mm cube, beads on beads); the
    G-code is the same but for the header's lines that say how the density was given."""
    stl = _stl(tmp_path, 10)
    code, field = _slice(tmp_path, stl, "--field", "density=1", name="field.gcode")
    assert code == 0
    code, param = _slice(tmp_path, stl, "--density", "1", name="param.gcode")
    assert code == 0
    cell = re.search(r"; foamslicer: cell = ([0-9.]+)", field.read_text()).group(1)
    assert float(cell) > 40
    keep = [line for line in field.read_text().splitlines() if "density" not in line]
    assert keep == [line for line in param.read_text().splitlines() if "density" not in line]


@pytest.mark.parametrize("foam,params,name,value", [("cone", {"label": "0.2"}, "mu", 0.4),
                                                    ("knearest", {}, "stretch", 4.0)])
def test_a_constant_field_of_a_measured_parameter_chooses_the_cell_of_that_parameter(foam, params, name, value):
    """Any parameter the probe measures, not the density alone: a constant mu (cone) or stretch
    (k-nearest) field gets the cell of that constant, and keeps its field."""
    as_field = make_foam(foam, params, {name: constant(value)}, density=0.2)
    as_param = make_foam(foam, {**params, name: str(value)}, density=0.2)
    plain = make_foam(foam, params, density=0.2)
    assert as_field.settings.cell == as_param.settings.cell != plain.settings.cell
    assert set(as_field.fields) == {name}


def test_a_density_field_denser_than_the_beads_hold_is_refused_with_what_fits(tmp_path, capsys):
    """The tester's gradient, density 0 at the bed to 1 at the top of a 20 mm cube, at the default 20%:
    the top's sites are 8x finer than the 5.8 mm cell's, 160% fill (it was printed, 163% of the space
    at the top). One line, exit 2, no file, naming the fill and three ways out; each of them slices,
    and the densest layer then lays down no more than the plain foam at 100% infill does."""
    stl = _stl(tmp_path, 20)
    capsys.readouterr()
    code, out = _slice(tmp_path, stl, "--field", GRADIENT.format(top=1))
    line = _refusal(capsys, code, out)
    assert "the density field asks for 160% fill where it is densest" in line and "cells 8x finer" in line
    assert "an infill density of 12.5% or less" in line
    cell = re.search(r"--cell ([0-9.]+) or more", line).group(1)
    top = re.search(r"a density field below ([0-9.]+)", line).group(1)
    assert top == "0.833"
    code, full = _slice(tmp_path, stl, "--infill-density", "1", name="full.gcode")
    assert code == 0
    most = max(_fill(full).values())
    for opts in (("--infill-density", "0.125"), ("--cell", cell)):
        code, out = _slice(tmp_path, stl, "--field", GRADIENT.format(top=1), *opts, name="fits.gcode")
        assert code == 0
        assert max(_fill(out).values()) < 1.06 * most
    code, out = _slice(tmp_path, stl, "--field", GRADIENT.format(top=0.83))
    assert code == 0
    capsys.readouterr()
    code, out = _slice(tmp_path, stl, "--field", GRADIENT.format(top=0.834), name="over.gcode")
    assert "160%" in _refusal(capsys, code, out)


def test_a_cell_given_too_small_is_refused(tmp_path, capsys):
    """--cell 0.5 with the constant foam: 232% of the sparse region (it printed, nearly twice the space
    of the 10 mm cube's layers); the least cell the line names slices."""
    stl = _stl(tmp_path, 10)
    capsys.readouterr()
    code, out = _slice(tmp_path, stl, "--cell", "0.5")
    line = _refusal(capsys, code, out)
    assert line.startswith("foamslicer: error: cone foam: --cell 0.5 asks for 23") and "% fill" in line
    cell = re.search(r"use --cell ([0-9.]+) or more$", line).group(1)
    assert 1.0 < float(cell) < 1.3
    assert _slice(tmp_path, stl, "--cell", cell)[0] == 0


def test_the_knearest_foam_is_checked_by_its_own_levels():
    """The k-nearest foam's two levels make the same gradient 4x finer at the top, 80% at 20% infill:
    it passes its check; with three levels, 160%, it is refused. Only a slicer's foam (an infill
    density, its spacing known) is checked: the same foam for ``foam`` commands is not."""
    box = (0.0, 0.0, 0.0, 20.0, 20.0, 20.0)
    grad = {"density": Linear((0, 0, 0), (20, 0, 0), [0.0, 1.0])}
    make_foam("knearest", {}, grad, density=0.2).check(box)
    fine = make_foam("knearest", {"levels": "3"}, grad, density=0.2)
    with pytest.raises(UserError, match=r"knearest foam: the density field asks for 160% fill"):
        fine.check(box)
    make_foam("knearest", {"levels": "3"}, grad).check(box)
