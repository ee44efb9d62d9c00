"""3D beams of a given radius as solids, for processes other than FFF (seed 003 §4, §6, §7).

A 3D k-nearest foam is "thickened to obtain the beam structure" (seed 003
§4): every graph edge becomes a beam of radius r, here a capsule (a cylinder
with a ball at each end; the balls join the beams at the nodes).

* :func:`beams_mesh`: a watertight STL mesh of the union of the beams, in a
  box or inside a model, by marching tetrahedra on the signed distance of the
  beams sampled on a grid.  Every cube is split into the same six Kuhn
  tetrahedra, so neighbouring cubes share their faces' diagonals and every
  crossing edge gets one vertex: the surface is closed and 2-manifold by
  construction, without mesh booleans.  The box or the model clips it
  (max of signed distances); a model's signed distance comes from its
  cross-sections (``slicer.layers.cross_section``), exact in each grid
  plane.
* :func:`sections`: the cross-section of the beams at height z, for SLA/DLP
  (§6: the B9 Creator cube; §7).  A plane cuts a capsule in a convex set:
  the cylinder in an ellipse of semi-axes r and r / |u_z| clipped to the
  beam's length, the end balls in discs; the section is the convex hull of
  sampled boundary points of those pieces (vectorized over beams), and the
  beams' sections are united with shapely.  :func:`section_png` rasterizes
  one section for a mask-projection printer.
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from .errors import UserError
from .mesh import Mesh

MAX_GRID_POINTS = 60_000_000     # samples of one distance grid
_CHUNK = 200_000                 # active cubes per marching batch

# The six Kuhn tetrahedra of the unit cube: 0 -> e_p0 -> e_p0 + e_p1 -> (1, 1, 1) for each permutation p.
# Corners are coded by bits x = 4, y = 2, z = 1; along each tetrahedron the codes only gain bits.
_PERMS = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))
_BIT = (4, 2, 1)
_TETS = np.array([[0, _BIT[p[0]], _BIT[p[0]] | _BIT[p[1]], 7] for p in _PERMS], dtype=np.int64)   # (6, 4) codes
_CODE_XYZ = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], dtype=np.float64)


def _case_table():
    """Per inside-mask of a tetrahedron's 4 corners (bit i: corner i inside): its triangles as
    3 edges (i, j), i < j, in a cyclic order (the orientation is fixed afterwards)."""
    table = []
    for case in range(16):
        ins = [i for i in range(4) if case >> i & 1]
        out = [i for i in range(4) if not case >> i & 1]
        def e(i, j):
            return (min(i, j), max(i, j))
        if len(ins) in (1, 3):
            a = ins[0] if len(ins) == 1 else out[0]
            o = [i for i in range(4) if i != a]
            table.append([[e(a, o[0]), e(a, o[1]), e(a, o[2])]])
        elif len(ins) == 2:
            (a, b), (c, d) = ins, out
            table.append([[e(a, c), e(a, d), e(b, d)], [e(a, c), e(b, d), e(b, c)]])
        else:
            table.append([])
    return table


_CASES = _case_table()


# ---- signed distances -------------------------------------------------------

def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance of points p (..., 3) to the segment [a, b] (3,)."""
    ab = b - a
    ll = float(ab @ ab)
    d = p - a
    t = np.clip((d @ ab) / ll, 0.0, 1.0) if ll > 0 else np.zeros(d.shape[:-1])
    return np.linalg.norm(d - t[..., None] * ab, axis=-1)


def _grid(box, h):
    """Grid origin, per-axis spacing (at most h) and shape covering box (x0, y0, z0, x1, y1, z1): a whole
    number of steps across the box on each axis, with the box's faces half-way between two grid planes
    (so the box's cut faces, where its distance is linear, are met exactly) and two planes outside."""
    blo, bhi = np.array(box[:3], dtype=np.float64), np.array(box[3:], dtype=np.float64)
    with np.errstate(over="ignore"):                # (a step of 1e-320 mm: inf cells, refused below)
        cells = np.maximum(np.ceil((bhi - blo) / h - 1e-9), 1.0)
    n = math.prod(float(c) + 6 for c in cells)      # in floats: a fine step's count would wrap in int64
    if n > MAX_GRID_POINTS:
        size = " x ".join(f"{c + 6:.0f}" for c in cells)
        raise UserError(f"beams: a {size} distance grid ({n:,.0f} samples, more than {MAX_GRID_POINTS:,}) at a "
                        f"{h:g} mm step: use a coarser --step or a smaller box")
    hv = np.where(bhi > blo, (bhi - blo) / cells, h)
    lo = blo - 2.5 * hv
    shape = tuple(int(c) + 6 for c in cells)
    return lo, hv, shape


