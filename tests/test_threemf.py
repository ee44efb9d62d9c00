"""3MF input: PrusaSlicer's own export, hand-written packages with units, components, transforms and
the Production extension's p:path, and broken packages refused with one line."""

from __future__ import annotations

import re
import subprocess
import zipfile

import numpy as np
import pytest
import shapely
from prusaslicer import PRUSA_SLICER, PrusaSlicerMissing

from slicer.errors import UserError
from slicer.layers import cross_section
from slicer.mesh import box_mesh, demo_mesh, load_mesh, place_on_bed, write_stl

RELS = ('<?xml version="1.0" encoding="UTF-8"?><Relationships xmlns="http://schemas.openxmlformats.org/package/'
        '2006/relationships"><Relationship Target="/3D/3dmodel.model" Id="rel0" '
        'Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/></Relationships>')
CORE = "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"
PROD = "http://schemas.microsoft.com/3dmanufacturing/production/2015/06"


def _mesh_xml(size, oid):
    m = box_mesh(size)
    verts = "".join(f'<vertex x="{x}" y="{y}" z="{z}"/>' for x, y, z in m.vertices)
    tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in m.faces)
    return f'<object id="{oid}" type="model"><mesh><vertices>{verts}</vertices><triangles>{tris}</triangles></mesh></object>'


def _package(path, parts: dict[str, str], rels: str | None = RELS):
    with zipfile.ZipFile(path, "w") as z:
        if rels is not None:
            z.writestr("_rels/.rels", rels)
        for name, text in parts.items():
            z.writestr(name, text)
    return path


def test_prusaslicers_own_3mf_export_reads_as_the_stl(tmp_path):
    if PRUSA_SLICER is None:
        raise PrusaSlicerMissing("prusa-slicer is not on PATH: install it (Debian: apt-get install -y prusa-slicer)")
    stl, out = tmp_path / "demo.stl", tmp_path / "demo.3mf"
    write_stl(stl, demo_mesh())
    run = subprocess.run([PRUSA_SLICER, "--export-3mf", "-o", str(out), str(stl)], capture_output=True, text=True,
                         timeout=120, check=False)
    assert run.returncode == 0 and out.exists(), run.stderr[-500:]
    got, want = load_mesh(out), demo_mesh()
    assert got.volume() == pytest.approx(want.volume(), rel=1e-6)
    assert np.allclose(got.size, want.size, atol=1e-5)
    assert len(got.faces) == len(want.faces)


def test_units_components_transforms_and_production_paths(tmp_path):
    """Centimetres; object 3 = object 1 (a 1 x 2 x 3 cm box) turned 90° about z and moved 5 cm in x, plus
    object 10 of another part (a 10 x 10 x 10 mm box, in mm) moved 2 cm up; the build item moves it all."""
    main = (f'<?xml version="1.0"?><model unit="centimeter" xmlns="{CORE}" xmlns:p="{PROD}"><resources>'
            + _mesh_xml((1, 2, 3), 1)
            + '<object id="3" type="model"><components>'
            '<component objectid="1" transform="0 1 0 -1 0 0 0 0 1 5 0 0"/>'
            '<component objectid="10" p:path="/3D/Objects/other.model" transform="1 0 0 0 1 0 0 0 1 0 0 2"/>'
            '</components></object></resources>'
            '<build><item objectid="3" transform="1 0 0 0 1 0 0 0 1 10 10 0"/></build></model>')
    other = (f'<?xml version="1.0"?><model unit="millimeter" xmlns="{CORE}"><resources>'
             + _mesh_xml((10, 10, 10), 10) + '</resources><build/></model>')
    path = _package(tmp_path / "parts.3mf", {"3D/3dmodel.model": main, "3D/Objects/other.model": other})
    m = load_mesh(path)
    assert m.volume() == pytest.approx(10 * 20 * 30 + 10 * 10 * 10, rel=1e-9)
    lo, hi = m.bounds
    # The rotated box spans x in [50 - 20, 50] mm, y in [0, 10]; the other box [0, 10]^2 x [20, 30]; then +100, +100.
    assert np.allclose(lo, [100, 100, 0]) and np.allclose(hi, [150, 110, 30])


