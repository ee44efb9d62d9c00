"""The orthotropic k-nearest foam: graded, oriented beam graphs on OpenCL.

Seed 003 ("Orthotropic k-nearest foams for additive manufacturing").

* §4.1 graph: nodes are the jittered-grid sites of ``slicer.sites`` (one
  site per coarse cell at least, more where ``density`` asks); each node is
  joined to its k nearest neighbours under the symmetric anisotropic
  distance of eqs. (3)-(5), M(p) = E^T U E with E = R(Theta(p)) (clockwise,
  i.e. the transpose of the frame whose first axis u points at ``angle``
  degrees from x) and U = diag(H(p)^-2), H = (h_u, 1) in 2D and
  (h_u, h_v, 1) in 3D.  An edge found from both ends is one edge.
* §4.1 "Locality": the Euclidean reach of a node's k-nearest search is
  bounded.  Here the bound is rigorous rather than the paper's empirical
  2x of the Gauss-circle lower bound: with one site per coarse cell the k-th
  distance is at most R_bar (the k-th smallest worst-case distance to a
  whole neighbouring cell), and d(p, q) >= d_p(D) (1 + s) / 2 with
  s = 1 for a constant metric (else 1 / H_max), so every neighbour lies
  within L_max = H_max * R_bar * 2 / (1 + s).  ``paper_bound`` gives the
  paper's value for comparison.
* §4.2 per-block evaluation: for a block B, sites are generated in
  B + 2 L_max and the k-nearest lists of every node in B + L_max are
  computed in ``kernels/knearest.cl`` (fixed-point coordinates, FP_CONTRACT
  off, ties by global key), which yields every edge with an endpoint in B,
  identical whatever the block (the kernel also checks, per node, that its
  exact search box fitted in the window).
* §4.1 "Connectivity": ``connectivity`` finds the graph components, inside a
  region, that do not reach the region's boundary (the foam is attached to
  the part's surface), and can drop them; it catches the density "trap" of
  Fig. 5.  ``connectivity_sweep`` does the 3D check slab by slab along z
  (the paper's "slice in 3D" sweep), one block in memory at a time.
* §7 unsupported local minima (3D foams for SLA/DLP): ``minima`` counts the
  nodes with no beam going down, and those with none going down at least
  as steeply as the overhang limit theta*; it can trim them, once or until
  none is left.  ``layer_support`` (2D foams whose fields vary with z)
  finds beams of a layer not within layer height / tan theta* of the
  layer below.
* §5.4 FFF printing: a 2D foam extruded vertically (each beam one filament
  wide).  The graph's beams are printed as ``split_beams`` makes them: each
  split at the nodes within half a bead spacing of its inside
  (``merge_tolerance``) and pieces joining the same two nodes kept once, so
  that an edge A-C beside A-B and B-C (B on A-C) or two near-collinear
  neighbours do not lay one line two or three times.  ``paths`` clips those
  beams to the region and chains them into long polylines (Euler trails; at
  high-degree nodes the straightest unused beam continues), each stretch of
  line printed exactly once.  3D foams (``beams``, for SLA/SLS meshes and
  sections) keep the graph's beams: their capsules are united, so a beam
  along another adds no material there.

2D foams use one layer of coarse cells (iz = 0) and, of subdivided cells,
only the bottom children (so one level makes 4x more sites, not 8x); the
sites are projected onto the layer's height, where the fields are read.  The
graph is therefore the same on every layer unless a field varies with z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from . import runtime, sites
from .conefoam import clip_polylines
from .errors import UserError
from .fields import constant as constant_field
from .foam import MAX_CELL, check_fill, described, warn_cell_over_part
from .graph import components, euler_trails

UNITS = 1024                     # fixed-point units per coarse cell (kernels/knearest.cl)
BEAD_SPACING = 0.4               # mm: the bead spacing a foam assumes until told (foam.make_foam's default)
SPLIT_ROUNDS = 4                 # rounds of splitting printed beams at nearby nodes (split_beams)
MAX_WINDOW_CELLS = 16_000_000    # coarse cells of one block's site window
FIELD_NAMES = ("density", "stretch", "stretch_v", "angle", "tilt", "roll")
GRID_NAMES = ("cell", "levels", "seed")


@dataclass(frozen=True)
class KNearestSettings:
    """Constant parameters of the k-nearest foam (seed 003 §4.1; lengths in mm, angles in degrees).

    ``stretch`` is h_u and ``stretch_v`` h_v (3D only); the smallest axis is 1.
    ``angle`` turns the frame about z; ``tilt`` lifts u towards z and ``roll``
    turns about u (3D only; the Euler angles of Theta).  ``drop_islands`` = 1
    leaves components not attached to the region boundary out of ``paths``.
    ``theta_star`` is the printer's overhang limit (the slope from horizontal
    that a beam must keep to support what is above it; README "Foam options"),
    used by ``minima`` and ``layer_support``.
    """

    k: int = 6
    cell: float = 2.0
    levels: int = 2
    seed: int = 0
    density: float = 0.0
    stretch: float = 1.0
    stretch_v: float = 1.0
    angle: float = 0.0
    tilt: float = 0.0
    roll: float = 0.0
    dim: int = 2
    drop_islands: int = 0
    theta_star: float = 45.0


    def validate(self) -> None:
        """One-line UserError naming the parameter and its valid range (§4.1)."""
        def bad(name, why):
            raise UserError(f"knearest foam: {name} = {getattr(self, name)} {why}")
        if not (isinstance(self.dim, int) and self.dim in (2, 3)):
            bad("dim", "is out of range (2: extruded 2D foam for FFF, 3: 3D foam)")
        kmax = 32
        if not (isinstance(self.k, int) and 2 <= self.k <= kmax):
            bad("k", f"is out of range (an integer 2..{kmax}; the paper uses 6)")
        if not (math.isfinite(self.cell) and 0.0 < self.cell <= MAX_CELL):
            bad("cell", f"is out of range (mm, 0 < cell <= {MAX_CELL:g})")
        if not (isinstance(self.levels, int) and 0 <= self.levels <= 4):
            bad("levels", "is out of range (an integer 0..4)")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**31):
            bad("seed", "is out of range (an integer 0..2147483647)")
        if not 0.0 <= self.density <= 1.0:
            bad("density", "is out of range (0 = one site per cell .. 1 = finest level)")
        if not 1.0 <= self.stretch <= MAX_STRETCH:
            bad("stretch", f"is out of range (h_u, 1 <= h_u <= {MAX_STRETCH:g}; the paper tests up to 80)")
        if not 1.0 <= self.stretch_v <= self.stretch:
            bad("stretch_v", f"is out of range (h_v, 1 <= h_v <= h_u = {self.stretch:g})")
        for name in ("angle", "tilt", "roll"):
            if not math.isfinite(getattr(self, name)):
                bad(name, "is not a number (degrees)")
        if self.dim == 2:
            for name in ("stretch_v", "tilt", "roll"):
                if getattr(self, name) != KNearestSettings.__dataclass_fields__[name].default:
                    bad(name, "is for 3D foams only (dim = 3); a 2D foam has h_v = 1 and turns by angle alone")
        if not (math.isfinite(self.theta_star) and 0.0 <= self.theta_star < 90.0):
            bad("theta_star", "is out of range (the overhang limit theta*, degrees, 0 <= theta* < 90)")
        if self.drop_islands not in (0, 1):
            bad("drop_islands", "is out of range (0: keep, 1: drop components not attached to the boundary)")


MAX_STRETCH = 100.0
_CLAMP = {"density": (0.0, 1.0), "stretch": (1.0, MAX_STRETCH), "stretch_v": (1.0, MAX_STRETCH)}


@dataclass
class Block:
    """The sites of one block's window and the k-nearest lists of its query nodes (§4.2)."""

    box: tuple                  # the block (x0, y0, z0, x1, y1, z1), mm
    reach: float                # L_max used, mm
    sites: sites.Sites
    pos: np.ndarray             # (N, 3) float64 mm (2D: z = the layer)
    fixed: np.ndarray           # (N, 4) int32 units relative to the window's first cell
    metric: np.ndarray          # (N, 6) float64 (m00, m01, m02, m11, m12, m22)
    wid: np.ndarray             # (N, 3) float64 sqrt of diag(M^-1)
    scale: float                # 2 / (1 + s)
    query: np.ndarray           # (Q,) int32 site indices of the nodes in box + reach
    nbr: np.ndarray             # (Q, k) int32 site indices
    pairs: np.ndarray           # (E, 2) int64 site indices, i < j, unique


