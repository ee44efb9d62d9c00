"""A streaming reader of G-code motion: one :class:`Move` per motion command, in machine coordinates.

Shared by the print-time estimator (``estimate.py``, through :func:`read_move_batches`, which hands
the runs of plain G0/G1 lines over as numpy arrays), the G-code preview (``gcodeview.py``) and the
post-processor. It applies the modal state the way Marlin 2 documents it
(https://marlinfw.org/meta/gcode/):

- ``G90``/``G91`` absolute/relative positioning; they set the extruder's mode too, and ``M82``/``M83``
  set it alone: whichever of the four came last decides E (Marlin's ``axis_relative`` bits).
- ``G92`` declares the position of the named axes without moving: X/Y/Z become offsets between
  G-code and machine coordinates (Marlin's workspace offsets), E restarts its count.
- ``G20``/``G21`` inches/millimetres, for coordinates, arc offsets and F.
- ``G0``/``G1`` lines, ``G2``/``G3`` arcs (clockwise/counter-clockwise in the XY plane, centre from
  ``I``/``J`` offsets or from a radius ``R``, negative for the arc over 180°; start = end is a full circle;
  Z moves along as a helix), ``G4`` dwell (``P`` ms or ``S`` s, S winning), ``G28`` homing (the named
  axes, or all, go to 0 and lose their G92 offset), ``G10``/``G11`` firmware retract/recover (a ``G10``
  with a P, R or L word is RepRapFirmware's tool temperatures or offsets, ``G10 S200 P0``, or
  LinuxCNC's offsets, and is read past: Marlin's G10 takes S alone).
- ``F`` sticks (also alone on a line) and starts as Marlin's 1500 mm/min; ``T<n>`` tool changes are
  read past; ``N<n>`` line numbers and ``*<checksum>`` are stripped, comments after ``;`` and in
  ``( )`` ignored.

Comments carry the slicer's markers: ``;LAYER:<n>`` (Cura, foamslicer) sets the layer index, each
``;LAYER_CHANGE`` (PrusaSlicer, Orca) adds one when a file has no ``;LAYER:``; ``;TYPE:<name>`` names
the feature and ``;WIDTH:<mm>`` the extrusion width. :data:`FEATURE_CLASSES` sorts those names into
a few kinds.

E in a :class:`Move` is the filament fed since the file began (retracts subtract), whatever the
extruder mode and however often G92 restarts its count.

A word that is no number (``Xnan``, ``E-inf``, ``X1e309``: past a float) is read past, as a bare
letter is. A number no printer takes, which only a damaged file holds, raises
:class:`GcodeNumberError` (a UserError: ``line N: 'text': what it asks for``, which a caller that
knows the file prefixes with its path): a position beyond :data:`MAX_MM` (100 m, in machine
coordinates), an arc centre offset or radius beyond it, a move feeding more than :data:`MAX_FEED_MM`
of filament, a dwell over a day, a feedrate under :data:`MIN_FEEDRATE`. Both readers refuse the
same line.

A line of more than :data:`MAX_LINE` characters (1 MiB; Marlin's ``MAX_CMD_SIZE`` is 96 bytes, a
slicer's longest lines a few hundred) is no G-code a printer runs: where its command (the text
before a ``;``) is that long, both readers refuse it (:class:`GcodeLineTooLong`, naming the line and
its length) rather than hold it in arrays of several bytes a character; where a ``;`` comes first,
the line is read as its first MAX_LINE characters (the rest is comment, which no printer reads: a
thumbnail written on one line).
"""

from __future__ import annotations

import math
import re
from bisect import bisect_right
from collections.abc import Iterable, Iterator
from itertools import islice
from typing import NamedTuple

import numpy as np

from .errors import UserError

__all__ = [
    "FEATURE_CLASSES",
    "MAX_LINE",
    "BatchReader",
    "Command",
    "GcodeLineTooLong",
    "GcodeNumberError",
    "Move",
    "MoveBatch",
    "arc_geometry",
    "feature_class",
    "flatten_arc",
    "layer_number",
    "read_move_batches",
    "read_moves",
]

INCH = 25.4
START_FEEDRATE = 1500.0      # mm/min: Marlin's feedrate_mm_s before any F (motion.cpp, MMM_TO_MMS(1500))
# Numbers no printer takes, which only a damaged file holds (``G1 X1e30``, ``G1 E1e300``, ``G4 P1e20``):
# refused (GcodeNumberError), where they would overflow the planner's arithmetic, lose the filament
# count's precision (E 1e300 + 0.2 is 1e300: no later move would extrude) or print estimates of a
# hundred digits. A position or arc centre offset beyond 100 m (the arcs are cut into 1 mm chords, so
# this also bounds an arc's chords: 630,000 for a full turn), a move feeding or retracting more
# than 10 km of filament, a dwell of more than a day, a feedrate of less than 0.001 mm/min.
MAX_MM = 1e5                 # mm from the origin, machine coordinates (G92 offsets counted), and I/J/R
MAX_FEED_MM = 1e7            # mm of filament in one move
MAX_DWELL_S = 86400.0        # s
MIN_FEEDRATE = 1e-3          # mm/min
_NEAR = MAX_MM * MAX_MM      # a move whose X² + Y² + Z² + dE² is at most this is within them all
MAX_LINE = 1 << 20           # characters in a line (its newline not counted): see the module's docstring


class GcodeNumberError(UserError):
    """A number no printer takes (beyond :data:`MAX_MM`, ...): ``line N: 'text': why``, one line; a
    caller that knows the file puts its name before it (``with_path``)."""

    def __init__(self, line: int, text: str, why: str):
        text = " ".join(text.split())
        super().__init__(f"line {line}: '{text[:60]}{'...' if len(text) > 60 else ''}': {why}")
        self.line, self.text, self.why = line, text, why

    def with_path(self, path) -> UserError:
        return UserError(f"{path}, {self}")


class GcodeLineTooLong(GcodeNumberError):
    """A line whose command (the text before any ``;``) is longer than :data:`MAX_LINE` characters:
    ``line N: 'its start...': its length``, one line (a GcodeNumberError, so that callers name the
    file alike)."""

    def __init__(self, line: int, raw: str):
        size = len(raw) - raw.endswith("\n")
        super().__init__(line, raw[:80], f"a line of {size} characters, its command (the text before any ';') "
                                         f"more than {MAX_LINE}: no G-code command is that long (a line for "
                                         "Marlin holds at most 95 bytes); is the file damaged?")


def _long_line(no: int, raw: str) -> str:
    """Line ``no`` (``raw``, with its newline or not) as the readers take it when it is longer than
    MAX_LINE characters: its first MAX_LINE where its command (the text before a ``;``) is no
    longer (the rest is comment; the newline kept; a ``;`` right after a command of MAX_LINE kept
    too), or it as it is when only the newline makes it so long; else GcodeLineTooLong."""
    nl = "\n" if raw.endswith("\n") else ""
    if len(raw) - len(nl) <= MAX_LINE:
        return raw
    semi = raw.find(";", 0, MAX_LINE + 1)
    if semi < 0:
        raise GcodeLineTooLong(no, raw)
    return raw[:max(MAX_LINE, semi + 1)] + nl


