"""A streaming reader of G-code motion: one :class:`Move` per motion command, in machine coordinates.

Shared by the print-time estimator (``estimate.py``), the G-code preview (``gcodeview.py``) and the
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
  axes, or all, go to 0 and lose their G92 offset), ``G10``/``G11`` firmware retract/recover.
- ``F`` sticks (also alone on a line) and starts as Marlin's 1500 mm/min; ``T<n>`` tool changes are
  read past; ``N<n>`` line numbers and ``*<checksum>`` are stripped, comments after ``;`` and in
  ``( )`` ignored.

Comments carry the slicer's markers: ``;LAYER:<n>`` (Cura, foamslicer) sets the layer index, each
``;LAYER_CHANGE`` (PrusaSlicer, Orca) adds one when a file has no ``;LAYER:``; ``;TYPE:<name>`` names
the feature and ``;WIDTH:<mm>`` the extrusion width. :data:`FEATURE_CLASSES` sorts those names into
a few kinds.

E in a :class:`Move` is the filament fed since the file began (retracts subtract), whatever the
extruder mode and however often G92 restarts its count.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator
from typing import NamedTuple

__all__ = [
    "FEATURE_CLASSES",
    "Command",
    "Move",
    "arc_geometry",
    "feature_class",
    "flatten_arc",
    "read_moves",
]

INCH = 25.4
START_FEEDRATE = 1500.0      # mm/min: Marlin's feedrate_mm_s before any F (motion.cpp, MMM_TO_MMS(1500))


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
    sweep = math.atan2(m.y - cy, m.x - cx) - a0
    if m.kind == "G3":
        if sweep <= 1e-12:
            sweep += 2.0 * math.pi
    elif sweep >= -1e-12:
        sweep -= 2.0 * math.pi
    return r, a0, sweep, math.hypot(r * sweep, m.z - m.z0)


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
    "outer wall": ("WALL-OUTER", "External perimeter", "Overhang perimeter", "Outer wall", "Overhang wall"),
    "inner wall": ("WALL-INNER", "Perimeter", "Inner wall"),
    "infill": ("FILL", "Internal infill", "Sparse infill"),
    "solid infill": ("Solid infill", "Internal solid infill", "Bridge infill", "Bridge", "Internal bridge",
                     "Gap fill", "Gap infill"),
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


def read_moves(lines: Iterable[str], commands: Iterable[str] = ()) -> Iterator[Move | Command]:
    """Yield a :class:`Move` per motion command of ``lines`` (text lines of a G-code file).

    ``commands``: codes (``"M204"``, ...) also yielded, as :class:`Command`, where they stand.
    """
    wanted = frozenset(commands)
    x = y = z = 0.0                     # machine position (Marlin starts at 0 without homing)
    ox = oy = oz = 0.0                  # G92 offsets: machine = G-code coordinate + offset
    e_axis = 0.0                        # the E the G-code counts (G92 resets it)
    e = 0.0                             # filament fed since the start
    f = START_FEEDRATE
    absolute = True
    e_rel = False
    unit = 1.0
    layer = -1
    layer_marks = False                 # seen a ;LAYER:n, so ;LAYER_CHANGE is not counted
    feature = ""
    width = 0.0
    for no, raw in enumerate(lines, start=1):
        semi = raw.find(";")
        if semi >= 0:
            if semi == 0 or not raw[:semi].strip():
                c = raw[semi + 1:]
                if c.startswith("TYPE:"):
                    feature = c[5:].strip()
                elif c.startswith("WIDTH:"):
                    try:
                        width = float(c[6:])
                    except ValueError:
                        pass
                elif c.startswith("LAYER:"):
                    try:
                        layer = int(c[6:])
                        layer_marks = True
                    except ValueError:
                        pass
                elif c.startswith("LAYER_CHANGE") and not layer_marks:
                    layer += 1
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
            for _ in (0, 1):                            # the quick split, else the careful one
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
                            f = float(w[1:]) * unit
                    break
                except ValueError:                       # glued or bare words; bare letters left out
                    args = [w for w in _tokens(s)[1] if len(w) > 1]
            if nx == x and ny == y and nz == z and de == 0.0:
                continue
            e_axis += de
            yield Move(no, x, y, z, e, nx, ny, nz, e + de, f, kind, layer, feature, 0.0, width)
            x, y, z, e = nx, ny, nz, e + de
            continue

        p = {}
        for w in args:
            try:
                p[w[0]] = float(w[1:]) if len(w) > 1 else None
            except ValueError:
                p[w[0]] = None
        if kind is not None:                             # G2 / G3
            nx = x if p.get("X") is None else (p["X"] * unit + ox if absolute else x + p["X"] * unit)
            ny = y if p.get("Y") is None else (p["Y"] * unit + oy if absolute else y + p["Y"] * unit)
            nz = z if p.get("Z") is None else (p["Z"] * unit + oz if absolute else z + p["Z"] * unit)
            de = 0.0
            if p.get("E") is not None:
                de = p["E"] * unit if e_rel else p["E"] * unit - e_axis
            if p.get("F") is not None:
                f = p["F"] * unit
            ci, cj = _arc_centre(x, y, nx, ny, kind, p, unit)
            if ci == 0.0 and cj == 0.0:                  # no centre: Marlin refuses the arc
                continue
            e_axis += de
            yield Move(no, x, y, z, e, nx, ny, nz, e + de, f, kind, layer, feature, 0.0, width, ci, cj)
            x, y, z, e = nx, ny, nz, e + de
        elif code == "G4":
            secs = p["S"] if p.get("S") is not None else (p["P"] / 1000.0 if p.get("P") is not None else 0.0)
            yield Move(no, x, y, z, e, x, y, z, e, f, "G4", layer, feature, max(0.0, secs), width)
        elif code == "G28":
            axes = [a for a in "XYZ" if a in p] or list("XYZ")
            nx, ny, nz = (0.0 if "X" in axes else x), (0.0 if "Y" in axes else y), (0.0 if "Z" in axes else z)
            ox, oy, oz = (0.0 if "X" in axes else ox), (0.0 if "Y" in axes else oy), (0.0 if "Z" in axes else oz)
            yield Move(no, x, y, z, e, nx, ny, nz, e, f, "G28", layer, feature, 0.0, width)
            x, y, z = nx, ny, nz
        elif code == "G92":
            named = {a: v for a, v in p.items() if a in "XYZE" and v is not None}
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
        elif code == "G10" or code == "G11":
            yield Move(no, x, y, z, e, x, y, z, e, f, code, layer, feature, 0.0, width)
        elif code == "F":
            if p.get("F") is not None:
                f = p["F"] * unit
        elif code in wanted:
            yield Command(no, code, p)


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
