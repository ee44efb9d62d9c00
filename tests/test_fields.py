"""Tests of slicer.fields: values, clamping, bounds, CLI/TOML forms, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from PIL import Image as PILImage

from slicer import fields as F
from slicer.errors import UserError
from slicer.fields import constant, load_fields, merge, parse_field_arg

# --------------------------------------------------------------------------
# helpers


def pts(*p):
    return np.array(p, dtype=np.float64).reshape(-1, 3)


def write_toml(tmp_path, text, name="fields.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def box_points(box, rng, n=400):
    """Random points in a box, plus its 8 corners."""
    lo, hi = np.array(box[:3]), np.array(box[3:])
    inner = lo + rng.random((n, 3)) * (hi - lo)
    corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.vstack([inner, corners])


def assert_contains(field, box, p):
    lo, hi = field.bounds(box)
    v = field(p)
    assert lo <= hi
    assert np.all(v >= lo), (lo, v.min())
    assert np.all(v <= hi), (hi, v.max())


coord = st.floats(-100, 100, allow_nan=False, allow_infinity=False)
value = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(coord, coord, coord)


@st.composite
def boxes(draw):
    a = draw(vec3)
    size = draw(st.tuples(*[st.floats(0, 80, allow_nan=False)] * 3))
    return tuple(a) + tuple(x + s for x, s in zip(a, size))


def csv(v):
    return ",".join(repr(float(x)) for x in v)


# --------------------------------------------------------------------------
# constant


def test_constant_values_bounds_describe():
    f = constant(0.6)
    assert np.array_equal(f(pts([0, 0, 0], [1e6, -3, 2])), [0.6, 0.6])
    assert f.bounds((0, 0, 0, 10, 10, 10)) == (0.6, 0.6)
    assert f.is_constant()
    assert "0.6" in f.describe()
    assert isinstance(f, F.Field)


def test_a_constant_field_is_shown_as_its_parameter():
    """A field of one value everywhere is that parameter (docs/fields.md): the foam's description
    (the G-code header, ``foam check``, the lab's specimens) gives that value for the parameter, not
    its default beside the field; a field that varies leaves the parameter as it was."""
    from slicer.foam import make_foam

    one = make_foam("cone", {}, dict([parse_field_arg("mu=0.5")])).describe()
    assert one["mu"] == 0.5 and one["field mu"] == "constant 0.5"
    graded = make_foam("cone", {}, dict([parse_field_arg("mu=linear from=0,0,0 to=0,0,30 values=0.4,0.8")]))
    assert graded.describe()["mu"] == 0.6
    beams = make_foam("knearest", {}, dict([parse_field_arg("stretch=2")])).describe()
    assert beams["stretch"] == 2.0


def test_call_shapes_and_dtype():
    f = parse_field_arg("mu=linear from=0,0,0 to=0,0,30 values=0.4,0.8")[1]
    v = f(np.zeros((5, 3), dtype=np.float32))
    assert v.shape == (5,) and v.dtype == np.float64
    assert f(np.zeros((0, 3))).shape == (0,)
    assert f([0.0, 0.0, 15.0]).shape == ()
    with pytest.raises(ValueError):
        f(np.zeros((4, 2)))


def test_constant_rejects_non_finite():
    for bad in (math.nan, math.inf, "0.5"):
        with pytest.raises(UserError):
            constant(bad)


# --------------------------------------------------------------------------
# linear


def test_linear_values_and_clamping():
    _, f = parse_field_arg("mu=linear from=0,0,0 to=0,0,30 values=0.4,0.8")
    v = f(pts([0, 0, 0], [0, 0, 30], [0, 0, 15], [0, 0, 7.5], [55, -9, 15],
              [0, 0, -5], [0, 0, 100]))
    np.testing.assert_allclose(v, [0.4, 0.8, 0.6, 0.5, 0.6, 0.4, 0.8], rtol=0, atol=1e-15)
    assert f.describe() == "linear z 0..30 mm: 0.4..0.8"
    assert not f.is_constant()


def test_linear_oblique_projects_on_segment():
    _, f = parse_field_arg("a=linear from=10,0,0 to=20,10,0 values=0,1")
    # (20, 0, 0) projects onto the middle of the segment
    np.testing.assert_allclose(f(pts([20, 0, 0], [10, 10, 5], [0, 0, 0], [40, 40, 0])),
                               [0.5, 0.5, 0.0, 1.0], atol=1e-15)
    assert "(10,0,0)->(20,10,0)" in f.describe()


def test_linear_stops_piecewise():
    _, f = parse_field_arg("a=linear from=0,0,0 to=10,0,0 values=0,1,0.5 stops=0,0.2,1")
    x = np.array([0, 1, 2, 6, 10, 12.0])
    v = f(np.c_[x, np.zeros(6), np.zeros(6)])
    np.testing.assert_allclose(v, [0, 0.5, 1, 0.75, 0.5, 0.5], atol=1e-15)
    # the peak at the inner stop is inside the bounds of a box around it
    assert f.bounds((1, 0, 0, 6, 1, 1)) == pytest.approx((0.5, 1.0), abs=1e-12)
    assert "at t=0,0.2,1" in f.describe()


def test_linear_more_values_default_evenly_spaced():
    _, f = parse_field_arg("a=linear from=0,0,0 to=0,20,0 values=0,1,0")
    np.testing.assert_allclose(f(pts([0, 5, 0], [0, 10, 0], [0, 15, 0])), [0.5, 1, 0.5])


def test_linear_stops_not_at_ends_clamp_to_end_values():
    _, f = parse_field_arg("a=linear from=0,0,0 to=10,0,0 values=2,4 stops=0.2,0.8")
    np.testing.assert_allclose(f(pts([0, 0, 0], [2, 0, 0], [5, 0, 0], [9, 0, 0])),
                               [2, 2, 3, 4])


def test_linear_bounds_tight_and_exact_when_clamped():
    _, f = parse_field_arg("mu=linear from=0,0,0 to=0,0,30 values=0.4,0.8")
    assert f.bounds((0, 0, 0, 40, 40, 15)) == pytest.approx((0.4, 0.6), abs=1e-12)
    assert f.bounds((-5, -5, 40, 5, 5, 50)) == (0.8, 0.8)
    assert f.bounds((-5, -5, -20, 5, 5, -1)) == (0.4, 0.4)
    assert f.bounds((0, 0, -10, 1, 1, 100)) == (0.4, 0.8)


@settings(max_examples=200, deadline=None)
@given(a=vec3, b=vec3, v=st.tuples(value, value), box=boxes(), seed=st.integers(0, 2**32 - 1))
def test_linear_bounds_contain_and_tight(a, b, v, box, seed):
    assume(np.linalg.norm(np.subtract(a, b)) > 1e-3)
    _, f = parse_field_arg(f"f=linear from={csv(a)} to={csv(b)} values={csv(v)}")
    p = box_points(box, np.random.default_rng(seed))
    assert_contains(f, box, p)
    # two values: the extremes are taken at corners
    lo, hi = f.bounds(box)
    corner_v = f(p[-8:])
    tol = 1e-9 * (1 + abs(v[0]) + abs(v[1]))
    assert lo == pytest.approx(corner_v.min(), abs=tol)
    assert hi == pytest.approx(corner_v.max(), abs=tol)


@settings(max_examples=150, deadline=None)
@given(a=vec3, b=vec3, vals=st.lists(value, min_size=2, max_size=6), box=boxes(),
       seed=st.integers(0, 2**32 - 1), data=st.data())
def test_linear_stops_bounds_contain(a, b, vals, box, seed, data):
    assume(np.linalg.norm(np.subtract(a, b)) > 1e-3)
    cuts = sorted(data.draw(st.lists(st.floats(0, 1), min_size=len(vals),
                                     max_size=len(vals), unique=True)))
    assume(all(y - x > 1e-6 for x, y in zip(cuts, cuts[1:])))
    _, f = parse_field_arg(f"f=linear from={csv(a)} to={csv(b)} values={csv(vals)} "
                           f"stops={csv(cuts)}")
    assert_contains(f, box, box_points(box, np.random.default_rng(seed)))


# --------------------------------------------------------------------------
# radial


def test_radial_sphere_values_and_clamping():
    _, f = parse_field_arg("density=radial center=20,20,0 radius=15 values=1,0")
    v = f(pts([20, 20, 0], [20, 20, 7.5], [29, 32, 0], [20, 20, -15], [100, 0, 0]))
    np.testing.assert_allclose(v, [1, 0.5, 0, 0, 0], atol=1e-15)
    assert f.describe() == "radial center (20,20,0) r 15 mm: 1..0"


def test_radial_cylinder_ignores_z():
    _, f = parse_field_arg("density=radial center=20,20,0 radius=15 values=1,0 axis=z")
    v = f(pts([20, 20, 0], [20, 20, 500], [27.5, 20, -30], [20, 12.5, 9]))
    np.testing.assert_allclose(v, [1, 1, 0.5, 0.5], atol=1e-15)
    _, fx = parse_field_arg("d=radial center=0,0,0 radius=10 values=0,1 axis=x")
    np.testing.assert_allclose(fx(pts([99, 0, 5], [-7, 6, 8])), [0.5, 1.0])


def test_radial_bounds_tight():
    _, f = parse_field_arg("d=radial center=20,20,0 radius=15 values=1,0 axis=z")
    # box holding the axis: the center value is attained
    assert f.bounds((15, 15, 0, 25, 25, 10)) == pytest.approx(
        (1 - math.hypot(5, 5) / 15, 1.0), abs=1e-12)
    # box entirely beyond the radius: exactly the outer value
    assert f.bounds((0, 0, 0, 3, 3, 10)) == (0.0, 0.0)


@settings(max_examples=200, deadline=None)
@given(c=vec3, r=st.floats(0.01, 200), v=st.tuples(value, value),
       axis=st.sampled_from([None, "x", "y", "z"]), box=boxes(),
       seed=st.integers(0, 2**32 - 1))
def test_radial_bounds_contain_and_tight(c, r, v, axis, box, seed):
    text = f"f=radial center={csv(c)} radius={r!r} values={csv(v)}"
    if axis:
        text += f" axis={axis}"
    _, f = parse_field_arg(text)
    p = box_points(box, np.random.default_rng(seed))
    assert_contains(f, box, p)
    # tight: extremes at the box point nearest to the center and a far corner
    lo_b, hi_b = np.array(box[:3]), np.array(box[3:])
    c3 = np.array(c)
    if axis:
        k = "xyz".index(axis)
        c3[k] = lo_b[k]
    near = np.clip(c3, lo_b, hi_b)
    cand = f(np.vstack([near, p[-8:]]))
    tol = 1e-9 * (1 + abs(v[0]) + abs(v[1]))
    lo, hi = f.bounds(box)
    assert lo == pytest.approx(cand.min(), abs=tol)
    assert hi == pytest.approx(cand.max(), abs=tol)


# --------------------------------------------------------------------------
# image


def gray8(tmp_path, name="img.png"):
    # 3 rows x 4 columns, distinct grays; row 0 is the top of the picture
    a = np.array([[0, 20, 40, 60],
                  [80, 100, 120, 140],
                  [160, 180, 200, 255]], dtype=np.uint8)
    PILImage.fromarray(a, mode="L").save(tmp_path / name)
    return a.astype(np.int64)


def test_image_orientation_row0_is_y_max(tmp_path):
    a = gray8(tmp_path)
    # box 40 x 30 mm: pixels are 10 x 10 mm, centres at x 5..35, y 5..25
    _, f = parse_field_arg(f"s=image file={tmp_path / 'img.png'} box=0,0,40,30 range=0,255")
    for r in range(3):
        for c in range(4):
            x, y = 5 + 10 * c, 25 - 10 * r
            assert f(pts([x, y, 0]))[0] == pytest.approx(a[r, c], abs=1e-9), (r, c)
    # top-left corner of the box (x0, y1) shows pixel (0, 0): black
    assert f(pts([0, 30, 0]))[0] == 0
    # bottom-right (x1, y0) shows the last pixel: white
    assert f(pts([40, 0, 0]))[0] == 255


def test_image_bilinear_clamp_and_range(tmp_path):
    a = gray8(tmp_path)
    _, f = parse_field_arg(f"s=image file={tmp_path / 'img.png'} box=0,0,40,30 range=0.3,1.0")

    def m(g):
        return 0.3 + 0.7 * g / 255

    # midway between pixel centres (0,0) and (0,1): x=10, y=25
    assert f(pts([10, 25, 0]))[0] == pytest.approx(m((a[0, 0] + a[0, 1]) / 2))
    # centre of four pixels (rows 0-1, cols 1-2): x=20, y=20
    assert f(pts([20, 20, 7]))[0] == pytest.approx(m(a[:2, 1:3].mean()))
    # clamped outside: far left of row 1 -> pixel (1, 0); far below -> last row
    assert f(pts([-100, 15, 0]))[0] == pytest.approx(m(a[1, 0]))
    assert f(pts([20, -100, 0]))[0] == pytest.approx(m((a[2, 1] + a[2, 2]) / 2))
    # inside the box but within half a pixel of its edge: the edge pixel
    assert f(pts([1, 29, 0]))[0] == 0.3
    # ends exact
    assert f(pts([0, 30, 0]))[0] == 0.3 and f(pts([40, 0, 0]))[0] == 1.0
    assert f.bounds((-50, -50, 0, 90, 90, 1)) == (0.3, 1.0)
    # a box that only sees the top-left 2x2 pixels
    lo, hi = f.bounds((0, 20, 0, 10, 30, 5))
    assert (lo, hi) == pytest.approx((m(a[:2, :2].min()), m(a[:2, :2].max())))
    assert "4x3 px" in f.describe()


def test_image_inverted_range(tmp_path):
    gray8(tmp_path)
    _, f = parse_field_arg(f"s=image file={tmp_path / 'img.png'} box=0,0,40,30 range=1,0")
    assert f(pts([0, 30, 0]))[0] == 1.0 and f(pts([40, 0, 0]))[0] == 0.0
    assert f.bounds((0, 0, 0, 40, 30, 1)) == (0.0, 1.0)


def test_image_16bit_and_rgb(tmp_path):
    a = np.array([[0, 65535], [32768, 16384]], dtype=np.uint16)
    PILImage.fromarray(a).save(tmp_path / "g16.png")
    _, f = parse_field_arg(f"s=image file={tmp_path / 'g16.png'} box=0,0,2,2")
    assert f.describe().count("65535") == 1
    np.testing.assert_allclose(f(pts([0.5, 1.5, 0], [1.5, 1.5, 0], [0.5, 0.5, 0])),
                               [0, 1, 32768 / 65535])
    rgb = np.zeros((1, 2, 3), dtype=np.uint8)
    rgb[0, 1] = 255
    PILImage.fromarray(rgb, mode="RGB").save(tmp_path / "rgb.png")
    _, g = parse_field_arg(f"s=image file={tmp_path / 'rgb.png'} box=0,0,2,1")
    np.testing.assert_allclose(g(pts([0.5, 0.5, 0], [1.5, 0.5, 0])), [0, 1])


def test_image_z_slab_with_outside(tmp_path):
    gray8(tmp_path)
    _, f = parse_field_arg(f"s=image file={tmp_path / 'img.png'} box=0,0,40,30 "
                           "range=0,1 z=0,10 outside=0.5")
    v = f(pts([0, 30, 5], [0, 30, 10], [0, 30, 10.01], [0, 30, -1]))
    np.testing.assert_allclose(v, [0, 0, 0.5, 0.5])
    assert f.bounds((0, 20, 0, 10, 30, 10)) == pytest.approx((0, 100 / 255))
    assert f.bounds((0, 20, 20, 10, 30, 30)) == (0.5, 0.5)
    assert f.bounds((0, 20, 5, 10, 30, 30)) == pytest.approx((0, 0.5))
    # z without outside: the image applies at every z
    _, g = parse_field_arg(f"s=image file={tmp_path / 'img.png'} box=0,0,40,30 z=0,10")
    assert g(pts([0, 30, 99]))[0] == 0.0
    assert "z 0..10" in g.describe()


@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(box=boxes(), seed=st.integers(0, 2**32 - 1))
def test_image_bounds_contain(tmp_path, box, seed):
    path = tmp_path / "rand.png"
    if not path.exists():
        rng = np.random.default_rng(7)
        PILImage.fromarray(rng.integers(0, 256, (13, 17), dtype=np.uint8)).save(path)
    _, f = parse_field_arg(f"s=image file={path} box=-20,-10,30,40 range=0.2,0.9 z=0,20 "
                           "outside=0.1")
    assert_contains(f, box, box_points(box, np.random.default_rng(seed)))


@pytest.mark.parametrize("mode, save", [
    ("F", lambda p: PILImage.fromarray(np.array([[0.0, 1.0]], np.float32), mode="F").save(p.with_suffix(".tif"))),
    ("I", lambda p: PILImage.fromarray(np.array([[0, 70000]], np.int32), mode="I").save(p.with_suffix(".tif"))),
    ("CMYK", lambda p: PILImage.new("CMYK", (2, 1)).save(p.with_suffix(".jpg"))),
])
def test_an_image_mode_the_docs_do_not_allow_is_refused_naming_it(tmp_path, mode, save):
    """Float and 32-bit int pictures were cut to 8 bits (a 0..1 float map read as gray 0..1 of 255), a
    CMYK one read as gray: docs/fields.md allows 8- or 16-bit gray and 8-bit colour only."""
    save(tmp_path / "m")
    path = next(tmp_path.glob("m.*"))
    with pytest.raises(UserError) as exc:
        parse_field_arg(f"s=image file={path} box=0,0,2,1")
    check_error(exc, "key 'file'", f"is of Pillow mode {mode}", "give an 8- or 16-bit grayscale PNG")


@pytest.mark.parametrize("mode", ["1", "L", "LA", "P", "RGB", "RGBA", "I;16", "I;16B"])
def test_the_image_modes_the_docs_allow_read_black_and_white(tmp_path, mode):
    img = PILImage.fromarray(np.array([[0, 255]], np.uint8), mode="L").convert(mode if mode != "I;16B" else "L")
    if mode.startswith("I;16"):
        a = np.array([[0, 65535]], ">u2" if mode == "I;16B" else "<u2")
        img = PILImage.frombytes(mode, (2, 1), a.tobytes())
    path = tmp_path / ("m.tif" if mode == "I;16B" else "m.png")        # (PNG keeps I;16B as I;16)
    img.save(path)
    assert PILImage.open(path).mode == mode
    _, f = parse_field_arg(f"s=image file={path} box=0,0,2,1")
    np.testing.assert_array_equal(f(pts([0.5, 0.5, 0], [1.5, 0.5, 0])), [0.0, 1.0])


@pytest.mark.parametrize("ext", ["png", "jpg"])
def test_an_image_is_read_as_its_exif_orientation_shows_it(tmp_path, ext):
    """Orientation 3 (turned 180 degrees): stored black on the left, shown (and read) white on the left."""
    a = np.zeros((8, 16), np.uint8)
    a[:, 8:] = 255
    exif = PILImage.Exif()
    exif[0x0112] = 3
    PILImage.fromarray(a).save(tmp_path / f"turned.{ext}", exif=exif)
    _, f = parse_field_arg(f"s=image file={tmp_path / f'turned.{ext}'} box=0,0,40,20")
    np.testing.assert_allclose(f(pts([2, 10, 0], [38, 10, 0])), [1.0, 0.0], atol=0.05)


@pytest.mark.parametrize("side, ok", [(10, True), (11, False), (15, False)])
def test_an_image_over_the_pixel_limit_is_refused_in_one_line(tmp_path, monkeypatch, recwarn, side, ok):
    """Pillow warned (DecompressionBombWarning) over its own limit and refused twice that as a
    "decompression bomb" with the advice to give an 8-bit PNG: one limit now, MAX_IMAGE_PIXELS
    (docs/fields.md), here 100 pixels, so 11 x 11 is in Pillow's warning band, 15 x 15 past its error."""
    monkeypatch.setattr(PILImage, "MAX_IMAGE_PIXELS", PILImage.MAX_IMAGE_PIXELS)     # put back afterwards
    monkeypatch.setattr(F, "MAX_IMAGE_PIXELS", 100)
    PILImage.fromarray(np.zeros((side, side), np.uint8)).save(tmp_path / "big.png")
    text = f"s=image file={tmp_path / 'big.png'} box=0,0,1,1"
    if ok:
        assert parse_field_arg(text)[1].describe().startswith("image ")
    else:
        with pytest.raises(UserError) as exc:
            parse_field_arg(text)
        check_error(exc, "key 'file'", "has more than 100 pixels, the most an image field reads",
                    "give a smaller picture")
    assert not recwarn.list
    # Pillow's own limit is put back for the process's other pictures (it was left at the field's).
    assert PILImage.MAX_IMAGE_PIXELS == int(1024 * 1024 * 1024 // 4 // 3)


def test_an_image_or_voxels_is_kept_in_its_own_type(tmp_path):
    """A 16-bit picture was read through two int64 copies and a uint8 grid through a float64 copy (and
    its finite mask): eight times the file in memory.  The samples keep their type, the values exact."""
    PILImage.frombytes("I;16", (2, 1), np.array([[0, 65535]], "<u2").tobytes()).save(tmp_path / "g.png")
    _, f = parse_field_arg(f"s=image file={tmp_path / 'g.png'} box=0,0,2,1")
    assert f.grid.data.dtype == np.uint16
    np.save(tmp_path / "u.npy", np.arange(8, dtype=np.uint8).reshape(2, 2, 2))
    _, g = parse_field_arg(f"t=voxels file={tmp_path / 'u.npy'} box=0,0,0,2,2,2")
    assert g.grid.data.dtype == np.uint8
    assert g(pts([1.5, 1.5, 1.5]))[0] == 7.0 and g.bounds((0, 0, 0, 2, 2, 2)) == (0.0, 7.0)
    with pytest.raises(ValueError, match="numeric"):
        F.Voxels(np.array([[["a"]]]), (0, 0, 0, 1, 1, 1))


def test_a_grid_box_thinner_than_1e_6_mm_is_refused():
    """Its samples per mm overflowed to inf, and (x - x0) * inf gave NaN values (docs/fields.md)."""
    with pytest.raises(ValueError, match="at least 1e-06 mm"):
        F.Image(np.zeros((2, 2), np.uint8), 255, (0, 0, 1e-320, 1))
    with pytest.raises(ValueError, match="at least 1e-06 mm"):
        F.Voxels(np.zeros((2, 2, 2)), (0, 0, 0, 1, 5e-324, 1))


def test_a_mapped_field_is_read_through_its_map():
    """slice reads a field drawn on the model through the map back from the placed part (docs/fields.md,
    "The frame"): values at the mapped points, bounds over the mapped box, constancy and text kept."""
    from slicer import mesh

    inner = F.Linear((0, 0, 0), (60, 0, 0), [0.0, 1.0])
    back = mesh.untransform((2, 1, 1), (0, 0, 30))
    f = F.Mapped(inner, back, (5, -3, 0), "the model's frame")
    p = np.random.default_rng(0).uniform(-50, 150, (200, 3))
    np.testing.assert_array_equal(f(p), inner(p @ back.T + np.array([5, -3, 0])))
    # untransform undoes transform: a model vertex scaled and turned comes back to where it was
    m = mesh.box_mesh((60, 30, 1))
    turned = mesh.transform(m, scale=(2, 1, 1), rotate=(0, 0, 30))
    np.testing.assert_allclose(turned.vertices @ back.T, m.vertices, atol=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(50):
        box = tuple(rng.uniform(-40, 0, 3)) + tuple(rng.uniform(1, 80, 3))
        assert_contains(f, box, box_points(box, rng))
    assert not f.is_constant() and F.Mapped(F.Constant(0.5), back, (0, 0, 0), "x").is_constant()
    assert f.describe() == "linear x 0..60 mm: 0..1 (in the model's frame)"


# --------------------------------------------------------------------------
# voxels


def multilinear(x, y, z):
    return 1 + 2 * x - y + 0.5 * z + 0.1 * x * y * z


def make_voxels(tmp_path, name="v.npy"):
    # box 0,0,0 .. 8,6,4 with 4x3x2 cells of 2 mm: centres at 1,3,5,7 / 1,3,5 / 1,3
    cx, cy, cz = np.meshgrid([1, 3, 5, 7.0], [1, 3, 5.0], [1, 3.0], indexing="ij")
    data = multilinear(cx, cy, cz)
    np.save(tmp_path / name, data)
    return data


def test_voxels_trilinear_reproduces_multilinear(tmp_path):
    make_voxels(tmp_path)
    _, f = parse_field_arg(f"t=voxels file={tmp_path / 'v.npy'} box=0,0,0,8,6,4")
    rng = np.random.default_rng(1)
    # inside the hull of the centres trilinear interpolation is exact
    p = np.array([1, 1, 1]) + rng.random((500, 3)) * np.array([6, 4, 2])
    np.testing.assert_allclose(f(p), multilinear(*p.T), rtol=1e-12)
    # outside it, the value is the one at the clamped position
    q = rng.uniform(-10, 20, (500, 3))
    qc = np.clip(q, [1, 1, 1], [7, 5, 3])
    np.testing.assert_allclose(f(q), multilinear(*qc.T), rtol=1e-12)


def test_voxels_indexing_is_ix_iy_iz(tmp_path):
    data = np.zeros((2, 3, 4))
    data[1, 2, 3] = 9.0
    np.save(tmp_path / "one.npy", data)
    _, f = parse_field_arg(f"t=voxels file={tmp_path / 'one.npy'} box=0,0,0,2,3,4")
    assert f(pts([1.5, 2.5, 3.5]))[0] == 9.0
    assert f(pts([0.5, 0.5, 0.5]))[0] == 0.0
    assert f.bounds((0, 0, 0, 1, 1, 1)) == (0.0, 0.0)
    assert f.bounds((1.6, 2.6, 3.6, 5, 5, 5)) == (9.0, 9.0)


def test_voxels_range_rescale_and_int_arrays(tmp_path):
    np.save(tmp_path / "i.npy", np.arange(8, dtype=np.int16).reshape(2, 2, 2) + 10)
    _, f = parse_field_arg(f"t=voxels file={tmp_path / 'i.npy'} box=0,0,0,2,2,2 range=0,1")
    assert f(pts([0.5, 0.5, 0.5]))[0] == 0.0
    assert f(pts([1.5, 1.5, 1.5]))[0] == 1.0
    assert f(pts([0.5, 0.5, 1.5]))[0] == pytest.approx(1 / 7)
    assert f.bounds((0, 0, 0, 2, 2, 2)) == (0.0, 1.0)
    np.save(tmp_path / "u.npy", np.full((2, 2, 2), 3.0))
    _, g = parse_field_arg(f"t=voxels file={tmp_path / 'u.npy'} box=0,0,0,2,2,2 range=0.2,1")
    assert g.is_constant() and g(pts([1, 1, 1]))[0] == 0.2


@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(box=boxes(), seed=st.integers(0, 2**32 - 1), rescale=st.booleans())
def test_voxels_bounds_contain(tmp_path, box, seed, rescale):
    path = tmp_path / "rand.npy"
    if not path.exists():
        np.save(path, np.random.default_rng(3).normal(size=(5, 7, 3)))
    text = f"t=voxels file={path} box=-30,-20,-10,40,50,60"
    if rescale:
        text += " range=1,-1"
    _, f = parse_field_arg(text)
    assert_contains(f, box, box_points(box, np.random.default_rng(seed)))


def test_voxels_bounds_are_the_relevant_data(tmp_path):
    data = np.arange(1000, dtype=np.float64).reshape(10, 10, 10)
    np.save(tmp_path / "r.npy", data)
    _, f = parse_field_arg(f"t=voxels file={tmp_path / 'r.npy'} box=0,0,0,10,10,10")
    # cell centres at k + 0.5: the box 2.5..4.5 in x,y,z touches samples 2..4
    assert f.bounds((2.5, 2.5, 2.5, 4.5, 4.5, 4.5)) == (data[2, 2, 2], data[4, 4, 4])
    assert f.bounds((2.7, 2.7, 2.7, 4.2, 4.2, 4.2)) == (data[2, 2, 2], data[4, 4, 4])
    assert f.bounds((-9, -9, -9, 99, 99, 99)) == (0.0, 999.0)


# --------------------------------------------------------------------------
# TOML and CLI forms


def test_toml_all_kinds(tmp_path):
    (tmp_path / "maps").mkdir()
    gray8(tmp_path / "maps")
    make_voxels(tmp_path)
    path = write_toml(tmp_path, """
zeta = 0.6
stretch = 2

[mu]
type = "linear"
from = [0, 0, 0]
to = [0, 0, 30]
values = [0.4, 0.8]

[density]
type = "constant"
value = 0.5

[theta]
type = "radial"
center = [20, 20, 0]
radius = 15
values = [1, 0]
axis = "z"

[sigma]
type = "image"
file = "maps/img.png"
box = [0, 0, 40, 30]
range = [0.3, 1.0]

[angle]
type = "voxels"
file = "v.npy"
box = [0, 0, 0, 8, 6, 4]
""")
    fields = load_fields(path)
    assert list(fields) == ["zeta", "stretch", "mu", "density", "theta", "sigma", "angle"]
    assert fields["zeta"].is_constant() and fields["zeta"](pts([1, 2, 3]))[0] == 0.6
    assert fields["stretch"](pts([0, 0, 0]))[0] == 2.0
    assert fields["mu"](pts([0, 0, 15]))[0] == pytest.approx(0.6)
    assert fields["density"].bounds((0, 0, 0, 1, 1, 1)) == (0.5, 0.5)
    assert fields["theta"](pts([20, 20, 99]))[0] == 1.0
    assert fields["sigma"](pts([0, 30, 0]))[0] == 0.3
    assert fields["angle"](pts([1, 1, 1]))[0] == pytest.approx(multilinear(1, 1, 1))


def test_toml_paths_relative_to_toml_folder(tmp_path, monkeypatch):
    sub = tmp_path / "job"
    sub.mkdir()
    gray8(sub)
    path = write_toml(sub, '[s]\ntype = "image"\nfile = "img.png"\nbox = [0, 0, 40, 30]\n')
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert load_fields(path)["s"](pts([40, 0, 0]))[0] == 1.0
    # on the command line, relative paths start from the current folder
    monkeypatch.chdir(sub)
    assert parse_field_arg("s=image file=img.png box=0,0,40,30")[1](pts([40, 0, 0]))[0] == 1.0


def same_field(f, g, box=(-50, -50, -50, 80, 80, 80)):
    p = np.random.default_rng(0).uniform(-60, 90, (300, 3))
    np.testing.assert_array_equal(f(p), g(p))
    assert f.bounds(box) == g.bounds(box)
    assert f.bounds((5, 5, 5, 10, 10, 10)) == g.bounds((5, 5, 5, 10, 10, 10))
    assert type(f) is type(g)
    if f.kind in ("image", "voxels"):  # described by the file name as written
        assert f.describe().split(" ", 2)[2] == g.describe().split(" ", 2)[2]
    else:
        assert f.describe() == g.describe()


def test_cli_and_toml_give_equal_fields(tmp_path):
    gray8(tmp_path)
    make_voxels(tmp_path)
    path = write_toml(tmp_path, """
c = 0.6
[mu]
type = "linear"
from = [0, 0, 0]
to = [0, 0, 30]
values = [0.4, 0.6, 0.8]
stops = [0, 0.25, 1]
[density]
type = "radial"
center = [20, 20, 0]
radius = 15
values = [1, 0]
axis = "z"
[sigma]
type = "image"
file = "img.png"
box = [0, 0, 40, 40]
range = [0.3, 1.0]
z = [0, 30]
outside = 0.2
[theta]
type = "voxels"
file = "v.npy"
box = [0, 0, 0, 40, 40, 30]
range = [0, 90]
""")
    toml = load_fields(path)
    d = tmp_path
    cli = dict(parse_field_arg(t) for t in [
        "c=0.6",
        "mu=linear from=0,0,0 to=0,0,30 values=0.4,0.6,0.8 stops=0,0.25,1",
        "density=radial center=20,20,0 radius=15 values=1,0 axis=z",
        f"sigma=image file={d / 'img.png'} box=0,0,40,40 range=0.3,1.0 z=0,30 outside=0.2",
        f"theta=voxels file='{d / 'v.npy'}' box=0,0,0,40,40,30 range=0,90",
    ])
    assert set(cli) == set(toml)
    for name in toml:
        same_field(toml[name], cli[name])
    # "NAME=constant value=v" is the long form of "NAME=v"
    same_field(parse_field_arg("c=constant value=0.6")[1], toml["c"])


@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(a=vec3, b=vec3, c=vec3, r=st.floats(0.01, 100), v=st.tuples(value, value))
def test_cli_toml_equal_property(tmp_path, a, b, c, r, v):
    assume(np.linalg.norm(np.subtract(a, b)) > 1e-3)
    path = write_toml(tmp_path, f"""
[lin]
type = "linear"
from = [{csv(a)}]
to = [{csv(b)}]
values = [{csv(v)}]
[rad]
type = "radial"
center = [{csv(c)}]
radius = {r!r}
values = [{csv(v)}]
""")
    toml = load_fields(path)
    same_field(toml["lin"], parse_field_arg(f"lin=linear from={csv(a)} to={csv(b)} "
                                            f"values={csv(v)}")[1])
    same_field(toml["rad"], parse_field_arg(f"rad=radial center={csv(c)} radius={r!r} "
                                            f"values={csv(v)}")[1])


def test_cli_quoted_file_with_spaces(tmp_path):
    gray8(tmp_path, "my map.png")
    name, f = parse_field_arg(f"s=image file='{tmp_path / 'my map.png'}' box=0,0,4,3")
    assert name == "s" and f(pts([4, 0, 0]))[0] == 1.0


def test_merge_later_wins():
    a = {"mu": constant(1), "density": constant(0.5)}
    b = {"mu": constant(2)}
    m = merge(a, b)
    assert m["mu"](pts([0, 0, 0]))[0] == 2 and m["density"](pts([0, 0, 0]))[0] == 0.5
    assert a["mu"](pts([0, 0, 0]))[0] == 1  # inputs untouched
    assert merge() == {}
    with pytest.raises(TypeError):
        merge({"mu": 0.5})


def test_is_constant_for_flat_fields(tmp_path):
    assert parse_field_arg("a=linear from=0,0,0 to=1,0,0 values=3,3")[1].is_constant()
    assert parse_field_arg("a=radial center=0,0,0 radius=1 values=3,3")[1].is_constant()
    PILImage.fromarray(np.full((2, 2), 7, np.uint8)).save(tmp_path / "flat.png")
    assert parse_field_arg(f"a=image file={tmp_path / 'flat.png'} box=0,0,1,1")[1].is_constant()
    assert not parse_field_arg(f"a=image file={tmp_path / 'flat.png'} box=0,0,1,1 "
                               "z=0,1 outside=0.5")[1].is_constant()


# --------------------------------------------------------------------------
# errors: one line, naming the source, the field and (where there is one) the key


def check_error(exc, *parts):
    msg = str(exc.value)
    assert "\n" not in msg
    for part in parts:
        assert part in msg, (part, msg)


TOML_ERRORS = [
    # (TOML body, substrings of the message)
    ('[mu]\ntype = "lineer"\n',
     ["field 'mu'", "unknown type 'lineer' (use constant, linear, radial, image or voxels)"]),
    ('[mu]\nfrom = [0, 0, 0]\n', ["field 'mu'", "missing key 'type'"]),
    ('[mu]\ntype = 3\n', ["field 'mu'", "unknown type 3"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nvalues = [0, 1]\n',
     ["field 'mu'", "missing key 'to'"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1]\nvalues = [0, 1]\ncolor = 2\n',
     ["field 'mu'", "unknown key 'color'"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1]\nvalue = [0, 1]\n',
     ["field 'mu'", "unknown key 'value'", "did you mean 'values'"]),
    ('[mu]\ntype = "constant"\nvalue = 1\nfrom = [0, 0, 0]\n',
     ["field 'mu'", "unknown key 'from'"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0]\nto = [0,0,1]\nvalues = [0, 1]\n',
     ["field 'mu'", "key 'from'", "needs 3 numbers", "got 2"]),
    ('[mu]\ntype = "linear"\nfrom = 0\nto = [0,0,1]\nvalues = [0, 1]\n',
     ["field 'mu'", "key 'from'", "needs 3 numbers"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1]\nvalues = [0]\n',
     ["field 'mu'", "key 'values'", "two or more"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1]\nvalues = [0, "a"]\n',
     ["field 'mu'", "key 'values'", "'a' is not a number"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1]\nvalues = [0, true]\n',
     ["field 'mu'", "key 'values'", "not a number"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1]\nvalues = [0, nan]\n',
     ["field 'mu'", "key 'values'", "finite"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,inf]\nvalues = [0, 1]\n',
     ["field 'mu'", "key 'to'", "finite"]),
    ('[mu]\ntype = "linear"\nfrom = [1,2,3]\nto = [1,2,3]\nvalues = [0, 1]\n',
     ["field 'mu'", "'from' and 'to' are the same point"]),
    # Overflowing geometry: |to - from| would be inf (a numpy warning, then "the same point").
    ('[mu]\ntype = "linear"\nfrom = [1e308,0,0]\nto = [-1e308,0,0]\nvalues = [0, 1]\n',
     ["field 'mu'", "key 'from'", "too far", "+/-1e+09 mm"]),
    ('[d]\ntype = "radial"\ncenter = [0,0,0]\nradius = 1e300\nvalues = [1, 0]\n',
     ["field 'd'", "key 'radius'", "too far"]),
    ('[d]\ntype = "radial"\ncenter = [0,-1e200,0]\nradius = 1\nvalues = [1, 0]\n',
     ["field 'd'", "key 'center'", "too far"]),
    ('[s]\ntype = "image"\nfile = "ok.png"\nbox = [0,0,1e300,1]\n',
     ["field 's'", "key 'box'", "too far"]),
    ('[s]\ntype = "image"\nfile = "ok.png"\nbox = [0,0,1,1]\nz = [0, 1e300]\n',
     ["field 's'", "key 'z'", "too far"]),
    ('[t]\ntype = "voxels"\nfile = "good.npy"\nbox = [-1e300,0,0,1,1,1]\n',
     ["field 't'", "key 'box'", "too far"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1]\nvalues = [0, 1, 2]\nstops = [0, 1]\n',
     ["field 'mu'", "key 'stops'", "one stop per value"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1e-300]\nvalues = [0, 1]\n',
     ["field 'mu'", "same point"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1]\nvalues = [0, 1]\nstops = [1, 0]\n',
     ["field 'mu'", "key 'stops'", "increasing"]),
    ('[mu]\ntype = "linear"\nfrom = [0,0,0]\nto = [0,0,1]\nvalues = [0, 1]\nstops = [0, 2]\n',
     ["field 'mu'", "key 'stops'", "[0, 1]"]),
    ('[d]\ntype = "radial"\ncenter = [0,0,0]\nradius = 0\nvalues = [1, 0]\n',
     ["field 'd'", "key 'radius'", "must be > 0"]),
    ('[d]\ntype = "radial"\ncenter = [0,0,0]\nradius = -2\nvalues = [1, 0]\n',
     ["field 'd'", "key 'radius'", "must be > 0"]),
    ('[d]\ntype = "radial"\ncenter = [0,0,0]\nradius = "5"\nvalues = [1, 0]\n',
     ["field 'd'", "key 'radius'", "not a number"]),
    ('[d]\ntype = "radial"\ncenter = [0,0,0]\nradius = 5\nvalues = [1, 0]\naxis = "w"\n',
     ["field 'd'", "key 'axis'", "use x, y or z"]),
    ('[d]\ntype = "constant"\nvalue = nan\n', ["field 'd'", "key 'value'", "finite"]),
    ('d = inf\n', ["field 'd'", "finite"]),
    ('d = "0.5"\n', ["field 'd'", "neither a number nor a table"]),
    ('d = true\n', ["field 'd'", "neither a number nor a table"]),
    ('[s]\ntype = "image"\nfile = "missing.png"\nbox = [0,0,1,1]\n',
     ["field 's'", "key 'file'", "'missing.png' not found"]),
    ('[s]\ntype = "image"\nfile = "bad.png"\nbox = [0,0,1,1]\n',
     ["field 's'", "key 'file'", "cannot read image 'bad.png'"]),
    ('[s]\ntype = "image"\nfile = "cut.png"\nbox = [0,0,1,1]\n',
     ["field 's'", "key 'file'", "cannot read image 'cut.png'"]),
    ('[s]\ntype = "image"\nfile = "ok.png"\nbox = [0,0,0,1,1,1]\n',
     ["field 's'", "key 'box'", "needs 4 numbers", "z=z0,z1"]),
    ('[s]\ntype = "image"\nfile = "ok.png"\nbox = [0,0,1,1]\nrange = [0]\n',
     ["field 's'", "key 'range'", "needs 2 numbers"]),
    ('[s]\ntype = "image"\nfile = "ok.png"\nbox = [1,0,1,1]\n',
     ["field 's'", "key 'box'", "x1 must be greater than x0"]),
    ('[s]\ntype = "image"\nfile = "ok.png"\nbox = [0,0,1,1]\noutside = 0.5\n',
     ["field 's'", "key 'outside'", "z range"]),
    ('[s]\ntype = "image"\nfile = "ok.png"\nbox = [0,0,1,1]\nz = [5, 1]\n',
     ["field 's'", "key 'z'", "z1 must be greater than z0"]),
    ('[s]\ntype = "image"\nfile = 5\nbox = [0,0,1,1]\n', ["field 's'", "key 'file'"]),
    ('[t]\ntype = "voxels"\nfile = "missing.npy"\nbox = [0,0,0,1,1,1]\n',
     ["field 't'", "key 'file'", "'missing.npy' not found"]),
    ('[t]\ntype = "voxels"\nfile = "bad.npy"\nbox = [0,0,0,1,1,1]\n',
     ["field 't'", "key 'file'", "cannot read 'bad.npy'"]),
    ('[t]\ntype = "voxels"\nfile = "obj.npy"\nbox = [0,0,0,1,1,1]\n',
     ["field 't'", "key 'file'", "cannot read 'obj.npy'"]),
    ('[t]\ntype = "voxels"\nfile = "flat.npy"\nbox = [0,0,0,1,1,1]\n',
     ["field 't'", "key 'file'", "2-D", "3-D array"]),
    ('[t]\ntype = "voxels"\nfile = "text.npy"\nbox = [0,0,0,1,1,1]\n',
     ["field 't'", "key 'file'", "not numbers"]),
    ('[t]\ntype = "voxels"\nfile = "nan.npy"\nbox = [0,0,0,1,1,1]\n',
     ["field 't'", "key 'file'", "NaN or infinite"]),
    ('[t]\ntype = "voxels"\nfile = "empty.npy"\nbox = [0,0,0,1,1,1]\n',
     ["field 't'", "key 'file'", "empty"]),
    ('[t]\ntype = "voxels"\nfile = "arch.npz"\nbox = [0,0,0,1,1,1]\n',
     ["field 't'", "key 'file'", "NPZ"]),
    ('[t]\ntype = "voxels"\nfile = "good.npy"\nbox = [0,0,0,1,1]\n',
     ["field 't'", "key 'box'", "needs 6 numbers"]),
    ('[t]\ntype = "voxels"\nfile = "good.npy"\nbox = [0,0,2,1,1,1]\n',
     ["field 't'", "key 'box'", "z1 must be greater than z0"]),
    # a side under 1e-6 mm: its pixels per mm overflowed, NaN values and a slice that went on
    ('[s]\ntype = "image"\nfile = "ok.png"\nbox = [0,0,1e-320,1]\n',
     ["field 's'", "key 'box'", "x0..x1 is", "under 1e-06 mm"]),
    ('[t]\ntype = "voxels"\nfile = "good.npy"\nbox = [0,0,0,1,5e-324,1]\n',
     ["field 't'", "key 'box'", "y0..y1 is", "under 1e-06 mm"]),
]


@pytest.fixture
def bad_files(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"this is not a png")
    PILImage.fromarray(np.zeros((64, 64), np.uint8)).save(tmp_path / "full.png")
    (tmp_path / "cut.png").write_bytes((tmp_path / "full.png").read_bytes()[:60])
    PILImage.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / "ok.png")
    (tmp_path / "bad.npy").write_bytes(b"garbage")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(tmp_path / "flat.npy", np.zeros((3, 4)))
    np.save(tmp_path / "text.npy", np.array([[["a"]]]))
    nan = np.zeros((2, 2, 2))
    nan[1, 1, 1] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    np.save(tmp_path / "empty.npy", np.zeros((0, 2, 2)))
    np.savez(tmp_path / "arch.npz", a=np.zeros((2, 2, 2)))
    np.save(tmp_path / "good.npy", np.zeros((2, 2, 2)))
    return tmp_path


@pytest.mark.parametrize("body,parts", TOML_ERRORS, ids=[str(i) for i in range(len(TOML_ERRORS))])
def test_toml_errors(bad_files, body, parts):
    path = write_toml(bad_files, body, "myfields.toml")
    with pytest.raises(UserError) as exc:
        load_fields(path)
    check_error(exc, str(path) + ":", *parts)


def test_toml_syntax_error_names_line(tmp_path):
    path = write_toml(tmp_path, "[mu]\ntype = \"constant\"\nvalue = = 0.5\n")
    with pytest.raises(UserError) as exc:
        load_fields(path)
    check_error(exc, str(path), "TOML syntax error", "line 3")


def test_toml_file_problems(tmp_path):
    with pytest.raises(UserError) as exc:
        load_fields(tmp_path / "nope.toml")
    check_error(exc, "nope.toml", "not found")
    (tmp_path / "latin1.toml").write_bytes(b"# caf\xe9\nmu = 1\n")
    with pytest.raises(UserError) as exc:
        load_fields(tmp_path / "latin1.toml")
    check_error(exc, "latin1.toml", "UTF-8")
    with pytest.raises(UserError) as exc:
        load_fields(tmp_path)
    check_error(exc, str(tmp_path), "cannot read")


CLI_ERRORS = [
    ("mu=lineer from=0,0,0", ["field 'mu'", "unknown type 'lineer'"]),
    ("mu", ["expected NAME=VALUE"]),
    ("=0.5", ["expected NAME=VALUE"]),
    ("", ["expected NAME=VALUE"]),
    ("mu=linear from=0,0,0 to=0,0,1 values=0.4,0.8 oops", ["field 'mu'", "'oops' is not key=value"]),
    ("mu=linear from=0,0,0 to=0,0,1 values=0.4,0.8 values=1,2", ["field 'mu'", "key 'values'", "twice"]),
    ("mu=linear from=0,0 to=0,0,1 values=0.4,0.8", ["field 'mu'", "key 'from'", "needs 3 numbers"]),
    ("mu=linear from=0,0,x to=0,0,1 values=0.4,0.8", ["field 'mu'", "key 'from'", "'x' is not a number"]),
    ("mu=linear from=0,0,0 to=0,0,1 values=0.4,nan", ["field 'mu'", "key 'values'", "finite"]),
    ("mu=linear from=1,1,1 to=1,1,1 values=0.4,0.8", ["field 'mu'", "same point"]),
    ("mu=linear to=0,0,1 values=0.4,0.8", ["field 'mu'", "missing key 'from'"]),
    ("mu=linear from=1e308,0,0 to=-1e308,0,0 values=0.4,0.8", ["field 'mu'", "key 'from'", "too far"]),
    ("mu=linear from=0,0,0 to=0,0,1 values=0.4,0.8 radius=3", ["field 'mu'", "unknown key 'radius'"]),
    ("mu=inf", ["field 'mu'", "finite"]),
    ("d=radial center=0,0,0 radius=-1 values=1,0", ["field 'd'", "key 'radius'", "> 0"]),
    ("d=radial center=0,0,0 radius=1,2 values=1,0", ["field 'd'", "key 'radius'", "not a number"]),
    ("d=radial center=0,0,0 radius=1 values=1,0 axis=q", ["field 'd'", "key 'axis'"]),
    ("s=image file=/nonexistent/dir/x.png box=0,0,1,1", ["field 's'", "key 'file'", "not found"]),
    ("t=voxels file=/nonexistent/dir/x.npy box=0,0,0,1,1,1", ["field 't'", "key 'file'", "not found"]),
    ("s=image file='unclosed box=0,0,1,1", ["close the quote"]),
]


@pytest.mark.parametrize("text,parts", CLI_ERRORS, ids=[str(i) for i in range(len(CLI_ERRORS))])
def test_cli_errors(text, parts):
    with pytest.raises(UserError) as exc:
        parse_field_arg(text)
    check_error(exc, "--field", *parts)


def test_cli_file_errors(bad_files):
    for text, part in [
        (f"s=image file={bad_files / 'bad.png'} box=0,0,1,1", "cannot read image"),
        (f"t=voxels file={bad_files / 'flat.npy'} box=0,0,0,1,1,1", "3-D array"),
        (f"t=voxels file={bad_files / 'text.npy'} box=0,0,0,1,1,1", "not numbers"),
    ]:
        with pytest.raises(UserError) as exc:
            parse_field_arg(text)
        check_error(exc, "--field", "key 'file'", part)


def test_no_eval_of_user_text(tmp_path):
    # an expression is data that is not a number: rejected, never evaluated
    with pytest.raises(UserError):
        parse_field_arg("mu=__import__('os').getcwd()")
    path = write_toml(tmp_path, 'mu = "1 + 1"\n')
    with pytest.raises(UserError):
        load_fields(path)


# --------------------------------------------------------------------------
# the examples of docs/fields.md are valid


DOCS = __import__("pathlib").Path(__file__).resolve().parent.parent / "docs" / "fields.md"


def test_docs_examples_parse(tmp_path, monkeypatch):
    import re

    text = DOCS.read_text()
    (tmp_path / "maps").mkdir()
    PILImage.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "maps" / "sigma.png")
    np.save(tmp_path / "theta.npy", np.zeros((2, 2, 2)))
    monkeypatch.chdir(tmp_path)
    sh = "".join(re.findall(r"```sh\n(.*?)```", text, re.S))
    cli = re.findall(r"--field '([^']*)'", sh)
    assert len(cli) >= 8
    for token in cli:
        name, f = parse_field_arg(token)
        assert isinstance(f, F.Field) and name
    blocks = re.findall(r"```toml\n(.*?)```", text, re.S)
    assert len(blocks) >= 6
    for i, block in enumerate(blocks):
        path = write_toml(tmp_path, block, f"doc{i}.toml")
        assert load_fields(path)


# --------------------------------------------------------------------------
# messages that name the user's mistake, not numpy's


def test_a_voxel_file_that_is_not_npy_says_so(bad_files):
    PILImage.fromarray(np.zeros((4, 4), np.uint8)).save(bad_files / "pic.png")
    for name, part in (("pic.png", "it is a PNG image, not an NPY file"), ("bad.npy", "it is not an NPY file"),
                       ("obj.npy", "it holds Python objects, not numbers")):
        with pytest.raises(UserError) as exc:
            parse_field_arg(f"theta=voxels file={bad_files / name} box=0,0,0,40,40,30")
        check_error(exc, "--field", "field 'theta'", "key 'file'", f"cannot read '{bad_files / name}'", part,
                    "numpy.save")
        assert "pickle" not in str(exc.value)


def test_a_scalar_key_that_is_not_a_number_asks_for_a_number():
    for text, key in (("mu=constant value=abc", "value"), ("d=radial center=0,0,0 radius=x values=1,0", "radius")):
        with pytest.raises(UserError) as exc:
            parse_field_arg(text)
        check_error(exc, "--field", f"key '{key}'", "is not a number; write a number, e.g.")
        assert "commas" not in str(exc.value)
    with pytest.raises(UserError) as exc:                  # a list key still asks for a list
        parse_field_arg("mu=linear from=0,0,x to=0,0,1 values=0.4,0.8")
    check_error(exc, "key 'from'", "separated by commas")


# --------------------------------------------------------------------------
# the files that fields read are inputs: an output never writes over them


def test_referenced_files_of_toml_and_field_tokens(tmp_path, monkeypatch):
    (tmp_path / "maps").mkdir()
    toml = write_toml(tmp_path / "maps", '[sigma]\ntype = "image"\nfile = "s.png"\nbox = [0,0,1,1]\n'
                                         'mu = 0.5\n[theta]\ntype = "voxels"\nfile = "/abs/t.npy"\n'
                                         'box = [0,0,0,1,1,1]\n')
    monkeypatch.chdir(tmp_path)
    got = F.referenced_files(toml, ["density=image file='my map.png' box=0,0,1,1", "mu=0.6",
                                    "broken='unclosed", "angle=voxels file=v.npy box=0,0,0,1,1,1"])
    assert got == [(tmp_path / "maps" / "s.png", "image file of field 'sigma'"),
                   (__import__("pathlib").Path("/abs/t.npy"), "voxel file of field 'theta'"),
                   (tmp_path / "my map.png", "image file of field 'density'"),
                   (tmp_path / "v.npy", "voxel file of field 'angle'")]
    assert F.referenced_files(tmp_path / "missing.toml", []) == []


@pytest.mark.parametrize("how", ["field", "fields"])
def test_an_output_over_a_fields_image_is_refused_and_the_image_kept(tmp_path, monkeypatch, capsys, how):
    from slicer.cli import main

    img = tmp_path / "tw.png"
    PILImage.fromarray((np.arange(64).reshape(8, 8) * 4).astype(np.uint8)).save(img)
    before = img.read_bytes()
    (tmp_path / "run").mkdir()
    monkeypatch.chdir(tmp_path / "run")              # relative paths: from the TOML's folder, or from here
    if how == "field":
        spec = ["--field", "density=image file=../tw.png box=0,0,5,5"]
    else:
        write_toml(tmp_path, '[density]\ntype = "image"\nfile = "tw.png"\nbox = [0,0,5,5]\n', "f.toml")
        spec = ["--fields", str(tmp_path / "f.toml")]
    argv = ["foam", "preview", "--foam", "knearest", "--box", "0,0,5,5", "--z", "1", *spec]
    assert main([*argv, "--out", "../tw.png"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("foamslicer: error: ../tw.png is the image file of field "
                                                   "'density' this command reads")
    assert img.read_bytes() == before
    assert not [p for p in tmp_path.rglob("*") if p.name.startswith(".foamslicer-")]
    assert main([*argv, "--out", "other.png", "-q"]) == 0 and (tmp_path / "run" / "other.png").exists()

