"""What a G-code file says about itself, and the machine state at any line.

:func:`read_info` makes one pass over a file: its SHA-256 (of its bytes), the number of
commands, the ``; foamslicer: key = value`` header, the time estimate
(``slicer.remaining.stated_time``: PrusaSlicer's ``; estimated printing time
(normal mode) = 1h 2m 3s``, at the top or the end, Orca's header, or Cura's
``;TIME:<s>``) and where layers start
(``;LAYER:<n>`` as Cura and foamslicer write it, else PrusaSlicer's
``;LAYER_CHANGE`` / ``;Z:``).

:func:`state_at` replays the file up to a line (positions, E, temperatures,
fan, modes) and :func:`resume_preamble` turns that state into the commands
that bring a printer back there, so a job can go on from that line.
"""

from __future__ import annotations

import bisect
import hashlib
import re
from dataclasses import dataclass, field
from typing import Iterator

from slicer.errors import UserError
from slicer.files import not_text_gcode, open_input
from slicer.remaining import stated_time

from .protocol import clean_command

__all__ = ["GcodeInfo", "read_info", "iter_commands", "open_gcode",
           "MachineState", "state_at", "resume_preamble", "RESUME_HOME"]

_HEADER = re.compile(r"^;\s*foamslicer:\s*([^=]+?)\s*=\s*(.*?)\s*$")
_CURA_LAYER = re.compile(r"^;LAYER:\s*(-?\d+)")


@dataclass
class GcodeInfo:
    """One pass worth of facts about a G-code file."""
    path: str
    sha256: str
    commands: int
    lines: int
    header: dict[str, str] = field(default_factory=dict)
    estimate_s: float | None = None
    layer_lines: list[int] = field(default_factory=list)   # file line of each layer start
    longest: int = 0               # characters of the longest command (as sent, unnumbered)

    @property
    def layer_count(self) -> int:
        return len(self.layer_lines)

    def layer_at(self, file_line: int) -> int:
        """1-based layer holding ``file_line`` (0 before the first layer)."""
        return bisect.bisect_right(self.layer_lines, file_line)


def open_gcode(path: str):
    """A G-code file for reading as text, a missing or unreadable one being a one-line UserError.

    Its lines are split at any line ending (LF, CRLF, a lone CR) and keep it, untranslated, and
    bytes that are not UTF-8 (a Latin-1 comment) are kept as lone surrogates, which the protocol
    sends as the same bytes: each line, ``.encode("utf-8", "surrogateescape")``, is the file's
    bytes, so hashing the lines hashes the file (``sha256sum``'s value).  A UTF-8 byte order mark
    (Notepad writes one) stays at the start of the first line, as ``\ufeff``; ``clean_command``
    drops it, and so does :func:`read_info` before it looks for the header."""
    return open_input(path, "r", encoding="utf-8", errors="surrogateescape", newline="")


def read_info(path: str) -> GcodeInfo:
    """Read ``path`` once: hash, command count, longest command, header, estimate, layers. A binary
    file (``.bgcode`` included) is a UserError, before anything reaches a printer."""
    with open_input(path, "rb") as fh:
        why = not_text_gcode(path, fh.read(65536))
    if why:
        raise UserError(why)
    h = hashlib.sha256()
    header: dict[str, str] = {}
    commands = lines = longest = 0
    stated = None
    cura_layers: list[int] = []
    prusa_layers: list[int] = []
    with open_gcode(path) as f:
        for lines, raw in enumerate(f, start=1):
            h.update(raw.encode("utf-8", "surrogateescape"))     # the file's bytes (open_gcode)
            s = raw.lstrip().lstrip("\ufeff").lstrip()           # a byte order mark before a header
            if s.startswith(";"):
                m = _HEADER.match(s)
                if m:
                    header.setdefault(m.group(1).strip(), m.group(2))
                    continue
                if s.startswith(";LAYER_CHANGE"):
                    prusa_layers.append(lines)
                elif s.startswith(";LAYER:"):
                    if _CURA_LAYER.match(s):
                        cura_layers.append(lines)
                elif stated is None:
                    stated = stated_time(s.rstrip())
                continue
            cmd = clean_command(raw)
            if cmd:
                commands += 1
                longest = max(longest, len(cmd.encode("utf-8", "surrogateescape")))     # bytes
    estimate = stated
    if "estimated_time_s" in header and estimate is None:
        try:
            estimate = float(header["estimated_time_s"])
        except ValueError:
            pass
    return GcodeInfo(path=path, sha256=h.hexdigest(), commands=commands, lines=lines,
                     header=header, estimate_s=estimate,
                     layer_lines=cura_layers or prusa_layers, longest=longest)


def iter_commands(path: str, after_line: int = 0) -> Iterator[tuple[int, str]]:
    """``(file line, command)`` for each command on a line after ``after_line``."""
    with open_gcode(path) as f:
        for no, raw in enumerate(f, start=1):
            if no <= after_line:
                continue
            cmd = clean_command(raw)
            if cmd:
                yield no, cmd