def _too_far(what: str, value: float) -> str:
    return f"{what} {value:g} mm is beyond any printer (at most {MAX_MM:g} mm); is the file damaged?"


def _check_move(line: int, text: str, x: float, y: float, z: float, de: float, ci: float = 0.0,
                cj: float = 0.0) -> None:
    """Refuse a move whose end, arc centre offset or filament fed lies past the limits above."""
    for name, v in (("X", x), ("Y", y), ("Z", z)):
        if not -MAX_MM <= v <= MAX_MM:
            raise GcodeNumberError(line, text, _too_far(name, v))
    for name, v in (("I", ci), ("J", cj)):
        if not -MAX_MM <= v <= MAX_MM:
            raise GcodeNumberError(line, text, _too_far(f"the arc's centre offset {name}", v))
    if not -MAX_FEED_MM <= de <= MAX_FEED_MM:
        raise GcodeNumberError(line, text, f"it feeds {de:g} mm of filament in one move, more than any print "
                                           f"({MAX_FEED_MM:g} mm); is the file damaged?")


def _check_feedrate(line: int, text: str, f: float) -> None:
    if f < MIN_FEEDRATE:
        raise GcodeNumberError(line, text, f"a feedrate of {f:g} mm/min is slower than any printer moves "
                                           f"(at least {MIN_FEEDRATE:g} mm/min); is the file damaged?")


class Move(NamedTuple):
    """One motion command, start and end in machine coordinates, E the filament fed since the start.

    ``kind`` is ``G0``, ``G1``, ``G2``, ``G3``, ``G28``, ``G4`` (a dwell of ``dwell`` seconds, start =
    end) or ``G10``/``G11`` (firmware retract/recover, start = end). ``i``, ``j``: the arc centre's
    offset from the start (G2/G3). ``width``: the last ``;WIDTH:`` (mm, 0 when none). ``f``: feedrate
    in mm/min.

    A NamedTuple (immutable, fields by name) rather than a frozen dataclass: building one costs a
    sixth of a frozen dataclass's ``__init__``, which matters at hundreds of thousands a second.
    """
    line: int
    x0: float
    y0: float
    z0: float
    e0: float
    x: float
    y: float
    z: float
    e: float
    f: float
    kind: str
    layer: int
    feature: str
    dwell: float = 0.0
    width: float = 0.0
    i: float = 0.0
    j: float = 0.0

    @property
    def is_arc(self) -> bool:
        return self.kind == "G2" or self.kind == "G3"

    @property
    def length(self) -> float:
        """Path length in mm: XYZ distance of a line, helical length of an arc (Marlin's mm_of_travel)."""
        if self.is_arc:
            return arc_geometry(self)[3]
        return math.sqrt((self.x - self.x0) ** 2 + (self.y - self.y0) ** 2 + (self.z - self.z0) ** 2)


class Command(NamedTuple):
    """A non-motion command asked for by ``read_moves(..., commands=...)``: ``M204`` with its words.

    ``params`` maps each letter to its value as written (G20 does not convert it), or to None for a
    bare letter.
    """
    line: int
    code: str
    params: dict


def arc_geometry(m: Move) -> tuple[float, float, float, float]:
    """``(radius, start angle, signed swept angle, length)`` of a G2/G3 move (angles in radians).

    Counter-clockwise (G3) sweeps are positive. Start = end is a full turn. The length is the helix's:
    ``hypot(radius * sweep, dz)``.
    """
    cx, cy = m.x0 + m.i, m.y0 + m.j
    r = math.hypot(m.i, m.j)
    a0 = math.atan2(-m.j, -m.i)
    sweep = float(arc_sweeps(-m.i, -m.j, m.x - cx, m.y - cy, m.kind == "G3"))
    return r, a0, sweep, math.hypot(r * sweep, m.z - m.z0)


def arc_sweeps(sx, sy, ex, ey, ccw):
    """Signed swept angles (radians, counter-clockwise positive) of arcs from the radius vectors
    (sx, sy) to (ex, ey), numbers or arrays, as Marlin's ``plan_arc`` measures them: the angle between
    the two vectors, less a turn if the arc is clockwise; an end on the start (within 1e-12 rad: the
    centre's rounding) a full turn either way."""
    raw = np.arctan2(sx * ey - sy * ex, sx * ex + sy * ey)          # (-pi, pi]
    return np.where(ccw, np.where(raw <= 1e-12, raw + 2.0 * math.pi, raw),
                    np.where(raw >= -1e-12, raw - 2.0 * math.pi, raw))


def flatten_arc(m: Move, segments: int) -> list[tuple[float, float, float, float]]:
    """End points ``(x, y, z, e)`` of ``segments`` equal chords along the arc (at least one).

    Z and E advance in proportion to the angle; the last point is the arc's exact end, as Marlin's
    ``plan_arc`` places its segments.
    """
    r, a0, sweep, _ = arc_geometry(m)
    n = max(1, int(segments))
    cx, cy = m.x0 + m.i, m.y0 + m.j
    dz, de = m.z - m.z0, m.e - m.e0
    pts = []
    for k in range(1, n):
        t = k / n
        a = a0 + sweep * t
        pts.append((cx + r * math.cos(a), cy + r * math.sin(a), m.z0 + dz * t, m.e0 + de * t))
    pts.append((m.x, m.y, m.z, m.e))
    return pts


# Feature names of foamslicer and Cura (upper case), PrusaSlicer and Orca, sorted into kinds.
FEATURE_CLASSES = {
    "outer wall": ("WALL-OUTER", "External perimeter", "Overhang perimeter", "Outer wall", "Overhang wall",
                   "OVERHANG"),
    "inner wall": ("WALL-INNER", "Perimeter", "Inner wall"),
    "infill": ("FILL", "Internal infill", "Sparse infill"),
    "solid infill": ("Solid infill", "Internal solid infill", "Gap fill", "Gap infill", "GAP-FILL"),
    "bridge": ("BRIDGE", "Bridge infill", "Bridge", "Internal bridge"),
    "top/bottom": ("SKIN", "Top solid infill", "Top surface", "Bottom surface"),
    "skirt/brim": ("SKIRT", "Skirt/Brim", "Skirt", "Brim"),
    "support": ("SUPPORT", "SUPPORT-INTERFACE", "Support material", "Support material interface", "Support",
                "Support interface", "Support transition"),
    "foam": ("FOAM",),
}
_CLASS_OF = {name.lower(): kind for kind, names in FEATURE_CLASSES.items() for name in names}


