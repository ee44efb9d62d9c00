"""Hand-written G-code in the documented styles of OrcaSlicer/Bambu Studio and Cura, for the
post-processor's tests: a 20 x 20 mm box of a few layers, outer and inner walls (rounded squares
whose corners are G3 arcs for Orca), bottom and top skins, a patch of solid infill in one layer and
sparse infill (zig-zag lines) in the others, travels with retraction (E or firmware G10/G11) and
optionally z-hop, absolute or relative E (G92 E0 at each layer in absolute mode).
"""

from __future__ import annotations

import json
import math

from slicer.shells import bead_area

CX, CY, HALF = 100.0, 100.0, 10.0
# The start of a binary G-code file (.bgcode, PrusaSlicer's for Prusa's newer printers): the magic, version 1,
# CRC32 checksums, then a file-metadata block's header (type 0, uncompressed) and its bytes.
BGCODE = (b"GCDE" + (1).to_bytes(4, "little") + (1).to_bytes(2, "little") + (0).to_bytes(2, "little")
          + (0).to_bytes(2, "little") + (26).to_bytes(4, "little") + (0).to_bytes(2, "little")
          + b"Producer=PrusaSlicer 2.7.1" + bytes(range(256)) * 8)

W = 0.42                   # Orca's widths (Cura's come from its settings: 0.4)
H = 0.2
FIL = math.pi * 1.75 ** 2 / 4


def _f(v: float, nd: int = 3) -> str:
    t = f"{v:.{nd}f}".rstrip("0").rstrip(".")
    return "0" if t in ("", "-0") else t


class Writer:
    def __init__(self, rel: bool, firmware: bool = False, hop: float = 0.0, travel: str = "G1",
                 retract: float = 0.8):
        self.lines: list[str] = []
        self.rel, self.firmware, self.hop, self.travel_code, self.length = rel, firmware, hop, travel, retract
        self.e = 0.0
        self.x = self.y = self.z = 0.0

    def emit(self, s: str) -> None:
        self.lines.append(s)

    def _eword(self, de: float) -> str:
        if self.rel:
            return f"E{_f(de, 5)}"
        self.e += de
        return f"E{_f(self.e, 5)}"

    def reset_e(self) -> None:
        if not self.rel:
            self.emit("G92 E0")
            self.e = 0.0

    def retract(self) -> None:
        self.emit("G10" if self.firmware else f"G1 {self._eword(-self.length)} F2100")

    def unretract(self) -> None:
        self.emit("G11" if self.firmware else f"G1 {self._eword(self.length)} F2100")

    def move_to(self, x: float, y: float) -> None:
        """A travel; retracted (and lifted) when longer than 2 mm."""
        far = math.hypot(x - self.x, y - self.y) > 2.0
        if far:
            self.retract()
            if self.hop:
                self.emit(f"G1 Z{_f(self.z + self.hop)} F9000")
        self.emit(f"{self.travel_code} X{_f(x)} Y{_f(y)} F12000")
        if far:
            if self.hop:
                self.emit(f"G1 Z{_f(self.z)} F9000")
            self.unretract()
        self.x, self.y = x, y

    def line_to(self, x: float, y: float, w: float, f: int = 1800) -> None:
        d = math.hypot(x - self.x, y - self.y)
        self.emit(f"G1 X{_f(x)} Y{_f(y)} {self._eword(d * bead_area(w, H) / FIL)} F{f}")
        self.x, self.y = x, y

    def arc_to(self, x: float, y: float, i: float, j: float, w: float, f: int = 1800) -> None:
        """A counter-clockwise quarter arc (G3) to (x, y) about (x0 + i, y0 + j)."""
        d = math.hypot(i, j) * math.pi / 2
        self.emit(f"G3 X{_f(x)} Y{_f(y)} I{_f(i)} J{_f(j)} {self._eword(d * bead_area(w, H) / FIL)} F{f}")
        self.x, self.y = x, y

    def layer_z(self, z: float) -> None:
        self.z = z
        self.emit(f"G1 Z{_f(z)} F720")

    def rounded_square(self, half: float, r: float, w: float, arcs: bool) -> None:
        """A closed CCW loop around the centre, starting at the middle of the bottom side."""
        x0, y0, x1, y1 = CX - half, CY - half, CX + half, CY + half
        self.move_to(CX, y0)
        corners = [((x1 - r, y0), (x1, y0 + r), 0.0, r), ((x1, y1 - r), (x1 - r, y1), -r, 0.0),
                   ((x0 + r, y1), (x0, y1 - r), 0.0, -r), ((x0, y0 + r), (x0 + r, y0), r, 0.0)]
        for (ax, ay), (bx, by), i, j in corners:
            self.line_to(ax, ay, w)
            if arcs:
                self.arc_to(bx, by, i, j, w)
            else:
                cx, cy = ax + i, ay + j
                a0 = math.atan2(ay - cy, ax - cx)
                for k in range(1, 5):
                    a = a0 + math.pi / 2 * k / 4
                    self.line_to(cx + r * math.cos(a), cy + r * math.sin(a), w)
        self.line_to(CX, y0, w)

    def zigzag(self, x0: float, y0: float, x1: float, y1: float, spacing: float, w: float) -> None:
        """Horizontal lines from y0 to y1, joined at alternate ends."""
        n = max(1, int((y1 - y0) / spacing))
        self.move_to(x0, y0)
        for k in range(n + 1):
            y = y0 + (y1 - y0) * k / n
            if k:
                self.line_to(self.x, y, w)
            self.line_to(x1 if k % 2 == 0 else x0, y, w)


