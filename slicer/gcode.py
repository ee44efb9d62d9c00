"""Marlin 2 G-code: flow, moves, retraction, feature comments, templates and the header.

Extrusion per mm of path is the bead's cross-section (``shells.bead_area``)
over the filament's, times the material's extrusion multiplier.  E is
absolute (M82, with ``G92 E0`` at every layer) or relative (M83) as the
printer profile says.  Layers are marked ``;LAYER:n`` (with ``;Z:`` and
``;HEIGHT:``), features ``;TYPE:`` with Cura's names, which common G-code
viewers read.  Numbers are written with fixed decimals, so the same moves
give the same bytes; a chain of paths' lines (most of a foam layer's) are
written in OpenCL (``kernels/gcode.cl``), byte for byte as Python's ``%``
writes them (:func:`move_lines`).
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

import numpy as np

from .estimate import MachineLimits
from .profiles import Material, Printer

_CONTROL = re.compile("[\x00-\x1f\x7f\x85\u2028\u2029\ud800-\udfff]")


def comment_text(value) -> str:
    """``value`` as text that stays on its comment line: a line break or other control character
    (a model file named ``"a\nM104 S300.stl"``) written as its escape (``\n``), never as a break
    that would make the rest of it a command the printer runs; a file name's byte that is not UTF-8
    (``k\\xe9b.stl`` in Latin-1, which Python reads as the lone surrogate ``\\udce9`` and no UTF-8
    file can hold) as its escape ``\\xe9``."""
    def escape(m) -> str:
        c = m.group()
        if "\udc80" <= c <= "\udcff":            # a byte that is not UTF-8, as os.fsdecode reads it
            return f"\\x{ord(c) - 0xdc00:02x}"
        return repr(c)[1:-1]

    return _CONTROL.sub(escape, str(value))


def filament_area(printer: Printer) -> float:
    return math.pi * printer.filament_diameter ** 2 / 4.0


PURGE_FEED = 1000               # mm/min: the purge line's strokes, as PrusaSlicer's MK3S intro line's F1000
PURGE_LIFT = 5.0                # mm: the height it travels to its start at, as the default template lifts


def purge_area(printer: Printer) -> float:
    """The purge line's bead, mm^3 per mm: at a 0.4 mm nozzle the 0.2405 mm^3 of 0.1 mm of 1.75 mm
    filament (a bead 0.86 mm wide at the line's 0.28 mm, 2.15 by 0.7 nozzle diameters: squished on,
    to stick and to show the flow), with the nozzle's diameter squared for another. PrusaSlicer's
    MK3S intro line lays more: 9 mm of 1.75 mm filament over 60 mm, then 12.5 mm over 40 (relative
    E, at Z 0.2), 0.36 then 0.75 mm^3 a mm."""
    return 0.1 * math.pi * 1.75 ** 2 / 4.0 * (printer.nozzle_diameter / 0.4) ** 2


def purge_line(printer: Printer, material: Material, footprint=None) -> str:
    """The default start template's purge line (``{purge}``), a bead of :func:`purge_area` through the
    filament's area (0.1 mm of 1.75 mm filament a mm), out and back 0.4 mm aside, each stroke from
    G92 E0 (either E mode): along the bed's left edge from y = 10 mm, 90 mm long or to 10 mm short
    of the bed's far edge. Where the first layer's ``footprint`` (x0, y0, x1, y1: its beads, skirt
    and brim) comes within 2.5 mm of that line, the line stops short of it (20 mm at least), or runs
    along the front edge from x = 10 mm, or stays where it was when the part leaves no room for
    either. It lifts to ``PURGE_LIFT`` (at most the bed's height) before its travel to the line's
    start, whatever Z the template left (a homed Z 0), and goes down to the line's height, 0.7
    nozzle diameters, at ``z_feedrate``; its strokes are laid at ``PURGE_FEED``, at most the
    material's ``max_volumetric_speed`` (a flexible filament's 1.5 mm^3/s: F374)."""
    bed = printer.bed_size
    far = min(100.0, max(20.0, bed[1] - 10.0))
    start, end, aside = (2.0, 10.0), (2.0, far), (0.4, 0.0)
    if footprint is not None:
        x0, y0, x1, y1 = footprint
        clear = 2.4 + 0.3 + 2.5                           # the two strokes' beads and 2.5 mm to spare
        if x0 < clear and y0 < far + clear and y1 > 10.0 - clear:
            if y0 - clear >= 30.0:
                end = (2.0, min(far, y0 - clear))
            elif y0 >= clear:
                start, end, aside = (10.0, 2.0), (min(100.0, max(20.0, bed[0] - 10.0)), 2.0), (0.0, 0.4)
    length = abs(end[0] - start[0]) + abs(end[1] - start[1])
    area = purge_area(printer)
    e = f"{area / filament_area(printer) * length:.2f}"
    f = max(1, min(PURGE_FEED, int(material.max_volumetric_speed * 60 / area)))        # mm/min, rounded down
    z_feed = int(round(printer.z_move_speed * 60))
    back = (end[0] + aside[0], end[1] + aside[1])
    return "\n".join([f"G1 Z{min(PURGE_LIFT, bed[2]):g} F{z_feed}", f"G1 X{start[0]:g} Y{start[1]:g} F6000",
                      f"G1 Z{round(0.7 * printer.nozzle_diameter, 3):g} F{z_feed}", "G92 E0",
                      f"G1 X{end[0]:g} Y{end[1]:g} E{e} F{f} ; purge line", f"G1 X{back[0]:g} Y{back[1]:g} F{f}",
                      "G92 E0", f"G1 X{start[0] + aside[0]:g} Y{start[1] + aside[1]:g} E{e} F{f}", "G92 E0"])


def render_template(text: str, printer: Printer, material: Material, max_z: float, footprint=None) -> str:
    """A start/end template with its placeholders (profiles.TEMPLATE_KEYS) filled in; ``footprint``
    (the first layer's bounds with its skirt or brim) places the purge line of ``{purge}``.
    ``{max_z}`` is the print's top (``max_z``) + 10 mm, at most the bed's height: never under the
    nozzle at the end, lifted by a z-hop of at most 10 mm (the profiles' and ``--z-hop``'s most)
    that stays under the bed's height too (``Writer._hop``), so an end template's lift to it never
    lowers the nozzle."""
    purge_y = min(100.0, max(20.0, printer.bed_size[1] - 10.0))
    z_feed = int(round(printer.z_move_speed * 60))      # mm/min: z_speed within max_feedrate z
    purge = purge_line(printer, material, footprint)
    values = {
        "nozzle_temperature": f"{material.nozzle_temperature:g}",
        "first_layer_nozzle_temperature": f"{material.first_layer_nozzle:g}",
        "bed_temperature": f"{material.bed_temperature:g}",
        "first_layer_bed_temperature": f"{material.first_layer_bed:g}",
        "bed_x": f"{printer.bed_size[0]:g}", "bed_y": f"{printer.bed_size[1]:g}",
        "bed_z": f"{printer.bed_size[2]:g}",
        "nozzle_diameter": f"{printer.nozzle_diameter:g}",
        "filament_diameter": f"{printer.filament_diameter:g}",
        "max_z": f"{min(printer.bed_size[2], max_z + 10):.3f}",
        "z_feedrate": f"{z_feed}",
        "purge": purge,
        "purge_y": f"{purge_y:g}",
        "purge_e": f"{purge_area(printer) / filament_area(printer) * (purge_y - 10.0):.2f}",
        "printer": printer.name, "material": material.name,
    }
    return text.format_map(values).strip("\n")


_WORD = re.compile(r"[ \t]*([A-Za-z])[ \t]*(-?\d+)")


def _commands(text: str):
    """(letter, number, the rest) of each line of G-code text that starts with a command word,
    comments dropped."""
    for raw in text.splitlines():
        line = raw.split(";", 1)[0]
        m = _WORD.match(line)
        if m:
            yield m.group(1).upper(), int(m.group(2)), line[m.end():]


def sets_temperature(text: str, codes: tuple[int, ...]) -> bool:
    """Whether a (rendered) template has a line of one of the M ``codes`` (140/190: the bed's,
    104/109: the nozzle's), as PrusaSlicer's ``custom_gcode_sets_temperature`` reads it: the line
    counts whatever its S."""
    return any(letter == "M" and num in codes for letter, num, _ in _commands(text))


def extrudes(text: str) -> bool:
    """Whether a (rendered) template has a move with an E word (a purge line)."""
    return any(letter == "G" and num in (0, 1, 2, 3) and re.search(r"(?<![A-Za-z])[Ee]", rest)
               for letter, num, rest in _commands(text))


def end_position(text: str) -> tuple[float, float] | None:
    """Where a (rendered) template leaves the nozzle in x and y, or None where it does not say: each
    axis from the last move or G92 that names it, unknown after a G28 that homes it (all axes where
    it names none of X, Y, Z) and before it is named; relative moves (G91) add to it."""
    pos: list = [None, None]
    absolute = True
    for letter, num, rest in _commands(text):
        if letter != "G":
            continue
        words = {k.upper(): float(v) for k, v in re.findall(r"([A-Za-z])[ \t]*(-?\d*\.?\d+)", rest)}
        if num == 90 or num == 91:
            absolute = num == 90
        elif num == 28:
            named = set(rest.upper())
            homed = [a for a in "XY" if a in named] if named & set("XYZ") else ["X", "Y"]
            for a in homed:
                pos["XY".index(a)] = None
        elif num in (0, 1, 2, 3, 92):
            for i, a in enumerate("XY"):
                if a in words:
                    if absolute or num == 92:
                        pos[i] = words[a]
                    elif pos[i] is not None:
                        pos[i] += words[a]
    return None if None in pos else (pos[0], pos[1])


def machine_limits(printer: Printer) -> list[str]:
    """M201/M203/M204/M205 from the profile, so the firmware and every estimator plan alike."""
    fx, fy, fz, fe = printer.max_feedrate
    ax, ay, az, ae = printer.max_acceleration
    jx, jy, jz, je = printer.jerk
    out = [f"M201 X{ax:g} Y{ay:g} Z{az:g} E{ae:g} ; max acceleration, mm/s^2",
           f"M203 X{fx:g} Y{fy:g} Z{fz:g} E{fe:g} ; max feedrate, mm/s",
           f"M204 P{printer.print_acceleration:g} R{printer.retract_acceleration:g} "
           f"T{printer.travel_acceleration:g} ; print, retract, travel acceleration"]
    if printer.junction_deviation > 0:
        out.append(f"M205 J{printer.junction_deviation:g} ; junction deviation, mm")
    else:
        out.append(f"M205 X{jx:g} Y{jy:g} Z{jz:g} E{je:g} ; jerk, mm/s")
    return out


def planner_limits(printer: Printer) -> MachineLimits:
    """The firmware's settings as the printer profile gives them, for :func:`slicer.estimate.estimate`:
    the limits that :func:`machine_limits` writes (which a file's own M201/M203/M204/M205 change from
    where they stand), whether the firmware plans junctions with classic jerk (``junction_deviation
    = 0``: M205 J is ignored, X/Y/Z/E apply) or by junction deviation, and how it cuts arcs into
    segments, which no G-code says."""
    return MachineLimits(max_feedrate=tuple(printer.max_feedrate), max_acceleration=tuple(printer.max_acceleration),
                         acceleration=printer.print_acceleration, retract_acceleration=printer.retract_acceleration,
                         travel_acceleration=printer.travel_acceleration, jerk=tuple(printer.jerk),
                         junction_deviation=printer.junction_deviation if printer.junction_deviation > 0 else None,
                         arc_max_segment=printer.arc_max_segment, arc_min_segment=printer.arc_min_segment,
                         arc_circle_segments=printer.arc_segments_per_circle)


def retract_length(printer: Printer, material: Material) -> float:
    """The retraction of a slice (mm): the material's, or the printer's where the material says -1."""
    return printer.retract_length if material.retract_length < 0 else material.retract_length


class Writer:
    """Writes moves to a text stream, keeping position, E and feedrate."""

    def __init__(self, fh, printer: Printer, material: Material):
        self.fh = fh
        self.printer = printer
        self.material = material
        self.relative = printer.relative_e
        self.retract_len = retract_length(printer, material)
        self.x = self.y = None
        self.z = 0.0
        self.e = 0.0                   # absolute E since the last G92
        self.f = None
        self.retracted = False
        self.hopped = False
        self.filament = 0.0            # mm of filament extruded (net), whole print
        self.layer_filament = 0.0
        self.layer_length = 0.0        # mm of extruded path in the current layer
        self.accel = None              # the M204 P written last in this layer (acceleration())
        self.moves = None              # a list: (first, end character, MoveWords) of the lines written in OpenCL

    def line(self, text: str) -> None:
        self.fh.write(text + "\n")

    def _feed(self, mm_s: float) -> str:
        f = int(round(mm_s * 60))
        if f == self.f:
            return ""
        self.f = f
        return f" F{f}"

    def _e(self, de: float) -> str:
        if self.relative:
            return f" E{de:.5f}"
        self.e += de
        return f" E{self.e:.5f}"

    def begin(self, start: str) -> None:
        """The machine limits, units and E mode, then ``start`` (the start template as
        ``render_template`` filled it in), heating first where it
        does not (PrusaSlicer's ``autoemit_temperature_commands``): a template with no M140/M190
        line gets ``M190 S<first layer bed>`` before it (none for a bed of 0: no heated bed); one
        with no M104/M109 line gets ``M104 S<first layer nozzle>`` before it and ``M109`` (wait)
        after it, as PrusaSlicer writes them, or ``M109`` before it where it extrudes (a purge line
        would be laid cold); none for a nozzle temperature of 0."""
        p, m = self.printer, self.material
        for ln in machine_limits(p):
            self.line(ln)
        self.line("G21 ; millimetres")
        self.line("G90 ; absolute positions")
        self.line("M83 ; relative E" if self.relative else "M82 ; absolute E")
        bed, nozzle = m.first_layer_bed, m.first_layer_nozzle
        if bed > 0 and not sets_temperature(start, (140, 190)):
            self.line(f"M190 S{bed:g} ; bed, and wait for it (the start template sets none)")
        heat = nozzle > 0 and not sets_temperature(start, (104, 109))
        if heat and extrudes(start):
            self.line(f"M109 S{nozzle:g} ; nozzle, and wait for it (the start template sets none)")
        elif heat:
            self.line(f"M104 S{nozzle:g} ; nozzle (the start template sets none)")
        self.line(start)
        if heat and not extrudes(start):
            self.line(f"M109 S{nozzle:g} ; wait for the nozzle")
        self.line("M83 ; relative E" if self.relative else "M82 ; absolute E")
        self.line("G92 E0")
        self.e = 0.0
        self.f = None

    def end(self, max_z: float) -> None:
        self.retract()
        self.line(";TYPE:CUSTOM")
        self.line(render_template(self.printer.end_gcode, self.printer, self.material, max_z))

    def layer(self, index: int, z: float, height: float, first_layer_temps: bool, fan: float) -> None:
        self.line(f";LAYER:{index}")
        self.line(f";Z:{z:.3f}")
        self.line(f";HEIGHT:{height:.3f}")
        if not self.relative:
            self.line("G92 E0")
            self.e = 0.0
        if first_layer_temps:
            self.line(f"M104 S{self.material.nozzle_temperature:g}")
            self.line(f"M140 S{self.material.bed_temperature:g}")
        if fan is not None:
            self.fan(fan)
        self.z = z
        # retracted at the layer change (and so hopped, with a z-hop): the travel to the layer's
        # first point goes over the new layer's height plus the hop too, lowered as it unretracts
        hop = self._hop()
        self.hopped = self.retracted and hop > 0
        self.accel = None
        lift = hop if self.hopped else 0.0
        self.line(f"G1 Z{z + lift:.3f}{self._feed(self.printer.z_move_speed)}")
        self.layer_filament = 0.0
        self.layer_length = 0.0

    def feature(self, name: str) -> None:
        self.line(f";TYPE:{name}")

    def acceleration(self, mm_s2: float) -> None:
        """The printing moves' acceleration from here on (``M204 P``), where it changes; a layer
        starts with none known (:meth:`layer`), so it is written at its first feature."""
        if mm_s2 != self.accel:
            self.line(f"M204 P{mm_s2:g}")
            self.accel = mm_s2

    def fan(self, percent: float) -> None:
        """The part-cooling fan at ``percent`` (M106 S0..255; M107 for off)."""
        self.line(f"M106 S{int(round(percent * 255 / 100))}" if percent > 0 else "M107")

    def _hop(self) -> float:
        """The z-hop over the layer's height: the printer's, but never above the bed's height (none
        on a layer at it), which a part may reach."""
        return max(0.0, min(self.printer.z_hop, round(self.printer.bed_size[2] - self.z, 3)))

    def retract(self) -> None:
        """Retract at ``retract_speed`` within ``max_feedrate`` e (``Printer.retract_move_speed``),
        and lift by the z-hop (:meth:`_hop`)."""
        if self.retracted or self.retract_len <= 0:
            return
        self.line(f"G1{self._e(-self.retract_len)}{self._feed(self.printer.retract_move_speed)}")
        self.filament -= self.retract_len
        self.retracted = True
        hop = self._hop()
        if hop > 0:
            self.line(f"G1 Z{self.z + hop:.3f}{self._feed(self.printer.z_move_speed)}")
            self.hopped = True

    def unretract(self) -> None:
        if self.hopped:
            self.line(f"G1 Z{self.z:.3f}{self._feed(self.printer.z_move_speed)}")
            self.hopped = False
        if self.retracted:
            self.line(f"G1{self._e(self.retract_len)}{self._feed(self.printer.retract_move_speed)}")
            self.filament += self.retract_len
            self.retracted = False

    def travel(self, x: float, y: float, retract: bool) -> None:
        x, y = round(x, 3), round(y, 3)
        if self.x is not None and abs(x - self.x) < 5e-4 and abs(y - self.y) < 5e-4:
            return
        if retract:
            self.retract()
        self.line(f"G0 X{x:.3f} Y{y:.3f}{self._feed(self.printer.travel_speed)}")
        self.x, self.y = x, y

    def extrude(self, pts: np.ndarray, e_per_mm, speed: float) -> float:
        """Extrude along the polyline pts (N, 2), starting where the nozzle is (pts[0]); returns the length.

        ``e_per_mm``: one rate, or one per point (N,) for a bead whose width
        varies (a segment gets the lesser of its ends' rates: never wider
        than the gap it fills at either end).

        Points are rounded to the 0.001 mm that the file carries first, so
        lengths and E follow the coordinates written, and points closer than
        that to the previous one are skipped.
        """
        self.unretract()
        q = np.round(np.asarray(pts, float), 3)
        if self.x is not None:
            q[0] = (self.x, self.y)
        keep = np.ones(len(q), bool)
        d = np.hypot(*np.diff(q, axis=0).T)
        if (d < 5e-4).any():
            keep = _moving_points(q)
            q = q[keep]
            d = np.hypot(*np.diff(q, axis=0).T)
        if len(q) < 2:
            return 0.0
        rate = np.asarray(e_per_mm, float)
        if rate.ndim:                                   # per point: each segment the lesser of its ends
            rate = rate[keep]
            rate = np.minimum(rate[1:], rate[:-1])
        de = d * rate
        if self.relative:
            es = de
        else:
            es = self.e + np.cumsum(de)
            self.e = float(es[-1])
        feed = self._feed(speed)
        n = len(q) - 1
        xye = np.empty((n, 3))
        xye[:, :2], xye[:, 2] = q[1:], es
        vals = xye.ravel().tolist()
        # One %-format for all lines (the same digits as f"{x:.3f}"), the feedrate on the first.
        self.fh.write((f"G1 X%.3f Y%.3f E%.5f{feed}\n" % tuple(vals[:3]))
                      + ("G1 X%.3f Y%.3f E%.5f\n" * (n - 1)) % tuple(vals[3:]))
        total_e = float(de.sum())
        length = float(d.sum())
        self.filament += total_e
        self.layer_filament += total_e
        self.layer_length += length
        self.x, self.y = float(q[-1, 0]), float(q[-1, 1])
        return length

    def extrude_chain(self, paths: list[np.ndarray], e_per_mm: float, speed: float,
                      centres: list[np.ndarray | None] | None = None) -> float:
        """Travel to each path's start, unretracted, and extrude along it, for many paths at once.

        The same lines as ``travel(start, retract=False)`` then ``extrude(path, e_per_mm, speed)``
        for each path in turn (absolute E summed over the whole chain instead of path by path, which
        can change its last digit), worked out in one numpy pass: a foam layer has a hundred short
        paths.  Returns the length extruded.

        ``centres``: per path, the fillet centre of each segment (``planner.round_corners(...,
        centres=True)``; None for a path without): the chords of one fillet are written as one
        ``G2``/``G3`` arc (centre offset ``I``/``J``) with E for the arc's length, which the firmware
        cuts into segments of a few degrees (Marlin's ``plan_arc``).  A fillet too small for the
        0.001 mm the file carries stays chords.
        """
        if not paths:
            return 0.0
        if len(paths) == 1 and (centres is None or centres[0] is None):
            # One path (a wall's loop): the same lines, without the chain's 50 numpy steps (0.25 ms).
            self.travel(float(paths[0][0][0]), float(paths[0][0][1]), retract=False)
            return self.extrude(paths[0], e_per_mm, speed)
        if self.retracted or self.hopped:               # the first travel goes before the unretraction
            self.travel(float(paths[0][0][0]), float(paths[0][0][1]), retract=False)
            self.unretract()
        lens = np.array([len(p) for p in paths])
        flat = np.concatenate(paths).astype(float, copy=False)
        q = np.round(flat, 3)
        cen = None
        if centres is not None and any(c is not None for c in centres):
            cen = np.concatenate([np.full((len(p), 2), np.nan) if c is None else c for p, c in zip(paths, centres)])
        first = np.cumsum(lens) - lens
        step = np.hypot(*np.diff(q, axis=0).T)
        step[first[1:] - 1] = np.inf                    # from one path's end to the next path's start
        last_i = first + lens - 1
        # The points that would not move the nozzle are skipped, as extrude() skips them.  q carries
        # the file's 0.001 mm, so two of its points either print as one or lie 0.001 mm apart at least:
        # a point under 5e-4 mm from the one before is the same point, and dropped here, but where it
        # comes second in its path (the first goes where the travel leaves the nozzle): then path by path.
        keep = np.ones(len(q), bool)
        short = np.concatenate((step, [np.inf])) < 5e-4     # the step from each point to the next
        after_first = np.ones(len(q), bool)
        after_first[first] = False
        keep[np.flatnonzero(short & after_first) + 1] = False
        flagged = np.add.reduceat(short & ~after_first, first) > 0
        # The travels, in order: each moves the nozzle unless it is already within 5e-4 mm there.
        # Each path starts from the last one's end, unless its start or its second point would not
        # move the nozzle: then path by path (below).  As travel() rounds them, with Python's round.
        start = _round3(flat[first])
        prev = np.empty_like(start)
        prev[1:] = q[last_i[:-1]]
        prev[0] = (self.x, self.y) if self.x is not None else (np.inf, np.inf)
        moving = (np.abs(start[:, 0] - prev[:, 0]) >= 5e-4) | (np.abs(start[:, 1] - prev[:, 1]) >= 5e-4)
        at_start = np.where(moving[:, None], start, prev)
        second = q[np.minimum(first + 1, last_i)]
        slow = flagged | (lens < 2) | (np.hypot(*(second - at_start).T) < 5e-4 * (1 + 1e-6))
        if not slow.any():
            q[first] = at_start                         # each path starts where the nozzle is
            travel = moving.tolist()
        else:
            travel = self._travels(paths, q, keep, first, lens, flagged.tolist())
        if not keep.all():
            path_of = np.repeat(np.arange(len(paths)), lens)
            q = q[keep]
            if cen is not None:
                cen = cen[keep]
            lens = np.bincount(path_of[keep], minlength=len(paths))
            first = np.cumsum(lens) - lens
        if (lens < 2).any():                            # a path that does not move at all: path by path
            total = 0.0
            for p in paths:
                self.travel(float(p[0][0]), float(p[0][1]), retract=False)
                total += self.extrude(p, e_per_mm, speed)
            return total
        seg = np.ones(len(q), bool)                     # a segment ends at each point but the first of a path
        seg[first] = False
        d = np.zeros(len(q))                            # the length of the segment ending at each point
        d[1:] = np.hypot(*np.diff(q, axis=0).T)
        d[first] = 0.0
        kind = seg.astype(np.int8)                      # the line ending at each point: 0 G0, 1 G1, 2 G2, 3 G3
        write = seg.copy()
        write[first[np.array(travel)]] = True
        ij = np.zeros((len(q), 2))
        if cen is not None:
            self._arcs(q, cen, seg, d, kind, write, ij)
        de = d * e_per_mm
        es = de if self.relative else self.e + np.cumsum(de)
        # The chain's lines: per path an optional G0 (x, y), then G1 (x, y, e) and arcs (x, y, i, j,
        # e); the feedrates where they change, as suffixes of the lines.
        rows = np.empty((len(q), 5))
        rows[:, :2], rows[:, 2:4], rows[:, 4] = q, ij, es
        kinds = kind[write]
        at = (np.cumsum(write) - 1)[first]              # each path's first point's line (or the one before)
        # Each line's suffix: 1 the first travel's feedrate, 2 the first extrusion's, 3 a later
        # travel's, 4 the extrusion's after it (0: none).
        sfx = np.zeros(len(kinds), np.int8)
        t0 = self._feed(self.printer.travel_speed) if travel[0] else ""
        if t0:
            sfx[at[0]] = 1
        feed = self._feed(speed)
        if feed:
            sfx[at[0] + 1] = 2
        # From the second path on the feedrate is the speed's before each travel, the travel's after.
        g0, back = self._feed(self.printer.travel_speed), self._feed(speed)
        later = at[1:][np.asarray(travel[1:], bool)]
        if g0:
            sfx[later] = 3
        if back:
            sfx[later + 1] = 4
        text, words = move_lines(kinds, rows[write], sfx, ("", t0, feed, g0, back), words=self.moves is not None)
        if words is not None:
            at = self.fh.tell()
            self.moves.append((at, at + len(text), words))
        self.fh.write(text)
        if not self.relative:
            self.e = float(es[-1])
        total_e, length = float(de.sum()), float(d.sum())
        self.filament += total_e
        self.layer_filament += total_e
        self.layer_length += length
        self.x, self.y = float(q[-1, 0]), float(q[-1, 1])
        return length

    def _travels(self, paths, q, keep, first, lens, flagged) -> list[bool]:
        """:meth:`extrude_chain`'s travels path by path, where some path has a point that would not
        move the nozzle: whether each travel moves it, each path's start set (in q) where the nozzle
        is, and the points that would not move it dropped from keep."""
        last_i = first + lens - 1
        seconds, ends = q[np.minimum(first + 1, last_i)].tolist(), q[last_i].tolist()
        travel, cur = [], (self.x, self.y)
        for k, (p, i, n) in enumerate(zip(paths, first.tolist(), lens.tolist())):
            x, y = round(float(p[0][0]), 3), round(float(p[0][1]), 3)      # as travel() rounds it
            moves = cur[0] is None or abs(x - cur[0]) >= 5e-4 or abs(y - cur[1]) >= 5e-4
            travel.append(moves)
            if not moves:
                x, y = cur
            q[i] = (x, y)                               # the path starts where the nozzle is
            if flagged[k] or (n > 1 and math.hypot(seconds[k][0] - x, seconds[k][1] - y) < 5e-4):
                keep[i:i + n] = _moving_points(q[i:i + n])
                last = i + n - 1 - int(np.argmax(keep[i:i + n][::-1]))
                cur = tuple(q[last].tolist())          # where the path leaves the nozzle
            else:
                cur = tuple(ends[k]) if n > 1 else (x, y)
        return travel

    @staticmethod
    def _arcs(q, cen, seg, d, kind, write, ij) -> None:
        """Turn each run of chords of one fillet (the same centre in cen) into one arc, in place: the
        run's last point gets the arc's kind (2 clockwise, 3 counter-clockwise), its centre offset
        from the run's start (ij, rounded as written) and the arc's length (d); its other points are
        not written.  The arc runs from the start to the end about start + ij, as Marlin's
        ``plan_arc`` draws it; a run whose arc is too small to write exactly (a radius under 0.05 mm,
        a chord under 0.01 mm, under 3 degrees of turn), or whose chords are longer than the arc,
        stays chords."""
        on = seg & ~np.isnan(cen[:, 0])
        cont = np.zeros(len(q), bool)                   # continues the fillet of the segment before
        cont[1:] = on[1:] & on[:-1] & (cen[1:] == cen[:-1]).all(axis=1)
        heads = on & ~cont
        if not heads.any():
            return
        last = on & ~np.concatenate((cont[1:], [False]))
        head, tail = np.flatnonzero(heads), np.flatnonzero(last)
        p0, p1 = q[head - 1], q[tail]
        off = np.round(cen[tail] - p0, 3)
        u, v = -off, p1 - (p0 + off)
        sweep = np.arctan2(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0], (u * v).sum(axis=1))
        # The way round is the chords': a point inside the run lies to the right of the chord from
        # start to end where the fillet turns counter-clockwise, to its left where clockwise, however
        # far it turns.  The ends alone cannot tell a half turn's way (a hairpin: u x v is +-0, and the
        # sign of a rounded zero chose G2 or G3, the nozzle going round the other half, back over the
        # legs), nor past half a turn.  A run of one chord has no such point: its ends' way stands.
        inside = head < tail
        c, m = p1[inside] - p0[inside], q[head[inside]] - p0[inside]
        way = -np.sign(c[:, 0] * m[:, 1] - c[:, 1] * m[:, 0])
        turned = sweep[inside]
        sweep[inside] = np.where((way != 0) & (way * turned < 0), turned + 2.0 * np.pi * way, turned)
        r = np.hypot(off[:, 0], off[:, 1])
        run = np.cumsum(heads) - 1                      # the run of each point on one
        chords = np.bincount(run[on], weights=d[on], minlength=len(head))
        # A run's chords are never longer than its arc; a run past half a turn (two fillets about one
        # centre) stays chords, as one whose chords are longer than its arc does.
        good = ((r >= 0.05) & (np.hypot(*(p1 - p0).T) >= 0.01) & (np.abs(sweep) >= math.radians(3.0))
                & (np.abs(sweep) <= np.pi + 1e-6) & (chords <= r * np.abs(sweep) * 1.001 + 2e-3))
        if not good.any():
            return
        inner = on & ~last & good[run]
        d[inner] = 0.0
        write[inner] = False
        g = tail[good]
        d[g] = r[good] * np.abs(sweep[good])
        kind[g] = np.where(sweep[good] > 0, 3, 2)
        ij[g] = off[good]


# The columns (x, y, i, j, e) that each kind of line takes, and its format.
_COLUMNS = np.array([[1, 1, 0, 0, 0], [1, 1, 0, 0, 1], [1, 1, 1, 1, 1], [1, 1, 1, 1, 1]], bool)
_LINES = np.array(["G0 X%.3f Y%.3f\n", "G1 X%.3f Y%.3f E%.5f\n", "G2 X%.3f Y%.3f I%.3f J%.3f E%.5f\n",
                   "G3 X%.3f Y%.3f I%.3f J%.3f E%.5f\n"], dtype=object)
_SCALE = np.array([1000.0, 1000.0, 1000.0, 1000.0, 100000.0])      # X Y I J to 3 decimals, E to 5
MOVE_TEXT_ON_DEVICE = 64        # lines from which move_lines writes them in OpenCL (fewer: by %)


class MoveWords(NamedTuple):
    """The numbers of a run of move lines, as a G-code reader reads them back from the lines, kept
    compact for the way from a layer's worker: X, Y and E (NaN on a G0) (3, lines), I and J (2,
    lines; None without arcs), each line's feedrate suffix (``sfx``) and each suffix's feedrate (NaN
    for none)."""

    xye: np.ndarray
    ij: np.ndarray | None
    sfx: np.ndarray
    feeds: np.ndarray

    def words(self) -> np.ndarray:
        """(7, lines): X Y Z E F I J, NaN where a line has none (``gcodeparse``'s words)."""
        out = np.full((7, self.xye.shape[1]), np.nan)
        out[[0, 1, 3]] = self.xye
        out[4] = self.feeds[self.sfx]
        if self.ij is not None:
            out[5:] = self.ij
        return out


def move_lines(kind, rows, sfx, suffixes, words: bool = True) -> tuple[str, MoveWords | None]:
    """Move lines: per line its kind (0-3: G0 X Y, G1 X Y E, G2/G3 X Y I J E), its numbers (rows
    (n, 5): X Y I J E, the kind's own written, X Y I J to 3 decimals and E to 5) and a suffix
    (``suffixes[sfx[i]]``, a feedrate such as " F1800", or ""), exactly as Python's ``%`` writes
    them (``_LINES``).  From ``MOVE_TEXT_ON_DEVICE`` lines on in ``kernels/gcode.cl``, from numbers
    rounded here, unless one of them lies within rounding of a tie (then ``%`` decides it on the
    exact binary value) or is 1e6 mm or more: 0.24 ms for a layer's 2000 lines on PoCL's basic
    driver against 0.95-1.1 ms by ``%`` (Python formats a float in 150-200 ns).

    With the text, where the lines were written in OpenCL, the numbers they carry
    (:class:`MoveWords`): each the integer it was written from over its power of ten, the very
    division a reader makes of its digits; None where ``%`` wrote them (or without ``words``)."""
    if len(kind) >= MOVE_TEXT_ON_DEVICE:
        done = _move_text_on_device(kind, rows, sfx, suffixes)
        if done is not None:
            text, whole = done
            if not words:
                return text, None
            value = np.where(_COLUMNS[kind], np.copysign(whole / _SCALE, rows), np.nan)    # "-0.000" is -0.0
            feeds = np.array([float(f[2:]) if f else np.nan for f in suffixes])           # " F<n>" or ""
            ij = np.ascontiguousarray(value[:, 2:4].T) if (kind >= 2).any() else None
            return text, MoveWords(np.ascontiguousarray(value[:, [0, 1, 4]].T), ij, sfx, feeds)
    lines = _LINES[kind].tolist()
    for i in np.flatnonzero(sfx).tolist():
        lines[i] = lines[i][:-1] + suffixes[sfx[i]] + "\n"
    return "".join(lines) % tuple(rows[_COLUMNS[kind]].tolist()), None


def _move_text_on_device(kind, rows, sfx, suffixes) -> tuple[str, np.ndarray] | None:
    """:func:`move_lines`' text in OpenCL, with the integers its numbers were written from (rows' absolute
    values times ``_SCALE``, rounded), or None where ``%`` has to write it.  ``%.3f`` rounds the
    exact binary value of x to 3 decimals (half to even); x * 1000 is rounded once, by at most half a
    unit in its last place, so rounding it to an integer gives the same digits unless it lies within
    two such units (4.5e-16 of it) of a half."""
    import pyopencl as cl

    from . import runtime

    used = _COLUMNS[kind]
    scaled = np.abs(rows) * _SCALE
    whole = np.rint(scaled)
    with np.errstate(invalid="ignore"):         # inf - inf: NaN, unclear as it should be
        unclear = (np.abs(np.abs(scaled - whole) - 0.5) <= scaled * 4.5e-16) | ~(scaled < _SCALE * 1e6)
    if (used & unclear).any() or any(len(s) > 16 or not s.isascii() for s in suffixes):
        return None
    num = (np.where(used, whole, 0.0).astype(np.int64) << 1) | np.signbit(rows)
    table = np.zeros((len(suffixes), 16), np.uint8)
    for i, s in enumerate(suffixes):
        table[i, :len(s)] = np.frombuffer(s.encode(), np.uint8)
    n = len(kind)
    rt = runtime.get()
    with rt.scratch():
        slot, lens, out_b = rt.empty(n * 128), rt.empty(n * 4), rt.empty(n * 128 + 4)
        rt.kernel("gcode", "move_lines")(rt.queue, (-(-n // 64) * 64,), (64,), np.int32(n), rt.buffer(num),
                                         rt.buffer(kind.astype(np.uint8)), rt.buffer(sfx.astype(np.uint8)),
                                         rt.buffer(table), slot, lens)
        rt.kernel("gcode", "pack_lines")(rt.queue, (1,), (1,), np.int32(n), slot, lens, out_b)
        total = np.empty(1, np.int32)
        cl.enqueue_copy(rt.queue, total, out_b)
        out = np.empty(4 + int(total[0]), np.uint8)
        cl.enqueue_copy(rt.queue, out, out_b)
    return out[4:].tobytes().decode("ascii"), whole


def _round3(v: np.ndarray) -> np.ndarray:
    """Each number of v rounded to 3 decimals as Python's ``round(x, 3)`` rounds it (on the exact
    binary value, half to even), in numpy: x * 1000 is rounded once, so a product within rounding
    of a tie is rounded by Python itself."""
    s = v * 1000.0
    r = np.rint(s)
    out = r / 1000.0
    near = np.abs(np.abs(s - r) - 0.5) <= np.abs(s) * 4.5e-16
    if near.any():
        out[near] = [round(x, 3) for x in v[near].tolist()]
    return out


def _moving_points(q: np.ndarray) -> np.ndarray:
    """Which points of the polyline q (N, 2) to keep: each one 5e-4 mm or more from the last one kept
    (the first always; a skipped point does not move the nozzle, so the next is measured from the
    point before it)."""
    keep = np.ones(len(q), bool)
    last = 0
    for i in range(1, len(q)):
        if math.hypot(q[i, 0] - q[last, 0], q[i, 1] - q[last, 1]) < 5e-4:
            keep[i] = False
        else:
            last = i
    return keep
