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


# ---- a constant theta field is theta: mu alone then varies (§4.3.2-4.3.3) ----------------------

def _walls(path):
    """The layers' walls of a ``foam paths`` GeoJSON, and its header."""
    import json

    doc = json.loads(path.read_text())
    return [f["geometry"] for f in doc["features"]], doc["foamslicer"]


MU_FIELD = "mu=linear from=0,0,0 to=10,0,0 values=0.1,0.9"


@pytest.mark.parametrize("theta", [45, 50])
def test_a_constant_theta_field_is_theta_and_the_mu_field_applies(tmp_path, capsys, theta):
    """--field theta=T with a mu field: the walls of --theta T with that mu field (not the tandem's
    constant mu), different from those without the mu field; check and the header agree."""
    from slicer.cli import main

    common = ["foam", "paths", "-q", "--box", "0,0,10,10", "--z", "2,6"]
    runs = {"field": ["--field", MU_FIELD, "--field", f"theta={theta}"],
            "option": ["--theta", str(theta), "--field", MU_FIELD],
            "no mu": ["--theta", str(theta)]}
    walls = {}
    for name, extra in runs.items():
        out = tmp_path / f"{name.replace(' ', '_')}.geojson"
        assert main([*common, *extra, "--out", str(out)]) == 0
        walls[name], head = _walls(out)
        if name == "field":
            assert head["field mu"] == "linear x 0..10 mm: 0.1..0.9" and head["field theta"] == f"constant {theta}"
    assert walls["field"] == walls["option"]
    assert walls["field"] != walls["no mu"]
    capsys.readouterr()
    assert main(["foam", "check", "--box", "0,0,10,10", "--z", "1:3:1", "--field", MU_FIELD,
                 "--field", f"theta={theta}"]) == 0
    assert "fabricable" in capsys.readouterr().out


def test_site_params_and_check_agree_on_a_constant_theta_field():
    foam = ConeFoam(ConeSettings(), {"mu": field(MU_FIELD), "theta": field("theta=50")})
    assert not foam.tandem()
    foam.check((0, 0, 0, 10, 10, 10))
    pts = np.array([[0.0, 5, 5], [5.0, 5, 5], [10.0, 5, 5]])
    theta, mu, _, _ = foam.site_params(pts)
    assert np.allclose(theta, 50 * DEG) and np.allclose(mu, [0.1, 0.5, 0.9])


def test_a_theta_field_that_varies_beyond_the_box_keeps_the_tandem_and_refuses_a_mu_field():
    """theta varies (elsewhere), so mu follows it in tandem everywhere (site_params); a mu field would
    be dropped there, so check refuses it even where theta is constant over the box."""
    theta = field("theta=linear from=100,0,0 to=110,0,0 values=50,60")
    assert ConeFoam(ConeSettings(), {"theta": theta}).tandem()
    with pytest.raises(UserError, match="tandem"):
        ConeFoam(ConeSettings(), {"theta": theta, "mu": field(MU_FIELD)}).check((0, 0, 0, 10, 10, 10))


# ---- varying mu alone is fabricable for any k >= 3 (§4.3.3); edge-edge vertices --------------------

@settings(max_examples=60, deadline=None)
@given(st.integers(3, 8), st.floats(0.01, 0.99), st.floats(0.01, 0.99), st.floats(30, 85))
def test_mu_alone_pairs_are_fabricable_for_any_k(k, mu_a, mu_b, theta):
    a, b = (ConeParams(k, theta * DEG, m).polytope() for m in (mu_a, mu_b))
    assert check_polytopes(a, b, theta_star=theta * DEG - 1e-7) == []
    assert check_polytopes(b, a, theta_star=theta * DEG - 1e-7) == []


def test_a_mu_field_at_k_3_is_fabricable(capsys):
    """The tester's case: k = 3, mu 0.2..0.8 was refused for an edge-edge 'minimum' whose bisector
    goes below the vertex."""
    from slicer.cli import main

    for k in ("3", "5", "7"):
        assert main(["foam", "check", "--box", "0,0,10,10", "--z", "1:3:1", "--k", k,
                     "--field", "mu=linear from=0,0,0 to=10,0,0 values=0.2,0.8"]) == 0, capsys.readouterr().err
        assert "fabricable" in capsys.readouterr().out


