"""Tensile and compression test exports: reading them, and Young's modulus from the linear region.

Readers (:func:`read_export`) take the CSV shapes that test machines write:

* **Instron Bluehill**: metadata lines before the table (``"Results Table 1"``,
  ``"Specimen label","S3"``...), then a quoted header row (``"Time","Extension","Load"``)
  and a units row in parentheses (``"(s)","(mm)","(N)"``).
* **MTS TestSuite**: optional ``"Name:","value"`` metadata, a header row
  (``"Time","Crosshead","Load"``) and a bare units row (``"sec","mm","kN"``).
* **generic**: a header row, optionally with units in the names (``Force [kN]``,
  ``Displacement (in)``), and an optional units row.

Columns are found by name (time; extension, displacement, crosshead, position, elongation;
load, force; strain; stress) and converted to s, mm, N, mm/mm and MPa (from N, kN, lbf, mN;
mm, in, m, cm, um; s, ms, min; %, mm/mm, in/in; MPa, kPa, Pa, GPa, psi, N/mm^2).  The
delimiter is a comma, a semicolon or a tab; decimal commas (``0,125`` with ``;`` or tab
delimiters, or inside quotes) are read as decimal points.  A forced format must fit the units
row (in parentheses: Bluehill only; bare: MTS or generic; none: generic).  Any problem (a data
row with more fields than the header, too) raises a :class:`~slicer.errors.UserError` naming the
file and the line.

The fit (:func:`fit_modulus`) follows the seeds' practice: seed 003 §7 (Fig. 11) fits the
linear material parameters on a user-chosen displacement window (0 to 0.5 mm there); seed 000
Fig. 23 and seed 002 Fig. 16 use the linear regime of each curve.  Given no window, the linear
region is found as the longest window of points on which a least-squares line fits within a
tolerance (RMS residual of the stress; by default 1.1 x the noise estimated from the
data's second differences: a window counts as linear while its residual is the noise and
little more), using the specimen's gauge length and cross-section to turn
extension and load into strain and stress.  :func:`relative_ratios` gives the seeds'
relative stiffness (each sample over the series mean, seed 000 Fig. 23, seed 002 Fig. 16).
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import re
from dataclasses import dataclass, field

import numpy as np

from slicer.errors import UserError

__all__ = [
    "FORMATS",
    "Curve",
    "Fit",
    "fit_modulus",
    "group_stats",
    "parse_export",
    "read_export",
    "relative_ratios",
]

FORMATS = ("auto", "bluehill", "mts", "generic")

# role -> words that name it in a header (first match of a role wins, left to right)
_ROLE_WORDS = {
    "time": ("time",),
    "extension": ("extension", "displacement", "crosshead", "position", "elongation", "deflection"),
    "force": ("load", "force"),
    "strain": ("strain",),
    "stress": ("stress",),
}

# unit text (lower case, spaces removed) -> factor to the base unit of the role's quantity
_UNITS = {
    "force": {"n": 1.0, "newton": 1.0, "newtons": 1.0, "kn": 1000.0, "mn": 1e-3, "lbf": 4.4482216152605,
              "lb": 4.4482216152605},
    "extension": {"mm": 1.0, "in": 25.4, "inch": 25.4, "inches": 25.4, "m": 1000.0, "cm": 10.0,
                  "um": 1e-3, "µm": 1e-3, "μm": 1e-3},
    "time": {"s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0, "ms": 1e-3, "min": 60.0},
    "strain": {"": 1.0, "mm/mm": 1.0, "in/in": 1.0, "m/m": 1.0, "%": 0.01, "percent": 0.01},
    "stress": {"mpa": 1.0, "n/mm^2": 1.0, "n/mm2": 1.0, "n/mm²": 1.0, "kpa": 1e-3, "pa": 1e-6,
               "gpa": 1000.0, "psi": 0.00689475729, "ksi": 6.89475729},
}
_BASE = {"force": "N", "extension": "mm", "time": "s", "strain": "mm/mm", "stress": "MPa"}
_UNIT_IN_NAME = re.compile(r"^(.*?)[\s_]*[\(\[]\s*([^\)\]]*?)\s*[\)\]]\s*$")


@dataclass
class Curve:
    """One test's data in base units: s, mm, N (strain mm/mm, stress MPa where the file has them)."""
    path: str
    format: str
    force: np.ndarray
    extension: np.ndarray | None = None
    time: np.ndarray | None = None
    strain: np.ndarray | None = None
    stress: np.ndarray | None = None
    columns: dict = field(default_factory=dict)        # role -> "header (unit)" as read
    meta: dict = field(default_factory=dict)           # metadata lines before the table
    sha256: str = ""

    def arrays(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("time", "extension", "force", "strain", "stress")
                if getattr(self, k) is not None}