def beam_field(a: np.ndarray, b: np.ndarray, radius: float, lo: np.ndarray, h, shape, cap: float) -> np.ndarray:
    """Signed distance (float64 grid ``shape``, point (i, j, k) at lo + h * (i, j, k), h per axis) to the union of the capsules
    [a_e, b_e] (+) ball(radius), exact where it is below ``cap`` and ``cap`` elsewhere."""
    f = np.full(shape, cap, dtype=np.float64)
    h = np.broadcast_to(np.asarray(h, dtype=np.float64), (3,))
    reach = radius + cap
    dims = np.array(shape)
    for pa, pb in zip(np.asarray(a, np.float64), np.asarray(b, np.float64)):
        i0 = np.maximum(np.floor((np.minimum(pa, pb) - reach - lo) / h).astype(np.int64), 0)
        i1 = np.minimum(np.ceil((np.maximum(pa, pb) + reach - lo) / h).astype(np.int64) + 1, dims)
        if np.any(i1 <= i0):
            continue
        ax = [lo[k] + h[k] * np.arange(i0[k], i1[k]) for k in range(3)]
        # Distance to the segment, by broadcasting the three axes (no meshgrid copies of the points).
        ab = pb - pa
        ll = float(ab @ ab)
        dx, dy, dz = ax[0][:, None, None] - pa[0], ax[1][None, :, None] - pa[1], ax[2][None, None, :] - pa[2]
        t = np.clip((dx * ab[0] + dy * ab[1] + dz * ab[2]) / ll, 0.0, 1.0) if ll > 0 else 0.0
        d = np.sqrt((dx - t * ab[0]) ** 2 + (dy - t * ab[1]) ** 2 + (dz - t * ab[2]) ** 2) - radius
        view = f[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
        np.minimum(view, d, out=view)
    return f


def box_field(box, lo: np.ndarray, h, shape) -> np.ndarray:
    """Signed distance to the box (x0, y0, z0, x1, y1, z1) on the grid (negative inside)."""
    h = np.broadcast_to(np.asarray(h, dtype=np.float64), (3,))
    c = (np.array(box[:3]) + np.array(box[3:])) / 2
    half = (np.array(box[3:]) - np.array(box[:3])) / 2
    q = [np.abs(lo[k] + h[k] * np.arange(shape[k]) - c[k]) - half[k] for k in range(3)]
    qx, qy, qz = q[0][:, None, None], q[1][None, :, None], q[2][None, None, :]
    outside = np.sqrt(np.maximum(qx, 0) ** 2 + np.maximum(qy, 0) ** 2 + np.maximum(qz, 0) ** 2)
    return outside + np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0)


def _clip_by_model(f: np.ndarray, model: Mesh, lo: np.ndarray, h, cap: float) -> None:
    """f = max(f, signed distance to the model), in place, where f < cap (every sample next to a sign
    change); the model's signed distance is taken in each grid plane z = const from its cross-section
    (exact in the plane)."""
    from .layers import cross_section

    nx, ny, nz = f.shape
    h = np.broadcast_to(np.asarray(h, dtype=np.float64), (3,))
    xs, ys = lo[0] + h[0] * np.arange(nx), lo[1] + h[1] * np.arange(ny)
    for k in range(nz):
        sl = f[:, :, k]
        ii, jj = np.nonzero(sl < cap)
        if not len(ii):
            continue
        region = cross_section(model, float(lo[2] + h[2] * k))
        if region.is_empty:
            sl[ii, jj] = cap
            continue
        px, py = xs[ii], ys[jj]
        dist = shapely.distance(region.boundary, shapely.points(px, py))
        inside = shapely.contains_xy(region, px, py)
        sl[ii, jj] = np.maximum(sl[ii, jj], np.where(inside, -dist, dist))