def feature_class(feature: str) -> str:
    """The kind (a key of :data:`FEATURE_CLASSES`, or ``"other"``) of a ``;TYPE:`` name, any case."""
    return _CLASS_OF.get(feature.strip().lower(), "other")


_PAREN = re.compile(r"\([^)]*\)")
_WORD = re.compile(r"([A-Z])\s*([-+]?(?:\d+\.?\d*|\.\d+))?")
_CODE = re.compile(r"([GMT])0*(\d+(?:\.\d+)?)$")
_LINENO = re.compile(r"N\d+\s*")
_SIMPLE = frozenset(("G4", "G10", "G11", "G20", "G21", "G28", "G90", "G91", "G92", "M82", "M83"))
_MOTION = {"G0": "G0", "G1": "G1", "G00": "G0", "G01": "G1", "G2": "G2", "G3": "G3", "G02": "G2", "G03": "G3"}


def _tokens(s: str) -> tuple[str, list[str]]:
    """The slow, general split of an upper-case command into its code and words (``"X10"``, or ``"X"``
    for a bare letter), for words written without spaces (``G1X10Y5``) and a lone ``F3000``."""
    words = [k + v for k, v in _WORD.findall(s)]
    if not words or words[0][0] not in "GMT":
        return "F" if words and words[0][0] == "F" else "", words
    m = _CODE.match(words[0])
    return (m.group(1) + m.group(2) if m else words[0]), words[1:]


class _State:
    """What :func:`read_moves` carries from line to line (its modal state), for a reader that hands it
    some of the lines (:func:`read_move_batches`)."""
    __slots__ = ("absolute", "e", "e_axis", "e_rel", "f", "feature", "layer", "layer_marks", "line", "ox",
                 "oy", "oz", "unit", "width", "x", "y", "z")

    def __init__(self):
        self.x = self.y = self.z = 0.0      # machine position (Marlin starts at 0 without homing)
        self.ox = self.oy = self.oz = 0.0   # G92 offsets: machine = G-code coordinate + offset
        self.e_axis = 0.0                   # the E the G-code counts (G92 resets it)
        self.e = 0.0                        # filament fed since the start
        self.f = START_FEEDRATE
        self.absolute, self.e_rel, self.unit = True, False, 1.0
        self.layer = -1
        self.layer_marks = False            # seen a ;LAYER:n, so ;LAYER_CHANGE is not counted
        self.feature, self.width = "", 0.0
        self.line = 0                       # lines read


def layer_number(c: str) -> int | None:
    """The layer that a ``;LAYER:n`` comment marks (``c``: its text after ``;``; Cura numbers a raft's
    below 0), or None for any other comment."""
    if not c.startswith("LAYER:"):
        return None
    try:
        return int(c[6:])
    except ValueError:
        return None


def _comment(c: str, layer: int, layer_marks: bool, feature: str, width: float) -> tuple[int, bool, str, float]:
    """The markers after a comment line whose text after ``;`` is ``c``."""
    if c.startswith("TYPE:"):
        feature = c[5:].strip()
    elif c.startswith("WIDTH:"):
        try:
            width = float(c[6:])
        except ValueError:
            pass
    elif c.startswith("LAYER:"):
        n = layer_number(c)
        if n is not None:
            layer, layer_marks = n, True
    elif c.startswith("LAYER_CHANGE") and not layer_marks:
        layer += 1
    return layer, layer_marks, feature, width