@pytest.mark.parametrize("parts, rels, match", [
    ({"3D/3dmodel.model": "not xml <"}, RELS, "not valid XML"),
    ({"other.txt": "x"}, None, "no 3D model"),
    ({"other.txt": "x"}, RELS, "has no part '/3D/3dmodel.model'"),
    ({"3D/3dmodel.model": f'<model xmlns="{CORE}" unit="parsec"><resources/><build/></model>'}, RELS, "unknown unit"),
    ({"3D/3dmodel.model": f'<model xmlns="{CORE}"><resources/><build/></model>'}, RELS, "no build items"),
    ({"3D/3dmodel.model": f'<model xmlns="{CORE}"><resources/><build><item objectid="7"/></build></model>'}, RELS,
     "object 7"),
    ({"3D/3dmodel.model": f'<model xmlns="{CORE}"><resources><object id="1"><mesh><vertices>'
      '<vertex x="0" y="0" z="0"/></vertices><triangles><triangle v1="0" v2="1" v3="2"/></triangles></mesh>'
      '</object></resources><build><item objectid="1"/></build></model>'}, RELS, "vertex it does not have"),
    ({"3D/3dmodel.model": f'<model xmlns="{CORE}"><resources>{_mesh_xml((1, 1, 1), 1)}</resources><build>'
      '<item objectid="1" transform="1 0 0"/></build></model>'}, RELS, "12 numbers"),
    ({"3D/3dmodel.model": f'<model xmlns="{CORE}"><resources><object id="1"><components><component objectid="1"/>'
      '</components></object></resources><build><item objectid="1"/></build></model>'}, RELS, "cycle"),
])
def test_broken_packages_are_refused_with_one_line(tmp_path, parts, rels, match):
    path = _package(tmp_path / "bad.3mf", parts, rels)
    with pytest.raises(UserError, match=match) as err:
        load_mesh(path)
    assert "\n" not in str(err.value)


def test_not_a_zip(tmp_path):
    p = tmp_path / "x.3mf"
    p.write_bytes(b"solid? no, just text that is not a zip")
    with pytest.raises(UserError, match="not a 3MF file"):
        load_mesh(p)


def test_slice_cli_takes_a_3mf(tmp_path, capsys):
    from slicer.cli import main

    main_xml = (f'<?xml version="1.0"?><model unit="millimeter" xmlns="{CORE}"><resources>'
                + _mesh_xml((10, 10, 2), 1) + '</resources><build><item objectid="1"/></build></model>')
    path = _package(tmp_path / "plate.3mf", {"3D/3dmodel.model": main_xml})
    out = tmp_path / "plate.gcode"
    assert main(["slice", str(path), "--foam", "none", "-q", "-o", str(out)]) == 0
    assert out.read_text().count(";LAYER:") == 10


def _box_model(oid=1, extra=""):
    return (f'<?xml version="1.0"?><model unit="millimeter" xmlns="{CORE}">{extra}<resources>'
            + _mesh_xml((10, 10, 10), oid) + f'</resources><build><item objectid="{oid}"/></build></model>')


def test_the_model_xml_limit_is_the_documented_one():
    """1 GiB of model XML: a 10-million-triangle mesh as PrusaSlicer writes it (~860 MB) with a margin;
    the docs say so."""
    from pathlib import Path

    from slicer import threemf

    assert threemf.MAX_MODEL_XML == 1 << 30
    assert threemf.MAX_TOKEN == 16 << 20
    doc = (Path(__file__).parents[1] / "docs" / "slicing.md").read_text()
    assert "1 GiB of model XML" in doc and "16 MiB" in doc


