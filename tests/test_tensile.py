"""Test-machine exports and modulus fits: every format, unit conversions, errors with file and line."""

import numpy as np
import pytest
import synth_exports as sx
from hypothesis import given, settings
from hypothesis import strategies as st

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


# --------------------------------------------------------------------------
# the linear elastic region, whatever the machine recorded around it

def _fit_recorded(**kw):
    _, ext, force = sx.recorded(E=E, gauge=GAUGE, area=AREA, **kw)
    return tensile.fit_modulus(tensile.Curve(path="run", format="generic", force=force, extension=ext), GAUGE, AREA)


@pytest.mark.parametrize("kw", [{"slack": 0.02}, {"tail": 2400}, {"slack": 0.01, "tail": 3000}])
def test_auto_fit_skips_slack_and_the_post_break_tail(kw):
    """Slack and a long tail after the break are longer than the linear region, and flat: the fit
    is the linear region's slope (it was the longest flat stretch: 0.9 MPa, or -0.2 MPa refused)."""
    fit = _fit_recorded(**kw)
    assert fit.modulus_mpa == pytest.approx(E, rel=0.01)
    lin_lo = kw.get("slack", 0.0) + 0.004
    assert lin_lo - 0.003 < fit.strain_lo and fit.strain_hi < lin_lo + 0.02


def test_auto_fit_ignores_the_data_after_the_maximum():
    """After the peak the load drops (a crack, a grip slipping) and climbs again, steeper than the
    elastic region (the crack closing, the grip catching), but stays below the peak: the elastic
    region is the one before the maximum."""
    eps = np.linspace(0.0, 0.03, 900)
    peak = E * 0.01
    sig = np.where(eps <= 0.01, E * eps, np.minimum(0.4 * peak + 1.3 * E * (eps - 0.01), 0.95 * peak))
    force = sig * AREA + np.random.default_rng(5).normal(0.0, 0.002 * peak * AREA, eps.size)
    c = tensile.Curve(path="slip", format="generic", force=force, extension=eps * GAUGE)
    fit = tensile.fit_modulus(c, GAUGE, AREA)
    assert fit.modulus_mpa == pytest.approx(E, rel=0.01) and fit.strain_hi <= 0.0101


def test_auto_fit_skips_a_ductile_plateau():
    _, ext, force = sx.ductile(E=E, gauge=25.0, area=10.0)
    fit = tensile.fit_modulus(tensile.Curve(path="d", format="generic", force=force, extension=ext), 25.0, 10.0)
    assert fit.modulus_mpa == pytest.approx(E, rel=0.01) and fit.strain_hi < 0.0105


@settings(max_examples=30, deadline=None)
@given(e=st.floats(1.0, 3000.0), noise=st.floats(0.0, 0.004), slack=st.floats(0.0, 0.02),
       tail=st.integers(0, 2400), toe=st.floats(0.001, 0.006), seed=st.integers(0, 10 ** 6))
def test_auto_fit_is_the_modulus_for_any_slack_toe_tail_and_noise(e, noise, slack, tail, toe, seed):
    """The contract: a curve with a linear region of E is fitted to E (within 3 %), whatever slack,
    toe, noise and post-break tail surround it."""
    _, ext, force = sx.recorded(E=e, gauge=GAUGE, area=AREA, slack=slack, tail=tail, noise=noise, seed=seed, toe=toe)
    fit = tensile.fit_modulus(tensile.Curve(path="p", format="generic", force=force, extension=ext), GAUGE, AREA)
    assert fit.modulus_mpa == pytest.approx(e, rel=0.03)


@pytest.mark.parametrize("step, rel", [(0.05, 0.04), (0.01, 0.01)])
def test_a_coarse_load_cell_is_fitted(step, rel):
    """A soft foam (E 12 MPa, peak ~3.3 N) on a load cell of 0.05 N or 0.01 N resolution: the
    second differences are mostly 0, so the noise is at least half a step (it was 0: modulus 0.0
    stored, or -6e-14 refused)."""
    _, ext, force = sx.recorded(E=12.0, gauge=25.0, area=10.0, n=2000, noise=0.0005, seed=2, step=step)
    assert tensile.noise_estimate(force / 10.0) == pytest.approx(step / 10.0 / 2)
    c = tensile.Curve(path="q", format="generic", force=force, extension=ext)
    assert tensile.fit_modulus(c, 25.0, 10.0).modulus_mpa == pytest.approx(12.0, rel=rel)


