"""Printability of stacked slices: each layer is supported by the one below (seed 002 §4, Prop. 1)."""

import numpy as np
import pytest
import shapely

from slicer.conefoam import ConeFoam, ConeSettings
from slicer.fields import parse_field_arg

LAYER = 0.2


def stack_ok(foam, z0, n, inner=(2.0, 2.0, 8.0, 8.0), outer=(0.0, 0.0, 10.0, 10.0)):
    theta_star = np.radians(foam.settings.theta_star)
    tol = LAYER / np.tan(theta_star) + 2 * foam.settings.label
    region = shapely.box(*inner)
    prev = None
    worst = 0.0
    for i in range(n):
        z = round(z0 + i * LAYER, 6)
        pts, ids, _, _ = foam.slice_paths(z, outer, keys=False)          # layer n over a margin: supports may lie outside
        lines = shapely.MultiLineString([pts[ids == k] for k in np.unique(ids)])
        if prev is not None:
            upper = [p for p in foam.paths(z, region)]
            # Every path point of layer n+1 (vertices and points along the segments).
            samples = []
            for p in upper:
                line = shapely.LineString(p)
                t = np.linspace(0, line.length, max(2, int(line.length / 0.05)))
                samples.append(shapely.get_coordinates(shapely.line_interpolate_point(line, t)))
            samples = np.vstack(samples)
            d = shapely.distance(shapely.points(samples), prev)
            worst = max(worst, float(d.max()))
            assert d.max() <= tol + 1e-9, f"layer at z={z}: a point is {d.max():.3f} mm from layer below (> {tol:.3f})"
        prev = lines
    return worst


def test_uniform_foam_stack_of_50_layers_is_supported():
    foam = ConeFoam(ConeSettings(cell=1.5, label=0.05, seed=4))
    worst = stack_ok(foam, 1.0, 51)
    assert worst > 0.05          # the check measured real offsets, not an empty set


@pytest.mark.parametrize("fields", [
    {"mu": "mu=linear from=0,0,0 to=10,0,0 values=0.4,0.8",
     "density": "density=linear from=0,0,0 to=0,10,0 values=0,1"},
    {"sigma": "sigma=radial center=5,5,0 radius=6 values=0.3,1", "zeta": "zeta=linear from=0,0,0 to=10,10,0 values=0,90"},
    {"theta": "theta=linear from=0,0,1 to=0,0,11 values=45,70"},
])
def test_graded_foam_stack_of_50_layers_is_supported(fields):
    foam = ConeFoam(ConeSettings(cell=1.5, label=0.05, seed=6, levels=1),
                    {k: parse_field_arg(v)[1] for k, v in fields.items()})
    foam.check((0, 0, 0, 10, 10, 12))
    stack_ok(foam, 1.0, 51)