def test_a_zip_bomb_is_refused_as_it_unpacks(tmp_path, monkeypatch, capsys):
    """A package whose model unpacks past the limit (here lowered to 4 MiB: the real one is tested above)
    is refused with one line, however little it packs to."""
    from slicer import threemf
    from slicer.cli import main

    monkeypatch.setattr(threemf, "MAX_MODEL_XML", 4 << 20)
    filler = "<metadata name='a'>b</metadata>" * (5 << 20 >> 5)            # 5 MiB of tiny elements
    path = tmp_path / "bomb.3mf"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("_rels/.rels", RELS)
        z.writestr("3D/3dmodel.model", _box_model(extra=filler))
    assert path.stat().st_size < 100_000
    out = tmp_path / "bomb.gcode"
    assert main(["slice", str(path), "-q", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unpacks to more than 4 MiB of XML" in err, err
    assert not out.exists()


def test_a_huge_comment_is_refused_without_holding_it(tmp_path, capsys):
    """A model part of one 64 MiB comment (a ZIP bomb's filler: 64 KB packed) is under the size limit,
    but the XML parser would hold all of it: refused once 16 MiB are held, memory staying small."""
    import tracemalloc

    from slicer.cli import main

    path = tmp_path / "comment.3mf"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("_rels/.rels", RELS)
        z.writestr("3D/3dmodel.model", _box_model(extra="<!--" + "x" * (64 << 20) + "-->"))
    data = path.read_bytes()
    assert len(data) < 200_000
    tracemalloc.start()
    try:
        with pytest.raises(UserError, match="more than 16 MiB of XML in one tag or comment") as err:
            load_mesh(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "\n" not in str(err.value)
    assert peak < 60 << 20, peak
    out = tmp_path / "comment.gcode"
    assert main(["slice", str(path), "-q", "-o", str(out)]) == 2
    assert "in one tag or comment" in capsys.readouterr().err and not out.exists()


def test_memory_is_bounded_by_the_mesh_not_the_xml(tmp_path):
    """The model is read as it unpacks into packed arrays: a 50,000-triangle model (~3.6 MB of XML)
    reads in less than twice its XML text, the arrays it returns included (a parsed element tree takes
    some 15 times the text)."""
    import tracemalloc

    from slicer.threemf import parse_3mf

    n = 25_000
    rng = np.random.default_rng(0)
    v = rng.uniform(0, 100, (n, 3))
    f = np.stack([np.arange(2 * n) % n, (np.arange(2 * n) + 1) % n, (np.arange(2 * n) + 2) % n], axis=1)
    xml = (f'<?xml version="1.0"?><model unit="millimeter" xmlns="{CORE}"><resources><object id="1"><mesh><vertices>'
           + "".join(f'<vertex x="{x:.9g}" y="{y:.9g}" z="{z:.9g}"/>\n' for x, y, z in v.tolist())
           + "</vertices><triangles>"
           + "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>\n' for a, b, c in f.tolist())
           + '</triangles></mesh></object></resources><build><item objectid="1"/></build></model>')
    path = _package(tmp_path / "big.3mf", {"3D/3dmodel.model": xml})
    data = path.read_bytes()
    tracemalloc.start()
    try:
        got_v, got_f, notes, _ = parse_3mf(path, data)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert np.array_equal(got_f, f) and np.allclose(got_v, v, rtol=1e-8) and notes == ()
    assert peak < 2 * len(xml), (peak, len(xml))


def test_components_instanced_without_end_are_refused(tmp_path, monkeypatch):
    """Components that each place the one below twice, 20 deep, are a million boxes from 2 kB: refused,
    not worked through (here past 1,000 objects; the real limit is 100,000)."""
    from slicer import threemf

    assert threemf.MAX_INSTANCES == 100_000
    monkeypatch.setattr(threemf, "MAX_INSTANCES", 1000)
    objs = _mesh_xml((1, 1, 1), 1) + "".join(
        f'<object id="{k}" type="model"><components><component objectid="{k - 1}"/>'
        f'<component objectid="{k - 1}"/></components></object>' for k in range(2, 22))
    path = _package(tmp_path / "fan.3mf", {"3D/3dmodel.model": f'<?xml version="1.0"?><model xmlns="{CORE}">'
                                           f'<resources>{objs}</resources><build><item objectid="21"/></build></model>'})
    with pytest.raises(UserError, match="places more than 1,000 objects and components") as err:
        load_mesh(path)
    assert "\n" not in str(err.value)


def test_instances_past_the_triangle_limit_are_refused(tmp_path, monkeypatch):
    from slicer import threemf

    assert threemf.MAX_PLACED == 20_000_000
    monkeypatch.setattr(threemf, "MAX_PLACED", 100)
    xml = (f'<?xml version="1.0"?><model xmlns="{CORE}"><resources>{_mesh_xml((1, 1, 1), 1)}</resources><build>'
           + '<item objectid="1"/>' * 9 + '</build></model>')                       # 9 x 12 triangles
    path = _package(tmp_path / "many.3mf", {"3D/3dmodel.model": xml})
    with pytest.raises(UserError, match="places more than 100 triangles"):
        load_mesh(path)


def test_a_damaged_member_is_refused_with_one_line(tmp_path, capsys):
    """A model part whose packed bytes are damaged (bad CRC) is refused, not a traceback."""
    from slicer.cli import main

    path = _package(tmp_path / "ok.3mf", {"3D/3dmodel.model": _box_model()})
    data = bytearray(path.read_bytes())
    at = data.index(b"<resources>") + 3                 # stored, not deflated: change one byte of the XML
    data[at] ^= 0x01
    bad = tmp_path / "bad.3mf"
    bad.write_bytes(bytes(data))
    out = tmp_path / "bad.gcode"
    assert main(["slice", str(bad), "-q", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "damaged" in err and "export it again" in err, err


@pytest.mark.parametrize("triangle, match", [
    ('<triangle v1="0" v2="1" v3="99999999999999999999999"/>', "vertex it does not have"),
    ('<triangle v1="0" v2="1"/>', "not numbers"),
])
def test_triangles_past_any_index_or_without_corners(tmp_path, triangle, match):
    xml = (f'<model xmlns="{CORE}"><resources><object id="1"><mesh><vertices><vertex x="0" y="0" z="0"/>'
           f'<vertex x="1" y="0" z="0"/><vertex x="0" y="1" z="0"/></vertices><triangles>{triangle}</triangles>'
           '</mesh></object></resources><build><item objectid="1"/></build></model>')
    with pytest.raises(UserError, match=match):
        load_mesh(_package(tmp_path / "t.3mf", {"3D/3dmodel.model": xml}))


def test_xml_entities_are_refused(tmp_path):
    xml = ('<?xml version="1.0"?><!DOCTYPE model [<!ENTITY a "0">]>' + _box_model().split("?>", 1)[1])
    with pytest.raises(UserError, match="declares XML entities"):
        load_mesh(_package(tmp_path / "e.3mf", {"3D/3dmodel.model": xml}))


# --------------------------------------------------------------------------
# the slicers' volumes that are not plastic, unprintable items, mirrors, coordinates past a float


def _prusa_package(path, second: str, origin=(2, 2, 0), size=(6, 6, 3), printable="1"):
    """PrusaSlicer's layout: object 1's one mesh holds a 10 x 10 x 1.2 part (triangles 0-11) and a second
    volume (12-23) that ``second`` (its <metadata> lines) types, in Metadata/Slic3r_PE_model.config."""
    boxes = [box_mesh((10, 10, 1.2)), box_mesh(size, origin)]
    verts = "".join(f'<vertex x="{x}" y="{y}" z="{z}"/>' for b in boxes for x, y, z in b.vertices)
    tris = "".join(f'<triangle v1="{a + 8 * k}" v2="{b + 8 * k}" v3="{c + 8 * k}"/>'
                   for k, box in enumerate(boxes) for a, b, c in box.faces)
    model = (f'<?xml version="1.0"?><model unit="millimeter" xmlns="{CORE}"><resources><object id="1" type="model">'
             f'<mesh><vertices>{verts}</vertices><triangles>{tris}</triangles></mesh></object></resources>'
             f'<build><item objectid="1" transform="1 0 0 0 1 0 0 0 1 100 100 0" printable="{printable}"/>'
             '</build></model>')
    config = ('<?xml version="1.0" encoding="UTF-8"?>\n<config>\n <object id="1" instances_count="1">\n'
              '  <metadata type="object" key="name" value="plate"/>\n  <volume firstid="0" lastid="11">\n'
              '   <metadata type="volume" key="volume_type" value="ModelPart"/>\n  </volume>\n'
              f'  <volume firstid="12" lastid="23">\n   {second}\n  </volume>\n </object>\n</config>\n')
    return _package(path, {"3D/3dmodel.model": model, "Metadata/Slic3r_PE_model.config": config})


def _meta(key, value):
    return f'<metadata type="volume" key="{key}" value="{value}"/>'


@pytest.mark.parametrize("second, what", [
    (_meta("modifier", "1") + _meta("volume_type", "ParameterModifier"), "1 modifier"),     # as PrusaSlicer 2.5 writes
    (_meta("modifier", "1"), "1 modifier"),                                               # older files: no volume_type
    (_meta("volume_type", "SupportBlocker"), "1 support blocker"),
    (_meta("volume_type", "SupportEnforcer"), "1 support enforcer"),
])
def test_prusaslicer_modifiers_and_support_volumes_are_not_printed(tmp_path, second, what):
    """PrusaSlicer's modifiers and support blockers and enforcers set where settings or supports apply
    (Slic3r_PE_model.config's volume_type, or modifier = 1): left out, with a note, as PrusaSlicer slices it."""
    m = load_mesh(_prusa_package(tmp_path / "p.3mf", second))
    assert m.volume() == pytest.approx(120) and np.allclose(m.size, [10, 10, 1.2])
    assert m.repairs == (f"left out the volumes that are not printed ({what})",)


def test_a_plain_second_volume_is_a_part(tmp_path):
    m = load_mesh(_prusa_package(tmp_path / "p.3mf", _meta("volume_type", "ModelPart"), origin=(20, 0, 0)))
    assert m.volume() == pytest.approx(120 + 108) and m.repairs == ()


def test_a_modifier_sticking_out_slices_as_the_part_alone(tmp_path, capsys):
    """The tester's case: a 6 x 6 x 3 modifier above a 1.2 mm part; 4 layers of 0.3 mm, as PrusaSlicer gives."""
    from slicer.cli import main

    path = _prusa_package(tmp_path / "mod.3mf", _meta("volume_type", "ParameterModifier"))
    out = tmp_path / "mod.gcode"
    assert main(["slice", str(path), "--layer-height", "0.3", "--foam", "none", "-o", str(out)]) == 0
    assert out.read_text().count(";LAYER:") == 4
    err = capsys.readouterr().err
    assert "foamslicer: mod.3mf: repaired: left out the volumes that are not printed (1 modifier)\n" in err


def test_a_negative_volume_is_cut_out_of_the_part(tmp_path, capsys):
    """A negative volume is a hole PrusaSlicer cuts: a 4 x 4 mm box through the 10 x 10 x 1.2 mm part,
    from 1 mm below it to 1.8 mm above. Cut out of every layer (84 mm² left of 100), the part still
    1.2 mm tall and standing on the bed where it stood (the negative volume's bottom is not the part's),
    every extrusion outside the hole; a note says so."""
    from slicer.cli import main
    from slicer.gcodeparse import read_moves

    path = _prusa_package(tmp_path / "neg.3mf", _meta("volume_type", "NegativeVolume"), (3, 3, -1), (4, 4, 3))
    m = load_mesh(path)
    assert m.volume() == pytest.approx(120) and np.allclose(m.size, [10, 10, 1.2])
    assert m.repairs == ("cut the project's negative volumes out of the part",)
    placed = place_on_bed(m, (200, 200, 200))
    assert placed.cut is not None and placed.bounds[0][2] == 0.0
    for z in (0.1, 0.6, 1.1):
        assert cross_section(placed, z).area == pytest.approx(84)
    out = tmp_path / "neg.gcode"
    assert main(["slice", str(path), "--layer-height", "0.3", "--foam", "none", "--printer", "generic-marlin",
                 "-o", str(out)]) == 0
    assert "repaired: cut the project's negative volumes out of the part" in capsys.readouterr().err
    text = out.read_text()
    assert text.count(";LAYER:") == 4
    lo = [float(v) for v in re.search(r"part_origin = (\S+),(\S+)", text).groups()]
    hole = shapely.box(lo[0] + 3, lo[1] + 3, lo[0] + 7, lo[1] + 7).buffer(-0.01)
    with open(out) as fh:
        segs = [shapely.LineString([(mv.x0, mv.y0), (mv.x, mv.y)]) for mv in read_moves(fh)
                if getattr(mv, "x0", None) is not None and mv.layer >= 0 and mv.e > mv.e0 + 1e-9
                and (mv.x, mv.y) != (mv.x0, mv.y0)]
    assert len(segs) > 50 and not any(seg.intersects(hole) for seg in segs)
    near = [seg for seg in segs if seg.distance(hole) < 0.5]
    assert near                                           # the hole's own perimeters


def test_prusaslicers_own_export_of_a_modifier_and_an_unprintable_item(tmp_path):
    """The volume list and printable="0" as PrusaSlicer itself writes them (--export-3mf of a package)."""
    if PRUSA_SLICER is None:
        raise PrusaSlicerMissing("prusa-slicer is not on PATH: install it (Debian: apt-get install -y prusa-slicer)")
    src, out = tmp_path / "src.3mf", tmp_path / "out.3mf"
    _prusa_package(src, _meta("volume_type", "ParameterModifier"))
    run = subprocess.run([PRUSA_SLICER, "--export-3mf", "-o", str(out), str(src)], capture_output=True, text=True,
                         timeout=120, check=False)
    assert run.returncode == 0 and out.exists(), run.stderr[-500:]
    with zipfile.ZipFile(out) as z:
        assert b"ParameterModifier" in z.read("Metadata/Slic3r_PE_model.config")
    m = load_mesh(out)
    assert m.volume() == pytest.approx(120, rel=1e-6) and m.repairs == (
        "left out the volumes that are not printed (1 modifier)",)


def _bambu_package(path, subtypes: list[str]):
    """Bambu Studio's and OrcaSlicer's layout: object 2 of the root model is components of objects 1, 3, ...
    of 3D/Objects/object_1.model, one a volume, each a <part id subtype> in Metadata/model_settings.config."""
    boxes = [((10, 10, 1.2), (0, 0, 0))] + [((6, 6, 3), (2, 2, 0))] * (len(subtypes) - 1)
    ids = [2 * k + 1 for k in range(len(subtypes))]
    objs = ""
    for oid, (size, origin) in zip(ids, boxes):
        b = box_mesh(size, origin)
        objs += (f'<object id="{oid}" type="model"><mesh><vertices>'
                 + "".join(f'<vertex x="{x}" y="{y}" z="{z}"/>' for x, y, z in b.vertices) + "</vertices><triangles>"
                 + "".join(f'<triangle v1="{a}" v2="{c}" v3="{d}"/>' for a, c, d in b.faces)
                 + "</triangles></mesh></object>")
    sub = f'<?xml version="1.0"?><model unit="millimeter" xmlns="{CORE}"><resources>{objs}</resources><build/></model>'
    comps = "".join(f'<component p:path="/3D/Objects/object_1.model" objectid="{oid}" '
                    'transform="1 0 0 0 1 0 0 0 1 0 0 0"/>' for oid in ids)
    root = (f'<?xml version="1.0"?><model unit="millimeter" xmlns="{CORE}" xmlns:p="{PROD}"><resources>'
            f'<object id="2" type="model"><components>{comps}</components></object></resources>'
            '<build><item objectid="2" transform="1 0 0 0 1 0 0 0 1 128 128 0" printable="1"/></build></model>')
    parts = "".join(f'    <part id="{oid}" subtype="{st}">\n      <metadata key="name" value="v{oid}"/>\n    </part>\n'
                    for oid, st in zip(ids, subtypes))
    config = (f'<?xml version="1.0" encoding="UTF-8"?>\n<config>\n  <object id="2">\n'
              f'    <metadata key="name" value="cube"/>\n{parts}  </object>\n  <plate>\n'
              '    <metadata key="plater_id" value="1"/>\n  </plate>\n</config>\n')
    return _package(path, {"3D/3dmodel.model": root, "3D/Objects/object_1.model": sub,
                           "Metadata/model_settings.config": config})


def test_bambu_and_orca_parts_that_are_not_printed(tmp_path):
    """Bambu's and Orca's model_settings.config: a part's subtype, its id the component's objectid."""
    m = load_mesh(_bambu_package(tmp_path / "b.3mf", ["normal_part", "modifier_part", "support_blocker",
                                                      "support_enforcer"]))
    assert m.volume() == pytest.approx(120) and np.allclose(m.size, [10, 10, 1.2])
    assert m.repairs == ("left out the volumes that are not printed (1 modifier, 1 support blocker, "
                         "1 support enforcer)",)
    assert load_mesh(_bambu_package(tmp_path / "two.3mf", ["normal_part", "normal_part"])).repairs == ()
    n = load_mesh(_bambu_package(tmp_path / "n.3mf", ["normal_part", "negative_part"]))
    assert n.volume() == pytest.approx(120) and n.repairs == ("cut the project's negative volumes out of the part",)
    assert cross_section(n, 0.6).area == pytest.approx(100 - 36)


def user_error(path) -> str:
    with pytest.raises(UserError) as err:
        load_mesh(path)
    assert "\n" not in str(err.value)
    return str(err.value)


def test_a_broken_volume_list_is_refused(tmp_path):
    """The list is what tells plastic from modifiers: one that cannot be read is refused, not guessed at."""
    path = _prusa_package(tmp_path / "p.3mf", _meta("volume_type", "SupportBlocker"))
    with zipfile.ZipFile(path) as z:
        parts = {n: z.read(n).decode() for n in z.namelist() if n != "_rels/.rels"}
    bad = dict(parts, **{"Metadata/Slic3r_PE_model.config": parts["Metadata/Slic3r_PE_model.config"][:-20]})
    assert "Slic3r_PE_model.config is not valid XML" in user_error(_package(tmp_path / "x.3mf", bad))
    bad = dict(parts, **{"Metadata/Slic3r_PE_model.config":
                         parts["Metadata/Slic3r_PE_model.config"].replace('lastid="23"', 'lastid="40"')})
    assert "gives object 1 triangles 12 to 40, but it has 24" in user_error(_package(tmp_path / "r.3mf", bad))


def test_items_marked_not_printable_are_left_out(tmp_path):
    """printable="0" on an item (PrusaSlicer, Bambu and Orca write it): not printed, as they slice it."""
    xml = (f'<?xml version="1.0"?><model unit="millimeter" xmlns="{CORE}"><resources>{_mesh_xml((10, 10, 1.2), 1)}'
           + _mesh_xml((5, 5, 3), 2) + '</resources><build><item objectid="1" printable="1"/>'
           '<item objectid="2" printable="0" transform="1 0 0 0 1 0 0 0 1 30 0 0"/></build></model>')
    m = load_mesh(_package(tmp_path / "np.3mf", {"3D/3dmodel.model": xml}))
    assert m.volume() == pytest.approx(120) and m.repairs == ("left out 1 build item marked not printable",)
    assert "every build item is marked not printable" in user_error(
        _prusa_package(tmp_path / "none.3mf", _meta("volume_type", "ModelPart"), printable="0"))


@pytest.mark.parametrize("where", ["item", "component"])
def test_a_mirroring_transform_keeps_the_faces_outward(tmp_path, where):
    """Core spec 3.3: a transform of negative determinant MUST NOT change the sign of the volume: the
    faces are reversed, so a mirrored instance (as PrusaSlicer writes one) is no repair."""
    mirror = "-1 0 0 0 1 0 0 0 1 0 0 0"
    if where == "item":
        xml = _box_model().replace('<item objectid="1"/>', f'<item objectid="1" transform="{mirror}"/>')
    else:
        xml = (f'<?xml version="1.0"?><model xmlns="{CORE}"><resources>{_mesh_xml((10, 20, 30), 1)}'
               f'<object id="2"><components><component objectid="1" transform="{mirror}"/></components></object>'
               '</resources><build><item objectid="2" transform="1 0 0 0 -1 0 0 0 -1 0 0 0"/></build></model>')
    m = load_mesh(_package(tmp_path / "m.3mf", {"3D/3dmodel.model": xml}))
    assert m.repairs == () and m.volume() > 0
    lo, hi = m.bounds
    assert lo[0] == -10 and hi[0] == 0


def test_a_coordinate_past_a_float_is_refused_without_a_warning(tmp_path, capsys):
    """x="1e400" reads as infinity: refused with the one line, no numpy warning before it."""
    import warnings

    from slicer.cli import main

    xml = _box_model().replace('<vertex x="10.0"', '<vertex x="1e400"', 1)
    assert 'x="1e400"' in xml
    path = _package(tmp_path / "big.3mf", {"3D/3dmodel.model": xml})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert "object 1 has 1 vertices with NaN or infinite coordinates" in user_error(path)
        assert main(["slice", str(path), "--foam", "none", "-o", str(tmp_path / "big.gcode")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "NaN or infinite" in err, err
