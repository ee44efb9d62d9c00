"""The cone distance of seed 002 §4.2: gauge form, homogeneity, derived quantities."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slicer.cone import (
    ConeParams,
    apex_of,
    cone_alpha,
    cone_gauges,
    cube_side,
    ell_of,
    lambda_max,
    mu_of,
)

cones = st.builds(ConeParams, k=st.integers(3, 16), theta=st.floats(np.radians(20), np.radians(85)),
                  mu=st.floats(0.05, 0.95), sigma=st.floats(0.2, 1.0), zeta=st.floats(-np.pi, np.pi))


def ray_distance(poly, d):
    """d_P(0, d) by the ray construction of §4.1.1: |d| / |q'| with q' on the boundary along d."""
    # The ray t d leaves P at the smallest t with n_i . (t d) = alpha_i among facets facing d.
    dots = poly.normals @ d
    t = np.min(np.where(dots > 1e-15, poly.alphas / np.where(dots > 1e-15, dots, 1), np.inf))
    return 1.0 / t


@settings(max_examples=60, deadline=None)
@given(cones, st.lists(st.floats(-5, 5), min_size=3, max_size=3), st.floats(0.01, 50))
def test_gauge_equals_ray_distance_and_is_homogeneous(cone, d, t):
    d = np.array(d)
    if np.linalg.norm(d) < 1e-3:
        d = np.array([0.3, -0.2, 0.7])
    poly = cone.polytope()
    g = cone.gauges()
    gauge = np.max(g @ d)
    assert gauge == pytest.approx(ray_distance(poly, d), rel=1e-9)
    assert np.max(g @ (t * d)) == pytest.approx(t * gauge, rel=1e-12)
    # The gauge is max_i n_i . (c - s) / alpha_i, i.e. d_P(s, c) with c - s = d.
    s = np.array([1.0, -2.0, 3.0])
    assert poly.distance(s, s + d) == pytest.approx(gauge, rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(cones)
def test_vertices_lie_on_the_unit_ball(cone):
    v = cone.vertices()
    assert np.allclose(np.max(v @ cone.gauges().T, axis=1), 1.0)
    # The apex is at A_z, the base at z = -1 (§4.2.1).
    assert v[-1, 2] == pytest.approx(cone.apex)
    assert np.allclose(v[:-1, 2], -1.0)


@pytest.mark.parametrize("k", [3, 4, 8, 12])
@pytest.mark.parametrize("theta_deg", [30, 45, 60, 80])
@pytest.mark.parametrize("mu", [0.1, 0.5, 0.6, 0.9])
def test_cone_from_theta_mu_gives_back_ell_r_apex_and_mu(k, theta_deg, mu):
    theta = np.radians(theta_deg)
    cone = ConeParams(k, theta, mu)
    ell = np.tan(np.pi / 2 - theta)
    assert cone.ell == pytest.approx(ell)
    assert cone.radius == pytest.approx(ell / np.cos(np.pi / k))
    v = cone.vertices()
    # Base vertices at radius r, mid-edges at the inradius l.
    assert np.allclose(np.hypot(v[:-1, 0], v[:-1, 1]), cone.radius)
    mids = 0.5 * (v[:-1] + np.roll(v[:-1], -1, axis=0))
    assert np.allclose(np.hypot(mids[:, 0], mids[:, 1]), ell)
    # mu = alpha / l with alpha the distance from the origin to a side facet.
    poly = cone.polytope()
    side_alpha = poly.alphas[:k]
    assert np.allclose(side_alpha, cone_alpha(theta, mu))
    assert np.allclose(side_alpha / ell, mu)
    # A_z formula of §4.2.2 and eq. (8) of the supplemental.
    az = mu / (1 - mu**2) * (mu + np.sqrt(1 + ell**2 * (1 - mu**2)))
    assert cone.apex == pytest.approx(az)
    assert ell**2 == pytest.approx(az**2 / mu**2 - (1 + az) ** 2)
    assert mu_of(theta, az) == pytest.approx(mu)
    # Side/base bisector slope is theta (Proposition 1 with the base facet).
    n_side, a_side = poly.normals[0], poly.alphas[0]
    n_base, a_base = poly.normals[k], poly.alphas[k]
    m = a_base * n_side - a_side * n_base
    assert np.degrees(np.arccos(abs(m[2]) / np.linalg.norm(m))) == pytest.approx(theta_deg)


def test_one_side_facet_is_parallel_to_x():
    """Footnote 3: the k-gon is generated in the (y, -x) frame so a side facet is parallel to x."""
    g, _ = cone_gauges(8, np.radians(45), 0.6)
    horizontal = g[0, :8, :2]
    assert np.any(np.isclose(horizontal[:, 0], 0.0) & (horizontal[:, 1] > 0))


def test_anisotropy_shrinks_x_then_rotates():
    iso = ConeParams(8, np.radians(45), 0.6, 1.0, 0.0)
    ani = ConeParams(8, np.radians(45), 0.6, 0.5, np.radians(30))
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    m = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([0.5, 1, 1])
    assert np.allclose(ani.vertices(), iso.vertices() @ m.T)
    d = np.array([0.4, 0.9, -0.2])
    assert np.max(ani.gauges() @ (m @ d)) == pytest.approx(np.max(iso.gauges() @ d))


@settings(max_examples=40, deadline=None)
@given(cones)
def test_cube_fits_inside_the_cone(cone):
    """Supplemental §3.2: the axis-aligned cube of side L touching the base lies inside the cone."""
    L = cube_side(cone.theta, cone.mu, cone.sigma)
    corners = np.array([[sx * L / 2, sy * L / 2, z] for sx in (-1, 1) for sy in (-1, 1) for z in (-1, -1 + L)])
    for zeta in (0.0, cone.zeta):
        c = ConeParams(cone.k, cone.theta, cone.mu, cone.sigma, zeta)
        assert np.all(corners @ c.gauges().T <= 1 + 1e-9)


def test_lambda_max_is_the_largest_over_graded_cones():
    lam = lambda_max(2.0, np.radians(45), np.array([0.3, 0.6, 0.9]))
    assert lam == pytest.approx(max(2 * 2.0 / cube_side(np.radians(45), m) for m in (0.3, 0.6, 0.9)))
    assert apex_of(np.radians(45), 0.6) == pytest.approx(ConeParams().apex)
    assert ell_of(np.radians(45)) == pytest.approx(1.0)


# ---- bounds of the parameters (slicer.conefoam.ConeSettings.validate) ---------------------------

from slicer.conefoam import MAX_WINDOW_CELLS, MU_MIN, ConeFoam, ConeSettings  # noqa: E402
from slicer.errors import UserError  # noqa: E402


@pytest.mark.parametrize("sigma", [0.01, 0.001, 1e-6, 1e-300, 5e-324])
def test_a_sigma_whose_search_would_not_fit_in_memory_is_refused_in_one_line(sigma):
    """lambda_max grows as 1 / sigma (supplemental §3.2): sigma 0.01 searched 37 million cells of
    sites (24 GB, 465 s), 1e-6 and 1e-300 crashed.  Refused at once, saying which sigma fits."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(UserError) as exc:
            ConeSettings(sigma=sigma).validate()
    msg = str(exc.value)
    assert "\n" not in msg and f"sigma = {sigma}" in msg and "fit in memory" in msg, msg
    least = float(msg.split("sigma >= ")[1].split()[0])
    assert 0.02 < least < 0.05                                  # at theta 45, mu 0.6
    assert ConeSettings(sigma=least).search_cells() <= MAX_WINDOW_CELLS
    assert ConeSettings(sigma=least * 0.99).search_cells() > MAX_WINDOW_CELLS