@dataclass
class Edges:
    """Graph edges (§4.1): global site keys (E, 2), key a < key b, sorted; endpoints (E, 3) mm."""

    keys: np.ndarray
    a: np.ndarray
    b: np.ndarray

    def __len__(self):
        return len(self.keys)

    def lengths(self) -> np.ndarray:
        return np.linalg.norm(self.b - self.a, axis=1)


@dataclass
class Connectivity:
    """Components of the foam graph inside a region (§4.1 "Connectivity")."""

    components: int             # all components of the clipped graph
    detached: list              # per detached component: its node keys (int64 array)
    detached_beams: int         # beams (pieces) in detached components
    beams: int                  # all beams (pieces) inside the region

    @property
    def ok(self) -> bool:
        return not self.detached


@dataclass
class LayerSupport:
    """Beams of a layer not standing on the layer below within the overhang limit (seed 003 §5.4, issue 4).

    A beam piece of the upper layer is supported when it lies within
    ``tolerance`` = layer height / tan(theta*) of the lower layer's beams
    (the offset a wall may step out per layer at the printer's overhang
    limit theta*, as in ``tests/test_printability.py`` for the cone foam).
    """

    tolerance: float            # mm
    beams: int                  # beam pieces (segments) of the upper layer
    unsupported: np.ndarray     # (U, 2, 2) mm: upper-layer segments not within tolerance of the lower layer
    unsupported_length: float   # mm of them outside the tolerance band

    @property
    def ok(self) -> bool:
        return not len(self.unsupported)


def unsupported_beams(lower: list, upper: list, tolerance: float) -> LayerSupport:
    """Segments of the ``upper`` polylines (each (N, 2) mm) not within ``tolerance`` mm of the ``lower``
    polylines (:class:`LayerSupport`); a piece counts when more than 1% of the tolerance of it sticks out."""
    segs = [np.stack([p[:-1], p[1:]], axis=1) for p in upper if len(p) > 1]
    segs = np.concatenate(segs) if segs else np.zeros((0, 2, 2))
    n = len(segs)
    if not n:
        return LayerSupport(tolerance, 0, segs, 0.0)
    if len(lower) == len(upper) and all(np.array_equal(p, q) for p, q in zip(lower, upper)):
        return LayerSupport(tolerance, n, np.zeros((0, 2, 2)), 0.0)
    lines = [p for p in lower if len(p) > 1]
    if not lines:
        return LayerSupport(tolerance, n, segs, float(np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1).sum()))
    band = shapely.buffer(shapely.MultiLineString([shapely.LineString(p) for p in lines]), tolerance, quad_segs=16)
    shapely.prepare(band)
    geoms = shapely.linestrings(segs)
    out = ~shapely.covered_by(geoms, band)
    idx = np.flatnonzero(out)
    stick = shapely.length(shapely.difference(geoms[idx], band)) if len(idx) else np.zeros(0)
    bad = idx[stick > 0.01 * tolerance]
    return LayerSupport(tolerance, n, segs[bad], float(stick[stick > 0.01 * tolerance].sum()))


@dataclass
class Minima:
    """Unsupported local minima of a 3D foam w.r.t. the build direction +z (seed 003 §7).

    A beam *goes down* from node p to q when z_q < z_p.  It *supports* p
    when it also descends at least as steeply as the overhang limit theta*:
    z_p - z_q >= tan(theta*) |xy_p - xy_q| (theta* = 0: any descent).
    ``strict`` holds the keys of the nodes in the box with no beam going down
    at all (§7's local minima, 0.57% of the nodes in the paper); ``unsupported``
    those with no supporting beam at theta* (a superset).  Beams leaving the
    box end on the part's surface (§4.1 "Connectivity": the foam is attached
    to it), so their far nodes are never trimmed.
    """

    nodes: int                  # graph nodes inside the box
    beams: int                  # beams with an endpoint in the box, before trimming
    theta_star: float
    strict: np.ndarray          # keys (sorted) of nodes with no beam going down
    unsupported: np.ndarray     # keys (sorted) of nodes with no beam going down at >= theta*
    trimmed: np.ndarray         # keys (sorted) of the nodes trimmed (empty unless asked)
    rounds: int                 # trimming rounds run (0: none asked)
    edges: Edges                # beams with an endpoint in the box that are kept

    @property
    def fraction(self) -> float:
        """Share of the box's nodes that are strict local minima (§7)."""
        return len(self.strict) / max(self.nodes, 1)

    def summary(self) -> dict:
        return {"nodes": self.nodes, "beams": self.beams, "local_minima": len(self.strict),
                "local_minima_pct": round(100.0 * self.fraction, 3), "theta_star": self.theta_star,
                "unsupported": len(self.unsupported),
                "unsupported_pct": round(100.0 * len(self.unsupported) / max(self.nodes, 1), 3),
                "trimmed": len(self.trimmed), "rounds": self.rounds, "beams_kept": len(self.edges)}


def frames(angle, tilt, roll):
    """Frame matrices F (N, 3, 3), columns u, v, w, from Euler angles in radians (§4.1, eq. (3)).

    F = Rz(angle) Ry(-tilt) Rx(roll): u points at ``angle`` from x, lifted by
    ``tilt`` towards z.  E = R(Theta) of eq. (3) is F^T (the clockwise rotation).
    """
    ca, sa = np.cos(angle), np.sin(angle)
    ct, st = np.cos(tilt), np.sin(tilt)
    cr, sr = np.cos(roll), np.sin(roll)
    n = len(ca)
    f = np.empty((n, 3, 3))
    # Rz(a) @ Ry(-t): columns (ca ct, sa ct, st), (-sa, ca, 0), (-ca st, -sa st, ct); then @ Rx(r).
    u = np.stack([ca * ct, sa * ct, st], axis=1)
    v0 = np.stack([-sa, ca, np.zeros(n)], axis=1)
    w0 = np.stack([-ca * st, -sa * st, ct], axis=1)
    f[:, :, 0] = u
    f[:, :, 1] = v0 * cr[:, None] + w0 * sr[:, None]
    f[:, :, 2] = -v0 * sr[:, None] + w0 * cr[:, None]
    return f


def metric_tensors(h, frame):
    """§4.1: M = F diag(h^-2) F^T (eq. (3)) as (N, 6) (m00, m01, m02, m11, m12, m22), and sqrt diag(M^-1) (N, 3).

    ``h`` (N, 3) stretches along the frame axes.  Written as elementwise sums
    (no BLAS), so every site's tensor has the same bits whatever array it is in.
    """
    inv = 1.0 / (h * h)
    m = np.empty((len(h), 6))
    for col, (a, b) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        m[:, col] = (frame[:, a, 0] * frame[:, b, 0] * inv[:, 0] + frame[:, a, 1] * frame[:, b, 1] * inv[:, 1]
                     + frame[:, a, 2] * frame[:, b, 2] * inv[:, 2])
    h2 = h * h
    wid = np.sqrt(np.stack([frame[:, a, 0] ** 2 * h2[:, 0] + frame[:, a, 1] ** 2 * h2[:, 1]
                            + frame[:, a, 2] ** 2 * h2[:, 2] for a in range(3)], axis=1))
    return m, wid