# ----------------------------------------------------------- machine state

_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")


def _words(cmd: str) -> tuple[str, dict[str, float]]:
    head, _, rest = cmd.partition(" ")
    code = head.upper()
    params = {}
    for letter, value in _WORD.findall(rest):
        try:
            params[letter.upper()] = float(value)
        except ValueError:
            pass
    # "G1X10" written without spaces
    m = re.match(r"^([GMT]\d+(?:\.\d+)?)(.*)$", code)
    if m and m.group(2):
        code = m.group(1)
        for letter, value in _WORD.findall(m.group(2)):
            params.setdefault(letter.upper(), float(value))
    return code, params


@dataclass
class MachineState:
    """The modal state a file has set up by some line."""
    x: float | None = None
    y: float | None = None
    z: float | None = None
    e: float = 0.0
    feedrate: float | None = None
    absolute: bool = True
    e_absolute: bool = True
    inches: bool = False
    tool: int = 0
    hotend: dict[int, float] = field(default_factory=dict)
    bed: float | None = None
    fan: float = 0.0                # the part-cooling fan (M106 without P, or P0)
    fans: dict[int, float] = field(default_factory=dict)    # other fans (M106 P1...) the file set
    hotend_r: dict[int, bool] = field(default_factory=dict)  # its last wait was M109 R (cooling too)
    bed_r: bool = False             # the bed's last wait was M190 R
    #: the motion and extrusion settings the file set, which a reset puts back to the firmware's
    #: (``SETTINGS``): each command's last value of each word, per tool for ``M221``
    settings: dict[str, dict[str, float]] = field(default_factory=dict)
    leveling: bool | None = None    # bed levelling the file turned on (G29, M420 S1) or off (M420 S0)
    fade: float | None = None       # its levelling fade height (M420 Z)
    probed: bool = False            # the file probed a mesh the firmware keeps until a reset (Prusa's G80)

    @staticmethod
    def _target(code: str, p: dict[str, float]) -> float | None:
        """Marlin's target of M104/M109/M140/M190: ``S``, else (the waits only) ``R``."""
        if "S" in p:
            return p["S"]
        if code in ("M109", "M190") and "R" in p:
            return p["R"]
        return None

    def apply(self, cmd: str) -> None:
        code, p = _words(cmd)
        if code in ("G0", "G1", "G2", "G3"):
            for axis in "XYZ":
                if axis in p:
                    cur = getattr(self, axis.lower())
                    if self.absolute or cur is None:
                        setattr(self, axis.lower(), p[axis])
                    else:
                        setattr(self, axis.lower(), cur + p[axis])
            if "E" in p:
                self.e = p["E"] if self.e_absolute else self.e + p["E"]
            if "F" in p:
                self.feedrate = p["F"]
        elif code == "G92":
            for axis in "XYZ":
                if axis in p:
                    setattr(self, axis.lower(), p[axis])
            if "E" in p:
                self.e = p["E"]
        elif code == "G28":                # "G28 X Y": the axes named, with or without a number; none: all
            named = {a for a in "XYZ" if a in cmd.split(";", 1)[0].upper().lstrip()[len(code):]}
            for axis in "XYZ":
                if not named or axis in named:
                    setattr(self, axis.lower(), 0.0)
        elif code == "G90":
            self.absolute = self.e_absolute = True
        elif code == "G91":
            self.absolute = self.e_absolute = False
        elif code == "M82":
            self.e_absolute = True
        elif code == "M83":
            self.e_absolute = False
        elif code == "G20":
            self.inches = True
        elif code == "G21":
            self.inches = False
        elif code in ("M104", "M109") and self._target(code, p) is not None:
            tool = int(p.get("T", self.tool))
            self.hotend[tool] = self._target(code, p)
            if code == "M109":                  # S waits for heating only, R for cooling too
                self.hotend_r[tool] = "S" not in p
        elif code in ("M140", "M190") and self._target(code, p) is not None:
            self.bed = self._target(code, p)
            if code == "M190":
                self.bed_r = "S" not in p
        elif code in ("M106", "M107"):
            speed = p.get("S", 255.0) if code == "M106" else 0.0
            fan = int(p.get("P", 0))
            if fan:
                self.fans[fan] = speed
            else:
                self.fan = speed
        elif code in SETTINGS:
            tool = code == "M221" and "T" in p      # M221's T is the tool, M204's travel
            key = f"{code} T{int(p['T'])}" if tool else code
            self.settings.setdefault(key, {}).update(
                (k, v) for k, v in p.items() if not (tool and k == "T"))
        elif code == "G29":
            self.leveling = True
        elif code == "G80":
            self.probed = True
        elif code == "M420":
            if "S" in p:
                self.leveling = bool(p["S"])
            if "Z" in p:
                self.fade = p["Z"]
        elif re.fullmatch(r"T\d+", code):
            self.tool = int(code[1:])