def read_moves(lines: Iterable[str], commands: Iterable[str] = (), state: _State | None = None
               ) -> Iterator[Move | Command]:
    """Yield a :class:`Move` per motion command of ``lines`` (text lines of a G-code file).

    ``commands``: codes (``"M204"``, ...) also yielded, as :class:`Command`, where they stand.
    ``state``: start from it, and leave the state at the end in it, once the lines are all read.
    """
    wanted = frozenset(commands)
    st = _State() if state is None else state
    x, y, z, ox, oy, oz = st.x, st.y, st.z, st.ox, st.oy, st.oz
    e_axis, e, f, absolute, e_rel, unit = st.e_axis, st.e, st.f, st.absolute, st.e_rel, st.unit
    layer, layer_marks, feature, width = st.layer, st.layer_marks, st.feature, st.width
    no = st.line
    for no, raw in enumerate(lines, start=st.line + 1):
        if len(raw) > MAX_LINE:
            raw = _long_line(no, raw)
        semi = raw.find(";")
        if semi >= 0:
            if semi == 0 or not raw[:semi].strip():
                layer, layer_marks, feature, width = _comment(raw[semi + 1:], layer, layer_marks, feature, width)
                continue
            raw = raw[:semi]
        s = raw.strip()
        if not s:
            continue
        s = s.upper()
        if "(" in s:
            s = _PAREN.sub(" ", s).strip()
            if not s:
                continue
        if s[0] == "N":
            if "*" in s:
                s = s[:s.index("*")]
            m = _LINENO.match(s)
            if m:
                s = s[m.end():].rstrip()
                if not s:
                    continue
        args = s.split()
        code = args.pop(0)
        kind = _MOTION.get(code)
        if kind is None and code not in _SIMPLE:
            m = _CODE.match(code)
            if m:
                code = m.group(1) + m.group(2)
            else:                                        # "G1X10Y5", "F3000", ...
                code, args = _tokens(s)
            kind = _MOTION.get(code)

        if kind == "G1" or kind == "G0":
            for _ in (0, 1, 2):                         # the quick split, else the careful one
                nx, ny, nz, de = x, y, z, 0.0
                try:
                    for w in args:
                        k = w[0]
                        if k == "X":
                            nx = float(w[1:]) * unit + ox if absolute else nx + float(w[1:]) * unit
                        elif k == "Y":
                            ny = float(w[1:]) * unit + oy if absolute else ny + float(w[1:]) * unit
                        elif k == "Z":
                            nz = float(w[1:]) * unit + oz if absolute else nz + float(w[1:]) * unit
                        elif k == "E":
                            de = float(w[1:]) * unit if e_rel else float(w[1:]) * unit - e_axis
                        elif k == "F":
                            v = float(w[1:])
                            if 0.0 < v < math.inf:      # Marlin takes F > 0 only
                                f = v * unit
                                if f < MIN_FEEDRATE:
                                    _check_feedrate(no, raw, f)
                except ValueError:                       # glued or bare words; bare letters left out
                    args = [w for w in _tokens(s)[1] if len(w) > 1]
                    continue
                if nx * nx + ny * ny + nz * nz + de * de <= _NEAR:     # all finite and within the limits
                    break
                if math.isfinite(nx + ny + nz + de):
                    _check_move(no, raw, nx, ny, nz, de)            # refused if past a limit
                    break
                args = [w for w in args if _finite(w[1:])]   # NAN, INF, 1E400: left out as no number
            if nx == x and ny == y and nz == z and de == 0.0:
                continue
            e_axis += de
            yield Move(no, x, y, z, e, nx, ny, nz, e + de, f, kind, layer, feature, 0.0, width)
            x, y, z, e = nx, ny, nz, e + de
            continue

        p = {}
        for w in args:
            p[w[0]] = float(w[1:]) if len(w) > 1 and _finite(w[1:]) else None
        if kind is not None:                             # G2 / G3
            nx = x if p.get("X") is None else (p["X"] * unit + ox if absolute else x + p["X"] * unit)
            ny = y if p.get("Y") is None else (p["Y"] * unit + oy if absolute else y + p["Y"] * unit)
            nz = z if p.get("Z") is None else (p["Z"] * unit + oz if absolute else z + p["Z"] * unit)
            de = 0.0
            if p.get("E") is not None:
                de = p["E"] * unit if e_rel else p["E"] * unit - e_axis
            if (p.get("F") or 0.0) > 0.0:
                f = p["F"] * unit
                _check_feedrate(no, raw, f)
            if p.get("R") is not None and not abs(p["R"] * unit) <= MAX_MM:
                raise GcodeNumberError(no, raw.strip(), _too_far("the arc's radius R", p["R"] * unit))
            ci, cj = _arc_centre(x, y, nx, ny, kind, p, unit)
            _check_move(no, raw.strip(), nx, ny, nz, de, ci, cj)
            if ci == 0.0 and cj == 0.0:                  # no centre: Marlin refuses the arc
                continue
            e_axis += de
            yield Move(no, x, y, z, e, nx, ny, nz, e + de, f, kind, layer, feature, 0.0, width, ci, cj)
            x, y, z, e = nx, ny, nz, e + de
        elif code == "G4":
            secs = p["S"] if p.get("S") is not None else (p["P"] / 1000.0 if p.get("P") is not None else 0.0)
            if secs > MAX_DWELL_S:
                raise GcodeNumberError(no, raw.strip(), f"a dwell of {secs:g} s is more than a day "
                                                        f"({MAX_DWELL_S:g} s); is the file damaged?")
            yield Move(no, x, y, z, e, x, y, z, e, f, "G4", layer, feature, max(0.0, secs), width)
        elif code == "G28":
            axes = [a for a in "XYZ" if a in p] or list("XYZ")
            nx, ny, nz = (0.0 if "X" in axes else x), (0.0 if "Y" in axes else y), (0.0 if "Z" in axes else z)
            ox, oy, oz = (0.0 if "X" in axes else ox), (0.0 if "Y" in axes else oy), (0.0 if "Z" in axes else oz)
            yield Move(no, x, y, z, e, nx, ny, nz, e, f, "G28", layer, feature, 0.0, width)
            x, y, z = nx, ny, nz
        elif code == "G92":
            named = {a: v for a, v in p.items() if a in "XYZE" and v is not None}
            for a in "XYZ":
                if a in named and not abs(named[a] * unit) <= MAX_MM:
                    raise GcodeNumberError(no, raw.strip(), _too_far(f"the position {a}", named[a] * unit))
            if "X" in named:
                ox = x - named["X"] * unit
            if "Y" in named:
                oy = y - named["Y"] * unit
            if "Z" in named:
                oz = z - named["Z"] * unit
            if "E" in named:
                e_axis = named["E"] * unit
        elif code == "G90":
            absolute, e_rel = True, False
        elif code == "G91":
            absolute, e_rel = False, True
        elif code == "M82":
            e_rel = False
        elif code == "M83":
            e_rel = True
        elif code == "G20":
            unit = INCH
        elif code == "G21":
            unit = 1.0
        elif code == "G11" or code == "G10" and not ("P" in p or "R" in p or "L" in p):
            yield Move(no, x, y, z, e, x, y, z, e, f, code, layer, feature, 0.0, width)
        elif code == "F":
            if (p.get("F") or 0.0) > 0.0:
                f = p["F"] * unit
                _check_feedrate(no, raw.strip(), f)
        elif code in wanted:
            yield Command(no, code, p)
    if state is not None:
        state.x, state.y, state.z, state.ox, state.oy, state.oz = x, y, z, ox, oy, oz
        state.e_axis, state.e, state.f, state.absolute, state.e_rel, state.unit = e_axis, e, f, absolute, e_rel, unit
        state.layer, state.layer_marks, state.feature, state.width, state.line = layer, layer_marks, feature, width, no


def _finite(text: str) -> bool:
    """Whether a word's text is a finite number (not NAN, INF or beyond a float's range)."""
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def _arc_centre(x, y, nx, ny, kind, p, unit) -> tuple[float, float]:
    """The centre's offset from the start: I/J as given, or from R (Marlin's G2/G3 ``R`` form: the
    centre on the chord's perpendicular bisector, right of the chord for a clockwise arc of R > 0)."""
    if p.get("I") is not None or p.get("J") is not None:
        return (p.get("I") or 0.0) * unit, (p.get("J") or 0.0) * unit
    r = (p.get("R") or 0.0) * unit
    if r == 0.0 or (nx == x and ny == y):
        return 0.0, 0.0
    hx, hy = (nx - x) / 2.0, (ny - y) / 2.0
    half = math.hypot(hx, hy)
    h2 = (r - half) * (r + half)
    h = math.sqrt(h2) if h2 > 0 else 0.0
    side = -1.0 if (kind == "G2") != (r < 0) else 1.0
    return hx - hy / half * side * h, hy + hx / half * side * h


# ------------------------------------------------------------------ G0/G1 lines in bulk

class MoveBatch(NamedTuple):
    """Consecutive G0/G1 moves and G2/G3 arcs from :func:`read_move_batches`, one array element per
    move: the end points ``x``, ``y``, ``z`` (machine coordinates) and ``e`` (filament fed since the
    start), the feedrate ``f`` (mm/min), the ``layer`` and the ``feature`` (indices into ``features``,
    the reader's list of ``;TYPE:`` names, which grows as it reads). Each move starts where the one
    before it ended, in this batch or before it (the first at ``start``: x, y, z, e). ``arc`` is None
    when all are straight; else per move 0 (straight), 2 (G2) or 3 (G3), and ``i``, ``j`` the arcs'
    centre offsets from their starts (mm)."""
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    e: np.ndarray
    f: np.ndarray
    layer: np.ndarray
    feature: np.ndarray
    features: list
    start: tuple = (0.0, 0.0, 0.0, 0.0)
    arc: np.ndarray | None = None
    i: np.ndarray | None = None
    j: np.ndarray | None = None


