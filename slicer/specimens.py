"""Test specimens filled with foam: standard dog-bones, the seeds' sheets and cubes, series sweeps.

Kinds (lengths in mm; x is the pulling direction):

| kind | outline | gauge length, section | solid grips |
| --- | --- | --- | --- |
| ``iso527-1a`` | ISO 527-2 type 1A: l3 170, b2 20, b1 10, l1 80, r 24, h 4 | L0 75, 10 x h | the 20 mm wide ends |
| ``iso527-1ba`` | ISO 527-2 type 1BA: l3 75, b2 10, b1 5, l1 30, r 40 (l2 = 57.8), h 2 | L0 25, 5 x h | the 10 mm wide ends |
| ``astm-d638-iv`` | ASTM D638 type IV: LO 115, WO 19, W 6, L 33, R 14, T 3.2 | G 25, 6 x T | the 19 mm wide ends |
| ``seed000-sheet`` | seed 000 Fig. 23: 69.8 x 50 x 3 (Instron 3345, NinjaFlex) | 69.8, 50 x 3 | none |
| ``seed003-sheet`` | seed 003 Fig. 11: 108 x 18 x 3.2 (MTS 4/ML, 100 N) | 108, 18 x 3.2 | none |
| ``seed002-cube`` | seed 002 Figs. 16-17: 30 mm compression cube (Instron 3345) | 30 (z), 30 x 30 | none |

The dog-bones' shoulders are single tangent arcs of the standard's radius (ASTM's outer radius RO
is left out); the seeds' sheets are clamped over their whole ends, so their gauge length is their
length (override with the lab log's specimen row if the clamps cover more).  Grip ends are sliced
solid (:func:`grip_regions` passed to the slicer's ``solid_regions``): inside the grips the slicer
prints solid skin (``SKIN``) on every layer instead of foam.

Series (:func:`series_values`): one foam parameter swept over N values (seed 000 Fig. 23 prints
four networks, seed 002 Fig. 16 three (μ, σ), seed 003 Fig. 11 nine stretches), one G-code
each with the swept value and the specimen's geometry in its ``; foamslicer:`` header, and a
short label (``S3``) engraved into the top of a grip when the grip has room: the strokes of a
tiny built-in stroke font (5 x 7 cell) are cut ``2`` layers deep, into specimens at least four
times that thick (the header's ``engraved`` is the label really cut, empty when none is).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely import affinity

from . import shells
from .errors import UserError
from .mesh import Mesh, box_mesh, extrude_polygon

__all__ = [
    "KINDS",
    "SpecimenKind",
    "label_strokes",
    "outline",
    "series_values",
    "specimen_mesh",
    "thick_enough_to_engrave",
]


@dataclass(frozen=True)
class SpecimenKind:
    name: str
    title: str
    length: float               # overall, along x
    width: float                # overall (grip) width, along y
    thickness: float            # default, along z
    gauge_length: float
    gauge_width: float
    narrow_length: float = 0.0  # parallel narrow section (dog-bones)
    radius: float = 0.0         # shoulder radius (dog-bones)
    test_mode: str = "tension"

    @property
    def dogbone(self) -> bool:
        return self.radius > 0

    def shoulder(self) -> float:
        """Half-length from the centre to the start of the wide grip part."""
        if not self.dogbone:
            return self.length / 2
        d = (self.width - self.gauge_width) / 2
        return self.narrow_length / 2 + math.sqrt(self.radius ** 2 - (self.radius - d) ** 2)


KINDS = {k.name: k for k in (
    SpecimenKind("iso527-1a", "ISO 527-2 type 1A", 170.0, 20.0, 4.0, 75.0, 10.0, 80.0, 24.0),
    SpecimenKind("iso527-1ba", "ISO 527-2 type 1BA", 75.0, 10.0, 2.0, 25.0, 5.0, 30.0, 40.0),
    SpecimenKind("astm-d638-iv", "ASTM D638 type IV", 115.0, 19.0, 3.2, 25.0, 6.0, 33.0, 14.0),
    SpecimenKind("seed000-sheet", "seed 000 Fig. 23 sheet", 69.8, 50.0, 3.0, 69.8, 50.0),
    SpecimenKind("seed003-sheet", "seed 003 Fig. 11 sheet", 108.0, 18.0, 3.2, 108.0, 18.0),
    SpecimenKind("seed002-cube", "seed 002 Fig. 16 cube", 30.0, 30.0, 30.0, 30.0, 30.0, test_mode="compression"),
)}


def kind(name: str) -> SpecimenKind:
    if name not in KINDS:
        raise UserError(f"unknown specimen kind '{name}' (choose one of: {', '.join(KINDS)})")
    return KINDS[name]


def outline(k: SpecimenKind, arc_segments: int = 24) -> shapely.Polygon:
    """The specimen's outline in its own frame (origin at the bounding-box corner)."""
    L, W = k.length, k.width
    if not k.dogbone:
        return shapely.box(0.0, 0.0, L, W)
    w, R = k.gauge_width, k.radius
    xa, xb = k.narrow_length / 2, k.shoulder()
    t = np.linspace(0.0, 1.0, arc_segments + 1)
    ax = xa + t * (xb - xa)
    ay = w / 2 + R - np.sqrt(np.maximum(R * R - (ax - xa) ** 2, 0.0))
    ay[-1] = W / 2
    upper = [(0.0, w / 2)] + list(zip(ax, ay)) + [(L / 2, W / 2)]          # x >= 0, y >= 0 quarter
    right = upper + [(x, -y) for x, y in reversed(upper)]
    pts = right + [(-x, y) for x, y in reversed(right)]
    poly = shapely.Polygon(pts).buffer(0)
    return affinity.translate(poly, L / 2, W / 2)


