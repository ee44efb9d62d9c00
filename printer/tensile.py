"""Tensile and compression test exports: reading them, and Young's modulus from the linear region.

Readers (:func:`read_export`) take the CSV shapes that test machines write:

* **Instron Bluehill**: metadata lines before the table (``"Results Table 1"``,
  ``"Specimen label","S3"``...), then a quoted header row (``"Time","Extension","Load"``)
  and a units row in parentheses (``"(s)","(mm)","(N)"``).
* **MTS TestSuite**: optional ``"Name:","value"`` metadata, a header row
  (``"Time","Crosshead","Load"``) and a bare units row (``"sec","mm","kN"``).
* **generic**: a header row, optionally with units in the names (``Force [kN]``,
  ``Displacement (in)``), and an optional units row.

Columns are found by name (time; extension, displacement, crosshead, position, elongation,
deflection, travel (ZwickRoell's "Standard travel"); load, force; strain; stress) and converted to
s, mm, N, mm/mm and MPa (from N, kN, MN, lbf, mN; mm, in, m, cm, um; s, ms, min; %, mm/mm, in/in;
MPa, kPa, Pa, GPa, psi, N/mm^2; case as written where it matters, :func:`_unit_factor`).  The header is the first row naming a load (or stress) and an
extension, strain or time column that is followed by numeric data (past a units row), so a
metadata line such as ``"Load cell","2530-5kN"`` is not taken for it; a results table (one row per
specimen, columns such as "Maximum Load") is refused unless the raw data's table follows it, and so
are repeated columns (several specimens side by side).  An extensometer's strain column is taken
over one computed from the crosshead (:data:`_CROSSHEAD_STRAIN`).  The text is UTF-16 where a
byte-order mark or every other byte being NUL says so, else UTF-8, cp1252 or Latin-1.  The delimiter is a tab, a
semicolon or a comma, whichever most data rows hold outside quotes; the decimal mark (``0.125``
or ``0,125``) is the whole file's, from the values that show it (:func:`_decimal_mark`), and
thousands separators are read in either style (``1,018.888``, ``1.018,888``, ``1,042``).  A forced
format must fit the units row (in parentheses: Bluehill only; bare: MTS or generic; none: generic).  Any problem (a data
row with more fields than the header, too) raises a :class:`~slicer.errors.UserError` naming the
file and the line.

The fit (:func:`fit_modulus`) follows the seeds' practice: seed 003 §5.4 (Fig. 11) fits the
linear material parameters on a user-chosen displacement window (0 to 0.5 mm there); seed 000
Fig. 23 and seed 002 Fig. 16 use the linear regime of each curve.  Strain is the export's strain
column where there is one (an extensometer's where it has one, as ISO 527-1 measures the modulus), else extension
over the specimen's gauge length; stress is load over its cross-section.  Given no window, the
linear region is the linear elastic region before the maximum stress: the steepest window that a
line fits within a tolerance (RMS residual of the stress; by default 1.1 x the noise estimated
from the data's second differences, at least half the data's resolution) and that carries a
meaningful part of the load, grown into the longest window around it that still fits
(:func:`_auto_window`; its running sums start afresh in blocks, :func:`_windows`, so that they keep
their precision at any length or strain offset, and the seed and the window found are checked with
a direct fit, a window it does not bear out refused).  Slack, plateaus and the data after a break
are thus passed over, and a modulus whose line is ~flat is refused rather than stored.  ISO 527-1's fixed strain interval
(0.05 % to 0.25 %) is not the default: crosshead strain and the toe of printed specimens often
reach past it; give it as a strain window where an extensometer measured the strain.
:func:`relative_ratios` gives the seeds' relative stiffness (each sample over the series mean,
seed 000 Fig. 23, seed 002 Fig. 16).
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
    "strain_source",
    "strain_source_of",
]

FORMATS = ("auto", "bluehill", "mts", "generic")

# role -> words that name it in a header: a column's role is the first whose words its name holds
# (strain and stress first: "Tensile strain (Extension)" is a strain); the first column of a role
# wins, left to right, but for an extensometer's strain over a crosshead strain (:func:`_crosshead_strain`)
_ROLE_WORDS = {
    "strain": ("strain",),
    "stress": ("stress",),
    "time": ("time",),
    "extension": ("extension", "displacement", "crosshead", "position", "elongation", "deflection", "travel"),
    "force": ("load", "force"),
}
# what a header's brackets name when they are no unit: the source of a strain column, as Bluehill
# writes it ("Tensile strain (Strain 1)", "Tensile strain (Extension)", "(Extensometer)")
_SOURCE_IN_NAME = re.compile(r"extension|extensometer|crosshead|displacement|position|strain\s*\d*")
# a strain column that the machine computes from the crosshead's travel over its own gauge length,
# as the extension is: Bluehill's "Tensile strain (Extension)", ZwickRoell's "Nominal strain" (an
# extensometer's is Bluehill's "(Strain 1)" or "(Extensometer)", ZwickRoell's "Strain")
_CROSSHEAD_STRAIN = re.compile(r"\(\s*(?:extension|crosshead|displacement|position)\s*\)|^nominal\b")

# unit text (as written, spaces removed; :func:`_unit_factor` on case) -> factor to the base unit
# of the role's quantity
_UNITS = {
    "force": {"N": 1.0, "newton": 1.0, "newtons": 1.0, "kN": 1000.0, "MN": 1e6, "mN": 1e-3, "lbf": 4.4482216152605,
              "lb": 4.4482216152605},
    "extension": {"mm": 1.0, "in": 25.4, "inch": 25.4, "inches": 25.4, "m": 1000.0, "cm": 10.0,
                  "um": 1e-3, "µm": 1e-3, "μm": 1e-3},
    "time": {"s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0, "ms": 1e-3, "min": 60.0},
    "strain": {"": 1.0, "mm/mm": 1.0, "in/in": 1.0, "m/m": 1.0, "%": 0.01, "percent": 0.01},
    "stress": {"MPa": 1.0, "N/mm^2": 1.0, "N/mm2": 1.0, "N/mm²": 1.0, "kPa": 1e-3, "Pa": 1e-6,
               "GPa": 1000.0, "psi": 0.00689475729, "ksi": 6.89475729},
}
_RESULT_WORDS = {"maximum", "max", "peak", "break", "yield", "modulus"}   # columns of a results table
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

# a value whose one mark may be a decimal mark or a thousands separator: '1,042' (1.042 or 1042)
_AMBIGUOUS = re.compile(r"[+-]?[1-9]\d{0,2}[.,]\d{3}")


def _number(text: str, point: str | None = None) -> float:
    """A number as test machines write it: '0.125', '0,125', with thousands separators ('1,018.888',
    '1.018,888', '1,042': groups of three digits).  ``point`` is the file's decimal mark
    (:func:`_decimal_mark`): a value with both marks has it rightmost, and a lone mark that is not
    it is a thousands separator ('1,042' is 1042 in a file of '.' decimals, '1.042' in one of ','
    decimals); without one (None) a lone mark is the decimal mark."""
    s = text.strip().strip('"').strip()
    marks = [c for c in s if c in ",."]
    if not marks:
        mark = None
    elif len(set(marks)) == 2:
        mark = marks[-1]
        if point not in (None, mark):
            raise ValueError(text)
    else:
        mark = marks[0] if point in (None, marks[0]) else point
    if mark is not None:
        sep = "," if mark == "." else "."
        whole, frac = s.rsplit(mark, 1) if mark in s else (s, None)
        if sep in whole and not re.fullmatch(r"[+-]?\d{1,3}(?:" + re.escape(sep) + r"\d{3})+", whole):
            raise ValueError(text)
        s = whole.replace(sep, "") + ("" if frac is None else "." + frac)
    v = float(s)                                       # ValueError for text
    if not math.isfinite(v):
        raise ValueError(text)
    return v


def _is_number(text: str) -> bool:
    try:
        _number(text)
        return True
    except ValueError:
        return False


def _shown_mark(text: str) -> str | None:
    """The decimal mark a value shows: the rightmost of ',' and '.' where it has both, the other
    one where one of them repeats ('1,000,000'), the one it has where that cannot be a thousands
    separator ('0,125', '18.2387'); None for a value without a mark or an ambiguous one ('1,042')."""
    s = text.strip().strip('"').strip()
    marks = [c for c in s if c in ",."]
    if not marks or _AMBIGUOUS.fullmatch(s):
        return None
    if len(set(marks)) == 2:
        return marks[-1]
    return marks[0] if len(marks) == 1 else "," if marks[0] == "." else "."


def _decimal_mark(cells, path: str) -> str | None:
    """The decimal mark of a file's data, ``cells`` being (line, role, text): the one its values
    show (:func:`_shown_mark`), decided for the whole file, since a value alone cannot tell '1,042'
    (1042 among '.' decimals) from '0,125'.  Values showing both marks, and an ambiguous value in a
    file that shows neither, are refused (UserError naming the line)."""
    shown: dict[str, tuple[int, str, str]] = {}
    ambiguous = other = None                           # (cells come once: a generator)
    for cell in cells:
        if other is not None and other not in cell[2]:
            continue                                   # (only a value with the other mark can show it)
        mark = _shown_mark(cell[2])
        if mark is not None:
            shown.setdefault(mark, cell)
            if len(shown) == 2:
                break
            other = "," if mark == "." else "."
        elif ambiguous is None and _AMBIGUOUS.fullmatch(cell[2].strip().strip('"').strip()):
            ambiguous = cell
    name = {".": "point", ",": "comma"}
    if len(shown) == 2:
        (m1, (l1, r1, t1)), (m2, (l2, r2, t2)) = sorted(shown.items(), key=lambda kv: kv[1][0])
        raise UserError(f"{path}:{l2}: '{t2.strip()}' in the {r2} column has a decimal {name[m2]}, but "
                        f"'{t1.strip()}' in the {r1} column (line {l1}) a decimal {name[m1]}; export the "
                        "file with one decimal mark")
    if shown:
        return next(iter(shown))
    if ambiguous is not None:
        line, role, text = ambiguous
        v = text.strip().strip('"').strip()
        mark = v[-4]                                   # (a decimal mark, or a thousands separator)
        raise UserError(f"{path}:{line}: '{v}' in the {role} column may be {_number(v, mark):g} or "
                        f"{_number(v, '.' if mark == ',' else ','):g}: no value of the file shows its "
                        "decimal mark; export it with decimals (or without thousands separators)")
    return None


def _split_name(cell: str) -> tuple[str, str | None]:
    """'Load (kN)' -> ('load', 'kN'); 'Load' -> ('load', None); brackets that name a strain's
    source are no unit: 'Tensile strain (Extension)' -> ('tensile strain (extension)', None)."""
    c = cell.strip().strip('"').strip()
    m = _UNIT_IN_NAME.match(c)
    if m and m.group(1) and not _SOURCE_IN_NAME.fullmatch(m.group(2).strip().lower()):
        return m.group(1).strip().lower(), m.group(2).strip()
    return c.lower(), None


def _role(name: str) -> str | None:
    words = re.split(r"[^a-z]+", name)
    return next((role for role, keys in _ROLE_WORDS.items() if any(k in words or name.startswith(k) for k in keys)),
                None)


def _crosshead_strain(name: str) -> bool:
    """Whether a strain column (its name as read, lower case) is computed from the crosshead."""
    return bool(_CROSSHEAD_STRAIN.search(name))


def _roles(names: list[str]) -> dict[str, int]:
    """role -> column (:data:`_ROLE_WORDS`): an extensometer's strain column is taken over a crosshead
    strain wherever they stand, as the modulus is the extensometer's (ISO 527-1)."""
    out: dict[str, int] = {}
    for i, name in enumerate(names):
        role = _role(name)
        if role is not None and (role not in out or role == "strain" and _crosshead_strain(names[out[role]])
                                 and not _crosshead_strain(name)):
            out[role] = i
    return out