def test_a_flat_window_is_refused_not_stored():
    """A modulus ~0 (a window on the slack) is refused as flat, not stored, nor blamed on the signs."""
    _, ext, force = sx.recorded(E=E, gauge=GAUGE, area=AREA, slack=0.02, step=0.5, noise=0.0)
    c = tensile.Curve(path="slack", format="generic", force=force, extension=ext)
    with pytest.raises(UserError) as e:
        tensile.fit_modulus(c, GAUGE, AREA, strain_window=(0.0, 0.015))
    assert "~0" in str(e.value) and "flat" in str(e.value) and "signs" not in str(e.value)


def test_the_extensometer_strain_is_preferred_to_the_crosshead(tmp_path):
    """An export with crosshead extension (here 1.3 x the gauge's, from grip compliance) and an
    extensometer strain column: the modulus is the extensometer's, as ISO 527-1 measures it."""
    t, ext, force = sx.curve(E=E, gauge=GAUGE, area=AREA)
    p = tmp_path / "ex.csv"
    p.write_text('"Time","Extension","Load","Tensile strain (Extensometer)"\n"(s)","(mm)","(N)","(%)"\n'
                 + "".join(f'"{a:.4f}","{1.3 * b:.6f}","{c:.4f}","{100 * b / GAUGE:.6f}"\n'
                           for a, b, c in zip(t, ext, force)))
    c = tensile.read_export(str(p))
    assert tensile.strain_source(c) == "strain"
    assert tensile.fit_modulus(c, GAUGE, AREA).modulus_mpa == pytest.approx(E, rel=0.01)
    assert tensile.strain_source(tensile.Curve(path="x", format="generic", force=force, extension=ext)) == "extension"


# --------------------------------------------------------------------------
# long exports: the window sums must keep their precision whatever the length or the strain's size

@pytest.mark.parametrize("n", [300_000, 700_000, 1_000_000])
def test_a_long_export_is_fitted_within_one_percent(n):
    """The synthetic curve with 700 k and 1 M samples was fitted 97 MPa (the soft tail before the
    peak; 500 k and 2 M were right): running sums over the whole curve left a 10-sample window's
    spread of strain (~2e-13) below double precision next to the sum of x² (~800), so thousands of
    windows got an RMS of exactly 0 and one of them seeded the automatic window."""
    t, ext, force = sx.curve(E=E, gauge=25.0, area=10.0, n=n)
    c = tensile.Curve(path="long", format="generic", force=force, extension=ext, time=t)
    fit = tensile.fit_modulus(c, 25.0, 10.0)
    assert fit.modulus_mpa == pytest.approx(E, rel=0.01)
    assert 0.0015 < fit.strain_lo < 0.006 and 0.015 < fit.strain_hi < 0.025


@pytest.mark.parametrize("offset_mm", [200.0, 500.0, 1000.0])
def test_an_extension_from_the_crosshead_s_absolute_position_is_fitted(offset_mm):
    """An extension column that starts at the crosshead's position (not zeroed): the same
    cancellation at 20 k samples (it fitted 105-177 MPa), the strain's size costing no precision."""
    t, ext, force = sx.curve(E=E, gauge=25.0, area=10.0, n=20_000)
    c = tensile.Curve(path="abs", format="generic", force=force, extension=ext + offset_mm, time=t)
    fit = tensile.fit_modulus(c, 25.0, 10.0)
    assert fit.modulus_mpa == pytest.approx(E, rel=0.01)
    assert 0.0015 < fit.strain_lo - offset_mm / 25.0 < 0.006 and 0.015 < fit.strain_hi - offset_mm / 25.0 < 0.025