def read_move_batches(lines: Iterable[str], commands: Iterable[str] = (), chunk: int = 16384
                      ) -> Iterator[MoveBatch | Move | Command]:
    """What :func:`read_moves` yields, the same moves to the bit, with those of plain lines gathered
    into :class:`MoveBatch` arrays.

    A plain line is ``G0``/``G1`` at its start, then upper-case words, X/Y/Z/E/F (each at most once)
    with numbers as slicers write them (a sign, at most 7 digits, a point, at most 7 decimals), and
    no comment; or ``G2``/``G3`` the same way with words X/Y/Z/E/F/I/J alone, I or J not both zero.
    ``chunk`` lines at a time, numpy reads the plain lines; a Python loop reads comment lines (the
    markers), M- and T-codes not in ``commands`` (which do nothing), ``G92 E<v>`` (which only
    restarts E); the rest, rare in a slicer's file, goes through :func:`read_moves` where it stands.
    """
    yield from BatchReader(commands, chunk).read(lines)


class BatchReader:
    """:func:`read_move_batches` a part of the file at a time: ``read(lines)`` for each part in turn
    yields what read_move_batches would yield for them all (the state carries from part to part;
    each part ends at the end of a line)."""

    def __init__(self, commands: Iterable[str] = (), chunk: int = 16384):
        self.wanted, self.chunk = frozenset(commands), chunk
        self.st = _State()
        self.names: list[str] = []
        self.ids: dict[str, int] = {}

    def read(self, lines: Iterable[str]) -> Iterator[MoveBatch | Move | Command]:
        it = iter(lines)
        while block := list(islice(it, self.chunk)):
            yield from _read_chunk(block, self.wanted, self.st, self.names, self.ids)

    def read_text(self, text: str, known=(), marks=None, first_mark: int = 0) -> Iterator[MoveBatch | Move | Command]:
        """:meth:`read` of the lines of ``text`` as a file opened in text mode gives them (universal
        newlines), in blocks of ``chunk`` lines, without cutting it into a string a line (a slicer's
        own output, estimated as it is written: 370 000 lines on a 40 mm cube).

        ``known``: runs of plain lines of text whose words the caller has, as it wrote them, not to be
        read again: (first character, end character, words (7, lines): X Y Z E F I J, NaN where not
        given) of each, in order, whole lines; a block is then cut after a run rather than in it.
        The same moves as text alone gives, where the words are the lines' own (ASCII text only:
        otherwise the runs are read).

        ``marks`` (None: the text's own layer lines count): the layers come from these instead, the
        character offsets of line starts, in order, where layer ``first_mark``, ``first_mark + 1``,
        ... begins; a line before the first is in the layer the last text left off in.  The moves
        are those of the text with a ``;LAYER:<n>`` line put in at each mark and its own ``;LAYER:``
        and ``;LAYER_CHANGE`` lines taken out (``slicejob``'s M73 marks: the estimate's layers are
        the times between them), but for their line numbers, the lines put in not counted."""
        given = text
        if "\r" in text:
            text = text.replace("\r\n", "\n").replace("\r", "\n")
            known = ()
        data = text.encode("utf-8", "surrogatepass")
        if len(data) != len(text):              # characters are not bytes
            known = ()
        nl = np.flatnonzero(np.frombuffer(data, np.uint8) == 10)
        last = len(data) - (int(nl.max(initial=-1)) + 1)          # the bytes of a line after the last newline
        if last > MAX_LINE or (len(nl) and np.diff(nl, prepend=-1).max() > MAX_LINE + 1):
            # a line longer than any G-code (in bytes: at least its characters): refused, or cut (_long_line)
            text = "\n".join(_long_line(self.st.line + k + 1, raw) for k, raw in enumerate(text.split("\n")))
            data = text.encode("utf-8", "surrogatepass")
            nl = np.flatnonzero(np.frombuffer(data, np.uint8) == 10)
            known = ()
        mark_lines = None
        if marks is not None:                   # the line each starts: newlines before it, where text is bytes
            mark_lines = (np.searchsorted(nl, np.asarray(marks, dtype=np.int64)) if given is text and len(data) == len(text)
                          else _lines_at(given, marks))
        cut = nl[self.chunk - 1::self.chunk] + 1
        if known:
            lo = np.array([k[0] for k in known])
            hi = np.array([k[1] for k in known])
            b8 = np.frombuffer(data, np.uint8)
            if not (lo[0] >= 0 and hi[-1] <= len(data) and (hi > lo).all() and (lo[1:] >= hi[:-1]).all()
                    and (b8[hi - 1] == 10).all() and ((lo == 0) | (b8[np.maximum(lo - 1, 0)] == 10)).all()
                    and (np.searchsorted(nl, hi) - np.searchsorted(nl, lo) == [k[2].shape[1] for k in known]).all()):
                raise ValueError("known runs: not whole lines of the text, in order, a column of words a line")
            r = np.searchsorted(lo, cut, side="right") - 1
            inside = (r >= 0) & (cut > lo[np.maximum(r, 0)]) & (cut < hi[np.maximum(r, 0)])
            cut = np.unique(np.where(inside, hi[np.maximum(r, 0)], cut))
        cuts = [0, *cut.tolist()]
        if cuts[-1] < len(data):
            cuts.append(len(data))
        k = 0
        if mark_lines is not None:
            block_lines = np.searchsorted(nl, cuts)             # each block's first line
            in_block = np.searchsorted(mark_lines, block_lines).tolist()
        for t, (a, z) in enumerate(zip(cuts, cuts[1:])):
            runs = []
            while k < len(known) and known[k][0] < z:
                runs.append((known[k][0] - a + 1, known[k][1] - a + 1, known[k][2]))   # + 1: _framed's newline
                k += 1
            layers = None
            if mark_lines is not None:
                lo, hi = in_block[t], in_block[t + 1]
                layers = (mark_lines[lo:hi] - block_lines[t], first_mark + lo)
            yield from _read_data(_framed(data[a:z]), self.wanted, self.st, self.names, self.ids, runs, layers)


def _lines_at(text: str, offsets) -> np.ndarray:
    """The line (from 0; universal newlines: a line ends at LF, CR LF or a CR alone) that starts at
    each character offset of text (line starts, in order), in any text."""
    c = np.frombuffer(text.encode("utf-32-le", "surrogatepass"), np.uint32)
    breaks = np.flatnonzero((c == 10) | ((c == 13) & (np.r_[c[1:], 0] != 10)))
    return np.searchsorted(breaks, np.asarray(offsets, dtype=np.int64))


def _table(codes, values=None) -> bytes:
    t = bytearray(256)
    for k, c in enumerate(codes):
        t[c] = 1 if values is None else values[k]
    return bytes(t)


_LETTER_INDEX = np.frombuffer(_table(b"XYZEFIJ", b"\x00\x01\x02\x03\x04\x05\x06"), np.uint8).astype(np.intp)
_MARKS = np.frombuffer(_table(b"TWL"), np.bool_)     # the letters that start a marker (;TYPE: ...)
_IS_SEPARATOR = np.frombuffer(_table(b" \t\r"), np.bool_)
# Bytes that make a G0/G1 line not plain: lower case (read_moves upper-cases), comments, control
# characters other than tab and CR (some are whitespace to str.split), anything not ASCII.
_NOT_PLAIN = _table([*range(9), 11, 12, *range(14, 32), *b"();", *range(0x61, 0x7B), *range(0x80, 0x100)])
_PAD = 24


