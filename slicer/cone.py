"""The polyhedral cone distance of seed 002 §4.2, and its search bounds.

Parameters (Figure 8): k >= 3 side facets, slope theta* <= theta < pi/2,
0 < mu < 1, anisotropy 0 < sigma <= 1 with rotation zeta.  Derived
quantities (§4.2.2): l = tan(pi/2 - theta), r = l / cos(pi/k),
A_z = mu / (1 - mu^2) (mu + sqrt(1 + l^2 (1 - mu^2))).  The base facet is a
regular k-gon at z = -1 whose vertices have (y, -x) coordinates
(r cos a_i, r sin a_i), a_i = (2i + 1) pi / k, so one side facet is parallel
to the x axis (footnote 3).  Anisotropy (§4.2.3) applies diag(sigma, 1, 1)
and then a rotation by zeta about z.

All functions take numpy arrays of parameters (one value per site), so a
field of parameters turns into per-site facet gauges in one call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .polytope import Polytope


@dataclass(frozen=True)
class ConeParams:
    """One cone of the family; angles in radians."""

    k: int = 8
    theta: float = np.pi / 4
    mu: float = 0.6
    sigma: float = 1.0
    zeta: float = 0.0

    @property
    def ell(self) -> float:
        return float(ell_of(self.theta))

    @property
    def radius(self) -> float:
        return self.ell / np.cos(np.pi / self.k)

    @property
    def apex(self) -> float:
        return float(apex_of(self.theta, self.mu))

    def gauges(self) -> np.ndarray:
        """(k + 1, 3) facet gauges n_i / alpha_i (k side facets, then the base)."""
        return cone_gauges(self.k, self.theta, self.mu, self.sigma, self.zeta)[0][0]

    def polytope(self) -> Polytope:
        g = self.gauges()
        norm = np.linalg.norm(g, axis=1)
        return Polytope(g / norm[:, None], 1.0 / norm)

    def vertices(self) -> np.ndarray:
        """Base vertices (k, 3) followed by the apex, after anisotropy."""
        a = (2 * np.arange(self.k) + 1) * np.pi / self.k
        r = self.radius
        base = np.stack([-r * np.sin(a), r * np.cos(a), -np.ones(self.k)], axis=1)
        pts = np.vstack([base, [0.0, 0.0, self.apex]])
        return pts @ _aniso_matrix(self.sigma, self.zeta).T


def ell_of(theta):
    """l = tan(pi/2 - theta): the inradius of the base k-gon (§4.2.2)."""
    return 1.0 / np.tan(theta)


def apex_of(theta, mu):
    """A_z from (theta, mu), §4.2.2."""
    ell = ell_of(theta)
    return mu / (1.0 - mu * mu) * (mu + np.sqrt(1.0 + ell * ell * (1.0 - mu * mu)))


def mu_of(theta, apex):
    """mu = alpha / l of the cone with slope theta and apex height A_z (supplemental eq. 8)."""
    ell = ell_of(theta)
    return apex / np.sqrt((1.0 + apex) ** 2 + ell * ell)


def cone_alpha(theta, mu):
    """alpha, the distance from the origin to a side facet: alpha = l cos(phi) A_z / (1 + A_z)."""
    ell = ell_of(theta)
    az = apex_of(theta, mu)
    cos_phi = (1.0 + az) / np.sqrt((1.0 + az) ** 2 + ell * ell)
    return ell * cos_phi * az / (1.0 + az)


def _aniso_matrix(sigma, zeta):
    c, s = np.cos(zeta), np.sin(zeta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([sigma, 1.0, 1.0])


def cone_gauges(k, theta, mu, sigma=1.0, zeta=0.0):
    """Facet gauges g_i = n_i / alpha_i of cones, one per parameter tuple.

    Returns (g, apex): g of shape (N, k + 1, 3) and apex heights (N,).  A side
    facet's outward normal is proportional to ((1 + A_z) u_i, l) and its plane
    passes through the apex, so g_i = ((1 + A_z) u_i, l) / (l A_z); the base
    has g = (0, 0, -1).  Anisotropy M = R(zeta) diag(sigma, 1, 1) maps gauges
    by M^-T = R(zeta) diag(1/sigma, 1, 1) (§4.2.3).
    """
    theta, mu, sigma, zeta = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (theta, mu, sigma, zeta)))
    ell = ell_of(theta)
    az = apex_of(theta, mu)
    phi = 2.0 * np.pi * (np.arange(k) + 1) / k       # mid-edge directions in the (y, -x) frame
    ux, uy = -np.sin(phi), np.cos(phi)
    radial = ((1.0 + az) / (ell * az))[:, None]
    gx = radial * ux[None, :] / sigma[:, None]
    gy = radial * uy[None, :]
    c, s = np.cos(zeta)[:, None], np.sin(zeta)[:, None]
    g = np.empty((theta.shape[0], k + 1, 3))
    g[:, :k, 0] = c * gx - s * gy
    g[:, :k, 1] = s * gx + c * gy
    g[:, :k, 2] = (1.0 / az)[:, None]
    g[:, k] = (0.0, 0.0, -1.0)
    return g, az


def cube_side(theta, mu, sigma=1.0):
    """Side L of an axis-aligned cube that fits in the cone, touching its base (supplemental §3.2).

    L = (1 + A_z) sqrt(2) R / (1 + A_z + sqrt(2) R) with R the radius of a
    disc inscribed in the base: R = l for the isotropic cone, and sigma l after
    the shrink of §4.2.3 (the shrunk k-gon still contains that disc), so the
    cube stays inside anisotropic cones too.
    """
    height = 1.0 + apex_of(theta, mu)
    rad = sigma * ell_of(theta)
    return height * np.sqrt(2.0) * rad / (height + np.sqrt(2.0) * rad)


def lambda_max(cell, theta, mu, sigma=1.0):
    """Upper bound on the distance from any point to its nearest site (supplemental §3.2-3.3).

    With one site in each cell of side ``cell`` (subdivided cells keep at
    least one site per coarse cell), lambda_max = 2 a / L.  For spatially
    varying cones pass arrays: the largest value over all cones is returned,
    which is the lambda_max^big of §3.3.
    """
    with np.errstate(divide="ignore", over="ignore"):     # inf for a cube that underflows (sigma ~ 1e-320)
        return float(np.max(2.0 * cell / cube_side(theta, mu, sigma)))
