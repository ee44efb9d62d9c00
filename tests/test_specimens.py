"""Specimens: standard outlines, engraved labels, solid grips, series headers, and the slicer's own checks."""

import pytest
import shapely
from test_slice import _check_part

from slicer import mesh, profiles, specimens
from slicer.errors import UserError
from slicer.foam import make_foam
from slicer.slicejob import Slicer, SliceSettings

PRINTER = profiles.load_printer("prusa-mk3s")
PLA = profiles.load_material("pla")


@pytest.mark.parametrize("name, length, width, narrow, gauge", [
    ("iso527-1a", 170, 20, 10, 75), ("iso527-1ba", 75, 10, 5, 25), ("astm-d638-iv", 115, 19, 6, 25),
    ("seed000-sheet", 69.8, 50, 50, 69.8), ("seed003-sheet", 108, 18, 18, 108)])
def test_outlines_have_the_standards_dimensions(name, length, width, narrow, gauge):
    k = specimens.kind(name)
    poly = specimens.outline(k)
    assert poly.is_valid and poly.bounds == pytest.approx((0, 0, length, width))
    mid = shapely.LineString([(length / 2, -1), (length / 2, width + 1)]).intersection(poly)
    assert mid.length == pytest.approx(narrow)                      # the narrow section
    assert k.gauge_length == gauge
    if k.dogbone:
        # the parallel narrow section is l1 long, then tangent shoulders reach the grip width
        for dx in (0, k.narrow_length / 2 - 0.01):
            cut = shapely.LineString([(length / 2 + dx, -1), (length / 2 + dx, width + 1)]).intersection(poly)
            assert cut.length == pytest.approx(narrow, abs=1e-6)
        grips = specimens.grip_regions(k)
        assert poly.buffer(1e-6).covers(grips) and len(grips.geoms) == 2
    assert specimens.kind("seed002-cube").thickness == 30


def test_iso_1ba_shoulders_give_l2():
    k = specimens.kind("iso527-1ba")
    assert 2 * k.shoulder() == pytest.approx(58, abs=0.5)          # ISO 527-2: l2 = 58 +- 2


def test_engraved_mesh_is_closed_and_cut_to_depth():
    k = specimens.kind("iso527-1a")
    g = specimens.engraving(k, "S12")
    assert g is not None and specimens.grip_regions(k).geoms[1].covers(g)
    m = specimens.specimen_mesh(k, engrave=g, depth=0.4)
    r = mesh.repair(m)                                              # raises on open or non-manifold meshes
    assert r.repairs == () and len(r.faces) == len(m.faces)
    full = specimens.outline(k).area * k.thickness
    assert full - m.volume() == pytest.approx(g.area * 0.4, rel=1e-6)
    top = mesh.place_on_bed(m, PRINTER.bed_size)
    from slicer import layers

    lo = top.bounds[0]
    sec_top = layers.cross_section(top, k.thickness - 0.1)
    sec_mid = layers.cross_section(top, k.thickness / 2)
    assert sec_mid.area - sec_top.area == pytest.approx(g.area, rel=1e-3)
    assert lo[2] == 0


def test_thickness_zero_is_out_of_range_and_thin_specimens_are_not_cut():
    k = specimens.kind("iso527-1ba")
    for t in (0.0, -1.0, 51.0):
        with pytest.raises(UserError, match=r"out of range \(0.4..50 mm\)"):
            specimens.specimen_mesh(k, t)
    g = specimens.engraving(k, "S1")
    assert not specimens.thick_enough_to_engrave(1.0, 0.4) and specimens.thick_enough_to_engrave(1.6, 0.4)
    thin, plain = specimens.specimen_mesh(k, 1.0, g, depth=0.4), specimens.specimen_mesh(k, 1.0, depth=0.4)
    assert thin.volume() == pytest.approx(plain.volume())
    assert specimens.specimen_mesh(k, 1.6, g, depth=0.4).volume() < plain.volume() * 1.6


def test_label_font_and_room():
    assert specimens.label_strokes("S0123456789R-").is_valid
    with pytest.raises(UserError, match="stroke font"):
        specimens.label_strokes("S?")
    assert specimens.engraving(specimens.kind("iso527-1ba"), "S3") is not None     # 4 mm characters fit
    assert specimens.engraving(specimens.kind("iso527-1ba"), "S123") is None       # no room: no label
    assert specimens.engraving(specimens.kind("seed000-sheet"), "S1") is None      # no grips