def test_every_window_s_line_is_the_direct_least_squares_line():
    """Slope and RMS of every window, at window lengths from 2 samples to more than a block of work,
    at the blocks' seams and the curve's end, as a direct least-squares fit gives them."""
    n = 300_000
    _, ext, force = sx.curve(E=E, gauge=25.0, area=10.0, n=n)
    x, y = ext / 25.0 + 4.0, force / 10.0                   # a strain offset too
    moves, rng = tensile._moves(x), np.random.default_rng(0)
    for L in (2, 10, 333, 3000, 70_000, n):
        sums = tensile._block_sums(x, y, tensile._block(L, n), moves)
        slope, rms = tensile._windows(sums, L)
        assert len(slope) == n - L + 1 and (L == 2 or (rms > 0).all())    # (two samples are a line)
        B = sums[0].shape[2] - 1
        starts = {0, n - L} | {int(k) for k in rng.integers(0, n - L + 1, 40)} | \
            {k for k in (B - L, B - L + 1, B - 1, B, 2 * B - L + 1) if 0 <= k <= n - L}
        for k in sorted(starts):
            xs, ys = x[k:k + L] - x[k:k + L].mean(), y[k:k + L] - y[k:k + L].mean()
            m = float((xs * ys).sum() / (xs * xs).sum())
            r = float(np.sqrt(((ys - m * xs) ** 2).mean()))
            assert slope[k] == pytest.approx(m, rel=1e-6, abs=1e-6 * E), (L, k)
            assert rms[k] == pytest.approx(r, rel=1e-6, abs=1e-6), (L, k)


def test_a_window_the_direct_fit_does_not_bear_out_is_refused():
    """The guard behind the automatic window: a slope or residual that a direct fit of the window's
    samples does not give is refused in one line, nothing stored (the 1 M-sample curve's seed had
    -1.8e6 MPa and RMS 0 from the sums, 0.057 MPa directly)."""
    _, ext, force = sx.curve(E=E, gauge=25.0, area=10.0, n=2000)
    x, y = ext / 25.0, force / 10.0
    m = float(np.polyfit(x[500:550], y[500:550], 1)[0])
    tensile._check_window(x, y, 500, 50, m, 0.2, "w", "seed")          # borne out: no error
    for slope, tol in ((-1.8e6, 0.2), (None, 1e-3)):
        with pytest.raises(UserError) as e:
            tensile._check_window(x, y, 500, 50, slope, tol, "w", "seed")
        assert "direct fit" in str(e.value) and "give a window" in str(e.value) and "\n" not in str(e.value)


# --------------------------------------------------------------------------
# export shapes

def _bluehill_lines(meta, t, ext, force):
    return meta + ["", '"Time","Extension","Load"', '"(s)","(mm)","(N)"'] + \
        [f'"{a:.5f}","{b:.6f}","{c:.5f}"' for a, b, c in zip(t, ext, force)]


@pytest.mark.parametrize("meta", [['"Load cell","2530-5kN"', '"Operator","J. Doe"'],
                                  ['"Test Run Name:","Specimen 3"', '"Load Cell:","100 N"'],
                                  ['"Note","pre-dried; 24 h at 50 C"', '"Sample","a;b;c"']])
def test_metadata_naming_a_load_or_holding_semicolons_is_not_the_header(tmp_path, meta):
    t, ext, force = sx.curve()
    p = tmp_path / "m.csv"
    p.write_text("\n".join(['"Results Table 1"', *_bluehill_lines(meta, t, ext, force)]) + "\n")
    c = tensile.read_export(str(p))
    assert c.columns == {"time": "time (s)", "extension": "extension (mm)", "force": "load (N)"}
    np.testing.assert_allclose(c.force, force, atol=1e-4)
    key = meta[1].split(",")[0].strip('"').rstrip(":")
    assert c.meta[key] == meta[1].split(",", 1)[1].strip('"')