def _read_chunk(block, wanted, st, names, ids):
    """The moves and commands of ``block`` (lines), from state ``st`` (left at the state after it).
    A line longer than MAX_LINE is cut or refused (:func:`_long_line`) before its bytes are read."""
    for cut in (False, True):
        for sep in ("", "\n") if block[0].endswith("\n") else ("\n",):     # lines with their newline, or not
            data = _framed(sep.join(block).encode("utf-8", "surrogatepass"))
            if data.count(b"\n") > len(block):
                break
        if cut or len(data) <= MAX_LINE or max(map(len, block)) <= MAX_LINE:
            break
        block = [_long_line(st.line + k + 1, raw) for k, raw in enumerate(block)]
    return _read_data(data, wanted, st, names, ids)


def _framed(lines: bytes) -> bytes:
    """Encoded lines as :func:`_read_data` takes them: after a newline, the last one ended by one,
    then _PAD zero bytes."""
    return b"".join((b"\n", lines, b"" if lines.endswith(b"\n") else b"\n", bytes(_PAD)))


def _read_data(data: bytes, wanted, st, names, ids, known=(), layers=None):
    """The moves and commands of the lines in ``data`` (a newline, the lines each ending with one, _PAD
    zero bytes), from state ``st`` (left at the state after them).

    ``known``: runs of plain lines whose words the caller has (a slicer's own moves, written from
    those numbers): (first byte, end byte, words (7, lines): X Y Z E F I J, NaN where not given) of
    each, in order, whole lines of data; their bytes are not read again.  ``layers``: (the lines
    where a layer starts, in order, and the first one's number), the layers instead of the lines'
    own markers (``BatchReader.read_text``'s marks)."""
    end = len(data) - _PAD
    b = np.frombuffer(data, np.uint8)
    nl = np.flatnonzero(b[:end] == 10)              # line k runs from nl[k] + 1 to nl[k + 1]
    starts = nl[:-1] + 1
    n_lines = len(starts)
    c1 = b[starts + 1]
    if not known:
        plain, arc, words = _plain_words(data, b, end, nl, starts, c1)
    else:
        first = np.searchsorted(starts, [k[0] for k in known])
        counts = np.array([k[2].shape[1] for k in known])
        run_lines = np.repeat(first - (np.cumsum(counts) - counts), counts) + np.arange(counts.sum())
        rest = np.ones(n_lines, bool)
        rest[run_lines] = False
        rest = np.flatnonzero(rest)
        plain, arc = np.zeros(n_lines, bool), np.zeros(n_lines, bool)
        words = np.full((7, n_lines), np.nan)
        if len(rest):                               # the other lines' bytes alone, read as they are
            cuts = [1, *(v for k in known for v in k[:2]), end]
            sub = _framed(b"".join(data[a:z] for a, z in zip(cuts[::2], cuts[1::2])))
            sb = np.frombuffer(sub, np.uint8)
            s_end = len(sub) - _PAD
            s_nl = np.flatnonzero(sb[:s_end] == 10)
            plain[rest], arc[rest], words[:, rest] = _plain_words(sub, sb, s_end, s_nl, s_nl[:-1] + 1,
                                                                  sb[s_nl[:-1] + 2])
        plain[run_lines] = True
        arc[run_lines] = (c1[run_lines] == 50) | (c1[run_lines] == 51)
        words[:, run_lines] = np.concatenate([k[2] for k in known], axis=1)
    if arc.any():                               # no centre: read_moves skips it (F still counts)
        arc &= plain
        plain[arc & ~(np.abs(words[5]) > 0.0) & ~(np.abs(words[6]) > 0.0)] = False      # 0 or NaN (not given)
        arc &= plain
    fast = np.flatnonzero(plain)
    words = words[:, fast]
    arc_kind = np.where(arc, c1.astype(np.int8) - 48, 0).astype(np.int8)[fast] if arc.any() else None

    # The other lines, in order: markers, E restarts, and lines for read_moves.
    layer, marks, feature, width = st.layer, st.layer_marks, st.feature, st.width
    mark_at, mark_layer, mark_feature = [], [], []
    restarts: list[tuple[int, float]] = []
    slow: list[tuple] = []
    others = np.flatnonzero(~plain)
    c0 = b[starts[others]]
    others = others[(c0 != 10) & ((c0 != 59) | _MARKS[b[starts[others] + 1]])]   # not empty, not a mere comment
    for k, a, z in zip(others.tolist(), starts[others].tolist(), nl[others + 1].tolist()):
        raw = data[a:z].decode("utf-8", "surrogatepass")
        semi = raw.find(";")
        if semi >= 0:
            if semi == 0 or not raw[:semi].strip():
                layer, marks, feature, width = _comment(raw[semi + 1:], layer, marks, feature, width)
                mark_at.append(k)
                mark_layer.append(layer)
                mark_feature.append(feature)
                continue
            code = raw[:semi].strip()
        else:
            code = raw.strip()
        if not code:
            continue
        kind, v = _no_motion(code.upper(), wanted)
        if kind == "restart":
            restarts.append((k, v))
        elif kind != "nothing":
            slow.append((k, raw, layer, marks, feature, width))

    def fid(name):
        if name not in ids:
            ids[name] = len(names)
            names.append(name)
        return ids[name]

    first = np.searchsorted(np.array(mark_at, dtype=np.intp), fast)   # markers before each plain line
    if layers is None:
        fast_layer = np.array([st.layer, *mark_layer])[first]
    else:                           # each line in the layer of the last start at or before it
        starts_at, first_layer = layers
        before = st.layer

        def layer_at(k):
            return np.where(k >= 0, first_layer + k, before)

        fast_layer = layer_at(np.searchsorted(starts_at, fast, side="right") - 1)
        layer = first_layer + len(starts_at) - 1 if len(starts_at) else before
        slow = [(k, raw, int(layer_at(bisect_right(starts_at, k) - 1)), *rest) for k, raw, _, *rest in slow]
    fast_feature = np.array([fid(st.feature), *(fid(f) for f in mark_feature)])[first]

    # Runs of plain lines between the lines read_moves reads.
    line0 = st.line
    a = r = 0
    for k, raw, *markers in [*slow, (n_lines, None)]:
        z = int(np.searchsorted(fast, k))
        r1 = r
        while r1 < len(restarts) and restarts[r1][0] < k:
            r1 += 1
        try:
            batch = _plain_moves(st, words[:, a:z], fast[a:z], restarts[r:r1], fast_layer[a:z],
                                 fast_feature[a:z], names, None if arc_kind is None else arc_kind[a:z])
        except _Refused as bad:                     # the line and its text, for the message
            text = data[starts[bad.k]:nl[bad.k + 1]].decode("utf-8", "replace")
            _check_feedrate(line0 + bad.k + 1, text, bad.f)
            _check_move(line0 + bad.k + 1, text, bad.x, bad.y, bad.z, bad.de, bad.ci, bad.cj)
            raise AssertionError("_Refused: no limit passed") from None
        if batch is not None:
            yield batch
        if raw is None:
            break
        st.layer, st.layer_marks, st.feature, st.width = markers
        st.line = line0 + k
        yield from read_moves((raw,), wanted, st)
        a, r = z, r1
    st.layer, st.layer_marks, st.feature, st.width = layer, marks, feature, width
    st.line = line0 + n_lines