def test_series_values():
    assert specimens.series_values("mu=0.4:0.8:5") == ("mu", [0.4, 0.5, 0.6, 0.7, 0.8])
    assert specimens.series_values("cell=2:2:1") == ("cell", [2.0])
    for bad in ("mu=0.4:0.8", "mu0.4:0.8:3", "mu=a:1:3", "mu=0:1:0", "mu=0:1:100"):
        with pytest.raises(UserError, match="--series"):
            specimens.series_values(bad)


def _slice_specimen(tmp_path, k, foam, label="S1", **kw):
    g = specimens.engraving(k, label)
    m = specimens.specimen_mesh(k, kw.pop("thickness", None), g)
    placed = mesh.place_on_bed(m, PRINTER.bed_size)
    out = tmp_path / f"{k.name}.gcode"
    sl = Slicer(placed, PRINTER, PLA, SliceSettings(**kw), foam, quiet=True,
                solid_regions=specimens.grip_regions(k), header_extra={"specimen": k.name})
    return placed, out, sl.write(str(out)), g


def test_dogbone_gcode_passes_the_slicer_checks_with_solid_grips(tmp_path):
    k = specimens.kind("iso527-1ba")
    placed, out, rep, g = _slice_specimen(tmp_path, k, make_foam("cone", {"label": "0.1"}),
                                          top_layers=2, bottom_layers=2)
    assert g is not None
    runs = _check_part(placed, out, rep)                  # containment (pockets included) and flow
    lo = placed.bounds[0]
    grips = shapely.affinity.translate(specimens.grip_regions(k), lo[0], lo[1])
    mid = runs[rep.layers // 2]
    fill = [p for f, p, _ in mid if f == "FILL"]
    skin = [p for f, p, _ in mid if f == "SKIN"]
    assert fill and skin
    # inside the grips the layer is solid skin: extruded length x bead spacing ~ the grip's inner area
    in_grip = sum(shapely.LineString(p).intersection(grips).length for p in skin)
    assert sum(shapely.LineString(p).intersection(grips).length for p in fill) < 0.02 * in_grip
    inner = grips.intersection(shapely.affinity.translate(specimens.outline(k), lo[0], lo[1]).buffer(-1.0)).area
    assert in_grip * 0.45 == pytest.approx(inner, rel=0.25)
    # and the gauge section is foam, much sparser than solid
    gauge = shapely.box(lo[0] + k.length / 2 - 10, lo[1], lo[0] + k.length / 2 + 10, lo[1] + k.width)
    in_gauge = sum(shapely.LineString(p).intersection(gauge).length for p in fill)
    assert 0 < in_gauge * 0.45 < 0.6 * gauge.intersection(placed_outline(placed, k)).area
    assert "; foamslicer: specimen = iso527-1ba" in out.read_text()


def placed_outline(placed, k):
    lo = placed.bounds[0]
    return shapely.affinity.translate(specimens.outline(k), lo[0], lo[1])


def test_seed000_sheet_passes_the_slicer_checks(tmp_path):
    k = specimens.kind("seed000-sheet")
    placed, out, rep, g = _slice_specimen(tmp_path, k, make_foam("knearest", {"cell": "3"}),
                                          top_layers=1, bottom_layers=1)
    assert g is None
    runs = _check_part(placed, out, rep)
    assert rep.layers == 15 and any(f == "FILL" for f, _, _ in runs[7])


def test_astm_iv_thin_passes_the_slicer_checks(tmp_path):
    k = specimens.kind("astm-d638-iv")
    placed, out, rep, g = _slice_specimen(tmp_path, k, make_foam("knearest", {"cell": "2.5"}), thickness=1.6,
                                          top_layers=1, bottom_layers=1)
    assert g is not None
    _check_part(placed, out, rep)


def test_seed002_cube_passes_the_slicer_checks(tmp_path):
    # the one 30 mm cube of the tests (seed 002 Figs. 16-17), with a coarse fast foam
    k = specimens.kind("seed002-cube")
    placed, out, rep, g = _slice_specimen(tmp_path, k, make_foam("knearest", {"cell": "4"}),
                                          top_layers=2, bottom_layers=2)
    assert g is None and k.test_mode == "compression" and rep.layers == 150
    runs = _check_part(placed, out, rep)
    assert any(f == "FILL" for f, _, _ in runs[75])
