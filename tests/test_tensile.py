"""Test-machine exports and modulus fits: every format, unit conversions, errors with file and line."""

import numpy as np
import pytest
import synth_exports as sx

from printer import tensile
from slicer.errors import UserError

E, GAUGE, AREA = 1200.0, 50.0, 40.0


@pytest.mark.parametrize("writer", ["bluehill", "mts", "generic", "imperial", "comma"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_auto_fit_within_one_percent_in_every_format(tmp_path, writer, seed):
    t, ext, force = sx.curve(E=E, gauge=GAUGE, area=AREA, seed=seed)
    path = tmp_path / "export.csv"
    if writer == "bluehill":
        sx.bluehill(path, t, ext, force)
    elif writer == "mts":
        sx.mts(path, t, ext, force)
    else:
        sx.generic(path, t, ext, force, imperial=writer == "imperial", decimal_comma=writer == "comma")
    c = tensile.read_export(str(path))
    assert c.format == {"bluehill": "bluehill", "mts": "mts"}.get(writer, "generic")
    np.testing.assert_allclose(c.force, force, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(c.extension, ext, rtol=1e-4, atol=1e-5)
    fit = tensile.fit_modulus(c, GAUGE, AREA)
    assert fit.modulus_mpa == pytest.approx(E, rel=0.01)
    # the window lies in the linear region (0.004 .. 0.02), give or take the transitions
    assert 0.0015 < fit.strain_lo < 0.006 and 0.015 < fit.strain_hi < 0.025


def test_bluehill_metadata_and_units(tmp_path):
    t, ext, force = sx.curve()
    c = tensile.read_export(str(sx.bluehill(tmp_path / "b.csv", t, ext, force, label="S7")))
    assert c.meta["Specimen label"] == "S7" and c.meta["title"] == "Results Table 1"
    assert c.columns == {"time": "time (s)", "extension": "extension (mm)", "force": "load (N)"}
    assert len(c.sha256) == 64


def test_user_windows_strain_and_displacement():
    t, ext, force = sx.curve(noise=0.001)
    c = tensile.Curve(path="x", format="generic", force=force, extension=ext, time=t)
    f1 = tensile.fit_modulus(c, GAUGE, AREA, strain_window=(0.006, 0.016))
    f2 = tensile.fit_modulus(c, GAUGE, AREA, ext_window=(0.3, 0.8))
    assert f1.method == "strain" and f2.method == "displacement"
    assert f1.modulus_mpa == pytest.approx(E, rel=0.01) and f2.modulus_mpa == pytest.approx(E, rel=0.01)
    assert f2.ext_lo >= 0.3 and f2.ext_hi <= 0.8
    # a window over the toe gives a lower modulus: the window is really used
    assert tensile.fit_modulus(c, GAUGE, AREA, strain_window=(0.0, 0.003)).modulus_mpa < 0.8 * E


def test_compression_with_negative_load_and_travel():
    _, ext, force = sx.curve(E=30.0, gauge=30.0, area=900.0)
    c = tensile.Curve(path="cube", format="generic", force=-force, extension=-ext)
    assert tensile.fit_modulus(c, 30.0, 900.0).modulus_mpa == pytest.approx(30.0, rel=0.01)


def test_ratios_and_groups():
    assert tensile.relative_ratios([1.0, 2.0, 3.0]) == pytest.approx([0.5, 1.0, 1.5])
    assert tensile.relative_ratios([None, 2.0]) == [None, 1.0]
    mean, sd, n = tensile.group_stats([10.0, 12.0, None])
    assert (mean, n) == (11.0, 2) and sd == pytest.approx(np.sqrt(2.0))


@pytest.mark.parametrize("text, where, what", [
    ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n0,0,0\n1,0.1,1\n2,0.2,x2\n3,0.3,3\n4,0.4,4\n',
     ":5:", "not a number"),
    ('"Time","Extension","Stuff"\n"(s)","(mm)","(N)"\n0,0,0\n', ":1:", "no load or force column"),
    ('"Results Table 1"\n"a","b"\n1,2\n', "", "no header row"),
    ('"Time","Load"\n"(s)","(N)"\n0,0\n1,1\n2,2\n3,3\n4,4\n', ":1:", "no extension"),
    ('"Time","Extension","Load"\n"(s)","(mm)","(furlong)"\n0,0,0\n1,1,1\n2,2,2\n3,3,3\n4,4,4\n',
     ":2:", "unit 'furlong'"),
    ('"Time","Extension","Load"\n"(s)","(N)","(mm)"\n0,0,0\n1,1,1\n2,2,2\n3,3,3\n4,4,4\n',
     ":2:", "not a unit of extension"),
    ('time,displacement,force\n0,0,0\n1,1,1\n2,2,2\n3,3,3\n4,4,4\n', ":1:", "has no unit"),
    ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n0,0,0\n1,1\n', ":4:", "fields"),
    ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n0,0,0\n1,1,1\n2,2,2,9\n3,3,3\n4,4,4\n',
     ":5:", "4 fields, the header has 3"),
])
def test_bad_exports_name_file_and_line(tmp_path, text, where, what):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(UserError) as e:
        tensile.read_export(str(p))
    msg = str(e.value)
    assert str(p) + where in msg and what in msg and "\n" not in msg


def test_explicit_format_must_match(tmp_path):
    t, ext, force = sx.curve()
    p = sx.generic(tmp_path / "g.csv", t, ext, force, imperial=True)
    with pytest.raises(UserError, match="units row"):
        tensile.read_export(str(p), "mts")
    assert tensile.read_export(str(p), "generic").format == "generic"
    # a units row in parentheses is Bluehill's; a bare one is MTS's (or a generic file's), never Bluehill's
    bh = sx.bluehill(tmp_path / "b.csv", t, ext, force)
    mts = sx.mts(tmp_path / "m.csv", t, ext, force)
    for path, forced, looks in ((bh, "mts", "a bluehill"), (bh, "generic", "a bluehill"), (mts, "bluehill", "an mts")):
        with pytest.raises(UserError) as e:
            tensile.read_export(str(path), forced)
        msg = str(e.value)
        assert f"--format {forced}" in msg and f"looks like {looks} export" in msg and "\n" not in msg
    assert tensile.read_export(str(mts), "generic").format == "generic"
    assert tensile.read_export(str(bh), "bluehill").format == "bluehill"


def test_degenerate_curves_are_refused():
    _, ext, force = sx.curve(E=E, gauge=GAUGE, area=AREA)
    still = tensile.Curve(path="still", format="generic", force=force, extension=np.full_like(ext, 0.5))
    for kw in ({}, {"strain_window": (0.0, 1.0)}):
        with pytest.raises(UserError, match="extension is 0.5 mm in every row"):
            tensile.fit_modulus(still, GAUGE, AREA, **kw)
    # load and extension flat: the prefix sums' rounding must not pass off a point as a line
    flat = tensile.Curve(path="flat", format="generic", force=np.full(100, 10.0), extension=np.full(100, 0.5))
    with pytest.raises(UserError, match="every row"):
        tensile.fit_modulus(flat, GAUGE, AREA)
    # a line, then a longer hold at one extension where the load has dropped; the automatic window is the line
    e_hold = np.concatenate([np.linspace(0.0, 1.3, 30), np.full(70, 1.3)])
    f_hold = np.minimum(e_hold / GAUGE * E * AREA, 0.8 * 1.3 / GAUGE * E * AREA)
    f_hold[:30] = e_hold[:30] / GAUGE * E * AREA
    hold = tensile.Curve(path="hold", format="generic", force=f_hold, extension=e_hold)
    fit = tensile.fit_modulus(hold, GAUGE, AREA)
    assert fit.modulus_mpa == pytest.approx(E) and (fit.i0, fit.i1) == (0, 29)
    with pytest.raises(UserError, match="does not change over the displacement window"):
        tensile.fit_modulus(hold, GAUGE, AREA, ext_window=(1.2999, 1.4))
    # the load falls as the extension grows: no modulus, however straight
    neg = tensile.Curve(path="neg", format="generic", force=-force, extension=ext)
    for kw in ({}, {"strain_window": (0.006, 0.016)}):
        with pytest.raises(UserError, match="modulus is -1.* MPa, not positive"):
            tensile.fit_modulus(neg, GAUGE, AREA, **kw)