@pytest.mark.parametrize("encoding, bom", [("utf-16", True), ("utf-16-le", False), ("utf-16-be", False)])
def test_utf16_exports_are_read(tmp_path, encoding, bom):
    t, ext, force = sx.curve()
    text = "\r\n".join(_bluehill_lines(['"Results Table 1"', '"Specimen label","S1 µ"'], t, ext, force)) + "\r\n"
    p = tmp_path / "u16.csv"
    p.write_bytes(text.encode(encoding))
    assert p.read_bytes()[:2] in ((b"\xff\xfe", b"\xfe\xff") if bom else (b'"\x00', b'\x00"'))
    c = tensile.read_export(str(p))
    assert c.format == "bluehill" and c.meta["Specimen label"] == "S1 µ"
    np.testing.assert_allclose(c.force, force, atol=1e-4)


def test_binary_file_is_refused_in_one_line(tmp_path):
    p = tmp_path / "x.csv"
    p.write_bytes(b"\x7fELF\x02\x01\x01\x00" + bytes(range(256)) * 8)
    with pytest.raises(UserError, match=r"x.csv: binary data \(NUL bytes\)"):
        tensile.read_export(str(p))


def test_a_results_table_is_refused(tmp_path):
    p = tmp_path / "results.csv"
    p.write_text('"Results Table 1"\n"Specimen label","Modulus","Maximum Load","Tensile strain at Break"\n'
                 '"","(MPa)","(N)","(%)"\n' + "".join(f'"S{k}","1200.{k}","15{k}.5","3.{k}"\n' for k in range(12)))
    with pytest.raises(UserError) as e:
        tensile.read_export(str(p))
    msg = str(e.value)
    assert f"{p}:2: a results table" in msg and "Maximum Load" in msg and "\n" not in msg


def test_zwick_standard_travel_is_the_extension(tmp_path):
    t, ext, force = sx.curve()
    p = tmp_path / "z.csv"
    p.write_text("Test time;Standard travel;Standard force\ns;mm;N\n"
                 + "".join(f"{a:.4f};{b:.6f};{c:.4f}\n".replace(".", ",") for a, b, c in zip(t, ext, force)))
    c = tensile.read_export(str(p))
    assert c.columns["extension"] == "standard travel (mm)"
    np.testing.assert_allclose(c.extension, ext, atol=1e-6)


@given(v=st.floats(-1e7, 1e7, allow_nan=False), decimals=st.integers(1, 4))
def test_thousands_separators_in_both_styles(v, decimals):
    """'1,018.888' and '1.018,888' are 1018.888 (in a file of '.', or of ',' decimals); a lone
    decimal comma stays one; a grouping that is no thousands grouping is refused."""
    us = f"{v:,.{decimals}f}"
    eu = us.replace(",", "X").replace(".", ",").replace("X", ".")
    want = float(f"{v:.{decimals}f}")
    assert tensile._number(us, ".") == want and tensile._number(f'"{us}"', ".") == want
    assert tensile._number(eu, ",") == want
    if abs(v) < 1000:
        assert tensile._number(eu, ",") == tensile._number(eu) == want


@pytest.mark.parametrize("text", ["1.2.3,4", "12,34.5", "1,0000.5", "1.018,8,8"])
def test_bad_groupings_are_not_numbers(text):
    for point in (",", ".", None):
        with pytest.raises(ValueError):
            tensile._number(text, point)


def test_one_test_has_no_spread():
    mean, sd, n = tensile.group_stats([1200.0])
    assert (mean, n) == (1200.0, 1) and np.isnan(sd)


# --------------------------------------------------------------------------
# the tester's exports (/tmp/t5/lab): strain sources, signs, layouts, decimal marks, units

def _rows(t, ext, force, cols, sep=",", quote='"'):
    """Data rows of (time, extension, load) and strains: ``cols`` maps a header cell to the values."""
    return [sep.join(f"{quote}{v}{quote}" for v in vals)
            for vals in zip(*[[f"{x:.6f}" for x in col] for col in [t, ext, force, *cols]])]


