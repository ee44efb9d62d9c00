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