def _plain_words(data: bytes, b: np.ndarray, end: int, nl: np.ndarray, starts: np.ndarray, c1: np.ndarray):
    """Which lines of framed ``data`` (``b`` its bytes as an array; lines ending at ``nl``, starting at
    ``starts``, their second bytes ``c1``) are plain (G0/G1, and G2/G3: ``arc``), and their words
    (7, lines): X Y Z E F I J as read_moves reads them, NaN where not given (:func:`_numbers`)."""
    n_lines = len(starts)
    g = (b[starts] == 71) & _IS_SEPARATOR[b[starts + 2]]
    plain = g & ((c1 == 48) | (c1 == 49))
    arc = g & ((c1 == 50) | (c1 == 51))
    bad = np.flatnonzero(np.frombuffer(data.translate(_NOT_PLAIN), np.bool_)[:end])
    clean = np.diff(np.searchsorted(bad, nl)) == 0
    plain &= clean
    arc &= clean
    c = b[1:end]
    spaced = b[:end - 1] <= 32
    # X, Y, Z, E, F (and I, J: arcs) after a space
    p = np.flatnonzero(spaced & (((c - 88) < 3) | ((c - 69) < 2) | ((c - 73) < 2))) + 1
    line = np.repeat(np.arange(n_lines), np.diff(np.searchsorted(p, nl)))
    centre_word = (b[p] == 73) | (b[p] == 74)
    if arc.any():        # an arc's words must all be X Y Z E F I J, with I or J
        letters = np.flatnonzero(spaced & ((c - 65) < 26)) + 1
        per_line = np.diff(np.searchsorted(letters, nl))
        ours = np.bincount(line, minlength=n_lines)
        centre = np.bincount(line, weights=centre_word, minlength=n_lines)
        arc &= (per_line == ours + 1) & (centre > 0)       # + 1: the G itself
    keep_p = ~centre_word | arc[line]                       # I and J count on arcs only
    p, line = p[keep_p], line[keep_p]
    plain |= arc
    inside = plain[line]
    p, line = p[inside], line[inside]
    value, ok = _numbers(b, p + 1)
    letter = _LETTER_INDEX[b[p]]
    twice = np.flatnonzero(np.bincount(line * 7 + letter, minlength=7 * n_lines) > 1) // 7
    if len(twice) or not ok.all():              # a letter twice, or a number read_moves has to read
        plain[line[~ok]] = False
        plain[twice] = False
        inside = plain[line]
        line, letter, value = line[inside], letter[inside], value[inside]
    words = np.full((7, n_lines), np.nan)
    words[letter, line] = value
    return plain, arc, words


def _no_motion(s: str, wanted) -> tuple[str, float]:
    """What a line that is not a plain G0/G1 (upper case, stripped, its comment cut off) does, when
    that is sure without reading it as :func:`read_moves` does: ``nothing`` (an M- or T-code not
    wanted, except M82/M83), ``restart`` (``G92 E<v>``, with v) or ``read`` (the rest)."""
    if "(" in s or s[0] == "N":
        return "read", 0.0
    args = s.split()
    m = _CODE.match(args[0])
    if m is None:
        return "read", 0.0
    code = m.group(1) + m.group(2)
    if code[0] != "G":
        return ("read" if code in wanted or code in ("M82", "M83") else "nothing"), 0.0
    if code != "G92":
        return "read", 0.0
    p = {}
    for w in args[1:]:
        try:
            p[w[0]] = float(w[1:]) if len(w) > 1 else None
        except ValueError:
            p[w[0]] = None
    named = [a for a, v in p.items() if a in "XYZE" and v is not None]
    if not named:
        return "nothing", 0.0
    return ("restart", p["E"]) if named == ["E"] else ("read", 0.0)


class _Refused(Exception):
    """A plain line past the limits (:func:`_check_move`): its index in the block and its numbers."""

    def __init__(self, k, x, y, z, de, f, ci, cj):
        super().__init__(k)
        self.k, self.x, self.y, self.z, self.de, self.f, self.ci, self.cj = k, x, y, z, de, f, ci, cj


def _plain_moves(st, words, lines, restarts, layer, feature, names, arc=None) -> MoveBatch | None:
    """The moves of a run of plain lines (``words``: their X, Y, Z, E, F, I, J, NaN where not given;
    ``lines``: their indices; ``restarts``: (line, value) of the ``G92 E`` among them; ``arc``: None,
    or per line 0 for G0/G1, 2 or 3 for G2/G3), as read_moves makes them from state ``st``, which is
    moved on to the end of the run."""
    u = st.unit
    if not len(lines):
        if restarts:
            st.e_axis = restarts[-1][1] * u
        return None
    x, y, z, e, f, ci, cj = words
    if st.absolute:
        x, y, z = _fill(x * u + st.ox, st.x), _fill(y * u + st.oy, st.y), _fill(z * u + st.oz, st.z)
    else:
        x, y, z = _walk(x * u, st.x), _walk(y * u, st.y), _walk(z * u, st.z)
    has_e = np.flatnonzero(~np.isnan(e))
    target = e[has_e] * u
    if st.e_rel:
        de = target
        start, k = st.e_axis, 0
        if restarts:
            start, k = restarts[-1][1] * u, int(np.searchsorted(lines[has_e], restarts[-1][0]))
        st.e_axis = float(np.cumsum(np.concatenate(([start], target[k:])))[-1])
    else:
        de, st.e_axis = _e_steps(target, lines[has_e], [(k, v * u) for k, v in restarts], st.e_axis)
    step = np.zeros(len(lines))
    step[has_e] = de
    moved = ((x != np.concatenate(([st.x], x[:-1]))) | (y != np.concatenate(([st.y], y[:-1])))
             | (z != np.concatenate(([st.z], z[:-1]))) | (step != 0.0))
    if arc is not None:
        moved |= arc > 0                       # an arc back to its start is a full circle
    e = np.cumsum(np.concatenate(([st.e], step)))[1:]
    f = _fill(np.where(f > 0.0, f, np.nan) * u, st.f)          # F 0 or less: Marlin keeps the feedrate
    far = max(np.abs(x).max(), np.abs(y).max(), np.abs(z).max())
    if far > MAX_MM or np.abs(step).max() > MAX_FEED_MM or f.min() < MIN_FEEDRATE or (
            arc is not None and max(np.nanmax(np.abs(ci), initial=0.0), np.nanmax(np.abs(cj), initial=0.0)) * u > MAX_MM):
        bad = ((np.abs(x) > MAX_MM) | (np.abs(y) > MAX_MM) | (np.abs(z) > MAX_MM) | (np.abs(step) > MAX_FEED_MM)
               | (f < MIN_FEEDRATE))
        if arc is not None:
            bad |= (np.abs(ci) * u > MAX_MM) | (np.abs(cj) * u > MAX_MM)
        k = int(np.argmax(bad))
        raise _Refused(int(lines[k]), float(x[k]), float(y[k]), float(z[k]), float(step[k]), float(f[k]),
                       0.0 if arc is None or np.isnan(ci[k]) else float(ci[k] * u),
                       0.0 if arc is None or np.isnan(cj[k]) else float(cj[k] * u))
    begin = (st.x, st.y, st.z, st.e)
    st.x, st.y, st.z, st.e, st.f = float(x[-1]), float(y[-1]), float(z[-1]), float(e[-1]), float(f[-1])
    keep = np.flatnonzero(moved)
    if not len(keep):
        return None
    if arc is None or not arc[keep].any():
        return MoveBatch(x[keep], y[keep], z[keep], e[keep], f[keep], layer[keep], feature[keep], names, begin)
    ci, cj = ci[keep], cj[keep]             # (finite where given: the numbers of plain lines)
    return MoveBatch(x[keep], y[keep], z[keep], e[keep], f[keep], layer[keep], feature[keep], names, begin,
                     arc[keep], np.where(np.isnan(ci), 0.0, ci) * u, np.where(np.isnan(cj), 0.0, cj) * u)