def resume_warnings(st: MachineState) -> list[str]:
    """What a resume from ``st`` cannot bring back, for the user to watch: the mesh of Prusa's mesh
    bed levelling (``G80``), which the firmware keeps only until a reset and cannot probe again over
    the part (its probe points cover the bed at the bed's height)."""
    if st.probed:
        return ["the file levelled the bed with G80 (Prusa's mesh bed levelling), whose mesh a reset "
                "loses and which cannot be probed again over the print: if the printer was reset, the "
                "rest prints without it; watch the first layers resumed"]
    return []


def state_at(path: str, upto_line: int) -> MachineState:
    """The state after every command on file lines ``<= upto_line``."""
    st = MachineState()
    for no, cmd in iter_commands(path):
        if no > upto_line:
            break
        st.apply(cmd)
    return st


RESUME_HOME = ("none", "xy", "all")

#: settings a file may set that a printer's reset puts back to its own (EEPROM) values, restored by
#: :func:`resume_preamble`: maximum accelerations and feed rates, accelerations, jerk or junction
#: deviation, speed and flow factors, linear advance
SETTINGS = ("M201", "M203", "M204", "M205", "M220", "M221", "M900")


def _f(v: float) -> str:
    return f"{v:.4f}".rstrip("0").rstrip(".") or "0"


def resume_preamble(st: MachineState, home: str = "xy", lift: float = 2.0,
                    now_z: float | None = None) -> list[str]:
    """Commands that bring a printer back to ``st`` before streaming on.

    ``home``: ``none`` trusts the printer's position (a lost cable, the board
    kept running); ``xy`` re-homes X and Y only and declares the saved Z
    (``G92 Z``) so the nozzle never travels down into the print; ``all``
    runs ``G28`` (only for printers that home Z away from the bed).
    ``now_z``: with ``xy``, the height the nozzle is really at where it left
    the file's (a cancel's end sequence lifted it): declared instead, and the
    lift before homing left out where it is that high already.

    The heaters wait as the file's own last wait did: ``M109 R``/``M190 R``
    (cooling down too) where it was an ``R``, else ``S``.  The part fan is
    ``M106``/``M107`` without ``P``; other fans the file set come after it.
    The motion and extrusion settings the file set (:data:`SETTINGS`: ``M204 P800``, ``M221 S95``,
    ``M900 K0.05``...) are sent again, as the file last left each word; bed levelling the file
    turned on (``G29``, ``M420 S1``) is turned on again (``M420 S1``, with its fade height) after
    the homing, which turns it off.
    """
    if home not in RESUME_HOME:
        raise UserError(f"unknown resume homing {home!r}; use one of {', '.join(RESUME_HOME)}")
    out: list[str] = []
    temps = sorted(st.hotend.items())
    if st.bed:
        out.append(f"M140 S{_f(st.bed)}")
    for tool, t in temps:
        if t:
            out.append(f"M104 T{tool} S{_f(t)}")
    if st.bed:
        out.append(f"M190 {'R' if st.bed_r else 'S'}{_f(st.bed)}")
    for tool, t in temps:
        if t:
            out.append(f"M109 T{tool} {'R' if st.hotend_r.get(tool) else 'S'}{_f(t)}")
    out += ["G20" if st.inches else "G21", "G90"]
    if st.tool:
        out.append(f"T{st.tool}")
    for key, words in st.settings.items():
        if words:
            out.append(" ".join([key, *(f"{k}{_f(v)}" for k, v in words.items())]))
    z = st.z
    if home == "all":
        out.append("G28")
    elif home == "xy":
        if z is not None:
            at = z if now_z is None else now_z
            out.append(f"G92 Z{_f(at)}")
            if at < z + lift:
                out.append(f"G1 Z{_f(z + lift)} F600")
        out.append("G28 X Y")
    else:
        if z is not None:
            out.append(f"G1 Z{_f(z + lift)} F600")
    if st.leveling:
        out.append("M420 S1" + (f" Z{_f(st.fade)}" if st.fade is not None else ""))
    xy = " ".join(f"{a}{_f(v)}" for a, v in (("X", st.x), ("Y", st.y)) if v is not None)
    if xy:
        out.append(f"G1 {xy} F3000")
    if z is not None:
        out.append(f"G1 Z{_f(z)} F600")
    out.append(f"M106 S{_f(st.fan)}" if st.fan else "M107")
    for fan, speed in sorted(st.fans.items()):
        out.append(f"M106 P{fan} S{_f(speed)}" if speed else f"M107 P{fan}")
    if st.feedrate:
        out.append(f"G1 F{_f(st.feedrate)}")
    if not st.absolute:
        out.append("G91")
    out.append("M82" if st.e_absolute else "M83")
    out.append(f"G92 E{_f(st.e)}" if st.e_absolute else "G92 E0")
    return out
