"""Walls a little thinner than four beads and sloped tops, on real parts, read back from the G-code:
no air slot between a thin wall's loops, no ring of skin dabs inside a slope's walls."""

import math

import numpy as np
import pytest
import shapely
from test_slice import PLA, PRINTER, _runs, _slice

from slicer import mesh
from slicer.shells import bead_area, bead_spacing


@pytest.mark.parametrize("wall", [1.0, 1.1, 1.2])
def test_a_thin_walls_loops_have_gap_fill_between_them(tmp_path, wall):
    """A 20 mm tube, its wall 1.0-1.2 mm: two loops 0.55-0.75 mm apart (a bead spacing is 0.407), and
    between them one gap fill bead along the wall's middle, all round, that fills the wall (the wall
    less 2 bead spacings wide: the loops' beads and its own lie side by side by their flat sides);
    once the 1.0 and 1.1 mm walls had an open slot there, the 1.2 mm one a bead 0.3 mm wide."""
    tube = shapely.box(0, 0, 20, 20).difference(shapely.box(wall, wall, 20 - wall, 20 - wall))
    placed, out, rep = _slice(mesh.extrude_polygon(tube, 2.0), tmp_path)
    x0, y0 = placed.bounds[0][:2]
    h = rep.layer_heights[5][1]
    middle = shapely.box(x0 + wall / 2, y0 + wall / 2, x0 + 20 - wall / 2, y0 + 20 - wall / 2).exterior
    gaps = [(p, e) for f, p, e in _runs(out)[5] if f == "GAP-FILL"]
    length = sum(shapely.LineString(p).length for p, _ in gaps)
    assert length > 0.9 * middle.length
    along = shapely.get_coordinates(shapely.segmentize(shapely.MultiLineString([p for p, _ in gaps]), 0.5))
    sides = along[(np.abs(along[:, 0] - x0 - 10) < 8) | (np.abs(along[:, 1] - y0 - 10) < 8)]    # not the corners
    assert len(sides) and all(middle.distance(shapely.Point(q)) < 0.03 for q in sides)
    width = wall - 2 * bead_spacing(0.45, h)
    fil = sum(e for _, e in gaps) / length
    want = bead_area(width, h) / (math.pi * PRINTER.filament_diameter ** 2 / 4) * PLA.extrusion_multiplier
    # Within the medial axis's sampling (a segment is printed as wide as its narrower end): the
    # 1.0 mm wall's comes 15% short; the 1.2 mm wall's 0.3 mm bead was 27% short.
    assert want * 0.8 < fil < want * 1.02


def test_a_pyramids_slopes_get_no_ring_of_skin_dabs(tmp_path):
    """A 45-degree pyramid, 30 mm across and 15 mm tall: each layer's surface within the top layers lies
    under its perimeters, and the skin grown a bead from it into the inside was a 0.24 mm ring that
    hatching cut into dabs a third of a millimetre long (135 on one layer, 5,900 in all): no layer
    between the bottom skins and the tip has skin. The bottom skins stay whole."""
    v = np.array([(0, 0, 0), (30, 0, 0), (30, 30, 0), (0, 30, 0), (15, 15, 15)], float)
    f = np.array([(0, 2, 1), (0, 3, 2), (0, 1, 4), (1, 2, 4), (2, 3, 4), (3, 0, 4)])
    placed, out, rep = _slice(mesh.repair(mesh.Mesh(v, f)), tmp_path)
    runs = _runs(out)
    zs = [z for z, _ in rep.layer_heights]
    slope = [k for k, z in enumerate(zs) if 1.0 < z < 12.0]
    assert slope and not [p for k in slope for f, p, _ in runs[k] if f.startswith("SKIN")]
    bottom = [p for f, p, _ in runs[1] if f.startswith("SKIN")]
    spacing = bead_spacing(0.45, rep.layer_heights[1][1])
    inside = 30 - 2 * (zs[1] - rep.layer_heights[1][1] / 2) - 2 * 1.015          # the clip region's side
    assert sum(shapely.LineString(p).length for p in bottom) * spacing == pytest.approx(inside ** 2, rel=0.05)
