"""Fields: foam parameters that vary in space, written by the user as data.

A foam is steered by parameters (density, mu, theta, sigma, zeta, stretch,
angle, ...). Following "Polyhedral Voronoi diagrams for additive
manufacturing" (Martínez, Hornus, Song, Lefebvre; SIGGRAPH 2018), §4.3
"spatial variations", each parameter is a *field* over R^3 that the foam
picks at a site's position. This module turns the user's description of those
fields into :class:`Field` objects: callables from points (mm, the part's own
frame) to values, plus conservative bounds over a box and a one-line
description for logs and the G-code header.

Users write fields as DATA, never as code (nothing here evaluates user text):

* a TOML file (:func:`load_fields`), one table per field, or a plain number;
* a ``--field`` command-line token (:func:`parse_field_arg`), ``NAME=KIND``
  followed by ``key=value`` pairs that use the same keys as the TOML tables.

Kinds: ``constant``, ``linear`` (gradient along a segment, optionally
piecewise), ``radial`` (spherical, or cylindrical about an axis), ``image``
(a grayscale picture mapped onto an xy rectangle) and ``voxels`` (a 3-D NPY
array mapped onto a box). Field names are not checked here: each foam checks
the names it uses. Every mistake in the user's data raises
:class:`slicer.errors.UserError` with one line that names the source (file or
``--field``), the field, the key and the fix. The user reference is
docs/fields.md.
"""

from __future__ import annotations

import abc
import difflib
import math
import os
import shlex
import tomllib
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from slicer.errors import UserError

__all__ = [
    "Field",
    "Constant",
    "Linear",
    "Radial",
    "Image",
    "Voxels",
    "Mapped",
    "constant",
    "parse_field_arg",
    "load_fields",
    "merge",
    "referenced_files",
    "KINDS",
]

Box = tuple[float, float, float, float, float, float]

KINDS = ("constant", "linear", "radial", "image", "voxels")
_KINDS_TEXT = "constant, linear, radial, image or voxels"

# bounds() must be conservative even against floating-point rounding. Every
# interpolation here is monotone in its parameter in floating point (see
# _lerp), so the values over a range of parameters lie between the values at
# its ends and the stops inside it; only the position parameter t of a
# gradient may round differently for a point than for a box corner, and the
# range of t is widened by a few ulps for that. Clamped ends stay exact: a
# region where density is exactly 0 reports exactly 0.
_EPS = float(np.finfo(np.float64).eps)

# Shortest gradient segment / radius accepted (mm): shorter is a typo, and
# |to - from|^2 would underflow.
_MIN_LENGTH = 1e-6

# Farthest coordinate (mm) of a field's geometry (from, to, center, radius, an
# image's or voxels' box and z range): 1000 km, far beyond any part (a foam's
# sites cover far less), and squared distances of such points stay finite
# (|to - from|^2 overflows past 1e154).
_MAX_COORD = 1e9
_COORD_KEYS = ("from", "to", "center", "radius", "box", "z")


def _fmt(x: float) -> str:
    return f"{x:g}"


def _fmt_pt(p) -> str:
    return "(" + ",".join(_fmt(v) for v in p) + ")"


