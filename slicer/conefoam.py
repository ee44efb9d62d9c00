"""The cone-Voronoi foam: graded polyhedral Voronoi diagrams, sliced on OpenCL.

Seed 002 §4 and supplemental §1-3.  Parameters are constants or fields
(§4.3): ``density`` (site subdivision, §4.3.1), ``mu`` (§4.3.3), ``sigma``
with ``zeta`` (§4.3.4), and ``theta`` with ``mu`` in tandem at a constant
apex height (supplemental §2, eq. 8) where theta is a field that varies (a
constant theta field is just theta: ``ConeFoam.tandem``).  Angles are given
in degrees.

Per slice: the sites that can matter (a window of coarse cells from the
search bound lambda_max^big of supplemental §3.2-3.3) are generated with
their own cones; the labels grid is computed block by block in
``kernels/cone.cl`` (per tile, then per 8 x 8 sub-tile, a conservative
candidate list; per label, the exact nearest site with the tie-break of
eq. 4, with no distance at all where one candidate is left); boundaries are extracted and
straightened along the facet pairs of Proposition 1 (``slicer.boundaries``)
and clipped to the region with shapely.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import shapely

from . import boundaries, runtime, sites
from .cone import ConeParams, apex_of, cone_gauges, lambda_max, mu_of
from .convexclip import clip_convex, convex_ring
from .errors import UserError
from .fabricability import check_polytopes
from .fields import constant as constant_field
from .foam import MAX_CELL, check_fill, described
from .graph import euler_trails_of, gathered, split_rows

TILE = 16                        # labels per tile side
SUPER = 4                        # tiles per super tile side
MAXC = 128                       # candidates kept per tile
MAXS = 256                       # candidates kept per super tile
SUB = 8                          # labels per sub-tile side
MAXB = 8                         # candidates kept per sub-tile
LABEL_UNITS = 1024
THETA_MAX = 89.0      # degrees: the steepest cone; the depth of sites searched grows as 1 / cos(theta)
MAX_LABELS = 64_000_000          # one slice's labels grid (int32): 256 MB at most
MAX_WINDOW_CELLS = 2_000_000     # coarse cells of one slice's sites: about 2.6 GB (1.3 KB a cell, measured)
MU_MIN = 1e-9         # the least mu: the fabricability check reads cones to 9 decimals (ConeFoam.check)
SITE_CACHE = 1 << 16             # sites kept across slices (their windows last used): about 30 MB

FIELD_NAMES = ("theta", "mu", "sigma", "zeta", "density")


@dataclass(frozen=True)
class ConeSettings:
    """Constant parameters of the cone foam (angles in degrees, lengths in mm)."""

    k: int = 8
    theta: float = 45.0
    mu: float = 0.6
    sigma: float = 1.0
    zeta: float = 0.0
    density: float = 0.0
    theta_star: float = 45.0
    cell: float = 2.0
    levels: int = 3
    seed: int = 0
    label: float = 0.05

    def validate(self) -> None:
        def bad(name, why):
            raise UserError(f"cone foam: {name} = {getattr(self, name)} {why}")
        if not (isinstance(self.k, int) and 3 <= self.k <= 32):
            bad("k", "is out of range (an integer 3..32; the paper uses 8)")
        if not 0.0 < self.theta_star <= THETA_MAX:
            bad("theta_star", f"is out of range (degrees, 0 < theta* <= {THETA_MAX:g}; 30..60 suits FFF)")
        within = f"is out of range (degrees, theta* = {self.theta_star} <= theta <= {THETA_MAX:g}"
        if not math.isfinite(self.theta):
            bad("theta", "is not a number (degrees)")
        if not self.theta >= self.theta_star:
            # §4.2.2: theta is the slope of the walls that a side facet makes with the base facet, the
            # flattest of the foam; theta* the angle constraint, the printer's overhang limit.
            bad("theta", f"{within}: a flatter cone makes walls flatter than theta*, the flattest that the "
                "printer and material print unsupported)")
        if not self.theta <= THETA_MAX:
            bad("theta", f"{within}: a steeper cone reaches further below each slice than its sites can be "
                "searched, 2.4 m at 89.9)")
        if not MU_MIN <= self.mu < 1.0:
            # §4.2.2: mu = alpha / l, and the apex A_z ~ mu sqrt(1 + l^2) comes down to the origin as mu -> 0,
            # where the side facets' gauges 1 / A_z have no bound (no distance at mu = 0); the fabricability
            # check reads the cones to 9 decimals, and the foam is that of mu -> 0 from 1e-6 down already.
            bad("mu", f"is out of range ({MU_MIN:g} <= mu < 1: below, the cone's apex lies on its base's "
                "centre to 9 decimals, and the foam is that of mu -> 0)")
        if not 0.0 < self.sigma <= 1.0:
            bad("sigma", "is out of range (0 < sigma <= 1)")
        if not math.isfinite(self.zeta):
            bad("zeta", "is not a number (degrees)")
        if not 0.0 <= self.density <= 1.0:
            bad("density", "is out of range (0 = one site per cell .. 1 = finest level)")
        if not 0.0 < self.cell <= MAX_CELL:
            bad("cell", f"is out of range (mm, 0 < cell <= {MAX_CELL:g})")
        if not (isinstance(self.levels, int) and 0 <= self.levels <= 4):
            bad("levels", "is out of range (an integer 0..4)")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**31):
            bad("seed", "is out of range (an integer 0..2147483647)")
        if not 0.0 < self.label <= self.cell / 4:
            bad("label", f"is out of range (mm, > 0 and <= cell / 4 = {self.cell / 4:g}: a finer label or a larger cell)")
        n = self.search_cells()
        if not n <= MAX_WINDOW_CELLS:                # nan where lambda_max is inf (sigma ~ 1e-320)
            # Supplemental §3.2: lambda_max = 2a / L grows as 1 / sigma (L, the cube in the shrunk cone)
            # and the reach below, lambda_max A_z, as A_z (mu -> 1): the sites of one point lie in n cells.
            lam, radius, apex = cone_bounds(self.cell, self.k, np.radians([self.theta] * 2), [self.mu], self.sigma)
            bad("sigma" if self.fits(sigma=1.0) else "mu", f"is out of range: the nearest site of a point can lie "
                f"{lam * radius:.4g} mm across and {lam * apex:.4g} mm below it (lambda_max, supplemental §3.2), "
                f"{n:,.0f} cells of sites to search, more than {MAX_WINDOW_CELLS:,} fit in memory: {self.fit_hint()}")

    def search_cells(self, extent=(0.0, 0.0)) -> float:
        """Coarse cells whose sites the search of an extent (x, y mm) of a slice reads (``search_window``)
        for the constant cone (for a point, the same for every cell: every reach is proportional to it)."""
        lam, radius, apex = cone_bounds(self.cell, self.k, np.radians([self.theta] * 2), [self.mu], self.sigma)
        box = (0.0, 0.0, 0.0, float(extent[0]), float(extent[1]))
        lo, hi = search_window(lam, radius, apex, box)
        # wherever the extent lies: a span of s cells meets at most ceil(s) + 1 of them (a slice's window,
        # ConeFoam._window, then never holds more than this promised)
        with np.errstate(invalid="ignore"):
            span = (np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)) / self.cell
        return math.prod((np.ceil(span) + 1).tolist())      # inf or nan (not a warning) for the tiniest sigma


    def fits(self, extent=(0.0, 0.0), **change) -> bool:
        """Whether the search of an extent fits MAX_WINDOW_CELLS with these settings, changed by ``change``."""
        return dataclasses.replace(self, **change).search_cells(extent) <= MAX_WINDOW_CELLS

    def fit_hint(self, extent=(0.0, 0.0)) -> str:
        """What fits the search of an extent (x, y mm) in MAX_WINDOW_CELLS: the least sigma at this theta
        and mu, or, where sigma 1 does not fit, the largest mu at sigma 1 (the search grows as 1 / sigma
        and, below a slice, as A_z: supplemental §3.2); for a part, a larger cell or a smaller part too."""
        if self.fits(extent, sigma=1.0):
            least = _threshold(lambda x: self.fits(extent, sigma=x), self.sigma, 1.0)
            use = f"use sigma >= {least:g} here (at theta {self.theta:g}, mu {self.mu:g})"
        elif self.fits(extent, sigma=1.0, mu=MU_MIN):
            most = _threshold(lambda x: self.fits(extent, sigma=1.0, mu=x), self.mu, MU_MIN, up=False)
            use = f"use mu <= {most:g} here (at theta {self.theta:g}, sigma 1)"
        else:
            use = "use a larger sigma or a smaller mu"
        return use + (", a larger cell or a smaller part" if any(extent) else
                      "; that is for a point: a part's slices search further, and a part that needs more is "
                      "refused with what fits it")


def _threshold(fits, bad: float, good: float, up: bool = True) -> float:
    """The parameter nearest ``bad`` that ``fits`` (monotone between bad, which does not fit, and good,
    which does), to 3 significant digits rounded towards ``good``."""
    for _ in range(60):
        mid = math.sqrt(bad * good) if bad > 0 else 0.5 * good     # geometric: sigma spans decades
        if fits(mid):
            good = mid
        else:
            bad = mid
    scale = 10.0 ** (2 - math.floor(math.log10(good)))
    return (math.ceil if up else math.floor)(good * scale) / scale


def cone_bounds(cell: float, k: int, thetas, mus, sigma_lo: float):
    """lambda_max^big, base radius and apex height bounding every cone of each slope of ``thetas``
    (radians, the flattest first) with each mu of ``mus`` and a shrink sigma >= sigma_lo (supplemental §3.3)."""
    ths, mus = np.asarray(thetas, dtype=np.float64), np.asarray(mus, dtype=np.float64)
    lam = lambda_max(cell, ths[:, None], mus[None, :], sigma_lo)
    apex = float(np.max(apex_of(ths[:, None], mus[None, :])))
    radius = (1.0 / np.tan(ths[0])) / np.cos(np.pi / k)
    return lam, radius, apex


def search_window(lam: float, radius: float, apex: float, box):
    """The box (lo, hi corners, mm) holding every site that can be the nearest for a point of
    box = (z, x0, y0, x1, y1): within lambda_max^big of the big cone (supplemental §3.2-3.3), lam * radius
    across, lam * apex below and lam above."""
    z, x0, y0, x1, y1 = box
    reach_xy, reach_down = lam * radius, lam * apex
    return (x0 - reach_xy, y0 - reach_xy, z - reach_down), (x1 + reach_xy, y1 + reach_xy, z + lam)


@dataclass
class SliceSites:
    """The sites of one slice as the kernel reads them."""

    sites: sites.Sites
    gauges: np.ndarray          # (N, NF, 3) float64, per mm
    fixed: np.ndarray           # (N, 4) int32 positions in label/1024 units
    lam: float
    reach_xy: float
    reach_down: float
    big: np.ndarray             # (NBIG, 3) gauges of a cone containing every site's cone
    buffers: tuple | None = None


class ConeFoam:
    """Foam interface (``slicer.foam``) for the cone-Voronoi foam of seed 002."""

    name = "cone"
    pointwise = True               # the slice's walls depend on the point alone (slicer.foam.Foam)

    def __init__(self, settings: ConeSettings | None = None, fields: dict | None = None):
        self.settings = settings or ConeSettings()
        self.settings.validate()
        self.fields = dict(fields or {})
        unknown = set(self.fields) - set(FIELD_NAMES)
        if unknown:
            raise UserError(f"cone foam: unknown field(s) {', '.join(sorted(unknown))} "
                            f"(the cone foam reads {', '.join(FIELD_NAMES)})")
        self.fill = None               # what it fills of a slicer's sparse region (foam.make_foam)
        self._checked = False
        self._domain = None            # the box check() was given: (lo, hi), where the fields are read
        self._sigma: dict = {}         # search-list buffers by their inputs (the same for most layers)
        self._sites: dict = {}         # the sites (with their buffers) of the windows last used
        self._fixed_bounds = None      # _bounds without fields

    def __getstate__(self):
        """Pickled (for ``slicer.layerpool``'s workers) without the OpenCL buffers of this process."""
        return {**self.__dict__, "_sigma": {}, "_sites": {}}

    # ---- parameters per site -------------------------------------------------

    def _value(self, name, pts):
        """The parameter at the points: a field's value at the nearest point of the box that was checked
        (a site beyond the part, whose cone reaches into it, takes the value at the part's edge: the
        fields describe the part, and were found fabricable there)."""
        f = self.fields.get(name)
        base = getattr(self.settings, name)
        if f is None:
            return np.full(len(pts), float(base))
        if self._domain is not None:
            pts = np.clip(pts, *self._domain)
        return np.asarray(f(pts), dtype=np.float64)

    def _ranges(self, box):
        """(lo, hi) of each parameter over the box (x0, y0, z0, x1, y1, z1), of its points' nearest
        points in the box that was checked (``_value``)."""
        if self._domain is not None:
            lo, hi = self._domain
            box = (*np.clip(box[:3], lo, hi).tolist(), *np.clip(box[3:], lo, hi).tolist())
        out = {}
        for name in FIELD_NAMES:
            f = self.fields.get(name)
            v = float(getattr(self.settings, name))
            out[name] = tuple(float(x) for x in f.bounds(box)) if f is not None else (v, v)
        return out

    def _tandem_apex(self):
        """Apex height kept by the theta-mu tandem: the cone of the constant theta and mu (supplemental §2)."""
        return float(apex_of(np.radians(self.settings.theta), self.settings.mu))

    def tandem(self) -> bool:
        """Whether mu follows theta in tandem (supplemental §2, eq. 8): theta is a field that varies.

        §4.3.2 takes theta constant for the families of §4.3.3-4.3.4; a constant theta field is
        that constant theta (read from the field), and mu, constant or a field, is then mu itself
        (§4.3.3: mu alone may vary).  Only a theta field that takes more than one value moves the
        apex, which the tandem keeps in place with mu.  ``site_params``, ``check`` and ``_bounds``
        all decide by this one test, the same everywhere (not by the values over one box)."""
        f = self.fields.get("theta")
        if f is None:
            return False
        is_constant = getattr(f, "is_constant", None)
        return not (is_constant is not None and is_constant())

    def site_params(self, pts: np.ndarray):
        """theta, mu, sigma, zeta (radians) at the sites: each parameter's field or constant (§4.3.2),
        mu from the tandem of eq. 8 (supplemental §2) where theta varies (:meth:`tandem`)."""
        theta = self._value("theta", pts)
        sigma = self._value("sigma", pts)
        zeta = np.radians(np.fmod(self._value("zeta", pts), 360.0))   # exact, as in check
        if self.tandem():
            mu = mu_of(np.radians(theta), self._tandem_apex())
        else:
            mu = self._value("mu", pts)
        return np.radians(theta), mu, sigma, zeta

    # ---- fabricability -----------------------------------------------------

    def check(self, box, domain: bool = True) -> None:
        """Refuse parameters or fields that leave the fabricable family (§4.3, supplemental §1.3, §2).

        Ranges of every field over ``box`` are checked against the ranges of
        the parameters, against the families the paper allows to vary
        together, and numerically: every pair of cones at the corners of the
        ranges is run through the bisector checks of ``slicer.fabricability``;
        a slicer's foam that fills more than the beads hold where its density
        field is densest (§4.3.1) is refused too (``slicer.foam.check_fill``).
        With ``domain``, the fields are read in that box from then on: a site
        beyond it takes their values at its nearest point (``_value``).  The
        sites a slice of the box reads are refused here too where they lie
        beyond the site ids or hold more than MAX_WINDOW_CELLS cells (``_window``).
        """
        s = self.settings
        self._domain = None
        r = self._ranges(box)
        for name, (lo, hi) in r.items():
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise UserError(f"cone foam: field '{name}' has non-finite values in the box")
        allowed = {"theta": (s.theta_star, THETA_MAX), "mu": (MU_MIN, 1 - 1e-9), "sigma": (1e-9, 1.0),
                   "density": (0.0, 1.0)}
        for name, (lo_ok, hi_ok) in allowed.items():
            lo, hi = r[name]
            if name in self.fields and (lo < lo_ok - 1e-12 or hi > hi_ok + 1e-12):
                raise UserError(f"cone foam: field '{name}' ranges {lo:g}..{hi:g} in the part, "
                                f"outside the fabricable range {lo_ok:g}..{hi_ok:g}")
        varies = {n for n, (lo, hi) in r.items() if hi - lo > 1e-12 and n != "density"}
        tandem = self.tandem()
        if tandem and "mu" in self.fields:
            raise UserError("cone foam: theta and mu both given as fields, and theta varies; they vary only in "
                            "tandem (supplemental §2): give theta as a field and mu as the constant mu at the constant "
                            "theta, or theta as one number (--theta, or a constant field) with the mu field")
        if "mu" in varies and varies & {"sigma", "zeta"}:
            raise UserError("cone foam: mu varies together with sigma/zeta, which leaves the fabricable family "
                            "(§4.3.3-4.3.5): vary mu alone, sigma with zeta, or theta (with mu in tandem) with sigma/zeta")
        thetas = sorted({r["theta"][0], r["theta"][1]})
        apex = self._tandem_apex() if tandem else None
        mus = [s.mu] if apex is not None else sorted({r["mu"][0], r["mu"][1]})
        sigmas = sorted({r["sigma"][0], r["sigma"][1]})
        # zeta is an angle (§4.2.3): reduced exactly modulo 360 (no change below), as site_params does.
        zetas = sorted({math.fmod(z, 360.0) for z in (r["zeta"][0], 0.5 * r["zeta"][0] + 0.5 * r["zeta"][1], r["zeta"][1])})
        cones = []
        for th in thetas:
            for m in mus:
                mu = float(mu_of(np.radians(th), apex)) if apex is not None else m
                for sg in sigmas:
                    for zt in zetas:
                        cones.append((s.k, round(th, 9), round(mu, 9), round(sg, 9), round(zt, 9)))
        for i, a in enumerate(cones):
            for b in cones[i:]:
                problems = _pair_violations(a, b, round(s.theta_star, 9))
                if problems:
                    raise UserError(f"cone foam: not fabricable: cones {_fmt(a)} and {_fmt(b)}: {problems[0]}")
        check_fill(self, r["density"][1])
        if domain and self.fields:
            b = np.asarray(box, dtype=np.float64)
            self._domain = (np.minimum(b[:3], b[3:]), np.maximum(b[:3], b[3:]))
        x0, x1 = sorted((box[0], box[3]))
        y0, y1 = sorted((box[1], box[4]))
        for z in (box[2], box[5]):                 # the sites a slice of the box reads: refused here, before any
            self._window(z, x0, y0, x1, y1)        # slicing, where they lie beyond the ids or fill the memory
        self._checked = True

    # ---- sites and labels --------------------------------------------------

    def _bounds(self, box):
        """lambda_max^big, base radius and apex height bounding every cone of the sites in box (the
        same for every box without fields: worked out once)."""
        if not self.fields and self._fixed_bounds is not None:
            return self._fixed_bounds
        r = self._ranges(box)
        s = self.settings
        th_lo = np.radians(r["theta"][0])
        if self.tandem():
            apex_hi = self._tandem_apex()
            mus = np.array([float(mu_of(th_lo, apex_hi)), float(mu_of(np.radians(r["theta"][1]), apex_hi))])
            ths = np.array([th_lo, np.radians(r["theta"][1])])
        else:
            mus = np.array(r["mu"])
            ths = np.array([th_lo, th_lo])
        lam, radius, apex = cone_bounds(s.cell, s.k, ths, mus, r["sigma"][0])
        if not self.fields:
            self._fixed_bounds = (lam, radius, apex)
        return lam, radius, apex

    def _window(self, z: float, x0: float, y0: float, x1: float, y1: float):
        """The coarse cells lo..hi (inclusive integer corners) of every site that can be the nearest for a
        point of [x0, x1] x [y0, y1] at height z (``search_window``), and the bounds lam, radius, apex of
        their cones; refused where the site ids do not reach (``sites.cells_of``) or where the window
        holds more than MAX_WINDOW_CELLS coarse cells."""
        s = self.settings
        # The window of sites and the bounds of their cones depend on each other: grow the
        # window until the bounds over it no longer grow (fields are bounded, so this stops).
        win = (x0 - s.cell, y0 - s.cell, z - s.cell, x1 + s.cell, y1 + s.cell, z + s.cell)
        for _ in range(20):
            lam, radius, apex = self._bounds(win)
            need_lo, need_hi = search_window(lam, radius, apex, (z, x0, y0, x1, y1))
            if all(n >= w for n, w in zip(need_lo, win[:3])) and all(n <= w for n, w in zip(need_hi, win[3:])):
                break
            win = tuple(min(n, w) for n, w in zip(need_lo, win[:3])) + tuple(
                max(n, w) for n, w in zip(need_hi, win[3:]))
        lo, hi = sites.cells_of(s.cell, need_lo, need_hi)
        n = int(np.prod(hi - lo + 1))
        if n > MAX_WINDOW_CELLS:
            use = ("use a larger sigma, a smaller mu, a larger cell or a smaller part" if self.fields
                   else s.fit_hint((x1 - x0, y1 - y0)))
            raise UserError(f"cone foam: a slice of {x1 - x0:g} x {y1 - y0:g} mm needs the sites of {n:,} cells of "
                            f"{s.cell:g} mm, more than {MAX_WINDOW_CELLS:,} fit in memory (its cones reach "
                            f"{lam * radius:.0f} mm across and {lam * apex:.0f} mm below it: lambda_max^big, "
                            f"supplemental §3.2-3.3): {use}")
        return lo, hi, lam, radius, apex

    def slice_sites(self, z: float, x0: float, y0: float, x1: float, y1: float) -> SliceSites:
        """Every site that can be the nearest for a point of [x0, x1] x [y0, y1] at height z."""
        if not self._checked:
            self.check((x0, y0, z, x1, y1, z), domain=False)
        lo, hi, lam, radius, apex = self._window(z, x0, y0, x1, y1)
        # The sites, their cones and the bounds depend on the window of cells and the bounds alone:
        # the layers of a cell's height (most of them: cells are mm, layers tenths) share them.
        key = (tuple(lo.tolist()), tuple(hi.tolist()), lam, radius, apex)
        # A plate of parts has an island, and a window, per part: keep the windows last used, up to
        # SITE_CACHE sites in all (at least two windows).
        hit = self._sites.pop(key, None)
        if hit is None:
            hit = self._generate_sites(lo, hi, lam, radius, apex)
        self._sites[key] = hit
        while len(self._sites) > 2 and sum(len(v.sites) for v in self._sites.values()) > SITE_CACHE:
            self._sites.pop(next(iter(self._sites)))
        return hit

    def _generate_sites(self, lo, hi, lam: float, radius: float, apex: float) -> SliceSites:
        """The sites of the table cells lo..hi (inclusive) with their cones, for search bounds lam,
        radius, apex (``slice_sites``)."""
        s = self.settings
        reach_xy, reach_down = lam * radius, lam * apex
        grid = sites.SiteGrid(cell=s.cell, levels=s.levels, seed=s.seed)
        dens = self.fields.get("density")
        if dens is None and s.density > 0:
            dens = constant_field(s.density)
        st = sites.generate(grid, lo, hi, dens)
        theta, mu, sigma, zeta = self.site_params(st.pos)
        g, _ = cone_gauges(s.k, theta, mu, sigma, zeta)
        unit = s.label / LABEL_UNITS
        fixed = np.zeros((len(st), 4), dtype=np.int64)
        fixed[:, :3] = np.rint(st.pos / unit)
        if np.abs(fixed).max(initial=0) > 2**30:
            raise UserError(f"cone foam: coordinates beyond +/-{2**30 * unit:.0f} mm from the origin at label "
                            f"{s.label} mm: move the part nearer the origin or use a coarser --label")
        return SliceSites(sites=st, gauges=g, fixed=fixed.astype(np.int32), lam=lam,
                          reach_xy=reach_xy, reach_down=reach_down, big=big_cone_gauges(radius, apex))

    def grid_window(self, x0, y0, x1, y1):
        """Global label indices (gi0, gj0) and size (nx, ny) covering the rectangle."""
        h = self.settings.label
        gi0, gj0 = math.floor(x0 / h), math.floor(y0 / h)
        nx, ny = math.ceil(x1 / h) - gi0, math.ceil(y1 / h) - gj0
        if nx <= 0 or ny <= 0:
            raise UserError(f"cone foam: empty box {x0:g},{y0:g},{x1:g},{y1:g} (give x0 < x1 and y0 < y1)")
        if nx * ny > MAX_LABELS:
            raise UserError(f"cone foam: {nx} x {ny} labels at label {h} mm would not fit in memory "
                            f"(at most {MAX_LABELS:,}): use a larger --label or a smaller box")
        return gi0, gj0, nx, ny

    def labels(self, z: float, gi0: int, gj0: int, nx: int, ny: int, block: int = 1024,
               order: str = "rows", brute: bool = False, sl: SliceSites | None = None, device: bool = False):
        """Site indices (ny, nx) int32 of the labels grid, and the slice's sites.

        ``block`` (a multiple of the tile size) and ``order`` ("rows",
        "reverse", or "shuffle") change only how the work is cut, never the
        result.  ``brute`` scans every site of the table for every label.
        With ``device`` the grid comes as a device buffer (row-major), not
        read back where it is one block (a read costs PoCL's CPU device 0.1 ms).
        """
        s = self.settings
        h = s.label
        if sl is None:
            sl = self.slice_sites(z, gi0 * h, gj0 * h, (gi0 + nx) * h, (gj0 + ny) * h)
        rt = runtime.get()
        defs = self._defines()
        import pyopencl as cl

        st = sl.sites
        unit = h / LABEL_UNITS
        pos_b, g_b = self._site_buffers(sl)
        cs_b = rt.buffer(st.cell_start.astype(np.int32))
        big = np.zeros((NBIG, 4), dtype=np.float32)
        big[:, :3] = sl.big * unit
        gbig_b = rt.buffer(big)
        cz = int(np.rint(z / unit))
        out = np.empty((ny, nx), dtype=np.int32)
        if brute:
            lab_b = rt.empty(nx * ny * 4)
            rt.kernel("cone", "cone_brute", defs)(rt.queue, (_round(nx, TILE), _round(ny, TILE)), (TILE, TILE),
                           np.int32(gi0), np.int32(gj0), np.int32(nx), np.int32(ny), np.int32(cz),
                           pos_b, g_b, np.int32(len(st)), lab_b)
            if device:
                return lab_b, sl
            cl.enqueue_copy(rt.queue, out, lab_b)
            return out, sl
        block = max(TILE, (int(block) // TILE) * TILE)
        ncx, ncy, ncz = (int(v) for v in st.shape)
        cells = (cs_b, np.int32(ncx), np.int32(ncy), np.int32(ncz), gbig_b,
                 np.array([*st.lo, 0], dtype=np.int32).view(cl.cltypes.int4)[0], np.float32(s.cell / unit))
        sig_t = self._search_list_buffers(sl, TILE)
        sig_s = self._search_list_buffers(sl, TILE * SUPER)
        blocks = [(bx, by) for by in range(0, ny, block) for bx in range(0, nx, block)]
        if order == "reverse":
            blocks.reverse()
        elif order == "shuffle":
            rng = np.random.default_rng(len(blocks))
            blocks = [blocks[i] for i in rng.permutation(len(blocks))]
        # The working lists of a whole block, made once and used by each block in turn.
        tx, ty = -(-min(block, nx) // TILE), -(-min(block, ny) // TILE)
        nst, ntiles = -(-tx // SUPER) * -(-ty // SUPER), tx * ty
        nsubs = ntiles * (TILE // SUB) ** 2
        scand_b, scandlo_b, scandn_b = rt.empty(nst * MAXS * 4), rt.empty(nst * MAXS * 4), rt.empty(nst * 4)
        cand_b, candlo_b, candn_b = rt.empty(ntiles * MAXC * 4), rt.empty(ntiles * MAXC * 4), rt.empty(ntiles * 4)
        sub_b, sublo_b, subn_b = rt.empty(nsubs * MAXB * 4), rt.empty(nsubs * MAXB * 4), rt.empty(nsubs * 4)
        lab_b = rt.empty(min(block, nx) * min(block, ny) * 4)
        for bx, by in blocks:
            bw, bh = min(block, nx - bx), min(block, ny - by)
            tx, ty = -(-bw // TILE), -(-bh // TILE)
            ntiles = tx * ty
            stx = -(-tx // SUPER)
            nst = stx * -(-ty // SUPER)
            common = (np.int32(gi0 + bx), np.int32(gj0 + by), np.int32(bw), np.int32(bh))
            rt.kernel("cone", "cone_super", defs)(
                rt.queue, (_round(nst, 8),), (8,), *common, np.int32(stx), np.int32(nst), np.int32(cz),
                pos_b, g_b, *cells, *sig_s, scand_b, scandlo_b, scandn_b)
            rt.kernel("cone", "cone_candidates", defs)(
                rt.queue, (_round(ntiles, 64),), (64,), *common, np.int32(tx), np.int32(ntiles), np.int32(cz),
                pos_b, g_b, *cells, *sig_t, scand_b, scandn_b, cand_b, candlo_b, candn_b)
            common = common + (np.int32(tx),)
            ux = tx * (TILE // SUB)
            nsubs = ux * ty * (TILE // SUB)
            rt.kernel("cone", "cone_subtiles", defs)(
                rt.queue, (_round(nsubs, 64),), (64,), *common, np.int32(ux), np.int32(nsubs), np.int32(cz),
                pos_b, g_b, cand_b, candn_b, sub_b, sublo_b, subn_b)
            items = nsubs * (SUB // defs["ITEM"]) ** 2
            rt.kernel("cone", "cone_labels", defs)(rt.queue, (_round(items, 64),), (64,), *common,
                                                   np.int32(cz), pos_b, g_b, *cells, *sig_t,
                                                   cand_b, candlo_b, candn_b, np.int32(ux), np.int32(nsubs),
                                                   sub_b, sublo_b, subn_b, lab_b)
            if device and len(blocks) == 1:
                return lab_b, sl
            tmp = np.empty((bh, bw), dtype=np.int32)
            cl.enqueue_copy(rt.queue, tmp, lab_b)
            out[by:by + bh, bx:bx + bw] = tmp
        return (rt.buffer(out) if device else out), sl

    def _defines(self):
        return {"NF": self.settings.k + 1, "NBIG": NBIG, "TILE": TILE, "MAXC": MAXC, "SUPER": SUPER, "MAXS": MAXS,
                "SUB": SUB, "MAXB": MAXB, "ITEM": labels_per_item(runtime.get().device)}

    def search_list(self, sl: SliceSites, ext_labels: int):
        """The search list Σ for rectangles of ext_labels x ext_labels labels (supplemental §3.2-3.3).

        Cell offsets (from the cell holding a rectangle's lower corner) whose
        cells can hold the nearest site of some point of such a rectangle:
        the big cone's distance from the rectangle's cells (eq. 9-11, on the
        Minkowski difference of the boxes) is at most lambda_max^big.  Sorted
        by that lower bound, which every site of the cell exceeds.
        """
        s = self.settings
        a = s.cell
        ext = math.ceil((ext_labels - 1) * s.label / a)          # extra cells a rectangle can span
        rx = math.ceil(sl.reach_xy / a) + 1
        i = np.arange(-rx, ext + rx + 1)
        k = np.arange(-math.ceil(sl.reach_down / a) - 1, math.ceil(sl.lam / a) + 2)
        kk, jj, ii = np.meshgrid(k, i, i, indexing="ij")
        off = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)
        # Q - C for the query box Q = [0, ext + 1]^2 x [0, 1] cells and the cell C = off + [0, 1]^3.
        qhi = np.array([ext + 1, ext + 1, 1])
        lo_box = (0 - (off + 1)) * a
        hi_box = (qhi - off) * a
        g = sl.big                                                # (NBIG, 3) per mm
        lower = np.max(np.sum(np.minimum(g[None] * lo_box[:, None], g[None] * hi_box[:, None]), axis=2), axis=1)
        keep = lower <= sl.lam * (1 + 1e-6) + 1e-9
        order = np.lexsort((off[keep][:, 0], off[keep][:, 1], off[keep][:, 2], lower[keep]))
        return off[keep][order], lower[keep][order] - 1e-6 * (1.0 + np.abs(lower[keep][order]))

    def _search_list_buffers(self, sl: SliceSites, ext_labels: int):
        key = (ext_labels, sl.reach_xy, sl.reach_down, sl.lam, sl.big.tobytes())
        hit = self._sigma.get(key)
        if hit is None:
            off, lower = self.search_list(sl, ext_labels)
            rt = runtime.get()
            o4 = np.zeros((len(off), 4), dtype=np.int32)
            o4[:, :3] = off
            hit = (rt.buffer(o4), rt.buffer(lower.astype(np.float32)), np.int32(len(off)))
            if len(self._sigma) >= 8:                  # fields that change the bounds: keep a few
                self._sigma.pop(next(iter(self._sigma)))
            self._sigma[key] = hit
        return hit

    def _site_buffers(self, sl: SliceSites):
        """Device buffers of the slice's fixed-point positions and float32 gauges (label/1024 units)."""
        if sl.buffers is None:
            rt = runtime.get()
            gauge = np.zeros((len(sl.sites), self.settings.k + 1, 4), dtype=np.float32)
            gauge[:, :, :3] = sl.gauges * (self.settings.label / LABEL_UNITS)
            sl.buffers = (rt.buffer(sl.fixed), rt.buffer(gauge))
        return sl.buffers

    # ---- paths -------------------------------------------------------------

    def facet_pieces(self, z: float, gi0: int, gj0: int, sl: SliceSites):
        """piece_of(edges) for boundaries.extract: per edge, the point where the bisector crosses
        between the two label centers and the facet pair generating the bisector there
        (Proposition 1).

        Computed in kernels/cone.cl (``cone_pieces``, then ``cone_bends`` for the edges where a
        site's facet changes between the two label centers) from the same float32 gauges as the
        labels, into device buffers that stay on the device for the extraction.  The pair is the
        one on the bisector, not at the edge's midpoint: a site's own facets can change within half
        a label of the wall, and the midpoint's pair would then merge a bend's two pieces.
        """
        rt = runtime.get()
        unit = self.settings.label / LABEL_UNITS
        cz = int(np.rint(z / unit))
        defs = self._defines()
        pos_b, g_b = self._site_buffers(sl)

        def piece_of(edges):
            n = edges.n
            code_b, cross_b = rt.empty(n * 4), rt.empty(n * 8)
            at = (rt.queue, (_round(n, 64),), (64,), np.int32(gi0), np.int32(gj0), np.int32(cz), pos_b, g_b,
                  edges.mid2, edges.left, edges.right)
            rt.kernel("cone", "cone_pieces", defs)(*at, code_b, cross_b, np.int32(n))
            rt.kernel("cone", "cone_bends", defs)(*at, code_b, cross_b, np.int32(n))
            return code_b, cross_b
        return piece_of

    def slice_paths(self, z: float, box, block: int = 1024, keys: bool = True):
        """Unclipped boundary polylines of the labels grid over box (x0, y0, x1, y1).

        Returns (points (M, 2) mm, polyline ids (M,), site keys of the labels
        grid (ny, nx) int64, or None without ``keys`` (a gather as large as
        the grid: 40 ms on a 150 mm layer), grid box (x0, y0, x1, y1) mm).
        """
        gi0, gj0, nx, ny = self.grid_window(*box)
        with runtime.get().scratch():           # the device buffers of the last layer's, reused
            lab, sl = self.labels(z, gi0, gj0, nx, ny, block=block, device=not keys)
            pts, ids = boundaries.extract(lab, self.facet_pieces(z, gi0, gj0, sl), shape=None if keys else (ny, nx))
        h = self.settings.label
        pts[:, 0] = (pts[:, 0] + gi0) * h
        pts[:, 1] = (pts[:, 1] + gj0) * h
        return pts, ids, sl.sites.key[lab] if keys else None, (gi0 * h, gj0 * h, (gi0 + nx) * h, (gj0 + ny) * h)

    def paths(self, z: float, region) -> list[np.ndarray]:
        """Deposition polylines (N, 2) in mm inside ``region`` at height z (Foam interface).

        The cell walls of the slice, simplified within half a label (the
        precision of the extraction; Douglas-Peucker keeps each wall's ends, so
        junctions stay shared; a closed wall, a cell inside another, keeps at
        least a triangle), clipped to the region (after simplifying, so
        that no chord cuts a concave corner of the region) and chained into
        Euler trails (``graph.euler_trails``): every wall once, continuing
        through junctions, as few extrusion starts as the junctions allow.
        """
        if region is None or region.is_empty:
            raise UserError("cone foam: the region to fill is empty")
        x0, y0, x1, y1 = region.bounds
        pts, ids, _, _ = self.slice_paths(z, (x0, y0, x1, y1), keys=False)
        if len(pts):
            lines = shapely.linestrings(pts, indices=ids)
            tol = self.settings.label / 2
            simple = shapely.simplify(lines, tol, preserve_topology=False)      # 5x quicker than GEOS's
            closed = shapely.is_closed(lines)              # topology-preserving one, the same on open walls
            if closed.any():
                simple[closed] = shapely.simplify(lines[closed], tol)
            return euler_trails_of(clip_lines_gathered(simple, region))
        return []

    def describe(self) -> dict:
        s = self.settings
        out = {"foam": self.name, "k": s.k, "theta": s.theta, "mu": s.mu, "sigma": s.sigma, "zeta": s.zeta,
               "density": s.density, "theta_star": s.theta_star, "cell": s.cell, "levels": s.levels,
               "seed": s.seed, "label": s.label}
        return described(out, self.fields)


NBIG = 9


def labels_per_item(device) -> int:
    """Labels per side of a ``cone_labels`` work-item: a whole sub-tile on a CPU device (a work-item
    there is a loop iteration, and a sub-tile's list is then read once: 30% quicker on PoCL than a
    work-item per label), one label elsewhere (a GPU wants work-items by the thousand)."""
    import pyopencl as cl

    return SUB if device.type & cl.device_type.CPU else 1


def big_cone_gauges(radius: float, apex: float) -> np.ndarray:
    """Gauges of an 8-sided cone containing every cone of base radius <= radius and apex <= apex.

    Supplemental §3.3's P^big: all cones share the base plane z = -1, so the
    cone whose base k-gon has inradius ``radius`` (it contains every rotated or
    shrunk base) and the highest apex contains them all, by convexity.
    """
    theta = np.arctan(1.0 / radius)
    mu = float(mu_of(theta, apex))
    return cone_gauges(NBIG - 1, theta, mu)[0][0]


def _fmt(c):
    k, th, mu, sg, zt = c
    return f"(theta={th:g}, mu={mu:.3g}, sigma={sg:g}, zeta={zt:g})"


@lru_cache(maxsize=4096)
def _pair_violations(a, b, theta_star):
    pa = ConeParams(a[0], np.radians(a[1]), a[2], a[3], np.radians(a[4])).polytope()
    pb = ConeParams(b[0], np.radians(b[1]), b[2], b[3], np.radians(b[4])).polytope()
    return [str(v) for v in check_polytopes(pa, pb, np.radians(theta_star) - 1e-9)]


def _round(n, m):
    return -(-int(n) // m) * m


def clip_polylines(pts: np.ndarray, ids: np.ndarray, region) -> list[np.ndarray]:
    """Polylines given as flat points with ids, clipped to a shapely region, as (N, 2) arrays
    (:func:`clip_lines`)."""
    if len(pts) == 0:
        return []
    return clip_lines(shapely.linestrings(pts, indices=ids), region)


def clip_lines(lines: np.ndarray, region) -> list[np.ndarray]:
    """Shapely LineStrings clipped to a shapely region, as (N, 2) arrays: the lines inside it, in
    order, then the pieces of those that cross its boundary."""
    flat, lens, first, _ = clip_lines_gathered(lines, region)
    return split_rows(flat, first[1:]) if len(lens) else []


CONVEX_CLIP_VERTICES = 64      # numpy clips a convex region of up to this many vertices quicker than GEOS


def clip_lines_gathered(lines: np.ndarray, region):
    """:func:`clip_lines` as ``graph.gathered`` gives polylines: (all points (M, 2), each piece's
    point count, index of its first point, of its last).  A convex region (one polygon without
    holes: a box's section) of up to CONVEX_CLIP_VERTICES in numpy (``convexclip``: 0.5 instead of
    1.1 ms a layer of the bench's cube; its work grows with the vertices, GEOS's hardly: a
    140-gon's circle is 0.9 against 0.8 ms), any other by GEOS's overlay (:func:`clip_lines_geos`)."""
    ring = convex_ring(region)
    if ring is not None and len(ring) <= CONVEX_CLIP_VERTICES:
        return clip_convex(shapely.get_coordinates(lines), shapely.get_num_points(lines), ring)
    return clip_lines_geos(lines, region)


def clip_lines_geos(lines: np.ndarray, region):
    """:func:`clip_lines_gathered` of any region, by GEOS: the lines its interior contains, then the
    pieces of its overlay with those that cross its boundary."""
    shapely.prepare(region)
    inside = shapely.contains_properly(region, lines)
    kept = [lines[inside]]
    rest = lines[~inside]
    rest = rest[shapely.intersects(region, rest)]      # only the lines that cross the boundary: overlays
    if len(rest):
        cut = shapely.get_parts(shapely.get_parts(shapely.intersection(rest, region)))
        cut = cut[(shapely.get_type_id(cut) == shapely.GeometryType.LINESTRING) & ~shapely.is_empty(cut)]
        # The overlay can return a stray piece outside a nearly degenerate region: drop it.  Pieces
        # the region covers are kept without its buffer (0.13 ms a layer): those of straight edges.
        covered = shapely.covers(region, cut)
        if not covered.all():
            near = shapely.buffer(region, 1e-6)
            shapely.prepare(near)
            covered[~covered] = shapely.covers(near, cut[~covered])
        kept.append(cut[covered])
    kept = np.concatenate(kept)
    lens = shapely.get_num_points(kept).astype(np.int64)
    kept, lens = kept[lens >= 2], lens[lens >= 2]
    return gathered(shapely.get_coordinates(kept), lens)