def _delimiter(lines: list[str]) -> str:
    """Tab, ';' or ',': the first of these that most of the last 50 non-empty lines (the data rows)
    hold outside quotes, so a ';' inside a quoted metadata value does not count."""
    tail = [re.sub(r'"[^"]*"', "", ln) for ln in [ln for ln in lines if ln.strip()][-50:]]
    for d in ("\t", ";"):
        if 2 * sum(d in ln for ln in tail) > len(tail):
            return d
    return ","


def _unit_factor(role: str, unit: str, where: str) -> float:
    """The factor of a unit as written ('MN' is 1e6 N, 'mN' 1e-3 N), else of the one unit it differs
    from in case alone ('KN', 'MPA', 'Sec', a capitalised 'Min' or 'Mm'), but for an 'm' that would be
    an 'M' or the reverse in a unit of mixed case ('mPa' is no MPa: a millipascal is no stress a test
    machine reads); a unit
    two could be ('mn': MN or mN) is refused (UserError), as is an unknown one."""
    u = unit.strip().strip("()[]").strip().replace(" ", "")
    table = _UNITS[role]
    if u in table:
        return table[u]
    near = [k for k in table if k.lower() == u.lower()
            and (u.isupper() or u.islower() or u.istitle() or k[:1] == u[:1] or k[:1].lower() != "m")]
    if len(near) > 1:
        raise UserError(f"{where}: unit '{unit}' of the {role} column may be {' or '.join(near)}; "
                        "write it in its case")
    if not near:
        known = ", ".join(k for k in table if k) or "none"
        raise UserError(f"{where}: unit '{unit}' of the {role} column is not a unit of {role} "
                        f"(use one of: {known})")
    return table[near[0]]