def quad_form(m, d):
    """§4.1: D^T M D for rows of m (N, 6) and d (N, 3), in the kernel's order of operations (eq. (4) squared)."""
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    return (m[:, 0] * dx * dx + m[:, 3] * dy * dy + m[:, 5] * dz * dz
            + 2.0 * (m[:, 1] * dx * dy + m[:, 2] * dx * dz + m[:, 4] * dy * dz))


def quad_form_2d(m, d):
    """§4.1: the 2D D^T M D (eq. (4) squared), in the kernel's order of operations (DIM == 2)."""
    dx, dy = d[:, 0], d[:, 1]
    return m[:, 0] * dx * dx + m[:, 3] * dy * dy + 2.0 * (m[:, 1] * dx * dy)


def paper_bound(cell: float, k: int, h, dim: int) -> float:
    """§4.1 "Locality": the paper's upper bound, 2x the lower bound c h_u (k / (pi prod h))^(1/d)."""
    h = np.sort(np.asarray(h, dtype=np.float64))[::-1]
    return 2.0 * cell * h[0] * (k / (math.pi * float(np.prod(h[:dim])))) ** (1.0 / dim)


class _AtLayer:
    """A density callable read at the layer's height (2D foams extruded vertically, §5.4)."""

    def __init__(self, f, z):
        self.f, self.z = f, float(z)

    def __call__(self, p):
        q = np.array(p, dtype=np.float64, copy=True)
        q[:, 2] = self.z
        return self.f(q)