def grip_regions(k: SpecimenKind) -> shapely.MultiPolygon:
    """The solid grip ends (part frame), empty for kinds without grips."""
    if not k.dogbone:
        return shapely.MultiPolygon()
    g = k.length / 2 - k.shoulder()
    return shapely.MultiPolygon([shapely.box(0.0, 0.0, g, k.width), shapely.box(k.length - g, 0.0, k.length, k.width)])


# --------------------------------------------------------------------------
# the stroke font: polylines on a 4 x 6 grid (x right, y up), one cell 5 x 7 with spacing

_FONT = {
    "0": [[(0, 0), (4, 0), (4, 6), (0, 6), (0, 0)], [(0, 0), (4, 6)]],
    "1": [[(1, 5), (2, 6), (2, 0)], [(1, 0), (3, 0)]],
    "2": [[(0, 6), (4, 6), (4, 3), (0, 3), (0, 0), (4, 0)]],
    "3": [[(0, 6), (4, 6), (4, 0), (0, 0)], [(1, 3), (4, 3)]],
    "4": [[(0, 6), (0, 3), (4, 3)], [(3, 6), (3, 0)]],
    "5": [[(4, 6), (0, 6), (0, 3), (4, 3), (4, 0), (0, 0)]],
    "6": [[(4, 6), (0, 6), (0, 0), (4, 0), (4, 3), (0, 3)]],
    "7": [[(0, 6), (4, 6), (1, 0)]],
    "8": [[(0, 0), (4, 0), (4, 6), (0, 6), (0, 0)], [(0, 3), (4, 3)]],
    "9": [[(4, 3), (0, 3), (0, 6), (4, 6), (4, 0), (0, 0)]],
    "S": [[(4, 5), (3, 6), (1, 6), (0, 5), (0, 4), (1, 3), (3, 3), (4, 2), (4, 1), (3, 0), (1, 0), (0, 1)]],
    "R": [[(0, 0), (0, 6), (3, 6), (4, 5), (4, 4), (3, 3), (0, 3)], [(2, 3), (4, 0)]],
    "-": [[(1, 3), (3, 3)]],
}


def label_strokes(text: str, height: float = 5.0, stroke: float = 0.8) -> shapely.MultiPolygon:
    """The label as polygons (strokes of width ``stroke``, characters ``height`` tall), lower-left at 0, 0."""
    bad = sorted({c for c in text if c not in _FONT})
    if bad or not text:
        raise UserError(f"label '{text}': the stroke font has only {''.join(sorted(_FONT))}")
    u = (height - stroke) / 6.0
    lines = []
    for i, ch in enumerate(text):
        x0 = i * 5.5 * u
        for poly in _FONT[ch]:
            lines.append(shapely.LineString([(x0 + x * u + stroke / 2, y * u + stroke / 2) for x, y in poly]))
    g = shapely.unary_union([ln.buffer(stroke / 2, cap_style="square", join_style="mitre") for ln in lines])
    return shells.as_multipolygon(g)