def test_sigmas_that_worked_keep_working_and_a_part_too_wide_for_its_sigma_is_refused():
    for sigma in (0.05, 0.1, 0.5, 1.0):
        ConeFoam(ConeSettings(sigma=sigma)).check((0, 0, 0, 40, 30, 15))
    with pytest.raises(UserError) as exc:                 # a point's search fits, a 400 mm part's not
        ConeFoam(ConeSettings(sigma=0.05)).check((0, 0, 0, 400, 400, 10))
    msg = str(exc.value)
    assert "\n" not in msg and "a slice of 400 x 400 mm" in msg and "sigma >= " in msg, msg
    ConeFoam(ConeSettings(sigma=float(msg.split("sigma >= ")[1].split()[0]))).check((0, 0, 0, 400, 400, 10))


def test_the_sigma_a_refusal_names_is_one_that_passes():
    """The least sigma that the settings' refusal names (a point's search) fits a point wherever it
    lies: it was counted for one alignment of the cells, and a 1 mm part refused it again (0.0269,
    then 0.027); a part's refusal names one that fits that part."""
    with pytest.raises(UserError) as exc:
        ConeSettings(sigma=0.026).validate()
    least = float(str(exc.value).split("sigma >= ")[1].split()[0])
    for x in (0.0, 0.37, 1.0, 1.63, 1.99):
        for z in (0.0, 0.9, 1.7):
            ConeFoam(ConeSettings(sigma=least)).check((x, x, z, x + 0.01, x + 0.01, z))
    with pytest.raises(UserError) as exc:
        ConeFoam(ConeSettings(sigma=least)).check((0.3, 0.3, 0.0, 10.3, 10.3, 10))
    ConeFoam(ConeSettings(sigma=float(str(exc.value).split("sigma >= ")[1].split()[0]))).check(
        (0.3, 0.3, 0.0, 10.3, 10.3, 10))