# ---- marching tetrahedra ----------------------------------------------------

def marching_tetrahedra(f: np.ndarray, lo, h, name: str = "beams") -> Mesh:
    """The closed surface f = 0 of a grid (inside f < 0) as an outward-oriented triangle mesh.

    Every cube is cut into the six Kuhn tetrahedra and the piecewise-linear
    level set of each tetrahedron is one or two triangles; vertices are
    keyed by their grid edge, so the surface is watertight and manifold
    whenever the grid's border is outside (f >= 0 there).  Crossings are
    kept 2% of an edge away from its ends, so no two vertices coincide.
    """
    f = np.asarray(f, dtype=np.float64)
    lo = np.asarray(lo, dtype=np.float64)
    h = np.broadcast_to(np.asarray(h, dtype=np.float64), (3,))
    nx, ny, nz = f.shape
    ins = f < 0
    if ins[0].any() or ins[-1].any() or ins[:, 0].any() or ins[:, -1].any() or ins[:, :, 0].any() or ins[:, :, -1].any():
        raise ValueError("marching_tetrahedra: the grid's border must be outside (f >= 0)")
    stride = np.array([ny * nz, nz, 1], dtype=np.int64)
    code_lin = (_CODE_XYZ.astype(np.int64) @ stride)                  # (8,) linear offset of each corner code
    any_in = np.zeros((nx - 1, ny - 1, nz - 1), bool)
    all_in = np.ones_like(any_in)
    for c in range(8):
        dx, dy, dz = (int(v) for v in _CODE_XYZ[c])
        sub = ins[dx:nx - 1 + dx, dy:ny - 1 + dy, dz:nz - 1 + dz]
        any_in |= sub
        all_in &= sub
    ci, cj, ck = np.nonzero(any_in & ~all_in)
    base_all = ci * stride[0] + cj * stride[1] + ck
    fr = f.ravel()
    keys, tris_dir = [], []
    for s in range(0, len(base_all), _CHUNK):
        base = base_all[s:s + _CHUNK]
        v = (base[:, None, None] + code_lin[_TETS][None, :, :]).reshape(-1, 4)      # (T, 4) lattice indices
        codes = np.broadcast_to(_TETS[None], (len(base), 6, 4)).reshape(-1, 4)
        val = fr[v]
        inside = val < 0
        case = inside @ np.array([1, 2, 4, 8])
        # Outward direction per tetrahedron: outside corners' centroid minus inside corners' centroid.
        cxyz = _CODE_XYZ[codes]                                        # (T, 4, 3)
        n_in = inside.sum(axis=1, keepdims=True)
        d = ((~inside)[..., None] * cxyz).sum(1) / np.maximum(4 - n_in, 1) - \
            (inside[..., None] * cxyz).sum(1) / np.maximum(n_in, 1)
        for cs in range(1, 15):
            sel = np.flatnonzero(case == cs)
            if not len(sel):
                continue
            for tri in _CASES[cs]:
                k3 = np.stack([v[sel, i] * 8 + (codes[sel, j] ^ codes[sel, i]) for i, j in tri], axis=1)
                keys.append(k3)
                tris_dir.append(d[sel])
    if not keys:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), name=name)
    k3 = np.concatenate(keys)
    dirs = np.concatenate(tris_dir)
    uk, inv = np.unique(k3, return_inverse=True)
    faces = inv.reshape(-1, 3).astype(np.int64)
    p0 = uk // 8
    p1 = p0 + code_lin[uk % 8]
    f0, f1 = fr[p0], fr[p1]
    t = np.clip(f0 / (f0 - f1), 0.02, 0.98)
    ijk0 = np.stack(np.unravel_index(p0, f.shape), axis=1).astype(np.float64)
    verts = lo + h * (ijk0 + t[:, None] * _CODE_XYZ[uk % 8])
    tri = verts[faces]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", nrm, dirs) < 0
    faces[flip] = faces[flip][:, ::-1]
    return Mesh(verts, faces, name=name)