class KNearestFoam:
    """Foam interface (``slicer.foam``) for the orthotropic k-nearest foam of seed 003 (§4, §5.4)."""

    name = "knearest"
    pointwise = False              # its beams join the nodes of the region it fills (slicer.foam.Foam)
    scale_free = False             # beams are merged within half a bead spacing, in mm (slicer.foam.make_foam)

    def __init__(self, settings: KNearestSettings | None = None, fields: dict | None = None):
        self.settings = settings or KNearestSettings()
        self.settings.validate()
        self.fields = dict(fields or {})
        grid = set(self.fields) & set(GRID_NAMES)
        if grid:
            raise UserError(f"knearest foam: {', '.join(sorted(grid))} cannot be a field (they fix the site grid "
                            "of §4.1 everywhere); grade the site spacing with a density field instead")
        unknown = set(self.fields) - set(FIELD_NAMES)
        if unknown:
            raise UserError(f"knearest foam: unknown field(s) {', '.join(sorted(unknown))} "
                            f"(the knearest foam reads {', '.join(FIELD_NAMES)})")
        if self.settings.dim == 2:
            only3 = set(self.fields) & {"stretch_v", "tilt", "roll"}
            if only3:
                raise UserError(f"knearest foam: field(s) {', '.join(sorted(only3))} are for 3D foams only "
                                "(dim = 3); a 2D foam has h_v = 1 and turns by angle alone")
        self.fill = None        # what it fills of a slicer's sparse region (foam.make_foam)
        self._checked = set()
        self._last = None       # (sites keys, fixed, metric, query, nbr) of the last block, reused when equal
        self._last_paths = None  # (nbr of that graph, region WKB, drop, tolerance, paths) of the last layer
        self._last_block = None  # ((box, settings, fields), Block) of the last block
        self.spacing = BEAD_SPACING  # mm between the beads it is printed with (foam.with_spacing)

    def __getstate__(self):
        """Pickled (for ``slicer.layerpool``'s workers) without the caches of the last layer."""
        return {**self.__dict__, "_last": None, "_last_paths": None, "_last_block": None}

    # ---- parameters ------------------------------------------------------

    def parameter(self, name, pts):
        """§4.1 parameters at points; field values clamped to the valid range (``check`` refuses them in the part,
        padding sites outside it still get a valid metric)."""
        f = self.fields.get(name)
        if f is None:
            return np.full(len(pts), float(getattr(self.settings, name)))
        v = np.asarray(f(pts), dtype=np.float64)
        lim = _CLAMP.get(name)
        return np.clip(v, *lim) if lim else v

    def _ranges(self, box, clamp=True):
        """(lo, hi) of every parameter over box (fields' bounds, §4.1), clamped to the valid ranges."""
        out = {}
        for name in FIELD_NAMES:
            f = self.fields.get(name)
            v = float(getattr(self.settings, name))
            lo, hi = (float(x) for x in f.bounds(box)) if f is not None else (v, v)
            lim = _CLAMP.get(name)
            if clamp and lim and f is not None:
                lo, hi = min(max(lo, lim[0]), lim[1]), min(max(hi, lim[0]), lim[1])
            out[name] = (lo, hi)
        return out

    def check(self, box) -> None:
        """Validate the settings and every field's range over box (x0, y0, z0, x1, y1, z1) (§4.1), and
        what a slicer's foam fills where its density is highest (``slicer.foam.check_fill``).  The box is
        the part's: a cell chosen for an infill density that is larger than the part is warned about
        on stderr (``slicer.foam.warn_cell_over_part``)."""
        self._check(box, part=True)

    def _check(self, box, part: bool) -> None:
        """:meth:`check`; ``part`` False for a block's own box (a layer's region: no warning)."""
        self.settings.validate()
        r = self._ranges(tuple(float(v) for v in box), clamp=False)
        allowed = {"density": (0.0, 1.0, "0..1"), "stretch": (1.0, MAX_STRETCH, f"h_u, 1..{MAX_STRETCH:g}"),
                   "stretch_v": (1.0, MAX_STRETCH, f"h_v, 1..{MAX_STRETCH:g}")}
        for name, (lo, hi) in r.items():
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise UserError(f"knearest foam: field '{name}' has non-finite values in the part")
            if name in self.fields and name in allowed:
                a, b, text = allowed[name]
                if lo < a - 1e-12 or hi > b + 1e-12:
                    raise UserError(f"knearest foam: field '{name}' ranges {lo:g}..{hi:g} in the part, "
                                    f"outside the valid range {text}")
        check_fill(self, r["density"][1])
        if part:
            warn_cell_over_part(self, box)
        self._checked.add(tuple(box))

    def _metric(self, pts):
        """Per site: metric tensors and sqrt diag(M^-1) (§4.1, eq. (3)); 2D frames turn about z only."""
        s = self.settings
        hu = self.parameter("stretch", pts)
        hv = self.parameter("stretch_v", pts) if s.dim == 3 else np.ones(len(pts))
        h = np.stack([hu, hv, np.ones(len(pts))], axis=1)
        if s.dim == 2:
            z = np.zeros(len(pts))
            fr = frames(np.radians(self.parameter("angle", pts)), z, z)
        else:
            fr = frames(*(np.radians(self.parameter(n, pts)) for n in ("angle", "tilt", "roll")))
        return metric_tensors(h, fr)

    # ---- locality (§4.1) -------------------------------------------------

    def nb_cells(self) -> int:
        """§4.1 "Locality": cells each side of a node's cell whose sites give the kernel's first bound (>= k sites besides it)."""
        d, k = self.settings.dim, self.settings.k
        r = 1
        while (2 * r + 1) ** d - 1 < k:
            r += 1
        return r

    def reach(self, window) -> tuple[float, float]:
        """(L_max mm, scale = 2 / (1 + s)) for the fields' ranges over window (§4.1 "Locality").

        R_bar: the k-th smallest, over neighbouring coarse cells a != 0, of the
        largest distance from any point of a cell to any point of cell a
        (the corners of the box (a +- 1) c) under the least stretched metric
        of the range (a 2D frame turning over an angle range: the worst angle
        of the range per corner; a 3D frame that varies: d <= |D|).  One
        site per coarse cell makes the k-th distance <= R_bar, and
        d(p, q) >= d_p(D) (1 + s) / 2 >= |D| (1 + s) / (2 H_max).
        """
        s = self.settings
        r = self._ranges(window)
        dim, k, c = s.dim, s.k, s.cell
        hmax = max(r["stretch"][1], r["stretch_v"][1] if dim == 3 else 1.0)
        frame_names = ("angle",) if dim == 2 else ("angle", "tilt", "roll")
        frame_const = all(r[n][1] - r[n][0] <= 0 for n in frame_names)
        m = k // 2 + 2
        ax = np.arange(-m, m + 1)
        grids = np.meshgrid(*([ax] * dim), indexing="ij")
        off = np.stack([g.ravel() for g in grids], axis=1).astype(np.float64)
        off = off[np.any(off != 0, axis=1)]
        corners = np.array(np.meshgrid(*([[-1.0, 1.0]] * dim), indexing="ij")).reshape(dim, -1).T
        d = (off[:, None, :] + corners[None, :, :]) * c          # (n, 2^dim, dim)
        flat = d.reshape(-1, dim)
        if frame_const:
            hu = r["stretch"][0]
            hv = r["stretch_v"][0] if dim == 3 else 1.0
            ang = [np.radians(np.array([r[n][0]])) for n in ("angle", "tilt", "roll")]
            if dim == 2:
                ang[1] = ang[2] = np.zeros(1)
            mt, _ = metric_tensors(np.array([[hu, hv, 1.0]]), frames(*ang))
            full = np.zeros((len(flat), 3))
            full[:, :dim] = flat
            dist = np.sqrt(np.maximum(quad_form(np.repeat(mt, len(flat), axis=0), full), 0.0))
        elif dim == 2 and r["angle"][1] - r["angle"][0] < 180.0:
            # 2D frame turning over [a0, a1]: d^2 = |D|^2 (1 - (1 - h_u^-2) cos^2(phi - a)), phi = D's direction;
            # its largest value over the range has the smallest cos^2: 0 if phi - 90 deg (mod 180) is in range,
            # else at an end of the range.
            a0, a1 = math.radians(r["angle"][0]), math.radians(r["angle"][1])
            phi = np.arctan2(flat[:, 1], flat[:, 0])
            t0 = phi - math.pi / 2
            hit = t0 + np.ceil((a0 - t0) / math.pi) * math.pi <= a1
            cmin = np.where(hit, 0.0, np.minimum(np.cos(phi - a0) ** 2, np.cos(phi - a1) ** 2))
            hu = r["stretch"][0]
            dist = np.linalg.norm(flat, axis=1) * np.sqrt(1.0 - (1.0 - hu ** -2.0) * cmin) * (1.0 + 1e-9)
        else:               # any frame: d <= |D| (the smallest axis is 1)
            dist = np.linalg.norm(flat, axis=1)
        worst = dist.reshape(len(off), -1).max(axis=1)
        rbar = float(np.sort(worst)[k - 1])
        if frame_const:     # same frame: d_q / d_p >= min over axes of h_lo / h_hi
            sfac = min(r["stretch"][0] / r["stretch"][1],
                       r["stretch_v"][0] / r["stretch_v"][1] if dim == 3 else 1.0)
        else:               # d_q >= |D| / H_max and d_p <= |D|
            sfac = 1.0 / hmax
        scale = 2.0 / (1.0 + sfac)
        lmax = hmax * rbar * scale * (1.0 + 1e-6) + 0.01 * c
        lmax = max(lmax, (self.nb_cells() + 1) * c * math.sqrt(dim))
        return lmax, scale

    def _window(self, box):
        """§4.2: L_max and scale, with field ranges over the whole site window box + 2 L_max (grown to a fixed point)."""
        lmax, scale = self.reach(box)
        for _ in range(30):
            win = _dilate(box, 2 * lmax, self.settings.dim)
            l2, s2 = self.reach(win)
            if l2 <= lmax and s2 <= scale:
                break
            lmax, scale = max(l2, lmax), max(s2, scale)
        return lmax, scale

    # ---- blocks (§4.2) ---------------------------------------------------

    def block(self, box, grow: float = 0.0) -> Block:
        """Sites in box + 2 L_max and the k-nearest lists of the nodes in box + L_max (§4.2).

        ``box`` (x0, y0, z0, x1, y1, z1) mm; for a 2D foam z0 is the layer's height.  ``grow`` (mm)
        widens the block by that much (the printed beams of a 2D layer: ``_printed_pairs``) once the
        fields have been checked over ``box`` itself.
        """
        s = self.settings
        box = tuple(float(v) for v in box)
        if not all(box[a] <= box[a + 3] for a in range(3)):
            raise UserError(f"knearest foam: empty block {box} (give x0 <= x1, y0 <= y1, z0 <= z1)")
        if box not in self._checked:
            self._check(box, part=False)
        dim = s.dim
        zl = box[2]
        if dim == 2:
            box = (box[0], box[1], zl, box[3], box[4], zl)
        if grow > 0:
            box = _dilate(box, float(grow), dim)
        memo = (box, self.settings, tuple((k, id(f)) for k, f in sorted(self.fields.items())))
        if self._last_block is not None and self._last_block[0] == memo:
            return self._last_block[1]          # the same block again (a layer's paths ask twice)
        lmax, scale = self._window(box)
        win = _dilate(box, 2 * lmax, dim)
        lo = np.floor(np.array(win[:3]) / s.cell).astype(np.int64)
        hi = np.floor(np.array(win[3:]) / s.cell).astype(np.int64)
        if dim == 2:
            lo[2] = hi[2] = 0
        ncell = int(np.prod(hi - lo + 1))
        if ncell > MAX_WINDOW_CELLS:
            raise UserError(f"knearest foam: a block needs {ncell:,} coarse cells (more than {MAX_WINDOW_CELLS:,}) "
                            f"at cell {s.cell:g} mm and reach {lmax:.1f} mm: use a larger cell, a smaller stretch "
                            "or a smaller part")
        dens = self.fields.get("density")
        if dens is None and s.density > 0:
            dens = constant_field(s.density)
        if dens is not None and dim == 2:
            dens = _AtLayer(dens, zl)
        grid = sites.SiteGrid(cell=s.cell, levels=s.levels, seed=s.seed)
        st = sites.generate(grid, lo, hi, dens)
        if dim == 2:
            st = _bottom_layer(st, s.cell)
        pos = st.pos.copy()
        if dim == 2:
            pos[:, 2] = zl
        fixed = np.zeros((len(st), 4), dtype=np.int64)
        fixed[:, :3] = np.rint(st.pos / (s.cell / UNITS)).astype(np.int64) - lo * UNITS
        if dim == 2:
            fixed[:, 2] = 0
        if fixed.max(initial=0) >= 2**31 - 2**20:
            raise UserError("knearest foam: a block spans too many cells for 32-bit coordinates: use a larger cell")
        fixed = fixed.astype(np.int32)
        metric, wid = self._metric(pos)
        qlo, qhi = np.array(_dilate(box, lmax, dim)[:3]), np.array(_dilate(box, lmax, dim)[3:])
        inq = np.all((pos[:, :dim] >= qlo[:dim]) & (pos[:, :dim] <= qhi[:dim]), axis=1)
        query = np.flatnonzero(inq).astype(np.int32)
        nbr = self._knn(st, fixed, metric, wid, scale, query, hi - lo + 1)
        a = np.repeat(query.astype(np.int64), s.k)
        b = nbr.ravel().astype(np.int64)
        pairs = np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1), axis=0)
        out = Block(box=box, reach=lmax, sites=st, pos=pos, fixed=fixed, metric=metric, wid=wid, scale=scale,
                    query=query, nbr=nbr, pairs=pairs)
        self._last_block = (memo, out)
        return out

    def _knn(self, st, fixed, metric, wid, scale, query, shape):
        """k-nearest site indices (Q, k) of the query sites, in kernels/knearest.cl (§4.1, eqs. (4)-(5))."""
        import pyopencl as cl

        s = self.settings
        last = self._last
        if (last is not None and np.array_equal(last[0], st.key) and np.array_equal(last[1], fixed)
                and np.array_equal(last[2], metric) and np.array_equal(last[3], query) and last[5] == scale):
            return last[4]          # same sites, same metric: the same graph (e.g. the next layer of a 2D foam)
        nq = len(query)
        nbr = np.empty((nq, s.k), dtype=np.int32)
        if nq:
            rt = runtime.get()
            if not rt.device.double_fp_config:
                raise UserError(f"knearest foam: the OpenCL device {rt.name} has no double precision; "
                                "pick another with --device")
            defs = {"DIM": s.dim, "K": s.k, "NB": self.nb_cells()}
            nbr_b, flag_b = rt.empty(nbr.nbytes), rt.empty(nq * 4)
            nx, ny, nz = (int(v) for v in shape)
            rt.kernel("knearest", "knn", defs)(
                rt.queue, (-(-nq // 64) * 64,), (64,), rt.buffer(fixed), rt.buffer(metric), rt.buffer(wid),
                rt.buffer(st.key.astype(np.int64)), rt.buffer(st.cell_start.astype(np.int32)),
                np.int32(nx), np.int32(ny), np.int32(nz), np.float64(scale),
                rt.buffer(query), np.int32(nq), nbr_b, flag_b)
            flag = np.empty(nq, dtype=np.int32)
            cl.enqueue_copy(rt.queue, nbr, nbr_b)
            cl.enqueue_copy(rt.queue, flag, flag_b)
            if flag.any():
                raise RuntimeError(f"knearest: {int((flag != 0).sum())} nodes' search left the site window "
                                   "(the locality bound is wrong)")
        self._last = (st.key, fixed, metric, query, nbr, scale)
        return nbr

    def edges(self, box) -> Edges:
        """Every graph edge with an endpoint in the half-open block [x0, x1) x [y0, y1) x [z0, z1) (§4.2).

        For a 2D foam only x and y count and z0 is the layer's height.
        Identical in any overlapping block: edges are keyed by global site ids.
        """
        b = self.block(box)
        return _edges_touching(b, box, self.settings.dim)

    # ---- FFF paths (§5.4) ------------------------------------------------

    def merge_tolerance(self) -> float:
        """mm: a node this close to the inside of a printed beam splits the beam there (§5.4,
        ``split_beams``): half the bead spacing (``spacing``, which the slicer gives the foam), at
        most a quarter of the coarse cell (so that what the splitting touches stays in a block's window)."""
        return max(0.0, min(0.5 * float(self.spacing), 0.25 * self.settings.cell))

    def _printed_pairs(self, z: float, bounds):
        """(block, site-index pairs (P, 2)) of the printed beams of layer z (``split_beams``) whose
        bounding boxes meet ``bounds`` (x0, y0, x1, y1).

        A printed beam lies within g = SPLIT_ROUNDS x the tolerance of its graph edge, so the graph
        edges split are those meeting the bounds grown by g, taken from the block of the bounds
        grown by g, where every such edge is complete (both ends within L_max of it) and every node
        within g of one is a site of the window (g <= cell < L_max): the printed beams of a place are
        the same whatever the block (§4.2)."""
        x0, y0, x1, y1 = (float(v) for v in bounds)
        tol = self.merge_tolerance()
        g = SPLIT_ROUNDS * tol
        b = self.block((x0, y0, z, x1, y1, z), grow=g)
        pr = b.pairs
        pr = pr[_meets(b.pos[pr[:, 0], :2], b.pos[pr[:, 1], :2], (x0 - g, y0 - g, x1 + g, y1 + g))]
        pr = split_beams(b.pos[:, :2], b.sites.key, pr, tol)
        pr = pr[_meets(b.pos[pr[:, 0], :2], b.pos[pr[:, 1], :2], (x0, y0, x1, y1))]
        return b, pr

    def printed_edges(self, box) -> Edges:
        """The beams of a 2D foam's layer as they are printed (§5.4; ``split_beams``) that meet the
        closed box (x0, y0, z, x1, y1, z): every graph edge split at the nodes within
        ``merge_tolerance`` of its inside, each stretch of line once.  Keyed by global site ids and
        sorted like :meth:`edges`, and the same in any overlapping block."""
        if self.settings.dim != 2:
            raise UserError("knearest foam: printed beams are those of a 2D foam's layer (dim = 2)")
        box = tuple(float(v) for v in box)
        b, pr = self._printed_pairs(box[2], (box[0], box[1], box[3], box[4]))
        lines = shapely.linestrings(np.stack([b.pos[pr[:, 0], :2], b.pos[pr[:, 1], :2]], axis=1))
        pr = pr[shapely.intersects(lines, shapely.box(box[0], box[1], box[3], box[4]))]
        keys = b.sites.key[pr]
        flip = keys[:, 0] > keys[:, 1]
        pr = np.where(flip[:, None], pr[:, ::-1], pr)
        keys = b.sites.key[pr]
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        pr, keys = pr[order], keys[order]
        return Edges(keys=keys, a=b.pos[pr[:, 0]], b=b.pos[pr[:, 1]])

    def _pieces(self, z: float, region):
        """Printed beams of layer z (``_printed_pairs``) clipped to region (§5.4): segments (P, 2, 2) mm, vertex
        ids (P, 2), and per vertex: on the region's boundary, its node's site key (-1 for a cut end), whether
        it is a graph node."""
        if self.settings.dim != 2:
            raise UserError("knearest foam: FFF layers need a 2D foam (dim = 2, extruded vertically, seed 003 §5.4); "
                            "3D foams are not sliced into layers yet")
        if region is None or region.is_empty:
            raise UserError("knearest foam: the region to fill is empty")
        # The printed beams (split at the nodes on them, each stretch once) that may meet the region.
        b, pr = self._printed_pairs(z, region.bounds)
        pa, pb = b.pos[pr[:, 0], :2], b.pos[pr[:, 1], :2]
        pts = np.stack([pa, pb], axis=1).reshape(-1, 2)
        ids = np.repeat(np.arange(len(pr)), 2)
        pieces = clip_polylines(pts, ids, region)
        if pieces:
            allc = np.concatenate(pieces)
            last = np.cumsum([len(p) for p in pieces]) - 1
            first = np.ones(len(allc) - 1, bool)
            first[last[:-1]] = False            # no segment from a piece's last point to the next piece
            i = np.flatnonzero(first & np.any(allc[1:] != allc[:-1], axis=1))
            segs = np.stack([allc[i], allc[i + 1]], axis=1)
        else:
            segs = np.zeros((0, 2, 2))
        if not len(segs):
            return (np.zeros((0, 2, 2)), np.zeros((0, 2), dtype=np.int64), np.zeros(0, bool), np.zeros(0, np.int64),
                    np.zeros(0, bool))
        # Vertices: graph nodes by their exact coordinates, every other end a boundary vertex of its own.
        used = np.unique(pr.ravel())
        ncx = b.pos[used, 0] + 1j * b.pos[used, 1]
        order = np.argsort(ncx, kind="stable")
        ncx, used = ncx[order], used[order]
        ends = segs.reshape(-1, 2)
        ecx = ends[:, 0] + 1j * ends[:, 1]
        at = np.clip(np.searchsorted(ncx, ecx), 0, max(len(ncx) - 1, 0))
        is_node = (ncx[at] == ecx) if len(ncx) else np.zeros(len(ecx), bool)
        node = np.where(is_node, used[at] if len(used) else 0, -1)
        # Node vertices first (by site index), then one boundary vertex per other end.
        uniq, inv = np.unique(node[is_node], return_inverse=True)
        vid = np.empty(len(ends), dtype=np.int64)
        vid[is_node] = inv
        nb = int((~is_node).sum())
        vid[~is_node] = len(uniq) + np.arange(nb)
        bnd = np.concatenate([np.zeros(len(uniq), bool), np.ones(nb, bool)])
        vkey = np.concatenate([b.sites.key[uniq], -np.ones(nb, np.int64)])
        vid = vid.reshape(-1, 2)
        # A node lying on the region's boundary attaches its component too.
        vk = vkey
        isnode = np.arange(len(bnd)) < len(uniq)
        node_v = np.flatnonzero(~bnd)
        if len(node_v):
            vx = np.empty((len(bnd), 2))
            vx[vid[:, 0]] = segs[:, 0]
            vx[vid[:, 1]] = segs[:, 1]
            on = shapely.distance(region.boundary, shapely.points(vx[node_v])) <= 1e-9
            bnd[node_v[on]] = True
        return segs, vid, bnd, vk, isnode

    def connectivity(self, z: float | None = None, region=None, box=None, drop: bool = False):
        """Components not attached to the region boundary (§4.1 "Connectivity"; per layer for 2D).

        2D: ``z`` and a shapely ``region``; the printed beams (``split_beams``: a
        node on a beam joins it) are clipped to it and a component is attached
        when it reaches the region's boundary.  3D:
        ``box`` (x0, y0, z0, x1, y1, z1); a component is attached when one of
        its edges leaves the box.  Returns a :class:`Connectivity`; with
        ``drop`` (2D) also the layer's paths without the detached components.
        """
        if self.settings.dim == 2:
            segs, vid, bnd, vk, isnode = self._pieces(z, region)
            comp = components(len(bnd), vid)
            attached = np.zeros(0, bool)
            if len(comp):
                _, comp = np.unique(comp, return_inverse=True)      # components 0..C-1
                attached = np.zeros(comp.max() + 1, bool)
                attached[comp[bnd]] = True                         # reaches the region's boundary
            detached = [np.sort(vk[(comp == c) & isnode]) for c in np.flatnonzero(~attached)]
            bad_seg = ~attached[comp[vid[:, 0]]] if len(vid) else np.zeros(0, bool)
            rep = Connectivity(components=len(attached), detached=detached,
                               detached_beams=int(bad_seg.sum()), beams=len(segs))
            if drop:
                return rep, euler_trails(list(segs[~bad_seg]), vid[~bad_seg], len(bnd))
            return rep
        if box is None:
            raise UserError("knearest foam: connectivity of a 3D foam needs a box (x0, y0, z0, x1, y1, z1)")
        b = self.block(box)
        inside = _inside(b.pos, box, 3)
        pr = b.pairs[inside[b.pairs[:, 0]] | inside[b.pairs[:, 1]]]
        comp = components(len(b.pos), pr)
        comp_in = np.unique(comp[np.flatnonzero(inside)])
        attached_roots = set(comp[pr[~(inside[pr[:, 0]] & inside[pr[:, 1]])].ravel()].tolist())
        detached = [np.sort(b.sites.key[inside & (comp == c)]) for c in comp_in if c not in attached_roots]
        inner = inside[pr[:, 0]] & inside[pr[:, 1]]
        nbad = int((~np.isin(comp[pr[inner, 0]], np.array(sorted(attached_roots), dtype=np.int64))).sum())
        return Connectivity(components=len(comp_in), detached=detached, detached_beams=nbad, beams=len(pr))

    # ---- build direction (§7) ------------------------------------------------

    def minima(self, box, theta_star: float = 0.0, trim: str = "none") -> Minima:
        """Unsupported local minima w.r.t. +z among the nodes of the half-open box (§7; :class:`Minima`).

        ``theta_star`` (degrees) sets when a descending beam supports its
        upper node; the default 0 counts §7's local minima (any descent
        supports; the resin processes §7 trims them for).  Pass the printer's
        overhang limit (``settings.theta_star``) to ask for steeper support:
        at 45 degrees about 29% of an isotropic foam's nodes lack it.  ``trim``: "none";
        "once" drops the beams of the unsupported nodes; "iterate" repeats
        that until every node left in the box has a supporting beam (a node
        whose only support was trimmed is trimmed in turn).
        """
        if self.settings.dim != 3:
            raise UserError("knearest foam: local minima w.r.t. the build direction are for 3D foams (dim = 3); "
                            "a 2D foam is extruded vertically and every node stands on the layer below")
        if trim not in ("none", "once", "iterate"):
            raise UserError(f"knearest foam: trim = {trim!r} is not one of none, once, iterate")
        ts = float(theta_star)
        if not (math.isfinite(ts) and 0.0 <= ts < 90.0):
            raise UserError(f"knearest foam: theta* = {ts:g} is out of range (degrees, 0 <= theta* < 90)")
        box = tuple(float(v) for v in box)
        b = self.block(box)
        inside = _inside(b.pos, box, 3)
        pr = b.pairs[inside[b.pairs[:, 0]] | inside[b.pairs[:, 1]]]
        dz = b.pos[pr[:, 0], 2] - b.pos[pr[:, 1], 2]          # > 0: the beam goes down from pr[:, 0]
        run = np.linalg.norm(b.pos[pr[:, 0], :2] - b.pos[pr[:, 1], :2], axis=1)

        def lacking(tan_t, alive):
            keep = alive[pr[:, 0]] & alive[pr[:, 1]]
            steep = np.abs(dz) >= tan_t * run
            sup = np.zeros(len(b.pos), bool)
            sup[pr[keep & steep & (dz > 0), 0]] = True
            sup[pr[keep & steep & (dz < 0), 1]] = True
            return inside & alive & ~sup

        everyone = np.ones(len(b.pos), bool)
        strict = lacking(0.0, everyone)
        tan_t = math.tan(math.radians(ts))
        bad = lacking(tan_t, everyone)
        alive, rounds = everyone.copy(), 0
        if trim != "none":
            cur = bad
            while cur.any():
                alive &= ~cur
                rounds += 1
                if trim == "once":
                    break
                cur = lacking(tan_t, alive)
        kept = pr[alive[pr[:, 0]] & alive[pr[:, 1]]]
        keys = b.sites.key[kept]
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        kept, keys = kept[order], keys[order]
        return Minima(nodes=int(inside.sum()), beams=len(pr), theta_star=ts,
                      strict=np.sort(b.sites.key[strict]), unsupported=np.sort(b.sites.key[bad]),
                      trimmed=np.sort(b.sites.key[inside & ~alive]), rounds=rounds,
                      edges=Edges(keys=keys, a=b.pos[kept[:, 0]], b=b.pos[kept[:, 1]]))

    def layer_support(self, z_below: float, z_above: float, region, theta_star: float | None = None) -> LayerSupport:
        """Beams of layer ``z_above`` not within (z_above - z_below) / tan(theta*) of layer ``z_below``'s beams,
        both clipped to ``region`` (:class:`LayerSupport`).  Only a field that varies with z changes a 2D
        foam from layer to layer (§5.4: extruded vertically); theta* defaults to the settings'."""
        if self.settings.dim != 2:
            raise UserError("knearest foam: layer support is for 2D foams printed on FFF (dim = 2)")
        ts = self.settings.theta_star if theta_star is None else float(theta_star)
        dz = float(z_above) - float(z_below)
        if not dz > 0:
            raise UserError(f"knearest foam: layer support needs z_above > z_below (got {z_below:g}, {z_above:g})")
        tol = math.inf if ts <= 0 else dz / math.tan(math.radians(ts))
        lower = self.paths(z_below, region)
        upper = self.paths(z_above, region)
        if math.isinf(tol):
            return unsupported_beams(upper, upper, 1.0)
        return unsupported_beams(lower, upper, tol)

    def beams(self, box, pad: float = 0.0, trim: str = "none", theta_star: float = 0.0) -> Edges:
        """3D beams (graph edges) that may meet the box grown by ``pad`` (e.g. the beam radius), for
        meshes and cross-sections (§7, processes other than FFF).  Both ends of such a beam lie within
        L_max of the box, so its pair is in the block.  With ``trim`` the unsupported minima of the box
        are trimmed first (:meth:`minima`)."""
        if self.settings.dim != 3:
            raise UserError("knearest foam: beams of a given radius need a 3D foam (--foam-param dim=3)")
        box = tuple(float(v) for v in box)
        b = self.block(box)
        pr = b.pairs
        if trim != "none":
            m = self.minima(box, theta_star=theta_star, trim=trim)
            gone = np.isin(b.sites.key, m.trimmed)
            pr = pr[~(gone[pr[:, 0]] | gone[pr[:, 1]])]
        pa, pb = b.pos[pr[:, 0]], b.pos[pr[:, 1]]
        lo, hi = np.array(box[:3]) - pad, np.array(box[3:]) + pad
        meet = np.all((np.maximum(pa, pb) >= lo) & (np.minimum(pa, pb) <= hi), axis=1)
        pr = pr[meet]
        keys = b.sites.key[pr]
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        pr, keys = pr[order], keys[order]
        return Edges(keys=keys, a=b.pos[pr[:, 0]], b=b.pos[pr[:, 1]])

    def connectivity_sweep(self, box, slab: float | None = None) -> Connectivity:
        """3D connectivity by a sweep of slabs along z (§4.1 "Connectivity": "a sweeping scheme (line in 2D,
        slice in 3D)"), the same report as ``connectivity(box=...)`` with one block per slab in memory.

        Slab [z, z + slab) gives every edge with an endpoint in it (§4.2).
        Components are merged by a union-find over the nodes still live;
        after a slab, a component none of whose nodes lies above the slab (an
        outside node counts L_max higher: a later inside node may still join
        it) has seen all its edges: it is final, attached when one of its
        edges left the box, and forgotten.  ``slab`` defaults to 4 cells.
        """
        s = self.settings
        if s.dim != 3:
            raise UserError("knearest foam: the connectivity sweep is for 3D foams (dim = 3); "
                            "2D foams are checked per layer")
        box = tuple(float(v) for v in box)
        x0, y0, z0, x1, y1, z1 = box
        step = 4.0 * s.cell if slab is None else float(slab)
        if not step > 0:
            raise UserError(f"knearest foam: slab {step:g} must be a positive height (mm)")
        live_key = np.zeros(0, np.int64)           # nodes of unfinished components (outside nodes too)
        live_z = np.zeros(0)
        live_in = np.zeros(0, bool)
        live_lab = np.zeros(0, np.int64)
        live_nb = np.zeros(0, np.int64)
        ncomp, detached, nbad, nbeams = 0, [], 0, 0
        reach = self._window(box)[0]                # L_max over the whole box: no edge is longer
        zs = z0
        while zs < z1:
            ze = min(zs + step, z1)
            e = self.edges((x0, y0, zs, x1, y1, ze))
            ina, inb = _inside(e.a, box, 3), _inside(e.b, box, 3)
            inner = ina & inb
            # Count an inner edge in the slab of its lower end (ties: end a); boundary edges are met once.
            low_z = np.where(e.a[:, 2] <= e.b[:, 2], e.a[:, 2], e.b[:, 2])
            mine = inner & (low_z >= zs) & (low_z < ze)
            nbeams += int((~inner).sum()) + int(mine.sum())
            ne, nl = len(e), len(live_key)
            keys = np.concatenate([live_key, e.keys[:, 0], e.keys[:, 1]])
            zall = np.concatenate([live_z, e.a[:, 2], e.b[:, 2]])
            inall = np.concatenate([live_in, ina, inb])
            uk, first, inv = np.unique(keys, return_index=True, return_inverse=True)
            uz, uin = zall[first], inall[first]
            uz = np.where(uin, uz, uz + reach)      # an outside node may meet inside nodes up to L_max above
            li, ia, ib = inv[:nl], inv[nl:nl + ne], inv[nl + ne:]
            pairs = [np.stack([ia, ib], axis=1)]
            if nl:
                _, rep_first = np.unique(live_lab, return_index=True)
                rep = np.empty(int(live_lab.max()) + 1, np.int64)
                rep[live_lab[rep_first]] = li[rep_first]
                pairs.append(np.stack([li, rep[live_lab]], axis=1))
            comp = components(len(uk), np.concatenate(pairs))
            _, comp = np.unique(comp, return_inverse=True)
            nc = int(comp.max()) + 1 if len(comp) else 0
            att = np.zeros(nc, bool)
            att[comp[~uin]] = True                  # an outside node: one of its edges left the box
            nb = np.zeros(nc, np.int64)
            if nl:
                np.add.at(nb, comp[li[rep_first]], live_nb[live_lab[rep_first]])
            np.add.at(nb, comp[ia[mine]], 1)
            zmax = np.full(nc, -np.inf)
            np.maximum.at(zmax, comp, uz)
            has_in = np.zeros(nc, bool)
            has_in[comp[uin]] = True
            final = zmax < ze if ze < z1 else np.ones(nc, bool)
            ncomp += int((final & has_in).sum())
            for c in np.flatnonzero(final & ~att & has_in):
                detached.append(np.sort(uk[comp == c]))
                nbad += int(nb[c])
            keep = ~final[comp]
            old = np.flatnonzero(~final)
            relabel = np.full(nc, -1, np.int64)
            relabel[old] = np.arange(len(old))
            live_key, live_z, live_in, live_lab = uk[keep], uz[keep], uin[keep], relabel[comp[keep]]
            live_nb = nb[old]
            zs = ze
        return Connectivity(components=ncomp, detached=detached, detached_beams=nbad, beams=nbeams)

    def paths(self, z: float, region) -> list[np.ndarray]:
        """Deposition polylines (N, 2) in mm inside ``region`` at height z (Foam interface, §5.4).

        The layer's printed beams (``split_beams``: split at the nodes within
        ``merge_tolerance`` of them, each stretch of line once), clipped to the
        region and chained into Euler trails: each printed beam exactly once,
        as few extrusion starts as the odd-degree vertices allow (one per pair,
        per component), the straightest unused beam continuing at each node.  ``drop_islands`` = 1 leaves out the
        components not attached to the region's boundary.
        """
        if self.settings.dim == 2 and region is not None and not region.is_empty:
            # The same graph (the k-nearest lists were reused) and the same region: the same paths.
            x0, y0, x1, y1 = region.bounds
            tol = self.merge_tolerance()
            nbr = self.block((x0, y0, z, x1, y1, z), grow=SPLIT_ROUNDS * tol).nbr
            wkb = shapely.to_wkb(region)
            c = self._last_paths
            if (c is not None and c[0] is nbr and c[1] == wkb and c[2] == self.settings.drop_islands
                    and c[3] == tol):
                return [p.copy() for p in c[4]]
        if self.settings.drop_islands:
            out = self.connectivity(z, region, drop=True)[1]
        else:
            segs, vid, bnd, _, _ = self._pieces(z, region)
            out = euler_trails(list(segs), vid, len(bnd))
        self._last_paths = (nbr, wkb, self.settings.drop_islands, tol, [p.copy() for p in out])
        return out

    def describe(self) -> dict:
        """Parameters as key/values for headers and logs (Foam interface; §4.1 parameters)."""
        s = self.settings
        out = {"foam": self.name, "k": s.k, "cell": s.cell, "levels": s.levels, "seed": s.seed,
               "density": s.density, "stretch": s.stretch, "angle": s.angle, "dim": s.dim,
               "drop_islands": s.drop_islands, "theta_star": s.theta_star}
        if s.dim == 3:
            out.update({"stretch_v": s.stretch_v, "tilt": s.tilt, "roll": s.roll})
        return described(out, self.fields)


# ---- helpers ---------------------------------------------------------------

def _dilate(box, r, dim):
    """box + r (the morphological dilation of §4.2; in x and y only for 2D foams)."""
    x0, y0, z0, x1, y1, z1 = box
    if dim == 2:
        return (x0 - r, y0 - r, z0, x1 + r, y1 + r, z1)
    return (x0 - r, y0 - r, z0 - r, x1 + r, y1 + r, z1 + r)


def _bottom_layer(st: sites.Sites, cell: float) -> sites.Sites:
    """§4.1 point distribution, 2D: of each subdivided coarse cell of the layer iz = 0, only the bottom children (dz = 0)."""
    size = cell / (2.0 ** st.level)
    keep = st.pos[:, 2] < size
    cell_of = np.repeat(np.arange(len(st.cell_start) - 1), np.diff(st.cell_start))
    cs = np.zeros_like(st.cell_start)
    np.cumsum(np.bincount(cell_of[keep], minlength=len(st.cell_start) - 1), out=cs[1:])
    return sites.Sites(pos=st.pos[keep], key=st.key[keep], level=st.level[keep], cell_start=cs,
                       lo=st.lo, shape=st.shape)


def _inside(pos, box, dim):
    """Points in the half-open box [x0, x1) x [y0, y1) (x [z0, z1) in 3D): a block's own nodes (§4.2)."""
    lo, hi = np.array(box[:3]), np.array(box[3:])
    return np.all((pos[:, :dim] >= lo[:dim]) & (pos[:, :dim] < hi[:dim]), axis=1)


def _edges_touching(b: Block, box, dim) -> Edges:
    """§4.2: the block's edges with an endpoint in box, keyed and sorted globally."""
    inside = _inside(b.pos, box, dim)
    pr = b.pairs[inside[b.pairs[:, 0]] | inside[b.pairs[:, 1]]]
    # Every such edge has its other end within L_max, so both ends are query nodes: nothing is missing.
    keys = b.sites.key[pr]
    order = np.lexsort((keys[:, 1], keys[:, 0]))
    pr, keys = pr[order], keys[order]
    return Edges(keys=keys, a=b.pos[pr[:, 0]], b=b.pos[pr[:, 1]])


def _meets(pa, pb, bounds):
    """Segments (pa, pb) (S, 2) whose bounding boxes meet the closed box (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = bounds
    return ~((np.maximum(pa[:, 0], pb[:, 0]) < x0) | (np.minimum(pa[:, 0], pb[:, 0]) > x1)
             | (np.maximum(pa[:, 1], pb[:, 1]) < y0) | (np.minimum(pa[:, 1], pb[:, 1]) > y1))


def split_beams(xy, key, pairs, tol: float, rounds: int = SPLIT_ROUNDS) -> np.ndarray:
    """The beams ``pairs`` (E, 2) (indices into the nodes ``xy`` (N, 2) mm, global ``key`` (N,)) as
    printed (§5.4, each beam one filament wide): (P, 2) index pairs, i < j, unique and sorted.

    Every beam is split at the nodes within ``tol`` of its inside (projecting strictly between its
    ends, and nearer to each end than the beam is long, so that every piece is shorter than its beam
    and two beams to nodes nearer than tol to each other do not split each other in turn), in their
    order along it; then the pieces are split again the same way, ``rounds`` times in all; pieces
    joining the same two nodes are one.  An edge A-C beside A-B and B-C with B on A-C
    becomes A-B and B-C once each, and a short beam leaving a node at a small angle to a longer one
    (its far node within tol of the longer) is printed once.  The union of the beams is the same
    lines within rounds x tol, and every node the beams joined stays joined.

    Each beam's pieces depend on the beam and the nodes near it alone (the arithmetic runs from the
    end of the smaller global key, elementwise in numpy): the same in any block that holds the beam
    and every node within rounds x tol of it.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if not (tol > 0 and len(pairs) and rounds > 0):
        return pairs
    xy = np.asarray(xy, dtype=np.float64)
    key = np.asarray(key)
    near = rounds * tol
    lo = np.minimum(xy[pairs[:, 0]], xy[pairs[:, 1]]).min(axis=0) - near
    hi = np.maximum(xy[pairs[:, 0]], xy[pairs[:, 1]]).max(axis=0) + near
    cand = np.flatnonzero(np.all((xy >= lo) & (xy <= hi), axis=1))
    tree = shapely.STRtree(shapely.points(xy[cand]))
    flip = key[pairs[:, 0]] > key[pairs[:, 1]]
    todo = np.where(flip[:, None], pairs[:, ::-1], pairs)          # from the smaller key
    done = []
    for _ in range(rounds):
        if not len(todo):
            break
        a, b = todo[:, 0], todo[:, 1]
        lines = shapely.linestrings(np.stack([xy[a], xy[b]], axis=1))
        ei, ni = tree.query(lines, predicate="dwithin", distance=tol * (1.0 + 1e-6) + 1e-9)
        ni = cand[ni]
        pa = xy[a[ei]]
        dx, dy = xy[b[ei], 0] - pa[:, 0], xy[b[ei], 1] - pa[:, 1]
        qx, qy = xy[ni, 0] - pa[:, 0], xy[ni, 1] - pa[:, 1]
        dot = qx * dx + qy * dy
        len2 = dx * dx + dy * dy
        cross = qx * dy - qy * dx
        rx, ry = qx - dx, qy - dy
        hit = ((ni != a[ei]) & (ni != b[ei]) & (dot > 0) & (dot < len2) & (cross * cross <= tol * tol * len2)
               & (qx * qx + qy * qy < len2) & (rx * rx + ry * ry < len2))
        split = np.zeros(len(todo), bool)
        split[ei[hit]] = True
        done.append(todo[~split])
        if not split.any():
            todo = todo[:0]
            break
        s_idx = np.flatnonzero(split)
        edge = np.concatenate([ei[hit], s_idx, s_idx])
        node = np.concatenate([ni[hit], a[s_idx], b[s_idx]])
        t = np.concatenate([dot[hit] / len2[hit], np.zeros(len(s_idx)), np.ones(len(s_idx))])
        order = np.lexsort((key[node], t, edge))
        edge, node = edge[order], node[order]
        same = edge[1:] == edge[:-1]
        sub = np.stack([node[:-1][same], node[1:][same]], axis=1)
        sflip = key[sub[:, 0]] > key[sub[:, 1]]
        todo = _unique_pairs(np.where(sflip[:, None], sub[:, ::-1], sub), len(xy))
    done.append(todo)
    out = np.concatenate(done)
    return _unique_pairs(np.sort(out, axis=1), len(xy))


def _unique_pairs(p, n: int) -> np.ndarray:
    """The unique rows of (E, 2) indices below n, sorted (as ``np.unique(p, axis=0)``, by one int64 key)."""
    code = np.unique(p[:, 0].astype(np.int64) * n + p[:, 1])
    return np.stack([code // n, code % n], axis=1)