@pytest.mark.parametrize("head, units, crosshead_first", [
    # Bluehill: "(Extension)" in the header's own brackets, the unit in the units row
    ('"Time","Extension","Load","Tensile strain (Extension)","Tensile strain (Strain 1)"',
     '"(s)","(mm)","(N)","(%)","(%)"', True),
    ('"Time","Extension","Load","Tensile strain (Strain 1)","Tensile strain (Extension)"',
     '"(s)","(mm)","(N)","(%)","(%)"', False),
    ('"Time (s)","Extension (mm)","Load (N)","Tensile strain (Extension) (%)","Tensile strain (Extensometer) (%)"',
     None, True),
    # ZwickRoell: "Nominal strain" from the crosshead, "Strain" the extensometer's
    ('"Test time","Standard travel","Standard force","Nominal strain","Strain"', '"s","mm","N","%","%"', True),
])
def test_an_extensometer_strain_wins_over_a_crosshead_strain_in_the_same_file(tmp_path, head, units, crosshead_first):
    """A crosshead strain (over the machine's gauge length of 57.8 mm, not the specimen's 25) was
    taken because it came first: 3462 MPa stored instead of 1497 from the extensometer beside it."""
    t, ext, force = sx.curve(E=1500.0, gauge=25.0, area=10.0)
    ext_strain, xh_strain = 100 * ext / 25.0, 100 * ext / 57.8
    cols = [xh_strain, ext_strain] if crosshead_first else [ext_strain, xh_strain]
    p = tmp_path / "two.csv"
    p.write_text("\n".join([head] + ([units] if units else []) + _rows(t, ext, force, cols)) + "\n")
    c = tensile.read_export(str(p))
    np.testing.assert_allclose(c.strain, ext / 25.0, atol=1e-7)
    assert tensile.strain_source(c) == "strain"
    assert tensile.fit_modulus(c, 25.0, 10.0).modulus_mpa == pytest.approx(1500.0, rel=0.01)


def test_a_crosshead_strain_alone_is_used_and_named_so(tmp_path):
    t, ext, force = sx.curve(E=1500.0, gauge=25.0, area=10.0)
    p = tmp_path / "xh.csv"
    p.write_text("\n".join(['"Time","Extension","Load","Tensile strain (Extension)"', '"(s)","(mm)","(N)","(%)"']
                           + _rows(t, ext, force, [100 * ext / 57.8])) + "\n")
    c = tensile.read_export(str(p))
    assert c.columns["strain"] == "tensile strain (extension) (%)"
    assert tensile.strain_source(c) == "crosshead strain"
    assert tensile.fit_modulus(c, 25.0, 10.0).modulus_mpa == pytest.approx(1500.0 * 57.8 / 25.0, rel=0.01)
    # The lab log's export says it from the stored columns alone, as from the curve.
    assert tensile.strain_source_of(c.columns) == "crosshead strain"
    assert tensile.strain_source_of({"strain": "tensile strain (strain 1) (%)"}) == "strain"
    assert tensile.strain_source_of({"force": "load (N)"}) == "extension"


def test_compression_on_a_falling_absolute_position_with_negative_load():
    """The crosshead's position falls from 50 mm and the load is negative: the medians (strain ~2,
    stress < 0) flipped nothing and the fit stored 612 MPa from the soft tail, exit 0."""
    _, ext, force = sx.curve(E=1500.0, gauge=25.0, area=10.0)
    c = tensile.Curve(path="comp", format="generic", force=-force, extension=50.0 - ext)
    assert tensile.fit_modulus(c, 25.0, 10.0).modulus_mpa == pytest.approx(1500.0, rel=0.01)
    # a falling position with a positive load, or the reverse, stays refused: the signs disagree
    for f, e in ((force, 50.0 - ext), (force, -ext)):
        with pytest.raises(UserError, match="not positive"):
            tensile.fit_modulus(tensile.Curve(path="x", format="generic", force=f, extension=e), 25.0, 10.0)


def test_specimens_side_by_side_are_refused(tmp_path):
    t, ext, force = sx.curve()
    p = tmp_path / "side.csv"
    p.write_text("\n".join(['"Time","Extension","Load","Time","Extension","Load"',
                            '"(s)","(mm)","(N)","(s)","(mm)","(N)"'] + _rows(t, ext, force, [t, ext, 2 * force])) + "\n")
    with pytest.raises(UserError) as e:
        tensile.read_export(str(p))
    msg = str(e.value)
    assert f"{p}:1: the columns time, extension, load repeat" in msg and "one specimen per file" in msg
    assert "\n" not in msg