def _decode(raw: bytes, path: str) -> str:
    """The export's text: UTF-16 where it starts with a UTF-16 byte-order mark or (without one) has a
    NUL in every other byte, as ASCII text in UTF-16 does; else UTF-8 (BOM or not), cp1252 or
    Latin-1.  Other bytes with NULs are no text export (UserError)."""
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        encodings = ["utf-16"]
    elif b"\0" in raw:
        head = raw[:4096]
        odd, even, half = head[1::2].count(0), head[0::2].count(0), len(head) // 2
        if odd > 0.9 * half and even < 0.05 * half:
            encodings = ["utf-16-le"]
        elif even > 0.9 * half and odd < 0.05 * half:
            encodings = ["utf-16-be"]
        else:
            raise UserError(f"{path}: binary data (NUL bytes), not a CSV or text export of a test machine")
    else:
        encodings = ["utf-8-sig", "cp1252", "latin-1"]
    for enc in encodings:
        try:
            return raw.decode(enc)
        except UnicodeDecodeError:
            continue
    raise UserError(f"{path}: not valid {encodings[0].upper()} text; export it again")


def read_export(path: str, fmt: str = "auto") -> Curve:
    """Read a test-machine CSV export (see the module docstring) into base units."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        raise UserError(f"test export not found: {path}; check the path") from None
    except (IsADirectoryError, PermissionError) as e:
        raise UserError(f"cannot read the test export {path}: {e.strerror}") from None
    text = _decode(raw, path)
    curve = parse_export(text, path, fmt)
    curve.sha256 = hashlib.sha256(raw).hexdigest()
    return curve


def _header_roles(row: list[str]) -> dict[str, int]:
    """The roles a row names if it can be a header (two or more cells, none a number), else {}."""
    cells = [c.strip() for c in row]
    if sum(1 for c in cells if c) < 2 or any(_is_number(c) for c in cells if c):
        return {}
    return _roles([_split_name(c)[0] for c in cells])


def _followed_by_data(rows: list[list[str]], i: int) -> bool:
    """Whether the next non-empty row after ``i``, or the one after it (a units row between), holds a number."""
    nxt = [r for r in rows[i + 1:i + 4] if any(c.strip() for c in r)][:2]
    return any(any(_is_number(c) for c in r if c.strip()) for r in nxt)


def _result_columns(row: list[str]) -> list[str]:
    """The cells of a header row that name a specimen's results ("Maximum Load", "Modulus"): the
    columns of a results table, one row per specimen."""
    return [c.strip() for c in row if _RESULT_WORDS & set(re.split(r"[^a-z]+", _split_name(c)[0]))]


def _find_header(rows: list[list[str]]) -> tuple[int | None, int | None]:
    """(the header row, a row naming some columns but not the header): the header names a load or
    stress and an extension, strain or time column, and the first such row followed by numeric data
    (past a units row) wins, so a metadata line like "Load cell","5 kN" is passed over, and so is
    a results table where the raw data follows it (Bluehill's "Results Table 1" before the curve);
    a results table alone is returned (for :func:`parse_export` to refuse)."""
    first = candidate = results = None
    for i, row in enumerate(rows):
        roles = _header_roles(row)
        if ("force" in roles or "stress" in roles) and roles.keys() & {"extension", "strain", "time"}:
            if _followed_by_data(rows, i):
                if not _result_columns(row):
                    return i, candidate
                results = i if results is None else results
            first = i if first is None else first
        elif roles and candidate is None:
            candidate = i
    return (results if results is not None else first), candidate


def parse_export(text: str, path: str = "<export>", fmt: str = "auto") -> Curve:
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt}: choose one of {', '.join(FORMATS)}")
    lines = text.splitlines()
    delim = _delimiter(lines)
    rows = list(csv.reader(io.StringIO("\n".join(lines)), delimiter=delim))
    header_at, candidate = _find_header(rows)
    if header_at is None and candidate is not None:
        roles = _header_roles(rows[candidate])
        missing = "load or force" if "force" not in roles and "stress" not in roles else \
            "extension, displacement, crosshead or strain"
        raise UserError(f"{path}:{candidate + 1}: no {missing} column in the header "
                        f"({', '.join(c.strip() for c in rows[candidate] if c.strip())})")
    if header_at is None:
        raise UserError(f"{path}: no header row naming a load or force column "
                        "(expected e.g. \"Time\",\"Extension\",\"Load\")")
    meta: dict[str, str] = {}
    for row in rows[:header_at]:
        cells = [c.strip() for c in row]
        if len(cells) >= 2 and cells[0]:
            meta[cells[0].rstrip(":").strip()] = cells[1]
        elif len(cells) == 1 and cells[0]:
            meta.setdefault("title", cells[0])
    names, units = zip(*[_split_name(c) for c in rows[header_at]]) if rows[header_at] else ((), ())
    names, units = list(names), list(units)
    roles = _roles(names)
    results = _result_columns(rows[header_at])
    if results:
        raise UserError(f"{path}:{header_at + 1}: a results table (one row per specimen: "
                        f"{', '.join(results)}), not a test's curve; export the raw data "
                        "(one row per sample: time, extension, load)")
    repeated = [n for n in dict.fromkeys(names) if _role(n) is not None and names.count(n) > 1]
    if repeated:
        raise UserError(f"{path}:{header_at + 1}: the columns {', '.join(repeated)} repeat: several specimens "
                        "side by side in one file; export one specimen per file")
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
    data = []                                          # the data rows: all seen before the decimal mark
    for i in range(data_at, len(rows)):
        row = rows[i]
        if not any(c.strip() for c in row):
            continue
        if len(row) <= need[-1] or any(c.strip() for c in row[len(names):]):
            raise UserError(f"{path}:{i + 1}: {len(row)} fields, the header has {len(names)}")
        data.append(i)

    def cells():                                       # (line, role, text), read as they come
        return ((i + 1, role, rows[i][col]) for i in data for role, col in roles.items())

    point = _decimal_mark(cells(), path)
    vals = {r: [] for r in roles}
    for line, role, cell in cells():
        try:
            vals[role].append(_number(cell, point))
        except ValueError:
            raise UserError(f"{path}:{line}: '{cell.strip()}' in the {role} column is not a number") from None
    n = len(next(iter(vals.values())))
    if n < 5:
        raise UserError(f"{path}: only {n} data rows after the header (line {hline}); need at least 5")
    arr = {r: np.asarray(v) * factors[r] for r, v in vals.items()}
    return Curve(path=path, format=fmt, force=arr.get("force"), extension=arr.get("extension"),
                 time=arr.get("time"), strain=arr.get("strain"), stress=arr.get("stress"),
                 columns=columns, meta=meta)


# --------------------------------------------------------------------------
# fitting

def strain_source(curve: Curve) -> str:
    """Where a fit's strain comes from: the export's strain column wherever there is one, ``"strain"``
    for an extensometer's (which ISO 527-1 measures the modulus with, and which the reader takes
    over a crosshead strain), ``"crosshead strain"`` for one the machine computed from the crosshead
    over its own gauge length (:func:`_crosshead_strain`: the export has no other); else
    ``"extension"`` (extension / gauge length)."""
    if curve.strain is None:
        return "extension"
    return strain_source_of({"strain": curve.columns.get("strain", "")})


def strain_source_of(columns: dict) -> str:
    """:func:`strain_source` from a curve's columns alone (role -> header as read, as the lab log
    keeps them), for a stored test whose samples need not be read: a strain column's, else
    ``"extension"``."""
    if "strain" not in columns:
        return "extension"
    return "crosshead strain" if _crosshead_strain(columns["strain"]) else "strain"


def _strain_stress(curve: Curve, gauge_mm: float, area_mm2: float):
    """(strain, stress, extension or None) of a curve: strain from :func:`strain_source`, stress =
    load / cross-section (the stress column without a load column)."""
    ext = curve.extension
    strain = curve.strain if curve.strain is not None else ext / gauge_mm
    stress = curve.force / area_mm2 if curve.force is not None else curve.stress
    # a compression test: the load falls below 0 and the strain falls with it to the peak load
    # (travel negative, or an absolute crosshead position going down) -> both turned positive
    k = int(np.argmax(np.abs(stress)))
    if stress[k] < 0 and strain[k] < strain[0]:
        stress, strain = -stress, -strain
        ext = -ext if ext is not None else None
    return strain, stress, ext


_EPS = float(np.finfo(np.float64).eps)
_CHUNK = 1 << 16          # samples a step of :func:`_windows` works on
_RESOLVE = 1e3 * _EPS     # a window whose RMS spread of strain is below this share of the strain is no line


def _block(L, n):
    """The block size for windows of L samples in a curve of n: 16 to 64 times L (a power of two,
    evened out so that the last block is nearly full), or the whole curve; a window's sums then
    carry the rounding of at most 64³ times its own spread of x."""
    B = 1 << max(4, math.ceil(math.log2(32 * L)))
    return n if B >= n else -(-n // -(-n // B))


def _moves(x):
    """The running count of the changes of x (at sample i, up to it): a window whose count does not
    change holds one x."""
    return np.concatenate([[0], np.cumsum(np.diff(x) != 0)])


def _block_sums(x, y, B, moves, buf=None):
    """Sums for :func:`_windows`: the curve cut into blocks of B samples, each block's x and y taken
    from its first sample (its origin) and summed from its start (running sums before each sample of
    dx, dy, dx², dx·dy, dy²), so no sum holds more than a block's spread; with the origins and
    ``moves`` (:func:`_moves` of x).  ``buf``, where big enough, holds the sums (one buffer for all
    the block sizes of a fit: fresh memory is slow to fault in)."""
    n = len(x)
    nb, full = -(-n // B), n // B
    size = 5 * nb * (B + 1)
    S = (buf[:size] if buf is not None and len(buf) >= size else np.empty(size)).reshape(5, nb, B + 1)
    S[:, :, 0] = 0.0
    d = S[:, :, 1:]
    for k, v in ((0, x), (1, y)):
        if full:
            blocks = v[:full * B].reshape(full, B)
            np.subtract(blocks, blocks[:, :1], out=d[k, :full])
        if full < nb:                                  # the last block, padded (no window reaches the padding)
            rest = v[full * B:] - v[full * B]
            d[k, full, :len(rest)], d[k, full, len(rest):] = rest, rest[-1]
    for k, (i, j) in enumerate(((0, 0), (0, 1), (1, 1)), 2):
        np.multiply(d[i], d[j], out=d[k])
    for k in range(5):
        np.cumsum(d[k], axis=1, out=d[k])
    return S, x[::B].copy(), y[::B].copy(), n, moves, float(np.abs(x).max())


def _windows(sums, L):
    """Slope and RMS residual of the least-squares line over every window of L samples (every start
    at once), from :func:`_block_sums` (blocks of at least L samples).

    A window inside a block is the difference of two of its running sums; one that reaches into the
    next block adds that block's first samples, moved onto the first block's origin.  The sums are
    thus of the window's own scale, whatever the length of the curve or the size of its strain
    (running sums over the whole curve are not: at 1 M samples the sum of x² reaches ~800 while a
    10-sample window's spread of x is ~2e-13, below double precision, and thousands of windows got an
    RMS of exactly 0).  The RMS is infinite for a window whose x never changes, whose spread of x is
    not above its sums' worst-case rounding (8 L eps times their scale), or whose RMS spread of x is
    within ``_RESOLVE`` of the strain's size: no line is known there."""
    S, cx, cy, n, moves, xmax = sums
    nb, B = S.shape[1], S.shape[2] - 1
    w, K = n - L + 1, B - L + 1                        # windows; starts in a block whose window stays in it
    slope, rms = np.empty(w), np.empty(w)
    floor = L * (_RESOLVE * xmax) ** 2
    per = max(1, _CHUNK // B)                          # a step's arrays stay in the cache:
    steps = ([(b, min(nb, b + per), 0, B) for b in range(0, nb, per)] if B <= _CHUNK else   # whole blocks
             [(b, b + 1, c, min(B, c + _CHUNK)) for b in range(nb) for c in range(0, B, _CHUNK)])  # or parts
    for b0, b1, c0, c1 in steps:                       # blocks b0..b1-1, starts c0..c1-1 in them
        a0, a1 = b0 * B + c0, min(w, (b1 - 1) * B + c1)
        if a0 >= w:
            break
        Q = np.empty((5, b1 - b0, c1 - c0))            # the windows' sums of dx, dy, dx², dx·dy, dy²
        Z = np.empty((b1 - b0, c1 - c0))               # the scale of the running sums of dx² behind each
        kw = max(0, min(c1, K) - c0)                   # windows inside their block
        if kw:
            np.subtract(S[:, b0:b1, c0 + L:c0 + kw + L], S[:, b0:b1, c0:c0 + kw], out=Q[:, :, :kw])
            Z[:, :kw] = S[2, b0:b1, c0 + L:c0 + kw + L]
        if kw < c1 - c0:                               # windows reaching h samples into the next block
            r0, m = c0 + kw, min(b1, nb - 1) - b0      # (m: the blocks that have a next one)
            T = S[:, b0:b0 + m, B:] - S[:, b0:b0 + m, r0:c1]
            H = S[:, b0 + 1:b0 + m + 1, r0 + L - B:c1 + L - B]
            h = np.arange(r0 + L - B, c1 + L - B, dtype=np.float64)
            ex = (cx[b0 + 1:b0 + m + 1] - cx[b0:b0 + m])[:, None]   # the next block's origin in this one's
            ey = (cy[b0 + 1:b0 + m + 1] - cy[b0:b0 + m])[:, None]
            q = Q[:, :m, kw:]
            q[0] = T[0] + H[0] + h * ex
            q[1] = T[1] + H[1] + h * ey
            q[2] = T[2] + H[2] + ex * (2.0 * H[0] + h * ex)
            q[3] = T[3] + H[3] + ex * (H[1] + h * ey) + ey * H[0]
            q[4] = T[4] + H[4] + ey * (2.0 * H[1] + h * ey)
            Z[:m, kw:] = S[2, b0:b0 + m, B:] + H[2] + h * ex * ex
            Q[:, m:, kw:] = 0.0                        # the curve's last block: past its end
            Z[m:, kw:] = 0.0
        sx, sy, sxx, sxy, syy = Q.reshape(5, -1)[:, :a1 - a0]
        u = sx / L
        vx = sxx - sx * u                              # L times the variance of x, the covariance, of y
        cxy = sxy - sy * u
        vy = syy - sy * (sy / L)
        ok = vx > np.multiply(Z.reshape(-1)[:a1 - a0], 8.0 * _EPS * L, out=u) + floor
        ok &= moves[a0 + L - 1:a1 + L - 1] != moves[a0:a1]
        k = slope[a0:a1]
        np.divide(cxy, vx, out=k, where=ok)
        k[~ok] = 0.0
        vy -= cxy * k
        np.maximum(vy, 0.0, out=vy)
        vy[~ok] = np.inf
        np.sqrt(np.divide(vy, L, out=vy), out=rms[a0:a1])
    return slope, rms


def noise_estimate(y: np.ndarray) -> float:
    """Standard deviation of white noise on a smooth curve: the MAD of the second differences
    (1.4826 MAD is sigma for Gaussian noise; a second difference has variance 6 sigma²), at least
    half the data's resolution (the smallest step between its values), so a load cell's coarse
    steps, whose second differences are mostly 0, count as the noise they are."""
    d2 = np.diff(y, 2)
    mad = float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0)) if len(d2) >= 3 else 0.0
    steps = np.diff(np.unique(y))
    return max(mad, float(steps.min()) / 2 if len(steps) else 0.0)