def beams_mesh(a: np.ndarray, b: np.ndarray, radius: float, box, step: float | None = None,
               model: Mesh | None = None, name: str = "knearest beams") -> Mesh:
    """Watertight mesh of the capsules [a_e, b_e] (+) ball(radius) inside box (x0, y0, z0, x1, y1, z1), and
    inside ``model`` if given (seed 003 §6-7).  ``step``: grid spacing, mm (default radius / 3)."""
    radius = float(radius)
    if not (math.isfinite(radius) and radius > 0):
        raise UserError(f"beams: radius {radius:g} must be a positive length (mm)")
    h = radius / 3.0 if step is None else float(step)
    if not (math.isfinite(h) and 0 < h <= radius):
        raise UserError(f"beams: step {h:g} must be positive and at most the radius {radius:g} mm")
    box = tuple(float(v) for v in box)
    lo, hv, shape = _grid(box, h)
    cap = 2.0 * h                                  # > h sqrt(3): exact wherever a sign can change
    f = beam_field(a, b, radius, lo, hv, shape, cap)
    np.maximum(f, box_field(box, lo, hv, shape), out=f)
    if model is not None:
        _clip_by_model(f, model, lo, hv, cap)
    return marching_tetrahedra(f, lo, hv, name=name)


def check_watertight(mesh: Mesh) -> tuple[int, int]:
    """(edges not shared by exactly two faces, directed half-edges used twice): (0, 0) for a closed,
    consistently oriented surface."""
    f = mesh.faces
    tail, head = f.ravel(), f[:, [1, 2, 0]].ravel()
    nv = max(len(mesh.vertices), 1)
    und = np.minimum(tail, head) * nv + np.maximum(tail, head)
    _, cnt = np.unique(und, return_counts=True)
    _, dcnt = np.unique(tail * nv + head, return_counts=True)
    return int((cnt != 2).sum()), int((dcnt > 1).sum())


# ---- cross-sections -----------------------------------------------------------

def _circle_pts(cx, cy, rho, n):
    ang = 2 * np.pi * np.arange(n) / n
    return cx[:, None] + rho[:, None] * np.cos(ang), cy[:, None] + rho[:, None] * np.sin(ang)