def _as_points(p) -> tuple[np.ndarray, tuple[int, ...]]:
    """(..., 3) array-like -> (N, 3) float64 and the leading shape."""
    a = np.asarray(p, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 3:
        raise ValueError(f"field points must have shape (N, 3), got {a.shape}")
    return a.reshape(-1, 3), a.shape[:-1]


def _as_box(box) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(box, dtype=np.float64).reshape(-1)
    if b.shape != (6,):
        raise ValueError(f"box must be (x0, y0, z0, x1, y1, z1), got {box!r}")
    if not np.all(np.isfinite(b)):
        raise ValueError(f"box must be finite, got {box!r}")
    lo = np.minimum(b[:3], b[3:])
    hi = np.maximum(b[:3], b[3:])
    return lo, hi


def _lerp(a, b, f):
    """a..b at f in [0, 1]: exact at both ends, never outside [a, b], and
    monotone in f even in floating point (so the values between two
    parameters lie between the values at those parameters)."""
    r = np.where(f >= 1.0, b, a + (b - a) * f)
    return np.clip(r, np.minimum(a, b), np.maximum(a, b))


class Field(abc.ABC):
    """A scalar field over R^3 (points in mm, the part's own frame)."""

    kind: str = "field"

    @abc.abstractmethod
    def _eval(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) float64 -> (N,) float64."""

    def __call__(self, p) -> np.ndarray:
        """Values at points ``p`` ((N, 3), mm) as an (N,) float64 array."""
        pts, lead = _as_points(p)
        return self._eval(pts).reshape(lead)

    @abc.abstractmethod
    def bounds(self, box: Box) -> tuple[float, float]:
        """Conservative (lo, hi) of the values over the box (x0,y0,z0,x1,y1,z1)."""

    @abc.abstractmethod
    def is_constant(self) -> bool:
        """True when the field has one value everywhere."""

    @abc.abstractmethod
    def describe(self) -> str:
        """Short one-line description (logs, G-code header)."""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.describe()}>"


class Constant(Field):
    kind = "constant"

    def __init__(self, value: float):
        self.value = float(value)

    def _eval(self, p):
        return np.full(len(p), self.value, dtype=np.float64)

    def bounds(self, box):
        _as_box(box)
        return self.value, self.value

    def is_constant(self):
        return True

    def describe(self):
        return f"constant {_fmt(self.value)}"


class _Profile:
    """Piecewise-linear map t -> value through (stops, values), clamped."""

    def __init__(self, stops, values):
        self.stops = np.asarray(stops, dtype=np.float64)
        self.values = np.asarray(values, dtype=np.float64)
        self.vmin = float(self.values.min())
        self.vmax = float(self.values.max())

    def __call__(self, t):
        t = np.asarray(t, dtype=np.float64)
        s, v = self.stops, self.values
        j = np.clip(np.searchsorted(s, t, side="right") - 1, 0, len(s) - 2)
        tt = np.clip(t, s[0], s[-1])
        f = np.clip((tt - s[j]) / (s[j + 1] - s[j]), 0.0, 1.0)
        return _lerp(v[j], v[j + 1], f)

    def range(self, tmin: float, tmax: float, tslack: float) -> tuple[float, float]:
        """Bounds of the values for t in [tmin, tmax] (each known to +-tslack)."""
        s = self.stops
        ends = np.array([max(0.0, tmin - tslack), min(1.0, tmax + tslack)])
        inner = self.values[(s > ends[0]) & (s < ends[1])]
        cand = np.concatenate([self(ends), inner])
        return float(cand.min()), float(cand.max())

    def is_constant(self):
        return self.vmin == self.vmax

    def text(self, default_stops: bool) -> str:
        vals = "..".join(_fmt(v) for v in self.values)
        if default_stops:
            return vals
        return vals + " at t=" + ",".join(_fmt(s) for s in self.stops)


class Linear(Field):
    """values[0] at ``start``, values[-1] at ``end``, by projection, clamped."""

    kind = "linear"

    def __init__(self, start, end, values, stops=None):
        self.start = np.asarray(start, dtype=np.float64)
        self.end = np.asarray(end, dtype=np.float64)
        self.dir = self.end - self.start
        self.dd = float(self.dir @ self.dir)
        if not self.dd > 0:
            raise ValueError("linear field: start and end are the same point")
        self._default_stops = stops is None
        if stops is None:
            stops = np.linspace(0.0, 1.0, len(values))
        self.profile = _Profile(stops, values)

    def _t(self, p):
        return ((p - self.start) @ self.dir) / self.dd

    def _eval(self, p):
        return self.profile(np.clip(self._t(p), 0.0, 1.0))

    def bounds(self, box):
        lo, hi = _as_box(box)
        corners = np.array(
            [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
             for i in (0, 1) for j in (0, 1) for k in (0, 1)]
        )
        t = self._t(corners)
        # rounding of t: a few ulps of sum |p - start| |dir| / |dir|^2
        reach = np.maximum(np.abs(lo - self.start), np.abs(hi - self.start))
        tslack = 16 * _EPS * (float(reach @ np.abs(self.dir)) / self.dd + 1.0)
        return self.profile.range(float(t.min()), float(t.max()), tslack)

    def is_constant(self):
        return self.profile.is_constant()

    def describe(self):
        vals = self.profile.text(self._default_stops)
        moving = np.nonzero(self.dir)[0]
        if len(moving) == 1:
            ax = int(moving[0])
            name = "xyz"[ax]
            return (f"linear {name} {_fmt(self.start[ax])}..{_fmt(self.end[ax])} mm: "
                    f"{vals}")
        return f"linear {_fmt_pt(self.start)}->{_fmt_pt(self.end)} mm: {vals}"


class Radial(Field):
    """values[0] at ``center``, values[-1] at distance ``radius``, clamped.

    ``axis`` None: distance in 3-D (spheres); "x", "y" or "z": distance
    perpendicular to that axis through the center (cylinders).
    """

    kind = "radial"

    def __init__(self, center, radius, values, stops=None, axis=None):
        self.center = np.asarray(center, dtype=np.float64)
        self.radius = float(radius)
        if not self.radius > 0:
            raise ValueError("radial field: radius must be > 0")
        if axis not in (None, "x", "y", "z"):
            raise ValueError(f"radial field: axis must be None, x, y or z: {axis!r}")
        self.axis = axis
        self.dims = [d for d in range(3) if axis is None or d != "xyz".index(axis)]
        self._default_stops = stops is None
        if stops is None:
            stops = np.linspace(0.0, 1.0, len(values))
        self.profile = _Profile(stops, values)

    def _eval(self, p):
        d = p[:, self.dims] - self.center[self.dims]
        dist = np.sqrt(np.sum(d * d, axis=1))
        return self.profile(np.clip(dist / self.radius, 0.0, 1.0))

    def bounds(self, box):
        lo, hi = _as_box(box)
        c = self.center[self.dims]
        lo, hi = lo[self.dims], hi[self.dims]
        near = np.clip(c, lo, hi) - c
        far = np.maximum(np.abs(lo - c), np.abs(hi - c))
        dmin = math.sqrt(float(np.sum(near * near)))
        dmax = math.sqrt(float(np.sum(far * far)))
        tmax = dmax / self.radius
        return self.profile.range(dmin / self.radius, tmax, 16 * _EPS * (tmax + 1.0))

    def is_constant(self):
        return self.profile.is_constant()

    def describe(self):
        vals = self.profile.text(self._default_stops)
        if self.axis is None:
            return (f"radial center {_fmt_pt(self.center)} r {_fmt(self.radius)} mm: "
                    f"{vals}")
        return (f"radial about {self.axis}, center {_fmt_pt(self.center[self.dims])} "
                f"r {_fmt(self.radius)} mm: {vals}")


class _Grid:
    """Cell-centred samples on a box: multilinear, clamped to the edge value.

    ``data`` is indexed [i0, i1, ...] along the box's axes; sample k of axis
    d sits at lo[d] + (k + 0.5) * (hi[d] - lo[d]) / n[d].
    """

    def __init__(self, data: np.ndarray, lo, hi):
        self.data = np.ascontiguousarray(data)
        self.n = np.array(data.shape)
        self.lo = np.asarray(lo, dtype=np.float64)
        self.hi = np.asarray(hi, dtype=np.float64)
        if not np.all(self.hi - self.lo >= _MIN_LENGTH):     # (fields._check_box says so to a user)
            raise ValueError(f"grid box sides must be at least {_fmt(_MIN_LENGTH)} mm, got {self.hi - self.lo}")
        self.scale = self.n / (self.hi - self.lo)
        self.gmin = float(data.min())
        self.gmax = float(data.max())

    def _u(self, x: np.ndarray) -> np.ndarray:
        """Continuous, clamped sample index of coordinates x (..., d)."""
        return np.clip((x - self.lo) * self.scale - 0.5, 0.0, self.n - 1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        d = len(self.n)
        u = np.ascontiguousarray(self._u(x).T)  # (d, N)
        i0 = np.floor(u).astype(np.intp)
        f = u - i0  # in [0, 1)
        flat = self.data.ravel()
        strides = [int(np.prod(self.n[a + 1:])) for a in range(d)]
        o0 = [i0[a] * strides[a] for a in range(d)]
        o1 = [np.minimum(i0[a] + 1, self.n[a] - 1) * strides[a] for a in range(d)]
        # corner c (bit a set: upper neighbour along axis a) -> its sample
        v = np.empty((1 << d, len(x)), dtype=np.float64)
        for c in range(1 << d):
            v[c] = flat.take(sum(o1[a] if c >> a & 1 else o0[a] for a in range(d)))
        # nested lerps, highest axis first; each is clipped to its two inputs,
        # so a value never leaves the range of the samples around it (bounds)
        for a in reversed(range(d)):
            half = 1 << a
            lo_, hi_ = v[:half], v[half:]
            r = hi_ - lo_
            r *= f[a]
            r += lo_
            np.minimum(r, np.maximum(lo_, hi_), out=r)
            v = np.maximum(r, np.minimum(lo_, hi_), out=r)
        return v[0]

    def block_range(self, lo, hi) -> tuple[float, float]:
        """min/max of every sample that can weigh on a point of [lo, hi]."""
        ulo = self._u(np.asarray(lo, dtype=np.float64))
        uhi = self._u(np.asarray(hi, dtype=np.float64))
        a = np.floor(ulo).astype(np.intp)
        b = np.ceil(uhi).astype(np.intp)
        block = self.data[tuple(slice(i, j + 1) for i, j in zip(a, b))]
        return float(block.min()), float(block.max())


def _affine(g, g0: float, g1: float, lo: float, hi: float) -> np.ndarray:
    """Map [g0, g1] linearly onto [lo, hi]: monotone, exact at both ends."""
    g = np.asarray(g, dtype=np.float64)
    if g1 == g0:
        return np.full(g.shape, lo)
    v = np.where(g >= g1, hi, lo + (g - g0) * ((hi - lo) / (g1 - g0)))
    return np.clip(v, min(lo, hi), max(lo, hi))


class Image(Field):
    """A grayscale picture on the xy rectangle ``rect`` = (x0, y0, x1, y1).

    Row 0 of the picture is at y1 (the picture as seen from above); pixel
    centres are spread uniformly over the rectangle; bilinear, clamped to the
    edge value outside. Gray 0..full (255 or 65535) maps linearly onto
    ``range`` = (lo, hi). With ``z`` = (z0, z1) and ``outside`` = v the image
    applies for z0 <= z <= z1 and the field is v elsewhere; with ``z`` and no
    ``outside`` the image applies at every z (z only documents the intent).
    """

    kind = "image"

    def __init__(self, gray: np.ndarray, full: int, rect, range=(0.0, 1.0),
                 z=None, outside=None, name: str = "image"):
        if gray.ndim != 2 or gray.size == 0:
            raise ValueError("image field: gray must be a non-empty 2-D array")
        if outside is not None and z is None:
            raise ValueError("image field: outside needs z")
        self.rows, self.cols = gray.shape
        self.full = int(full)
        self.rect = tuple(float(v) for v in rect)
        self.range = (float(range[0]), float(range[1]))
        self.z = None if z is None else (float(z[0]), float(z[1]))
        self.outside = None if outside is None else float(outside)
        self.name = name
        x0, y0, x1, y1 = self.rect
        # [ix, iy] with iy = 0 the bottom row (y0): flip rows, then transpose.
        self.grid = _Grid(np.ascontiguousarray(gray[::-1, :].T), (x0, y0), (x1, y1))
        self._lo, self._hi = (float(v) for v in
                              sorted(self._map([self.grid.gmin, self.grid.gmax])))

    def _map(self, g):
        return _affine(g, 0.0, float(self.full), *self.range)

    def _eval(self, p):
        v = self._map(self.grid(p[:, :2]))
        if self.outside is not None:
            z0, z1 = self.z
            inside = (p[:, 2] >= z0) & (p[:, 2] <= z1)
            v = np.where(inside, v, self.outside)
        return v

    def bounds(self, box):
        lo, hi = _as_box(box)
        parts = []
        in_slab = self.outside is None or (hi[2] >= self.z[0] and lo[2] <= self.z[1])
        if in_slab:
            a, b = sorted(self._map(self.grid.block_range(lo[:2], hi[:2])))
            parts.append((float(a), float(b)))
        if self.outside is not None and (lo[2] < self.z[0] or hi[2] > self.z[1]):
            parts.append((self.outside, self.outside))
        return min(p[0] for p in parts), max(p[1] for p in parts)

    def is_constant(self):
        if self._lo != self._hi:
            return False
        return self.outside is None or self.outside == self._lo

    def describe(self):
        x0, y0, x1, y1 = self.rect
        s = (f"image {self.name} {self.cols}x{self.rows} px on x {_fmt(x0)}..{_fmt(x1)}, "
             f"y {_fmt(y0)}..{_fmt(y1)} mm: gray 0..{self.full} -> "
             f"{_fmt(self.range[0])}..{_fmt(self.range[1])}")
        if self.z is not None:
            s += f", z {_fmt(self.z[0])}..{_fmt(self.z[1])}"
            if self.outside is not None:
                s += f" (else {_fmt(self.outside)})"
        return s


class Voxels(Field):
    """A 3-D array [ix, iy, iz] on ``box`` (cell-centred), trilinear, clamped.

    Values are used as they are, or, with ``range`` = (lo, hi), rescaled from
    [min, max] of the array onto [lo, hi] (a uniform array maps to lo).
    """

    kind = "voxels"

    def __init__(self, data: np.ndarray, box, range=None, name: str = "voxels"):
        data = np.asarray(data)          # bool, int or float: kept, read as float64 where sampled
        if data.dtype.kind not in "biuf":
            raise ValueError(f"voxels field: data must be numeric, got {data.dtype}")
        if data.ndim != 3 or data.size == 0:
            raise ValueError("voxels field: data must be a non-empty 3-D array")
        self.box = tuple(float(v) for v in box)
        self.name = name
        self.grid = _Grid(data, self.box[:3], self.box[3:])
        self.range = None if range is None else (float(range[0]), float(range[1]))
        self._lo, self._hi = (float(v) for v in
                              sorted(self._map(np.array([self.grid.gmin, self.grid.gmax]))))

    def _map(self, g):
        if self.range is None:
            return g
        return _affine(g, self.grid.gmin, self.grid.gmax, *self.range)

    def _eval(self, p):
        return np.clip(self._map(self.grid(p)), self._lo, self._hi)

    def bounds(self, box):
        lo, hi = _as_box(box)
        g = self._map(np.array(self.grid.block_range(lo, hi)))
        return float(g.min()), float(g.max())

    def is_constant(self):
        return self._lo == self._hi

    def describe(self):
        nx, ny, nz = self.grid.n
        s = (f"voxels {self.name} {nx}x{ny}x{nz} on {_fmt_pt(self.box[:3])}-"
             f"{_fmt_pt(self.box[3:])} mm: {_fmt(self._lo)}..{_fmt(self._hi)}")
        if self.range is not None:
            s += " (rescaled)"
        return s


class Mapped(Field):
    """``field`` read at ``matrix @ p + offset``: a field drawn in another frame than the points'.

    The slicer's foam asks for values in the placed part's frame (bed axes, origin at its box
    corner); a field drawn on the model before ``--scale``/``--rotate`` is read through the map back
    into the model's own frame (docs/fields.md, "The frame").  Bounds are those of the field over the
    box enclosing the box's image, widened by a few ulps for the rounding of the map.
    """

    def __init__(self, field: Field, matrix, offset, frame: str):
        self.field = field
        self.kind = field.kind
        self.matrix = np.asarray(matrix, dtype=np.float64).reshape(3, 3)
        self.offset = np.asarray(offset, dtype=np.float64).reshape(3)
        self.frame = frame

    def _eval(self, p):
        return self.field._eval(p @ self.matrix.T + self.offset)

    def bounds(self, box):
        lo, hi = _as_box(box)
        corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                            for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        q = corners @ self.matrix.T + self.offset
        slack = 16 * _EPS * (np.abs(self.matrix) @ np.maximum(np.abs(lo), np.abs(hi)) + np.abs(self.offset))
        return self.field.bounds((*(q.min(axis=0) - slack), *(q.max(axis=0) + slack)))

    def is_constant(self):
        return self.field.is_constant()

    def describe(self):
        return f"{self.field.describe()} (in {self.frame})"


# --------------------------------------------------------------------------
# User data -> fields
# --------------------------------------------------------------------------

# Keys per kind: name -> (what, required). "what": "num" one number, "vecN"
# exactly N numbers, "list" two or more numbers, "str" a string.
_SCHEMA: dict[str, dict[str, tuple[str, bool]]] = {
    "constant": {"value": ("num", True)},
    "linear": {"from": ("vec3", True), "to": ("vec3", True),
               "values": ("list", True), "stops": ("list", False)},
    "radial": {"center": ("vec3", True), "radius": ("num", True),
               "values": ("list", True), "stops": ("list", False),
               "axis": ("str", False)},
    "image": {"file": ("str", True), "box": ("vec4", True),
              "range": ("vec2", False), "z": ("vec2", False),
              "outside": ("num", False)},
    "voxels": {"file": ("str", True), "box": ("vec6", True),
               "range": ("vec2", False)},
}
_NUMERIC_KEYS = {k for s in _SCHEMA.values() for k, (w, _) in s.items() if w != "str"}
_SCALAR_KEYS = {k for s in _SCHEMA.values() for k, (w, _) in s.items() if w == "num"}

_VEC_TEXT = {
    "from": "x,y,z", "to": "x,y,z", "center": "x,y,z",
    "range": "lo,hi", "z": "z0,z1",
}


class _Ctx:
    """Where a field comes from, for error messages and relative paths."""

    def __init__(self, source: str, name: str, base: Path):
        self.source = source
        self.name = name
        self.base = base

    def error(self, msg: str, key: str | None = None) -> UserError:
        where = f"{self.source}: field '{self.name}'"
        if key is not None:
            where += f": key '{key}'"
        return UserError(f"{where}: {msg}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(ctx: _Ctx, key: str, v) -> float:
    if not _is_number(v):
        raise ctx.error(f"{v!r} is not a number; give a number", key)
    x = float(v)
    if not math.isfinite(x):
        raise ctx.error(f"must be a finite number, got {_fmt(x)}", key)
    return x


def _numbers(ctx: _Ctx, key: str, v, what: str, kind: str) -> list[float]:
    if what == "list":
        need = "two or more numbers"
    else:
        n = int(what[3:])
        if key == "box":
            need = f"{n} numbers (" + ("x0,y0,x1,y1" if n == 4 else "x0,y0,z0,x1,y1,z1") + ")"
        else:
            need = f"{n} numbers ({_VEC_TEXT.get(key, ','.join('v' * n))})"
    if _is_number(v):
        raise ctx.error(f"needs {need}, got one number; write them as a list", key)
    if not isinstance(v, (list, tuple)):
        raise ctx.error(f"{v!r} is not a list of numbers; give {need}", key)
    out = [_number(ctx, key, x) for x in v]
    if what == "list":
        if len(out) < 2:
            raise ctx.error(f"needs {need}, got {len(out)}", key)
    elif len(out) != int(what[3:]):
        hint = ""
        if kind == "image" and key == "box" and len(out) == 6:
            hint = " (an image box is 2-D; give its z range as z=z0,z1)"
        raise ctx.error(f"needs {need}, got {len(out)}{hint}", key)
    return out


def _check_box(ctx: _Ctx, box: list[float]):
    """An image's or voxels' box: ordered, and each side at least ``_MIN_LENGTH`` (a thinner side is a
    typo, and its pixels per mm would overflow: NaN values; docs/fields.md)."""
    d = len(box) // 2
    for a in range(d):
        ax = "xyz"[a]
        if not box[d + a] > box[a]:
            raise ctx.error(f"{ax}1 must be greater than {ax}0 (got {_fmt(box[a])} and "
                            f"{_fmt(box[d + a])}); give the low corner first", "box")
        if box[d + a] - box[a] < _MIN_LENGTH:
            raise ctx.error(f"{ax}0..{ax}1 is {_fmt(box[d + a] - box[a])} mm, under {_fmt(_MIN_LENGTH)} mm; "
                            "give a box at least that wide on every side", "box")


def _check_stops(ctx: _Ctx, stops: list[float] | None, values: list[float]):
    if stops is None:
        return
    if len(stops) != len(values):
        raise ctx.error(f"needs one stop per value ({len(values)}), got {len(stops)}",
                        "stops")
    if any(s < 0 or s > 1 for s in stops):
        raise ctx.error("stops must lie in [0, 1] (0 = start, 1 = end)", "stops")
    if any(b <= a for a, b in zip(stops, stops[1:])):
        raise ctx.error("stops must be strictly increasing", "stops")


def _resolve(ctx: _Ctx, file: str, what: str) -> Path:
    path = Path(file)
    if not path.is_absolute():
        path = ctx.base / path
    if not path.is_file():
        rel = "the TOML file's folder" if ctx.source != "--field" else "the current folder"
        raise ctx.error(f"{what} '{file}' not found (looked for {path}); check the path "
                        f"(relative paths start from {rel})", "file")
    return path


# The picture modes an image field reads (docs/fields.md, image): gray, colour and palette pictures of
# 8 bits a channel, converted to gray by Pillow (luma, transparency ignored), and 16-bit gray. Others
# (32-bit int "I", float "F", CMYK, ...) would be clipped or reinterpreted by that conversion: refused.
_GRAY8_MODES = ("1", "L", "LA", "P", "PA", "RGB", "RGBA")
_GRAY16_MODES = ("I;16", "I;16L", "I;16B", "I;16N")

# The most pixels an image field reads (docs/fields.md): 10000 x 10000, 0.025 mm pixels over a 250 mm
# bed, far finer than a 0.4 mm bead; also Pillow's decompression-bomb limit while a field is read.
MAX_IMAGE_PIXELS = 100_000_000


def _read_image(ctx: _Ctx, file: str) -> tuple[np.ndarray, int]:
    """Gray levels of an image file and its full scale (255 or 65535), as viewers show the picture:
    its EXIF orientation applied.  Only the modes docs/fields.md allows are read (``_GRAY8_MODES``,
    ``_GRAY16_MODES``), and at most ``MAX_IMAGE_PIXELS``."""
    import warnings

    from PIL import Image as PILImage
    from PIL import ImageOps

    path = _resolve(ctx, file, "image")
    # Pillow's limit is its module's: ours for this read only, Pillow's own put back for the
    # process's other pictures (``gcodeview.MAX_PICTURE_PX`` is Pillow's default).
    saved, PILImage.MAX_IMAGE_PIXELS = PILImage.MAX_IMAGE_PIXELS, MAX_IMAGE_PIXELS
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", PILImage.DecompressionBombWarning)
            with PILImage.open(path) as img:
                if img.mode not in _GRAY8_MODES + _GRAY16_MODES:
                    raise ctx.error(f"image '{file}' is of Pillow mode {img.mode}, not 8- or 16-bit gray or "
                                    "8-bit colour (its values would be cut or misread); give an 8- or 16-bit "
                                    "grayscale PNG", "file")
                ImageOps.exif_transpose(img, in_place=True)
                if img.mode in _GRAY16_MODES:
                    gray = np.asarray(img).astype(np.uint16, copy=False)     # native byte order
                    full = 65535
                else:
                    gray = np.asarray(img if img.mode == "L" else img.convert("L"))
                    full = 255
    except (PILImage.DecompressionBombError, PILImage.DecompressionBombWarning):
        raise ctx.error(f"image '{file}' has more than {MAX_IMAGE_PIXELS:,} pixels, the most an image field "
                        "reads (10000 x 10000); give a smaller picture", "file") from None
    except (OSError, ValueError, SyntaxError) as e:
        raise ctx.error(f"cannot read image '{file}' ({e}); give an 8- or 16-bit PNG",
                        "file") from None
    finally:
        PILImage.MAX_IMAGE_PIXELS = saved
    if gray.ndim != 2 or gray.size == 0:
        raise ctx.error(f"image '{file}' is empty; give a non-empty PNG", "file")
    return gray, full


_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")          # an NPZ archive (numpy.savez) is a ZIP file
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _read_voxels(ctx: _Ctx, file: str) -> np.ndarray:
    path = _resolve(ctx, file, "voxel file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as e:
        raise ctx.error(f"cannot read '{file}' ({e.strerror or e}); check the file", "file") from None
    # np.load reads anything that is neither NPY nor NPZ as a pickle, and says so in numpy's terms
    # (allow_pickle): tell what the file is instead.
    if head.startswith(_PNG_MAGIC):
        raise ctx.error(f"cannot read '{file}' as voxels: it is a PNG image, not an NPY file; save a 3-D "
                        "numeric array with numpy.save (a picture on an xy rectangle is an image field)",
                        "file")
    if not head.startswith(_NPY_MAGIC) and not head.startswith(_ZIP_MAGIC):
        raise ctx.error(f"cannot read '{file}': it is not an NPY file; save one numeric array with "
                        "numpy.save", "file")
    try:
        data = np.load(path, allow_pickle=False)
    except ValueError as e:
        if "pickle" in str(e) or "Object arrays" in str(e):
            raise ctx.error(f"cannot read '{file}': it holds Python objects, not numbers; save a numeric "
                            "array with numpy.save", "file") from None
        raise ctx.error(f"cannot read '{file}' as an NPY array ({e}); save one numeric "
                        "array with numpy.save", "file") from None
    except (OSError, EOFError) as e:
        raise ctx.error(f"cannot read '{file}' as an NPY array ({e}); save one numeric "
                        "array with numpy.save", "file") from None
    if not isinstance(data, np.ndarray):
        if hasattr(data, "close"):
            data.close()
        raise ctx.error(f"'{file}' is an NPZ archive, not an NPY array; save one array "
                        "with numpy.save", "file")
    if data.dtype.kind not in "biuf":
        raise ctx.error(f"'{file}' holds {data.dtype} values, not numbers; save a "
                        "numeric array", "file")
    if data.ndim != 3:
        raise ctx.error(f"'{file}' is {data.ndim}-D (shape {data.shape}); voxels need a "
                        "3-D array indexed [ix, iy, iz]", "file")
    if data.size == 0:
        raise ctx.error(f"'{file}' is empty (shape {data.shape}); give at least one voxel",
                        "file")
    # kept in its own type (Voxels reads it as float64 sample by sample): no float64 copy of the grid
    bad = data.size - int(np.count_nonzero(np.isfinite(data))) if data.dtype.kind == "f" else 0
    if bad:
        raise ctx.error(f"'{file}' holds {bad} NaN or infinite values; every voxel must "
                        "be finite", "file")
    return data


def _build(ctx: _Ctx, spec: Any) -> Field:
    """A field from its TOML-shaped description (a number or a table)."""
    if _is_number(spec):
        return Constant(_number(ctx, "value", spec))
    if not isinstance(spec, Mapping):
        raise ctx.error(f"{spec!r} is neither a number nor a table; write "
                        f"{ctx.name} = 0.5 or a [{ctx.name}] table with a type")
    if "type" not in spec:
        raise ctx.error(f"missing key 'type' (use {_KINDS_TEXT})")
    kind = spec["type"]
    if not isinstance(kind, str) or kind not in _SCHEMA:
        raise ctx.error(f"unknown type {kind!r} (use {_KINDS_TEXT})")
    schema = _SCHEMA[kind]
    for key in spec:
        if key != "type" and key not in schema:
            close = difflib.get_close_matches(str(key), list(schema), n=1)
            hint = f"did you mean '{close[0]}'? " if close else ""
            raise ctx.error(f"unknown key '{key}' for a {kind} field ({hint}"
                            f"{kind} takes {', '.join(schema)})")
    for key, (_, required) in schema.items():
        if required and key not in spec:
            need = ", ".join(k for k, (_, r) in schema.items() if r)
            raise ctx.error(f"missing key '{key}' ({kind} needs {need})")

    vals: dict[str, Any] = {}
    for key, (what, _) in schema.items():
        if key not in spec:
            continue
        v = spec[key]
        if what == "num":
            vals[key] = _number(ctx, key, v)
        elif what == "str":
            if not isinstance(v, str) or not v:
                raise ctx.error(f"{v!r} is not a text; give a quoted name", key)
            vals[key] = v
        else:
            vals[key] = _numbers(ctx, key, v, what, kind)

    for key in _COORD_KEYS:
        far = [x for x in np.atleast_1d(vals.get(key, [])) if abs(x) > _MAX_COORD]
        if far:
            raise ctx.error(f"{_fmt(far[0])} mm is too far: coordinates lie within "
                            f"+/-{_fmt(_MAX_COORD)} mm", key)
    if kind == "constant":
        return Constant(vals["value"])
    if kind == "linear":
        length = float(np.linalg.norm(np.subtract(vals["to"], vals["from"])))
        if not _MIN_LENGTH <= length < math.inf:
            raise ctx.error("'from' and 'to' are the same point (closer than "
                            f"{_fmt(_MIN_LENGTH)} mm); give two different points")
        _check_stops(ctx, vals.get("stops"), vals["values"])
        return Linear(vals["from"], vals["to"], vals["values"], vals.get("stops"))
    if kind == "radial":
        if not vals["radius"] > 0:
            raise ctx.error(f"must be > 0, got {_fmt(vals['radius'])}", "radius")
        if vals["radius"] < _MIN_LENGTH:
            raise ctx.error(f"must be > 0 mm, got {_fmt(vals['radius'])} (under "
                            f"{_fmt(_MIN_LENGTH)} mm)", "radius")
        axis = vals.get("axis")
        if axis is not None:
            axis = axis.lower()
            if axis not in ("x", "y", "z"):
                raise ctx.error(f"{vals['axis']!r} is not an axis; use x, y or z "
                                "(or leave axis out for spheres)", "axis")
        _check_stops(ctx, vals.get("stops"), vals["values"])
        return Radial(vals["center"], vals["radius"], vals["values"],
                      vals.get("stops"), axis)
    if kind == "image":
        _check_box(ctx, vals["box"])
        if "z" in vals and not vals["z"][1] > vals["z"][0]:
            raise ctx.error("z1 must be greater than z0; give z=z0,z1", "z")
        if "outside" in vals and "z" not in vals:
            raise ctx.error("only applies with a z range; add z=z0,z1 or drop outside",
                            "outside")
        gray, full = _read_image(ctx, vals["file"])
        return Image(gray, full, vals["box"], vals.get("range", (0.0, 1.0)),
                     vals.get("z"), vals.get("outside"), name=vals["file"])
    # voxels
    _check_box(ctx, vals["box"])
    data = _read_voxels(ctx, vals["file"])
    return Voxels(data, vals["box"], vals.get("range"), name=vals["file"])


def constant(value: float) -> Field:
    """A constant field (for defaults and code)."""
    if not _is_number(value) and not isinstance(value, np.number):
        raise UserError(f"constant field: {value!r} is not a number; give a number")
    v = float(value)
    if not math.isfinite(v):
        raise UserError(f"constant field: must be a finite number, got {_fmt(v)}")
    return Constant(v)


def _cli_value(ctx: _Ctx, key: str, text: str):
    if key not in _NUMERIC_KEYS:
        return text
    items = text.split(",")
    out = []
    for item in items:
        try:
            out.append(float(item.strip()))
        except ValueError:
            if key in _SCALAR_KEYS and len(items) == 1:
                raise ctx.error(f"{item.strip()!r} is not a number; write a number, e.g. "
                                f"{key}=0.5", key) from None
            raise ctx.error(f"{item.strip()!r} is not a number; write numbers separated "
                            "by commas, e.g. 0,0,30", key) from None
    if key in _SCALAR_KEYS and len(out) == 1:
        return out[0]
    return out


def _field_tokens(text: str) -> list[str]:
    """A ``--field`` token's words, shell-quoted as in :func:`parse_field_arg`."""
    lex = shlex.shlex(text, posix=True)
    lex.whitespace_split = True
    lex.commenters = ""
    lex.escape = ""  # keep backslashes of Windows paths
    try:
        return list(lex)
    except ValueError as e:
        raise UserError(f"--field {text!r}: {e}; close the quote") from None


def parse_field_arg(text: str) -> tuple[str, Field]:
    """``--field`` token -> (name, field).

    ``NAME=NUMBER`` (constant) or ``NAME=KIND key=value ...`` with the TOML
    keys; lists are comma-separated (``from=0,0,0``); quote a file name that
    holds spaces (``file='my map.png'``). Relative files start from the
    current folder.
    """
    source = "--field"
    tokens = _field_tokens(text)
    if not tokens or "=" not in tokens[0] or tokens[0].startswith("="):
        raise UserError(f"{source} {text!r}: expected NAME=VALUE or NAME=KIND key=value "
                        "..., e.g. mu=0.6 or mu=linear from=0,0,0 to=0,0,30 values=0.4,0.8")
    name, head = tokens[0].split("=", 1)
    name = name.strip()
    ctx = _Ctx(source, name, Path.cwd())
    spec: dict[str, Any] = {}
    try:
        spec["value"] = float(head)
        spec["type"] = "constant"
    except ValueError:
        spec["type"] = head
    for tok in tokens[1:]:
        if "=" not in tok or tok.startswith("="):
            raise ctx.error(f"{tok!r} is not key=value; write e.g. values=0.4,0.8")
        key, val = tok.split("=", 1)
        if key in spec:
            raise ctx.error("given twice; give each key once", key)
        spec[key] = _cli_value(ctx, key, val)
    return name, _build(ctx, spec)


def load_fields(path: str | os.PathLike) -> dict[str, Field]:
    """Fields of a TOML file: ``name = number`` or ``[name]`` tables with a type.

    Image and voxel files are relative to the TOML file's folder.
    """
    source = os.fspath(path)
    p = Path(path)
    try:
        with open(p, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{source}: TOML syntax error: {e}; fix that line") from None
    except UnicodeDecodeError:
        raise UserError(f"{source}: not UTF-8 text; save the fields file as UTF-8") from None
    except FileNotFoundError:
        raise UserError(f"{source}: fields file not found; check the path") from None
    except OSError as e:
        raise UserError(f"{source}: cannot read the fields file ({e.strerror or e}); "
                        "check the path") from None
    base = p.resolve().parent
    return {name: _build(_Ctx(source, name, base), spec) for name, spec in doc.items()}


def referenced_files(fields_file: str | os.PathLike | None = None,
                     field_args=()) -> list[tuple[Path, str]]:
    """The files that fields read (an image field's PNG, a voxels field's NPY), as (path, what), of a
    TOML fields file and ``--field`` tokens, found as :func:`load_fields` and
    :func:`parse_field_arg` find them (relative to the TOML file's folder, or to the current
    folder); ``what`` names the file for a message ("image file of field 'density'").

    Read before any work, so that an output that would write over one is refused
    (``slicer.files.refuse_overwriting_inputs``): only the ``file`` keys are looked at, and a
    spec that cannot be read is skipped here (loading it says what is wrong).
    """
    found: list[tuple[Path, str]] = []

    def add(base: Path, name, spec):
        if isinstance(spec, Mapping) and isinstance(spec.get("file"), str) and spec["file"]:
            path = Path(spec["file"])
            kind = spec.get("type") if spec.get("type") in ("image", "voxels") else "data"
            found.append((path if path.is_absolute() else base / path,
                          f"{'voxel' if kind == 'voxels' else kind} file of field '{name}'"))

    if fields_file:
        try:
            with open(fields_file, "rb") as f:
                doc = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
            doc = {}
        base = Path(fields_file).resolve().parent
        for name, spec in doc.items():
            add(base, name, spec)
    for text in field_args:
        try:
            tokens = _field_tokens(text)
        except UserError:
            continue
        if not tokens or "=" not in tokens[0]:
            continue
        name, kind = (t.strip() for t in tokens[0].split("=", 1))
        spec = dict(tok.split("=", 1) for tok in tokens[1:] if "=" in tok)
        spec["type"] = kind
        add(Path.cwd(), name, spec)
    return found


def merge(*dicts: Mapping[str, Field]) -> dict[str, Field]:
    """One dict of fields; for a name in several, the later one wins."""
    out: dict[str, Field] = {}
    for d in dicts:
        for name, field in d.items():
            if not isinstance(field, Field):
                raise TypeError(f"merge: {name!r} is {type(field).__name__}, not a Field")
            out[name] = field
    return out
