"""Fabricability check of Proposition 1 and supplemental §1.3 on any convex polytope."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slicer.cone import ConeParams, apex_of
from slicer.conefoam import ConeFoam, ConeSettings
from slicer.errors import UserError
from slicer.fabricability import bisector_slopes, check_polytopes, is_fabricable
from slicer.fields import parse_field_arg
from slicer.polytope import Polytope

DEG = np.pi / 180


def square_2d():          # L_inf ball in the (x, z) plane
    return Polytope.from_vertices([[-1, -1], [1, -1], [1, 1], [-1, 1]])


def diamond_2d():         # L_1 ball
    return Polytope.from_vertices([[0, -1], [1, 0], [0, 1], [-1, 0]])


def test_linf_and_l1_balls_fail_the_angle_constraint():
    for poly in (square_2d(), diamond_2d(),
                 Polytope(np.vstack([np.eye(3), -np.eye(3)]), np.ones(6)),
                 Polytope.from_vertices(np.vstack([np.eye(3), -np.eye(3)]))):
        problems = check_polytopes(poly, theta_star=30 * DEG)
        assert any(p.kind == "angle" for p in problems)
        assert np.min(bisector_slopes(poly, poly)) == pytest.approx(0.0, abs=1e-12)   # horizontal facets


def test_polygon_with_a_vertex_pointing_down_has_local_minima():
    """Supplemental Figure 1: a 5-gon whose bottom vertex makes local-minimum bisector vertices."""
    pent = Polytope.from_vertices([[0, -1.2], [1, -0.3], [0.6, 1], [-0.6, 1], [-1, -0.3]])
    problems = check_polytopes(pent, theta_star=0.0)
    assert problems and all(p.kind == "minimum" for p in problems)
    assert "[0.0, -1.2]" in str(problems[0])


def test_triangle_of_figure_10_is_fabricable():
    ell, az = 1.0, apex_of(45 * DEG, 0.6)
    tri = Polytope.from_vertices([[-ell, -1], [ell, -1], [0, az]])
    assert check_polytopes(tri, theta_star=45 * DEG - 1e-9) == []
    assert np.min(bisector_slopes(tri, tri)) == pytest.approx(45 * DEG)
    # The same triangle upside down has its apex pointing down: refused.
    flipped = Polytope.from_vertices([[ell, 1], [-ell, 1], [0, -az]])
    assert any(p.kind == "minimum" for p in check_polytopes(flipped, theta_star=0.0))


def test_steep_enough_but_too_shallow_for_a_stricter_printer():
    tri = Polytope.from_vertices([[-1, -1], [1, -1], [0, 1.7]])
    assert is_fabricable(tri, theta_star=40 * DEG)
    assert not is_fabricable(tri, theta_star=50 * DEG)


@settings(max_examples=25, deadline=None)
@given(st.integers(3, 12), st.floats(20, 85), st.floats(0.05, 0.95), st.floats(0.2, 1.0), st.floats(-180, 180))
def test_cones_are_fabricable_across_their_range(k, theta, mu, sigma, zeta):
    cone = ConeParams(k, theta * DEG, mu, sigma, zeta * DEG)
    assert check_polytopes(cone.polytope(), theta_star=theta * DEG - 1e-7) == []


@pytest.mark.parametrize("mus", [(0.2, 0.9), (0.5, 0.6)])
def test_cones_with_different_mu_make_fabricable_bisectors(mus):
    """§4.3.3: varying mu keeps every bisector slope >= theta."""
    a, b = (ConeParams(8, 45 * DEG, m).polytope() for m in mus)
    assert check_polytopes(a, b, theta_star=45 * DEG - 1e-9) == []


def test_cones_with_different_sigma_zeta_make_fabricable_bisectors():
    a = ConeParams(8, 45 * DEG, 0.6, 1.0, 0.0).polytope()
    b = ConeParams(8, 45 * DEG, 0.6, 0.3, 70 * DEG).polytope()
    assert check_polytopes(a, b, theta_star=45 * DEG - 1e-9) == []


def test_tandem_theta_mu_keeps_the_apex():
    foam = ConeFoam(ConeSettings(theta=50, mu=0.6), {"theta": parse_field_arg(
        "theta=linear from=0,0,0 to=0,0,30 values=50,70")[1]})
    foam.check((0, 0, 0, 10, 10, 30))
    pts = np.array([[1, 1, 0.0], [1, 1, 15.0], [1, 1, 30.0]])
    theta, mu, _, _ = foam.site_params(pts)
    assert np.allclose(apex_of(theta, mu), apex_of(50 * DEG, 0.6))
    assert mu[0] < mu[1] < mu[2]


def field(text):
    return parse_field_arg(text)[1]


@pytest.mark.parametrize("fields, message", [
    ({"mu": "mu=linear from=0,0,0 to=10,0,0 values=0.3,0.8",
      "sigma": "sigma=linear from=0,0,0 to=0,10,0 values=0.5,1"}, "leaves the fabricable family"),
    ({"mu": "mu=linear from=0,0,0 to=10,0,0 values=0.3,1.2"}, "outside the fabricable range"),
    ({"theta": "theta=linear from=0,0,0 to=10,0,0 values=30,60"}, "outside the fabricable range"),
    ({"theta": "theta=linear from=0,0,0 to=10,0,0 values=50,60",
      "mu": "mu=0.5"}, "tandem"),
])
def test_fields_that_leave_the_family_are_refused(fields, message):
    foam = ConeFoam(ConeSettings(), {k: field(v) for k, v in fields.items()})
    with pytest.raises(UserError, match=message):
        foam.check((0, 0, 0, 10, 10, 10))


@pytest.mark.parametrize("fields", [
    {"mu": "mu=linear from=0,0,0 to=10,0,0 values=0.3,0.9"},
    {"sigma": "sigma=radial center=5,5,0 radius=5 values=0.3,1", "zeta": "zeta=linear from=0,0,0 to=10,0,0 values=0,90"},
    {"density": "density=linear from=0,0,0 to=10,0,0 values=0,1"},
])
def test_fields_inside_the_family_are_accepted(fields):
    ConeFoam(ConeSettings(), {k: field(v) for k, v in fields.items()}).check((0, 0, 0, 10, 10, 10))


@pytest.mark.parametrize("kw, name", [({"k": 2}, "k"), ({"theta": 40}, "theta"), ({"mu": 1.0}, "mu"),
                                      ({"sigma": 0.0}, "sigma"), ({"label": 1.0}, "label"),
                                      ({"levels": 9}, "levels"), ({"density": 2.0}, "density")])
def test_out_of_range_parameters_are_refused(kw, name):
    with pytest.raises(UserError, match=f"{name} = "):
        ConeFoam(ConeSettings(**kw))


def test_a_cone_standing_on_its_apex_has_local_minima():
    """3D: the cone upside down keeps its facet slopes but its apex makes local minima."""
    v = ConeParams().vertices()
    v[:, 2] *= -1
    problems = check_polytopes(Polytope.from_vertices(v), theta_star=45 * DEG - 1e-9)
    assert problems and {p.kind for p in problems} == {"minimum"}