def _box_layers(g: Writer, n: int, style: dict, arcs: bool) -> None:
    inner_half = HALF - W / 2 - (W - H * (1 - math.pi / 4))
    fill = inner_half - W                # inside the inner wall
    for k in range(n):
        z = H * (k + 1)
        for ln in style["layer"](k, z):
            g.emit(ln)
        g.reset_e()
        g.layer_z(z)
        g.emit(style["type"]("outer"))
        if style.get("width"):
            g.emit(style["width"](W))
        g.rounded_square(HALF - W / 2, 2.0, W, arcs)
        g.emit(style["type"]("inner"))
        g.rounded_square(inner_half, 1.6, W, arcs and k % 2 == 0)
        if k < 2 or k >= n - 2:
            g.emit(style["type"]("bottom" if k < 2 else "top"))
            g.zigzag(CX - fill, CY - fill, CX + fill, CY + fill, W, W)
        else:
            lo = CY - fill
            if k == 3:                    # a patch of solid infill in a corner, the foam must keep off it
                g.emit(style["type"]("solid"))
                g.zigzag(CX - fill, CY - fill, CX - fill + 4, CY - fill + 4, W, W)
                lo = CY - fill + 4.5
            g.emit(style["type"]("sparse"))
            g.emit("M106 S200")            # a fan command inside the block: kept
            g.zigzag(CX - fill, lo, CX + fill, CY + fill, 2.0, W)
        for ln in style.get("after", list)():
            g.emit(ln)


ORCA_NAMES = {"outer": "Outer wall", "inner": "Inner wall", "bottom": "Bottom surface", "top": "Top surface",
              "solid": "Internal solid infill", "sparse": "Sparse infill"}


def orca(rel: bool, feature_style: bool = False, layers: int = 8) -> str:
    """OrcaSlicer G-code: ``;TYPE:``/``;LAYER_CHANGE`` style with the config block at the end, or the
    ``; FEATURE:``/``; CHANGE_LAYER`` (Bambu) style with z-hop and the config block at the start."""
    g = Writer(rel, hop=0.4 if feature_style else 0.0)
    name = "BambuStudio 01.08.00.57" if feature_style else "OrcaSlicer 2.1.1"
    g.lines += ["; HEADER_BLOCK_START", f"; generated by {name} on 2024-05-01 at 10:00:00",
                f"; total layer number: {layers}", "; model printing time: 4m 2s; total estimated time: 5m 31s",
                "; total filament length [mm] : 1000.00", "; total filament weight [g] : 2.98",
                "; HEADER_BLOCK_END", ""]
    config = ["; CONFIG_BLOCK_START", "; filament_diameter = 1.75", "; filament_flow_ratio = 0.98",
              "; infill_wall_overlap = 15%", "; retraction_length = 0.8", "; retraction_speed = 35",
              "; deretraction_speed = 0", f"; z_hop = {0.4 if feature_style else 0}",
              "; retraction_minimum_travel = 2", "; travel_speed = 200", "; use_firmware_retraction = 0",
              f"; use_relative_e_distances = {int(rel)}", "; layer_height = 0.2", "; CONFIG_BLOCK_END", ""]
    if feature_style:
        g.lines += config + ["; EXECUTABLE_BLOCK_START"]
        style = {"layer": lambda k, z: ["; CHANGE_LAYER", f"; Z_HEIGHT: {_f(z)}", f"; LAYER_HEIGHT: {_f(H)}",
                                        f"; layer num/total_layer_count: {k + 1}/{layers}"],
                 "type": lambda t: f"; FEATURE: {ORCA_NAMES[t]}", "width": lambda w: f"; LINE_WIDTH: {_f(w)}"}
    else:
        style = {"layer": lambda k, z: [";LAYER_CHANGE", f";Z:{_f(z)}", f";HEIGHT:{_f(H)}"],
                 "type": lambda t: f";TYPE:{ORCA_NAMES[t]}", "width": lambda w: f";WIDTH:{_f(w)}"}
    g.lines += ["M190 S60", "M109 S210", "G28", "G90", "M83" if rel else "M82", "G92 E0"]
    _box_layers(g, layers, style, arcs=True)
    g.emit(";TYPE:Custom" if not feature_style else "; FEATURE: Custom")
    g.retract()
    g.lines += ["G1 Z10 F600", "M104 S0", "M140 S0", "M84", "; filament used [mm] = 1000.0"]
    if feature_style:
        g.lines += ["; EXECUTABLE_BLOCK_END", ""]
    else:
        g.lines += [""] + config
    return "\n".join(g.lines) + "\n"