def beam_sections(a: np.ndarray, b: np.ndarray, radius: float, z: float, n: int = 32, m: int = 5) -> np.ndarray:
    """Per beam that meets the plane z: the convex polygon of its capsule's section (shapely array).

    Boundary samples: the cylinder's ellipse (centre on the axis, semi-axes
    r / |u_z| along u's horizontal projection and r across) kept where it
    projects inside the beam's length, the end balls' discs, and m discs of
    balls along the part of the axis within r of the plane (for
    near-horizontal beams, where the ellipse is long); their convex hull.
    """
    a, b = np.asarray(a, np.float64).reshape(-1, 3), np.asarray(b, np.float64).reshape(-1, 3)
    r = float(radius)
    meet = (np.minimum(a[:, 2], b[:, 2]) - r < z) & (np.maximum(a[:, 2], b[:, 2]) + r > z)
    a, b = a[meet], b[meet]
    if not len(a):
        return np.array([], dtype=object)
    ab = b - a
    ln = np.linalg.norm(ab, axis=1)
    u = ab / ln[:, None]
    xs, ys, ok = [], [], []
    # Balls along the axis: t in [0, L] where |a_z + t u_z - z| < r (the end balls at t = 0 and t = L).
    uz = u[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = np.where(np.abs(uz) > 1e-12, np.minimum((z - r - a[:, 2]) / uz, (z + r - a[:, 2]) / uz), -np.inf)
        t_hi = np.where(np.abs(uz) > 1e-12, np.maximum((z - r - a[:, 2]) / uz, (z + r - a[:, 2]) / uz), np.inf)
    t0, t1 = np.clip(t_lo, 0, ln), np.clip(t_hi, 0, ln)
    for s in np.linspace(0.0, 1.0, m):
        t = t0 + s * (t1 - t0)
        c = a + t[:, None] * u
        rho2 = r * r - (c[:, 2] - z) ** 2
        rho = np.sqrt(np.maximum(rho2, 0.0))
        px, py = _circle_pts(c[:, 0], c[:, 1], rho, n)
        xs.append(px), ys.append(py), ok.append(np.broadcast_to((rho2 > 0)[:, None], px.shape))
    # The cylinder's ellipse, where it projects onto the segment.
    steep = np.abs(uz) > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = np.where(steep, (z - a[:, 2]) / uz, 0.0)
        hxy = np.linalg.norm(u[:, :2], axis=1)
        ex = np.where(hxy[:, None] > 1e-12, u[:, :2] / hxy[:, None], np.array([1.0, 0.0]))
    ey = np.stack([-ex[:, 1], ex[:, 0]], axis=1)
    c = a + tc[:, None] * u
    semi = r / np.maximum(np.abs(uz), 1e-9)
    ang = 2 * np.pi * (np.arange(2 * n) + 0.5) / (2 * n)
    px = c[:, :1] + semi[:, None] * np.cos(ang) * ex[:, :1] + r * np.sin(ang) * ey[:, :1]
    py = c[:, 1:2] + semi[:, None] * np.cos(ang) * ex[:, 1:] + r * np.sin(ang) * ey[:, 1:]
    along = (px - a[:, :1]) * u[:, :1] + (py - a[:, 1:2]) * u[:, 1:2] + (z - a[:, 2:]) * u[:, 2:]
    xs.append(px), ys.append(py), ok.append(steep[:, None] & (along >= 0) & (along <= ln[:, None]))
    X, Y, OK = np.concatenate(xs, axis=1), np.concatenate(ys, axis=1), np.concatenate(ok, axis=1)
    bi = np.broadcast_to(np.arange(len(a))[:, None], X.shape)
    pts = shapely.multipoints(np.stack([X[OK], Y[OK]], axis=1), indices=bi[OK])
    hull = shapely.convex_hull(pts)
    return hull[shapely.area(hull) > 0]


def sections(a: np.ndarray, b: np.ndarray, radius: float, z: float, clip=None, n: int = 32):
    """Union of the beams' sections at height z (a shapely geometry), clipped to ``clip`` (a shapely
    region: the box or the model's cross-section) if given (seed 003 §6-7: SLA/DLP layers)."""
    polys = beam_sections(a, b, radius, z, n=n)
    if clip is not None:
        x0, y0, x1, y1 = clip.bounds
        # Only sections that can meet the region.
        if len(polys):
            bb = shapely.bounds(polys)
            polys = polys[(bb[:, 2] >= x0) & (bb[:, 0] <= x1) & (bb[:, 3] >= y0) & (bb[:, 1] <= y1)]
    geom = shapely.union_all(polys) if len(polys) else shapely.MultiPolygon()
    if clip is not None:
        geom = shapely.intersection(geom, clip)
    return shapely.make_valid(geom) if not geom.is_valid else geom


def section_png(path, geom, box2d, px_per_mm: float = 20.0) -> tuple[int, int]:
    """A mask (white solid on black) of a section over box2d (x0, y0, x1, y1) at px_per_mm, as PNG; returns
    its size (w, h).  A pixel is solid when its centre lies in the section (no outline is added, so the
    solid area matches the polygons' to a pixel's share of the perimeter); row 0 is the top (largest y)."""
    from PIL import Image

    from .preview import save_png

    x0, y0, x1, y1 = box2d
    w, hgt = max(1, round((x1 - x0) * px_per_mm)), max(1, round((y1 - y0) * px_per_mm))
    mask = np.zeros((hgt, w), dtype=np.uint8)
    if not geom.is_empty:
        shapely.prepare(geom)
        gx0, gy0, gx1, gy1 = geom.bounds
        c0, c1 = max(math.floor((gx0 - x0) * px_per_mm), 0), min(math.ceil((gx1 - x0) * px_per_mm) + 1, w)
        r0, r1 = max(math.floor((y1 - gy1) * px_per_mm), 0), min(math.ceil((y1 - gy0) * px_per_mm) + 1, hgt)
        if c1 > c0 and r1 > r0:
            cx = x0 + (np.arange(c0, c1) + 0.5) / px_per_mm
            cy = y1 - (np.arange(r0, r1) + 0.5) / px_per_mm
            gx, gy = np.meshgrid(cx, cy)
            mask[r0:r1, c0:c1] = np.where(shapely.contains_xy(geom, gx, gy), 255, 0)
    save_png(Image.fromarray(mask, "L"), path)
    return w, hgt