@dataclass
class Fit:
    """A straight line through the linear region: stress = modulus * strain + intercept."""
    modulus_mpa: float
    intercept_mpa: float
    method: str                  # auto, strain, displacement
    strain_lo: float
    strain_hi: float
    ext_lo: float | None
    ext_hi: float | None
    n_points: int
    r2: float
    rms_mpa: float
    tolerance_mpa: float | None = None
    i0: int = 0                  # the window's first and last sample (inclusive)
    i1: int = 0


# --------------------------------------------------------------------------
# reading

def _number(text: str, decimal_comma: bool) -> float:
    s = text.strip().strip('"').strip()
    if decimal_comma or ("," in s and "." not in s):
        s = s.replace(",", ".")
    elif "," in s and "." in s:                       # 1,234.5 (thousands) or 1.234,5
        s = s.replace(",", "") if s.rfind(".") > s.rfind(",") else s.replace(".", "").replace(",", ".")
    v = float(s)                                       # ValueError for text
    if not math.isfinite(v):
        raise ValueError(text)
    return v


def _is_number(text: str) -> bool:
    try:
        _number(text, True)
        return True
    except ValueError:
        return False


def _split_name(cell: str) -> tuple[str, str | None]:
    """'Load (kN)' -> ('load', 'kN'); 'Load' -> ('load', None)."""
    c = cell.strip().strip('"').strip()
    m = _UNIT_IN_NAME.match(c)
    if m and m.group(1):
        return m.group(1).strip().lower(), m.group(2).strip()
    return c.lower(), None