def _line(x, y):
    """(slope, intercept, RMS residual, r²) of the least-squares line, x taken about its mean (so a
    large strain offset costs no precision)."""
    x0 = float(x.mean())
    A = np.column_stack([x - x0, np.ones_like(x)])
    (m, b), *_ = np.linalg.lstsq(A, y, rcond=None)
    r = y - (m * (x - x0) + b)
    b -= m * x0
    ss = float(((y - y.mean()) ** 2).sum())
    return float(m), float(b), float(np.sqrt((r * r).mean())), (1.0 - float((r * r).sum()) / ss) if ss > 0 else 1.0


MIN_RISE = 0.05     # the automatic seed window rises at least this part of the stress range before the peak
FLAT = 0.01         # a modulus whose line rises less than this part of the stress range over the test is ~0


def _auto_window(strain, stress, tol, min_points, where) -> tuple[int, int]:
    """The automatic window (first and last sample): the linear elastic region before the peak.

    Only samples up to the maximum stress count (the data after it, falling away or breaking,
    is no elastic region).  The seed is the steepest window of ``min_points`` or more samples
    whose line fits within ``tol`` (RMS) and rises at least ``MIN_RISE`` of the stress range up
    to the peak (so neither slack nor a plateau nor a short noisy stretch); it grows into the
    longest window around it that still fits within ``tol``, found by bisection over the length
    (of the windows of that length the one with the smallest residual wins)."""
    x, y = strain[:int(np.argmax(stress)) + 1], stress[:int(np.argmax(stress)) + 1]
    n = len(x)
    if n < min_points:
        raise UserError(f"{where}: {n} samples up to the maximum load are too few for an automatic fit "
                        f"(need {min_points}); give a window")
    moves, buf = _moves(x), np.empty(5 * (n + 2 * (n // 16 + 1)))   # room for any block size's sums
    need = MIN_RISE * float(y.max() - y.min())
    seed = None                                       # (slope, first sample, length)
    sums = None
    for L in sorted({int(min_points * 1.2 ** k) for k in range(200) if min_points * 1.2 ** k <= n}):
        if sums is None or sums[0].shape[2] - 1 != _block(L, n):
            sums = _block_sums(x, y, _block(L, n), moves, buf)
        slope, rms = _windows(sums, L)
        rise = slope * (x[L - 1:] - x[:n - L + 1])
        score = np.where((rms <= tol) & (rise >= need), slope, -np.inf)
        k = int(np.argmax(score))
        if np.isfinite(score[k]) and (seed is None or score[k] > seed[0]):
            seed = (float(score[k]), k, L)
    if seed is None:
        raise UserError(f"{where}: no {min_points} or more consecutive samples up to the maximum load lie on a "
                        f"line within {tol:.4g} MPa and rise {MIN_RISE:.0%} of the load; give a window or a "
                        "larger --tolerance")
    _check_window(x, y, seed[1], seed[2], seed[0], tol, where, "seed")
    _, s0, lo_len = seed
    s1 = s0 + lo_len - 1
    found, hi_len = (s0, lo_len), n
    while lo_len < hi_len:                            # the longest window holding the seed that fits
        mid = (lo_len + hi_len + 1) // 2
        first, last = max(0, s1 - mid + 1), min(s0, n - mid)      # starts of windows that hold the seed
        sl = slice(first, last + mid)
        rms = _windows(_block_sums(x[sl], y[sl], _block(mid, last + mid - first), moves[sl], buf), mid)[1]
        k = int(np.argmin(rms))
        if rms[k] <= tol:
            lo_len, found = mid, (first + k, mid)
        else:
            hi_len = mid - 1
    _check_window(x, y, found[0], found[1], None, tol, where, "window")
    return found[0], found[0] + found[1] - 1


def _check_window(x, y, a, L, slope, tol, where, what):
    """Refuse (UserError) an automatic window whose direct least-squares line does not bear out
    :func:`_windows`: a residual over ``tol`` or (given) another slope.  Nothing is stored then."""
    m, _, rms, _ = _line(x[a:a + L], y[a:a + L])
    span = float(y.max() - y.min())
    if rms > 1.01 * tol + 1e-9 * span or (slope is not None and abs(m - slope) > 1e-3 * max(abs(m), abs(slope))):
        raise UserError(f"{where}: the automatic {what} (strain {x[a]:.6g}..{x[a + L - 1]:.6g}, {L} samples) does "
                        f"not hold on a direct fit ({m:.6g} MPa, RMS {rms:.4g} MPa against {tol:.4g}): the strain "
                        "steps there are below the precision of the sums; give a window")


def fit_modulus(curve: Curve, gauge_mm: float, area_mm2: float, *, strain_window=None, ext_window=None,
                tolerance: float | None = None, min_points: int = 10) -> Fit:
    """Young's modulus (MPa) of a test: the slope of a least-squares line, stress on strain (the
    strain column where the export has one, :func:`strain_source`).

    ``strain_window`` (lo, hi, mm/mm) or ``ext_window`` (lo, hi, mm) fit a line on that window
    (seed 003 §5.4, Fig. 11, fits 0 to 0.5 mm; ``(0.0005, 0.0025)`` is ISO 527-1's strain interval).
    Otherwise the window is the linear elastic region (:func:`_auto_window`) with ``tolerance``
    the RMS residual allowed (MPa; default 1.1 x :func:`noise_estimate`, at least 1e-4 of the
    stress range).  A curve whose strain never changes, a window of one strain, a modulus that is
    not positive and one that is ~0 (its line rising less than ``FLAT`` of the stress range over
    the test: slack, a plateau, the data after a break) are refused (UserError).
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
        if len(strain) < min_points:
            raise UserError(f"{where}: {len(strain)} samples are too few for an automatic fit (need {min_points})")
        rng = float(stress.max() - stress.min()) or 1.0
        tol = tolerance if tolerance is not None else max(1.1 * noise_estimate(stress), 1e-4 * rng)
        # the window is sought on the load's magnitude, so a load of the wrong sign gets the message below
        flip = stress[int(np.argmax(np.abs(stress)))] < 0
        i0, i1 = _auto_window(strain, -stress if flip else stress, tol, min_points, where)
        sl = slice(i0, i1 + 1)
        m, b, rms, r2 = _line(strain[sl], stress[sl])
        method = "auto"
    window = f"strain {strain[i0]:.4g}..{strain[i1]:.4g}"
    rise, span = abs(m) * float(np.ptp(strain)), float(np.ptp(stress))
    if rise <= FLAT * span:
        raise UserError(f"{where}: the fitted modulus {m:.4g} MPa is ~0 (its line would rise "
                        f"{rise / span if span else 0.0:.2%} of the stress range over the test): the "
                        f"window ({window}) is flat (slack, a plateau, or after the break); give a window on the "
                        "linear region")
    if not m > 0:
        raise UserError(f"{where}: the fitted modulus is {m:.6g} MPa, not positive: the load does not grow with "
                        f"the extension over the window ({window}); check the "
                        "signs of the columns (a compression test has load and travel both falling)")
    return Fit(modulus_mpa=m, intercept_mpa=b, method=method,
               strain_lo=float(strain[i0]), strain_hi=float(strain[i1]),
               ext_lo=float(ext[i0]) if ext is not None else None,
               ext_hi=float(ext[i1]) if ext is not None else None,
               n_points=i1 - i0 + 1, r2=r2, rms_mpa=rms, tolerance_mpa=tol, i0=i0, i1=i1)


# --------------------------------------------------------------------------
# series

def group_stats(values) -> tuple[float, float, int]:
    """(mean, sample standard deviation, count) of repeat tests; NaN where undefined (the mean of
    none, the spread of fewer than two)."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    mean = float(v.mean()) if len(v) else float("nan")
    return mean, float(v.std(ddof=1)) if len(v) > 1 else float("nan"), len(v)


def relative_ratios(values) -> list[float | None]:
    """Each value over the mean of all values (seed 000 Fig. 23, seed 002 Fig. 16); None stays None."""
    v = [x for x in values if x is not None]
    if not v:
        return [None for _ in values]
    mean = sum(v) / len(v)
    return [None if x is None else x / mean for x in values]