CURA_NAMES = {"outer": "WALL-OUTER", "inner": "WALL-INNER", "bottom": "SKIN", "top": "SKIN", "solid": "SKIN",
              "sparse": "FILL"}
CURA_VALUES = {"layer_height": "0.2", "line_width": "0.4", "infill_line_width": "0.4",
               "material_diameter": "1.75", "infill_overlap": "10", "retraction_amount": "0.8",
               "retraction_retract_speed": "35", "retraction_hop_enabled": "False", "speed_travel": "150",
               "infill_sparse_density": "=20 if support_enable else 15"}


def cura_setting_lines(values: dict[str, str]) -> list[str]:
    """Cura's ``;SETTING_3`` block: the profile's INI text in JSON, backslashes, newlines and CRs
    escaped, in comment lines of 80 characters."""
    ini = "[general]\nversion = 4\nname = Custom\ndefinition = creality_ender3\n\n[metadata]\n" \
          "type = quality_changes\nquality_type = standard\n\n[values]\n"
    glob = ini + "".join(f"{k} = {v}\n" for k, v in values.items() if k.startswith(("layer", "infill_sp")))
    extr = ini + "".join(f"{k} = {v}\n" for k, v in values.items() if not k.startswith(("layer", "infill_sp")))
    text = json.dumps({"global_quality": glob, "extruder_quality": [extr]})
    text = text.replace("\\", "\\\\").replace("\n", "\\n").replace("\r", "\\r")
    prefix = ";SETTING_3 "
    step = 80 - len(prefix)
    return [prefix + text[k:k + step] for k in range(0, len(text), step)]


def cura(rel: bool, firmware: bool = False, settings: bool = True, layers: int = 8, retract: float = 0.8) -> str:
    """Cura G-code (``;FLAVOR:Marlin``): G0 travels, ``;LAYER:n``, ``;MESH:``, ``;TIME_ELAPSED:``,
    relative E by M83 or absolute E with G92 E0 at each layer, E or firmware (G10/G11) retraction; the
    ``;SETTING_3`` block at the end, or none (the file ends at ``;End of Gcode``, as Cura's
    post-processing scripts see it)."""
    g = Writer(rel, firmware=firmware, travel="G0", retract=retract)
    g.lines += [";FLAVOR:Marlin", ";TIME:900", ";Filament used: 1.2m", ";Layer height: 0.2",
                ";MINX:90", ";MINY:90", ";MINZ:0.2", ";MAXX:110", ";MAXY:110", f";MAXZ:{_f(H * layers)}",
                ";TARGET_MACHINE.NAME:Creality Ender-3", ";Generated with Cura_SteamEngine 5.4.0",
                "M140 S60", "M105", "M190 S60", "M104 S200", "M109 S200", "M82 ;absolute extrusion mode",
                "G28", "G92 E0", "G1 Z2.0 F3000", "G1 X0.1 Y20 Z0.3 F5000.0", "G1 X0.1 Y200.0 Z0.3 F1500.0 E15",
                "G92 E0"]
    if rel:
        g.emit("M83 ;relative extrusion mode")
    g.emit(f";LAYER_COUNT:{layers}")
    elapsed = [0.0]

    def after():
        elapsed[0] += 60.0
        return [";MESH:NONMESH", f";TIME_ELAPSED:{elapsed[0]:.6f}"]

    style = {"layer": lambda k, z: [f";LAYER:{k}", ";MESH:box.stl"] if k else [f";LAYER:{k}", "M107", ";MESH:box.stl"],
             "type": lambda t: f";TYPE:{CURA_NAMES[t]}", "after": after}
    _box_layers(g, layers, style, arcs=False)
    g.lines += ["M140 S0", "M107", "G91", "G1 E-2 F2700", "G1 E-2 Z0.2 F2400", "G1 X5 Y5 F3000", "G1 Z10",
                "G90", "M84 X Y E", "M82 ;absolute extrusion mode", "M104 S0", ";End of Gcode"]
    if settings:
        g.lines += cura_setting_lines(CURA_VALUES)
    return "\n".join(g.lines) + "\n"