def _roles(names: list[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for i, name in enumerate(names):
        words = re.split(r"[^a-z]+", name)
        for role, keys in _ROLE_WORDS.items():
            if role not in out and any(k in words or name.startswith(k) for k in keys):
                out[role] = i
                break
    return out


def _delimiter(lines: list[str]) -> str:
    for line in lines[:200]:
        if "\t" in line:
            return "\t"
        if ";" in line:
            return ";"
    return ","


def _unit_factor(role: str, unit: str, where: str) -> float:
    u = unit.strip().strip("()[]").strip().lower().replace(" ", "")
    table = _UNITS[role]
    if u not in table:
        known = ", ".join(k for k in table if k) or "none"
        raise UserError(f"{where}: unit '{unit}' of the {role} column is not a unit of {role} "
                        f"(use one of: {known})")
    return table[u]


def read_export(path: str, fmt: str = "auto") -> Curve:
    """Read a test-machine CSV export (see the module docstring) into base units."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        raise UserError(f"test export not found: {path}; check the path") from None
    except (IsADirectoryError, PermissionError) as e:
        raise UserError(f"cannot read the test export {path}: {e.strerror}") from None
    for enc in ("utf-8-sig", "cp1252", "latin-1"):
        try:
            text = raw.decode(enc)
            break
        except UnicodeDecodeError:
            continue
    curve = parse_export(text, path, fmt)
    curve.sha256 = hashlib.sha256(raw).hexdigest()
    return curve


def parse_export(text: str, path: str = "<export>", fmt: str = "auto") -> Curve:
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt}: choose one of {', '.join(FORMATS)}")
    lines = text.splitlines()
    delim = _delimiter(lines)
    decimal_comma = delim != ","
    rows = list(csv.reader(io.StringIO("\n".join(lines)), delimiter=delim))
    header_at = candidate = None
    meta: dict[str, str] = {}
    for i, row in enumerate(rows):
        cells = [c.strip() for c in row]
        if sum(1 for c in cells if c) >= 2 and not any(_is_number(c) for c in cells if c):
            roles = _roles([_split_name(c)[0] for c in cells])
            if "force" in roles or "stress" in roles:
                header_at = i
                break
            if roles and candidate is None:
                candidate = i
        if len(cells) >= 2 and cells[0]:
            meta[cells[0].rstrip(":").strip()] = cells[1]
        elif len(cells) == 1 and cells[0]:
            meta.setdefault("title", cells[0])
    if header_at is None and candidate is not None:
        raise UserError(f"{path}:{candidate + 1}: no load or force column in the header "
                        f"({', '.join(c.strip() for c in rows[candidate] if c.strip())})")
    if header_at is None:
        raise UserError(f"{path}: no header row naming a load or force column "
                        "(expected e.g. \"Time\",\"Extension\",\"Load\")")
    names, units = zip(*[_split_name(c) for c in rows[header_at]]) if rows[header_at] else ((), ())
    names, units = list(names), list(units)
    roles = _roles(names)
    data_at = header_at + 1
    units_row = None
    if data_at < len(rows):
        cells = [c.strip() for c in rows[data_at]]
        if any(cells) and not any(_is_number(c) for c in cells if c):
            units_row = cells
            data_at += 1
    if units_row and all(c.startswith("(") for c in units_row if c):
        detected = "bluehill"
    elif units_row and ("sec" in [u.lower() for u in units_row] or "crosshead" in names):
        detected = "mts"
    else:
        detected = "generic"
    if fmt == "auto":
        fmt = detected
    elif fmt in ("bluehill", "mts") and units_row is None:
        raise UserError(f"{path}:{header_at + 2}: a {fmt} export has a units row after the header "
                        f"(line {header_at + 1}); this file has none (try --format generic)")
    elif fmt != detected and (detected == "bluehill" or fmt == "bluehill"):
        # a units row in parentheses is Bluehill's alone; a bare one may be MTS's or a generic file's
        shape = "in parentheses" if detected == "bluehill" else "without parentheses"
        article = "an" if detected == "mts" else "a"
        raise UserError(f"{path}:{header_at + 2}: --format {fmt}, but the file looks like {article} {detected} "
                        f"export (units row {', '.join(c for c in units_row if c)} {shape}); "
                        f"use --format {detected} or auto")
    hline = header_at + 1
    if "extension" not in roles and "strain" not in roles:
        raise UserError(f"{path}:{hline}: no extension, displacement, crosshead or strain column "
                        f"in the header ({', '.join(n for n in names if n)})")
    if "force" not in roles and "stress" not in roles:
        raise UserError(f"{path}:{hline}: no load or force column in the header")
    factors, columns = {}, {}
    for role, col in roles.items():
        if units_row is not None and col < len(units_row) and units_row[col]:
            unit, where = units_row[col], f"{path}:{hline + 1}"
        else:
            unit, where = units[col], f"{path}:{hline}"
        if unit is None:
            if role in ("strain",):
                unit = ""
            else:
                raise UserError(f"{where}: the {role} column '{names[col]}' has no unit "
                                f"(add a units row or name it like '{names[col]} ({_BASE[role]})')")
        unit = unit.strip().strip("()[]").strip()
        factors[role] = _unit_factor(role, unit, where)
        columns[role] = f"{names[col]} ({unit})" if unit else names[col]
    need = sorted(roles.values())
    vals = {r: [] for r in roles}
    for i in range(data_at, len(rows)):
        row = rows[i]
        if not any(c.strip() for c in row):
            continue
        if len(row) <= need[-1] or any(c.strip() for c in row[len(names):]):
            raise UserError(f"{path}:{i + 1}: {len(row)} fields, the header has {len(names)}")
        for role, col in roles.items():
            try:
                vals[role].append(_number(row[col], decimal_comma))
            except ValueError:
                raise UserError(f"{path}:{i + 1}: '{row[col].strip()}' in the {role} column is not a number") \
                    from None
    n = len(next(iter(vals.values())))
    if n < 5:
        raise UserError(f"{path}: only {n} data rows after the header (line {hline}); need at least 5")
    arr = {r: np.asarray(v) * factors[r] for r, v in vals.items()}
    return Curve(path=path, format=fmt, force=arr.get("force"), extension=arr.get("extension"),
                 time=arr.get("time"), strain=arr.get("strain"), stress=arr.get("stress"),
                 columns=columns, meta=meta)


# --------------------------------------------------------------------------
# fitting

def _strain_stress(curve: Curve, gauge_mm: float, area_mm2: float):
    if curve.extension is not None:
        ext = curve.extension
        strain = ext / gauge_mm
    else:
        strain, ext = curve.strain, None
    stress = curve.force / area_mm2 if curve.force is not None else curve.stress
    # compression tests: load and travel both negative -> flip to positive
    if np.median(stress) < 0 and np.median(strain) < 0:
        stress, strain = -stress, -strain
        ext = -ext if ext is not None else None
    return strain, stress, ext


def _window_sse(x, y, lengths):
    """SSE of the least-squares line over every window of each length, vectorized with prefix sums;
    infinite for a window whose x never changes (the prefix sums' rounding would fit a line there)."""
    c = [np.concatenate([[0.0], np.cumsum(v)]) for v in (np.ones_like(x), x, y, x * x, x * y, y * y)]
    moves = np.concatenate([[0], np.cumsum(np.diff(x) != 0)])     # changes of x up to each sample
    out = []
    for L in lengths:
        s = [ci[L:] - ci[:-L] for ci in c]
        n, sx, sy, sxx, sxy, syy = s
        still = moves[L - 1:] == moves[:len(moves) - L + 1]
        vx = sxx - sx * sx / n
        cxy = sxy - sx * sy / n
        vy = syy - sy * sy / n
        with np.errstate(divide="ignore", invalid="ignore"):
            sse = np.where((vx > 0) & ~still, vy - cxy * cxy / vx, np.inf)
        out.append(np.maximum(sse, 0.0))
    return out


def noise_estimate(y: np.ndarray) -> float:
    """Standard deviation of white noise on a smooth curve, from the MAD of second differences."""
    d2 = np.diff(y, 2)
    if len(d2) < 3:
        return 0.0
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def _line(x, y):
    A = np.column_stack([x, np.ones_like(x)])
    (m, b), *_ = np.linalg.lstsq(A, y, rcond=None)
    r = y - (m * x + b)
    ss = float(((y - y.mean()) ** 2).sum())
    return float(m), float(b), float(np.sqrt((r * r).mean())), (1.0 - float((r * r).sum()) / ss) if ss > 0 else 1.0


def fit_modulus(curve: Curve, gauge_mm: float, area_mm2: float, *, strain_window=None, ext_window=None,
                tolerance: float | None = None, min_points: int = 10) -> Fit:
    """Young's modulus (MPa) of a test.

    ``strain_window`` (lo, hi, mm/mm) or ``ext_window`` (lo, hi, mm) fit a line on that window.
    Otherwise the window is the longest run of samples whose least-squares line has an RMS
    residual within ``tolerance`` (MPa; default 1.1 x the noise from second differences, at
    least 1e-4 of the stress range), searched by bisection over the window length; among
    windows of that length the one with the smallest residual wins.  A curve whose strain never
    changes, a window of one strain, and a modulus that is not positive are refused (UserError).
    """
    if not (gauge_mm > 0 and area_mm2 > 0):
        raise UserError(f"gauge length {gauge_mm:g} mm and cross-section {area_mm2:g} mm^2 must be positive")
    strain, stress, ext = _strain_stress(curve, gauge_mm, area_mm2)
    where = curve.path
    if not np.ptp(strain) > 0:
        what = (f"extension is {ext[0]:g} mm" if ext is not None else f"strain is {strain[0]:g}") + " in every row"
        raise UserError(f"{where}: the {what}; a curve that never stretches has no modulus")
    if strain_window is not None or ext_window is not None:
        if ext_window is not None:
            if ext is None:
                raise UserError(f"{where}: a displacement window needs an extension column; give a strain window")
            lo, hi = ext_window
            sel = (ext >= lo) & (ext <= hi)
            method = "displacement"
        else:
            lo, hi = strain_window
            sel = (strain >= lo) & (strain <= hi)
            method = "strain"
        idx = np.nonzero(sel)[0]
        if len(idx) < 3:
            raise UserError(f"{where}: only {len(idx)} samples in the {method} window {lo:g}..{hi:g}; widen it")
        if not np.ptp(strain[idx]) > 0:
            raise UserError(f"{where}: the strain does not change over the {method} window {lo:g}..{hi:g} "
                            f"({len(idx)} samples at {strain[idx[0]]:g}); widen it")
        i0, i1 = int(idx[0]), int(idx[-1])
        m, b, rms, r2 = _line(strain[idx], stress[idx])
        tol = None
    else:
        n = len(strain)
        if n < min_points:
            raise UserError(f"{where}: {n} samples are too few for an automatic fit (need {min_points})")
        rng = float(stress.max() - stress.min()) or 1.0
        tol = tolerance if tolerance is not None else max(1.1 * noise_estimate(stress), 1e-4 * rng)

        def best(L):
            sse = _window_sse(strain, stress, [L])[0]
            rms = np.sqrt(sse / L)
            k = int(np.argmin(rms))
            return k, float(rms[k])

        lo_len, hi_len = min_points, n
        k, r = best(lo_len)
        if r > tol:
            raise UserError(f"{where}: no {min_points} consecutive samples lie on a line within "
                            f"{tol:.4g} MPa; give a window or a larger --tolerance")
        found = (k, lo_len)
        while lo_len < hi_len:                           # largest L with a window fitting
            mid = (lo_len + hi_len + 1) // 2
            k, r = best(mid)
            if r <= tol:
                lo_len, found = mid, (k, mid)
            else:
                hi_len = mid - 1
        k, L = found
        i0, i1 = k, k + L - 1
        sl = slice(i0, i1 + 1)
        m, b, rms, r2 = _line(strain[sl], stress[sl])
        method = "auto"
    if not m > 0:
        raise UserError(f"{where}: the fitted modulus is {m:.6g} MPa, not positive: the load does not grow with "
                        f"the extension over the window (strain {strain[i0]:.4g}..{strain[i1]:.4g}); check the "
                        "signs of the columns (a compression test has load and travel both negative)")
    return Fit(modulus_mpa=m, intercept_mpa=b, method=method,
               strain_lo=float(strain[i0]), strain_hi=float(strain[i1]),
               ext_lo=float(ext[i0]) if ext is not None else None,
               ext_hi=float(ext[i1]) if ext is not None else None,
               n_points=i1 - i0 + 1, r2=r2, rms_mpa=rms, tolerance_mpa=tol, i0=i0, i1=i1)


# --------------------------------------------------------------------------
# series

def group_stats(values) -> tuple[float, float, int]:
    """(mean, sample standard deviation (0 for one value), count) of repeat tests."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if not len(v):
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0, len(v)


def relative_ratios(values) -> list[float | None]:
    """Each value over the mean of all values (seed 000 Fig. 23, seed 002 Fig. 16); None stays None."""
    v = [x for x in values if x is not None]
    if not v:
        return [None for _ in values]
    mean = sum(v) / len(v)
    return [None if x is None else x / mean for x in values]