def sampled_edge_edge_minimum(pa, i, pb, j, steps=720):
    """Whether the bisector near the vertex of edge i of pa and edge j of pb lies above it, by
    sampling: near it the bisector is {d : max_h n_h . d / alpha_h = max_g n_g . d / alpha_g} over
    the facets at the two edges; each pair (h, g) gives a great circle, kept where h and g are the
    nearest.  None where a facet of one is a facet of the other (a bisector region, not a vertex)."""
    (a0, a1), (b0, b1) = pa.edges[i], pb.edges[j]
    fa = sorted(pa.vertex_facets[a0] & pa.vertex_facets[a1])
    fb = sorted(pb.vertex_facets[b0] & pb.vertex_facets[b1])
    na, nb = pa.normals[fa] / pa.alphas[fa, None], pb.normals[fb] / pb.alphas[fb, None]
    phi = np.linspace(0, 2 * np.pi, steps, endpoint=False)
    lowest = np.inf
    for h in range(len(na)):
        for g in range(len(nb)):
            c = na[h] - nb[g]
            if np.linalg.norm(c) < 1e-9:
                return None
            e1, e2 = np.linalg.svd(c[None])[2][1:]
            d = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
            keep = (np.all(d @ na.T <= (d @ na[h])[:, None] + 1e-12, axis=1)
                    & np.all(d @ nb.T <= (d @ nb[g])[:, None] + 1e-12, axis=1))
            if keep.any():
                lowest = min(lowest, d[keep, 2].min())
    return lowest > 1e-6


def random_polytope(seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        n = int(rng.integers(5, 10))
        pts = rng.normal(size=(n, 3))
        pts *= rng.uniform(0.5, 2.0, size=(n, 1)) / np.linalg.norm(pts, axis=1)[:, None]
        pts[:, 2] += rng.uniform(-0.5, 0.5)
        try:
            return Polytope.from_vertices(pts)
        except ValueError:               # the origin outside the hull: draw again
            continue
    raise AssertionError("no polytope around the origin")


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.booleans())
def test_edge_edge_minima_are_those_of_the_sampled_bisector(seed_a, seed_b, same):
    """Sound and exact: an edge pair is reported where the sampled local bisector lies above the
    vertex, and only there (the old test took any of the other edge's facets for each leaving
    direction and reported minima whose bisector goes down)."""
    from slicer.fabricability import _edge_edge_minima

    pa = random_polytope(seed_a)
    pb = pa if same else random_polytope(seed_b)
    reported = {v.detail for v in _edge_edge_minima(pa, pb)}
    for i, (a0, a1) in enumerate(pa.edges):
        for j, (b0, b1) in enumerate(pb.edges):
            if pa is pb and i == j:
                continue
            truth = sampled_edge_edge_minimum(pa, i, pb, j)
            name = (f"edges {np.round(pa.vertices[a0], 3).tolist()}-{np.round(pa.vertices[a1], 3).tolist()}"
                    f" and {np.round(pb.vertices[b0], 3).tolist()}-{np.round(pb.vertices[b1], 3).tolist()}")
            found = any(r.startswith(name + " ") for r in reported)
            if truth is not None:
                assert found == truth, name


def test_the_k3_edge_pair_once_reported_is_no_minimum():
    from slicer.fabricability import _edge_edge_minima

    a, b = (ConeParams(3, 45 * DEG, m).polytope() for m in (0.2, 0.8))
    assert _edge_edge_minima(a, b) == [] and _edge_edge_minima(b, a) == []
    pairs = [(i, j) for i in range(len(a.edges)) for j in range(len(b.edges))]
    assert not any(sampled_edge_edge_minimum(a, i, b, j) for i, j in pairs)


def test_a_cone_on_its_apex_beside_an_upright_one_is_still_refused():
    """Different cones at the two sites: the upside-down one's apex still makes a minimum."""
    up = ConeParams(8, 45 * DEG, 0.6).polytope()
    v = ConeParams(8, 45 * DEG, 0.3).vertices()
    v[:, 2] *= -1
    down = Polytope.from_vertices(v)
    for pa, pb in ((up, down), (down, up)):
        problems = check_polytopes(pa, pb, theta_star=0.0)
        assert any(p.kind == "minimum" for p in problems)


# ---- messages ------------------------------------------------------------------------------------

def test_theta_below_theta_star_says_why_theta_star_bounds_it():
    with pytest.raises(UserError) as low:
        ConeFoam(ConeSettings(theta=42))
    assert "theta = 42 is out of range" in str(low.value) and "flatter than theta*" in str(low.value)
    assert "searched" not in str(low.value)
    with pytest.raises(UserError) as high:
        ConeFoam(ConeSettings(theta=89.5))
    assert "searched" in str(high.value) and "flatter" not in str(high.value)


def test_the_module_docstring_names_functions_that_exist():
    import importlib
    import re

    from slicer import fabricability

    for name in re.findall(r"``([A-Za-z_][\w.]*)``", fabricability.__doc__):
        module, _, attr = name.rpartition(".")
        owner = fabricability
        if module:
            head, _, cls = module.rpartition(".")
            try:
                owner = importlib.import_module(module)
            except ImportError:
                owner = getattr(importlib.import_module(head), cls)
        assert hasattr(owner, attr), name
