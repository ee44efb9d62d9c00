"""Convex distance polytopes given by their facets, and their gauge distance.

Seed 002 ("Polyhedral Voronoi diagrams for additive manufacturing"), §4.1.1:
a compact convex polytope P containing the origin induces the distance
d_P(p, q) = min{t >= 0 : q in p + tP}.  With facet normals n_i and offsets
alpha_i (distance from the origin to the facet's plane), this is the gauge
d_P(p, q) = max_i n_i . (q - p) / alpha_i.

Works in 2D (polygons in the (x, z) plane, as the seed's figures draw them)
and in 3D (polyhedra).  The vertices and edges are enumerated from the facet
planes; the fabricability check (``slicer.fabricability``) needs them.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

_EPS = 1e-9


@dataclass(frozen=True)
class Polytope:
    """A convex polytope {x : n_i . x <= alpha_i}, origin strictly inside.

    ``normals`` (F, D) are unit outward normals, ``alphas`` (F,) > 0.
    D is 2 (x, z) or 3 (x, y, z); the last axis is always the build direction.
    """

    normals: np.ndarray
    alphas: np.ndarray
    vertices: np.ndarray = field(init=False, repr=False)
    vertex_facets: tuple = field(init=False, repr=False)
    edges: tuple = field(init=False, repr=False)

    def __post_init__(self):
        n = np.asarray(self.normals, dtype=np.float64)
        a = np.asarray(self.alphas, dtype=np.float64)
        if n.ndim != 2 or n.shape[1] not in (2, 3) or a.shape != (n.shape[0],):
            raise ValueError("normals must be (F, 2|3) and alphas (F,)")
        if np.any(a <= 0):
            raise ValueError("the origin must lie strictly inside the polytope (alpha > 0)")
        norm = np.linalg.norm(n, axis=1)
        object.__setattr__(self, "normals", n / norm[:, None])
        object.__setattr__(self, "alphas", a / norm)
        verts, vfacets = _enumerate_vertices(self.normals, self.alphas)
        object.__setattr__(self, "vertices", verts)
        object.__setattr__(self, "vertex_facets", vfacets)
        object.__setattr__(self, "edges", _enumerate_edges(vfacets, self.dim))

    @classmethod
    def from_vertices(cls, vertices) -> "Polytope":
        """The convex hull of ``vertices`` as facets (2D: counter-clockwise polygon order)."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape[1] == 2:
            normals, alphas = [], []
            for i in range(len(v)):
                e = v[(i + 1) % len(v)] - v[i]
                nrm = np.array([e[1], -e[0]])
                normals.append(nrm)
                alphas.append(nrm @ v[i])
            return cls(np.array(normals), np.array(alphas))
        normals, alphas = [], []
        for i, j, k in itertools.combinations(range(len(v)), 3):
            nrm = np.cross(v[j] - v[i], v[k] - v[i])
            if np.linalg.norm(nrm) < _EPS:
                continue
            nrm /= np.linalg.norm(nrm)
            side = (v - v[i]) @ nrm
            if np.all(side <= _EPS):
                pass
            elif np.all(side >= -_EPS):
                nrm = -nrm
            else:
                continue
            off = nrm @ v[i]
            if not any(np.allclose(nrm, m) and abs(off - o) < 1e-9 for m, o in zip(normals, alphas)):
                normals.append(nrm)
                alphas.append(off)
        return cls(np.array(normals), np.array(alphas))

    @property
    def dim(self) -> int:
        return self.normals.shape[1]

    @property
    def gauges(self) -> np.ndarray:
        """n_i / alpha_i: d_P(0, x) = max_i gauges[i] . x."""
        return self.normals / self.alphas[:, None]

    def distance(self, p, q) -> np.ndarray:
        """d_P(p, q) for broadcastable arrays of points (..., D)."""
        diff = np.asarray(q, dtype=np.float64) - np.asarray(p, dtype=np.float64)
        return np.max(diff @ self.gauges.T, axis=-1)


def _enumerate_vertices(normals, alphas):
    dim = normals.shape[1]
    found: list[np.ndarray] = []
    for combo in itertools.combinations(range(len(normals)), dim):
        a = normals[list(combo)]
        if abs(np.linalg.det(a)) < 1e-12:
            continue
        x = np.linalg.solve(a, alphas[list(combo)])
        if np.all(normals @ x <= alphas + 1e-9):
            if not any(np.allclose(x, y, atol=1e-9) for y in found):
                found.append(x)
    verts = np.array(found)
    vfacets = tuple(frozenset(np.flatnonzero(np.abs(normals @ v - alphas) < 1e-9)) for v in verts)
    return verts, vfacets


def _enumerate_edges(vfacets, dim):
    """Pairs of vertices that share an edge (dim - 1 common facets)."""
    edges = []
    for i, j in itertools.combinations(range(len(vfacets)), 2):
        if len(vfacets[i] & vfacets[j]) >= dim - 1:
            edges.append((i, j))
    return tuple(edges)