def engraving(k: SpecimenKind, text: str, margin: float = 1.2, stroke: float = 0.8) -> shapely.MultiPolygon | None:
    """The label in the middle of the right grip's top, 5 mm tall or less, or None if no size fits.

    Characters are never smaller than 4 mm with 0.8 mm strokes: the gaps between strokes stay
    at least 0.8 mm, wide enough for a 0.4 mm nozzle to print the walls between them.
    """
    grips = grip_regions(k)
    if grips.is_empty:
        return None
    grip = grips.geoms[1]
    room = shells.inset(grip, margin)
    x0, y0, x1, y1 = grip.bounds
    for height in (5.0, 4.5, 4.0):
        g = label_strokes(text, height=height, stroke=stroke)
        gx0, gy0, gx1, gy1 = g.bounds
        g = affinity.translate(g, (x0 + x1) / 2 - (gx0 + gx1) / 2, (y0 + y1) / 2 - (gy0 + gy1) / 2)
        if room.covers(g):
            return g
    return None


def thick_enough_to_engrave(thickness: float, depth: float) -> bool:
    """Whether :func:`specimen_mesh` cuts a label ``depth`` mm deep: only into a specimen at least 4 x as thick."""
    return thickness >= 4 * depth


def specimen_mesh(k: SpecimenKind, thickness: float | None = None, engrave: shapely.MultiPolygon | None = None,
                  depth: float = 0.4, name: str = "") -> Mesh:
    """A closed, outward mesh of the specimen, with ``engrave`` cut ``depth`` mm into its top
    (not into one thinner than 4 x ``depth``: :func:`thick_enough_to_engrave`)."""
    if k.name == "seed002-cube":
        b = box_mesh((k.length, k.width, k.thickness))
        return Mesh(b.vertices, b.faces, name=name or k.name)
    t = k.thickness if thickness is None else thickness
    if not (math.isfinite(t) and 0.4 <= t <= 50):
        raise UserError(f"--thickness {t:g}: out of range (0.4..50 mm)")
    shape = outline(k)
    if engrave is None or engrave.is_empty or not thick_enough_to_engrave(t, depth):
        m = extrude_polygon(shape, t)
        return Mesh(m.vertices, m.faces, name=name or k.name)
    zc = t - depth
    base = extrude_polygon(shape, zc)
    slab = extrude_polygon(shells.as_multipolygon(shape.difference(engrave)), depth, z0=zc)
    floor = extrude_polygon(engrave, depth, z0=zc)
    parts = []
    for m, keep in ((base, lambda z: ~np.all(np.isclose(z, zc), axis=1)),     # drop its top cap
                    (slab, lambda z: ~np.all(np.isclose(z, zc), axis=1)),     # drop its bottom cap
                    (floor, lambda z: np.all(np.isclose(z, zc), axis=1))):    # keep only its bottom cap
        f = m.faces[keep(m.vertices[m.faces][:, :, 2])]
        if m is floor:
            f = f[:, ::-1]                                                     # the pocket floor faces up
        parts.append(m.vertices[f].reshape(-1, 3))
    tri = np.concatenate(parts)
    verts, inv = np.unique(np.round(tri, 9), axis=0, return_inverse=True)
    return Mesh(verts, inv.reshape(-1, 3), name=name or k.name)


# --------------------------------------------------------------------------
# series and slicing

def series_values(spec: str) -> tuple[str, list[float]]:
    """'mu=0.4:0.8:5' -> ('mu', [0.4, 0.5, 0.6, 0.7, 0.8])."""
    name, sep, rng = spec.partition("=")
    parts = rng.split(":")
    if not sep or not name.strip() or len(parts) != 3:
        raise UserError(f"--series {spec}: use PARAM=V1:V2:N, e.g. mu=0.4:0.8:5")
    try:
        a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise UserError(f"--series {spec}: V1 and V2 must be numbers and N a whole number") from None
    if not (math.isfinite(a) and math.isfinite(b)) or not 1 <= n <= 99:
        raise UserError(f"--series {spec}: needs finite V1, V2 and 1 <= N <= 99")
    vals = [a] if n == 1 else [round(a + (b - a) * i / (n - 1), 10) for i in range(n)]
    return name.strip(), vals