def test_a_results_table_before_the_raw_data_is_passed_over(tmp_path):
    t, ext, force = sx.curve()
    p = tmp_path / "rr.csv"
    p.write_text("\n".join(['"Results Table 1"', '"","Maximum Load","Tensile strain at Maximum Load"',
                            '"","(N)","(%)"', '"1","412.93","5.00"', "", '"Time","Extension","Load"',
                            '"(s)","(mm)","(N)"'] + _rows(t, ext, force, [])) + "\n")
    c = tensile.read_export(str(p))
    assert c.format == "bluehill" and c.columns["force"] == "load (N)"
    np.testing.assert_allclose(c.force, force, atol=1e-6)


@pytest.mark.parametrize("fmt, sep, dec", [("{:,.0f}", ",", "."), ("{:,.0f}", ";", ",")])
def test_whole_thousands_take_the_file_s_decimal_mark(tmp_path, fmt, sep, dec):
    """Loads in whole newtons with thousands separators ('1,042' among '.' decimals; '1.042' among
    ',' decimals) were read as 1.042 N, value by value."""
    t, ext, force = sx.curve(E=1500.0, gauge=25.0, area=10.0)
    force = force * 3
    swap = str.maketrans(",.", ".,")
    loads = [fmt.format(f) if dec == "." else fmt.format(f).translate(swap) for f in force]
    rows = [sep.join([f"{a:.4f}".replace(".", dec), f"{b:.5f}".replace(".", dec), f'"{v}"'])
            for a, b, v in zip(t, ext, loads)]
    p = tmp_path / "ints.csv"
    p.write_text("\n".join([sep.join(["Time (s)", "Extension (mm)", "Load (N)"])] + rows) + "\n")
    assert any(len(v) == 5 for v in loads)                     # (some loads are over 1000 N)
    c = tensile.read_export(str(p))
    np.testing.assert_allclose(c.force, np.round(force), atol=1e-9)


@pytest.mark.parametrize("rows, line, words", [
    (["1,042", "2,000", "3,500"], 3, "'1,042' in the force column may be 1.042 or 1042"),
    (["1.5", "2,5", "3.5"], 4, "'2,5' in the force column has a decimal comma, but '1.5'"),
])
def test_an_undecided_or_mixed_decimal_mark_is_refused(tmp_path, rows, line, words):
    p = tmp_path / "m.csv"
    p.write_text('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n'
                 + "".join(f'"{i}","{i}","{v}"\n' for i, v in enumerate(rows + ["4", "5"])))
    with pytest.raises(UserError) as e:
        tensile.read_export(str(p))
    assert f"{p}:{line}: " in str(e.value) and words in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("unit, factor", [("MN", 1e6), ("mN", 1e-3), ("kN", 1e3), ("KN", 1e3), ("N", 1.0),
                                          ("Newtons", 1.0)])
def test_force_units_are_read_in_their_case(unit, factor):
    """'MN' was lowercased into 'mn', millinewtons: a modulus 1e9 too small, stored."""
    assert tensile._unit_factor("force", unit, "w") == factor


@pytest.mark.parametrize("role, unit, factor", [("time", "Min", 60.0), ("extension", "Mm", 1.0),
                                                ("stress", "Mpa", 1.0), ("time", "Sec", 1.0)])
def test_a_capitalised_unit_is_read_as_the_word_it_capitalises(role, unit, factor):
    """'Min' (minutes) and 'Mm' (millimetres) as a header capitalises them were refused with the
    rule that keeps 'mPa' from being read as MPa."""
    assert tensile._unit_factor(role, unit, "w") == factor


@pytest.mark.parametrize("role, unit, words", [("force", "mn", "may be MN or mN"),
                                               ("stress", "mPa", "is not a unit of stress")])
def test_a_unit_that_case_leaves_open_or_no_test_reads_is_refused(role, unit, words):
    with pytest.raises(UserError, match=words):
        tensile._unit_factor(role, unit, "w")
    assert tensile._unit_factor("stress", "MPA", "w") == tensile._unit_factor("stress", "mpa", "w") == 1.0