def _e_steps(target, at, restarts, axis):
    """Absolute E: the steps ``de = E - axis; axis += de`` of read_moves for the lines (indices ``at``)
    with E words (``target``, times the unit), from ``axis``, with ``G92 E`` setting the axis at the
    ``restarts`` (line, value); and the axis at the end. The axis lands on E but where ``axis + de``
    rounds: those few are followed one by one."""
    n = len(target)
    prev = np.empty(n)
    prev[:1] = axis
    prev[1:] = target[:-1]
    reset = np.zeros(n, bool)
    for k, v in restarts:
        i = int(np.searchsorted(at, k))
        if i < n:
            prev[i], reset[i] = v, True
    de = target - prev
    after = prev + de
    bad = np.flatnonzero(after != target).tolist()
    i = 0
    while i < len(bad):
        j = bad[i] + 1
        while j < n and not reset[j]:
            prev[j] = after[j - 1]
            de[j] = target[j] - prev[j]
            after[j] = prev[j] + de[j]
            if after[j] == target[j]:
                break
            j += 1
        i = bisect_right(bad, j if j < n and not reset[j] else j - 1)
    if restarts and (not n or restarts[-1][0] > at[-1]):
        return de, restarts[-1][1]
    return de, float(after[-1]) if n else axis


def _fill(a: np.ndarray, first: float) -> np.ndarray:
    """``a`` with each NaN replaced by the number before it (``first`` before any)."""
    k = np.where(np.isnan(a), 0, np.arange(1, len(a) + 1))
    np.maximum.accumulate(k, out=k)
    return np.concatenate(([first], a))[k]


def _walk(d: np.ndarray, start: float) -> np.ndarray:
    """Relative positions: ``start`` plus the steps ``d`` so far (NaN: no step), added one by one."""
    return np.cumsum(np.concatenate(([start], np.where(np.isnan(d), 0.0, d))))[1:]


def _u64(byte: int) -> np.uint64:
    return np.uint64(int.from_bytes(bytes([byte]) * 8, "little"))


_HIGH, _ASCII_0, _PLUS_46, _LOW_NIBBLES = _u64(0x80), _u64(0x30), _u64(0x46), _u64(0x0F)
_TENS = np.array([10 ** k for k in range(8)], dtype=np.uint64)
_TENS_F = _TENS.astype(np.float64)
_1, _3, _7, _8, _16, _32, _56, _64 = (np.uint64(k) for k in (1, 3, 7, 8, 16, 32, 56, 64))
_BYTE_INDEX = np.uint64(0x0001020304050607)     # times 1 << 8k: k in the top byte


def _digit_run(w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For 8 bytes of ASCII text in each 64-bit word (the first in the lowest byte): how many digits
    it starts with (8: all), the byte after them and the integer they write. Eight bytes at once
    (SWAR): a byte's high bit flags whether it is a digit (borrows and carries only reach the bytes
    above the first that is not), a multiplication gives the lowest flag's byte, and the digits are
    summed pairwise by multiplications (as in Lemire's parse_eight_digits_unrolled)."""
    not_digit = ((w + _PLUS_46) | ~((w | _HIGH) - _ASCII_0)) & _HIGH
    low = (not_digit & (~not_digit + _1)) >> _7                      # 1 in the first byte not a digit
    n = np.where(not_digit == 0, _8, (low * _BYTE_INDEX) >> _56)
    bits = n << _3
    after = (w >> bits) & np.uint64(0xFF)
    d = (w & (low - _1) & _LOW_NIBBLES) << (_64 - bits)            # the digits' values, right-aligned
    d = ((d * np.uint64(10 << 8 | 1)) >> _8) & np.uint64(0x00FF00FF00FF00FF)
    d = ((d * np.uint64(100 << 16 | 1)) >> _16) & np.uint64(0x0000FFFF0000FFFF)
    return n, after, (d * np.uint64(10000 << 32 | 1)) >> _32


def _numbers(b: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The numbers that start at the byte offsets ``p`` of ``b`` (24 bytes more after the last), each
    up to a byte at or under a space, and whether each is one :func:`read_move_batches` reads:
    [+-] digits [. digits], at most 7 digits before the point and 7 after, in a plain line (ASCII).
    Its value is then the integer of all its digits over a power of ten, rounded once: what
    ``float`` makes of it."""
    c = b[p]
    minus = c == 45
    p = p + (minus | (c == 43))
    w = np.ndarray((len(b) - 16,), "V16", b, 0, (1,))[p].view("<u8")   # the 16 bytes from each offset
    w1, w2 = np.ascontiguousarray(w[0::2]), w[1::2]
    n1, after, whole = _digit_run(w1)
    point = after == 46
    shift = (n1 + _1) << _3                                                # the bytes after the point
    n2, end, frac = _digit_run((w1 >> shift) | (w2 << (_64 - shift)))
    n1, n2 = n1.astype(np.intp), n2.astype(np.intp) * point
    end = np.where(point, end, after)
    ok = (end <= 32) & (n1 < 8) & (n2 < 8) & (n1 + n2 > 0)
    n2 = np.minimum(n2, 7)
    value = (whole * _TENS[n2] + frac * point).astype(np.float64) / _TENS_F[n2]
    return np.where(minus, -value, value), ok
