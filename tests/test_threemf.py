"""3MF input: PrusaSlicer's own export, hand-written packages with units, components, transforms and
the Production extension's p:path, and broken packages refused with one line."""

from __future__ import annotations

import subprocess
import zipfile

import numpy as np
import pytest
from prusaslicer import PRUSA_SLICER, PrusaSlicerMissing

from slicer.errors import UserError
from slicer.mesh import box_mesh, demo_mesh, load_mesh, write_stl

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
        got_v, got_f = parse_3mf(path, data)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert np.array_equal(got_f, f) and np.allclose(got_v, v, rtol=1e-8)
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