def test_a_mu_so_near_1_that_the_search_reaches_too_deep_is_refused():
    with pytest.raises(UserError) as exc:
        ConeSettings(mu=0.99999).validate()
    msg = str(exc.value)
    assert "\n" not in msg and "mu = 0.99999" in msg and "mu <= 0.999" in msg, msg
    ConeSettings(mu=0.999).validate()


@pytest.mark.parametrize("mu", [1e-10, 1e-20, 1e-300, 0.0])
def test_a_mu_below_the_least_is_refused(mu):
    """mu = 1e-300 flooded stderr with warnings and wrote a broken foam (seed 002 §4.2.2: the apex
    A_z ~ mu sqrt(1 + l^2) meets the origin, the side facets' gauges 1 / A_z overflow)."""
    with pytest.raises(UserError, match=r"1e-09 <= mu < 1"):
        ConeSettings(mu=mu).validate()
    ConeSettings(mu=MU_MIN).validate()


def test_zeta_is_an_angle_reduced_modulo_360():
    """zeta = 1e308 warned 'invalid value encountered in cos' (and round() of it overflowed); its foam
    is that of zeta mod 360, computed without a warning."""
    import math
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        far = ConeFoam(ConeSettings(zeta=1e308))
        far.check((0, 0, 0, 4, 4, 1))
        near = ConeFoam(ConeSettings(zeta=math.fmod(1e308, 360.0)))
        a, _ = far.labels(1.0, 0, 0, 64, 64)
        b, _ = near.labels(1.0, 0, 0, 64, 64)
    assert np.array_equal(a, b)
    assert far.site_params(np.zeros((1, 3)))[3][0] == np.radians(math.fmod(1e308, 360.0))


def test_a_part_beyond_the_site_ids_is_refused_by_its_check():
    with pytest.raises(UserError, match=r"-65532\.\.65532 mm"):
        ConeFoam().check((0, 0, 1e6, 10, 10, 1e6))
    with pytest.raises(UserError, match=r"-65532\.\.65532 mm"):
        ConeFoam().check((1e6, 0, 1, 1e6 + 10, 10, 1))
    with pytest.raises(UserError, match=r"-65532\.\.65532 mm"):
        ConeFoam().check((0, 0, 1e308, 10, 10, 1e308))
